//! One frame through the pipeline: validation, smoothing, head pose,
//! transfer, the masked solve.

use super::input::CheckedInput;
use super::posed::{ExpressionMemory, Notes, PosePrior, PoseState};
use super::prepared::Prepared;
use super::rig::{Neutral, RigReference};
use super::{FrameInput, Implausible, Measurement, Quality, Rig, RigError, RigFrame, Stream};
use crate::deform::{DeformError, DeformationSession, Frame};
use crate::geom::norm;
use crate::index::PointId;

use crate::smoothing::{OneEuro, OneEuroState};
use crate::transfer::TransferError;

/// A frame's input for [`Rig::run`]: as parsed (checked on the way in), or already checked
/// ([`Rig::check`], which the service does before it leaves the async threads).
#[derive(Debug, Clone, Copy)]
pub enum RunInput<'a> {
    /// Checked by [`Rig::run`].
    Parsed(&'a FrameInput),
    /// Checked already.
    Checked(&'a CheckedInput),
}

impl<'a> From<&'a FrameInput> for RunInput<'a> {
    fn from(f: &'a FrameInput) -> Self {
        RunInput::Parsed(f)
    }
}

impl<'a> From<&'a CheckedInput> for RunInput<'a> {
    fn from(f: &'a CheckedInput) -> Self {
        RunInput::Checked(f)
    }
}

/// Where [`Rig::run`] runs a frame: on which stream, against which neutral reference.
#[derive(Debug)]
pub struct On<'a> {
    stream: StreamChoice<'a>,
    reference: Option<&'a RigReference>,
}

/// The stream a frame runs on.
#[derive(Debug)]
enum StreamChoice<'a> {
    /// The caller's own.
    Own(&'a mut Stream),
    /// A pooled one, by key (see [`On::pooled`]).
    Pooled(Option<&'a str>),
}

impl<'a> On<'a> {
    /// On the caller's `stream` (a track, a WebSocket, a clip), against the rig's own reference.
    pub fn stream(stream: &'a mut Stream) -> On<'a> {
        On {
            stream: StreamChoice::Own(stream),
            reference: None,
        }
    }

    /// On a pooled stream: the one that last served `key`, or else (`None`) the free unnamed one
    /// whose last input is nearest (a new one while fewer than 8 exist). Unnamed frames need not
    /// be one sequence, so no temporal prior carries between them.
    pub fn pooled(key: Option<&'a str>) -> On<'a> {
        On {
            stream: StreamChoice::Pooled(key),
            reference: None,
        }
    }

    /// Against another neutral frame (from [`Rig::rebase`]): a detection track that took one of
    /// its own frames as the neutral face.
    pub fn against(self, reference: &'a RigReference) -> On<'a> {
        On {
            reference: Some(reference),
            ..self
        }
    }
}

impl<'a> From<&'a mut Stream> for On<'a> {
    fn from(stream: &'a mut Stream) -> Self {
        On::stream(stream)
    }
}

impl Rig {
    /// Runs one frame: the one way every client path (the frame route, batches, image tracks,
    /// WebSockets, clips' displacements, `visage demo`) gets a deformed mesh from an input.
    /// `on` is a `&mut Stream` or an [`On`].
    ///
    /// # Errors
    /// [`RigError`] naming the field at fault. A checked input fails only where the session
    /// cannot serve it (no reference for absolute points, a pose that cannot be had, too few
    /// points present), never on its shape.
    pub fn run<'a, 'b>(
        &self,
        input: impl Into<RunInput<'a>>,
        on: impl Into<On<'b>>,
    ) -> Result<RigFrame, RigError> {
        let owned;
        let checked = match input.into() {
            RunInput::Checked(c) => c,
            RunInput::Parsed(f) => {
                owned = self.check(f.clone())?;
                &owned
            }
        };
        let On { stream, reference } = on.into();
        let reference = reference.unwrap_or(&self.reference);
        match stream {
            StreamChoice::Own(stream) => {
                let prepared = self.prepare(reference, checked, stream)?;
                self.solve_prepared(prepared, stream)
            }
            StreamChoice::Pooled(key) => {
                let flat = checked.input().measurement.flat();
                let (slot, mut stream) = self.pool.take(&flat, key);
                stream.independent = key.is_none();
                let out = self
                    .prepare(reference, checked, &mut stream)
                    .and_then(|p| self.solve_prepared(p, &mut stream));
                self.pool.put(slot, flat, key, stream);
                out
            }
        }
    }

    /// A frame's first half, against `reference`: the handles' displacements from its input,
    /// with the stream's input state (smoothing, the pose's and the expression's priors, the last
    /// pose) and not its solver state.
    ///
    /// # Errors
    /// As [`Rig::run`].
    pub(super) fn prepare(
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
    /// As [`Rig::run`].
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
                last_good(&self.session, stream, step)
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
                let mut d = reference.transfer.map_displacements(&dv, 1.0)?;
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
                let mut d = reference.transfer.map_points(&filled, 1.0)?;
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
        let b = &self.pose.basis;
        let toward = [b[(2, 0)], b[(2, 1)], b[(2, 2)]];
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
                let per_handle: Vec<Option<[f64; 3]>> =
                    self.point_of_handle.iter().map(|k| p[k.get()]).collect();
                self.pose
                    .posed_3d(&per_handle, model3, pose3, notes, state)?
            }
            _ => self.pose.posed_2d(
                &per_handle_2d(&self.point_of_handle, m),
                neutral,
                notes,
                state,
            )?,
        };
        let present = &*notes.present;
        notes.quality.outliers = (0..present.len())
            .filter(|&k| present[k] && fit.robust[k] < 0.3)
            .map(|k| self.point_of_handle[k].get())
            .collect();
        Ok(d)
    }
}

/// On the paths that measure from the reference frame without a pose model (2D displacements,
/// `head_pose: ignore`): adds the reference's estimated expression, so the displacement is from
/// the neutral face.
/// The stream's last good mesh as a frame (the rest mesh before any),
/// for a frame whose solve diverged; the session's solve already left
/// the stream's workspace without its secants and motion.
fn last_good(session: &DeformationSession, stream: &mut Stream, step: f64) -> Frame {
    let warm = stream.warm.take();
    let frame = session.frame_at(warm.as_ref());
    tracing::warn!(
        frames = stream.frames,
        step,
        "a frame's solve diverged even from rest; answered the stream's last good mesh"
    );
    frame
}

/// Each handle's image point (2D; a 3D point's x and y), pixels (`point_of_handle`: each handle's
/// input point).
fn per_handle_2d(point_of_handle: &[PointId], m: &Measurement) -> Vec<Option<[f64; 2]>> {
    point_of_handle
        .iter()
        .map(|k| match m {
            Measurement::Points2d(p) => p[k.get()],
            Measurement::Points3d(p) => p[k.get()].map(|q| [q[0], q[1]]),
            _ => None,
        })
        .collect()
}

fn add_reference_expression(d: &mut [[f64; 3]], reference: &RigReference) {
    if let Some(e) = &reference.expression {
        for (dk, o) in d.iter_mut().zip(&e.offsets) {
            *dk = crate::geom::add(*dk, *o);
        }
    }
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
