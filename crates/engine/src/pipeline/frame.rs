//! One frame through the pipeline: validation, smoothing, head pose,
//! transfer, the masked solve.

use super::input::CheckedInput;
use super::rig::{Neutral, RigReference, mat_apply};
use super::{
    FrameInput, HeadPose, Implausible, Measurement, Quality, Rig, RigError, RigFrame, Stream,
};
use crate::deform::{DeformError, Frame};
use crate::geom::norm;
use crate::pose::{self, FitSettings, Pose, PoseError, PoseKind};
use crate::smoothing::{OneEuro, OneEuroState};
use crate::transfer::TransferError;

/// What a frame's displacement step records beside the displacements:
/// which handles were measured, the frame's quality, its head pose.
struct Notes<'a> {
    present: &'a mut [bool],
    quality: &'a mut Quality,
    head_pose: &'a mut Option<HeadPose>,
}

/// The stream's pose state that a posed frame reads and updates: its last
/// trusted pose, the temporal prior on the reported pose, and the
/// expression memory of the joint fit.
struct PoseState<'a> {
    last: &'a mut Option<Pose>,
    prior: PosePrior<'a>,
    memory: ExpressionMemory<'a>,
}

impl Rig {
    /// Runs one frame on `stream`.
    ///
    /// # Errors
    /// [`RigError`] naming the field at fault.
    pub fn frame(
        &self,
        input_frame: &FrameInput,
        stream: &mut Stream,
    ) -> Result<RigFrame, RigError> {
        let checked = self.check(input_frame.clone())?;
        self.frame_checked(&checked, stream)
    }

    /// Runs one checked frame on `stream`: it can fail only where the
    /// session cannot serve it (no reference for absolute points, a pose
    /// that cannot be had, too few points present), never on its shape.
    ///
    /// # Errors
    /// [`RigError`] naming the field at fault.
    pub fn frame_checked(
        &self,
        checked: &CheckedInput,
        stream: &mut Stream,
    ) -> Result<RigFrame, RigError> {
        self.frame_on(&self.reference, checked, stream)
    }

    /// Runs one checked frame on `stream` against another neutral frame (from [`Rig::rebase`]):
    /// a detection track that took its first frame as the neutral face.
    ///
    /// # Errors
    /// As [`Rig::frame_checked`].
    pub fn frame_on(
        &self,
        reference: &RigReference,
        checked: &CheckedInput,
        stream: &mut Stream,
    ) -> Result<RigFrame, RigError> {
        let prepared = self.prepare_on(reference, checked, stream)?;
        self.solve_prepared(prepared, stream)
    }

    /// A frame's first half, on the rig's own reference: the handles'
    /// displacements from its input, with the stream's input state
    /// (smoothing, the pose's and the expression's priors, the last pose)
    /// and not its solver state.
    ///
    /// # Errors
    /// As [`Rig::frame_checked`].
    pub(super) fn prepare(
        &self,
        checked: &CheckedInput,
        stream: &mut Stream,
    ) -> Result<Prepared, RigError> {
        self.prepare_on(&self.reference, checked, stream)
    }

    fn prepare_on(
        &self,
        reference: &RigReference,
        checked: &CheckedInput,
        stream: &mut Stream,
    ) -> Result<Prepared, RigError> {
        let input_frame = checked.input();
        let m = self.smoothed(input_frame, stream);
        let h = self.point_of_handle.len();
        let mut present = vec![true; h];
        let mut quality = Quality {
            pose_rms_px: None,
            outliers: Vec::new(),
            missing: Vec::new(),
            expression_share: None,
            expression_residual: None,
            max_displacement: 0.0,
            implausible: false,
            implausible_reason: None,
            pose_held: false,
        };
        let mut head_pose = None;
        let notes = Notes {
            present: &mut present,
            quality: &mut quality,
            head_pose: &mut head_pose,
        };
        let mut d = self.handle_displacements(reference, &m, input_frame, stream, notes)?;
        self.finish_displacements(&mut d, &present, input_frame.exaggeration, &mut quality);
        Ok(Prepared {
            displacements: d,
            present,
            quality,
            head_pose,
            depth: matches!(
                m,
                Measurement::Points3d(_) | Measurement::Displacements3d(_)
            ),
            warm_start: input_frame.warm_start,
        })
    }

