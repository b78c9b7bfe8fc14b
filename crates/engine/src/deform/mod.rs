//! The session system: analyse once, solve many (spec §2.4–2.7).
//!
//! [`DeformationSession::new`] welds the mesh, finds the components that hold
//! features, builds the operators, assembles the normal matrix
//! `M = AᵀA = (L̃D)ᵀL̃D + w_h²S_HᵀS_H + w_a²S_AᵀS_A + εL_uᵀL_u` and factors it:
//! the only step that can fail on the matrix. [`DeformationSession::solve`]
//! then only assembles right-hand sides and runs triangular solves, so a
//! session is `Send + Sync` and many frames are solved at once on different
//! threads, each with its own [`Workspace`].
//!
//! Per frame, the rotation-invariant iteration `V ← Φ(V)` (solve with the
//! current coordinates, then re-orient every coordinate along the new
//! surface keeping its length) runs until the largest vertex move of one
//! step, `max_i ‖Φ(V)_i − V_i‖`, is below the tolerance. The iteration is a
//! fixed point, so it is accelerated with Anderson mixing (default memory 5),
//! and `iterations` counts every solve. The stopping test bounds the
//! distance to the fixed point: by the contraction rate alone, or, where
//! the Anderson history's secants explain most of the last residual, by
//! that explained part plus the rate's bound on the rest; the answer is
//! `Φ(V)` or Anderson's extrapolation from it, whichever has the smaller
//! bound. Either is within the tolerance of the fixed point, so answers do
//! not depend on the history that led to them.
//!
//! A solve is bound by the bytes of the factor it reads, so by default the
//! f64 factor is stored rounded to f32 (`factor_precision`), and `Φ` is
//! evaluated as `V + M̃⁻¹(b(V) − M V)`, the residual computed in f64 from
//! the operator rows (no product with `M`): the rounded factor only ever
//! solves for a correction, so the fixed point, the stopping test and the
//! answer are those of the f64 system. The triangular sweeps are our own
//! (module `sweeps`), about twice as fast as faer's generic solve for n×3.

pub mod anchors;
mod anderson;
pub mod factor;
pub(crate) mod ordering;
mod sequence;
mod session;
mod sweeps;

pub use sequence::solve_sequence;
pub use session::{DeformationSession, SessionSummary, SystemExport, Workspace};

use crate::laplacian::dual::BoundaryMode;
use crate::mesh::MeshError;
use serde::{Deserialize, Serialize};

/// Which Laplacian the shape rows use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Domain {
    /// Au et al.'s dual Laplacian on face centroids (default).
    #[default]
    Dual,
    /// The cotangent Laplacian on vertices (paper Eqs. 1–3), a slow fallback.
    Primal,
}

/// How handle targets are imposed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ConstraintKind {
    /// Least-squares rows of weight `handle_weight` (the paper's choice).
    #[default]
    Soft,
    /// Handles eliminated from the unknowns: features land exactly.
    Hard,
}

/// Fill-reducing ordering of the normal matrix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Ordering {
    /// faer's approximate minimum degree.
    #[default]
    Amd,
    /// Geometric nested dissection on the vertex positions.
    NestedDissection,
}

/// How the Cholesky factor's values are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FactorPrecision {
    /// Factored in f64, stored rounded to f32 and applied only to
    /// corrections from f64 residuals `b − M x` (default): every frame's
    /// answer is still the f64 fixed point, and a solve moves half the bytes.
    #[default]
    Single,
    /// Stored in f64 and applied directly (`x = M⁻¹ b`).
    Double,
}

