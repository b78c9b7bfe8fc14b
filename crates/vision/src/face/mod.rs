//! Faces on frame images: detection and 468 3D landmarks, in pure Rust.
//!
//! MediaPipe's short-range face detector and its 468-point face landmark model (Apache-2.0,
//! embedded; see `models/NOTICE`) run through our own TFLite loader ([`network`]) on tract. The
//! graph around them ([`detector`], [`landmarker`], [`roi`]) follows MediaPipe's published graphs;
//! [`video`] is its video mode. No HTTP here, and nothing of meshes: this layer turns pixels into
//! points.
//!
//! Conventions: image pixels, x right and y down; landmark z in pixels at the scale of x, negative
//! toward the camera (MediaPipe's `z_norm × width`).

mod detector;
mod landmarker;
mod network;
pub mod roi;
pub mod track;
mod video;

use std::sync::OnceLock;

use image::RgbImage;

pub use detector::{Detection, Detector};
pub use landmarker::{FaceLandmarks, Landmarker};
pub use network::{Network, NetworkError};
pub use track::{
    DetectionFrame, DetectionSnapshot, DetectionStatus, DetectionTrack, NeutralChoice, PointMap,
};
pub use video::{TrackedFace, VideoState};

/// MediaPipe's short-range face detector, as published.
const DETECTOR_MODEL: &[u8] = include_bytes!("models/face_detection_short_range.tflite");
/// MediaPipe's 468-point face landmark model, as published.
const LANDMARK_MODEL: &[u8] = include_bytes!("models/face_landmark.tflite");

/// The least image side the models are run on, pixels: smaller images are refused.
pub const MIN_IMAGE_SIDE: u32 = 32;

/// Both models, loaded and optimised once per process and shared by every call.
#[derive(Debug, Clone)]
pub struct FaceModels {
    /// The face detector.
    pub detector: Detector,
    /// The landmark model.
    pub landmarker: Landmarker,
}

/// One face of a still image.
#[derive(Debug, Clone, PartialEq)]
pub struct Face {
    /// The detector's score, 0–1.
    pub score: f32,
    /// The detector's box, `[x0, y0, x1, y1]` pixels.
    pub bbox: [f32; 4],
    /// The 468 landmarks, pixels.
    pub landmarks: FaceLandmarks,
}

impl FaceModels {
    /// Loads the embedded models (about 40 ms and 60–100 ms on one core).
    ///
    /// # Errors
    /// [`NetworkError`] if a model does not load (a build with broken model files).
    pub fn load() -> Result<FaceModels, NetworkError> {
        Ok(FaceModels {
            detector: Detector::new(Network::from_tflite(DETECTOR_MODEL)?),
            landmarker: Landmarker::new(Network::from_tflite(LANDMARK_MODEL)?),
        })
    }

    /// The process's models, loaded on first use.
    ///
    /// # Errors
    /// The load's error, as text (the same on every call).
    pub fn shared() -> Result<&'static FaceModels, String> {
        static MODELS: OnceLock<Result<FaceModels, String>> = OnceLock::new();
        MODELS
            .get_or_init(|| FaceModels::load().map_err(|e| e.to_string()))
            .as_ref()
            .map_err(Clone::clone)
    }

    /// Static mode: every face of one image (at most `max_faces`, best first) with its landmarks;
    /// faces whose landmark presence is under 0.5 are dropped.
    ///
    /// # Errors
    /// [`NetworkError`] when inference fails.
    pub fn faces(&self, image: &RgbImage, max_faces: usize) -> Result<Vec<Face>, NetworkError> {
        let mut out = Vec::new();
        for d in self.detector.detect(image, max_faces)? {
            let landmarks = self.landmarker.landmarks(image, &d.roi())?;
            if landmarks.presence >= landmarker::MIN_PRESENCE {
                out.push(Face {
                    score: d.score,
                    bbox: d.bbox,
                    landmarks,
                });
            }
        }
        Ok(out)
    }
}
