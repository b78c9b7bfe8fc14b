//! [`DeformationSession`]: built once per (mesh, features, anchors, options).

use super::anderson::Anderson;
use super::factor::{Factor, Solve3Scratch};
use super::{
    Attachment, ConstraintKind, DeformError, DeformOptions, Domain, Frame, FrameStats, WarmStart,
};
use crate::geom::{norm, normalize_or, scale, sub};
use crate::laplacian::cotan::{apply, cotan_laplacian};
use crate::laplacian::dual::{DualLaplacian, three_colourable};
use crate::laplacian::topology::vertex_components;
use crate::laplacian::uniform_rows;
use crate::mesh::Mesh;
use crate::mesh::weld::Weld;
use serde::Serialize;
use sprs::CsMat;
use std::sync::Arc;
use std::time::Instant;

/// What was built, for clients and logs. Counts refer to the uploaded mesh
/// unless named otherwise.
#[derive(Debug, Clone, Serialize)]
pub struct SessionSummary {
    /// Vertices uploaded.
    pub uploaded_vertices: usize,
    /// Vertices after welding seam copies (referenced vertices only).
    pub welded_vertices: usize,
    /// Vertices that take part in the solve (components with features).
    pub solve_vertices: usize,
    /// Triangles uploaded.
    pub triangles: usize,
    /// Connected components of the welded mesh.
    pub components: usize,
    /// Components without any feature, held at rest, as vertex counts.
    pub held_components: Vec<usize>,
    /// Number of feature vertices.
    pub features: usize,
    /// Number of anchor vertices used.
    pub anchors: usize,
    /// Non-zeros of the Cholesky factor.
    pub factor_nnz: usize,
    /// Bytes of the factor.
    pub factor_bytes: usize,
    /// Approximate bytes held by the whole session.
    pub session_bytes: usize,
    /// Zero-area triangles whose contributions were dropped.
    pub degenerate_triangles: usize,
    /// Triangles that collapsed when seam copies were welded.
    pub collapsed_triangles: usize,
    /// Boundary edges of the solve mesh.
    pub boundary_edges: usize,
    /// Non-manifold (or inconsistently oriented) edges, treated as boundary.
    pub nonmanifold_edges: usize,
    /// Shape rows treated as boundary rows.
    pub boundary_rows: usize,
    /// Whether the mesh is 3-colourable (regulariser forced on).
    pub three_colourable: bool,
    /// Regulariser weight actually used.
    pub regularizer: f64,
    /// Absolute tolerance on the vertex move, mesh units.
    pub tolerance: f64,
    /// Bounding-box diagonal of the solve mesh, mesh units.
    pub diagonal: f64,
    /// Measured contraction rate ρ of the plain iteration (0 when not
    /// measured): frames stop when both the last step and 2ρ/(1−ρ) times it
    /// are under the tolerance.
    pub contraction_rate: f64,
    /// Build time breakdown, milliseconds.
    pub timings: BuildTimings,
}

/// Milliseconds spent in each build stage.
#[derive(Debug, Clone, Copy, Serialize, Default)]
pub struct BuildTimings {
    /// Welding and component analysis.
    pub weld_ms: f64,
    /// Operator construction.
    pub operators_ms: f64,
    /// Normal-matrix assembly.
    pub assembly_ms: f64,
    /// Symbolic factorisation.
    pub symbolic_ms: f64,
    /// Numeric factorisation.
    pub numeric_ms: f64,
    /// Measuring the iteration's contraction rate (twelve plain solves).
    pub contraction_ms: f64,
    /// Total.
    pub total_ms: f64,
}

/// The shape rows and how their targets follow the surface.
#[derive(Debug)]
enum Shape {
    Dual(DualLaplacian),
    Primal {
        rows: CsMat<f64>,
        rest: Vec<[f64; 3]>,
    },
}

impl Shape {
    fn rows(&self) -> &CsMat<f64> {
        match self {
            Shape::Dual(d) => &d.rows,
            Shape::Primal { rows, .. } => rows,
        }
    }
    fn rest(&self) -> &[[f64; 3]] {
        match self {
            Shape::Dual(d) => &d.rest,
            Shape::Primal { rest, .. } => rest,
        }
    }
}

/// A factored deformation system for one mesh and feature set.
///
/// Immutable after construction (`Send + Sync`); frames are solved with
/// [`DeformationSession::solve`] using a caller-owned [`Workspace`].
#[derive(Debug)]
pub struct DeformationSession {
    options: DeformOptions,
    /// Upload-order rest positions (for pass-through vertices).
    rest_upload: Vec<[f64; 3]>,
    /// Per upload vertex: solve index or `u32::MAX` (held at rest).
    solve_of_upload: Vec<u32>,
    /// Per upload vertex: offset from its welded representative (so rest is exact).
    seam_offset: Vec<[f32; 3]>,
    /// Centroid subtracted from the solve mesh.
    centre: [f64; 3],
    /// Centred rest positions of the solve mesh.
    v0: Vec<[f64; 3]>,
    triangles: Vec<[u32; 3]>,
    shape: Shape,
    /// Handles in feature order: up to three solve vertices with
    /// barycentric weights (a vertex handle is `[s, s, s]`, `[1, 0, 0]`; in
    /// hard mode every handle is a vertex handle).
    handles: Vec<Handle>,
    /// Per solve vertex: free-unknown index, or `u32::MAX` for a hard handle.
    free_of: Vec<u32>,
    n_free: usize,
    /// `−Σ_blocks G_Fᵀ G_K` columns per handle (hard mode): (free row, coef).
    coupling: Vec<Vec<(u32, f64)>>,
    /// Constant right-hand side (regulariser, anchors), free × 3.
    const_rhs: Vec<[f64; 3]>,
    factor: Factor,
    /// When the factor is stored in f32: the pieces of `M` that the f64
    /// residual `b − M x` is computed from, row block by row block.
    residual: Option<ResidualTerms>,
    tolerance: f64,
    /// Contraction rate of the plain iteration map, measured at build
    /// (0 when unknown): the stopping test's bound on the distance to the
    /// fixed point.
    contraction: f64,
    summary: SessionSummary,
}

/// What `b − M x` needs beyond the shape rows: `M = GᵀG + εL_uᵀL_u +
/// w_h²S_HᵀS_H + w_a²S_AᵀS_A`, so `b − M x = Gᵀ(δ − G v) + εL_uᵀ(L_u v₀ −
/// L_u v) + w_h²(c − v_H) + w_a²(v₀ − v)_A` at the full state `v` (hard
/// handles sit at their targets inside `v`, which accounts for the
/// coupling). Computing it this way costs one extra gather per row of the
/// passes the right-hand side makes anyway, instead of a product with `M`.
#[derive(Debug)]
struct ResidualTerms {
    /// The shape rows `G`, packed.
    shape: PackedRows,
    /// `(L_u, ε, L_u v₀)` when the regulariser is on.
    regularizer: Option<(PackedRows, f64, Vec<[f64; 3]>)>,
    /// Anchor solve indices and `w_a²`.
    anchors: Vec<u32>,
    anchor_w2: f64,
}