/// Session options; every field has the spec's default.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeformOptions {
    /// Operator domain.
    pub domain: Domain,
    /// Treatment of faces with fewer than three neighbours (dual domain).
    pub boundary: BoundaryMode,
    /// Soft or hard handles.
    pub constraints: ConstraintKind,
    /// `w_h`, weight of soft handle rows (dimensionless, default 10).
    pub handle_weight: f64,
    /// Weight of anchor rows; `None` uses `handle_weight`.
    pub anchor_weight: Option<f64>,
    /// `ε`, weight of the displacement regulariser `εL_uᵀL_u` (default 1e-6;
    /// forced to at least 1e-6 on 3-colourable meshes).
    pub regularizer: f64,
    /// Convergence tolerance, as a fraction of the bounding-box diagonal
    /// (default 1e-5): both the largest vertex move of the last step and
    /// the estimated distance to the fixed point must fall below it.
    pub tolerance: f64,
    /// Where the iteration map does not contract near a frame's answer, the
    /// precision the frame settles for, as a fraction of the bounding-box
    /// diagonal (default 5e-4, at least `tolerance`). A fold has no stable
    /// fixed point: a mouth corner pushed into the lips makes the plain
    /// iteration circle its fixed point by a few thousandths of the
    /// diagonal, so no number of solves reaches `tolerance` there. Such a
    /// frame stops once its steps stay under this (its stats say
    /// `settled: "stalled"`); set it equal to `tolerance` for the strict rule.
    pub stall_tolerance: f64,
    /// Iteration cap per frame (default 40: a slowly contracting mesh, the ICT head with its separate parts, needs up to ~30 cold solves to come within the tolerance of the fixed point).
    pub max_iterations: usize,
    /// Weld tolerance as a fraction of the bounding-box diagonal (default
    /// 1e-6; 0 welds only identical positions).
    pub weld_tolerance: f64,
    /// Anderson memory (0 = plain fixed-point iteration; default 5).
    pub anderson_memory: usize,
    /// Clamp cotangents to `[−c, c]` in the primal domain (spec: 19.1).
    pub cotan_clamp: Option<f64>,
    /// Fill-reducing ordering for the factorisation.
    pub ordering: Ordering,
    /// Storage of the factor (f32 with f64 residual correction, or f64).
    pub factor_precision: FactorPrecision,
    /// Largest memory the numeric factorisation may take, bytes (`None`:
    /// unlimited); checked after the symbolic analysis. Set by the server
    /// from its session budget, not by clients.
    #[serde(skip)]
    pub max_factor_bytes: Option<usize>,
    /// Whether the build looks for a slow region and applies its Newton
    /// block each step (`session/slow.rs`; on by default, not a client
    /// setting: answers are the same fixed point either way). The bench
    /// turns it off to compare.
    #[serde(skip)]
    pub slow_region: bool,
    /// Whether the build measures the fixed point's response to each handle
    /// and frames start from it (`session/response.rs`; sparse handle sets
    /// only; on by default, not a client setting: answers are the same
    /// fixed point either way). The bench turns it off to compare.
    #[serde(skip)]
    pub start_response: bool,
}

impl Default for DeformOptions {
    fn default() -> Self {
        Self {
            domain: Domain::Dual,
            boundary: BoundaryMode::Fixed,
            constraints: ConstraintKind::Soft,
            handle_weight: 10.0,
            anchor_weight: None,
            regularizer: 1e-6,
            tolerance: 1e-5,
            stall_tolerance: 5e-4,
            max_iterations: 40,
            weld_tolerance: 1e-6,
            anderson_memory: 5,
            cotan_clamp: None,
            ordering: Ordering::Amd,
            factor_precision: FactorPrecision::Single,
            max_factor_bytes: None,
            slow_region: true,
            start_response: true,
        }
    }
}

impl DeformOptions {
    /// Checks ranges.
    ///
    /// # Errors
    /// [`DeformError::BadOption`] naming the field.
    pub fn validate(&self) -> Result<(), DeformError> {
        let bad =
            |field: &'static str, message: String| Err(DeformError::BadOption { field, message });
        if !(self.handle_weight.is_finite()
            && self.handle_weight > 0.0
            && self.handle_weight <= 1e6)
        {
            return bad(
                "handle_weight",
                format!("{} must be in (0, 1e6]", self.handle_weight),
            );
        }
        if let Some(w) = self.anchor_weight
            && !(w.is_finite() && w > 0.0 && w <= 1e6)
        {
            return bad("anchor_weight", format!("{w} must be in (0, 1e6]"));
        }
        if !(self.regularizer.is_finite() && (0.0..=1.0).contains(&self.regularizer)) {
            return bad(
                "regularizer",
                format!("{} must be in [0, 1]", self.regularizer),
            );
        }
        if !(self.tolerance.is_finite() && self.tolerance > 0.0 && self.tolerance <= 0.1) {
            return bad(
                "tolerance",
                format!("{} must be in (0, 0.1]", self.tolerance),
            );
        }
        if !(self.stall_tolerance.is_finite()
            && self.stall_tolerance >= self.tolerance
            && self.stall_tolerance <= 0.1)
        {
            return bad(
                "stall_tolerance",
                format!(
                    "{} must be in [tolerance, 0.1] (tolerance is {})",
                    self.stall_tolerance, self.tolerance
                ),
            );
        }
        if self.max_iterations == 0 || self.max_iterations > 1000 {
            return bad(
                "max_iterations",
                format!("{} must be in [1, 1000]", self.max_iterations),
            );
        }
        if !(self.weld_tolerance.is_finite() && (0.0..=0.01).contains(&self.weld_tolerance)) {
            return bad(
                "weld_tolerance",
                format!("{} must be in [0, 0.01]", self.weld_tolerance),
            );
        }
        if self.anderson_memory > 20 {
            return bad(
                "anderson_memory",
                format!("{} must be at most 20", self.anderson_memory),
            );
        }
        if let Some(c) = self.cotan_clamp
            && !(c.is_finite() && c > 0.0)
        {
            return bad("cotan_clamp", format!("{c} must be positive"));
        }
        Ok(())
    }
}

