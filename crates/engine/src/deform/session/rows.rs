//! Sparse row blocks of the system: the normal-matrix assembly, the packed
//! rows of the f64 residual, `Gᵀb` products and the soft handle rows.

use super::Handle;
use crate::index::{FreeUnknown, SolveVertex};
use sprs::CsMat;

/// What `b − M x` needs beyond the shape rows: `M = GᵀG + εL_uᵀL_u +
/// w_h²S_HᵀS_H + w_a²S_AᵀS_A`, so `b − M x = Gᵀ(δ − G v) + εL_uᵀ(L_u v₀ −
/// L_u v) + w_h²(c − v_H) + w_a²(v₀ − v)_A` at the full state `v` (hard
/// handles sit at their targets inside `v`, which accounts for the
/// coupling). Computing it this way costs one extra gather per row of the
/// passes the right-hand side makes anyway, instead of a product with `M`.
#[derive(Debug)]
pub(super) struct ResidualTerms {
    /// The shape rows `G`, packed.
    pub(super) shape: PackedRows,
    /// `(L_u, ε, L_u v₀)` when the regulariser is on.
    pub(super) regularizer: Option<(PackedRows, f64, Vec<[f64; 3]>)>,
    /// Anchor solve vertices and `w_a²`.
    pub(super) anchors: Vec<SolveVertex>,
    pub(super) anchor_w2: f64,
}

impl ResidualTerms {
    /// Bytes held.
    pub(super) fn bytes(&self) -> usize {
        self.anchors.len() * 4
            + self.shape.bytes()
            + self
                .regularizer
                .as_ref()
                .map_or(0, |(l, _, t)| l.bytes() + t.len() * 24)
    }
}

/// Upper triangle (CSC) of `Σ_b w_b G_bᵀG_b + diag(diag_add)` over the free
/// columns, by a sparse Gram product with a dense accumulator per column;
/// for each constrained column in `constrained`, its coupling
/// `Σ_b w_b G_b,Fᵀ g_b,k` as (free row, value).
pub(super) fn assemble_normal(
    blocks: &[(&CsMat<f64>, f64)],
    free_of: &[Option<FreeUnknown>],
    n_free: usize,
    diag_add: &[f64],
    constrained: &[SolveVertex],
    coupling: &mut [Vec<(FreeUnknown, f64)>],
) -> CsMat<f64> {
    let transposes: Vec<CsMat<f64>> = blocks
        .iter()
        .map(|(g, _)| g.transpose_view().to_csr())
        .collect();
    let mut acc = vec![0.0f64; n_free];
    // per free unknown, the column that last touched it
    let mut mark: Vec<Option<u32>> = vec![None; n_free];
    let mut list: Vec<u32> = Vec::with_capacity(64);
    let mut indptr = Vec::with_capacity(n_free + 1);
    let nnz_guess: usize = blocks.iter().map(|(g, _)| g.nnz()).sum::<usize>() * 2 + n_free;
    let mut indices = Vec::with_capacity(nnz_guess);
    let mut data = Vec::with_capacity(nnz_guess);
    indptr.push(0);
    // rows up to `limit` (`None`: all) of column `s`, stamped `stamp`
    let column = |s: usize,
                  limit: Option<u32>,
                  stamp: u32,
                  list: &mut Vec<u32>,
                  acc: &mut [f64],
                  mark: &mut [Option<u32>]| {
        list.clear();
        for ((g, w), gt) in blocks.iter().zip(&transposes) {
            let (gp, gi, gv) = (g.indptr(), g.indices(), g.data());
            let gp = gp.raw_storage();
            let (tp, ti, tv) = (gt.indptr(), gt.indices(), gt.data());
            let tp = tp.raw_storage();
            for a in tp[s]..tp[s + 1] {
                let (r, g_rs) = (ti[a], tv[a]);
                for b in gp[r]..gp[r + 1] {
                    let (i, g_ri) = (gi[b], gv[b]);
                    let Some(fi) = free_of[i] else { continue };
                    let fi = fi.raw();
                    if limit.is_some_and(|l| fi > l) {
                        continue;
                    }
                    if mark[fi as usize] != Some(stamp) {
                        mark[fi as usize] = Some(stamp);
                        acc[fi as usize] = 0.0;
                        list.push(fi);
                    }
                    acc[fi as usize] += w * g_rs * g_ri;
                }
            }
        }
        list.sort_unstable();
    };
    for (s, fj) in free_of.iter().enumerate() {
        let Some(fj) = fj.map(FreeUnknown::raw) else {
            continue;
        };
        column(s, Some(fj), fj, &mut list, &mut acc, &mut mark);
        if mark[fj as usize] != Some(fj) {
            list.push(fj);
            acc[fj as usize] = 0.0;
        }
        acc[fj as usize] += diag_add[fj as usize];
        for &i in &list {
            indices.push(i as usize);
            data.push(acc[i as usize]);
        }
        indptr.push(indices.len());
    }
    for (k, &s) in constrained.iter().enumerate() {
        mark.iter_mut().for_each(|m| *m = None);
        column(
            s.get(),
            None,
            n_free as u32 + k as u32,
            &mut list,
            &mut acc,
            &mut mark,
        );
        coupling[k] = list
            .iter()
            .map(|&i| (FreeUnknown::new(i as usize), acc[i as usize]))
            .collect();
    }
    CsMat::new_csc((n_free, n_free), indptr, indices, data)
}