/// Per-thread scratch for solving frames; reuse it across frames.
#[derive(Debug, Default)]
pub struct Workspace {
    scratch: Solve3Scratch,
    frame_rhs: Vec<[f64; 3]>,
    b: Vec<[f64; 3]>,
    targets: Vec<[f64; 3]>,
    centroids: Vec<[f64; 3]>,
    full: Vec<[f64; 3]>,
    x: Vec<f64>,
    g: Vec<f64>,
    f: Vec<f64>,
    next: Vec<f64>,
    anderson: Option<Anderson>,
    motion: Motion,
    /// The low-rank correction for the current frame's missing handles,
    /// kept while the next frames miss the same ones.
    missing: Option<MissingCorrection>,
}

impl Workspace {
    /// Bytes held beyond the per-frame vectors (the missing-point
    /// correction), for memory accounting.
    pub fn extra_bytes(&self) -> usize {
        self.missing.as_ref().map_or(0, MissingCorrection::bytes)
    }
}

/// Recent frame-to-frame motion of one stream: pairs of target changes and
/// converged-state changes. A new frame's start point extrapolates along
/// them (`x₀ = V_prev + Σ γ_k ΔV_k` with `ΔC ≈ Σ γ_k ΔC_k`), a secant
/// estimate of the response to the new targets; the iteration then only
/// removes what the extrapolation missed.
#[derive(Debug, Default)]
struct Motion {
    last_state: Option<Arc<Vec<[f64; 3]>>>,
    last_c: Vec<[f64; 3]>,
    dc: std::collections::VecDeque<Vec<f64>>,
    dv: std::collections::VecDeque<Vec<f64>>,
}

impl Motion {
    const MEMORY: usize = 4;

    /// Least-squares coefficients of `dc` on the stored target changes, when
    /// they explain most of it.
    fn fit(&self, dc: &[f64]) -> Option<Vec<f64>> {
        let m = self.dc.len();
        if m == 0 {
            return None;
        }
        let mut a = nalgebra::DMatrix::<f64>::zeros(m, m);
        let mut b = nalgebra::DVector::<f64>::zeros(m);
        for i in 0..m {
            for j in i..m {
                let v: f64 = self.dc[i].iter().zip(&self.dc[j]).map(|(x, y)| x * y).sum();
                a[(i, j)] = v;
                a[(j, i)] = v;
            }
            b[i] = self.dc[i].iter().zip(dc).map(|(x, y)| x * y).sum();
        }
        let tr: f64 = (0..m).map(|i| a[(i, i)]).sum();
        if !(tr > 0.0) {
            return None;
        }
        for i in 0..m {
            a[(i, i)] += 1e-9 * tr / m as f64;
        }
        let g = a.cholesky()?.solve(&b);
        let total: f64 = dc.iter().map(|x| x * x).sum();
        let mut res = dc.to_vec();
        for i in 0..m {
            for (r, d) in res.iter_mut().zip(&self.dc[i]) {
                *r -= g[i] * d;
            }
        }
        let left: f64 = res.iter().map(|x| x * x).sum();
        (g.iter().all(|x| x.is_finite()) && left < 0.25 * total)
            .then(|| g.iter().copied().collect())
    }
}

/// Upper triangle (CSC) of `Σ_b w_b G_bᵀG_b + diag(diag_add)` over the free
/// columns, by a sparse Gram product with a dense accumulator per column;
/// for each constrained column in `constrained`, its coupling
/// `Σ_b w_b G_b,Fᵀ g_b,k` as (free row, value).
fn assemble_normal(
    blocks: &[(&CsMat<f64>, f64)],
    free_of: &[u32],
    n_free: usize,
    diag_add: &[f64],
    constrained: &[u32],
    coupling: &mut [Vec<(u32, f64)>],
) -> CsMat<f64> {
    let transposes: Vec<CsMat<f64>> = blocks
        .iter()
        .map(|(g, _)| g.transpose_view().to_csr())
        .collect();
    let mut acc = vec![0.0f64; n_free];
    let mut mark = vec![u32::MAX; n_free];
    let mut list: Vec<u32> = Vec::with_capacity(64);
    let mut indptr = Vec::with_capacity(n_free + 1);
    let nnz_guess: usize = blocks.iter().map(|(g, _)| g.nnz()).sum::<usize>() * 2 + n_free;
    let mut indices = Vec::with_capacity(nnz_guess);
    let mut data = Vec::with_capacity(nnz_guess);
    indptr.push(0);
    let column = |s: usize,
                  limit: u32,
                  stamp: u32,
                  list: &mut Vec<u32>,
                  acc: &mut [f64],
                  mark: &mut [u32]| {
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
                    let fi = free_of[i];
                    if fi == u32::MAX || fi > limit {
                        continue;
                    }
                    if mark[fi as usize] != stamp {
                        mark[fi as usize] = stamp;
                        acc[fi as usize] = 0.0;
                        list.push(fi);
                    }
                    acc[fi as usize] += w * g_rs * g_ri;
                }
            }
        }
        list.sort_unstable();
    };
    for (s, &fj) in free_of.iter().enumerate() {
        if fj == u32::MAX {
            continue;
        }
        column(s, fj, fj, &mut list, &mut acc, &mut mark);
        if mark[fj as usize] != fj {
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
        mark.iter_mut().for_each(|m| *m = u32::MAX);
        column(
            s as usize,
            u32::MAX - 1,
            n_free as u32 + k as u32,
            &mut list,
            &mut acc,
            &mut mark,
        );
        coupling[k] = list.iter().map(|&i| (i, acc[i as usize])).collect();
    }
    CsMat::new_csc((n_free, n_free), indptr, indices, data)
}

/// Rows of a sparse operator (CSR) with u32 indices, for the per-iteration
/// residual passes: half the index bytes of sprs's `usize` storage.
#[derive(Debug)]
struct PackedRows {
    ptr: Vec<u32>,
    idx: Vec<u32>,
    val: Vec<f64>,
}

impl PackedRows {
    /// Packs CSR `rows` (at most `u32::MAX` non-zeros: meshes are limited
    /// far below that).
    fn new(rows: &CsMat<f64>) -> PackedRows {
        let csr;
        let rows = if rows.is_csr() {
            rows
        } else {
            csr = rows.to_csr();
            &csr
        };
        PackedRows {
            ptr: rows
                .indptr()
                .raw_storage()
                .iter()
                .map(|&p| p as u32)
                .collect(),
            idx: rows.indices().iter().map(|&i| i as u32).collect(),
            val: rows.data().to_vec(),
        }
    }

    fn bytes(&self) -> usize {
        self.ptr.len() * 4 + self.idx.len() * 4 + self.val.len() * 8
    }