    /// A frame's second half: the masked solve of prepared displacements,
    /// on the stream's solver state (its warm start and workspace).
    ///
    /// # Errors
    /// As [`Rig::frame_checked`].
    pub(super) fn solve_prepared(
        &self,
        prepared: Prepared,
        stream: &mut Stream,
    ) -> Result<RigFrame, RigError> {
        let Prepared {
            displacements: d,
            present,
            quality,
            head_pose,
            depth,
            warm_start,
        } = prepared;
        let mask = present.iter().any(|p| !p).then_some(&present[..]);
        let warm = if warm_start {
            stream.warm.as_ref()
        } else {
            None
        };
        let mut quality = quality;
        let frame = match self.session.solve_masked(&d, mask, warm, &mut stream.ws) {
            Ok(frame) => frame,
            Err(DeformError::Diverged { step }) => {
                quality.implausible = true;
                quality.implausible_reason = Some(Implausible::Diverged);
                self.last_good(stream, step)
            }
            Err(e) => return Err(e.into()),
        };
        stream.warm = Some(frame.warm.clone());
        stream.frames += 1;
        Ok(RigFrame {
            frame,
            head_pose,
            quality,
            displacements: d,
            measured: present,
            depth,
        })
    }

    /// The stream's last good mesh as a frame (the rest mesh before any),
    /// for a frame whose solve diverged; the session's solve already left
    /// the stream's workspace without its secants and motion.
    fn last_good(&self, stream: &mut Stream, step: f64) -> Frame {
        let warm = stream.warm.take();
        let frame = self.session.frame_at(warm.as_ref());
        tracing::warn!(
            frames = stream.frames,
            step,
            "a frame's solve diverged even from rest; answered the stream's last good mesh"
        );
        frame
    }

    /// The measurement, smoothed when it is absolute points and the frame
    /// (or the rig's default) asks for it.
    fn smoothed(&self, input_frame: &FrameInput, stream: &mut Stream) -> Measurement {
        let mut m = input_frame.measurement.clone();
        let smoothing = input_frame.smoothing.unwrap_or(self.config.smoothing);
        if let Some(s) = smoothing {
            match &mut m {
                Measurement::Points2d(p) => smooth(&mut stream.filter, &s, p, input_frame.time),
                Measurement::Points3d(p) => smooth(&mut stream.filter, &s, p, input_frame.time),
                _ => {}
            }
        }
        m
    }

