//! Video mode: one face followed through the frames of a clip, as MediaPipe's face mesh does it.
//!
//! The detector runs on the first frame, and whenever the landmark model's face presence on the
//! region carried over from the previous frame falls under [`MIN_PRESENCE`] (the face left, or a
//! scene cut); otherwise the region comes from the previous frame's landmarks. As in MediaPipe, the
//! frame on which the carried region loses the face has no face, and the detector runs on the next
//! one. (Running it on that same frame instead was tried: it changes the next frames' regions, and
//! with them the landmarks by up to 6.6 px on the Megamind clip, for one frame more with a face.)
//! With several faces, the one nearest the previous face is followed. Unlike MediaPipe, a
//! detected frame's landmarks are run again on their own region until they settle ([`settle`]),
//! so the frame after it, if unchanged, reproduces them.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::FaceModels;
use super::detector::Detection;
use super::landmarker::{FaceLandmarks, MIN_PRESENCE};
use super::network::NetworkError;
use super::roi::Roi;

/// What video mode carries from one frame to the next; small, serialisable, so another replica
/// can continue a track.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VideoState {
    /// The region to crop on the next frame, from this frame's landmarks; `None` runs the detector.
    pub roi: Option<Roi>,
    /// The followed face's centre on the last frame it was seen, pixels.
    pub last_center: Option<[f32; 2]>,
}

/// A face found on one frame of a video.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackedFace {
    /// The landmark model's face presence, 0–1.
    pub score: f32,
    /// The landmarks' box, `[x0, y0, x1, y1]` pixels.
    pub bbox: [f32; 4],
    /// The 468 landmarks, pixels (z at the scale of x).
    pub landmarks: FaceLandmarks,
    /// Whether the detector ran on this frame (the first frame, or after the face was lost).
    pub detected: bool,
}

impl VideoState {
    /// Follows the face onto `image`: `None` when no face is there (the state is then reset, so
    /// the next frame runs the detector).
    ///
    /// # Errors
    /// [`NetworkError`] when inference fails.
    pub fn step(
        &mut self,
        models: &FaceModels,
        image: &RgbImage,
    ) -> Result<Option<TrackedFace>, NetworkError> {
        if let Some(roi) = self.roi.filter(|r| overlaps(r, image)) {
            let landmarks = models.landmarker.landmarks(image, &roi)?;
            if landmarks.presence >= MIN_PRESENCE {
                return Ok(Some(self.keep(landmarks, false)));
            }
            // lost: this frame has no face, the next runs the detector near where it was
            self.roi = None;
            return Ok(None);
        }
        let detections = models.detector.detect(image, usize::MAX)?;
        let Some(detection) = self.pick(&detections) else {
            *self = VideoState::default();
            return Ok(None);
        };
        let landmarks = models.landmarker.landmarks(image, &detection.roi())?;
        if !(landmarks.presence >= MIN_PRESENCE) {
            *self = VideoState::default();
            return Ok(None);
        }
        let landmarks = settle(models, image, landmarks)?;
        Ok(Some(self.keep(landmarks, true)))
    }

    fn keep(&mut self, landmarks: FaceLandmarks, detected: bool) -> TrackedFace {
        let bbox = landmarks.bbox();
        self.roi = Some(landmarks.next_roi());
        self.last_center = Some([(bbox[0] + bbox[2]) / 2.0, (bbox[1] + bbox[3]) / 2.0]);
        TrackedFace {
            score: landmarks.presence,
            bbox,
            landmarks,
            detected,
        }
    }

    /// The detection to follow: the nearest to the last face seen, else the best.
    fn pick<'a>(&self, detections: &'a [Detection]) -> Option<&'a Detection> {
        match self.last_center {
            Some([x, y]) => detections.iter().min_by(|a, b| {
                let d = |d: &Detection| {
                    let [cx, cy] = d.center();
                    (cx - x).powi(2) + (cy - y).powi(2)
                };
                d(a).total_cmp(&d(b))
            }),
            None => detections.first(),
        }
    }
}

/// Landmark runs at most after a detection, to settle them on their own region.
const SETTLE_ROUNDS: usize = 4;

/// Landmarks that move less than this between two runs have settled, pixels.
const SETTLE_PX: f32 = 0.05;

/// A detected frame's landmarks run again on the region of their own answer until they settle
/// (at most [`SETTLE_ROUNDS`] runs, until no point moves [`SETTLE_PX`]): they then come from the
/// same rule as every later frame's (the previous landmarks' region), so an unchanged face on the
/// next frame gives unchanged landmarks. The detector's region and the landmarks' own disagree by
/// about 2 px on the same image, which a detection track's reference would read as expression.
fn settle(
    models: &FaceModels,
    image: &RgbImage,
    mut landmarks: FaceLandmarks,
) -> Result<FaceLandmarks, NetworkError> {
    for _ in 0..SETTLE_ROUNDS {
        let next = models.landmarker.landmarks(image, &landmarks.next_roi())?;
        if !(next.presence >= MIN_PRESENCE) {
            break;
        }
        let moved = landmarks
            .points
            .iter()
            .zip(&next.points)
            .map(|(a, b)| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt())
            .fold(0.0f32, f32::max);
        landmarks = next;
        if !(moved >= SETTLE_PX) {
            break;
        }
    }
    Ok(landmarks)
}

/// Whether a region is usable on this image: finite, and touching it.
fn overlaps(roi: &Roi, image: &RgbImage) -> bool {
    let r = roi.width.max(roi.height);
    roi.is_valid()
        && roi.cx + r > 0.0
        && roi.cy + r > 0.0
        && roi.cx - r < image.width() as f32
        && roi.cy - r < image.height() as f32
}