    /// `w Gᵀ(t − G v)` added into `out` over free columns: one pass over
    /// the rows, gathering `v` (the full state) and scattering into the free
    /// unknowns (`free_of = None`: all free, identity numbering).
    fn add_gt_residual(
        &self,
        t: &[[f64; 3]],
        w: f64,
        v: &[[f64; 3]],
        free_of: Option<&[u32]>,
        out: &mut [[f64; 3]],
    ) {
        for (row, tr) in self.ptr.windows(2).zip(t) {
            let (lo, hi) = (row[0] as usize, row[1] as usize);
            let (ri, rv) = (&self.idx[lo..hi], &self.val[lo..hi]);
            let mut s = *tr;
            for (&i, &g) in ri.iter().zip(rv) {
                let p = v[i as usize];
                s[0] -= g * p[0];
                s[1] -= g * p[1];
                s[2] -= g * p[2];
            }
            for (&i, &g) in ri.iter().zip(rv) {
                let c = match free_of {
                    None => i as usize,
                    Some(map) => match map[i as usize] {
                        u32::MAX => continue,
                        f => f as usize,
                    },
                };
                let g = w * g;
                let o = &mut out[c];
                o[0] += g * s[0];
                o[1] += g * s[1];
                o[2] += g * s[2];
            }
        }
    }
}

/// `Gᵀ b` added into `out` over free columns (`free_of = None`: all free,
/// identity numbering).
fn add_gt_b(
    rows: &CsMat<f64>,
    b: &[[f64; 3]],
    w: f64,
    free_of: Option<&[u32]>,
    out: &mut [[f64; 3]],
) {
    let indptr = rows.indptr();
    let ptr = indptr.raw_storage();
    let (idx, val) = (rows.indices(), rows.data());
    for (r, br) in b.iter().enumerate().take(rows.rows()) {
        for k in ptr[r]..ptr[r + 1] {
            let c = match free_of {
                None => idx[k],
                Some(map) => {
                    let f = map[idx[k]];
                    if f == u32::MAX {
                        continue;
                    }
                    f as usize
                }
            };
            let s = w * val[k];
            let o = &mut out[c];
            o[0] += s * br[0];
            o[1] += s * br[1];
            o[2] += s * br[2];
        }
    }
}

/// Whether handle `k` is missing in the workspace's current frame.
fn is_missing_k(ws: &Workspace, k: usize) -> bool {
    ws.missing.as_ref().is_some_and(|m| m.is_missing(k))
}

/// One handle in solve indices: `Σ_j w_j v[v_j]`, the weights summing to 1.
#[derive(Debug, Clone, Copy)]
struct Handle {
    v: [u32; 3],
    w: [f64; 3],
}

impl Handle {
    /// The handle's point in the solve state `p`.
    fn at(&self, p: &[[f64; 3]]) -> [f64; 3] {
        let mut out = [0.0; 3];
        for j in 0..3 {
            if self.w[j] != 0.0 {
                let q = p[self.v[j] as usize];
                for a in 0..3 {
                    out[a] += self.w[j] * q[a];
                }
            }
        }
        out
    }
}

/// The soft handle rows `S_H` (handles × solve vertices, CSR): row `k`
/// holds handle `k`'s barycentric weights.
fn handle_rows(handles: &[Handle], ns: usize) -> CsMat<f64> {
    let mut tri = sprs::TriMat::new((handles.len(), ns));
    for (k, h) in handles.iter().enumerate() {
        for j in 0..3 {
            if h.w[j] != 0.0 {
                tri.add_triplet(k, h.v[j] as usize, h.w[j]);
            }
        }
    }
    tri.to_csr()
}

/// The Woodbury correction for a frame in which the soft handles
/// `handles` are missing: `Z = M̃⁻¹U` (one column per missing handle, `U`'s
/// column the handle's weights over the free unknowns) and the Cholesky
/// factor of `C = w⁻²I − UᵀZ`. Applying it to `y = M̃⁻¹r` gives `(M̃ −
/// w²UUᵀ)⁻¹r = y + Z C⁻¹ (Uᵀy)`, the solve of the system without those
/// rows. The three coordinates share the matrix, so `Z` is scalar.
#[derive(Debug)]
struct MissingCorrection {
    /// Missing handle positions, ascending.
    handles: Vec<u32>,
    /// `U`'s columns: (free index, weight) per missing handle.
    u: Vec<Vec<(u32, f64)>>,
    /// `Z`, column-major, `handles.len()` columns of `n_free`.
    z: Vec<f64>,
    n_free: usize,
    chol: nalgebra::Cholesky<f64, nalgebra::Dyn>,
}

impl MissingCorrection {
    fn is_missing(&self, k: usize) -> bool {
        self.handles.binary_search(&(k as u32)).is_ok()
    }

    fn bytes(&self) -> usize {
        self.z.len() * 8 + self.handles.len() * self.handles.len() * 8
    }

