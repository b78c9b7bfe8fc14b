//! A posed frame: the robust pose fit of absolute points (jointly with the expression on dense
//! rigs), the pose a frame may trust, and the stream's temporal priors on pose and expression.

use super::pose_model::{PoseModel, mat_apply};
use super::rig::Neutral;
use super::{HeadPose, Quality, RigError};
use crate::pose::{self, FitSettings, Pose, PoseError, PoseKind};
use crate::smoothing::{OneEuro, OneEuroState};

/// What a frame's displacement step records beside the displacements:
/// which handles were measured, the frame's quality, its head pose.
pub(super) struct Notes<'a> {
    pub(super) present: &'a mut [bool],
    pub(super) quality: &'a mut Quality,
    pub(super) head_pose: &'a mut Option<HeadPose>,
}

/// The stream's pose state that a posed frame reads and updates: its last
/// trusted pose, the temporal prior on the reported pose, and the
/// expression memory of the joint fit.
pub(super) struct PoseState<'a> {
    pub(super) last: &'a mut Option<Pose>,
    pub(super) prior: PosePrior<'a>,
    pub(super) memory: ExpressionMemory<'a>,
}

impl PoseModel {
    /// The pose to use for a frame: the fit when enough rigid points support
    /// it and it is plausible (within 75° and a factor 4 of scale of the
    /// reference), else the stream's last trusted pose (`pose_held`).
    /// Records the fit's RMS.
    fn trusted(
        &self,
        fit: Result<pose::PoseFit, PoseError>,
        present: &[bool],
        (reference, kind): (&Pose, PoseKind),
        min_rigid: usize,
        last: &mut Option<Pose>,
        quality: &mut Quality,
    ) -> Result<pose::PoseFit, RigError> {
        let top = self.prior.iter().copied().fold(0.0, f64::max);
        let rigid = present
            .iter()
            .zip(&self.prior)
            .filter(|(p, w)| **p && **w >= pose::RIGID_FRACTION * top)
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

    /// [`Rig`]'s posed displacements with depth (`p`: per handle, pixels): the 3D fit (jointly with
    /// the expression on dense rigs) against the neutral `model3`.
    pub(super) fn posed_3d(
        &self,
        p: &[Option<[f64; 3]>],
        model3: &[[f64; 3]],
        pose3: &Pose,
        notes: &mut Notes<'_>,
        state: &mut PoseState<'_>,
    ) -> Result<(pose::PoseFit, Vec<[f64; 3]>), RigError> {
        let present = &mut *notes.present;
        let h = present.len();
        let bt = self.basis.transpose();
        let pts: Vec<[f64; 3]> = (0..h)
            .map(|k| {
                present[k] = p[k].is_some();
                p[k].unwrap_or([0.0; 3])
            })
            .collect();
        let prior = self.prior_of(present);
        let dense = self.joint_fit(present, 3);
        let previous = state.memory.previous().filter(|_| dense);
        let joint = if dense {
            pose::fit_3d_with_expression(
                model3,
                &pts,
                &prior,
                &self.dense_basis(previous.as_ref()),
                &FitSettings::landmarks_3d(),
            )
        } else {
            pose::fit_3d(model3, &pts, &prior, &FitSettings::default())
                .map(pose::ExpressionFit::plain)
        };
        state
            .memory
            .remember_fit(joint.as_ref().ok().filter(|_| dense));
        let offsets = joint
            .as_ref()
            .map_or_else(|_| vec![[0.0; 3]; h], |j| j.offsets.clone());
        let fit = joint.map(|j| j.fit);
        let fit = self.trusted(
            fit,
            present,
            (pose3, PoseKind::Similarity3d),
            3,
            state.last,
            notes.quality,
        )?;
        // the prior steadies the pose the client gets; the expression is
        // taken at the frame's own fit (see `PosePrior`)
        let reported = state.prior.apply(fit.pose, model3, false);
        *notes.head_pose =
            Some(self.to_head_pose(pose::relative(pose3, &reported, PoseKind::Similarity3d)));
        let q: Vec<[f64; 3]> = (0..h)
            .map(|k| pose::head_displacement_3d(&fit.pose, model3[k], pts[k]))
            .collect();
        record_expression(notes.quality, &q, &offsets, present);
        let d = q.iter().map(|&x| mat_apply(&bt, x)).collect();
        Ok((fit, d))
    }

    /// [`Rig`]'s posed displacements in the image (`points`: per handle, pixels): the 2D fit against the
    /// neutral's `model2`, with the expression jointly (dense rigs) or at
    /// the fitted pose for its depth only (sparse rigs).
    pub(super) fn posed_2d(
        &self,
        points: &[Option<[f64; 2]>],
        neutral: &Neutral,
        notes: &mut Notes<'_>,
        state: &mut PoseState<'_>,
    ) -> Result<(pose::PoseFit, Vec<[f64; 3]>), RigError> {
        let present = &mut *notes.present;
        let h = present.len();
        let bt = self.basis.transpose();
        let pts: Vec<[f64; 2]> = points
            .iter()
            .zip(present.iter_mut())
            .map(|(q, seen)| {
                *seen = q.is_some();
                q.unwrap_or([0.0; 2])
            })
            .collect();
        let prior = self.prior_of(present);
        // dense rigs fit pose and expression together; sparse ones fit the
        // pose plainly and the expression at that pose, for its depth only
        let dense = self.joint_fit(present, 2);
        let previous = state.memory.previous().filter(|_| dense);
        let basis = if dense {
            self.dense_basis(previous.as_ref())
        } else {
            self.depth_basis()
        };
        let joint = pose::fit_2d_with_expression(
            &neutral.model2,
            &pts,
            &prior,
            self.projection,
            &basis,
            &FitSettings::default(),
        );
        let offsets = joint
            .as_ref()
            .map_or_else(|_| vec![[0.0; 3]; h], |j| j.offsets.clone());
        state
            .memory
            .remember_fit(joint.as_ref().ok().filter(|_| dense));
        let fit = joint.map(|j| j.fit);
        let fit = self.trusted(
            fit,
            present,
            (&neutral.pose2, neutral.kind2),
            4,
            state.last,
            notes.quality,
        )?;
        let metric = matches!(self.projection, pose::Projection::Perspective { .. });
        let reported = state.prior.apply(fit.pose, &neutral.model2, metric);
        *notes.head_pose =
            Some(self.to_head_pose(pose::relative(&neutral.pose2, &reported, neutral.kind2)));
        // the basis gives the expression's depth; the rest of the image
        // residual is taken in the head's image plane
        let mut q: Vec<[f64; 3]> = (0..h)
            .map(|k| {
                let o = offsets[k];
                let at = crate::geom::add(neutral.model2[k], o);
                let x = pose::head_displacement(&fit.pose, self.projection, at, pts[k]);
                crate::geom::add(o, x)
            })
            .collect();
        record_expression(notes.quality, &q, &offsets, present);
        if !dense {
            // a sparse rig's depth reads the image motion but does not
            // reach the mesh (see `depth_basis`)
            q.iter_mut().for_each(|x| x[2] = 0.0);
        }
        let d = q.iter().map(|&x| mat_apply(&bt, x)).collect();
        Ok((fit, d))
    }
}

/// Records how much of the head-frame motion `q` the expression offsets
/// explain, over the handles present (see [`Quality::expression_share`]).
fn record_expression(
    quality: &mut Quality,
    q: &[[f64; 3]],
    offsets: &[[f64; 3]],
    present: &[bool],
) {
    let (mut total, mut left, mut n) = (0.0, 0.0, 0usize);
    for ((x, o), &p) in q.iter().zip(offsets).zip(present) {
        if p {
            total += crate::geom::dot(*x, *x);
            let r = crate::geom::sub(*x, *o);
            left += crate::geom::dot(r, r);
            n += 1;
        }
    }
    if n > 0 && offsets.iter().any(|o| *o != [0.0; 3]) {
        quality.expression_residual = Some((left / n as f64).sqrt());
        quality.expression_share = Some(if total > 0.0 {
            (1.0 - left / total).clamp(0.0, 1.0)
        } else {
            0.0
        });
    }
}

/// A stream's temporal prior on a dense joint fit's expression
/// coefficients (`expression_drift`): the last frame's coefficients and
/// capture time. The coefficients move the mesh only through the pose they
/// imply and, for 2D points, the depth they give them (the points' own
/// motion is read from each frame), so the prior steadies the pose and the
/// depth that 2D points cannot show, and leaves the measured motion as it
/// is.
pub(super) struct ExpressionMemory<'a> {
    /// How far a coefficient may move in one frame at 30 frames/s, as a
    /// fraction of its prior scale (`None`: off).
    pub(super) drift: Option<f64>,
    /// This frame's capture time, seconds.
    pub(super) time: Option<f64>,
    pub(super) last: &'a mut Option<(Vec<f64>, Option<f64>)>,
}

