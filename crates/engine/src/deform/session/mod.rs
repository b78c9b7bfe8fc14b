//! [`DeformationSession`]: built once per (mesh, features, anchors,
//! options), then solved per frame.
//!
//! * `build.rs`: the named build stages (operators, assembly, symbolic and
//!   numeric factorisation, contraction); `mesh_stage.rs` the first two
//!   (weld, components).
//! * `solve.rs`: a frame's solve (targets, residuals, warm start, missing
//!   handles); `iterate.rs` its fixed-point iteration; `workspace.rs` the
//!   [`Workspace`] it runs in.
//! * `missing.rs`: frames with missing handles (a low-rank correction).
//! * `rows.rs`: the sparse row blocks and the normal-matrix assembly.
//!
//! Index spaces are typed ([`crate::index`]): uploaded vertices
//! (`usize`), welded, solve vertices, free unknowns and handles.

mod build;
mod guard;
mod iterate;
mod mesh_stage;
mod missing;
mod response;
mod rows;
mod slow;
mod solve;
mod start;
mod workspace;

pub use workspace::Workspace;

use super::factor::Factor;
use super::{DeformOptions, Frame, WarmStart};
use crate::geom::{norm, sub};
use crate::index::{FreeUnknown, SolveVertex};
use crate::laplacian::dual::DualLaplacian;
use rows::ResidualTerms;
use serde::Serialize;
use sprs::CsMat;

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
    /// The plain map's rate, before the slow region's Newton block (equal
    /// to `contraction_rate` without one).
    pub plain_contraction_rate: f64,
    /// Vertices of the slow region whose Newton block each step applies (0:
    /// none).
    pub slow_region_vertices: usize,
    /// Handle coordinates whose measured response frames start from (3 per
    /// handle; 0: none, a dense handle set).
    pub response_columns: usize,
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
    /// Measuring the fixed point's response to each handle coordinate (a
    /// few plain solves each).
    pub response_ms: f64,
    /// Total.
    pub total_ms: f64,
}

/// The system a session solves, as plain arrays (see
/// [`DeformationSession::system_export`]); indices are solve vertices.
#[derive(Debug, Clone)]
pub struct SystemExport {
    /// Centred rest positions, mesh units.
    pub positions: Vec<[f64; 3]>,
    /// Triangles over `positions`.
    pub triangles: Vec<[u32; 3]>,
    /// Each feature's vertex, when it sits on one.
    pub features: Vec<Option<usize>>,
    /// Vertices held at rest.
    pub anchors: Vec<usize>,
    /// `w_a`, the anchors' weight (0 without anchors).
    pub anchor_weight: f64,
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
    /// Per upload vertex: its solve vertex (`None`: held at rest).
    solve_of_upload: Vec<Option<SolveVertex>>,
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
    /// Per solve vertex: its free unknown (`None`: a hard handle).
    free_of: Vec<Option<FreeUnknown>>,
    n_free: usize,
    /// `−Σ_blocks G_Fᵀ G_K` columns per handle (hard mode): (free row, coef).
    coupling: Vec<Vec<(FreeUnknown, f64)>>,
    /// Constant right-hand side (regulariser, anchors), free × 3.
    const_rhs: Vec<[f64; 3]>,
    factor: Factor,
    /// When the factor is stored in f32: the pieces of `M` that the f64
    /// residual `b − M x` is computed from, row block by row block.
    residual: Option<ResidualTerms>,
    /// The Newton block of the region where the plain map is slow
    /// (residual path only; `None` when the slow modes are not local).
    slow: Option<slow::SlowRegion>,
    /// The fixed point's measured response to each handle (sparse handle
    /// sets; `response.rs`), for start points.
    response: Option<response::Response>,
    tolerance: f64,
    /// Contraction rate of the plain iteration map, measured at build
    /// (0 when unknown): the stopping test's bound on the distance to the
    /// fixed point.
    contraction: f64,
    summary: SessionSummary,
}

/// One handle in solve vertices: `Σ_j w_j v[v_j]`, the weights summing to
/// 1 (a vertex handle is `[s, s, s]`, `[1, 0, 0]`).
#[derive(Debug, Clone, Copy)]
struct Handle {
    v: [SolveVertex; 3],
    w: [f64; 3],
}

impl Handle {
    /// The handle's point in the solve state `p`.
    fn at(&self, p: &[[f64; 3]]) -> [f64; 3] {
        let mut out = [0.0; 3];
        for j in 0..3 {
            if self.w[j] != 0.0 {
                let q = p[self.v[j].get()];
                for a in 0..3 {
                    out[a] += self.w[j] * q[a];
                }
            }
        }
        out
    }
}

impl DeformationSession {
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

    /// The solved system as plain arrays, for an outside implementation of
    /// the same method (the bench's NumPy reference): the centred rest
    /// positions of the solve vertices (mesh units), their triangles, each
    /// feature's solve vertex (`None` for a feature inside a triangle), the
    /// anchors' solve vertices and `w_a`.
    pub fn system_export(&self) -> SystemExport {
        SystemExport {
            positions: self.v0.clone(),
            triangles: self.triangles.clone(),
            features: self
                .handles
                .iter()
                .map(|h| (h.w[1] == 0.0 && h.w[2] == 0.0).then(|| h.v[0].get()))
                .collect(),
            anchors: self
                .residual
                .as_ref()
                .map(|r| r.anchors.iter().map(|a| a.get()).collect())
                .unwrap_or_default(),
            anchor_weight: self.residual.as_ref().map_or(0.0, |r| r.anchor_w2.sqrt()),
        }
    }

    /// The frame whose state is `warm` (a stream's last answer), or the rest
    /// mesh: what a frame answers when its own solve has nothing sane to
    /// give. Its stats say no solve ran (`settled: recovered`).
    pub(crate) fn frame_at(&self, warm: Option<&WarmStart>) -> Frame {
        let state = match warm {
            Some(w) if w.state.len() == self.v0.len() => w.state.clone(),
            _ => std::sync::Arc::new(self.v0.clone()),
        };
        Frame {
            positions: self.to_upload(&state),
            stats: crate::deform::FrameStats {
                iterations: 0,
                max_move: 0.0,
                fixed_point_distance: f64::INFINITY,
                max_feature_error: 0.0,
                converged: false,
                settled: crate::deform::Settled::Recovered,
                solve_ms: 0.0,
            },
            warm: WarmStart { state },
        }
    }

    /// Maps centred solve positions to upload order (held vertices at rest).
    pub(super) fn to_upload(&self, full: &[[f64; 3]]) -> Vec<[f64; 3]> {
        self.solve_of_upload
            .iter()
            .enumerate()
            .map(|(i, s)| match s {
                None => self.rest_upload[i],
                Some(s) => {
                    let o = self.seam_offset[i];
                    let p = full[s.get()];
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
        for (i, s) in self.solve_of_upload.iter().enumerate() {
            if let Some(s) = s {
                rep[s.get()] = i;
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
