//! Sparse Cholesky factor of the session's normal matrix (faer, pinned).
//!
//! faer's supernodal `LLᵀ` with its AMD ordering, single-threaded
//! (`Par::Seq`): on this 2-core class of machine two-thread solves were
//! slower, and the service already runs frames of different requests on
//! different cores. The matrix is assembled in `sprs` (CSC, upper triangle)
//! and handed to faer without copying.
//!
//! The per-frame solve does not go through faer's generic solve: a frame
//! always solves exactly three right-hand sides (x, y, z), and
//! [`Factor::solve3`] walks faer's supernodal factor itself (module
//! `deform::sweeps`), about twice as fast as faer's solve on the same factor
//! (bench: "Factor storage and solve kernel"). After the f64 factorisation
//! the values can be rounded to f32 ([`Factor::narrow_to_single`]), which halves
//! the bytes a solve reads; the session then applies the factor only to f64
//! residuals. faer's solve stays as [`Factor::solve3_faer`], the reference.

use super::sweeps::Coeff;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::linalg::cholesky::{
    CholeskySymbolicParams, LltRef, SymbolicCholesky, SymbolicCholeskyRaw, SymmetricOrdering,
    factorize_symbolic_cholesky,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side};
use sprs::CsMat;
use std::time::Instant;

/// Why a factorisation failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FactorError {
    /// The matrix is not positive definite: the configuration is singular
    /// (for example a component with no handle and no regulariser).
    #[error(
        "the deformation system is singular (not positive definite); add features or anchors on every moving part, or a regulariser"
    )]
    NotPositiveDefinite,
    /// faer could not allocate.
    #[error("out of memory while factoring the deformation system")]
    OutOfMemory,
    /// The symbolic analysis says the numeric factorisation would need more
    /// memory than allowed (checked before it starts).
    #[error(
        "factoring this mesh needs about {needed} bytes (factor and scratch, from the symbolic analysis), more than the limit of {limit} bytes"
    )]
    TooLarge {
        /// Bytes the numeric factorisation would hold.
        needed: usize,
        /// The limit.
        limit: usize,
    },
}

/// How the factor's values are stored.
#[derive(Debug)]
enum Values {
    /// As faer computed them.
    Double(Vec<f64>),
    /// Rounded to f32 after the f64 factorisation (see
    /// [`Factor::narrow_to_single`]); the solve still computes in f64.
    Single(Vec<f32>),
}

impl Values {
    fn bytes(&self) -> usize {
        match self {
            Values::Double(v) => v.len() * 8,
            Values::Single(v) => v.len() * 4,
        }
    }
}

/// A factored SPD matrix `M = L Lᵀ`, immutable and shareable across threads.
#[derive(Debug)]
pub struct Factor {
    symbolic: SymbolicCholesky<usize>,
    values: Values,
    n: usize,
    /// Milliseconds spent on the symbolic analysis (ordering, structure).
    pub symbolic_ms: f64,
    /// Milliseconds spent on the numeric factorisation.
    pub numeric_ms: f64,
}

/// faer's scratch for `Factor::solve_in_place`, so hot loops do not
/// allocate.
struct SolveScratch {
    buf: MemBuffer,
    cols: usize,
}

impl std::fmt::Debug for SolveScratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SolveScratch")
            .field("cols", &self.cols)
            .finish()
    }
}

impl Factor {
    /// Factors the symmetric matrix whose **upper triangle** is given as CSC.
    ///
    /// # Errors
    /// [`FactorError`] when the matrix is not positive definite or memory
    /// runs out.
    pub fn new(upper: &CsMat<f64>) -> Result<Factor, FactorError> {
        Self::with_ordering(upper, None)
    }

    /// Factors with a caller-chosen fill-reducing permutation (`perm[new] =
    /// old`), or faer's AMD when `None`.
    ///
    /// # Errors
    /// As [`Factor::new`].
    pub(crate) fn with_ordering(
        upper: &CsMat<f64>,
        perm: Option<&[usize]>,
    ) -> Result<Factor, FactorError> {
        Self::within(upper, perm, None)
    }