impl ExpressionMemory<'_> {
    /// The previous coefficients and the drift since them: `drift` times
    /// the square root of the frames elapsed (a random walk; one frame when
    /// either time is unknown), `None` when off, when there is no previous
    /// frame, or when more than [`FORGET_AFTER_S`] passed.
    fn previous(&self) -> Option<(Vec<f64>, f64)> {
        let drift = self.drift?;
        let (c, then) = self.last.as_ref()?;
        let frames = match (then, self.time) {
            (Some(a), Some(b)) if b - a > FORGET_AFTER_S => return None,
            (Some(a), Some(b)) if b > *a => (b - a) * 30.0,
            _ => 1.0,
        };
        Some((c.clone(), drift * frames.sqrt()))
    }

    /// Keeps a dense joint fit's coefficients for the next frame (or
    /// forgets, on a frame without one).
    fn remember_fit(&mut self, joint: Option<&pose::ExpressionFit>) {
        *self.last = joint
            .filter(|_| self.drift.is_some())
            .map(|j| (j.coefficients.clone(), self.time));
    }
}

/// A stream's expression prior forgets frames older than this, seconds.
const FORGET_AFTER_S: f64 = 1.0;

/// A stream's temporal prior on the head pose for one frame: its One-Euro
/// settings (`None`: off), the frame's capture time, seconds, and the
/// stream's filter state. It steadies the head pose a frame reports (which
/// drives the mesh's node); the expression is still taken in the frame's
/// own fitted head frame. Taking it in the filtered frame instead was
/// measured worse: on a still head with noisy points the per-frame fit
/// removes the rigid part of the noise, and the filtered pose leaves it in
/// the displacements (their frame-to-frame jitter rose by half in
/// `tests/pipeline.rs`).
pub(super) struct PosePrior<'a> {
    pub(super) settings: Option<OneEuro>,
    pub(super) time: Option<f64>,
    pub(super) state: &'a mut OneEuroState,
}