/// Rows of a sparse operator (CSR) with u32 indices, for the per-iteration
/// residual passes: half the index bytes of sprs's `usize` storage, and
/// each entry's free unknown looked up once, at build.
#[derive(Debug)]
pub(super) struct PackedRows {
    ptr: Vec<u32>,
    idx: Vec<u32>,
    val: Vec<f64>,
    /// Per entry, the free unknown of its column, or [`NOT_FREE`].
    free: Vec<u32>,
}

/// The `free` entry of a column that is not a free unknown. A marker in a
/// private packed array rather than `Option<FreeUnknown>`, which would take
/// 8 bytes an entry on the residual's hot path instead of 4.
const NOT_FREE: u32 = u32::MAX;

impl PackedRows {
    /// Packs CSR `rows` (at most `u32::MAX` non-zeros: meshes are limited
    /// far below that), with `free_of` the free unknown of each solve vertex
    /// (`None`: all free, identity numbering).
    pub(super) fn new(rows: &CsMat<f64>, free_of: Option<&[Option<FreeUnknown>]>) -> PackedRows {
        let csr;
        let rows = if rows.is_csr() {
            rows
        } else {
            csr = rows.to_csr();
            &csr
        };
        let idx: Vec<u32> = rows.indices().iter().map(|&i| i as u32).collect();
        let free = idx
            .iter()
            .map(|&i| match free_of {
                None => i,
                Some(map) => map
                    .get(i as usize)
                    .copied()
                    .flatten()
                    .map_or(NOT_FREE, FreeUnknown::raw),
            })
            .collect();
        PackedRows {
            ptr: rows
                .indptr()
                .raw_storage()
                .iter()
                .map(|&p| p as u32)
                .collect(),
            idx,
            val: rows.data().to_vec(),
            free,
        }
    }

    pub(super) fn bytes(&self) -> usize {
        self.ptr.len() * 4 + self.idx.len() * 8 + self.val.len() * 8
    }

    /// Number of rows.
    pub(super) fn len(&self) -> usize {
        self.ptr.len().saturating_sub(1)
    }

    /// Row `r`: its column indices and coefficients.
    pub(super) fn row(&self, r: usize) -> (&[u32], &[f64]) {
        let (lo, hi) = (self.ptr[r] as usize, self.ptr[r + 1] as usize);
        (&self.idx[lo..hi], &self.val[lo..hi])
    }

    /// `w Gᵀ(t − G v)` added into `out` over the free columns: one pass over
    /// the rows, gathering `v` (the full state) and scattering into the free
    /// unknowns (numbered as at [`PackedRows::new`]).
    pub(super) fn add_gt_residual(
        &self,
        t: &[[f64; 3]],
        w: f64,
        v: &[[f64; 3]],
        out: &mut [[f64; 3]],
    ) {
        for (row, tr) in self.ptr.windows(2).zip(t) {
            let (lo, hi) = (row[0] as usize, row[1] as usize);
            let (ri, rv, rf) = (&self.idx[lo..hi], &self.val[lo..hi], &self.free[lo..hi]);
            let mut s = *tr;
            for (&i, &g) in ri.iter().zip(rv) {
                let p = v[i as usize];
                s[0] -= g * p[0];
                s[1] -= g * p[1];
                s[2] -= g * p[2];
            }
            for (&c, &g) in rf.iter().zip(rv) {
                if c == NOT_FREE {
                    continue;
                }
                let g = w * g;
                let o = &mut out[c as usize];
                o[0] += g * s[0];
                o[1] += g * s[1];
                o[2] += g * s[2];
            }
        }
    }
}

/// `Gᵀ b` added into `out` over free columns (`free_of = None`: all free,
/// identity numbering).
pub(super) fn add_gt_b(
    rows: &CsMat<f64>,
    b: &[[f64; 3]],
    w: f64,
    free_of: Option<&[Option<FreeUnknown>]>,
    out: &mut [[f64; 3]],
) {
    let indptr = rows.indptr();
    let ptr = indptr.raw_storage();
    let (idx, val) = (rows.indices(), rows.data());
    for (r, br) in b.iter().enumerate().take(rows.rows()) {
        for k in ptr[r]..ptr[r + 1] {
            let c = match free_of {
                None => idx[k],
                Some(map) => match map[idx[k]] {
                    None => continue,
                    Some(f) => f.get(),
                },
            };
            let s = w * val[k];
            let o = &mut out[c];
            o[0] += s * br[0];
            o[1] += s * br[1];
            o[2] += s * br[2];
        }
    }
}

/// The soft handle rows `S_H` (handles × solve vertices, CSR): row `k`
/// holds handle `k`'s barycentric weights.
pub(super) fn handle_rows(handles: &[Handle], ns: usize) -> CsMat<f64> {
    let mut tri = sprs::TriMat::new((handles.len(), ns));
    for (k, h) in handles.iter().enumerate() {
        for j in 0..3 {
            if h.w[j] != 0.0 {
                tri.add_triplet(k, h.v[j].get(), h.w[j]);
            }
        }
    }
    tri.to_csr()
}