    /// As [`Factor::with_ordering`], refusing with
    /// [`FactorError::TooLarge`] after the symbolic analysis, before any
    /// numeric work, when the factor and its scratch would exceed
    /// `max_bytes`.
    ///
    /// # Errors
    /// As [`Factor::new`], or [`FactorError::TooLarge`].
    pub fn within(
        upper: &CsMat<f64>,
        perm: Option<&[usize]>,
        max_bytes: Option<usize>,
    ) -> Result<Factor, FactorError> {
        let n = upper.rows();
        let csc;
        let upper = if upper.is_csc() {
            upper
        } else {
            csc = upper.to_csc();
            &csc
        };
        let t0 = Instant::now();
        let indptr = upper.indptr();
        let sym =
            SymbolicSparseColMatRef::new_checked(n, n, indptr.raw_storage(), None, upper.indices());
        let mat = SparseColMatRef::new(sym, upper.data());
        let inverse: Option<Vec<usize>> = perm.map(|p| {
            let mut inv = vec![0; p.len()];
            for (new, &old) in p.iter().enumerate() {
                inv[old] = new;
            }
            inv
        });
        let ordering = match (perm, &inverse) {
            (Some(p), Some(inv)) if p.len() == n => {
                SymmetricOrdering::Custom(faer::perm::PermRef::new_checked(p, inv, n))
            }
            _ => SymmetricOrdering::Amd,
        };
        let symbolic = factorize_symbolic_cholesky(
            sym,
            Side::Upper,
            ordering,
            // Always supernodal, so every session gets the interleaved
            // solve and the f32 storage (faer would pick simplicial for
            // small matrices, where the difference is microseconds).
            CholeskySymbolicParams {
                supernodal_flop_ratio_threshold: SupernodalThreshold::FORCE_SUPERNODAL,
                ..Default::default()
            },
        )
        .map_err(|_| FactorError::OutOfMemory)?;
        let symbolic_ms = t0.elapsed().as_secs_f64() * 1e3;
        let req = symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default());
        if let Some(limit) = max_bytes {
            let needed = symbolic
                .len_val()
                .saturating_mul(8)
                .saturating_add(req.size_bytes());
            if needed > limit {
                return Err(FactorError::TooLarge { needed, limit });
            }
        }
        let t1 = Instant::now();
        let mut values = Vec::new();
        values
            .try_reserve_exact(symbolic.len_val())
            .map_err(|_| FactorError::OutOfMemory)?;
        values.resize(symbolic.len_val(), 0.0);
        let mut buf = MemBuffer::try_new(req).map_err(|_| FactorError::OutOfMemory)?;
        symbolic
            .factorize_numeric_llt::<f64>(
                &mut values,
                mat,
                Side::Upper,
                Default::default(),
                Par::Seq,
                MemStack::new(&mut buf),
                Default::default(),
            )
            .map_err(|_| FactorError::NotPositiveDefinite)?;
        let numeric_ms = t1.elapsed().as_secs_f64() * 1e3;
        Ok(Factor {
            symbolic,
            values: Values::Double(values),
            n,
            symbolic_ms,
            numeric_ms,
        })
    }

    /// Matrix dimension.
    pub fn dim(&self) -> usize {
        self.n
    }

    /// Non-zeros stored in the factor `L`.
    pub fn nnz(&self) -> usize {
        match self.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => s.len_val(),
            SymbolicCholeskyRaw::Supernodal(s) => s.len_val(),
        }
    }

    /// Bytes held by the factor (values plus structure).
    pub fn bytes(&self) -> usize {
        let idx = match self.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => s.row_idx().len() + s.col_ptr().len(),
            SymbolicCholeskyRaw::Supernodal(s) => {
                s.row_idx().len() + s.col_ptr_for_row_idx().len() + s.col_ptr_for_val().len()
            }
        };
        self.values.bytes() + idx * 8 + self.n * 16
    }

    /// Rounds the stored values of a supernodal factor to f32, halving the
    /// memory a solve streams through (the solve is bound by memory
    /// bandwidth, not arithmetic). `L̃ = fl₃₂(L)` is then the exact factor of
    /// a matrix `M̃` within about 1e-7 of `M` relative; the session uses
    /// `M̃⁻¹` only on residuals `b − M x` computed in f64, so the iteration's
    /// fixed point is `M`'s, not `M̃`'s. A simplicial factor (small
    /// matrices) is left in f64. Returns whether the values were rounded.
    pub(crate) fn narrow_to_single(&mut self) -> bool {
        let supernodal = matches!(self.symbolic.raw(), SymbolicCholeskyRaw::Supernodal(_));
        if let (true, Values::Double(v)) = (supernodal, &self.values) {
            self.values = Values::Single(v.iter().map(|&x| x as f32).collect());
            true
        } else {
            false
        }
    }

    /// Whether the values are stored in f32.
    pub fn is_single(&self) -> bool {
        matches!(self.values, Values::Single(_))
    }

    fn scratch(&self, cols: usize) -> SolveScratch {
        SolveScratch {
            buf: MemBuffer::new(self.symbolic.solve_in_place_scratch::<f64>(cols, Par::Seq)),
            cols,
        }
    }

    /// Solves `M X = B` in place with faer's solve (f64 values only);
    /// `rhs` is column-major `n × cols`.
    fn solve_in_place(
        &self,
        values: &[f64],
        rhs: &mut [f64],
        cols: usize,
        scratch: &mut SolveScratch,
    ) {
        debug_assert_eq!(rhs.len(), self.n * cols);
        if scratch.cols < cols {
            *scratch = self.scratch(cols);
        }
        let mat = MatMut::from_column_major_slice_mut(rhs, self.n, cols);
        LltRef::new(&self.symbolic, values).solve_in_place_with_conj(
            Conj::No,
            mat,
            Par::Seq,
            MemStack::new(&mut scratch.buf),
        );
    }
}