/// Errors of the deformation layer. All are the client's doing (422) except
/// [`DeformError::Mesh`]'s own mapping and a [`factor::FactorError::OutOfMemory`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeformError {
    /// The work was cancelled (its request went away).
    #[error(transparent)]
    Cancelled(#[from] crate::cancel::Cancelled),
    /// The mesh itself is invalid.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// A vertex index in `field` is out of range.
    #[error("{field}[{position}] = {index} is not a vertex of a {vertex_count}-vertex mesh")]
    IndexOutOfRange {
        /// "features" or "anchors"
        field: &'static str,
        /// position in the list
        position: usize,
        /// the index given
        index: u64,
        /// uploaded vertex count
        vertex_count: usize,
    },
    /// A feature or anchor names a vertex that no triangle uses.
    #[error("{field}[{position}] = {index} is a vertex that no triangle uses")]
    Unreferenced {
        /// "features" or "anchors"
        field: &'static str,
        /// position in the list
        position: usize,
        /// the index given
        index: usize,
    },
    /// Two features name the same vertex (possibly two seam copies of it).
    #[error(
        "{field}[{first}] and {field}[{second}] name the same surface vertex ({a} and {b}, welded together)"
    )]
    Duplicate {
        /// "features" or "anchors"
        field: &'static str,
        /// first position
        first: usize,
        /// second position
        second: usize,
        /// first index
        a: usize,
        /// second index
        b: usize,
    },
    /// No features at all.
    #[error("at least one feature vertex is needed")]
    NoFeatures,
    /// The normal matrix could not be factored.
    #[error(transparent)]
    Factor(#[from] factor::FactorError),
    /// An option is out of range.
    #[error("options.{field}: {message}")]
    BadOption {
        /// option name
        field: &'static str,
        /// what is wrong
        message: String,
    },
    /// A frame gave the wrong number of targets.
    #[error("{field} has {got} entries but the session has {expected} features")]
    TargetCount {
        /// field name
        field: &'static str,
        /// features in the session
        expected: usize,
        /// entries given
        got: usize,
    },
    /// A handle's barycentric weights are not finite, negative, or do not
    /// sum to 1.
    #[error("{field}[{position}]: barycentric weights must be finite, non-negative and sum to 1")]
    BadWeights {
        /// field name
        field: &'static str,
        /// entry index
        position: usize,
    },
    /// Points marked missing with hard constraints (their unknowns are
    /// eliminated from the factor).
    #[error(
        "points can be missing only with soft constraints; this session uses options.constraints = hard"
    )]
    MissingHard,
    /// So many handles are missing that the system is singular (or the
    /// correction too large).
    #[error(
        "only {present} of {total} points are present, too few to determine the face; send more points or add anchors"
    )]
    TooFewPresent {
        /// handles present
        present: usize,
        /// handles in the session
        total: usize,
    },
    /// A clip worker thread failed (a server defect, not the input's).
    #[error("a clip worker thread failed; this is a server defect and has been logged")]
    WorkerFailed,
    /// Every triangle of the mesh has zero area (or all vertices are
    /// collinear): there is no surface to deform.
    #[error(
        "the mesh has no usable triangle: all {0} triangles have zero area (coincident or collinear vertices)"
    )]
    NoUsableTriangle(usize),
    /// The iteration left every bound (non-finite, or outside ten times the
    /// mesh's size) even from rest with the plain map: no answer to give.
    #[error(
        "the solve diverged on this frame even from rest (largest step {step:e} mesh units); the displacements fold the mesh beyond what it can follow"
    )]
    Diverged {
        /// The largest coordinate of the last step, mesh units.
        step: f64,
    },
    /// A frame target is NaN or infinite.
    #[error("{field}[{index}] is not finite")]
    NonFinite {
        /// field name
        field: &'static str,
        /// entry index
        index: usize,
    },
}

