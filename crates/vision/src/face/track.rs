//! Detection tracks: every frame's face found by the models (video mode), its landmarks run through
//! the one pipeline exactly as `{"landmarks": ...}` frames are. Nothing drifts, no point is placed
//! by hand, and depth comes with every point.
//!
//! The session's points come from MediaPipe's 468 landmarks through a [`PointMap`]: for a
//! 16-feature session, the features' MediaPipe ids ([`MEDIAPIPE_FEATURES`]); for the `mediapipe`
//! landmark scheme, the landmarks themselves (its 10 iris points, which this model does not give,
//! are missing).
//!
//! The reference: the session's own when it has one (`reference_points`, `landmarks.reference`, or
//! the landmarks detected on its `reference_image`), else the track's first frame with a face
//! ([`Rig::rebase`]: a detected frame, so its neutral is estimated unless the session chose
//! `neutral: reference`). With `neutral_refine` the track's neutral moves on to a calmer frame of
//! the same face when one comes ([`Rig::refine`]); each move counts a revision.
//!
//! Pixels, y down; z at the scale of x, negative toward the camera.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::video::{TrackedFace, VideoState};
use super::{FaceModels, NetworkError};
use visage_engine::landmarks::{MEDIAPIPE_FACE_POINTS, MEDIAPIPE_FEATURES, MEDIAPIPE_POINTS};
use visage_engine::pipeline::{
    FrameInput, Measurement, On, Rig, RigError, RigFrame, RigReference, Stream,
};

/// Which of MediaPipe's 468 landmarks is each of a session's points.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PointMap(Vec<Option<usize>>);

impl PointMap {
    /// The 16 features of a feature session, in the session's order.
    pub fn features() -> PointMap {
        PointMap(MEDIAPIPE_FEATURES.iter().map(|&i| Some(i)).collect())
    }

    /// The `mediapipe` landmark scheme (478 points): the 468 face points; the 10 iris points are
    /// missing.
    pub fn mediapipe() -> PointMap {
        PointMap(
            (0..MEDIAPIPE_POINTS)
                .map(|i| (i < MEDIAPIPE_FACE_POINTS).then_some(i))
                .collect(),
        )
    }

    /// Number of session points.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether the map has no points.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The session's points from a face's landmarks (`None` where the map has no landmark).
    pub fn points(&self, landmarks: &[[f32; 3]]) -> Vec<Option<[f64; 3]>> {
        self.0
            .iter()
            .map(|k| {
                k.and_then(|k| landmarks.get(k))
                    .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])])
            })
            .collect()
    }
}

/// What became of a point in a detection track's frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DetectionStatus {
    /// Given by the landmark model on this frame.
    Detected,
    /// Not given: no face on this frame, or a point the model has not (the iris points).
    Missing,
}

/// A detection track's small, stored state: what another replica needs to continue it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DetectionSnapshot {
    /// Frames processed.
    pub frames: usize,
    /// Video mode's carried region.
    pub video: VideoState,
    /// The track's own neutral (its first frame with a face), per session point, pixels; `None`
    /// while the track uses the session's reference or has seen no face.
    pub neutral: Option<Vec<Option<Vec<f64>>>>,
    /// Each session point's position on the last frame, pixels (y down).
    pub points: Vec<[f64; 2]>,
    /// Each session point's status on the last frame.
    pub status: Vec<DetectionStatus>,
    /// Whether the track takes its first frame with a face as its neutral even when the session
    /// has a reference of its own (a webcam's face is not the reference image's).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub first_frame_neutral: bool,
    /// Whether the track refines its neutral from calmer frames ([`Rig::refine`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub neutral_refine: bool,
    /// How many times the neutral was refined (0: the first frame's).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub neutral_revision: u32,
    /// The track's first neutral frame, kept once the neutral was refined: head poses stay
    /// relative to it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin: Option<Vec<Option<Vec<f64>>>>,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

/// How a detection track takes its neutral face.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NeutralChoice {
    /// Take the first frame with a face as the reference even when the session has one.
    pub first_frame: bool,
    /// Refine the neutral from calmer frames (implies `first_frame`).
    pub refine: bool,
}

impl DetectionSnapshot {
    /// Whether the track's neutral is (or will be) its own first frame with a face: asked for, or
    /// the session has no reference of its own.
    pub fn uses_own_neutral(&self, rig: &Rig) -> bool {
        self.first_frame_neutral
            || self.neutral_refine
            || self.neutral.is_some()
            || rig.reference().reference_px().is_none()
    }
}

/// A detection track: video mode's state, the track's neutral and its pipeline stream.
#[derive(Debug)]
pub struct DetectionTrack {
    /// The stored part.
    pub snapshot: DetectionSnapshot,
    /// The neutral built from [`DetectionSnapshot::neutral`].
    neutral: Option<RigReference>,
    /// Warm start, solver scratch and smoothing of this track.
    pub stream: Stream,
    /// The last frame with a face (faceless frames answer with it); not stored, so a track resumed
    /// elsewhere answers a faceless first frame with the neutral mesh.
    pub last: Option<RigFrame>,
    /// The exaggeration of [`DetectionTrack::frame`]'s displacements (1 unless a stream sets it;
    /// not stored).
    pub exaggeration: f64,
}

/// One frame of a detection track.
#[derive(Debug, Clone)]
pub struct DetectionFrame {
    /// The solved frame: this frame's, or the last with a face when there is none (the neutral
    /// mesh before any face).
    pub frame: RigFrame,
    /// The face found, if any.
    pub face: Option<TrackedFace>,
}

