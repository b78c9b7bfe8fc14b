//! One pipeline from a frame's input to deformed vertices: smoothing →
//! head pose → transfer → solve. The frame route, image tracks, clips,
//! `visage demo` and the bench all call [`Rig::frame`]; the service only
//! parses and encodes.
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
//! smoothing is on. [`Rig::frame_pooled`] serves stateless callers from a
//! small pool of streams, matched by a client's `stream` key or else by
//! the nearest previous input, so interleaved clients keep their own warm
//! starts.

use crate::deform::anchors::{AUTO_ANCHOR_FACTOR, auto_anchors};
use crate::deform::{
    Attachment, DeformError, DeformOptions, DeformationSession, Frame, WarmStart, Workspace,
};
use crate::geom::norm;
use crate::mesh::Mesh;
use crate::pose::{self, Camera, FitSettings, Pose, PoseError, PoseKind, Projection};
use crate::smoothing::{OneEuro, OneEuroState};
use crate::track::{
    Affine, CorrectionParams, GrayImage, PointStatus, Pyramid, TrackedPoint, Tracker,
};
use crate::transfer::{ProjectionFrame, Transfer, TransferError};
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};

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
    /// A frame is flagged implausible when a handle moves by more than this
    /// fraction of the handles' bounding-box diagonal (default 0.25).
    pub implausible_fraction: f64,
    /// The mesh's right and up as the camera sees them.
    pub projection: ProjectionFrame,
    /// Explicit mesh units per pixel (overrides `f3/f2` on the paper path).
    pub scale: Option<f64>,
}