/// Where a handle sits on the uploaded mesh (upload-order vertex ids).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Attachment {
    /// At a vertex.
    Vertex(usize),
    /// Inside a triangle: `Σ weights[k] · p[vertices[k]]`, weights
    /// non-negative and summing to 1.
    Triangle {
        /// the triangle's vertices
        vertices: [usize; 3],
        /// barycentric weights
        weights: [f64; 3],
    },
}

impl Attachment {
    /// The attachment's point on vertex positions `p` (mesh units): the
    /// vertex, or the barycentric blend of the triangle's vertices; `None`
    /// for a vertex id past `p`.
    pub fn point(&self, p: &[[f64; 3]]) -> Option<[f64; 3]> {
        match *self {
            Attachment::Vertex(v) => p.get(v).copied(),
            Attachment::Triangle { vertices, weights } => {
                let mut q = [0.0; 3];
                for (v, w) in vertices.iter().zip(weights) {
                    let x = p.get(*v)?;
                    for c in 0..3 {
                        q[c] += w * x[c];
                    }
                }
                Some(q)
            }
        }
    }
}

/// Per-frame solver statistics.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct FrameStats {
    /// Linear solves performed (one per evaluation of the iteration map).
    pub iterations: usize,
    /// Largest vertex move of the last step, mesh units.
    pub max_move: f64,
    /// Estimated distance of the answer from the fixed point, mesh units:
    /// `2 · max_move · ρ/(1 − ρ)` with `ρ` the session's measured
    /// contraction rate (a safety factor of 2, as ρ varies with the frame).
    pub fixed_point_distance: f64,
    /// Largest distance between a feature vertex and its target, mesh units.
    pub max_feature_error: f64,
    /// Whether the frame met its stopping rule before the iteration cap:
    /// `max_move` and `fixed_point_distance` both below the tolerance
    /// ([`Settled::FixedPoint`]), or, where the map does not contract, its
    /// steps below the stall tolerance ([`Settled::Stalled`]).
    pub converged: bool,
    /// How the frame ended.
    pub settled: Settled,
    /// Wall time of the solve, milliseconds.
    pub solve_ms: f64,
}

/// How a frame's iteration ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Settled {
    /// Within the tolerance of its fixed point (the bound held).
    #[default]
    FixedPoint,
    /// The map does not contract near the answer (a fold); the steps stayed
    /// under the stall tolerance, so the answer is within about that of
    /// every point the iteration circles.
    Stalled,
    /// The cap came first: the answer is the iterate with the smallest step.
    Capped,
    /// The iteration grew instead of contracting and restarted from a safe
    /// point with the plain map; the answer is the best iterate it found.
    Recovered,
}

impl Settled {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            Settled::FixedPoint => "fixed_point",
            Settled::Stalled => "stalled",
            Settled::Capped => "capped",
            Settled::Recovered => "recovered",
        }
    }
}

/// A solved frame.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Deformed positions in upload order and count, mesh units.
    pub positions: Vec<[f64; 3]>,
    /// Solver statistics.
    pub stats: FrameStats,
    /// State to warm-start the next frame of the same stream.
    pub warm: WarmStart,
}

/// The converged state of a frame, to start the next frame from.
#[derive(Debug, Clone)]
pub struct WarmStart {
    /// Solve-domain positions (centred), one per solve vertex.
    pub(crate) state: std::sync::Arc<Vec<[f64; 3]>>,
}

impl WarmStart {
    /// The state: centred positions of the solve vertices, mesh units (the
    /// order of [`DeformationSession::system_export`]).
    pub fn solve_positions(&self) -> &[[f64; 3]] {
        &self.state
    }
}