/// Why a detection frame failed.
#[derive(Debug, thiserror::Error)]
pub enum DetectionError {
    /// The models failed.
    #[error(transparent)]
    Network(#[from] NetworkError),
    /// The pipeline refused the frame.
    #[error(transparent)]
    Rig(#[from] RigError),
}

impl DetectionTrack {
    /// A new track on a session with `map.len()` points, taking its neutral as `choice` says.
    pub fn new(map: &PointMap, choice: NeutralChoice) -> DetectionTrack {
        DetectionTrack::resume(
            DetectionSnapshot {
                points: vec![[0.0; 2]; map.len()],
                status: vec![DetectionStatus::Missing; map.len()],
                first_frame_neutral: choice.first_frame,
                neutral_refine: choice.refine,
                ..DetectionSnapshot::default()
            },
            None,
        )
    }

    /// Whether this track's neutral is its own first frame with a face (not the session's).
    pub fn uses_own_neutral(&self, rig: &Rig) -> bool {
        self.snapshot.uses_own_neutral(rig)
    }

    /// A track continued from its stored state; `neutral` is that state's neutral rebased on the
    /// rig (see [`DetectionTrack::neutral_of`]).
    pub fn resume(snapshot: DetectionSnapshot, neutral: Option<RigReference>) -> DetectionTrack {
        DetectionTrack {
            snapshot,
            neutral,
            stream: Stream::default(),
            last: None,
            exaggeration: 1.0,
        }
    }

    /// The rig's reference for a stored neutral.
    ///
    /// # Errors
    /// [`RigError`] when the neutral does not fit the rig (a state from another session).
    pub fn neutral_of(
        rig: &Rig,
        snapshot: &DetectionSnapshot,
    ) -> Result<Option<RigReference>, RigError> {
        let Some(neutral) = snapshot.neutral.as_deref() else {
            return Ok(None);
        };
        match snapshot.origin.as_deref() {
            Some(origin) => rig
                .rebase_keeping_pose(neutral, &rig.rebase(origin)?)
                .map(Some),
            None => rig.rebase(neutral).map(Some),
        }
    }

    /// Finds the face on `image` and runs its landmarks through `rig`.
    ///
    /// # Errors
    /// [`DetectionError`] when the models fail or the pipeline refuses the frame.
    pub fn frame(
        &mut self,
        rig: &Rig,
        map: &PointMap,
        models: &FaceModels,
        image: &RgbImage,
    ) -> Result<DetectionFrame, DetectionError> {
        let mut video = self.snapshot.video.clone();
        let face = video.step(models, image)?;
        let out = self.solve(rig, map, face, self.exaggeration)?;
        self.snapshot.video = video;
        Ok(out)
    }

    /// Runs a face found on this track's next frame (by [`DetectionTrack::frame`], or by another
    /// track watching the same video: one detection driving several avatars) through `rig`, its
    /// displacements scaled by `exaggeration`. `None`: no face on the frame, which answers the
    /// last frame with a face (the neutral before any).
    ///
    /// # Errors
    /// [`RigError`] when the pipeline refuses the frame.
    pub fn solve(
        &mut self,
        rig: &Rig,
        map: &PointMap,
        face: Option<TrackedFace>,
        exaggeration: f64,
    ) -> Result<DetectionFrame, RigError> {
        let Some(face) = face else {
            self.snapshot.frames += 1;
            self.snapshot.status.fill(DetectionStatus::Missing);
            let mut frame = match &self.last {
                Some(f) => f.clone(),
                None => neutral_frame(rig, &mut self.stream)?,
            };
            // no face: every point is missing on this frame, whatever the answer shows
            frame.quality.missing = (0..rig.point_count()).collect();
            return Ok(DetectionFrame { frame, face: None });
        };
        let points = map.points(&face.landmarks.points);
        let uses_own = self.uses_own_neutral(rig);
        let frame_points: Vec<Option<Vec<f64>>> =
            points.iter().map(|p| p.map(|p| p.to_vec())).collect();
        match &self.neutral {
            None if uses_own => {
                self.neutral = Some(rig.rebase(&frame_points)?);
                self.snapshot.neutral = Some(frame_points);
            }
            Some(current) if self.snapshot.neutral_refine => {
                if let Some(calmer) = rig.refine(current, &frame_points) {
                    self.neutral = Some(calmer);
                    if self.snapshot.origin.is_none() {
                        self.snapshot.origin = self.snapshot.neutral.take();
                    }
                    self.snapshot.neutral = Some(frame_points);
                    self.snapshot.neutral_revision += 1;
                }
            }
            _ => {}
        }
        let mut input = FrameInput::new(Measurement::Points3d(points.clone()));
        input.exaggeration = exaggeration;
        let checked = rig.check(input)?;
        let solved = match (&self.neutral, uses_own) {
            (Some(own), true) => rig.run(&checked, On::stream(&mut self.stream).against(own))?,
            _ => rig.run(&checked, &mut self.stream)?,
        };
        self.snapshot.frames += 1;
        for (k, p) in points.iter().enumerate() {
            self.snapshot.status[k] = if p.is_some() {
                DetectionStatus::Detected
            } else {
                DetectionStatus::Missing
            };
            if let Some(p) = p {
                self.snapshot.points[k] = [p[0], p[1]];
            }
        }
        self.last = Some(solved.clone());
        Ok(DetectionFrame {
            frame: solved,
            face: Some(face),
        })
    }
}

/// The neutral mesh as a solved frame: zero displacements at every handle.
fn neutral_frame(rig: &Rig, stream: &mut Stream) -> Result<RigFrame, RigError> {
    let zeros = vec![[0.0; 3]; rig.point_count()];
    let input = FrameInput::new(Measurement::Displacements3d(zeros));
    let checked = rig.check(input)?;
    rig.run(&checked, stream)
}