impl Default for RigConfig {
    fn default() -> Self {
        Self {
            head_pose: HeadPoseMode::Remove,
            head_pose_explicit: false,
            camera: None,
            image_size: None,
            smoothing: None,
            implausible_fraction: 0.25,
            projection: ProjectionFrame::default(),
            scale: None,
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

fn input(field: impl Into<String>, message: impl Into<String>) -> RigError {
    RigError::Input {
        field: field.into(),
        message: message.into(),
    }
}

/// What a frame measured, per input point.
#[derive(Debug, Clone, PartialEq)]
pub enum Measurement {
    /// Image points, pixels (y down); `None` = missed.
    Points2d(Vec<Option<[f64; 2]>>),
    /// Image points with depth, MediaPipe's convention; `None` = missed.
    Points3d(Vec<Option<[f64; 3]>>),
    /// Displacements from the reference points, pixels (the paper's path:
    /// no pose, `f3/f2`).
    Displacements2d(Vec<[f64; 2]>),
    /// Displacements in mesh units, head frame.
    Displacements3d(Vec<[f64; 3]>),
}

impl Measurement {
    /// The values flattened, missing as 0 (for matching streams).
    fn flat(&self) -> Vec<f64> {
        match self {
            Measurement::Points2d(p) => p.iter().flat_map(|q| q.unwrap_or([0.0; 2])).collect(),
            Measurement::Points3d(p) => p.iter().flat_map(|q| q.unwrap_or([0.0; 3])).collect(),
            Measurement::Displacements2d(p) => p.iter().flatten().copied().collect(),
            Measurement::Displacements3d(p) => p.iter().flatten().copied().collect(),
        }
    }

    fn len(&self) -> usize {
        match self {
            Measurement::Points2d(p) => p.len(),
            Measurement::Points3d(p) => p.len(),
            Measurement::Displacements2d(p) => p.len(),
            Measurement::Displacements3d(p) => p.len(),
        }
    }
}

/// One frame's input.
#[derive(Debug, Clone)]
pub struct FrameInput {
    /// What was measured.
    pub measurement: Measurement,
    /// Exaggeration ratio `r` (1: as measured).
    pub exaggeration: f64,
    /// Smoothing for this frame: `None` takes the rig's default,
    /// `Some(None)` turns it off.
    pub smoothing: Option<Option<OneEuro>>,
    /// Capture time, seconds (for smoothing; `None`: one frame period
    /// after the last).
    pub time: Option<f64>,
    /// Start from the stream's previous state (default true).
    pub warm_start: bool,
}

impl FrameInput {
    /// An input with the defaults.
    pub fn new(measurement: Measurement) -> FrameInput {
        FrameInput {
            measurement,
            exaggeration: 1.0,
            smoothing: None,
            time: None,
            warm_start: true,
        }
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
    /// Largest handle displacement, mesh units.
    pub max_displacement: f64,
    /// The frame's own pose fit was not trusted (too few rigid points, or
    /// an implausible pose), so the stream's previous pose was used.
    pub pose_held: bool,
    /// The largest displacement is over the plausible fraction of the face:
    /// tracking has probably failed.
    pub implausible: bool,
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
}

/// What a sequence of frames carries.
#[derive(Debug, Default)]
pub struct Stream {
    warm: Option<WarmStart>,
    ws: Workspace,
    filter: OneEuroState,
    /// The last trusted poses of 2D and 3D frames.
    last_pose2: Option<Pose>,
    last_pose3: Option<Pose>,
    /// Frames this stream has solved.
    pub frames: u64,
}

impl Stream {
    /// Bytes held beyond the frame vectors (for memory accounting).
    pub fn extra_bytes(&self) -> usize {
        self.ws.extra_bytes()
    }
}

/// An image track: the previous frame's pyramid, the tracked points and
/// the pipeline stream.
#[derive(Debug)]
pub struct ImageTrack {
    /// Pyramid of the reference image (the drift correction's templates).
    pub reference: Arc<Pyramid>,
    /// Pyramid of the last frame (the reference before the first).
    pub prev: Arc<Pyramid>,
    /// Position of each point in the last frame, pixels (y down): measured,
    /// or predicted for a point that was not found.
    pub points: Vec<[f64; 2]>,
    /// Status of each point in the last frame.
    pub status: Vec<TrackStatus>,
    /// Confidence of each point in the last frame, in [0, 1]: the
    /// normalised cross-correlation with its reference template (0 for
    /// predicted and lost points).
    pub confidence: Vec<f64>,
    /// Frames since each point was last measured (0: measured now).
    pub unseen: Vec<usize>,
    /// The face's affine motion from the reference image in the last frame
    /// it could be fitted (the prediction when too few points are found).
    pub motion: Option<Affine>,
    /// Frames processed.
    pub frames: usize,
    /// Warm start, solver scratch and smoothing of this track.
    pub stream: Stream,
    /// Resumed from a [`TrackSnapshot`] without the previous frame: the
    /// next frame is registered against the reference image, not the
    /// previous frame.
    pub resumed: bool,
    /// Each point's relative trackability in the reference image
    /// ([`crate::track::correct::texture`]); `None` for a point without a
    /// reference position. With drift correction on, a point under
    /// [`CorrectionParams::min_texture`] is predicted every frame.
    pub texture: Vec<Option<f64>>,
}

/// The small, explicit part of an [`ImageTrack`]: enough to resume it on
/// another process from the reference image. Pixels, y down. What it
/// leaves out is the previous frame's pyramid (the next frame is then
/// registered against the reference image instead: one frame's worth of
/// drift correction) and the stream's warm start and smoothing state (the
/// next frame is solved cold and, with smoothing on, unsmoothed).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrackSnapshot {
    /// Frames processed.
    pub frames: usize,
    /// Each point's position in the last frame.
    pub points: Vec<[f64; 2]>,
    /// Each point's status in the last frame.
    pub status: Vec<TrackStatus>,
    /// Each point's confidence in the last frame.
    pub confidence: Vec<f64>,
    /// Frames since each point was last measured.
    pub unseen: Vec<usize>,
    /// The last fitted motion from the reference image.
    pub motion: Option<Affine>,
    /// Each point's relative trackability in the reference image (derived
    /// from it, so a resumed track computes it again).
    #[serde(default)]
    pub texture: Vec<Option<f64>>,
}

impl ImageTrack {
    /// The small state (see [`TrackSnapshot`]).
    pub fn snapshot(&self) -> TrackSnapshot {
        TrackSnapshot {
            frames: self.frames,
            points: self.points.clone(),
            status: self.status.clone(),
            confidence: self.confidence.clone(),
            unseen: self.unseen.clone(),
            motion: self.motion,
            texture: self.texture.clone(),
        }
    }
}

/// What became of a point in an image track's frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackStatus {
    /// Followed from the previous frame; the reference check did not
    /// confirm it (its appearance changed, e.g. an opening mouth).
    Tracked,
    /// Registered against its reference template (drift corrected), or
    /// re-acquired after being lost.
    Corrected,
    /// Not found in this frame; its position is predicted from the face's
    /// motion and its neighbours'. Missing for the mesh (no influence).
    Predicted,
    /// Not found and no prediction (too few points found, or no reference
    /// position). Missing for the mesh.
    Lost,
}

impl TrackStatus {
    /// Whether the point was measured in this frame (it drives the mesh).
    pub fn measured(self) -> bool {
        matches!(self, TrackStatus::Tracked | TrackStatus::Corrected)
    }
}

/// The neutral frame, fitted once.
#[derive(Debug, Clone)]
struct Neutral {
    /// Per handle: the person's neutral point in the head frame, mesh units
    /// (2D offsets only), and the pose of the reference frame against it.
    model2: Vec<[f64; 3]>,
    pose2: Pose,
    kind2: PoseKind,
    /// The same with depth, when the reference has it.
    model3: Option<(Vec<[f64; 3]>, Pose)>,
}

#[derive(Debug, Default)]
struct PoolSlot {
    key: Option<String>,
    last: Vec<f64>,
    stream: Option<Stream>,
    used: u64,
}

const POOL: usize = 8;

/// A factored session with its point map, pose model and transfer.
#[derive(Debug)]
pub struct Rig {
    /// The factored deformation system.
    pub session: DeformationSession,
    /// Per input point: the handle it drives.
    handle_of_point: Vec<Option<usize>>,
    /// Per handle: its input point.
    point_of_handle: Vec<usize>,
    /// Per handle: rest position, mesh units (kept for the paper's path).
    #[allow(dead_code)]
    model: Vec<[f64; 3]>,
    /// Rows: the mesh's right, up and toward-camera directions; mesh to
    /// camera axes.
    basis: nalgebra::Matrix3<f64>,
    /// Per handle: rest position in camera axes, mesh units (the pose model).
    model_cam: Vec<[f64; 3]>,
    /// Per handle: rigidity prior for the pose fit.
    prior: Vec<f64>,
    /// The paper's path (`f3/f2`), on the handles.
    transfer: Transfer,
    neutral: Option<Neutral>,
    projection: Projection,
    config: RigConfig,
    /// Bounding-box diagonal of the handles' rest positions, mesh units.
    face_size: f64,
    anchors: usize,
    /// Per input point: its neutral image position, pixels (tracks start
    /// here).
    reference_px: Option<Vec<Option<[f64; 2]>>>,
    pool: Mutex<Vec<PoolSlot>>,
}

impl Rig {
    /// Builds the rig: resolves anchors, factors the session, fits the
    /// neutral frame.
    ///
    /// # Errors
    /// [`RigError`] naming the field at fault.
    pub fn new(
        mesh: &Mesh,
        handles: &HandleSpec,
        anchors: &Anchors,
        options: DeformOptions,
        config: RigConfig,
    ) -> Result<Rig, RigError> {
        let n_points = handles.attachments.len();
        let mut handle_of_point = vec![None; n_points];
        let mut point_of_handle = Vec::new();
        let mut atts = Vec::new();
        for (i, a) in handles.attachments.iter().enumerate() {
            if let Some(a) = a {
                handle_of_point[i] = Some(atts.len());
                point_of_handle.push(i);
                atts.push(*a);
            }
        }
        if atts.is_empty() {
            return Err(DeformError::NoFeatures.into());
        }
        let at = |a: &Attachment| -> Option<[f64; 3]> {
            match *a {
                Attachment::Vertex(v) => mesh.positions.get(v).copied(),
                Attachment::Triangle { vertices, weights } => {
                    let mut p = [0.0; 3];
                    for k in 0..3 {
                        let q = mesh.positions.get(vertices[k])?;
                        for c in 0..3 {
                            p[c] += weights[k] * q[c];
                        }
                    }
                    Some(p)
                }
            }
        };
        let anchor_list = match anchors {
            Anchors::List(l) => l.clone(),
            Anchors::Auto => {
                let mut verts = Vec::new();
                let mut pts = Vec::new();
                for a in &atts {
                    match *a {
                        Attachment::Vertex(v) => verts.push(v),
                        Attachment::Triangle { vertices, .. } => verts.extend(vertices),
                    }
                    if let Some(p) = at(a) {
                        pts.push(p);
                    }
                }
                if verts.iter().any(|&v| v >= mesh.positions.len()) {
                    Vec::new() // the session reports the bad index
                } else {
                    auto_anchors(
                        mesh,
                        &verts,
                        &pts,
                        AUTO_ANCHOR_FACTOR,
                        options.weld_tolerance,
                    )
                }
            }
        };
        let session = if handles.field == "features"
            && atts.iter().all(|a| matches!(a, Attachment::Vertex(_)))
        {
            let f: Vec<usize> = atts
                .iter()
                .map(|a| match a {
                    Attachment::Vertex(v) => *v,
                    Attachment::Triangle { .. } => usize::MAX,
                })
                .collect();
            DeformationSession::new(mesh, &f, &anchor_list, options)?
        } else {
            DeformationSession::with_attachments(mesh, handles.field, &atts, &anchor_list, options)?
        };
        let model = session.feature_rest();
        let [ma, mb] = handles.mouth_corners;
        let mouth = |m: usize| -> Result<usize, RigError> {
            handle_of_point.get(m).copied().flatten().ok_or_else(|| {
                input(
                    "mouth_corners",
                    format!(
                        "point {m} is not attached to the mesh, so it cannot be a mouth corner"
                    ),
                )
            })
        };
        let (ha, hb) = (mouth(ma)?, mouth(mb)?);
        // reference, per handle
        let reference: Option<Vec<Option<Vec<f64>>>> = match &handles.reference {
            None => None,
            Some(r) if r.len() != n_points => {
                return Err(input(
                    "reference",
                    format!(
                        "has {} entries but the session takes {n_points} points",
                        r.len()
                    ),
                ));
            }
            Some(r) => {
                for (i, p) in r.iter().enumerate() {
                    if let Some(p) = p
                        && (!(p.len() == 2 || p.len() == 3) || p.iter().any(|x| !x.is_finite()))
                    {
                        return Err(input(
                            format!("reference[{i}]"),
                            "must be [x, y] or [x, y, z] with finite numbers (pixels)",
                        ));
                    }
                }
                Some(point_of_handle.iter().map(|&i| r[i].clone()).collect())
            }
        };
        let ref2: Option<Vec<[f64; 2]>> = reference.as_ref().and_then(|r| {
            r.iter()
                .map(|p| p.as_ref().map(|p| [p[0], p[1]]))
                .collect::<Option<Vec<_>>>()
        });
        if reference.is_some() && ref2.is_none() {
            return Err(input(
                handles.field,
                "every attached point needs a reference position (the neutral frame's point)",
            ));
        }
        let transfer = Transfer::new(
            ref2.as_deref(),
            &model,
            [ha, hb],
            config.projection,
            config.scale,
        )?;
        // rigidity priors in the projection frame
        let right = crate::geom::normalize_or(config.projection.right, [1.0, 0.0, 0.0]);
        let up = crate::geom::normalize_or(config.projection.up, [0.0, 1.0, 0.0]);
        let mid = crate::geom::scale(crate::geom::add(model[ha], model[hb]), 0.5);
        let width = norm(crate::geom::sub(model[ha], model[hb])).max(f64::MIN_POSITIVE);
        let prior: Vec<f64> = model
            .iter()
            .map(|&p| crate::landmarks::rigidity(p, mid, width, up, right))
            .collect();
        let (lo, hi) = crate::mesh::bounds(&model);
        let face_size = norm(crate::geom::sub(hi, lo)).max(f64::MIN_POSITIVE);
        let projection = match config.camera {
            None => Projection::Weak,
            Some(c) => {
                if !(c.focal_px.is_finite() && c.focal_px > 0.0) {
                    return Err(input(
                        "camera.focal_px",
                        format!("{} must be positive (pixels)", c.focal_px),
                    ));
                }
                let center = match (c.center, config.image_size) {
                    (Some(cc), _) if cc.iter().all(|x| x.is_finite()) => cc,
                    (Some(_), _) => return Err(input("camera.center", "must be finite pixels")),
                    (None, Some((w, h))) => [f64::from(w) / 2.0, f64::from(h) / 2.0],
                    (None, None) => {
                        return Err(input(
                            "camera.center",
                            "is required when the session has no reference image (its centre is the default)",
                        ));
                    }
                };
                Projection::Perspective {
                    focal_px: c.focal_px,
                    center,
                }
            }
        };
        // the pose model lives in the camera's axes: rows right, up, right × up
        let up_o = crate::geom::normalize_or(
            crate::geom::sub(up, crate::geom::scale(right, crate::geom::dot(up, right))),
            up,
        );
        let toward = crate::geom::cross(right, up_o);
        let basis = nalgebra::Matrix3::new(
            right[0], right[1], right[2], up_o[0], up_o[1], up_o[2], toward[0], toward[1],
            toward[2],
        );
        let model_cam: Vec<[f64; 3]> = model.iter().map(|&p| mat_apply(&basis, p)).collect();
        let reference_px = handles.reference.as_ref().map(|r| {
            r.iter()
                .map(|p| p.as_ref().filter(|p| p.len() >= 2).map(|p| [p[0], p[1]]))
                .collect()
        });
        let mut rig = Rig {
            reference_px,
            anchors: session.summary().anchors,
            basis,
            model_cam,
            session,
            handle_of_point,
            point_of_handle,
            model,
            prior,
            transfer,
            neutral: None,
            projection,
            config,
            face_size,
            pool: Mutex::new(Vec::new()),
        };
        if rig.config.head_pose == HeadPoseMode::Remove
            && let Some(r) = &reference
        {
            match rig.fit_neutral(r) {
                Ok(n) => rig.neutral = Some(n),
                // the default mode steps back to the paper's where a pose
                // cannot be had (fewer than 4 points); an explicit request
                // for it is refused
                Err(_) if !rig.config.head_pose_explicit && rig.point_of_handle.len() < 4 => {
                    rig.config.head_pose = HeadPoseMode::Ignore;
                }
                Err(e) => return Err(e),
            }
        }
        Ok(rig)
    }

    fn fit_neutral(&self, reference: &[Option<Vec<f64>>]) -> Result<Neutral, RigError> {
        let settings = FitSettings::default();
        let pts2: Vec<[f64; 2]> = reference
            .iter()
            .map(|p| p.as_ref().map_or([0.0; 2], |p| [p[0], p[1]]))
            .collect();
        let kind2 = match self.projection {
            Projection::Weak => PoseKind::Weak,
            Projection::Perspective { .. } => PoseKind::Perspective,
        };
        let fit = pose::fit_2d(
            &self.model_cam,
            &pts2,
            &self.prior,
            self.projection,
            &settings,
        )
        .map_err(|e| input("reference", format!("the neutral frame's head pose: {e}")))?;
        let model2: Vec<[f64; 3]> = self
            .model_cam
            .iter()
            .zip(&pts2)
            .map(|(&x, &u)| {
                crate::geom::add(x, pose::head_displacement(&fit.pose, self.projection, x, u))
            })
            .collect();
        let pose2 = pose::fit_2d(&model2, &pts2, &self.prior, self.projection, &settings)?.pose;
        let model3 = if reference
            .iter()
            .all(|p| p.as_ref().is_some_and(|p| p.len() == 3))
        {
            let pts3: Vec<[f64; 3]> = reference
                .iter()
                .map(|p| p.as_ref().map_or([0.0; 3], |p| [p[0], p[1], p[2]]))
                .collect();
            let fit = pose::fit_3d(&self.model_cam, &pts3, &self.prior, &settings)?;
            let m3: Vec<[f64; 3]> = self
                .model_cam
                .iter()
                .zip(&pts3)
                .map(|(&x, &y)| crate::geom::add(x, pose::head_displacement_3d(&fit.pose, x, y)))
                .collect();
            let p3 = pose::fit_3d(&m3, &pts3, &self.prior, &settings)?.pose;
            Some((m3, p3))
        } else {
            None
        };
        Ok(Neutral {
            model2,
            pose2,
            kind2,
            model3,
        })
    }

    /// Number of input points a frame gives.
    pub fn point_count(&self) -> usize {
        self.handle_of_point.len()
    }

    /// Per input point, its handle (`None`: not attached).
    pub fn handle_of_point(&self) -> &[Option<usize>] {
        &self.handle_of_point
    }

    /// Per input point, its position in the neutral frame, pixels (y down),
    /// when the session has one.
    pub fn reference_px(&self) -> Option<&[Option<[f64; 2]>]> {
        self.reference_px.as_deref()
    }

    /// Starts an image track at the reference frame's pyramid.
    ///
    /// # Errors
    /// [`RigError::Input`] when the rig has no reference points.
    pub fn start_track(&self, reference: Arc<Pyramid>) -> Result<ImageTrack, RigError> {
        let r = self.reference_px().ok_or_else(|| {
            input(
                "reference_points",
                "an image track needs the points' positions in the reference image",
            )
        })?;
        let texture = match reference.levels.first() {
            Some(level) => crate::track::correct::texture(&level.image, r),
            None => vec![None; r.len()],
        };
        Ok(ImageTrack {
            texture,
            prev: reference.clone(),
            reference,
            points: r.iter().map(|p| p.unwrap_or([0.0; 2])).collect(),
            status: r
                .iter()
                .map(|p| {
                    if p.is_some() {
                        TrackStatus::Corrected
                    } else {
                        TrackStatus::Lost
                    }
                })
                .collect(),
            confidence: r
                .iter()
                .map(|p| if p.is_some() { 1.0 } else { 0.0 })
                .collect(),
            unseen: vec![0; r.len()],
            motion: None,
            frames: 0,
            stream: Stream::default(),
            resumed: false,
        })
    }

    /// A track resumed from `snapshot` (taken by any process on a session
    /// of the same definition) and the session's reference image.
    ///
    /// # Errors
    /// [`RigError`] when the snapshot does not fit this rig's points.
    pub fn resume_track(
        &self,
        reference: Arc<Pyramid>,
        snapshot: TrackSnapshot,
    ) -> Result<ImageTrack, RigError> {
        let mut track = self.start_track(reference)?;
        let n = track.points.len();
        if [
            snapshot.points.len(),
            snapshot.status.len(),
            snapshot.confidence.len(),
            snapshot.unseen.len(),
        ] != [n; 4]
        {
            return Err(input(
                "track",
                format!("its stored state has not {n} points; it is from another session"),
            ));
        }
        track.points = snapshot.points;
        track.status = snapshot.status;
        track.confidence = snapshot.confidence;
        track.unseen = snapshot.unseen;
        track.motion = snapshot.motion;
        track.frames = snapshot.frames;
        track.resumed = snapshot.frames > 0;
        Ok(track)
    }

    /// Tracks one video frame and runs it through [`Rig::frame`]:
    ///
    /// 1. pyramidal Lucas–Kanade from the previous frame, with the
    ///    forward–backward check;
    /// 2. the face's affine motion from the reference image, fitted to the
    ///    points found (Huber-weighted, so expression counts less), and,
    ///    when the rig removes head pose, the head's pose fitted to them;
    /// 3. drift correction: every point is registered against its reference
    ///    patch warped by that motion ([`crate::track::correct`]), starting
    ///    from its frame-to-frame position, or, for a point that was lost,
    ///    from its prediction, which re-acquires it. The prediction is the
    ///    point's projection under the head's pose (the affine motion without
    ///    a pose model, or when the pose explains the points found less well:
    ///    RMS residual over 2× the affine's + 0.5 px) plus its three nearest
    ///    found neighbours' residual
    ///    motion: the pose carries the parallax of points that stand out of
    ///    the face (a nose tip under a turning head), the neighbours the
    ///    local expression;
    /// 4. a point neither tracked nor registered is `predicted` (or `lost`
    ///    without a prediction) and missing for the mesh (no influence); the
    ///    tracker continues from the prediction. A point whose reference
    ///    window is flat ([`ImageTrack::texture`] under
    ///    [`CorrectionParams::min_texture`]) is not tracked at all: it is
    ///    predicted in every frame and takes no part in the fits.
    ///
    /// `correction: None` skips steps 2–4's pose, correction and flat-window
    /// test (plain frame-to-frame tracking, the paper's).
    ///
    /// # Errors
    /// [`RigError::Input`] for a frame of another size than the reference;
    /// otherwise as [`Rig::frame`].
    pub fn track_frame(
        &self,
        tracker: &Tracker,
        correction: Option<&CorrectionParams>,
        track: &mut ImageTrack,
        image: GrayImage,
        field: &str,
    ) -> Result<RigFrame, RigError> {
        let (w, h) = track.prev.size();
        if (image.width, image.height) != (w, h) {
            return Err(input(
                field,
                format!(
                    "is {}×{} pixels but the reference image is {w}×{h}",
                    image.width, image.height
                ),
            ));
        }
        let reference: Vec<Option<[f64; 2]>> = match self.reference_px() {
            Some(r) => r.to_vec(),
            None => vec![None; track.points.len()],
        };
        let next = Arc::new(tracker.pyramid(image));
        let out = if track.resumed {
            // no previous frame here: from the reference image, starting
            // at the last positions
            let from: Vec<[f64; 2]> = reference
                .iter()
                .zip(&track.points)
                .map(|(r, p)| r.unwrap_or(*p))
                .collect();
            tracker.track(&track.reference, &next, &from, Some(&track.points))
        } else {
            tracker.track(&track.prev, &next, &track.points, None)
        };
        // too little texture to follow: predicted every frame (drift
        // correction on), see `crate::track::correct`
        let untrackable: Vec<bool> = (0..out.len())
            .map(|k| {
                correction.is_some_and(|c| {
                    track
                        .texture
                        .get(k)
                        .copied()
                        .flatten()
                        .is_some_and(|t| t < c.min_texture)
                })
            })
            .collect();
        let found: Vec<bool> = (0..out.len())
            .map(|k| {
                reference[k].is_some() && !untrackable[k] && out[k].status == PointStatus::Tracked
            })
            .collect();
        let (src, dst): (Vec<[f64; 2]>, Vec<[f64; 2]>) = (0..out.len())
            .filter(|&k| found[k])
            .filter_map(|k| reference[k].map(|r| (r, out[k].position)))
            .unzip();
        let fitted = correction.and_then(|_| Affine::fit(&src, &dst, 2.0));
        // each template's warp: the affine fitted near its point, or the
        // face's when too few are found
        let sigma = correction.and_then(|c| local_sigma(&reference, c.local_sigma));
        // too few points found: the last frame's motion predicts them all
        let motion = fitted.or(track.motion);
        if fitted.is_some() {
            track.motion = fitted;
        }
        // the head's pose from the points found, where the rig has a pose
        // model: it predicts the others with their parallax (a nose tip
        // under a turning head moves more than the cheeks around it)
        let posed: Option<Vec<Option<[f64; 2]>>> =
            correction.and(self.neutral.as_ref()).and_then(|neutral| {
                let h = self.point_of_handle.len();
                let mut pts = vec![[0.0; 2]; h];
                let mut prior = vec![0.0; h];
                for (i, &k) in self.point_of_handle.iter().enumerate() {
                    if found.get(k).copied().unwrap_or(false) {
                        pts[i] = out[k].position;
                        prior[i] = self.prior[i];
                    }
                }
                let fit = pose::fit_2d(
                    &neutral.model2,
                    &pts,
                    &prior,
                    self.projection,
                    &FitSettings::default(),
                )
                .ok()?;
                let posed: Vec<Option<[f64; 2]>> = self
                    .handle_of_point
                    .iter()
                    .map(|h| {
                        h.map(|i| pose::project(&fit.pose, self.projection, neutral.model2[i]))
                    })
                    .collect();
                // trusted when it explains the points found about as well as
                // the affine motion does (a failed fit falls back to that)
                let rms = |at: &dyn Fn(usize) -> Option<[f64; 2]>| {
                    let d: Vec<f64> = (0..out.len())
                        .filter(|&k| found[k])
                        .filter_map(|k| {
                            let p = at(k)?;
                            let q = out[k].position;
                            Some((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2))
                        })
                        .collect();
                    (d.iter().sum::<f64>() / d.len().max(1) as f64).sqrt()
                };
                let by_pose = rms(&|k| posed[k]);
                let by_affine = fitted.map(|a| rms(&|k| reference[k].map(|r| a.apply(r))));
                let trusted =
                    by_pose.is_finite() && by_affine.is_none_or(|b| by_pose <= 2.0 * b + 0.5);
                trusted.then_some(posed)
            });
        // re-acquiring a lost point searches wider (every level, three times
        // the shift) and asks for a closer match
        let reacquire = correction.map(|c| CorrectionParams {
            levels: usize::MAX,
            max_shift: 3.0 * c.max_shift,
            min_score: c.min_score.max(0.85),
            ..*c
        });
        for k in 0..out.len() {
            let Some(r) = reference[k] else {
                track.status[k] = TrackStatus::Lost;
                track.confidence[k] = 0.0;
                continue;
            };
            let warp = match (fitted, sigma) {
                (Some(_), Some(sigma)) => Affine::fit_local(&src, &dst, r, sigma, 2.0).or(motion),
                _ => motion,
            };
            let prediction = match (&posed, motion) {
                (Some(posed), _) if posed[k].is_some() => {
                    predict(k, r, &reference, &found, &out, |j| posed[j])
                }
                (_, Some(a)) => predict(k, r, &reference, &found, &out, |j| {
                    reference[j].map(|rj| a.apply(rj))
                }),
                _ => None,
            };
            let start = if found[k] {
                Some(out[k].position)
            } else {
                prediction
            };
            let params = if untrackable[k] {
                None
            } else if found[k] {
                correction
            } else {
                reacquire.as_ref()
            };
            let registered = match (params, warp, start) {
                (Some(params), Some(a), Some(start)) => a.inverse_linear().map(|m_inv| {
                    crate::track::correct::register(
                        &track.reference,
                        r,
                        m_inv,
                        &next,
                        start,
                        params,
                    )
                }),
                _ => None,
            };
            let (status, position, confidence) = match (registered, found[k]) {
                (Some(reg), _) if reg.accepted => (
                    TrackStatus::Corrected,
                    reg.position,
                    reg.score.clamp(0.0, 1.0),
                ),
                (reg, true) => (
                    TrackStatus::Tracked,
                    out[k].position,
                    reg.map_or(1.0, |r| r.score.clamp(0.0, 1.0)),
                ),
                (_, false) => match prediction {
                    Some(p) => (TrackStatus::Predicted, p, 0.0),
                    None => (TrackStatus::Lost, track.points[k], 0.0),
                },
            };
            track.status[k] = status;
            track.points[k] = position;
            track.confidence[k] = confidence;
            track.unseen[k] = if status.measured() {
                0
            } else {
                track.unseen[k] + 1
            };
        }
        let pts: Vec<Option<[f64; 2]>> = (0..track.points.len())
            .map(|k| track.status[k].measured().then_some(track.points[k]))
            .collect();
        // the track advances whatever the deformation makes of the frame
        track.prev = next;
        track.frames += 1;
        track.resumed = false;
        self.frame(
            &FrameInput::new(Measurement::Points2d(pts)),
            &mut track.stream,
        )
    }

    /// Anchors held at rest.
    pub fn anchor_count(&self) -> usize {
        self.anchors
    }

    /// The paper's transfer (scale, reference points).
    pub fn transfer(&self) -> &Transfer {
        &self.transfer
    }

    /// Whether frames of absolute points get a pose fit.
    pub fn removes_head_pose(&self) -> bool {
        self.neutral.is_some()
    }

    /// The rig's settings.
    pub fn config(&self) -> &RigConfig {
        &self.config
    }

    /// Runs one frame on `stream`.
    ///
    /// # Errors
    /// [`RigError`] naming the field at fault.
    pub fn frame(
        &self,
        input_frame: &FrameInput,
        stream: &mut Stream,
    ) -> Result<RigFrame, RigError> {
        let n = self.point_count();
        let m = &input_frame.measurement;
        let field = match m {
            Measurement::Points2d(_) => "points",
            Measurement::Points3d(_) => "landmarks",
            Measurement::Displacements2d(_) => "displacements",
            Measurement::Displacements3d(_) => "displacements_3d",
        };
        if m.len() != n {
            return Err(TransferError::Count {
                field,
                expected: n,
                got: m.len(),
            }
            .into());
        }
        let r = input_frame.exaggeration;
        if !(r.is_finite() && (-10.0..=10.0).contains(&r)) {
            return Err(TransferError::Exaggeration(r).into());
        }
        let bad = m.flat().iter().position(|x| !x.is_finite());
        if let Some(k) = bad {
            let dim = match m {
                Measurement::Points2d(_) | Measurement::Displacements2d(_) => 2,
                _ => 3,
            };
            return Err(TransferError::NonFinite {
                field,
                index: k / dim,
            }
            .into());
        }
        // smoothing of absolute points
        let mut m = m.clone();
        let smoothing = match input_frame.smoothing {
            Some(s) => s,
            None => self.config.smoothing,
        };
        if let Some(s) = smoothing {
            s.validate().map_err(|e| input("smoothing", e))?;
            match &mut m {
                Measurement::Points2d(p) => smooth(&mut stream.filter, &s, p, input_frame.time),
                Measurement::Points3d(p) => smooth(&mut stream.filter, &s, p, input_frame.time),
                _ => {}
            }
        }
        let h = self.point_of_handle.len();
        let mut present = vec![true; h];
        let mut quality = Quality {
            pose_rms_px: None,
            outliers: Vec::new(),
            missing: Vec::new(),
            max_displacement: 0.0,
            implausible: false,
            pose_held: false,
        };
        let mut head_pose = None;
        let per_handle = |i: usize| self.point_of_handle[i];
        let mut d: Vec<[f64; 3]> = match (&m, &self.neutral) {
            (Measurement::Displacements3d(v), _) => (0..h).map(|i| v[per_handle(i)]).collect(),
            (Measurement::Displacements2d(v), _) => {
                let dv: Vec<[f64; 2]> = (0..h).map(|i| v[per_handle(i)]).collect();
                self.transfer.from_displacements(&dv, 1.0)?
            }
            (Measurement::Points2d(_) | Measurement::Points3d(_), None) => {
                let pts: Vec<Option<[f64; 2]>> = (0..h)
                    .map(|i| match &m {
                        Measurement::Points2d(p) => p[per_handle(i)],
                        Measurement::Points3d(p) => p[per_handle(i)].map(|q| [q[0], q[1]]),
                        _ => None,
                    })
                    .collect();
                for (k, p) in pts.iter().enumerate() {
                    present[k] = p.is_some();
                }
                let reference = self
                    .transfer
                    .reference()
                    .ok_or(TransferError::Missing(field))?;
                let filled: Vec<[f64; 2]> = pts
                    .iter()
                    .zip(reference)
                    .map(|(p, r)| p.unwrap_or(*r))
                    .collect();
                self.transfer.from_points(&filled, 1.0)?
            }
            (Measurement::Points2d(_) | Measurement::Points3d(_), Some(neutral)) => {
                let last = if neutral.model3.is_some() && matches!(m, Measurement::Points3d(_)) {
                    &mut stream.last_pose3
                } else {
                    &mut stream.last_pose2
                };
                self.posed_displacements(
                    &m,
                    neutral,
                    &mut present,
                    &mut quality,
                    &mut head_pose,
                    last,
                )?
            }
        };
        for (k, p) in present.iter().enumerate() {
            if !p {
                quality.missing.push(self.point_of_handle[k]);
                d[k] = [0.0; 3];
            }
        }
        let tiny = 1e-12 * self.face_size;
        for v in &mut d {
            for x in v.iter_mut() {
                *x *= r;
                if x.abs() < tiny {
                    *x = 0.0;
                }
            }
        }
        quality.max_displacement = d.iter().map(|v| norm(*v)).fold(0.0, f64::max);
        quality.implausible =
            quality.max_displacement > self.config.implausible_fraction * self.face_size;
        let mask = present.iter().any(|p| !p).then_some(&present[..]);
        let warm = if input_frame.warm_start {
            stream.warm.as_ref()
        } else {
            None
        };
        let frame = self.session.solve_masked(&d, mask, warm, &mut stream.ws)?;
        stream.warm = Some(frame.warm.clone());
        stream.frames += 1;
        Ok(RigFrame {
            frame,
            head_pose,
            quality,
            displacements: d,
        })
    }

    /// The pose to use for a frame: the fit when enough rigid points support
    /// it and it is plausible (within 75° and a factor 4 of scale of the
    /// reference), else the stream's last trusted pose (`pose_held`).
    /// Records the fit's RMS.
    #[allow(clippy::too_many_arguments)]
    fn trusted(
        &self,
        fit: Result<pose::PoseFit, PoseError>,
        present: &[bool],
        reference: &Pose,
        kind: PoseKind,
        min_rigid: usize,
        last: &mut Option<Pose>,
        quality: &mut Quality,
    ) -> Result<pose::PoseFit, RigError> {
        let top = self.prior.iter().copied().fold(0.0, f64::max);
        let rigid = present
            .iter()
            .zip(&self.prior)
            .filter(|(p, w)| **p && **w >= 0.999 * top)
            .count();
        let fit = fit.and_then(|f| {
            let (r, _, scale) = pose::relative(reference, &f.pose, kind);
            let ok = rigid >= min_rigid
                && pose::rotation_angle(&r).to_degrees() <= 75.0
                && (0.25..=4.0).contains(&scale)
                && f.pose.scale.is_finite();
            if ok {
                Ok(f)
            } else {
                Err(PoseError::Degenerate)
            }
        });
        match (fit, *last) {
            (Ok(f), _) => {
                quality.pose_rms_px = Some(f.rms_px);
                *last = Some(f.pose);
                Ok(f)
            }
            (Err(_), Some(pose)) => {
                quality.pose_held = true;
                Ok(pose::PoseFit {
                    pose,
                    robust: vec![1.0; present.len()],
                    rms_px: f64::NAN,
                })
            }
            (Err(e), None) => Err(match e {
                PoseError::TooFewPoints(n) => PoseError::TooFewPoints(n),
                _ if rigid < min_rigid => PoseError::TooFewRigid(rigid, min_rigid),
                e => e,
            }
            .into()),
        }
    }

    /// Pose fit and head-frame displacements of absolute points.
    fn posed_displacements(
        &self,
        m: &Measurement,
        neutral: &Neutral,
        present: &mut [bool],
        quality: &mut Quality,
        head_pose: &mut Option<HeadPose>,
        last: &mut Option<Pose>,
    ) -> Result<Vec<[f64; 3]>, RigError> {
        let h = present.len();
        let settings = FitSettings::default();
        let prior_of = |present: &[bool]| -> Vec<f64> {
            self.prior
                .iter()
                .zip(present)
                .map(|(&w, &p)| if p { w } else { 0.0 })
                .collect()
        };
        let bt = self.basis.transpose();
        let to_pose = |rel: (nalgebra::Rotation3<f64>, [f64; 3], f64)| {
            let r = nalgebra::Rotation3::from_matrix_unchecked(bt * rel.0.matrix() * self.basis);
            let q = nalgebra::UnitQuaternion::from_rotation_matrix(&r);
            HeadPose {
                rotation: [q.i, q.j, q.k, q.w],
                translation: mat_apply(&bt, rel.1),
                scale: rel.2,
            }
        };
        let outliers = |robust: &[f64], present: &[bool]| -> Vec<usize> {
            (0..h)
                .filter(|&k| present[k] && robust[k] < 0.3)
                .map(|k| self.point_of_handle[k])
                .collect()
        };
        match (m, &neutral.model3) {
            (Measurement::Points3d(p), Some((model3, pose3))) => {
                let pts: Vec<[f64; 3]> = (0..h)
                    .map(|k| {
                        let q = p[self.point_of_handle[k]];
                        present[k] = q.is_some();
                        q.unwrap_or([0.0; 3])
                    })
                    .collect();
                let fit = pose::fit_3d(model3, &pts, &prior_of(present), &settings);
                let fit = self.trusted(
                    fit,
                    present,
                    pose3,
                    PoseKind::Similarity3d,
                    3,
                    last,
                    quality,
                )?;
                quality.outliers = outliers(&fit.robust, present);
                *head_pose = Some(to_pose(pose::relative(
                    pose3,
                    &fit.pose,
                    PoseKind::Similarity3d,
                )));
                Ok((0..h)
                    .map(|k| {
                        mat_apply(
                            &bt,
                            pose::head_displacement_3d(&fit.pose, model3[k], pts[k]),
                        )
                    })
                    .collect())
            }
            _ => {
                let pts: Vec<[f64; 2]> = (0..h)
                    .map(|k| {
                        let q = match m {
                            Measurement::Points2d(p) => p[self.point_of_handle[k]],
                            Measurement::Points3d(p) => {
                                p[self.point_of_handle[k]].map(|q| [q[0], q[1]])
                            }
                            _ => None,
                        };
                        present[k] = q.is_some();
                        q.unwrap_or([0.0; 2])
                    })
                    .collect();
                let fit = pose::fit_2d(
                    &neutral.model2,
                    &pts,
                    &prior_of(present),
                    self.projection,
                    &settings,
                );
                let fit = self.trusted(
                    fit,
                    present,
                    &neutral.pose2,
                    neutral.kind2,
                    4,
                    last,
                    quality,
                )?;
                quality.outliers = outliers(&fit.robust, present);
                *head_pose = Some(to_pose(pose::relative(
                    &neutral.pose2,
                    &fit.pose,
                    neutral.kind2,
                )));
                Ok((0..h)
                    .map(|k| {
                        mat_apply(
                            &bt,
                            pose::head_displacement(
                                &fit.pose,
                                self.projection,
                                neutral.model2[k],
                                pts[k],
                            ),
                        )
                    })
                    .collect())
            }
        }
    }

    /// Runs one frame on a pooled stream: the one with `key`, or else the
    /// free one whose last input is nearest (a new one while fewer than 8
    /// exist).
    ///
    /// # Errors
    /// As [`Rig::frame`].
    pub fn frame_pooled(
        &self,
        input_frame: &FrameInput,
        key: Option<&str>,
    ) -> Result<RigFrame, RigError> {
        let flat = input_frame.measurement.flat();
        let (slot, mut stream) = self.take(&flat, key);
        let out = self.frame(input_frame, &mut stream);
        self.put(slot, flat, key, stream);
        out
    }

    fn lock_pool(&self) -> std::sync::MutexGuard<'_, Vec<PoolSlot>> {
        self.pool.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn take(&self, flat: &[f64], key: Option<&str>) -> (usize, Stream) {
        let mut g = self.lock_pool();
        let dist = |s: &PoolSlot| -> f64 {
            if s.last.len() != flat.len() {
                return f64::INFINITY;
            }
            s.last.iter().zip(flat).map(|(a, b)| (a - b).abs()).sum()
        };
        let best = match key {
            Some(k) => g
                .iter()
                .position(|s| s.stream.is_some() && s.key.as_deref() == Some(k)),
            None => g
                .iter()
                .enumerate()
                .filter(|(_, s)| s.stream.is_some() && s.key.is_none())
                .min_by(|a, b| dist(a.1).total_cmp(&dist(b.1)))
                .map(|(i, _)| i),
        };
        if let Some(i) = best {
            return (i, g[i].stream.take().unwrap_or_default());
        }
        if g.len() < POOL {
            g.push(PoolSlot::default());
            return (g.len() - 1, Stream::default());
        }
        // replace the least recently used free slot
        match g
            .iter()
            .enumerate()
            .filter(|(_, s)| s.stream.is_some())
            .min_by_key(|(_, s)| s.used)
            .map(|(i, _)| i)
        {
            Some(i) => {
                g[i].stream = None;
                (i, Stream::default())
            }
            None => (usize::MAX, Stream::default()),
        }
    }

    fn put(&self, slot: usize, flat: Vec<f64>, key: Option<&str>, stream: Stream) {
        let mut g = self.lock_pool();
        let tick = g.iter().map(|s| s.used).max().unwrap_or(0) + 1;
        if let Some(s) = g.get_mut(slot) {
            *s = PoolSlot {
                key: key.map(str::to_string),
                last: flat,
                stream: Some(stream),
                used: tick,
            };
        }
    }

    /// Bytes held by the pooled streams beyond their frame vectors.
    pub fn pool_bytes(&self) -> usize {
        self.lock_pool()
            .iter()
            .filter_map(|s| s.stream.as_ref())
            .map(Stream::extra_bytes)
            .sum()
    }
}

fn mat_apply(m: &nalgebra::Matrix3<f64>, p: [f64; 3]) -> [f64; 3] {
    let q = m * nalgebra::Vector3::from(p);
    [q.x, q.y, q.z]
}

fn smooth<const K: usize>(
    state: &mut OneEuroState,
    settings: &OneEuro,
    points: &mut [Option<[f64; K]>],
    t: Option<f64>,
) {
    let mut flat: Vec<Option<f64>> = points
        .iter()
        .flat_map(|p| (0..K).map(move |k| p.map(|q| q[k])))
        .collect();
    state.filter(settings, &mut flat, t);
    for (i, p) in points.iter_mut().enumerate() {
        if let Some(q) = p {
            for k in 0..K {
                if let Some(v) = flat[i * K + k] {
                    q[k] = v;
                }
            }
        }
    }
}

/// Solves a clip of inputs in order, warm-chained, cut into one contiguous
/// chunk per thread (the first frame of a chunk starts cold; each frame
/// converges to the same tolerance, so the chunks agree).
///
/// # Errors
/// The first failing frame's [`RigError`], with its index.
pub fn solve_clip(
    rig: &Rig,
    inputs: &[FrameInput],
    threads: usize,
) -> Result<Vec<RigFrame>, (usize, RigError)> {
    crate::animation::in_chunks(
        inputs,
        threads,
        |first, chunk| {
            let mut stream = Stream::default();
            let mut out = Vec::with_capacity(chunk.len());
            for (k, f) in chunk.iter().enumerate() {
                crate::cancel::check()
                    .map_err(|c| (first + k, RigError::Deform(DeformError::from(c))))?;
                out.push(rig.frame(f, &mut stream).map_err(|e| (first + k, e))?);
            }
            Ok(out)
        },
        |first| (first, RigError::Deform(DeformError::WorkerFailed)),
    )
}

/// Where point `k` (reference position `r`) should be in the current frame:
/// the face's affine motion, plus the mean residual motion of its three
/// nearest found neighbours (nearest in the reference image).
/// `scale` × the RMS distance of the reference points from their
/// centroid, pixels: the reach of a template's local warp (`None`: one
/// affine for the face).
fn local_sigma(reference: &[Option<[f64; 2]>], scale: f64) -> Option<f64> {
    let pts: Vec<[f64; 2]> = reference.iter().flatten().copied().collect();
    if pts.len() < 4 || !(scale > 0.0) {
        return None;
    }
    let n = pts.len() as f64;
    let c = pts
        .iter()
        .fold([0.0, 0.0], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n]);
    let ms = pts
        .iter()
        .map(|p| (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2))
        .sum::<f64>()
        / n;
    Some(scale * ms.sqrt())
}

/// Where point `k` (reference position `r`) should be: its rigid
/// prediction `base(k)` (the head's pose, or the face's affine motion) plus
/// the mean residual motion of its three nearest found neighbours (by
/// reference distance), which carries the local expression. `None` without
/// a rigid prediction.
fn predict(
    k: usize,
    r: [f64; 2],
    reference: &[Option<[f64; 2]>],
    found: &[bool],
    out: &[TrackedPoint],
    base: impl Fn(usize) -> Option<[f64; 2]>,
) -> Option<[f64; 2]> {
    let own = base(k)?;
    let mut near: Vec<(f64, [f64; 2])> = (0..out.len())
        .filter(|&j| j != k && found[j])
        .filter_map(|j| {
            let rj = reference[j]?;
            let pj = base(j)?;
            let d = (rj[0] - r[0]).powi(2) + (rj[1] - r[1]).powi(2);
            Some((d, [out[j].position[0] - pj[0], out[j].position[1] - pj[1]]))
        })
        .collect();
    near.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = near.len().min(3);
    if n == 0 {
        return Some(own);
    }
    let mean = near[..n].iter().fold([0.0, 0.0], |acc, (_, d)| {
        [acc[0] + d[0] / n as f64, acc[1] + d[1] / n as f64]
    });
    Some([own[0] + mean[0], own[1] + mean[1]])
}
