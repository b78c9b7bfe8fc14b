//! Building a [`Rig`]: the point map, anchors, the factored session, the
//! pose model and the neutral frame.

use super::stream::PoolSlot;
use super::{
    Anchors, HandleSpec, HeadPoseMode, NeutralMode, RigConfig, RigError, RigSpec, RigidityPrior,
    input,
};
use crate::deform::anchors::{AUTO_ANCHOR_FACTOR, auto_anchors};
use crate::deform::{Attachment, DeformError, DeformOptions, DeformationSession};
use crate::expression::{self, FaceFrame, HandleModel};
use crate::geom::norm;
use crate::index::{HandleId, PointId};
use crate::mesh::Mesh;
use crate::pose::{self, FitSettings, Pose, PoseKind, Projection};
use crate::transfer::Transfer;
use std::sync::Mutex;

/// The neutral frame, fitted once.
#[derive(Debug, Clone)]
pub(super) struct Neutral {
    /// Per handle: the person's neutral point in the head frame, mesh units
    /// (2D offsets only), and the pose of the reference frame against it.
    pub(super) model2: Vec<[f64; 3]>,
    pub(super) pose2: Pose,
    pub(super) kind2: PoseKind,
    /// The same with depth, when the reference has it.
    pub(super) model3: Option<(Vec<[f64; 3]>, Pose)>,
}

/// A factored session with its point map, pose model and transfer.
#[derive(Debug)]
pub struct Rig {
    /// The factored deformation system.
    pub session: DeformationSession,
    /// Per input point: the handle it drives.
    pub(super) handle_of_point: Vec<Option<HandleId>>,
    /// Per handle: its input point.
    pub(super) point_of_handle: Vec<PointId>,
    /// Per handle: rest position, mesh units (kept for the paper's path).
    pub(super) model: Vec<[f64; 3]>,
    /// Rows: the mesh's right, up and toward-camera directions; mesh to
    /// camera axes.
    pub(super) basis: nalgebra::Matrix3<f64>,
    /// Per handle: rest position in camera axes, mesh units (the pose model).
    pub(super) model_cam: Vec<[f64; 3]>,
    /// Per handle: rigidity prior for the pose fit.
    pub(super) prior: Vec<f64>,
    /// The expression model at the handles, camera axes, mesh units (the
    /// joint fit's basis).
    pub(super) expression: HandleModel,
    /// The joint fit's noise: what the basis does not explain, mesh units.
    pub(super) expression_noise: f64,
    /// The mouth corners' handles.
    pub(super) mouth: [HandleId; 2],
    /// What the rig takes from the session's neutral reference frame.
    pub(super) reference: RigReference,
    pub(super) projection: Projection,
    pub(super) config: RigConfig,
    /// Bounding-box diagonal of the handles' rest positions, mesh units.
    pub(super) face_size: f64,
    pub(super) anchors: usize,
    /// Streams for unnamed single frames and batches, reused so a frame
    /// starts warm (`stream.rs`). A `Mutex` because a `Rig` is shared
    /// (`Arc`) by every request on its session while frames run in
    /// parallel on the blocking pool: the lock is held only to take a
    /// slot out and to put it back, never during a solve, and a poisoned
    /// lock is recovered (a slot is plain data).
    pub(super) pool: Mutex<Vec<PoolSlot>>,
}

