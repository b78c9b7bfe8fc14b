//! Clips: many frames solved in order, and their encoding as glTF morph
//! targets.
//!
//! * [`MorphSet::frames`]: one morph target per frame (displacement from
//!   rest), weights one-hot per key: exact.
//! * [`MorphSet::basis`]: a truncated SVD of the `3#V × #frames`
//!   displacement matrix, with the smallest rank whose largest vertex error
//!   (after rounding to f32, as stored) is within the tolerance.
//!
//! Displacements and errors are in mesh units.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par, Side};

/// Frames per second of a clip when the request does not say.
pub const DEFAULT_FPS: f64 = 25.0;

/// Largest vertex error of a basis encoding when the request does not say,
/// as a fraction of the mesh's bounding-box diagonal.
pub const DEFAULT_BASIS_TOLERANCE: f64 = 1e-4;

/// How a clip becomes morph targets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Encoding {
    /// One target per frame.
    Frames,
    /// A truncated SVD basis (default).
    #[default]
    Basis,
    /// The avatar's own morph targets, driven by fitted weights: the
    /// uploaded asset with one weight animation and no new targets.
    Rig,
}

/// Morph targets over one vertex set and per-frame weights.
#[derive(Debug, Clone)]
pub struct MorphSet {
    /// Per target, per vertex displacement (mesh units); deltas shorter
    /// than the set's zero threshold are exactly zero, so targets stay
    /// sparse.
    pub targets: Vec<Vec<[f32; 3]>>,
    /// Per frame, one weight per target, in `[-1, 1]` (basis targets are
    /// scaled by their coefficient range, so engines that clamp or map
    /// weights to percent play them right).
    pub weights: Vec<Vec<f32>>,
    /// Largest vertex error of `rest + Σ w·target` against the frames, mesh units.
    pub max_error: f64,
    /// Target names, for `extras.targetNames` (`frame_0000`…, `basis_00`…).
    pub names: Vec<String>,
}

/// Sets deltas shorter than `below` (mesh units) to zero.
fn zero_small(targets: &mut [Vec<[f32; 3]>], below: f64) {
    let b2 = (below * below) as f32;
    for t in targets {
        for d in t.iter_mut() {
            if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < b2 {
                *d = [0.0; 3];
            }
        }
    }
}

fn max_error(
    rest: &[[f64; 3]],
    frames: &[Vec<[f64; 3]>],
    targets: &[Vec<[f32; 3]>],
    weights: &[Vec<f32>],
) -> f64 {
    let mut worst = 0.0f64;
    for (f, w) in frames.iter().zip(weights) {
        // only the targets this frame uses: O(frames · vertices · used)
        let used: Vec<(&Vec<[f32; 3]>, f64)> = targets
            .iter()
            .zip(w)
            .filter(|(_, wk)| **wk != 0.0)
            .map(|(t, &wk)| (t, f64::from(wk)))
            .collect();
        for (i, p) in f.iter().enumerate() {
            let mut q = rest[i];
            for (t, wk) in &used {
                for a in 0..3 {
                    q[a] += wk * f64::from(t[i][a]);
                }
            }
            worst = worst.max(visage_engine::geom::norm(visage_engine::geom::sub(*p, q)));
        }
    }
    worst
}

impl MorphSet {
    /// One target per frame; exact up to f32 rounding and the deltas
    /// shorter than `zero_below` (mesh units), which are zero.
    pub fn frames(rest: &[[f64; 3]], frames: &[Vec<[f64; 3]>], zero_below: f64) -> MorphSet {
        let mut targets: Vec<Vec<[f32; 3]>> = frames
            .iter()
            .map(|f| {
                f.iter()
                    .zip(rest)
                    .map(|(p, r)| [0, 1, 2].map(|a| (p[a] - r[a]) as f32))
                    .collect()
            })
            .collect();
        zero_small(&mut targets, zero_below);
        let weights: Vec<Vec<f32>> = (0..frames.len())
            .map(|k| {
                (0..frames.len())
                    .map(|j| if j == k { 1.0 } else { 0.0 })
                    .collect()
            })
            .collect();
        let max_error = max_error(rest, frames, &targets, &weights);
        MorphSet {
            names: (0..targets.len())
                .map(|k| format!("frame_{k:04}"))
                .collect(),
            targets,
            weights,
            max_error,
        }
    }

