//! The slow region: a damped Newton step, with the Jacobian at rest, on the
//! few vertices where the plain iteration map converges slowly.
//!
//! The plain map `Φ(x) = x + M̃⁻¹F(x)` (`F(x) = b(x) − M x`, the rotated
//! targets inside `b`) solves the linear part exactly but lags the rotation
//! of the targets: its error shrinks by the largest eigenvalue of its
//! Jacobian `J = M⁻¹(M − A)` a step, with `A = −F′(x) = M − GᵀT′` and `T′ =
//! ∂t/∂x` (`docs/performance.md`, "the slow modes"). On a scanned face those
//! eigenvalues come from a few places, not the whole surface: on the ICT face
//! 98 % of a late step lies on 500 of 11,248 vertices (inside the nostrils).
//! So the region `S` is found from the build's probe, the columns `A[:, S]`
//! are computed at rest (analytically, `NewtonColumns`), and each step first
//! takes a share θ of the Newton correction on `S`, then the full solve of
//! what is left:
//!
//! `Ψ(x) = x + θU s + M̃⁻¹(F(x) − θA_S s)`, `s = A_SS⁻¹ F(x)_S`,
//!
//! with `U` the unit vectors of `S`. The fixed points stay those of
//! `F(x) = 0`: `Ψ(x) = x` gives `F(x) = θ(A_S − M̃U)s`, so on `S`
//! `A_SS s = θ(A_SS − UᵀM̃U)s`, `((1 − θ)A_SS + θUᵀM̃U)s = 0`, `s = 0` and
//! `F(x) = 0`. Answers stay what they are; the rate the stopping test uses
//! is measured again, on the same probe, with the region in place (on the
//! ICT face 0.858 → 0.670), and the region is dropped when it does not help.
//! Far from rest the block can make a frame slower than the plain map: when
//! a frame's secant pairs show a gain above the plain map's rate, the rest
//! of that frame iterates the plain map (`solve.rs`, `Workspace::slow_off`).

use super::rows::{PackedRows, ResidualTerms};
use super::{DeformationSession, Shape};
use crate::deform::ConstraintKind;
use crate::geom::{cross, dot, norm, scale, sub};
use crate::laplacian::dual::{DualLaplacian, face_sums};
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::Lu;
use faer::sparse::{SparseColMat, Triplet};

/// The share of the region's Newton step taken. The block is `A` at rest;
/// far from rest the full step overshoots (the build's earlier, scattered
/// probe, every handle moved by 2 % of the diagonal: rate 0.97 with the
/// full step, 0.64 with 0.7 of it, the plain map 0.86), while on the
/// sample clip 0.7 costs little (0.6 either way). Not re-tuned for the
/// smooth probe (`build.rs`). With `θ < 1` the fixed points are still those
/// of `F(x) = 0`: `Ψ(x) = x` gives `((1 − θ)A_SS + θUᵀM̃U) s = 0`.
const DAMPING: f64 = 0.7;
/// Share of a late probe step's energy the region must hold. On the ICT
/// face with the earlier, scattered probe (speed table, interleaved with
/// the plain map; cold / warm solves per frame, plain 10.44 / 2.13): 0.99 takes 469 vertices, rate 0.707,
/// 7.69 / 1.68; 0.995 takes 558, rate 0.670, 7.11 / 1.61; 0.999 takes 1,370,
/// rate 0.659, 6.47 / 1.57, but its block's solve costs 1.2 ms a step (the
/// full solve 1.8), so the warm frame got slower.
const ENERGY: f64 = 0.995;
/// The region is given up when it needs more than this share of the free
/// vertices (the slow modes are then not local, and the block would cost
/// about a full factorisation).
const MAX_SHARE: f64 = 0.2;
/// Nor more than this many vertices.
const MAX_VERTICES: usize = 4000;

/// The Newton block of the slow region.
pub(super) struct SlowRegion {
    /// Flattened free unknowns (`3 f + axis`) of the region, ascending.
    unknowns: Vec<u32>,
    /// Columns `A[:, S]` at rest over the flattened free unknowns (CSC).
    col_ptr: Vec<u32>,
    rows: Vec<u32>,
    vals: Vec<f64>,
    /// `A_SS = A[S, S]`, factored.
    lu: Lu<u32, f64>,
    /// Vertices of the region.
    pub(super) vertices: usize,
    bytes: usize,
}

