//! The 468-point face landmark model (MediaPipe Face Mesh, 192×192) and the graph around it.
//!
//! After MediaPipe's `face_landmark_cpu.pbtxt`: the region cropped onto the tensor (edge pixels
//! replicated, values in [0, 1]), 468 × (x, y, z) in tensor pixels plus a face-presence logit, the
//! points projected back through the region. Out: image pixels, y down, and z in pixels at the
//! scale of x (MediaPipe's `z_norm × width`), negative toward the camera.

use image::RgbImage;

use super::network::{Network, NetworkError};
use super::roi::{Border, Roi, crop, sigmoid};

/// The landmark model's tensor side, pixels.
pub(super) const LANDMARK_SIZE: usize = 192;
/// Landmarks per face.
pub(crate) const NUM_LANDMARKS: usize = 468;
/// Below this face-presence probability the landmarks are dropped (MediaPipe's
/// `min_tracking_confidence` default).
pub(super) const MIN_PRESENCE: f32 = 0.5;
/// MediaPipe's landmarks at the outer eye corners, whose line sets the next region's rotation.
const EYE_OUTER: [usize; 2] = [33, 263];

/// The 468 landmarks of one face.
#[derive(Debug, Clone, PartialEq)]
pub struct FaceLandmarks {
    /// Probability that the region holds a face, 0–1.
    pub presence: f32,
    /// `[x, y, z]` per landmark: pixels, y down, z at the scale of x and negative toward the camera.
    pub points: Vec<[f32; 3]>,
}

impl FaceLandmarks {
    /// The axis-aligned box of the points in x–y, `[x0, y0, x1, y1]` pixels.
    pub fn bbox(&self) -> [f32; 4] {
        let mut b = [f32::MAX, f32::MAX, f32::MIN, f32::MIN];
        for p in &self.points {
            b[0] = b[0].min(p[0]);
            b[1] = b[1].min(p[1]);
            b[2] = b[2].max(p[0]);
            b[3] = b[3].max(p[1]);
        }
        b
    }

    /// The region to crop on the next frame of a video: the points' box squared on its long side,
    /// ×1.5, turned so that the outer eye corners are level (MediaPipe's
    /// `face_landmark_landmarks_to_roi.pbtxt`).
    pub(crate) fn next_roi(&self) -> Roi {
        let [a, b] = EYE_OUTER.map(|k| [self.points[k][0], self.points[k][1]]);
        Roi::around_box(self.bbox(), Roi::rotation_between(a, b), 1.5)
    }
}

/// The landmark model, built once and shared.
#[derive(Debug, Clone)]
pub struct Landmarker {
    network: Network,
}

impl Landmarker {
    /// The landmarker on a loaded network.
    pub fn new(network: Network) -> Landmarker {
        Landmarker { network }
    }

    /// The face's landmarks in `roi`, whatever their presence (the caller compares it with
    /// [`MIN_PRESENCE`]).
    ///
    /// # Errors
    /// [`NetworkError`] when inference fails.
    pub fn landmarks(&self, image: &RgbImage, roi: &Roi) -> Result<FaceLandmarks, NetworkError> {
        let input = crop(image, roi, LANDMARK_SIZE, (0.0, 1.0), Border::Replicate);
        let outputs = self.network.run(input)?;
        let [coords, flag] = &outputs[..] else {
            return Err(NetworkError::Tract(format!(
                "the landmark model gave {} outputs, expected 2",
                outputs.len()
            )));
        };
        if coords.len() != NUM_LANDMARKS * 3 || flag.len() != 1 {
            return Err(NetworkError::Tract(format!(
                "the landmark model's outputs have {} and {} values",
                coords.len(),
                flag.len()
            )));
        }
        let s = LANDMARK_SIZE as f32;
        let points = coords
            .chunks_exact(3)
            .map(|c| {
                let [x, y] = roi.to_image(c[0] / s, c[1] / s);
                [x, y, c[2] / s * roi.width]
            })
            .collect();
        Ok(FaceLandmarks {
            presence: sigmoid(flag[0]),
            points,
        })
    }
}