    /// The smallest truncated-SVD basis whose largest vertex error is at most
    /// `tolerance` (mesh units); the full rank when none is. Each target is
    /// scaled by its coefficient range so its weights stay in `[-1, 1]`;
    /// deltas shorter than 1 % of the tolerance are zero.
    pub fn basis(rest: &[[f64; 3]], frames: &[Vec<[f64; 3]>], tolerance: f64) -> MorphSet {
        let n = rest.len();
        let nf = frames.len();
        if nf == 0 {
            return MorphSet {
                targets: vec![],
                weights: vec![],
                max_error: 0.0,
                names: vec![],
            };
        }
        let d = Mat::<f64>::from_fn(3 * n, nf, |r, c| {
            frames[c][r / 3][r % 3] - rest[r / 3][r % 3]
        });
        let mut g = Mat::<f64>::zeros(nf, nf);
        matmul(
            g.as_mut(),
            Accum::Replace,
            d.transpose(),
            d.as_ref(),
            1.0,
            Par::Seq,
        );
        let Ok(eig) = g.self_adjoint_eigen(Side::Lower) else {
            return Self::frames(rest, frames, 0.01 * tolerance);
        };
        let s = eig.S().column_vector();
        let u = eig.U();
        // descending eigenvalues; keep the numerically non-zero ones
        let order: Vec<usize> = (0..nf)
            .rev()
            .filter(|&j| s[j] > 1e-24 * s[nf - 1].max(1e-300))
            .collect();
        let build = |k: usize| -> MorphSet {
            let cols = &order[..k.min(order.len())];
            // U_k = D V_k / σ, W = σ V_kᵀ  (σ = sqrt(eigenvalue))
            let vk =
                Mat::<f64>::from_fn(nf, cols.len(), |r, c| u[(r, cols[c])] / s[cols[c]].sqrt());
            let mut uk = Mat::<f64>::zeros(3 * n, cols.len());
            matmul(
                uk.as_mut(),
                Accum::Replace,
                d.as_ref(),
                vk.as_ref(),
                1.0,
                Par::Seq,
            );
            // coefficient range per target: weights in [-1, 1]
            let range: Vec<f64> = cols
                .iter()
                .map(|&j| {
                    (0..nf)
                        .map(|f| (u[(f, j)] * s[j].sqrt()).abs())
                        .fold(0.0, f64::max)
                        .max(f64::MIN_POSITIVE)
                })
                .collect();
            let mut targets: Vec<Vec<[f32; 3]>> = (0..cols.len())
                .map(|c| {
                    (0..n)
                        .map(|i| [0, 1, 2].map(|a| (uk[(3 * i + a, c)] * range[c]) as f32))
                        .collect()
                })
                .collect();
            zero_small(&mut targets, 0.01 * tolerance);
            let weights: Vec<Vec<f32>> = (0..nf)
                .map(|f| {
                    cols.iter()
                        .zip(&range)
                        .map(|(&j, r)| (u[(f, j)] * s[j].sqrt() / r) as f32)
                        .collect()
                })
                .collect();
            let max_error = max_error(rest, frames, &targets, &weights);
            MorphSet {
                names: (0..targets.len())
                    .map(|k| format!("basis_{k:02}"))
                    .collect(),
                targets,
                weights,
                max_error,
            }
        };
        let rank = order.len();
        if rank == 0 {
            return MorphSet {
                targets: vec![],
                weights: vec![vec![]; nf],
                max_error: max_error(rest, frames, &[], &vec![vec![]; nf]),
                names: vec![],
            };
        }
        let mut lo = 0usize; // known too small (0 targets)
        let mut k = 1usize;
        let mut best = build(k);
        while best.max_error > tolerance && k < rank {
            lo = k;
            k = (2 * k).min(rank);
            best = build(k);
        }
        if best.max_error > tolerance {
            return best;
        }
        // bisect in (lo, k]
        let mut hi = k;
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            let m = build(mid);
            if m.max_error <= tolerance {
                hi = mid;
                best = m;
            } else {
                lo = mid;
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clip() -> (Vec<[f64; 3]>, Vec<Vec<[f64; 3]>>) {
        let rest: Vec<[f64; 3]> = (0..50)
            .map(|i| [i as f64, (i * i % 7) as f64, 0.0])
            .collect();
        // frames in a 2-dimensional motion space
        let frames = (0..30)
            .map(|k| {
                let (a, b) = ((k as f64 * 0.3).sin(), (k as f64 * 0.17).cos());
                rest.iter()
                    .enumerate()
                    .map(|(i, p)| [p[0] + a * 0.1 * i as f64, p[1] + b * 0.05, p[2] + a * b])
                    .collect()
            })
            .collect();
        (rest, frames)
    }

    #[test]
    fn frames_encoding_is_exact() {
        let (rest, frames) = clip();
        let m = MorphSet::frames(&rest, &frames, 0.0);
        assert_eq!(m.targets.len(), 30);
        assert!(m.max_error < 1e-5);
    }

    #[test]
    fn basis_finds_the_low_rank_and_meets_the_tolerance() {
        let (rest, frames) = clip();
        let m = MorphSet::basis(&rest, &frames, 1e-4);
        assert!(m.targets.len() <= 4, "{} targets", m.targets.len());
        assert!(m.max_error <= 1e-4, "{}", m.max_error);
        let loose = MorphSet::basis(&rest, &frames, 10.0);
        assert!(loose.targets.len() <= m.targets.len());
    }
}