    /// Each handle's displacement from the measurement, mesh units: as
    /// given (3D), by the paper's transfer (2D displacements, or points
    /// without a pose model), or in the head frame after the pose fit.
    /// Marks missing points in `present`.
    fn handle_displacements(
        &self,
        reference: &RigReference,
        m: &Measurement,
        input_frame: &FrameInput,
        stream: &mut Stream,
        mut notes: Notes<'_>,
    ) -> Result<Vec<[f64; 3]>, RigError> {
        let present = &mut *notes.present;
        let h = self.point_of_handle.len();
        let per_handle = |i: usize| self.point_of_handle[i].get();
        Ok(match (m, &reference.neutral) {
            (Measurement::Displacements3d(v), _) => (0..h).map(|i| v[per_handle(i)]).collect(),
            (Measurement::Displacements2d(v), _) => {
                let dv: Vec<[f64; 2]> = (0..h).map(|i| v[per_handle(i)]).collect();
                let mut d = reference.transfer.from_displacements(&dv, 1.0)?;
                add_reference_expression(&mut d, reference);
                d
            }
            (Measurement::Points2d(_) | Measurement::Points3d(_), None) => {
                let pts: Vec<Option<[f64; 2]>> = (0..h)
                    .map(|i| match m {
                        Measurement::Points2d(p) => p[per_handle(i)],
                        Measurement::Points3d(p) => p[per_handle(i)].map(|q| [q[0], q[1]]),
                        _ => None,
                    })
                    .collect();
                for (k, p) in pts.iter().enumerate() {
                    present[k] = p.is_some();
                }
                let points = reference
                    .transfer
                    .reference()
                    .ok_or(TransferError::Missing(m.field()))?;
                let filled: Vec<[f64; 2]> = pts
                    .iter()
                    .zip(points)
                    .map(|(p, r)| p.unwrap_or(*r))
                    .collect();
                let mut d = reference.transfer.from_points(&filled, 1.0)?;
                if let (Measurement::Points3d(p), Some(depth)) = (m, &reference.depth) {
                    self.add_depth(&mut d, p, depth, reference);
                }
                add_reference_expression(&mut d, reference);
                d
            }
            (Measurement::Points2d(_) | Measurement::Points3d(_), Some(neutral)) => {
                let Stream {
                    last_pose2,
                    last_pose3,
                    pose_filter,
                    last_coefficients,
                    independent,
                    ..
                } = stream;
                let last = if neutral.model3.is_some() && matches!(m, Measurement::Points3d(_)) {
                    last_pose3
                } else {
                    last_pose2
                };
                let prior = PosePrior {
                    settings: input_frame
                        .pose_smoothing
                        .unwrap_or(self.config.pose_smoothing),
                    time: input_frame.time,
                    state: pose_filter,
                };
                let memory = ExpressionMemory {
                    drift: input_frame
                        .expression_drift
                        .unwrap_or(self.config.expression_drift)
                        .filter(|_| !*independent),
                    time: input_frame.time,
                    last: last_coefficients,
                };
                let mut state = PoseState {
                    last,
                    prior,
                    memory,
                };
                self.posed_displacements(m, neutral, &mut notes, &mut state)?
            }
        })
    }

    /// `head_pose: ignore` with depth: adds each present handle's depth
    /// change (MediaPipe's z, pixels; negative toward the camera) along the
    /// mesh's toward-camera direction, at the transfer's `f3/f2` scale.
    fn add_depth(
        &self,
        d: &mut [[f64; 3]],
        points: &[Option<[f64; 3]>],
        depth: &[f64],
        reference: &RigReference,
    ) {
        let Some(s) = reference.transfer.scale() else {
            return;
        };
        let toward = [self.basis[(2, 0)], self.basis[(2, 1)], self.basis[(2, 2)]];
        for (k, dk) in d.iter_mut().enumerate() {
            if let Some(q) = points[self.point_of_handle[k].get()] {
                let dz = -s * (q[2] - depth[k]);
                for c in 0..3 {
                    dk[c] += dz * toward[c];
                }
            }
        }
    }