    /// `y ← y + Z C⁻¹ Uᵀ y`, for the three coordinates at once.
    fn apply(&self, y: &mut [[f64; 3]]) {
        let k = self.handles.len();
        let mut t = nalgebra::DMatrix::<f64>::zeros(k, 3);
        for (a, col) in self.u.iter().enumerate() {
            for &(f, w) in col {
                for c in 0..3 {
                    t[(a, c)] += w * y[f as usize][c];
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

/// Largest `Z` a missing-point correction may hold (bytes).
const MAX_CORRECTION_BYTES: usize = 256 << 20;

impl DeformationSession {
    /// The correction for the missing handles `handles` (soft mode):
    /// `⌈k/3⌉` three-column solves with the session's factor.
    fn missing_correction(
        &self,
        handles: Vec<u32>,
        scratch: &mut Solve3Scratch,
    ) -> Result<MissingCorrection, DeformError> {
        let k = handles.len();
        let n = self.n_free;
        if k >= self.handles.len() || k.saturating_mul(n).saturating_mul(8) > MAX_CORRECTION_BYTES {
            return Err(DeformError::TooFewPresent {
                present: self.handles.len() - k,
                total: self.handles.len(),
            });
        }
        let u: Vec<Vec<(u32, f64)>> = handles
            .iter()
            .map(|&h| {
                let h = self.handles[h as usize];
                (0..3)
                    .filter(|&j| h.w[j] != 0.0)
                    .map(|j| (self.free_of[h.v[j] as usize], h.w[j]))
                    .collect()
            })
            .collect();
        let mut z = vec![0.0; k * n];
        let mut rhs = vec![[0.0f64; 3]; n];
        for (c0, cols) in u.chunks(3).enumerate() {
            rhs.iter_mut().for_each(|r| *r = [0.0; 3]);
            for (c, col) in cols.iter().enumerate() {
                for &(f, w) in col {
                    rhs[f as usize][c] += w;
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
        let wh2 = self.options.handle_weight * self.options.handle_weight;
        let mut cm = nalgebra::DMatrix::<f64>::zeros(k, k);
        for a in 0..k {
            for b in 0..k {
                let zb = &z[b * n..(b + 1) * n];
                let utz: f64 = u[a].iter().map(|&(f, w)| w * zb[f as usize]).sum();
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
            .ok_or(DeformError::TooFewPresent {
                present: self.handles.len() - k,
                total: self.handles.len(),
            })?;
        Ok(MissingCorrection {
            handles,
            u,
            z,
            n_free: n,
            chol,
        })
    }

    /// Builds and factors a session whose handles are the vertices
    /// `features`.
    ///
    /// `features` and `anchors` are upload-order vertex indices. Components
    /// of the welded mesh that hold no feature stay at rest.
    ///
    /// # Errors
    /// [`DeformError`] naming the field and index at fault, or
    /// [`DeformError::Factor`] when the system is singular.
    pub fn new(
        mesh: &Mesh,
        features: &[usize],
        anchors: &[usize],
        options: DeformOptions,
    ) -> Result<DeformationSession, DeformError> {
        let attachments: Vec<Attachment> =
            features.iter().map(|&v| Attachment::Vertex(v)).collect();
        Self::build(mesh, "features", &attachments, anchors, options)
    }

    /// Builds and factors a session whose handles are surface points
    /// (`attachments`, e.g. landmarks): vertices, or points inside triangles
    /// given by barycentric weights. Several handles may share a vertex with
    /// soft constraints; with hard constraints each handle is snapped to its
    /// heaviest vertex and they must be distinct.
    ///
    /// # Errors
    /// As [`DeformationSession::new`], naming `field`.
    pub fn with_attachments(
        mesh: &Mesh,
        field: &'static str,
        attachments: &[Attachment],
        anchors: &[usize],
        options: DeformOptions,
    ) -> Result<DeformationSession, DeformError> {
        Self::build(mesh, field, attachments, anchors, options)
    }

    fn build(
        mesh: &Mesh,
        field: &'static str,
        attachments: &[Attachment],
        anchors: &[usize],
        options: DeformOptions,
    ) -> Result<DeformationSession, DeformError> {
        let t_start = Instant::now();
        options.validate()?;
        mesh.validate(&crate::mesh::MeshLimits {
            max_vertices: usize::MAX,
            max_triangles: usize::MAX,
        })?;
        if attachments.is_empty() {
            return Err(DeformError::NoFeatures);
        }
        let n_up = mesh.positions.len();
        let diag_up = mesh.diagonal().max(f64::MIN_POSITIVE);
        let weld = Weld::new(mesh, options.weld_tolerance * diag_up);
        let hard = options.constraints == ConstraintKind::Hard;

        let weld_of =
            |field: &'static str, position: usize, index: usize| -> Result<u32, DeformError> {
                if index >= n_up {
                    return Err(DeformError::IndexOutOfRange {
                        field,
                        position,
                        index: index as u64,
                        vertex_count: n_up,
                    });
                }
                let w = weld.of_upload[index];
                if w == Weld::UNUSED {
                    return Err(DeformError::Unreferenced {
                        field,
                        position,
                        index,
                    });
                }
                Ok(w)
            };
        // Handles in weld indices, with their weights.
        let mut feat_w: Vec<([u32; 3], [f64; 3])> = Vec::with_capacity(attachments.len());
        let mut vertex_of_handle: Vec<Option<usize>> = Vec::with_capacity(attachments.len());
        for (position, a) in attachments.iter().enumerate() {
            match *a {
                Attachment::Vertex(v) => {
                    let w = weld_of(field, position, v)?;
                    feat_w.push(([w; 3], [1.0, 0.0, 0.0]));
                    vertex_of_handle.push(Some(v));
                }
                Attachment::Triangle { vertices, weights } => {
                    let sum: f64 = weights.iter().sum();
                    if weights.iter().any(|w| !(w.is_finite() && *w >= -1e-9))
                        || !((sum - 1.0).abs() < 1e-6)
                    {
                        return Err(DeformError::BadWeights { field, position });
                    }
                    let mut ws = [0u32; 3];
                    for k in 0..3 {
                        ws[k] = weld_of(field, position, vertices[k])?;
                    }
                    let weights = weights.map(|w| w.max(0.0) / sum);
                    if hard {
                        let k = (0..3)
                            .max_by(|&a, &b| weights[a].total_cmp(&weights[b]))
                            .unwrap_or(0);
                        feat_w.push(([ws[k]; 3], [1.0, 0.0, 0.0]));
                        vertex_of_handle.push(Some(vertices[k]));
                    } else {
                        feat_w.push((ws, weights));
                        vertex_of_handle.push(None);
                    }
                }
            }
        }
        // Vertex handles must be distinct where they are unknowns removed
        // (hard mode) or where the caller named vertices (`features`).
        let mut seen = std::collections::HashMap::new();
        for (position, (hw, vertex)) in feat_w.iter().zip(&vertex_of_handle).enumerate() {
            let Some(index) = *vertex else { continue };
            if !hard && field != "features" {
                continue;
            }
            if let Some(&(first, a)) = seen.get(&hw.0[0]) {
                return Err(DeformError::Duplicate {
                    field,
                    first,
                    second: position,
                    a,
                    b: index,
                });
            }
            seen.insert(hw.0[0], (position, index));
        }
        // anchors: distinct from the vertex handles and from each other
        let mut anchor_w = Vec::with_capacity(anchors.len());
        let mut seen_a = std::collections::HashMap::new();
        for (position, &index) in anchors.iter().enumerate() {
            let w = weld_of("anchors", position, index)?;
            if let Some(&(first, a)) = seen.get(&w).or_else(|| seen_a.get(&w)) {
                return Err(DeformError::Duplicate {
                    field: "anchors",
                    first,
                    second: position,
                    a,
                    b: index,
                });
            }
            seen_a.insert(w, (position, index));
            anchor_w.push(w);
        }

        // Components: those with a feature are solved, the rest stay at rest.
        let nw = weld.positions.len();
        let (comp, ncomp) = vertex_components(nw, &weld.triangles);
        let mut active = vec![false; ncomp];
        for (hw, ww) in &feat_w {
            for k in 0..3 {
                if ww[k] > 0.0 {
                    active[comp[hw[k] as usize] as usize] = true;
                }
            }
        }
        let mut comp_size = vec![0usize; ncomp];
        for &c in &comp {
            comp_size[c as usize] += 1;
        }
        let held: Vec<usize> = (0..ncomp)
            .filter(|&c| !active[c])
            .map(|c| comp_size[c])
            .collect();
        let mut solve_of_weld = vec![u32::MAX; nw];
        let mut solve_pos = Vec::new();
        for w in 0..nw {
            if active[comp[w] as usize] {
                solve_of_weld[w] = solve_pos.len() as u32;
                solve_pos.push(weld.positions[w]);
            }
        }
        let triangles: Vec<[u32; 3]> = weld
            .triangles
            .iter()
            .filter(|t| active[comp[t[0] as usize] as usize])
            .map(|t| t.map(|w| solve_of_weld[w as usize]))
            .collect();
        let ns = solve_pos.len();
        let (lo, hi) = crate::mesh::bounds(&solve_pos);
        let diagonal = norm(sub(hi, lo)).max(f64::MIN_POSITIVE);
        let centre = {
            let mut c = [0.0; 3];
            for p in &solve_pos {
                for k in 0..3 {
                    c[k] += p[k];
                }
            }
            scale(c, 1.0 / ns.max(1) as f64)
        };
        let v0: Vec<[f64; 3]> = solve_pos.iter().map(|p| sub(*p, centre)).collect();
        let mut solve_of_upload = vec![u32::MAX; n_up];
        let mut seam_offset = vec![[0.0f32; 3]; n_up];
        for i in 0..n_up {
            let w = weld.of_upload[i];
            if w != Weld::UNUSED && solve_of_weld[w as usize] != u32::MAX {
                solve_of_upload[i] = solve_of_weld[w as usize];
                let rep = weld.positions[w as usize];
                seam_offset[i] = sub(mesh.positions[i], rep).map(|x| x as f32);
            }
        }
        let handles: Vec<Handle> = feat_w
            .iter()
            .map(|(hw, ww)| Handle {
                // a triangle's corners share its component, so all are solved
                v: hw.map(|w| solve_of_weld[w as usize]),
                w: *ww,
            })
            .collect();
        let anchors_s: Vec<u32> = anchor_w
            .iter()
            .map(|&w| solve_of_weld[w as usize])
            .filter(|&s| s != u32::MAX)
            .collect();
        let weld_ms = t_start.elapsed().as_secs_f64() * 1e3;

        // Operators.
        let t_ops = Instant::now();
        let shape = match options.domain {
            Domain::Dual => Shape::Dual(DualLaplacian::new(&v0, &triangles, options.boundary)),
            Domain::Primal => {
                let l = cotan_laplacian(&v0, &triangles, options.cotan_clamp);
                let rest = apply(&l.matrix, &v0);
                Shape::Primal {
                    rows: l.matrix,
                    rest,
                }
            }
        };
        let primal_adjacency;
        let adjacency = match &shape {
            Shape::Dual(d) => &d.adjacency,
            Shape::Primal { .. } => {
                primal_adjacency = crate::laplacian::topology::FaceAdjacency::new(&triangles);
                &primal_adjacency
            }
        };
        let adjacency_counts = (adjacency.boundary_edges, adjacency.nonmanifold_edges);
        let degenerate = triangles
            .iter()
            .filter(|t| crate::laplacian::is_degenerate(t.map(|i| v0[i as usize])))
            .count();
        if !triangles.is_empty() && degenerate == triangles.len() {
            return Err(DeformError::NoUsableTriangle(degenerate));
        }
        let colourable = three_colourable(ns, &triangles, adjacency);
        let regularizer = if colourable {
            options.regularizer.max(1e-6)
        } else {
            options.regularizer
        };
        let mut lu = if regularizer > 0.0 {
            Some(uniform_rows(ns, &triangles))
        } else {
            None
        };
        let operators_ms = t_ops.elapsed().as_secs_f64() * 1e3;

        // Assembly.
        let t_asm = Instant::now();
        let mut free_of = vec![0u32; ns];
        let mut handle_slot = vec![u32::MAX; ns];
        if hard {
            for (k, h) in handles.iter().enumerate() {
                handle_slot[h.v[0] as usize] = k as u32;
            }
        }
        let mut n_free = 0u32;
        for s in 0..ns {
            if hard && handle_slot[s] != u32::MAX {
                free_of[s] = u32::MAX;
            } else {
                free_of[s] = n_free;
                n_free += 1;
            }
        }
        let n_free = n_free as usize;
        let mut const_rhs = vec![[0.0; 3]; n_free];
        let mut diag_add = vec![0.0f64; n_free];
        let mut blocks: Vec<(&CsMat<f64>, f64)> = vec![(shape.rows(), 1.0)];
        if let Some(lu) = &lu {
            blocks.push((lu, regularizer));
            let luv0 = apply(lu, &v0);
            add_gt_b(lu, &luv0, regularizer, Some(&free_of), &mut const_rhs);
        }
        let wh2 = options.handle_weight * options.handle_weight;
        let handle_rows = (!hard).then(|| handle_rows(&handles, ns));
        if let Some(rows) = &handle_rows {
            blocks.push((rows, wh2));
        }
        let wa = options.anchor_weight.unwrap_or(options.handle_weight);
        for &a in &anchors_s {
            let f = free_of[a as usize];
            if f != u32::MAX {
                diag_add[f as usize] += wa * wa;
                let r = &mut const_rhs[f as usize];
                for k in 0..3 {
                    r[k] += wa * wa * v0[a as usize][k];
                }
            }
        }
        let mut coupling = vec![Vec::new(); handles.len()];
        let upper = assemble_normal(
            &blocks,
            &free_of,
            n_free,
            &diag_add,
            &if hard {
                handles.iter().map(|h| h.v[0]).collect::<Vec<u32>>()
            } else {
                Vec::new()
            },
            &mut coupling,
        );
        drop(blocks);
        let assembly_ms = t_asm.elapsed().as_secs_f64() * 1e3;

        let mut factor = match options.ordering {
            super::Ordering::Amd => Factor::within(&upper, None, options.max_factor_bytes)?,
            super::Ordering::NestedDissection => {
                let coords: Vec<[f64; 3]> = free_of
                    .iter()
                    .zip(&v0)
                    .filter(|(f, _)| **f != u32::MAX)
                    .map(|(_, p)| *p)
                    .collect();
                Factor::within(
                    &upper,
                    Some(&super::ordering::nested_dissection(&upper, &coords)),
                    options.max_factor_bytes,
                )?
            }
        };
        drop(upper);
        let single = options.factor_precision == super::FactorPrecision::Single;
        let residual = (single && factor.into_single()).then(|| ResidualTerms {
            shape: PackedRows::new(shape.rows()),
            regularizer: lu.take().map(|l| {
                let t = apply(&l, &v0);
                (PackedRows::new(&l), regularizer, t)
            }),
            anchors: anchors_s.clone(),
            anchor_w2: wa * wa,
        });
        let tolerance = options.tolerance * diagonal;
        let (boundary_edges, nonmanifold_edges) = adjacency_counts;
        let boundary_rows = match &shape {
            Shape::Dual(d) => d.boundary_rows,
            Shape::Primal { .. } => 0,
        };
        let shape_bytes =
            shape.rows().nnz() * 16 + shape.rest().len() * 24 + shape.rows().rows() * 40;
        let session_bytes = factor.bytes()
            + residual.as_ref().map_or(0, |r| {
                r.anchors.len() * 4
                    + r.shape.bytes()
                    + r.regularizer
                        .as_ref()
                        .map_or(0, |(l, _, t)| l.bytes() + t.len() * 24)
            })
            + shape_bytes
            + n_up * (24 + 4 + 12)
            + ns * (24 + 8 + 4)
            + triangles.len() * 12
            + n_free * 24
            + coupling.iter().map(|c| c.len() * 16).sum::<usize>();
        let summary = SessionSummary {
            uploaded_vertices: n_up,
            welded_vertices: nw,
            solve_vertices: ns,
            triangles: mesh.triangles.len(),
            components: ncomp,
            held_components: held,
            features: attachments.len(),
            anchors: anchors_s.len(),
            factor_nnz: factor.nnz(),
            factor_bytes: factor.bytes(),
            session_bytes,
            degenerate_triangles: degenerate,
            collapsed_triangles: weld.collapsed_triangles,
            boundary_edges,
            nonmanifold_edges,
            boundary_rows,
            three_colourable: colourable,
            regularizer,
            tolerance,
            diagonal,
            contraction_rate: 0.0,
            timings: BuildTimings {
                weld_ms,
                operators_ms,
                assembly_ms,
                symbolic_ms: factor.symbolic_ms,
                numeric_ms: factor.numeric_ms,
                contraction_ms: 0.0,
                total_ms: t_start.elapsed().as_secs_f64() * 1e3,
            },
        };
        let mut session = DeformationSession {
            options,
            rest_upload: mesh.positions.clone(),
            solve_of_upload,
            seam_offset,
            centre,
            v0,
            triangles,
            shape,
            handles,
            free_of,
            n_free,
            coupling,
            const_rhs,
            factor,
            residual,
            tolerance,
            contraction: 0.0,
            summary,
        };
        let t_rate = Instant::now();
        session.contraction = session.measure_contraction();
        session.summary.contraction_rate = session.contraction;
        let rate_ms = t_rate.elapsed().as_secs_f64() * 1e3;
        session.summary.timings.contraction_ms = rate_ms;
        session.summary.timings.total_ms += rate_ms;
        Ok(session)
    }

    /// Measures the contraction rate of the plain iteration map Φ: a probe
    /// frame (every handle moved by 2 % of the diagonal, a tilt of the
    /// handle layout plus a deterministic scatter) is iterated without
    /// acceleration, and the rate is the mean residual ratio of the last
    /// four of twelve steps, when the fast modes have died out. Costs twelve
    /// solves at build.
    fn measure_contraction(&self) -> f64 {
        const STEPS: usize = 12;
        let d = 0.02 * self.summary.diagonal;
        let rest: Vec<[f64; 3]> = self.handles.iter().map(|h| h.at(&self.v0)).collect();
        let r = rest
            .iter()
            .map(|p| norm(*p))
            .fold(0.0, f64::max)
            .max(f64::MIN_POSITIVE);
        let probe: Vec<[f64; 3]> = rest
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let s = k as f64;
                [
                    d * (0.5 * (1.7 * s).sin()),
                    d * (p[0] / r + 0.5 * (2.3 * s).cos()),
                    d * 0.3 * (0.9 * s).sin(),
                ]
            })
            .collect();
        let mut ws = Workspace::default();
        let mut residuals = Vec::with_capacity(STEPS);
        if self
            .solve_inner(&probe, None, None, &mut ws, Some((&mut residuals, STEPS)))
            .is_err()
            || residuals.len() < STEPS
        {
            return 0.0;
        }
        let (a, b) = (residuals[STEPS - 5], residuals[STEPS - 1]);
        if !(a > 0.0 && b.is_finite()) {
            return 0.0;
        }
        if b == 0.0 {
            return 0.0;
        }
        (b / a).powf(0.25).min(0.995)
    }

    /// What was built.
    pub fn summary(&self) -> &SessionSummary {
        &self.summary
    }

    /// The factored normal matrix (for benchmarks).
    pub fn factor(&self) -> &Factor {
        &self.factor
    }

    /// The options in force.
    pub fn options(&self) -> &DeformOptions {
        &self.options
    }

    /// Number of features (handles).
    pub fn feature_count(&self) -> usize {
        self.handles.len()
    }

    /// Rest positions of the features in upload units (not centred).
    pub fn feature_rest(&self) -> Vec<[f64; 3]> {
        self.handles
            .iter()
            .map(|h| crate::geom::add(h.at(&self.v0), self.centre))
            .collect()
    }

    /// Rest positions in upload order, mesh units.
    pub fn rest_positions(&self) -> &[[f64; 3]] {
        &self.rest_upload
    }

    /// Absolute convergence tolerance, mesh units.
    pub fn tolerance(&self) -> f64 {
        self.tolerance
    }

    /// Evaluates the iteration map at the full solve state `ws.full` (free
    /// unknowns `x`, flattened row-major): writes the new free unknowns into
    /// `ws.g`. With an f32 factor `M̃` this is `x + M̃⁻¹(b − M x)`, whose
    /// fixed points are exactly those of `M⁻¹ b`.
    fn phi(&self, x: &[f64], handle_targets: &[[f64; 3]], ws: &mut Workspace) {
        let Workspace {
            scratch,
            frame_rhs,
            targets,
            centroids,
            full,
            g,
            b,
            missing,
            ..
        } = ws;
        let missing = missing.as_ref().filter(|m| !m.handles.is_empty());
        targets.resize(self.shape.rest().len(), [0.0; 3]);
        match &self.shape {
            Shape::Dual(d) => d.update_targets(full, &self.triangles, centroids, targets),
            Shape::Primal { rows, rest } => {
                let u = apply(rows, full);
                for (r, t) in targets.iter_mut().enumerate() {
                    let l = norm(rest[r]);
                    *t = if norm(u[r]) > 1e-300 {
                        scale(normalize_or(u[r], rest[r]), l)
                    } else {
                        rest[r]
                    };
                }
            }
        }
        let free_of = if self.n_free == self.v0.len() {
            None
        } else {
            Some(&self.free_of[..])
        };
        b.clear();
        match &self.residual {
            Some(terms) => {
                // b − M x, then x + M̃⁻¹(b − M x).
                b.resize(self.n_free, [0.0; 3]);
                terms.shape.add_gt_residual(targets, 1.0, full, free_of, b);
                if let Some((l, eps, lv0)) = &terms.regularizer {
                    l.add_gt_residual(lv0, *eps, full, free_of, b);
                }
                let mut pull = |s: u32, w2: f64, to: [f64; 3]| {
                    let f = self.free_of[s as usize];
                    if f != u32::MAX {
                        let (o, v) = (&mut b[f as usize], full[s as usize]);
                        for a in 0..3 {
                            o[a] += w2 * (to[a] - v[a]);
                        }
                    }
                };
                if self.options.constraints == ConstraintKind::Soft {
                    let wh2 = self.options.handle_weight * self.options.handle_weight;
                    for (k, (h, &c)) in self.handles.iter().zip(handle_targets).enumerate() {
                        if missing.as_ref().is_some_and(|m| m.is_missing(k)) {
                            continue;
                        }
                        let r = sub(c, h.at(full));
                        for j in 0..3 {
                            if h.w[j] != 0.0 {
                                pull(
                                    h.v[j],
                                    wh2 * h.w[j],
                                    crate::geom::add(full[h.v[j] as usize], r),
                                );
                            }
                        }
                    }
                }
                for &a in &terms.anchors {
                    pull(a, terms.anchor_w2, self.v0[a as usize]);
                }
                self.factor.solve3(b, scratch);
                if let Some(m) = missing {
                    m.apply(b);
                }
                g.clear();
                g.extend(b.iter().flatten().zip(x).map(|(d, x)| x + d));
            }
            None => {
                b.extend_from_slice(frame_rhs);
                add_gt_b(self.shape.rows(), targets, 1.0, free_of, b);
                self.factor.solve3(b, scratch);
                if let Some(m) = missing {
                    m.apply(b);
                }
                g.clear();
                g.extend(b.iter().flatten());
            }
        }
    }

    /// Writes free unknowns `x` (and handle targets in hard mode) into `full`.
    fn scatter(&self, x: &[f64], targets: &[[f64; 3]], full: &mut Vec<[f64; 3]>) {
        full.resize(self.v0.len(), [0.0; 3]);
        for (s, &f) in self.free_of.iter().enumerate() {
            if f != u32::MAX {
                let f = f as usize;
                full[s] = [x[3 * f], x[3 * f + 1], x[3 * f + 2]];
            }
        }
        if self.options.constraints == ConstraintKind::Hard {
            for (k, h) in self.handles.iter().enumerate() {
                full[h.v[0] as usize] = targets[k];
            }
        }
    }

    /// Solves one frame.
    ///
    /// `displacements` are per-feature 3D displacements from rest, mesh
    /// units, in feature order. `warm` starts from a previous frame's state
    /// (same stream); a zero-displacement frame always starts cold, so rest
    /// comes back exactly.
    ///
    /// # Errors
    /// [`DeformError::TargetCount`] or [`DeformError::NonFinite`].
    pub fn solve(
        &self,
        displacements: &[[f64; 3]],
        warm: Option<&WarmStart>,
        ws: &mut Workspace,
    ) -> Result<Frame, DeformError> {
        self.solve_masked(displacements, None, warm, ws)
    }

    /// Solves one frame in which only the handles with `present[k]` take
    /// part (`None`: all do). A missing handle has no influence at all: the
    /// answer is that of the system without its row, obtained from the one
    /// factor by a low-rank (Woodbury) correction `(M − w²UUᵀ)⁻¹ = M⁻¹ +
    /// Z(w⁻²I − UᵀZ)⁻¹Zᵀ`, `Z = M⁻¹U`, with `Z` and the small Cholesky
    /// factor cached in the workspace while the missing set stays the same.
    /// Its displacement is ignored.
    ///
    /// # Errors
    /// As [`DeformationSession::solve`]; [`DeformError::MissingHard`] with
    /// hard constraints, [`DeformError::TooFewPresent`] when the remaining
    /// handles leave the system singular.
    pub fn solve_masked(
        &self,
        displacements: &[[f64; 3]],
        present: Option<&[bool]>,
        warm: Option<&WarmStart>,
        ws: &mut Workspace,
    ) -> Result<Frame, DeformError> {
        self.solve_inner(displacements, present, warm, ws, None)
    }

    /// The solve; with `probe = Some((residuals, steps))` it runs exactly
    /// `steps` plain (unaccelerated) iterations and records each step's
    /// largest vertex move.
    fn solve_inner(
        &self,
        displacements: &[[f64; 3]],
        present: Option<&[bool]>,
        warm: Option<&WarmStart>,
        ws: &mut Workspace,
        mut probe: Option<(&mut Vec<f64>, usize)>,
    ) -> Result<Frame, DeformError> {
        let t0 = Instant::now();
        let missing_list: Vec<u32> = match present {
            Some(p) if p.len() != self.handles.len() => {
                return Err(DeformError::TargetCount {
                    field: "presence",
                    expected: self.handles.len(),
                    got: p.len(),
                });
            }
            Some(p) => (0..p.len() as u32).filter(|&k| !p[k as usize]).collect(),
            None => Vec::new(),
        };
        if !missing_list.is_empty() && self.options.constraints == ConstraintKind::Hard {
            return Err(DeformError::MissingHard);
        }
        let same_missing = ws
            .missing
            .as_ref()
            .map_or(missing_list.is_empty(), |m| m.handles == missing_list);
        if !same_missing {
            ws.missing = if missing_list.is_empty() {
                None
            } else {
                Some(self.missing_correction(missing_list, &mut ws.scratch)?)
            };
        }
        if displacements.len() != self.handles.len() {
            return Err(DeformError::TargetCount {
                field: "displacements",
                expected: self.handles.len(),
                got: displacements.len(),
            });
        }
        if let Some(index) = displacements
            .iter()
            .position(|d| d.iter().any(|x| !x.is_finite()))
        {
            return Err(DeformError::NonFinite {
                field: "displacements",
                index,
            });
        }
        let is_missing = |k: usize| is_missing_k(ws, k);
        let targets: Vec<[f64; 3]> = self
            .handles
            .iter()
            .zip(displacements)
            .enumerate()
            .map(|(k, (h, d))| {
                let rest = h.at(&self.v0);
                if is_missing(k) {
                    rest
                } else {
                    crate::geom::add(rest, *d)
                }
            })
            .collect();
        let n = self.n_free;
        // Frame right-hand side (the f64-factor path; the residual path
        // computes b − M x from the operator rows instead).
        if self.residual.is_none() {
            ws.frame_rhs.clear();
            ws.frame_rhs.extend_from_slice(&self.const_rhs);
            match self.options.constraints {
                ConstraintKind::Soft => {
                    let wh2 = self.options.handle_weight * self.options.handle_weight;
                    for (k, h) in self.handles.iter().enumerate() {
                        if ws.missing.as_ref().is_some_and(|m| m.is_missing(k)) {
                            continue;
                        }
                        for j in 0..3 {
                            if h.w[j] == 0.0 {
                                continue;
                            }
                            let r = &mut ws.frame_rhs[self.free_of[h.v[j] as usize] as usize];
                            for a in 0..3 {
                                r[a] += wh2 * h.w[j] * targets[k][a];
                            }
                        }
                    }
                }
                ConstraintKind::Hard => {
                    for (k, col) in self.coupling.iter().enumerate() {
                        for &(r, v) in col {
                            let o = &mut ws.frame_rhs[r as usize];
                            for a in 0..3 {
                                o[a] -= v * targets[k][a];
                            }
                        }
                    }
                }
            }
        }
        // Start point.
        let zero = displacements
            .iter()
            .enumerate()
            .all(|(k, d)| is_missing_k(ws, k) || d.iter().all(|&x| x == 0.0));
        let start: &[[f64; 3]] = match warm {
            Some(w) if !zero && w.state.len() == self.v0.len() => &w.state,
            _ => &self.v0,
        };
        ws.x.clear();
        ws.x.resize(3 * n, 0.0);
        for (s, &f) in self.free_of.iter().enumerate() {
            if f != u32::MAX {
                let f = f as usize;
                ws.x[3 * f..3 * f + 3].copy_from_slice(&start[s]);
            }
        }
        let chained = match (warm, &ws.motion.last_state) {
            (Some(w), Some(last)) => {
                same_missing
                    && Arc::ptr_eq(&w.state, last)
                    && ws.motion.last_c.len() == targets.len()
            }
            _ => false,
        };
        if !chained {
            ws.motion.dc.clear();
            ws.motion.dv.clear();
        }
        let dc: Vec<f64> = if chained {
            targets
                .iter()
                .zip(&ws.motion.last_c)
                .flat_map(|(a, b)| sub(*a, *b))
                .collect()
        } else {
            Vec::new()
        };
        if chained
            && !zero
            && let Some(gamma) = ws.motion.fit(&dc)
        {
            for (g, dv) in gamma.iter().zip(&ws.motion.dv) {
                if n == self.v0.len() {
                    // all vertices free: the unknowns are the solve vertices in order
                    ws.x.iter_mut().zip(dv).for_each(|(x, d)| *x += g * d);
                } else {
                    for (s, &f) in self.free_of.iter().enumerate() {
                        if f != u32::MAX {
                            for a in 0..3 {
                                ws.x[3 * f as usize + a] += g * dv[3 * s + a];
                            }
                        }
                    }
                }
            }
        }
        let mut aa = ws.anderson.take().unwrap_or_default();
        if aa.memory() != self.options.anderson_memory {
            aa = Anderson::new(self.options.anderson_memory);
        }
        if warm.is_some() && !zero && same_missing {
            aa.new_frame();
        } else {
            aa.reset();
        }
        let mut iterations = 0;
        let mut max_move;
        let mut distance;
        let mut converged = false;
        let mut x = std::mem::take(&mut ws.x);
        let mut full = std::mem::take(&mut ws.full);
        loop {
            self.scatter(&x, &targets, &mut full);
            ws.full = std::mem::take(&mut full);
            self.phi(&x, &targets, ws);
            full = std::mem::take(&mut ws.full);
            iterations += 1;
            ws.f.resize(3 * n, 0.0);
            max_move = 0.0f64;
            for i in 0..n {
                let d = [
                    ws.g[3 * i] - x[3 * i],
                    ws.g[3 * i + 1] - x[3 * i + 1],
                    ws.g[3 * i + 2] - x[3 * i + 2],
                ];
                ws.f[3 * i..3 * i + 3].copy_from_slice(&d);
                max_move = max_move.max(norm(d));
            }
            if let Some((residuals, steps)) = probe.as_mut() {
                residuals.push(max_move);
                if iterations >= *steps {
                    distance = f64::INFINITY;
                    break;
                }
                x.copy_from_slice(&ws.g);
                continue;
            }
            // The answer Φ(x) is within ρ/(1−ρ)·‖Φ(x) − x‖ of the fixed
            // point when Φ contracts at rate ρ (measured at build), so the
            // test bounds the distance to the fixed point, not only the
            // last step: the same input gives the same answer within the
            // tolerance whatever the start. The rate varies a little with
            // the frame, so the estimate carries a safety factor of 2.
            let rho = self.contraction;
            distance = if max_move == 0.0 {
                0.0
            } else if rho < 1.0 {
                2.0 * max_move * rho / (1.0 - rho)
            } else {
                f64::INFINITY
            };
            if max_move < self.tolerance && distance < self.tolerance {
                converged = true;
                break;
            }
            if iterations >= self.options.max_iterations {
                break;
            }
            aa.step(&ws.g, &ws.f, &mut ws.next);
            std::mem::swap(&mut x, &mut ws.next);
        }
        ws.anderson = Some(aa);
        // Result: Φ(x), the state the plain iteration would return.
        let g = std::mem::take(&mut ws.g);
        self.scatter(&g, &targets, &mut full);
        ws.g = g;
        ws.x = x;
        let max_feature_error = self
            .handles
            .iter()
            .zip(&targets)
            .enumerate()
            .filter(|(k, _)| !is_missing_k(ws, *k))
            .map(|(_, (h, t))| norm(sub(h.at(&full), *t)))
            .fold(0.0, f64::max);
        let positions = self.to_upload(&full);
        let state = Arc::new(full.clone());
        if chained && !zero {
            if ws.motion.dc.len() >= Motion::MEMORY {
                ws.motion.dc.pop_front();
                ws.motion.dv.pop_front();
            }
            let prev = ws
                .motion
                .last_state
                .as_deref()
                .map(|v| v.as_slice())
                .unwrap_or(&self.v0);
            ws.motion.dv.push_back(
                full.iter()
                    .zip(prev)
                    .flat_map(|(a, b)| sub(*a, *b))
                    .collect(),
            );
            ws.motion.dc.push_back(dc);
        }
        ws.motion.last_state = Some(state.clone());
        ws.motion.last_c = targets;
        ws.full = full;
        Ok(Frame {
            positions,
            stats: FrameStats {
                iterations,
                max_move,
                fixed_point_distance: distance,
                max_feature_error,
                converged,
                solve_ms: t0.elapsed().as_secs_f64() * 1e3,
            },
            warm: WarmStart { state },
        })
    }

    /// Maps centred solve positions to upload order (held vertices at rest).
    fn to_upload(&self, full: &[[f64; 3]]) -> Vec<[f64; 3]> {
        self.solve_of_upload
            .iter()
            .enumerate()
            .map(|(i, &s)| {
                if s == u32::MAX {
                    self.rest_upload[i]
                } else {
                    let o = self.seam_offset[i];
                    let p = full[s as usize];
                    [
                        p[0] + self.centre[0] + o[0] as f64,
                        p[1] + self.centre[1] + o[1] as f64,
                        p[2] + self.centre[2] + o[2] as f64,
                    ]
                }
            })
            .collect()
    }

    /// Faces of `positions` (upload order) whose normal turned by 90° or more
    /// against rest (spec §5.5: must be 0).
    pub fn flipped_faces(&self, positions: &[[f64; 3]]) -> usize {
        let mut rep = vec![0usize; self.v0.len()];
        for (i, &s) in self.solve_of_upload.iter().enumerate() {
            if s != u32::MAX {
                rep[s as usize] = i;
            }
        }
        self.triangles
            .iter()
            .filter(|t| {
                let a = t.map(|i| self.v0[i as usize]);
                let b = t.map(|i| positions[rep[i as usize]]);
                let n0 = crate::geom::cross(sub(a[1], a[0]), sub(a[2], a[0]));
                let n1 = crate::geom::cross(sub(b[1], b[0]), sub(b[2], b[0]));
                crate::geom::dot(n0, n1) <= 0.0 && norm(n0) > 0.0
            })
            .count()
    }
}