/// What a rig takes from a neutral reference frame: the paper's transfer (its `f3/f2` scale and
/// reference points), the neutral's pose fit, and the frame's points in pixels. The session's own
/// comes from its `reference_points` or `landmarks.reference`; [`Rig::rebase`] makes another from
/// any frame (a detection track's first frame), without refactoring anything.
#[derive(Debug, Clone)]
pub struct RigReference {
    /// The paper's path (`f3/f2`), on the handles.
    pub(super) transfer: Transfer,
    pub(super) neutral: Option<Neutral>,
    /// Per input point: its neutral image position, pixels (tracks start
    /// here).
    pub(super) reference_px: Option<Vec<Option<[f64; 2]>>>,
    /// See [`Rig::image_extent`].
    pub(super) image_extent: Option<f64>,
    /// Per handle: the reference frame's depth (MediaPipe's z, pixels),
    /// when every handle's reference has one (`head_pose: ignore` keeps
    /// depth with it).
    pub(super) depth: Option<Vec<f64>>,
    /// How the neutral was had from this frame.
    pub(super) mode: NeutralMode,
    /// The expression estimated on this frame and taken away from it
    /// (`None` with [`NeutralMode::Reference`], or when it could not be
    /// fitted).
    pub(super) expression: Option<ReferenceExpression>,
}

impl RigReference {
    /// Per input point, the frame's image position, pixels (y down); `None`
    /// for the rig's placeholder before any reference.
    pub fn reference_px(&self) -> Option<&[Option<[f64; 2]>]> {
        self.reference_px.as_deref()
    }

    /// How the neutral face was had from the reference frame.
    pub fn mode(&self) -> NeutralMode {
        self.mode
    }

    /// The reference frame's estimated expression, when
    /// [`NeutralMode::Estimate`] found one.
    pub fn expression(&self) -> Option<&ReferenceExpression> {
        self.expression.as_ref()
    }
}

/// The expression estimated on a reference frame ([`NeutralMode::Estimate`]): the expression
/// model ([`crate::expression`]) fitted to the frame jointly with the head pose. The
/// neutral face is the reference minus these offsets; what the model leaves (the person's own
/// face shape, and expression the model cannot explain) stays in the neutral.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceExpression {
    /// Per component of the expression model: its coefficient.
    pub coefficients: Vec<f64>,
    /// Per handle: the expression's offset, mesh units, mesh axes.
    pub offsets: Vec<[f64; 3]>,
    /// RMS over the handles of the offsets, mesh units.
    pub size: f64,
    /// RMS over the handles of what the model leaves of the reference's
    /// head-frame offset from the mesh, mesh units.
    pub residual: f64,
}

