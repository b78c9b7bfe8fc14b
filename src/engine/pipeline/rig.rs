//! Building a [`Rig`]: the point map, anchors, the factored session, the
//! pose model and the neutral frame.

use super::stream::PoolSlot;
use super::{Anchors, HandleSpec, HeadPoseMode, NeutralMode, RigConfig, RigError, RigSpec, input};
use crate::engine::deform::anchors::{AUTO_ANCHOR_FACTOR, auto_anchors};
use crate::engine::deform::{Attachment, DeformError, DeformOptions, DeformationSession};
use crate::engine::expression::{self, FaceFrame, HandleModel};
use crate::engine::geom::norm;
use crate::engine::index::{HandleId, PointId};
use crate::engine::mesh::Mesh;
use crate::engine::pose::{self, FitSettings, Pose, PoseKind, Projection};
use crate::engine::transfer::Transfer;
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
    #[allow(dead_code)]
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
/// model ([`crate::engine::expression`]) fitted to the frame jointly with the head pose. The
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
        let (lo, hi) = crate::engine::mesh::bounds(&model);
        let face_size = norm(crate::engine::geom::sub(hi, lo)).max(f64::MIN_POSITIVE);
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
        Ok(rig)
    }

    /// This rig on another reference frame, a detected one (a detection track's first frame):
    /// `reference` gives, per input point, its position in that frame (`[x, y]` or `[x, y, z]`
    /// pixels, y down; `None` for a point not seen). Its neutral is estimated unless the session
    /// chose `neutral: reference` ([`NeutralMode::by_source`]). Cheap: the factored system is
    /// shared, only the transfer, the estimate and the neutral's pose fit are made again.
    ///
    /// # Errors
    /// [`RigError`] when the frame does not fit this rig (its length, a value, too few points for
    /// the pose fit of an explicit `head_pose: remove` or `neutral: estimate`).
    pub fn rebase(&self, reference: &[Option<Vec<f64>>]) -> Result<RigReference, RigError> {
        self.rebase_field(reference, "reference", true)
    }

    fn rebase_field(
        &self,
        reference: &[Option<Vec<f64>>],
        field: &'static str,
        detected: bool,
    ) -> Result<RigReference, RigError> {
        let per_handle =
            reference_per_handle(&self.handle_of_point, &self.point_of_handle, reference)?;
        let ref2: Option<Vec<[f64; 2]>> = per_handle
            .iter()
            .map(|p| p.as_ref().map(|p| [p[0], p[1]]))
            .collect();
        let Some(ref2) = ref2 else {
            return Err(input(
                field,
                "every attached point needs a reference position (the neutral frame's point)",
            ));
        };
        let transfer = Transfer::new(
            Some(&ref2),
            &self.model,
            [self.mouth[0].get(), self.mouth[1].get()],
            self.config.projection,
            self.config.scale,
        )?;
        let mode = NeutralMode::by_source(self.config.neutral, detected);
        let estimate = match mode {
            NeutralMode::Reference => None,
            NeutralMode::Estimate => match self.estimate_expression(&per_handle) {
                Ok(e) => Some(e),
                Err(_) if self.config.neutral.is_none() => None,
                Err(e) => {
                    return Err(input(
                        "neutral",
                        format!("estimate needs the reference's head pose: {e}"),
                    ));
                }
            },
        };
        let offsets = estimate.as_ref().map(|(_, cam)| cam.as_slice());
        let neutral = if self.config.head_pose == HeadPoseMode::Remove {
            match self.fit_neutral(&per_handle, offsets) {
                Ok(n) => Some(n),
                Err(_) if !self.config.head_pose_explicit && self.point_of_handle.len() < 4 => None,
                Err(e) => return Err(e),
            }
        } else {
            None
        };
        let reference_px: Vec<Option<[f64; 2]>> = reference
            .iter()
            .map(|p| p.as_ref().filter(|p| p.len() >= 2).map(|p| [p[0], p[1]]))
            .collect();
        let image_extent = image_extent(&self.config, Some(&reference_px));
        let depth = per_handle
            .iter()
            .map(|p| p.as_ref().filter(|p| p.len() == 3).map(|p| p[2]))
            .collect();
        Ok(RigReference {
            transfer,
            neutral,
            reference_px: Some(reference_px),
            image_extent,
            depth,
            mode,
            expression: estimate.map(|(e, _)| e),
        })
    }

    /// The expression on a reference frame (per handle, all present), fitted jointly with its head
    /// pose against the mesh's handles; with it, the offsets in camera axes.
    ///
    /// Two passes. The first fits with the frames' noise (what the basis does not explain of one
    /// person's expression). What it leaves on a reference is mostly the person's own face shape
    /// against the mesh's, which the basis must not take for expression; so the second pass
    /// refits with that residual as the noise ([`IDENTITY_NOISE`] times its RMS per coordinate,
    /// at least the frames' noise), which shrinks the coefficients the data do not clearly call
    /// for. On the mesh's own face the residual is small and the passes agree.
    ///
    /// Even so, another person's neutral face has the basis explain part of its shape (measured:
    /// MediaPipe's canonical face, neutral, reads as an expression of 0.3 times its residual). So
    /// the estimate is shrunk by [`IDENTITY_LEAK`] times the residual (a soft threshold on its
    /// size): a neutral reference of another face keeps nothing taken away, a reference whose
    /// expression is clearly beyond its shape keeps the excess.
    fn estimate_expression(
        &self,
        reference: &[Option<Vec<f64>>],
    ) -> Result<(ReferenceExpression, Vec<[f64; 3]>), RigError> {
        use crate::engine::geom::{dot, sub};
        let mut basis = self.expression_basis();
        // sparse rigs fit the pose plainly and the coefficients at that pose: with few points the
        // basis could mimic a head turn
        if self.model.len() < DENSE_HANDLES {
            basis.alternations = 1;
        }
        let n = self.model_cam.len().max(1) as f64;
        let rms =
            |v: &mut dyn Iterator<Item = [f64; 3]>| (v.map(|x| dot(x, x)).sum::<f64>() / n).sqrt();
        let (first, head) = self.reference_fit(reference, &basis)?;
        let left = rms(&mut head.iter().zip(&first.offsets).map(|(&q, &o)| sub(q, o)));
        basis.noise = basis.noise.max(IDENTITY_NOISE * left / 3f64.sqrt());
        let (mut fit, head) = self.reference_fit(reference, &basis)?;
        let size = rms(&mut fit.offsets.iter().copied());
        let residual = rms(&mut head.iter().zip(&fit.offsets).map(|(&q, &o)| sub(q, o)));
        // what another face's shape alone would have the basis explain is not taken away
        let keep = if size > 0.0 {
            let depth = reference
                .iter()
                .all(|p| p.as_ref().is_some_and(|p| p.len() == 3));
            let leak = IDENTITY_LEAK[usize::from(!depth)];
            ((size - leak * residual) / size).max(0.0)
        } else {
            0.0
        };
        for c in &mut fit.coefficients {
            *c *= keep;
        }
        for o in &mut fit.offsets {
            *o = crate::engine::geom::scale(*o, keep);
        }
        let bt = self.basis.transpose();
        let expression = ReferenceExpression {
            size: keep * size,
            residual,
            offsets: fit.offsets.iter().map(|&o| mat_apply(&bt, o)).collect(),
            coefficients: fit.coefficients,
        };
        Ok((expression, fit.offsets))
    }

    /// The joint fit of a reference frame (3D when every point has depth), and each handle's
    /// head-frame offset from the mesh's rest position, camera axes, mesh units.
    fn reference_fit(
        &self,
        reference: &[Option<Vec<f64>>],
        basis: &pose::ExpressionBasis<'_>,
    ) -> Result<(pose::ExpressionFit, Vec<[f64; 3]>), RigError> {
        use crate::engine::geom::add;
        let coord = |p: &Option<Vec<f64>>, k: usize| p.as_ref().map_or(0.0, |p| p[k]);
        let depth = reference
            .iter()
            .all(|p| p.as_ref().is_some_and(|p| p.len() == 3));
        if depth {
            let pts: Vec<[f64; 3]> = reference
                .iter()
                .map(|p| [coord(p, 0), coord(p, 1), coord(p, 2)])
                .collect();
            let fit = pose::fit_3d_with_expression(
                &self.model_cam,
                &pts,
                &self.prior,
                basis,
                &FitSettings::landmarks_3d(),
            )?;
            let head = self
                .model_cam
                .iter()
                .zip(&pts)
                .map(|(&x, &y)| pose::head_displacement_3d(&fit.fit.pose, x, y))
                .collect();
            return Ok((fit, head));
        }
        let pts: Vec<[f64; 2]> = reference
            .iter()
            .map(|p| [coord(p, 0), coord(p, 1)])
            .collect();
        let fit = pose::fit_2d_with_expression(
            &self.model_cam,
            &pts,
            &self.prior,
            self.projection,
            basis,
            &FitSettings::default(),
        )?;
        let head = self
            .model_cam
            .iter()
            .zip(&pts)
            .zip(&fit.offsets)
            .map(|((&x, &u), &o)| {
                add(
                    o,
                    pose::head_displacement(&fit.fit.pose, self.projection, add(x, o), u),
                )
            })
            .collect();
        Ok((fit, head))
    }

    /// A stream's neutral refined by one frame (`neutral_refine`): `frame` (per input point, as
    /// for [`Rig::rebase`]) becomes the new reference when its estimated expression is clearly
    /// smaller than the current one's, under [`REFINE_FRACTION`] of its size, and fits no worse
    /// (a residual at most [`REFINE_RESIDUAL`] times the current's, plus the frames' noise: a poor
    /// detection or an expression the model cannot explain fits worse), and is the same face (its
    /// neutral within [`REFINE_SAME_FACE`] times the two expressions' sizes of the current
    /// neutral: a scene cut to another face is not a neutral). So a clip that starts mid-word settles on
    /// its calmest frame. `None`: keep the current neutral (also when the frame misses an attached point,
    /// or the current neutral has no estimate to compare with).
    pub fn refine(
        &self,
        current: &RigReference,
        frame: &[Option<Vec<f64>>],
    ) -> Option<RigReference> {
        let now = current.expression()?;
        let seen = |k: &PointId| frame.get(k.get()).is_some_and(Option::is_some);
        if !self.point_of_handle.iter().all(seen) {
            return None;
        }
        let mut candidate = self.rebase(frame).ok()?;
        let e = candidate.expression()?;
        let calmer = e.size < REFINE_FRACTION * now.size
            && e.residual <= REFINE_RESIDUAL * now.residual + self.expression_noise;
        // the same face: the two neutrals differ by no more than the two expressions could
        let apart = match (&candidate.neutral, &current.neutral) {
            (Some(a), Some(b)) => rms_apart(&a.model2, &b.model2),
            _ => 0.0,
        };
        if !(calmer && apart <= REFINE_SAME_FACE * (e.size + now.size)) {
            return None;
        }
        keep_pose(&mut candidate, current);
        Some(candidate)
    }

    /// [`Rig::rebase`] on `frame`, with the head pose kept relative to `origin` (a stream's first
    /// reference): how a stored refined neutral ([`Rig::refine`]) is made again.
    ///
    /// # Errors
    /// As [`Rig::rebase`].
    pub fn rebase_keeping_pose(
        &self,
        frame: &[Option<Vec<f64>>],
        origin: &RigReference,
    ) -> Result<RigReference, RigError> {
        let mut r = self.rebase(frame)?;
        keep_pose(&mut r, origin);
        Ok(r)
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

    /// Replaces each handle's rigidity prior by `weight(point id, current
    /// prior)`; a weight that is negative or not finite counts as 0. The
    /// reference frame's own fit, made at build, keeps the priors it had;
    /// `visage bench` compares priors with it.
    pub fn set_rigidity(&mut self, weight: impl Fn(usize, f64) -> f64) {
        for (p, w) in self.point_of_handle.iter().zip(self.prior.iter_mut()) {
            let x = weight(p.get(), *w);
            *w = if x.is_finite() && x > 0.0 { x } else { 0.0 };
        }
    }

    /// The neutral face in the head frame, fitted to the reference frame (per handle, all
    /// present): the mesh's handles, carried onto the reference's points under its pose, less the
    /// estimated expression `offsets` (camera axes; `None`: the reference is the neutral).
    fn fit_neutral(
        &self,
        reference: &[Option<Vec<f64>>],
        offsets: Option<&[[f64; 3]]>,
    ) -> Result<Neutral, RigError> {
        use crate::engine::geom::{add, sub};
        let settings = FitSettings::default();
        let zero = vec![[0.0; 3]; self.model_cam.len()];
        let offsets = offsets.unwrap_or(&zero);
        // the reference's expression on the mesh's handles
        let expressed: Vec<[f64; 3]> = self
            .model_cam
            .iter()
            .zip(offsets)
            .map(|(&x, &o)| add(x, o))
            .collect();
        let pts2: Vec<[f64; 2]> = reference
            .iter()
            .map(|p| p.as_ref().map_or([0.0; 2], |p| [p[0], p[1]]))
            .collect();
        let kind2 = match self.projection {
            Projection::Weak => PoseKind::Weak,
            Projection::Perspective { .. } => PoseKind::Perspective,
        };
        let fit = pose::fit_2d(&expressed, &pts2, &self.prior, self.projection, &settings)
            .map_err(|e| input("reference", format!("the neutral frame's head pose: {e}")))?;
        let model2: Vec<[f64; 3]> = expressed
            .iter()
            .zip(&pts2)
            .zip(offsets)
            .map(|((&x, &u), &o)| {
                sub(
                    add(x, pose::head_displacement(&fit.pose, self.projection, x, u)),
                    o,
                )
            })
            .collect();
        let on_reference = |m: &[[f64; 3]]| -> Vec<[f64; 3]> {
            m.iter().zip(offsets).map(|(&x, &o)| add(x, o)).collect()
        };
        let pose2 = pose::fit_2d(
            &on_reference(&model2),
            &pts2,
            &self.prior,
            self.projection,
            &settings,
        )?
        .pose;
        let model3 = if reference
            .iter()
            .all(|p| p.as_ref().is_some_and(|p| p.len() == 3))
        {
            let pts3: Vec<[f64; 3]> = reference
                .iter()
                .map(|p| p.as_ref().map_or([0.0; 3], |p| [p[0], p[1], p[2]]))
                .collect();
            let fit = pose::fit_3d(&expressed, &pts3, &self.prior, &settings)?;
            let m3: Vec<[f64; 3]> = expressed
                .iter()
                .zip(&pts3)
                .zip(offsets)
                .map(|((&x, &y), &o)| sub(add(x, pose::head_displacement_3d(&fit.pose, x, y)), o))
                .collect();
            let p3 = pose::fit_3d(&on_reference(&m3), &pts3, &self.prior, &settings)?.pose;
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
fn reference_per_handle(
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

/// The expression model at the handles ([`crate::engine::expression`]), in the projection frame,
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
/// of [`crate::engine::landmarks::rigidity`]. On the ICT expressions the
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
        .map(|&p| crate::engine::landmarks::rigidity(p, frame.mouth, frame.width, up, right))
        .collect()
}

/// The reference estimate's second-pass noise, in units of the first
/// pass's residual per coordinate ([`Rig::estimate_expression`]). Chosen on
/// the Megamind clip (a cartoon face far from the mesh's: 1 read its shape
/// as a 7σ expression, 10 removed nearly nothing) and the held-out talking
/// reference of `visage bench` ("A neutral that is neutral"); the
/// development references do not move between 1 and 30.
const IDENTITY_NOISE: f64 = 3.0;

/// See [`Rig::refine`].
pub const REFINE_FRACTION: f64 = 0.8;
/// See [`Rig::refine`].
pub const REFINE_RESIDUAL: f64 = 1.25;
/// See [`Rig::refine`].
pub const REFINE_SAME_FACE: f64 = 1.25;

/// Gives `r` the reference poses of `origin`, so head poses stay relative to `origin`'s frame.
fn keep_pose(r: &mut RigReference, origin: &RigReference) {
    if let (Some(c), Some(n)) = (&mut r.neutral, &origin.neutral) {
        c.pose2 = n.pose2;
        c.kind2 = n.kind2;
        if let (Some((_, p)), Some((_, q))) = (&mut c.model3, &n.model3) {
            *p = *q;
        }
    }
}

/// RMS over the points of their distance, mesh units.
fn rms_apart(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    use crate::engine::geom::{dot, sub};
    let n = a.len().max(1) as f64;
    (a.iter()
        .zip(b)
        .map(|(&x, &y)| dot(sub(x, y), sub(x, y)))
        .sum::<f64>()
        / n)
        .sqrt()
}

/// The soft threshold of the reference estimate, in units of its residual
/// ([`Rig::estimate_expression`]), for a reference with depth and one in 2D
/// (where the basis gives the depth, so it explains more of a face's shape):
/// chosen so MediaPipe's canonical face, a neutral face that is not the
/// mesh's, keeps nothing taken away (it reads as 0.099 for a 0.333 residual
/// in 3D, 0.178 for 0.255 in 2D).
const IDENTITY_LEAK: [f64; 2] = [0.35, 0.8];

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
    let right = crate::engine::geom::normalize_or(config.projection.right, [1.0, 0.0, 0.0]);
    let up = crate::engine::geom::normalize_or(config.projection.up, [0.0, 1.0, 0.0]);
    let up_o = crate::engine::geom::normalize_or(
        crate::engine::geom::sub(
            up,
            crate::engine::geom::scale(right, crate::engine::geom::dot(up, right)),
        ),
        up,
    );
    let toward = crate::engine::geom::cross(right, up_o);
    nalgebra::Matrix3::new(
        right[0], right[1], right[2], up_o[0], up_o[1], up_o[2], toward[0], toward[1], toward[2],
    )
}

/// See [`Rig::image_extent`].
fn image_extent(config: &RigConfig, reference_px: Option<&[Option<[f64; 2]>]>) -> Option<f64> {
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