impl std::fmt::Debug for SlowRegion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SlowRegion")
            .field("vertices", &self.vertices)
            .field("bytes", &self.bytes)
            .finish()
    }
}

impl SlowRegion {
    /// Bytes held (the LU's fill estimated at ten times the block).
    pub(super) fn bytes(&self) -> usize {
        self.bytes
    }

    /// The Newton step on the region: `s = A_SS⁻¹ r_S` into `s`, and
    /// `r −= A_S s` (the residual the full solve then sees).
    pub(super) fn correct(&self, r: &mut [[f64; 3]], s: &mut Vec<f64>) {
        let r = r.as_flattened_mut();
        s.clear();
        s.extend(self.unknowns.iter().map(|&u| r[u as usize]));
        let k = s.len();
        self.lu
            .solve_in_place(faer::MatMut::from_column_major_slice_mut(s, k, 1));
        s.iter_mut().for_each(|x| *x *= DAMPING);
        for (j, &sj) in s.iter().enumerate() {
            let (lo, hi) = (self.col_ptr[j] as usize, self.col_ptr[j + 1] as usize);
            for (&i, &a) in self.rows[lo..hi].iter().zip(&self.vals[lo..hi]) {
                r[i as usize] -= a * sj;
            }
        }
    }

    /// `g += U s`: the region's step added to the flattened free unknowns.
    pub(super) fn shift(&self, s: &[f64], g: &mut [f64]) {
        for (&u, &sj) in self.unknowns.iter().zip(s) {
            g[u as usize] += sj;
        }
    }
}

impl DeformationSession {
    /// The slow region found from a late step of the plain map (`step`,
    /// flattened free unknowns), with its Newton block at rest; `None` when
    /// the session has no dual rows or f64 residual, or the slow part of the
    /// step is not local.
    pub(super) fn slow_region(&self, step: &[f64]) -> Option<SlowRegion> {
        let (Shape::Dual(dual), Some(terms)) = (&self.shape, &self.residual) else {
            return None;
        };
        let free = region_of(step)?;
        if free.len() as f64 > MAX_SHARE * self.n_free as f64 || free.len() > MAX_VERTICES {
            return None;
        }
        let mut solve_of_free = vec![usize::MAX; self.n_free];
        for (s, f) in self.free_of.iter().enumerate() {
            if let Some(f) = f {
                solve_of_free[f.get()] = s;
            }
        }
        let vertices: Vec<usize> = free.iter().map(|&f| solve_of_free[f]).collect();
        let columns = NewtonColumns::new(self, dual, terms, &vertices);
        let mut unknowns: Vec<u32> = Vec::with_capacity(3 * free.len());
        let mut col_ptr = vec![0u32];
        let (mut rows, mut vals) = (Vec::new(), Vec::new());
        let mut acc = Accumulator::new(3 * self.n_free);
        for (k, &f) in free.iter().enumerate() {
            for axis in 0..3 {
                columns.column(k, axis, &mut acc);
                unknowns.push((3 * f + axis) as u32);
                acc.drain(&mut rows, &mut vals);
                col_ptr.push(rows.len() as u32);
            }
        }
        let lu = block_lu(&unknowns, &col_ptr, &rows, &vals, 3 * self.n_free)?;
        let nnz = rows.len();
        Some(SlowRegion {
            bytes: unknowns.len() * 4 + col_ptr.len() * 4 + nnz * 12 + 10 * nnz * 12,
            unknowns,
            col_ptr,
            rows,
            vals,
            lu,
            vertices: free.len(),
        })
    }
}

