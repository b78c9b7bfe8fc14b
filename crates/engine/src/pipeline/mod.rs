//! One pipeline from a frame's input to deformed vertices: smoothing →
//! head pose → transfer → solve. Every client path (the frame route, image
//! tracks, clips, `visage demo`) calls [`Rig::run`]; the service only
//! parses and encodes. Two callers solve the session directly on purpose:
//! the bench's engine table (to time the solver alone) and the sample
//! clip's ground truth ([`crate::deform::solve_sequence`]).
//!
//! Files: `rig.rs` builds a [`Rig`]; `reference.rs` makes its
//! [`RigReference`]s; `pose_model.rs` is its pose model and `posed.rs` a
//! posed frame's fit; `input.rs` is a frame's validated input; `frame.rs`
//! runs one frame ([`Rig::run`]); `stream.rs` holds per-stream state, the
//! stream pool, batches and clips.
//!
//! A [`Rig`] is a factored [`DeformationSession`] plus everything that maps
//! a detector's points to its handles: which handle each input point drives
//! (`None` for points that are not attached, e.g. MediaPipe's irises), the
//! handles' rest positions (the pose model), their rigidity priors, the
//! neutral frame's points, and the paper's `f3/f2` transfer.
//!
//! # Head pose
//! With `head_pose: remove` (the default) each frame of absolute points
//! (2D pixels, or 3D in MediaPipe's convention) gets a robust pose fit
//! ([`crate::pose`]). The model it is fitted to is the *person's* neutral
//! face in mesh units: the mesh's handle positions plus the offsets that
//! carry them onto the reference frame's points under the reference pose.
//! So identity differences between the mesh and the person never become
//! expression, and the reference frame itself gives zero displacements.
//! A handle's displacement is the head-frame offset from that model that
//! the frame's point needs (`d_z = 0` for 2D points, as in the paper; full
//! 3D when both the frame and the reference have depth), times the
//! exaggeration. The pixel-to-mesh scale comes from the pose, not from the
//! mouth corners. `head_pose: ignore` is the paper's behaviour: the
//! displacement from the reference point, scaled by `f3/f2`.
//!
//! # Streams
//! [`Stream`] carries what a sequence of frames shares: the warm start and
//! solver workspace, the One-Euro filter state and the frame count. A frame
//! is a pure function of its input (within the solver tolerance) unless
//! smoothing is on. [`On::pooled`] serves stateless callers from a
//! small pool of streams, matched by a client's `stream` key or else by
//! the nearest previous input, so interleaved clients keep their own warm
//! starts.

mod frame;
mod input;
mod pose_model;
mod posed;
mod prepared;
mod reference;
mod rig;
mod stream;

pub use frame::{On, RunInput};
pub use input::{CheckedInput, FrameInput, Measurement, check_drift};
pub use prepared::HandleFrame;
pub use rig::{ReferenceExpression, Rig, RigReference};
pub use stream::{Stream, solve_batch, solve_clip, solve_handle_frames};

use crate::deform::{Attachment, DeformError, DeformOptions, Frame};
use crate::pose::{Camera, PoseError};
use crate::smoothing::OneEuro;
use crate::transfer::{ProjectionFrame, TransferError};
use serde::{Deserialize, Serialize};

/// Whether head motion is taken out of the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum HeadPoseMode {
    /// Fit and remove the head's rigid motion (default).
    #[default]
    Remove,
    /// The paper's behaviour: every motion of a point is expression.
    Ignore,
}

/// How the neutral face is had from the reference frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NeutralMode {
    /// Estimate the reference's expression with the expression model and
    /// take it away: the neutral is the reference minus that expression, so
    /// a clip that starts mid-word still has a neutral face (the person's
    /// own shape is kept: only what the model explains is removed).
    Estimate,
    /// The reference frame is the neutral face, as in the paper.
    Reference,
}

impl NeutralMode {
    /// The mode a reference gets when the client did not choose one:
    /// [`NeutralMode::Estimate`] for a detected reference (a reference
    /// image, a track's first frame), [`NeutralMode::Reference`] for one the
    /// client gave (its points are taken to be a neutral face).
    pub(crate) fn by_source(chosen: Option<NeutralMode>, detected: bool) -> NeutralMode {
        chosen.unwrap_or(if detected {
            NeutralMode::Estimate
        } else {
            NeutralMode::Reference
        })
    }
}