    /// Zeroes missing handles, applies the exaggeration `r`, flushes
    /// rounding noise to zero, and records the largest displacement and
    /// whether it is implausible.
    fn finish_displacements(
        &self,
        d: &mut [[f64; 3]],
        present: &[bool],
        r: f64,
        quality: &mut Quality,
    ) {
        for (k, p) in present.iter().enumerate() {
            if !p {
                quality.missing.push(self.point_of_handle[k].get());
                d[k] = [0.0; 3];
            }
        }
        let tiny = 1e-12 * self.face_size;
        for v in d.iter_mut() {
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
        quality.implausible_reason = quality.implausible.then_some(Implausible::Displacement);
    }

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

    /// Pose fit and head-frame displacements of absolute points: a 3D fit
    /// when both the frame and the reference have depth, else a 2D one.
    fn posed_displacements(
        &self,
        m: &Measurement,
        neutral: &Neutral,
        notes: &mut Notes<'_>,
        state: &mut PoseState<'_>,
    ) -> Result<Vec<[f64; 3]>, RigError> {
        let (fit, d) = match (m, &neutral.model3) {
            (Measurement::Points3d(p), Some((model3, pose3))) => {
                self.posed_3d(p, model3, pose3, notes, state)?
            }
            _ => self.posed_2d(m, neutral, notes, state)?,
        };
        let present = &*notes.present;
        notes.quality.outliers = (0..present.len())
            .filter(|&k| present[k] && fit.robust[k] < 0.3)
            .map(|k| self.point_of_handle[k].get())
            .collect();
        Ok(d)
    }

    /// [`Rig::posed_displacements`] with depth: the 3D fit (jointly with
    /// the expression on dense rigs) against the neutral `model3`.
    fn posed_3d(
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
                let q = p[self.point_of_handle[k].get()];
                present[k] = q.is_some();
                q.unwrap_or([0.0; 3])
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

    /// [`Rig::posed_displacements`] in the image: the 2D fit against the
    /// neutral's `model2`, with the expression jointly (dense rigs) or at
    /// the fitted pose for its depth only (sparse rigs).
    fn posed_2d(
        &self,
        m: &Measurement,
        neutral: &Neutral,
        notes: &mut Notes<'_>,
        state: &mut PoseState<'_>,
    ) -> Result<(pose::PoseFit, Vec<[f64; 3]>), RigError> {
        let present = &mut *notes.present;
        let h = present.len();
        let bt = self.basis.transpose();
        let pts = self.points_2d(m, present);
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

    /// Each handle's image point (2D; a 3D point's x and y), marking the
    /// missing ones in `present`.
    fn points_2d(&self, m: &Measurement, present: &mut [bool]) -> Vec<[f64; 2]> {
        (0..present.len())
            .map(|k| {
                let q = match m {
                    Measurement::Points2d(p) => p[self.point_of_handle[k].get()],
                    Measurement::Points3d(p) => {
                        p[self.point_of_handle[k].get()].map(|q| [q[0], q[1]])
                    }
                    _ => None,
                };
                present[k] = q.is_some();
                q.unwrap_or([0.0; 2])
            })
            .collect()
    }

    /// Whether a frame with these points present (`dim` coordinates each)
    /// gets the joint pose-and-expression fit: at least
    /// [`OBSERVATIONS_PER_UNKNOWN`] numbers per unknown (the pose's 6 and
    /// the basis's coefficients). With fewer (16 points in 2D or 3D) the
    /// basis can mimic a head turn, so the pose is the plain robust fit
    /// (measured in `visage-bench`, "Pose apart from expression"); in 2D the
    /// expression is then fitted at that pose for its depth
    /// ([`Self::depth_basis`]).
    fn joint_fit(&self, present: &[bool], dim: usize) -> bool {
        let n = present.iter().filter(|&&p| p).count();
        let unknowns = 6 + self.expression.basis.len();
        dim * n >= OBSERVATIONS_PER_UNKNOWN * unknowns
    }

    /// The expression model at the handles for the joint pose fit.
    pub(super) fn expression_basis(&self) -> pose::ExpressionBasis<'_> {
        pose::ExpressionBasis {
            components: &self.expression.basis,
            sigma: &self.expression.sigma,
            noise: self.expression_noise,
            alternations: pose::ALTERNATIONS,
            noise_from_fit: false,
            previous: None,
        }
    }

    /// The expression model for a dense rig's joint fit on a stream: the
    /// ridge's noise taken from the frame ([`pose::ExpressionBasis::noise_from_fit`])
    /// and the pull toward the stream's `previous` coefficients and their
    /// drift, when it has them.
    fn dense_basis<'a>(
        &'a self,
        previous: Option<&'a (Vec<f64>, f64)>,
    ) -> pose::ExpressionBasis<'a> {
        pose::ExpressionBasis {
            noise_from_fit: true,
            previous: previous.map(|(c, d)| (&c[..], *d)),
            ..self.expression_basis()
        }
    }