/// The free vertices holding [`ENERGY`] of `step`'s squared length, in
/// increasing order, or `None` for a zero step.
fn region_of(step: &[f64]) -> Option<Vec<usize>> {
    let energy: Vec<f64> = step
        .chunks_exact(3)
        .map(|c| c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
        .collect();
    let total: f64 = energy.iter().sum();
    if !(total > 0.0 && total.is_finite()) {
        return None;
    }
    let mut order: Vec<usize> = (0..energy.len()).collect();
    order.sort_by(|&a, &b| energy[b].total_cmp(&energy[a]));
    let mut held = 0.0;
    let mut out = Vec::new();
    for &i in &order {
        if held >= ENERGY * total {
            break;
        }
        held += energy[i];
        out.push(i);
    }
    out.sort_unstable();
    Some(out)
}

/// `A_SS` (the rows of the columns that fall in the region), LU-factored.
fn block_lu(
    unknowns: &[u32],
    col_ptr: &[u32],
    rows: &[u32],
    vals: &[f64],
    n: usize,
) -> Option<Lu<u32, f64>> {
    let mut pos = vec![u32::MAX; n];
    for (k, &u) in unknowns.iter().enumerate() {
        pos[u as usize] = k as u32;
    }
    let mut triplets = Vec::new();
    for j in 0..unknowns.len() {
        for k in col_ptr[j] as usize..col_ptr[j + 1] as usize {
            let p = pos[rows[k] as usize];
            if p != u32::MAX {
                triplets.push(Triplet::new(p, j as u32, vals[k]));
            }
        }
    }
    let m = unknowns.len();
    let block = SparseColMat::<u32, f64>::try_new_from_triplets(m, m, &triplets).ok()?;
    let lu = block.sp_lu().ok()?;
    // A singular or badly conditioned block shows as a non-finite solve.
    let mut probe = vec![1.0; m];
    lu.solve_in_place(faer::MatMut::from_column_major_slice_mut(&mut probe, m, 1));
    probe.iter().all(|x| x.is_finite()).then_some(lu)
}

/// A dense accumulator over the flattened free unknowns with the list of
/// entries touched.
struct Accumulator {
    dense: Vec<f64>,
    listed: Vec<bool>,
    touched: Vec<u32>,
}

impl Accumulator {
    fn new(n: usize) -> Accumulator {
        Accumulator {
            dense: vec![0.0; n],
            listed: vec![false; n],
            touched: Vec::new(),
        }
    }

    fn add(&mut self, i: usize, v: f64) {
        if !self.listed[i] {
            self.listed[i] = true;
            self.touched.push(i as u32);
        }
        self.dense[i] += v;
    }

    /// Moves the non-zero entries out, in ascending order, and clears.
    fn drain(&mut self, rows: &mut Vec<u32>, vals: &mut Vec<f64>) {
        self.touched.sort_unstable();
        for &i in &self.touched {
            let v = std::mem::take(&mut self.dense[i as usize]);
            self.listed[i as usize] = false;
            if v != 0.0 {
                rows.push(i);
                vals.push(v);
            }
        }
        self.touched.clear();
    }
}

/// What the columns `A e_{s,a}` of the region's vertices need: the shape
/// and regulariser rows touching each vertex, the rows whose targets turn
/// with it, and the handles on it.
struct NewtonColumns<'a> {
    session: &'a DeformationSession,
    /// The region's solve vertices.
    vertices: Vec<usize>,
    shape: &'a PackedRows,
    regularizer: Option<(&'a PackedRows, f64)>,
    anchor_w2: f64,
    /// Per region vertex: (shape row, coefficient) with the vertex in it.
    shape_cols: Vec<Vec<(u32, f64)>>,
    /// Per region vertex: (regulariser row, coefficient).
    reg_cols: Vec<Vec<(u32, f64)>>,
    /// Per region vertex: (shape row, `∂t_row/∂v`) for rows whose target
    /// turns with the vertex.
    turns: Vec<Vec<(u32, [[f64; 3]; 3])>>,
    /// Per region vertex: whether it is an anchor.
    anchored: Vec<bool>,
    /// Per region vertex: (handle, its weight on the vertex).
    handles: Vec<Vec<(usize, f64)>>,
}

impl<'a> NewtonColumns<'a> {
    fn new(
        session: &'a DeformationSession,
        dual: &'a DualLaplacian,
        terms: &'a ResidualTerms,
        vertices: &[usize],
    ) -> NewtonColumns<'a> {
        let ns = session.v0.len();
        let mut at = vec![u32::MAX; ns];
        for (k, &s) in vertices.iter().enumerate() {
            at[s] = k as u32;
        }
        let k = vertices.len();
        let shape_cols = columns_of(&terms.shape, &at, k);
        let reg_cols = terms
            .regularizer
            .as_ref()
            .map_or_else(|| vec![Vec::new(); k], |(l, _, _)| columns_of(l, &at, k));
        let turns = turning_rows(session, dual, &at, k);
        let mut anchored = vec![false; k];
        for a in &terms.anchors {
            if at[a.get()] != u32::MAX {
                anchored[at[a.get()] as usize] = true;
            }
        }
        let mut handles = vec![Vec::new(); k];
        if session.options.constraints == ConstraintKind::Soft {
            for (h, handle) in session.handles.iter().enumerate() {
                for j in 0..3 {
                    let s = handle.v[j].get();
                    if handle.w[j] != 0.0 && at[s] != u32::MAX {
                        handles[at[s] as usize].push((h, handle.w[j]));
                    }
                }
            }
        }
        NewtonColumns {
            session,
            vertices: vertices.to_vec(),
            shape: &terms.shape,
            regularizer: terms.regularizer.as_ref().map(|(l, e, _)| (l, *e)),
            anchor_w2: terms.anchor_w2,
            shape_cols,
            reg_cols,
            turns,
            anchored,
            handles,
        }
    }

    /// Adds column `A e_{v,axis}` (region vertex `k`) into `acc`:
    /// `GᵀG + εL_uᵀL_u + W` minus `Gᵀ ∂t/∂v_axis`.
    fn column(&self, k: usize, axis: usize, acc: &mut Accumulator) {
        let free_of = &self.session.free_of;
        let mut gather = |rows: &PackedRows, row: u32, coef: f64| {
            let (idx, val) = rows.row(row as usize);
            for (&i, &g) in idx.iter().zip(val) {
                if let Some(f) = free_of[i as usize] {
                    acc.add(3 * f.get() + axis, coef * g);
                }
            }
        };
        for &(r, g) in &self.shape_cols[k] {
            gather(self.shape, r, g);
        }
        if let Some((l, eps)) = self.regularizer {
            for &(r, g) in &self.reg_cols[k] {
                gather(l, r, eps * g);
            }
        }
        let me = |s: usize| free_of[s].map(|f| 3 * f.get() + axis);
        if self.anchored[k]
            && let Some(j) = me(self.vertices[k])
        {
            acc.add(j, self.anchor_w2);
        }
        let wh2 = self.session.options.handle_weight * self.session.options.handle_weight;
        for &(h, wv) in &self.handles[k] {
            let handle = &self.session.handles[h];
            for i in 0..3 {
                if handle.w[i] != 0.0
                    && let Some(j) = me(handle.v[i].get())
                {
                    acc.add(j, wh2 * handle.w[i] * wv);
                }
            }
        }
        for (r, d) in &self.turns[k] {
            let dt = [d[0][axis], d[1][axis], d[2][axis]];
            let (idx, val) = self.shape.row(*r as usize);
            for (&i, &g) in idx.iter().zip(val) {
                if let Some(f) = free_of[i as usize] {
                    for (b, &x) in dt.iter().enumerate() {
                        if x != 0.0 {
                            acc.add(3 * f.get() + b, -g * x);
                        }
                    }
                }
            }
        }
    }
}