impl Rig {
    /// Builds the rig: maps points to handles, resolves anchors, factors
    /// the session, sets up the pose model and fits the neutral frame.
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
        Rig::from_spec(
            mesh,
            RigSpec {
                handles: handles.clone(),
                anchors: anchors.clone(),
                options,
                config,
            },
        )
    }

    /// Builds the rig from its spec (see [`Rig::new`]).
    ///
    /// # Errors
    /// [`RigError`] naming the field at fault.
    pub fn from_spec(mesh: &Mesh, spec: RigSpec) -> Result<Rig, RigError> {
        let RigSpec {
            handles,
            anchors,
            options,
            config,
        } = spec;
        let handles = &handles;
        let anchors = &anchors;
        let points = PointMap::new(&handles.attachments)?;
        let anchor_list = resolve_anchors(mesh, &points.attachments, anchors, &options);
        // `features` name vertices, which must then be distinct; the session
        // checks that under that field name
        let session = DeformationSession::with_attachments(
            mesh,
            handles.field,
            &points.attachments,
            &anchor_list,
            options,
        )?;
        let model = session.feature_rest();
        let mouth = points.mouth_handles(handles.mouth_corners)?;
        let (expression, face_frame) = handle_expression(&model, mouth, &config)?;
        let prior = rigidity_priors(&model, &expression, &face_frame);
        let (lo, hi) = crate::mesh::bounds(&model);
        let face_size = norm(crate::geom::sub(hi, lo)).max(f64::MIN_POSITIVE);
        let projection = projection(&config)?;
        let basis = camera_basis(&config);
        let model_cam: Vec<[f64; 3]> = model.iter().map(|&p| mat_apply(&basis, p)).collect();
        let expression_noise = EXPRESSION_NOISE * face_frame.width;
        let expression = HandleModel {
            basis: expression
                .basis
                .iter()
                .map(|b| b.iter().map(|&v| mat_apply(&basis, v)).collect())
                .collect(),
            ..expression
        };
        let transfer = Transfer::new(
            None,
            &model,
            [mouth[0].get(), mouth[1].get()],
            config.projection,
            config.scale,
        )?;
        let mut rig = Rig {
            reference: RigReference {
                transfer,
                neutral: None,
                reference_px: None,
                image_extent: image_extent(&config, None),
                depth: None,
                mode: NeutralMode::Reference,
                expression: None,
            },
            mouth,
            anchors: session.summary().anchors,
            basis,
            model_cam,
            expression,
            expression_noise,
            session,
            handle_of_point: points.handle_of_point,
            point_of_handle: points.point_of_handle,
            model,
            prior,
            projection,
            config,
            face_size,
            pool: Mutex::new(Vec::new()),
        };
        if let Some(r) = &handles.reference {
            rig.reference = rig.rebase_field(r, handles.field, rig.config.reference_detected)?;
            // the default mode steps back to the paper's where a pose cannot be had (fewer than
            // 4 points)
            if rig.reference.neutral.is_none() && rig.config.head_pose == HeadPoseMode::Remove {
                rig.config.head_pose = HeadPoseMode::Ignore;
            }
        }
        if rig.config.rigidity != RigidityPrior::Learned {
            rig.apply_rigidity();
        }
        Ok(rig)
    }

    /// What the rig takes from the session's own neutral frame.
    pub fn reference(&self) -> &RigReference {
        &self.reference
    }

    /// Per handle, its input point's id and its rigidity prior for the pose
    /// fit (unitless, the largest about 1).
    pub fn rigidity(&self) -> Vec<(usize, f64)> {
        self.point_of_handle
            .iter()
            .map(|p| p.get())
            .zip(self.prior.iter().copied())
            .collect()
    }

    /// Applies the configured [`RigidityPrior`] to each handle's prior.
    fn apply_rigidity(&mut self) {
        let given =
            |list: &[(usize, f64)], id: usize| list.iter().find(|w| w.0 == id).map_or(0.0, |w| w.1);
        let weight = |id: usize, learned: f64| match &self.config.rigidity {
            RigidityPrior::Learned => learned,
            RigidityPrior::Given(list) => given(list, id),
            RigidityPrior::LearnedPlus(list) => learned + given(list, id),
        };
        let priors: Vec<f64> = self
            .point_of_handle
            .iter()
            .zip(&self.prior)
            .map(|(p, &w)| {
                let x = weight(p.get(), w);
                if x.is_finite() && x > 0.0 { x } else { 0.0 }
            })
            .collect();
        self.prior = priors;
    }

    /// Number of input points a frame gives.
    pub fn point_count(&self) -> usize {
        self.handle_of_point.len()
    }

    /// Per input point, its handle (`None`: not attached).
    pub fn handle_of_point(&self) -> &[Option<HandleId>] {
        &self.handle_of_point
    }

    /// Per input point, its position in the neutral frame, pixels (y down),
    /// when the session has one.
    pub fn reference_px(&self) -> Option<&[Option<[f64; 2]>]> {
        self.reference.reference_px.as_deref()
    }

    /// The head's pose fitted to the points found (`found[k]`: point `k`'s
    /// position in this frame, pixels, y down; `None`: not found), and
    /// every attached point's projection under it, pixels. `None` when the
    /// rig has no pose model (no reference, or `head_pose: ignore`) or the
    /// fit fails. Image tracks predict the points they lose from it.
    pub fn pose_prediction(&self, found: &[Option<[f64; 2]>]) -> Option<Vec<Option<[f64; 2]>>> {
        let neutral = self.reference.neutral.as_ref()?;
        let h = self.point_of_handle.len();
        let mut pts = vec![[0.0; 2]; h];
        let mut prior = vec![0.0; h];
        for (i, &k) in self.point_of_handle.iter().enumerate() {
            if let Some(p) = found.get(k.get()).copied().flatten() {
                pts[i] = p;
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
        Some(
            self.handle_of_point
                .iter()
                .map(|h| {
                    h.map(|i| pose::project(&fit.pose, self.projection, neutral.model2[i.get()]))
                })
                .collect(),
        )
    }

    /// Anchors held at rest.
    pub fn anchor_count(&self) -> usize {
        self.anchors
    }

    /// The paper's transfer (scale, reference points).
    pub fn transfer(&self) -> &Transfer {
        &self.reference.transfer
    }

    /// Whether frames of absolute points get a pose fit.
    pub fn removes_head_pose(&self) -> bool {
        self.reference.neutral.is_some()
    }

    /// Bounding-box diagonal of the handles' rest positions, mesh units.
    pub fn face_size(&self) -> f64 {
        self.face_size
    }

    /// The size of the video frames this rig expects, pixels: the reference
    /// image's larger side, else the diagonal of the reference points'
    /// bounding box (`None` without either). Fixed at build.
    pub fn image_extent(&self) -> Option<f64> {
        self.reference.image_extent
    }

    /// The rig's settings.
    pub fn config(&self) -> &RigConfig {
        &self.config
    }
}

pub(super) fn mat_apply(m: &nalgebra::Matrix3<f64>, p: [f64; 3]) -> [f64; 3] {
    let q = m * nalgebra::Vector3::from(p);
    [q.x, q.y, q.z]
}

/// Which input point drives which handle.
struct PointMap {
    /// Per input point: its handle (`None`: not attached).
    handle_of_point: Vec<Option<HandleId>>,
    /// Per handle: its input point.
    point_of_handle: Vec<PointId>,
    /// Per handle: its place on the mesh.
    attachments: Vec<Attachment>,
}

impl PointMap {
    /// Numbers the attached points as handles, in input order.
    fn new(points: &[Option<Attachment>]) -> Result<PointMap, RigError> {
        let mut map = PointMap {
            handle_of_point: vec![None; points.len()],
            point_of_handle: Vec::new(),
            attachments: Vec::new(),
        };
        for (i, a) in points.iter().enumerate() {
            if let Some(a) = a {
                map.handle_of_point[i] = Some(HandleId::new(map.attachments.len()));
                map.point_of_handle.push(PointId::new(i));
                map.attachments.push(*a);
            }
        }
        if map.attachments.is_empty() {
            return Err(DeformError::NoFeatures.into());
        }
        Ok(map)
    }

    /// The mouth corners' handles.
    fn mouth_handles(&self, corners: [usize; 2]) -> Result<[HandleId; 2], RigError> {
        let mouth =
            |m: usize| -> Result<HandleId, RigError> {
                self.handle_of_point.get(m).copied().flatten().ok_or_else(|| {
                input(
                    "mouth_corners",
                    format!(
                        "point {m} is not attached to the mesh, so it cannot be a mouth corner"
                    ),
                )
            })
            };
        Ok([mouth(corners[0])?, mouth(corners[1])?])
    }
}

/// The reference frame's position of each handle's point, checked.
pub(super) fn reference_per_handle(
    handle_of_point: &[Option<HandleId>],
    point_of_handle: &[PointId],
    r: &[Option<Vec<f64>>],
) -> Result<Vec<Option<Vec<f64>>>, RigError> {
    let n_points = handle_of_point.len();
    if r.len() != n_points {
        return Err(input(
            "reference",
            format!(
                "has {} entries but the session takes {n_points} points",
                r.len()
            ),
        ));
    }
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
    Ok(point_of_handle
        .iter()
        .map(|&i| r[i.get()].clone())
        .collect())
}

/// The anchor vertices: a list as given, or found from the handles.
fn resolve_anchors(
    mesh: &Mesh,
    atts: &[Attachment],
    anchors: &Anchors,
    options: &DeformOptions,
) -> Vec<usize> {
    match anchors {
        Anchors::List(l) => l.clone(),
        Anchors::Auto => {
            let mut verts = Vec::new();
            let mut pts = Vec::new();
            for a in atts {
                match *a {
                    Attachment::Vertex(v) => verts.push(v),
                    Attachment::Triangle { vertices, .. } => verts.extend(vertices),
                }
                if let Some(p) = a.point(&mesh.positions) {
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
    }
}

/// The expression model at the handles ([`crate::expression`]), in the projection frame,
/// and the face frame it was carried over in.
fn handle_expression(
    model: &[[f64; 3]],
    mouth: [HandleId; 2],
    config: &RigConfig,
) -> Result<(HandleModel, FaceFrame), RigError> {
    let frame = FaceFrame::new(
        model[mouth[0].get()],
        model[mouth[1].get()],
        config.projection.right,
        config.projection.up,
    );
    let shipped = expression::model()?;
    Ok((shipped.at_handles(model, &frame), frame))
}

/// The joint pose-and-expression fit's noise, mouth widths: the size of
/// what the expression basis does not explain.
const EXPRESSION_NOISE: f64 = 0.01;

/// Per handle, its rigidity prior for the pose fit. Dense handle sets (at
/// least [`DENSE_HANDLES`]: MediaPipe's, a custom list spread over the face)
/// take the prior learned from how much the expression model's points move
/// ([`HandleModel::rigidity`]); sparse ones (16 features) keep the regions
/// of [`crate::landmarks::rigidity`]. On the ICT expressions the
/// learned prior is as good for 16 points, but on faces whose proportions
/// differ from ICT's (the procedural sample) the mouth-width face
/// coordinates carry a few points' weights badly, and with 16 points each
/// weight matters.
fn rigidity_priors(model: &[[f64; 3]], handles: &HandleModel, frame: &FaceFrame) -> Vec<f64> {
    if model.len() >= DENSE_HANDLES {
        return handles.rigidity(frame.width);
    }
    let [right, up, _] = frame.axes;
    model
        .iter()
        .map(|&p| crate::landmarks::rigidity(p, frame.mouth, frame.width, up, right))
        .collect()
}

/// Handles from which a rig counts as dense (see [`rigidity_priors`]).
pub(super) const DENSE_HANDLES: usize = 28;

/// The pose fit's projection: weak perspective, or the session's camera.
fn projection(config: &RigConfig) -> Result<Projection, RigError> {
    let Some(c) = config.camera else {
        return Ok(Projection::Weak);
    };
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
    Ok(Projection::Perspective {
        focal_px: c.focal_px,
        center,
    })
}

/// Mesh to camera axes: rows right, up (made orthogonal to right), right × up.
fn camera_basis(config: &RigConfig) -> nalgebra::Matrix3<f64> {
    let right = crate::geom::normalize_or(config.projection.right, [1.0, 0.0, 0.0]);
    let up = crate::geom::normalize_or(config.projection.up, [0.0, 1.0, 0.0]);
    let up_o = crate::geom::normalize_or(
        crate::geom::sub(up, crate::geom::scale(right, crate::geom::dot(up, right))),
        up,
    );
    let toward = crate::geom::cross(right, up_o);
    nalgebra::Matrix3::new(
        right[0], right[1], right[2], up_o[0], up_o[1], up_o[2], toward[0], toward[1], toward[2],
    )
}

/// See [`Rig::image_extent`].
pub(super) fn image_extent(
    config: &RigConfig,
    reference_px: Option<&[Option<[f64; 2]>]>,
) -> Option<f64> {
    if let Some((w, h)) = config.image_size {
        return Some(f64::from(w.max(h)));
    }
    let pts: Vec<[f64; 2]> = reference_px?.iter().flatten().copied().collect();
    let lo = pts
        .iter()
        .fold([f64::INFINITY; 2], |a, p| [a[0].min(p[0]), a[1].min(p[1])]);
    let hi = pts.iter().fold([f64::NEG_INFINITY; 2], |a, p| {
        [a[0].max(p[0]), a[1].max(p[1])]
    });
    let d = ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2)).sqrt();
    (d.is_finite() && d > 0.0).then_some(d)
}
