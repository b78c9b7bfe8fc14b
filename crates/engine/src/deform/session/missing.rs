//! Frames with missing handles: the low-rank (Woodbury) correction that
//! removes their rows from the one factor.

use super::DeformationSession;
use crate::deform::DeformError;
use crate::deform::factor::Solve3Scratch;
use crate::index::{FreeUnknown, HandleId};

/// Largest `Z` a missing-point correction may hold (bytes).
const MAX_CORRECTION_BYTES: usize = 256 << 20;

/// The Woodbury correction for a frame in which the soft handles
/// `handles` are missing: `Z = M̃⁻¹U` (one column per missing handle, `U`'s
/// column the handle's weights over the free unknowns) and the Cholesky
/// factor of `C = w⁻²I − UᵀZ`. Applying it to `y = M̃⁻¹r` gives `(M̃ −
/// w²UUᵀ)⁻¹r = y + Z C⁻¹ (Uᵀy)`, the solve of the system without those
/// rows. The three coordinates share the matrix, so `Z` is scalar.
#[derive(Debug)]
pub(super) struct MissingCorrection {
    /// Missing handles, ascending.
    pub(super) handles: Vec<HandleId>,
    /// `U`'s columns: (free unknown, weight) per missing handle.
    u: Vec<Vec<(FreeUnknown, f64)>>,
    /// `Z`, column-major, `handles.len()` columns of `n_free`.
    z: Vec<f64>,
    n_free: usize,
    chol: nalgebra::Cholesky<f64, nalgebra::Dyn>,
}

impl MissingCorrection {
    /// Whether handle `k` is missing.
    pub(super) fn is_missing(&self, k: usize) -> bool {
        self.handles.binary_search(&HandleId::new(k)).is_ok()
    }

    /// Bytes held.
    pub(super) fn bytes(&self) -> usize {
        self.z.len() * 8 + self.handles.len() * self.handles.len() * 8
    }

    /// `y ← y + Z C⁻¹ Uᵀ y`, for the three coordinates at once.
    pub(super) fn apply(&self, y: &mut [[f64; 3]]) {
        let k = self.handles.len();
        let mut t = nalgebra::DMatrix::<f64>::zeros(k, 3);
        for (a, col) in self.u.iter().enumerate() {
            for &(f, w) in col {
                for c in 0..3 {
                    t[(a, c)] += w * y[f.get()][c];
                }
            }
        }
        self.chol.solve_mut(&mut t);
        for (a, z) in self.z.chunks_exact(self.n_free).enumerate() {
            let s = [t[(a, 0)], t[(a, 1)], t[(a, 2)]];
            for (yi, &zi) in y.iter_mut().zip(z) {
                yi[0] += zi * s[0];
                yi[1] += zi * s[1];
                yi[2] += zi * s[2];
            }
        }
    }
}

impl DeformationSession {
    /// The correction for the missing handles `handles` (soft mode):
    /// `⌈k/3⌉` three-column solves with the session's factor.
    pub(super) fn missing_correction(
        &self,
        handles: Vec<HandleId>,
        scratch: &mut Solve3Scratch,
    ) -> Result<MissingCorrection, DeformError> {
        let k = handles.len();
        let n = self.n_free;
        let too_few = DeformError::TooFewPresent {
            present: self.handles.len().saturating_sub(k),
            total: self.handles.len(),
        };
        if k >= self.handles.len() || k.saturating_mul(n).saturating_mul(8) > MAX_CORRECTION_BYTES {
            return Err(too_few);
        }
        let u = self.missing_columns(&handles);
        let z = self.solve_columns(&u, scratch);
        let wh2 = self.options.handle_weight * self.options.handle_weight;
        let mut cm = nalgebra::DMatrix::<f64>::zeros(k, k);
        for a in 0..k {
            for b in 0..k {
                let zb = &z[b * n..(b + 1) * n];
                let utz: f64 = u[a].iter().map(|&(f, w)| w * zb[f.get()]).sum();
                cm[(a, b)] = if a == b { 1.0 / wh2 } else { 0.0 } - utz;
            }
        }
        // symmetrise against rounding before the factorisation
        let cm = (&cm + cm.transpose()) * 0.5;
        let scale = (0..k).map(|a| cm[(a, a)].abs()).fold(0.0, f64::max);
        let chol = nalgebra::Cholesky::new(cm.clone())
            .filter(|c| {
                let d = c.l_dirty();
                (0..k).all(|a| d[(a, a)] * d[(a, a)] > 1e-10 * scale)
            })
            .ok_or(too_few)?;
        Ok(MissingCorrection {
            handles,
            u,
            z,
            n_free: n,
            chol,
        })
    }

    /// `U`: each missing handle's weights over the free unknowns.
    fn missing_columns(&self, handles: &[HandleId]) -> Vec<Vec<(FreeUnknown, f64)>> {
        handles
            .iter()
            .map(|&h| {
                let h = self.handles[h.get()];
                (0..3)
                    .filter(|&j| h.w[j] != 0.0)
                    .filter_map(|j| Some((self.free_of[h.v[j].get()]?, h.w[j])))
                    .collect()
            })
            .collect()
    }

    /// `Z = M̃⁻¹U`, column-major: an f64 factor solves every column in
    /// one pass over it (faer); an f32 one three columns a solve.
    fn solve_columns(
        &self,
        u: &[Vec<(FreeUnknown, f64)>],
        scratch: &mut Solve3Scratch,
    ) -> Vec<f64> {
        let n = self.n_free;
        let mut z = vec![0.0; u.len() * n];
        if !self.factor.is_single() {
            for (c, col) in u.iter().enumerate() {
                for &(f, w) in col {
                    z[c * n + f.get()] += w;
                }
            }
            if self.factor.solve_columns(&mut z, u.len(), scratch) {
                return z;
            }
            z.iter_mut().for_each(|v| *v = 0.0);
        }
        let mut rhs = vec![[0.0f64; 3]; n];
        for (c0, cols) in u.chunks(3).enumerate() {
            rhs.iter_mut().for_each(|r| *r = [0.0; 3]);
            for (c, col) in cols.iter().enumerate() {
                for &(f, w) in col {
                    rhs[f.get()][c] += w;
                }
            }
            self.factor.solve3(&mut rhs, scratch);
            for c in 0..cols.len() {
                let dst = &mut z[(3 * c0 + c) * n..(3 * c0 + c + 1) * n];
                for (d, r) in dst.iter_mut().zip(&rhs) {
                    *d = r[c];
                }
            }
        }
        z
    }
}