    /// The expression model for a sparse rig's 2D points (fewer than
    /// [`Self::joint_fit`] needs): one alternation, so the pose is the plain
    /// robust fit (with few points the basis could mimic a head turn) and the
    /// coefficients are fitted at that pose, with [`SPARSE_DEPTH_NOISE`] times
    /// the joint fit's noise. Their depth is how the image motion is read
    /// under a turned head, so a depth motion is not taken for a sideways
    /// one; the mesh gets the in-plane reading with depth 0, as a head-on
    /// frame gives (measured in `visage-bench`, "Head pose with synthetic
    /// truth": the model's depth written to the mesh from 16 points made the
    /// held-out expressions worse than none).
    pub(super) fn depth_basis(&self) -> pose::ExpressionBasis<'_> {
        pose::ExpressionBasis {
            noise: SPARSE_DEPTH_NOISE * self.expression_noise,
            alternations: 1,
            ..self.expression_basis()
        }
    }

    /// The rigidity priors of the handles present (0 for the missing).
    fn prior_of(&self, present: &[bool]) -> Vec<f64> {
        self.prior
            .iter()
            .zip(present)
            .map(|(&w, &p)| if p { w } else { 0.0 })
            .collect()
    }

    /// A pose relative to the reference, in camera axes, as the head pose in
    /// mesh axes.
    fn to_head_pose(&self, rel: (nalgebra::Rotation3<f64>, [f64; 3], f64)) -> HeadPose {
        let bt = self.basis.transpose();
        let r = nalgebra::Rotation3::from_matrix_unchecked(bt * rel.0.matrix() * self.basis);
        let q = nalgebra::UnitQuaternion::from_rotation_matrix(&r);
        HeadPose {
            rotation: [q.i, q.j, q.k, q.w],
            translation: mat_apply(&bt, rel.1),
            scale: rel.2,
        }
    }
}

/// On the paths that measure from the reference frame without a pose model (2D displacements,
/// `head_pose: ignore`): adds the reference's estimated expression, so the displacement is from
/// the neutral face.
fn add_reference_expression(d: &mut [[f64; 3]], reference: &RigReference) {
    if let Some(e) = &reference.expression {
        for (dk, o) in d.iter_mut().zip(&e.offsets) {
            *dk = crate::geom::add(*dk, *o);
        }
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

/// See [`Rig::joint_fit`].
const OBSERVATIONS_PER_UNKNOWN: usize = 4;

/// The ridge of a sparse rig's depth fit ([`Rig::depth_basis`]) against the
/// joint fit's noise: measured 0.15 / 0.3 / 0.5 / 1 in `visage-bench`
/// ("Head pose with synthetic truth", 16 features, 3D expressions, median
/// over the development expressions orthographic / lens: 0.186 / 0.188,
/// 0.177 / 0.197, 0.197 / 0.192, 0.203 / 0.207). 0.5 rather than 0.3 for
/// the real clip: on Megamind's 16 features (X–Y landmarks and four image
/// tracks) 0.3 raised the jitter 0–5 %, 0.5 by at most 2.6 % on one row.
const SPARSE_DEPTH_NOISE: f64 = 0.5;

/// A frame's displacements before its solve ([`Rig::prepare`]): what
/// [`RigFrame`] carries beyond the solve's answer.
#[derive(Debug, Clone)]
pub(super) struct Prepared {
    /// Per handle, mesh units.
    displacements: Vec<[f64; 3]>,
    /// Per handle, whether it was measured.
    present: Vec<bool>,
    quality: Quality,
    head_pose: Option<HeadPose>,
    /// Whether the input had depth.
    depth: bool,
    /// Whether the solve starts from the stream's last answer.
    warm_start: bool,
}

/// A stream's temporal prior on a dense joint fit's expression
/// coefficients (`expression_drift`): the last frame's coefficients and
/// capture time. The coefficients move the mesh only through the pose they
/// imply and, for 2D points, the depth they give them (the points' own
/// motion is read from each frame), so the prior steadies the pose and the
/// depth that 2D points cannot show, and leaves the measured motion as it
/// is.
struct ExpressionMemory<'a> {
    /// How far a coefficient may move in one frame at 30 frames/s, as a
    /// fraction of its prior scale (`None`: off).
    drift: Option<f64>,
    /// This frame's capture time, seconds.
    time: Option<f64>,
    last: &'a mut Option<(Vec<f64>, Option<f64>)>,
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
struct PosePrior<'a> {
    settings: Option<OneEuro>,
    time: Option<f64>,
    state: &'a mut OneEuroState,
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