/// Per-thread scratch for [`Factor::solve3`]: the permuted right-hand side
/// and one supernode's rows in coordinate-major (x…, y…, z…) order.
#[derive(Debug, Default)]
pub struct Solve3Scratch {
    y: Vec<[f64; 3]>,
    /// Rows of the current supernode (diagonal block, then pattern), one
    /// array per coordinate.
    u: [Vec<f64>; 3],
    cm: Vec<f64>,
    faer: Option<SolveScratch>,
}

impl Factor {
    /// Solves `M X = B` in place for three right-hand sides stored
    /// interleaved (`b[i] = [x, y, z]` of row `i`), the layout of the
    /// deformation's unknowns.
    pub fn solve3(&self, b: &mut [[f64; 3]], scratch: &mut Solve3Scratch) {
        match &self.values {
            Values::Double(v) => self.solve3_values(v, b, scratch),
            Values::Single(v) => self.solve3_values(v, b, scratch),
        }
    }

    fn solve3_values<T: Coeff>(
        &self,
        values: &[T],
        b: &mut [[f64; 3]],
        scratch: &mut Solve3Scratch,
    ) {
        self.solve3_with(values, b, scratch, super::sweeps::Isa::Best);
    }

    fn solve3_with<T: Coeff>(
        &self,
        values: &[T],
        b: &mut [[f64; 3]],
        scratch: &mut Solve3Scratch,
        isa: super::sweeps::Isa,
    ) {
        debug_assert_eq!(b.len(), self.n);
        let SymbolicCholeskyRaw::Supernodal(sn) = self.symbolic.raw() else {
            // Simplicial factors are never rounded to f32.
            self.solve3_faer(b, scratch);
            return;
        };
        let Solve3Scratch { y, u, .. } = scratch;
        y.resize(self.n, [0.0; 3]);
        match self.symbolic.perm() {
            Some(p) => {
                let (fwd, _) = p.arrays();
                for (yi, &f) in y.iter_mut().zip(fwd) {
                    *yi = b[f];
                }
            }
            None => y.copy_from_slice(b),
        }
        super::sweeps::run(sn, values, y, u, isa);
        match self.symbolic.perm() {
            Some(p) => {
                let (_, inv) = p.arrays();
                for (bi, &v) in b.iter_mut().zip(inv) {
                    *bi = y[v];
                }
            }
            None => b.copy_from_slice(y),
        }
    }

    /// [`Factor::solve3`] through faer's generic solve: the simplicial case,
    /// and the bench's reference. Returns `false`, leaving `b` untouched,
    /// when the values are stored in f32 (faer's solve needs f64).
    pub fn solve3_faer(&self, b: &mut [[f64; 3]], scratch: &mut Solve3Scratch) -> bool {
        let Values::Double(values) = &self.values else {
            return false;
        };
        let n = self.n;
        let Solve3Scratch { cm, faer, .. } = scratch;
        cm.resize(3 * n, 0.0);
        for (i, v) in b.iter().enumerate() {
            cm[i] = v[0];
            cm[n + i] = v[1];
            cm[2 * n + i] = v[2];
        }
        let s = faer.get_or_insert_with(|| self.scratch(3));
        self.solve_in_place(values, cm, 3, s);
        for (i, v) in b.iter_mut().enumerate() {
            *v = [cm[i], cm[n + i], cm[2 * n + i]];
        }
        true
    }
}

impl Factor {
    /// Solves `M X = B` in place through faer for `columns` right-hand
    /// sides stored column-major (`rhs.len() = dim × columns`), all against
    /// one pass over the factor. Returns `false`, leaving `rhs` untouched,
    /// when the values are stored in f32 or the length does not match.
    /// The Woodbury correction's solve of all its columns at once
    /// (`session/missing.rs`), and several frames against one read of the
    /// factor (`columns = 3 × frames`).
    pub fn solve_columns(
        &self,
        rhs: &mut [f64],
        columns: usize,
        scratch: &mut Solve3Scratch,
    ) -> bool {
        let Values::Double(values) = &self.values else {
            return false;
        };
        if columns == 0 || rhs.len() != self.n * columns {
            return false;
        }
        let s = scratch.faer.get_or_insert_with(|| self.scratch(columns));
        self.solve_in_place(values, rhs, columns, s);
        true
    }
}

#[cfg(test)]
mod tests;