/// Per region vertex, the (row, coefficient) pairs of `rows` in its column.
fn columns_of(rows: &PackedRows, at: &[u32], k: usize) -> Vec<Vec<(u32, f64)>> {
    let mut out = vec![Vec::new(); k];
    for r in 0..rows.len() {
        let (idx, val) = rows.row(r);
        for (&i, &g) in idx.iter().zip(val) {
            let p = at[i as usize];
            if p != u32::MAX {
                out[p as usize].push((r as u32, g));
            }
        }
    }
    out
}

/// Per region vertex, each rotating row whose target depends on it, with
/// `∂t_r/∂v` at rest. The target is `t = h n/|n|`, `n = (c₁ − c₀) × (c₂ −
/// c₀)` over the neighbour faces' vertex sums `c_k`, so `dn = Σ_k dc_k ×
/// w_k` with `w_k = c_{k+1} − c_{k+2}` and `dt = (h/|n|)(I − n̂n̂ᵀ) dn`.
fn turning_rows(
    session: &DeformationSession,
    dual: &DualLaplacian,
    at: &[u32],
    k: usize,
) -> Vec<Vec<(u32, [[f64; 3]; 3])>> {
    let tris = &session.triangles;
    let mut sums = Vec::new();
    face_sums(&session.v0, tris, &mut sums);
    let mut out: Vec<Vec<(u32, [[f64; 3]; 3])>> = vec![Vec::new(); k];
    for (r, (&f, hf)) in dual.row_face.iter().zip(&dual.h).enumerate() {
        let Some(h) = *hf else { continue };
        let nb = dual.adjacency.nbr[f as usize];
        let c = nb.map(|g| sums[g as usize]);
        let n = cross(sub(c[1], c[0]), sub(c[2], c[0]));
        let l = norm(n);
        if !(l > 0.0 && l.is_finite()) {
            continue;
        }
        let u = scale(n, 1.0 / l);
        for slot in 0..3 {
            let face = &tris[nb[slot] as usize];
            if face.iter().all(|&s| at[s as usize] == u32::MAX) {
                continue;
            }
            let w = sub(c[(slot + 1) % 3], c[(slot + 2) % 3]);
            // ∂t/∂c_slot e_a = (h/l)(I − ûûᵀ)(e_a × w)
            let mut d = [[0.0; 3]; 3];
            for a in 0..3 {
                let mut e = [0.0; 3];
                e[a] = 1.0;
                let dn = cross(e, w);
                let p = sub(dn, scale(u, dot(u, dn)));
                for b in 0..3 {
                    d[b][a] = h / l * p[b];
                }
            }
            for &s in face {
                let p = at[s as usize];
                if p == u32::MAX {
                    continue;
                }
                let list = &mut out[p as usize];
                match list.iter_mut().find(|(row, _)| *row == r as u32) {
                    Some((_, m)) => {
                        for b in 0..3 {
                            for a in 0..3 {
                                m[b][a] += d[b][a];
                            }
                        }
                    }
                    None => list.push((r as u32, d)),
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::deform::DeformOptions;

    /// A bumpy open grid with a few features: enough curvature for the
    /// targets to turn.
    fn bumpy_session(options: DeformOptions) -> DeformationSession {
        let n = 14;
        let mut positions = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let (x, y) = (i as f64 / (n - 1) as f64, j as f64 / (n - 1) as f64);
                let z = 0.15 * (3.0 * x).sin() * (2.0 * y).cos() + 0.1 * x * y;
                positions.push([x, y, z]);
            }
        }
        let mut triangles = Vec::new();
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let a = j * n + i;
                let a = a as u32;
                let n = n as u32;
                triangles.push([a, a + 1, a + n + 1]);
                triangles.push([a, a + n + 1, a + n]);
            }
        }
        let mesh = crate::mesh::Mesh {
            positions,
            triangles,
            uvs: None,
            morph_targets: Vec::new(),
        };
        let features = [3 * n + 3, 3 * n + 10, 10 * n + 3, 10 * n + 10, 7 * n + 7];
        DeformationSession::new(&mesh, &features, &[0, n - 1], options).expect("session")
    }

    #[test]
    fn the_newton_columns_are_the_residuals_derivative() {
        let s = bumpy_session(DeformOptions {
            slow_region: false,
            ..DeformOptions::default()
        });
        let zero = vec![[0.0; 3]; s.handles.len()];
        let Shape::Dual(dual) = &s.shape else {
            panic!("dual session")
        };
        let terms = s.residual.as_ref().expect("f32 session");
        let vertices: Vec<usize> = (0..s.v0.len()).step_by(7).collect();
        let cols = NewtonColumns::new(&s, dual, terms, &vertices);
        let mut x0 = Vec::new();
        s.gather(&s.v0, &mut x0);
        let h = 1e-6;
        let mut acc = Accumulator::new(3 * s.n_free);
        let mut worst: f64 = 0.0;
        for (k, &v) in vertices.iter().enumerate() {
            let Some(f) = s.free_of[v] else { continue };
            for axis in 0..3 {
                let j = 3 * f.get() + axis;
                let mut xp = x0.clone();
                xp[j] += h;
                let mut xm = x0.clone();
                xm[j] -= h;
                let (fp, fm) = (s.residual_at(&xp, &zero), s.residual_at(&xm, &zero));
                let fd: Vec<f64> = fp
                    .iter()
                    .zip(&fm)
                    .map(|(p, q)| -(p - q) / (2.0 * h))
                    .collect();
                cols.column(k, axis, &mut acc);
                let (mut rows, mut vals) = (Vec::new(), Vec::new());
                acc.drain(&mut rows, &mut vals);
                let mut analytic = vec![0.0; fd.len()];
                for (&r, &a) in rows.iter().zip(&vals) {
                    analytic[r as usize] = a;
                }
                let scale = fd.iter().fold(0.0f64, |m, x| m.max(x.abs()));
                let err = fd
                    .iter()
                    .zip(&analytic)
                    .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
                worst = worst.max(err / scale);
            }
        }
        assert!(worst < 1e-5, "largest relative column error {worst:.3e}");
    }
}
