//! Building a [`Rig`]: the point map, anchors, the factored session, the
//! pose model and the neutral frame.

use super::pose_model::PoseModel;
use super::stream::StreamPool;
use super::{
    Anchors, HandleSpec, HeadPoseMode, NeutralMode, RigConfig, RigError, RigSpec, RigidityPrior,
    input,
};
use crate::deform::anchors::{AUTO_ANCHOR_FACTOR, auto_anchors};
use crate::deform::{Attachment, DeformError, DeformOptions, DeformationSession};

use crate::geom::norm;
use crate::index::{HandleId, PointId};
use crate::mesh::Mesh;
use crate::pose::{self, FitSettings, Pose, PoseKind};
use crate::transfer::Transfer;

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
    /// The pose fit's model of the handles.
    pub(super) pose: PoseModel,
    /// The mouth corners' handles.
    pub(super) mouth: [HandleId; 2],
    /// What the rig takes from the session's neutral reference frame.
    pub(super) reference: RigReference,
    /// The settings, as resolved at build (`head_pose` may step back to
    /// `ignore` where a pose cannot be had).
    pub(super) config: RigConfig,
    /// Bounding-box diagonal of the handles' rest positions, mesh units.
    pub(super) face_size: f64,
    /// Streams for unnamed single frames and batches, reused so a frame
    /// starts warm.
    pub(super) pool: StreamPool,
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
    /// The size of the video frames this reference expects, pixels: the
    /// session's reference image's larger side, else the diagonal of the
    /// reference points' bounding box (`None` without either).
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

    /// The paper's transfer (scale, reference points) on this frame.
    pub fn transfer(&self) -> &Transfer {
        &self.transfer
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
        let pose = PoseModel::new(&model, mouth, &config)?;
        let (lo, hi) = crate::mesh::bounds(&model);
        let face_size = norm(crate::geom::sub(hi, lo)).max(f64::MIN_POSITIVE);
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
            pose,
            session,
            handle_of_point: points.handle_of_point,
            point_of_handle: points.point_of_handle,
            model,
            config,
            face_size,
            pool: StreamPool::default(),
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
            rig.pose
                .apply_rigidity(&rig.point_of_handle, &rig.config.rigidity);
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
            .zip(self.pose.prior.iter().copied())
            .collect()
    }

    /// Number of input points a frame gives.
    pub fn point_count(&self) -> usize {
        self.handle_of_point.len()
    }

    /// Per input point, its handle (`None`: not attached).
    pub fn handle_of_point(&self) -> &[Option<HandleId>] {
        &self.handle_of_point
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
                prior[i] = self.pose.prior[i];
            }
        }
        let fit = pose::fit_2d(
            &neutral.model2,
            &pts,
            &prior,
            self.pose.projection,
            &FitSettings::default(),
        )
        .ok()?;
        Some(
            self.handle_of_point
                .iter()
                .map(|h| {
                    h.map(|i| {
                        pose::project(&fit.pose, self.pose.projection, neutral.model2[i.get()])
                    })
                })
                .collect(),
        )
    }

    /// Whether frames of absolute points get a pose fit.
    pub fn removes_head_pose(&self) -> bool {
        self.reference.neutral.is_some()
    }

    /// Bounding-box diagonal of the handles' rest positions, mesh units.
    pub fn face_size(&self) -> f64 {
        self.face_size
    }

    /// The rig's settings.
    pub fn config(&self) -> &RigConfig {
        &self.config
    }

    /// Bytes held by the pooled streams beyond their frame vectors.
    pub fn pool_bytes(&self) -> usize {
        self.pool.bytes()
    }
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

/// The size of the video frames this reference expects, pixels: the
/// session's reference image's larger side, else the diagonal of the
/// reference points' bounding box (`None` without either).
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