impl PosePrior<'_> {
    /// `pose` with the prior applied. The seven channels are filtered in
    /// image pixels: the rotation vector and the log scale times the face's
    /// radius in pixels (the arc, and the growth, they give the face's
    /// points), and the translation as it is (pixels), or times the scale
    /// when it is in mesh units (`metric`: a perspective fit, whose scale
    /// is `f / depth`). Off, the pose is returned as fitted.
    fn apply(&mut self, pose: Pose, model: &[[f64; 3]], metric: bool) -> Pose {
        let Some(settings) = self.settings else {
            return pose;
        };
        let radius = face_radius(model) * pose.scale;
        if !(radius.is_finite() && radius > 0.0 && pose.scale > 0.0) {
            return pose;
        }
        let r = pose.rotation.scaled_axis() * radius;
        let px = if metric { pose.scale } else { 1.0 };
        let t = pose.translation * px;
        let mut channels = [r.x, r.y, r.z, t.x, t.y, t.z, pose.scale.ln() * radius].map(Some);
        self.state.filter(&settings, &mut channels, self.time);
        let [rx, ry, rz, tx, ty, tz, ls] = channels.map(|c| c.unwrap_or(0.0));
        let rotation =
            nalgebra::Rotation3::from_scaled_axis(nalgebra::Vector3::new(rx, ry, rz) / radius);
        let scale = (ls / radius).exp();
        if ![rx, ry, rz, tx, ty, tz, scale]
            .iter()
            .all(|x| x.is_finite())
        {
            return pose;
        }
        Pose {
            rotation,
            scale,
            translation: nalgebra::Vector3::new(tx, ty, tz) / px,
        }
    }
}

/// RMS distance of the model's points from their centroid, model units.
fn face_radius(model: &[[f64; 3]]) -> f64 {
    let n = model.len().max(1) as f64;
    let c = model.iter().fold([0.0; 3], |a, p| crate::geom::add(a, *p));
    let c = crate::geom::scale(c, 1.0 / n);
    (model
        .iter()
        .map(|p| {
            let d = crate::geom::sub(*p, c);
            crate::geom::dot(d, d)
        })
        .sum::<f64>()
        / n)
        .sqrt()
}
