//! Sparse Cholesky factor of the session's normal matrix (faer, pinned).
//!
//! faer's supernodal `LLᵀ` with its AMD ordering, single-threaded
//! (`Par::Seq`): on this 2-core class of machine two-thread solves were
//! slower, and the service already runs frames of different requests on
//! different cores. The matrix is assembled in `sprs` (CSC, upper triangle)
//! and handed to faer without copying.

use faer::dyn_stack::{MemBuffer, MemStack};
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
}

/// A factored SPD matrix `M = L Lᵀ`, immutable and shareable across threads.
#[derive(Debug)]
pub struct Factor {
    symbolic: SymbolicCholesky<usize>,
    values: Vec<f64>,
    n: usize,
    /// Milliseconds spent on the symbolic analysis (ordering, structure).
    pub symbolic_ms: f64,
    /// Milliseconds spent on the numeric factorisation.
    pub numeric_ms: f64,
}

/// Per-thread scratch for [`Factor::solve_in_place`], so hot loops do not
/// allocate.
pub struct SolveScratch {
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
    pub fn with_ordering(
        upper: &CsMat<f64>,
        perm: Option<&[usize]>,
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
            CholeskySymbolicParams::default(),
        )
        .map_err(|_| FactorError::OutOfMemory)?;
        let symbolic_ms = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        let mut values = Vec::new();
        values
            .try_reserve_exact(symbolic.len_val())
            .map_err(|_| FactorError::OutOfMemory)?;
        values.resize(symbolic.len_val(), 0.0);
        let req = symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default());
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
            values,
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
        self.values.len() * 8 + idx * 8 + self.n * 16
    }

    /// Scratch for solving with up to `cols` right-hand sides.
    pub fn scratch(&self, cols: usize) -> SolveScratch {
        SolveScratch {
            buf: MemBuffer::new(self.symbolic.solve_in_place_scratch::<f64>(cols, Par::Seq)),
            cols,
        }
    }

    /// Solves `M X = B` in place; `rhs` is column-major `n × cols`.
    pub fn solve_in_place(&self, rhs: &mut [f64], cols: usize, scratch: &mut SolveScratch) {
        debug_assert_eq!(rhs.len(), self.n * cols);
        if scratch.cols < cols {
            *scratch = self.scratch(cols);
        }
        let mat = MatMut::from_column_major_slice_mut(rhs, self.n, cols);
        LltRef::new(&self.symbolic, &self.values).solve_in_place_with_conj(
            Conj::No,
            mat,
            Par::Seq,
            MemStack::new(&mut scratch.buf),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sprs::TriMat;

    #[test]
    fn solves_a_tridiagonal_system() {
        let n = 50;
        let mut t = TriMat::new((n, n));
        for i in 0..n {
            t.add_triplet(i, i, 4.0);
            if i + 1 < n {
                t.add_triplet(i, i + 1, -1.0);
            }
        }
        let f = Factor::new(&t.to_csc()).unwrap();
        let x: Vec<f64> = (0..n).map(|i| (i as f64).sin()).collect();
        let mut b: Vec<f64> = (0..n)
            .map(|i| {
                4.0 * x[i]
                    - if i > 0 { x[i - 1] } else { 0.0 }
                    - if i + 1 < n { x[i + 1] } else { 0.0 }
            })
            .collect();
        let mut s = f.scratch(1);
        f.solve_in_place(&mut b, 1, &mut s);
        for i in 0..n {
            assert!((b[i] - x[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn indefinite_matrix_is_refused() {
        let mut t = TriMat::new((2, 2));
        t.add_triplet(0, 0, 1.0);
        t.add_triplet(0, 1, 2.0);
        t.add_triplet(1, 1, 1.0);
        assert_eq!(
            Factor::new(&t.to_csc()).unwrap_err(),
            FactorError::NotPositiveDefinite
        );
    }
}
