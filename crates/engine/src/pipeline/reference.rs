//! A rig's neutral reference: rebasing on another frame, the reference's
//! expression estimated and taken away, the neutral's pose fit, and a
//! stream's refined (calmer) neutral.

use super::pose_model::{DENSE_HANDLES, PoseModel, mat_apply};
use super::rig::{Neutral, image_extent, reference_per_handle};
use super::{HeadPoseMode, NeutralMode, ReferenceExpression, Rig, RigError, RigReference, input};
use crate::index::PointId;
use crate::pose::{self, FitSettings, PoseKind, Projection};
use crate::transfer::Transfer;

/// The reference estimate's second-pass noise, in units of the first
/// pass's residual per coordinate ([`PoseModel::estimate_expression`]). Chosen on
/// the Megamind clip (a cartoon face far from the mesh's: 1 read its shape
/// as a 7σ expression, 10 removed nearly nothing) and the held-out talking
/// reference of `visage-bench` ("A neutral that is neutral"); the
/// development references do not move between 1 and 30.
pub(super) const IDENTITY_NOISE: f64 = 3.0;

/// See [`Rig::refine`].
pub(super) const REFINE_FRACTION: f64 = 0.8;

/// See [`Rig::refine`].
pub(super) const REFINE_RESIDUAL: f64 = 1.25;

/// See [`Rig::refine`].
pub(super) const REFINE_SAME_FACE: f64 = 1.25;

/// Gives `r` the reference poses of `origin`, so head poses stay relative to `origin`'s frame.
pub(super) fn keep_pose(r: &mut RigReference, origin: &RigReference) {
    if let (Some(c), Some(n)) = (&mut r.neutral, &origin.neutral) {
        c.pose2 = n.pose2;
        c.kind2 = n.kind2;
        if let (Some((_, p)), Some((_, q))) = (&mut c.model3, &n.model3) {
            *p = *q;
        }
    }
}

/// RMS over the points of their distance, mesh units.
pub(super) fn rms_apart(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    use crate::geom::{dot, sub};
    let n = a.len().max(1) as f64;
    (a.iter()
        .zip(b)
        .map(|(&x, &y)| dot(sub(x, y), sub(x, y)))
        .sum::<f64>()
        / n)
        .sqrt()
}

/// The soft threshold of the reference estimate, in units of its residual
/// ([`PoseModel::estimate_expression`]), for a reference with depth and one in 2D
/// (where the basis gives the depth, so it explains more of a face's shape):
/// chosen so MediaPipe's canonical face, a neutral face that is not the
/// mesh's, keeps nothing taken away (it reads as 0.099 for a 0.333 residual
/// in 3D, 0.178 for 0.255 in 2D).
pub(super) const IDENTITY_LEAK: [f64; 2] = [0.35, 0.8];

impl Rig {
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

    pub(super) fn rebase_field(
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
            NeutralMode::Estimate => match self.pose.estimate_expression(&per_handle) {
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
            match self.pose.fit_neutral(&per_handle, offsets) {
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
            && e.residual <= REFINE_RESIDUAL * now.residual + self.pose.expression_noise;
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
}

impl PoseModel {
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
        use crate::geom::{dot, sub};
        let mut basis = self.expression_basis();
        // sparse rigs fit the pose plainly and the coefficients at that pose: with few points the
        // basis could mimic a head turn
        if self.model_cam.len() < DENSE_HANDLES {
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
            *o = crate::geom::scale(*o, keep);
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
        use crate::geom::add;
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

    /// The neutral face in the head frame, fitted to the reference frame (per handle, all
    /// present): the mesh's handles, carried onto the reference's points under its pose, less the
    /// estimated expression `offsets` (camera axes; `None`: the reference is the neutral).
    fn fit_neutral(
        &self,
        reference: &[Option<Vec<f64>>],
        offsets: Option<&[[f64; 3]]>,
    ) -> Result<Neutral, RigError> {
        use crate::geom::{add, sub};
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
}