/// The handles of a rig, one entry per input point.
#[derive(Debug, Clone)]
pub struct HandleSpec {
    /// Field name for errors (`features` or `landmarks`).
    pub field: &'static str,
    /// Per input point: its place on the mesh, or `None` (not attached).
    pub attachments: Vec<Option<Attachment>>,
    /// Per input point: its position in the neutral reference frame, pixels
    /// (2D, or 3D in MediaPipe's convention); `None` entries are unknown.
    pub reference: Option<Vec<Option<Vec<f64>>>>,
    /// The mouth corners as input-point ids (for `f3/f2` and the rigidity
    /// priors).
    pub mouth_corners: [usize; 2],
}

/// Which vertices are held at rest.
#[derive(Debug, Clone, PartialEq)]
pub enum Anchors {
    /// Found from the mesh and the handles ([`auto_anchors`]).
    Auto,
    /// These upload vertices (empty: none).
    List(Vec<usize>),
}

/// Everything a [`Rig`] is built from besides the mesh: its handles,
/// anchors, the solver's options and the rig's settings. The service parses
/// a session description into one of these once.
#[derive(Debug, Clone)]
pub struct RigSpec {
    /// The handles, one per input point.
    pub handles: HandleSpec,
    /// Which vertices are held at rest.
    pub anchors: Anchors,
    /// The solver's options.
    pub options: DeformOptions,
    /// The rig's settings.
    pub config: RigConfig,
}

/// The fraction of the handles' bounding-box diagonal past which a frame
/// is flagged implausible, when the session does not say.
pub const DEFAULT_IMPLAUSIBLE_FRACTION: f64 = 0.25;

/// The default [`RigConfig::expression_drift`] (measured in `visage-bench`:
/// "Expressions in motion" and the Megamind table).
pub const DEFAULT_EXPRESSION_DRIFT: f64 = 0.1;

/// Which points the head-pose fit trusts to be rigid, by input point id.
#[derive(Debug, Clone, Default, PartialEq)]
pub enum RigidityPrior {
    /// The prior learned from how much the expression model's points move
    /// (the default).
    #[default]
    Learned,
    /// Only these `(point id, weight)`; other points weigh 0.
    Given(Vec<(usize, f64)>),
    /// The learned prior plus these `(point id, weight)`.
    LearnedPlus(Vec<(usize, f64)>),
}

/// Per-rig settings beyond the solver's.
#[derive(Debug, Clone)]
pub struct RigConfig {
    /// Remove or ignore head motion.
    pub head_pose: HeadPoseMode,
    /// Whether the client asked for `head_pose` (the default `remove` steps
    /// back to `ignore` on sessions with fewer than 4 points; an explicit
    /// `remove` is refused there).
    pub head_pose_explicit: bool,
    /// A pinhole camera for perspective pose fits (`None`: weak
    /// perspective).
    pub camera: Option<Camera>,
    /// Size of the reference image, pixels (the camera centre's default).
    pub image_size: Option<(u32, u32)>,
    /// Default smoothing of point input (`None`: off).
    pub smoothing: Option<OneEuro>,
    /// Default temporal prior on a stream's reported head pose (`None`:
    /// off): the fitted pose is One-Euro filtered in pixels (rotation as the
    /// arc it moves the face's points through, translation, log scale times
    /// the face's radius), so the settings mean what they mean for points.
    /// The expression is taken at each frame's own fit.
    pub pose_smoothing: Option<OneEuro>,
    /// Default temporal prior on a stream's dense joint expression fit
    /// (`None`: off; default [`DEFAULT_EXPRESSION_DRIFT`]): how far each
    /// expression coefficient may move in a frame at 30 frames/s, as a
    /// fraction of its prior scale. It applies to named streams, batches
    /// and clips, never between unnamed single frames.
    pub expression_drift: Option<f64>,
    /// A frame is flagged implausible when a handle moves by more than this
    /// fraction of the handles' bounding-box diagonal (default 0.25).
    pub implausible_fraction: f64,
    /// The mesh's right and up as the camera sees them.
    pub projection: ProjectionFrame,
    /// Explicit mesh units per pixel (overrides `f3/f2` on the paper path).
    pub scale: Option<f64>,
    /// The client's choice of how the neutral face is had from a reference
    /// frame (`None`: by the reference's source, [`NeutralMode::by_source`]).
    pub neutral: Option<NeutralMode>,
    /// Whether the session's own reference was detected (on its reference
    /// image) rather than given as points.
    pub reference_detected: bool,
    /// The pose fit's rigidity prior for every frame after the reference
    /// (the reference's own fit, at build, uses the learned one). A weight
    /// that is negative or not finite counts as 0.
    pub rigidity: RigidityPrior,
}

