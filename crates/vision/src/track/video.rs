//! Image tracks: the 16 (or any) points followed through a video by
//! pyramidal Lucas–Kanade with drift correction, each frame then run
//! through the one pipeline ([`Rig::run`]). Pixels, y down.

use super::correct::{self, Affine, CorrectionParams};
use super::{GrayImage, PointStatus, Pyramid, TrackedPoint, Tracker};
use std::sync::Arc;
use visage_engine::pipeline::{FrameInput, Measurement, Rig, RigError, RigFrame, Stream, input};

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
    /// ([`correct::texture`]); `None` for a point without a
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

/// Image tracks on a [`Rig`]: start, resume and advance one (the engine
/// knows nothing of images; the rig is an argument).
impl ImageTrack {
    /// Starts an image track at the reference frame's pyramid.
    ///
    /// # Errors
    /// [`RigError::Input`] when the rig has no reference points.
    pub fn start(rig: &Rig, reference: Arc<Pyramid>) -> Result<ImageTrack, RigError> {
        let r = rig.reference().reference_px().ok_or_else(|| {
            input(
                "reference_points",
                "an image track needs the points' positions in the reference image",
            )
        })?;
        let texture = match reference.levels.first() {
            Some(level) => correct::texture(&level.image, r),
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
    pub fn resume(
        rig: &Rig,
        reference: Arc<Pyramid>,
        snapshot: TrackSnapshot,
    ) -> Result<ImageTrack, RigError> {
        let mut track = ImageTrack::start(rig, reference)?;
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

    /// Tracks one video frame and runs it through [`Rig::run`]:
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
    /// otherwise as [`Rig::run`].
    pub fn advance(
        &mut self,
        rig: &Rig,
        tracker: &Tracker,
        correction: Option<&CorrectionParams>,
        image: GrayImage,
        field: &str,
    ) -> Result<RigFrame, RigError> {
        let (w, h) = self.prev.size();
        if (image.width, image.height) != (w, h) {
            return Err(input(
                field,
                format!(
                    "is {}×{} pixels but the reference image is {w}×{h}: an lk track follows the reference image's pixels, so its frames must be that size; a detection track (method landmarks) takes frames of any size",
                    image.width, image.height
                ),
            ));
        }
        let reference: Vec<Option<[f64; 2]>> = match rig.reference().reference_px() {
            Some(r) => r.to_vec(),
            None => vec![None; self.points.len()],
        };
        let next = Arc::new(tracker.pyramid(image));
        let out = lk_step(tracker, self, &reference, &next);
        let (untrackable, found) = found_points(self, correction, &reference, &out);
        let (src, dst): (Vec<[f64; 2]>, Vec<[f64; 2]>) = (0..out.len())
            .filter(|&k| found[k])
            .filter_map(|k| reference[k].map(|r| (r, out[k].position)))
            .unzip();
        let fitted = correction.and_then(|_| Affine::fit(&src, &dst, 2.0));
        // too few points found: the last frame's motion predicts them all
        let motion = fitted.or(self.motion);
        if fitted.is_some() {
            self.motion = fitted;
        }
        let frame = FrameMotion {
            reference: &reference,
            out: &out,
            found: &found,
            untrackable: &untrackable,
            src: &src,
            dst: &dst,
            fitted,
            motion,
            // each template's warp: the affine fitted near its point, or
            // the face's when too few are found
            sigma: correction.and_then(|c| local_sigma(&reference, c.local_sigma)),
            posed: correction
                .and_then(|_| trusted_pose_prediction(rig, &reference, &out, &found, fitted)),
        };
        // re-acquiring a lost point searches wider (every level, three times
        // the shift) and asks for a closer match
        let reacquire = correction.map(|c| CorrectionParams {
            levels: usize::MAX,
            max_shift: 3.0 * c.max_shift,
            min_score: c.min_score.max(0.85),
            ..*c
        });
        for k in 0..out.len() {
            settle_point(k, &frame, correction, reacquire.as_ref(), self, &next);
        }
        let pts: Vec<Option<[f64; 2]>> = (0..self.points.len())
            .map(|k| self.status[k].measured().then_some(self.points[k]))
            .collect();
        // the track advances whatever the deformation makes of the frame
        self.prev = next;
        self.frames += 1;
        self.resumed = false;
        rig.run(
            &FrameInput::new(Measurement::Points2d(pts)),
            &mut self.stream,
        )
    }
}

/// What one frame's tracking found, shared by every point's settlement.
struct FrameMotion<'a> {
    reference: &'a [Option<[f64; 2]>],
    out: &'a [TrackedPoint],
    found: &'a [bool],
    untrackable: &'a [bool],
    /// Reference and found positions of the points found.
    src: &'a [[f64; 2]],
    dst: &'a [[f64; 2]],
    /// The face's affine motion fitted in this frame, and the one in force
    /// (this frame's, or the last frame's).
    fitted: Option<Affine>,
    motion: Option<Affine>,
    /// The reach of a template's local warp, pixels.
    sigma: Option<f64>,
    /// Each point's projection under the head's pose, when trusted.
    posed: Option<Vec<Option<[f64; 2]>>>,
}

/// Frame-to-frame Lucas–Kanade; a resumed self (no previous frame here)
/// goes from the reference image, starting at the last positions.
fn lk_step(
    tracker: &Tracker,
    track: &ImageTrack,
    reference: &[Option<[f64; 2]>],
    next: &Pyramid,
) -> Vec<TrackedPoint> {
    if track.resumed {
        let from: Vec<[f64; 2]> = reference
            .iter()
            .zip(&track.points)
            .map(|(r, p)| r.unwrap_or(*p))
            .collect();
        tracker.track(&track.reference, next, &from, Some(&track.points))
    } else {
        tracker.track(&track.prev, next, &track.points, None)
    }
}

/// Per point: whether its window is too flat to follow (predicted every
/// frame with drift correction on, see [`correct`]), and whether it was
/// found (tracked, with a reference position, and not flat).
fn found_points(
    track: &ImageTrack,
    correction: Option<&CorrectionParams>,
    reference: &[Option<[f64; 2]>],
    out: &[TrackedPoint],
) -> (Vec<bool>, Vec<bool>) {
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
    let found = (0..out.len())
        .map(|k| reference[k].is_some() && !untrackable[k] && out[k].status == PointStatus::Tracked)
        .collect();
    (untrackable, found)
}

/// The head's pose from the points found, where the rig has a pose model:
/// it predicts the others with their parallax (a nose tip under a turning
/// head moves more than the cheeks around it). Trusted when it explains
/// the points found about as well as the affine motion does (RMS at most
/// 2× the affine's + 0.5 px); otherwise `None`, and the affine predicts.
fn trusted_pose_prediction(
    rig: &Rig,
    reference: &[Option<[f64; 2]>],
    out: &[TrackedPoint],
    found: &[bool],
    fitted: Option<Affine>,
) -> Option<Vec<Option<[f64; 2]>>> {
    let at: Vec<Option<[f64; 2]>> = (0..out.len())
        .map(|k| found[k].then_some(out[k].position))
        .collect();
    let posed = rig.pose_prediction(&at)?;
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
    let trusted = by_pose.is_finite() && by_affine.is_none_or(|b| by_pose <= 2.0 * b + 0.5);
    trusted.then_some(posed)
}

/// Settles point `k` of this frame: registered against its reference
/// template (`corrected`), else as tracked, else predicted or lost.
fn settle_point(
    k: usize,
    f: &FrameMotion<'_>,
    correction: Option<&CorrectionParams>,
    reacquire: Option<&CorrectionParams>,
    track: &mut ImageTrack,
    next: &Pyramid,
) {
    let Some(r) = f.reference[k] else {
        track.status[k] = TrackStatus::Lost;
        track.confidence[k] = 0.0;
        return;
    };
    let warp = match (f.fitted, f.sigma) {
        (Some(_), Some(sigma)) => Affine::fit_local(f.src, f.dst, r, sigma, 2.0).or(f.motion),
        _ => f.motion,
    };
    let prediction = match (&f.posed, f.motion) {
        (Some(posed), _) if posed[k].is_some() => {
            predict(k, r, f.reference, f.found, f.out, |j| posed[j])
        }
        (_, Some(a)) => predict(k, r, f.reference, f.found, f.out, |j| {
            f.reference[j].map(|rj| a.apply(rj))
        }),
        _ => None,
    };
    let found = f.found[k];
    let start = if found {
        Some(f.out[k].position)
    } else {
        prediction
    };
    let params = if f.untrackable[k] {
        None
    } else if found {
        correction
    } else {
        reacquire
    };
    let registered = match (params, warp, start) {
        (Some(params), Some(a), Some(start)) => a
            .inverse_linear()
            .map(|m_inv| correct::register(&track.reference, r, m_inv, next, start, params)),
        _ => None,
    };
    let (status, position, confidence) = match (registered, found) {
        (Some(reg), _) if reg.accepted => (
            TrackStatus::Corrected,
            reg.position,
            reg.score.clamp(0.0, 1.0),
        ),
        (reg, true) => (
            TrackStatus::Tracked,
            f.out[k].position,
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