impl Default for RigConfig {
    fn default() -> Self {
        Self {
            head_pose: HeadPoseMode::Remove,
            head_pose_explicit: false,
            camera: None,
            image_size: None,
            smoothing: None,
            pose_smoothing: None,
            expression_drift: Some(DEFAULT_EXPRESSION_DRIFT),
            implausible_fraction: DEFAULT_IMPLAUSIBLE_FRACTION,
            projection: ProjectionFrame::default(),
            scale: None,
            neutral: None,
            reference_detected: false,
            rigidity: RigidityPrior::Learned,
        }
    }
}

/// Errors of the pipeline; all are the client's doing (422) except those
/// [`DeformError`] maps otherwise.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RigError {
    /// From the transfer.
    #[error(transparent)]
    Transfer(#[from] TransferError),
    /// From the solver.
    #[error(transparent)]
    Deform(#[from] DeformError),
    /// The shipped expression model is broken (a build defect, not input).
    #[error(transparent)]
    Expression(#[from] crate::expression::ExpressionError),
    /// The head pose could not be fitted.
    #[error("head pose: {0}")]
    Pose(#[from] PoseError),
    /// A field of the input is wrong.
    #[error("{field}: {message}")]
    Input {
        /// where
        field: String,
        /// what
        message: String,
    },
}

/// A [`RigError::Input`] naming `field` (a JSON path such as `frames[3]`) and what is wrong with it.
pub fn input(field: impl Into<String>, message: impl Into<String>) -> RigError {
    RigError::Input {
        field: field.into(),
        message: message.into(),
    }
}

/// The head's pose relative to the reference frame: the posed head is
/// `R·p + t` in mesh coordinates (identity at the reference).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HeadPose {
    /// Unit quaternion `[x, y, z, w]`, head frame (mesh axes).
    pub rotation: [f64; 4],
    /// Mesh units (weak perspective: no depth component).
    pub translation: [f64; 3],
    /// Image scale relative to the reference frame (1 at the reference).
    pub scale: f64,
}

impl HeadPose {
    /// The identity pose.
    pub const IDENTITY: HeadPose = HeadPose {
        rotation: [0.0, 0.0, 0.0, 1.0],
        translation: [0.0; 3],
        scale: 1.0,
    };
}

/// How much a frame can be trusted.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Quality {
    /// RMS residual of the pose fit over the rigid points, pixels
    /// (`None` when no pose was fitted).
    pub pose_rms_px: Option<f64>,
    /// Input points the pose fit treated as outliers (robust weight below
    /// 0.3): usually points that moved with expression.
    pub outliers: Vec<usize>,
    /// Input points missing in this frame (and attached).
    pub missing: Vec<usize>,
    /// The share of the handles' head-frame motion that the expression
    /// model explains, `1 − Σ|q − Bc|² / Σ|q|²` over the handles present,
    /// in `[0, 1]` (`None` when no pose was fitted).
    pub expression_share: Option<f64>,
    /// RMS over the handles present of what the expression model leaves,
    /// `|q − Bc|`, mesh units: it still goes to the mesh.
    pub expression_residual: Option<f64>,
    /// Largest handle displacement, mesh units.
    pub max_displacement: f64,
    /// The frame's own pose fit was not trusted (too few rigid points, or
    /// an implausible pose), so the stream's previous pose was used.
    pub pose_held: bool,
    /// The frame's answer should not be trusted: see `implausible_reason`.
    pub implausible: bool,
    /// Why the frame is implausible (`None` when it is not).
    pub implausible_reason: Option<Implausible>,
}

/// Why a frame was flagged implausible.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Implausible {
    /// The largest displacement is over the plausible fraction of the face:
    /// tracking has probably failed. The answer is the solve of it.
    Displacement,
    /// The solve diverged even from rest with the plain map: the answer is
    /// the stream's last good mesh (the rest mesh before any), and the
    /// stream's solver state was reset so the next frame starts clean.
    Diverged,
}

impl Implausible {
    /// The wire name (`stats.implausible_reason`, `x-implausible-reason`).
    pub fn as_str(self) -> &'static str {
        match self {
            Implausible::Displacement => "displacement",
            Implausible::Diverged => "diverged",
        }
    }
}

/// A frame through the whole pipeline.
#[derive(Debug, Clone)]
pub struct RigFrame {
    /// The solved frame (positions in upload order, solver stats, warm
    /// state).
    pub frame: Frame,
    /// The head pose, when one was fitted.
    pub head_pose: Option<HeadPose>,
    /// Quality measures.
    pub quality: Quality,
    /// Per handle, the displacement that was solved for (mesh units).
    pub displacements: Vec<[f64; 3]>,
    /// Per handle, whether this frame measured it (`false`: missing, left
    /// free in the solve).
    pub measured: Vec<bool>,
    /// Whether the input measured depth (3D landmarks or displacements);
    /// 2D input leaves the handles' depth motion to the deformation.
    pub depth: bool,
}
