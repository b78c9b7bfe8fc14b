//! Face detection: MediaPipe's short-range detector (BlazeFace, 128×128) and the graph around it.
//!
//! The graph, after MediaPipe's `face_detection_short_range.pbtxt` and `face_detection.pbtxt`: the
//! whole image letterboxed onto the tensor (black border, values in [−1, 1]), 896 SSD anchors
//! (strides 8, 16, 16, 16), boxes and six keypoints decoded against them, scores through a sigmoid
//! kept at ≥ 0.5, weighted non-maximum suppression at IoU 0.3, then the letterbox removed.
//! Coordinates out are image pixels, y down.

use image::RgbImage;
use serde::Serialize;

use super::network::{Network, NetworkError};
use super::roi::{Border, Roi, crop, sigmoid};

/// The detector's tensor side, pixels.
pub(super) const DETECTOR_SIZE: usize = 128;
/// The least score a detection keeps (MediaPipe's `min_detection_confidence` default).
pub(super) const MIN_SCORE: f32 = 0.5;
/// Boxes overlapping the best by more than this IoU are merged into it.
const NMS_IOU: f32 = 0.3;
/// Scores are clipped to ± this before the sigmoid.
const SCORE_CLIP: f32 = 100.0;
const NUM_KEYPOINTS: usize = 6;
const NUM_COORDS: usize = 16;

/// One detected face, in image pixels (y down).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Detection {
    /// Probability that this is a face, 0–1.
    pub score: f32,
    /// `[x0, y0, x1, y1]`: the face's box.
    pub bbox: [f32; 4],
    /// Six keypoints `[x, y]`: the subject's right eye, left eye, nose tip, mouth centre, right
    /// ear tragion, left ear tragion.
    pub keypoints: [[f32; 2]; NUM_KEYPOINTS],
}

impl Detection {
    /// The box's centre, pixels.
    pub fn center(&self) -> [f32; 2] {
        [
            (self.bbox[0] + self.bbox[2]) / 2.0,
            (self.bbox[1] + self.bbox[3]) / 2.0,
        ]
    }

    /// The region the landmark model crops for this face: the box squared on its long side,
    /// ×1.5, turned so that the eyes are level (MediaPipe's
    /// `face_detection_front_detection_to_roi.pbtxt`).
    pub fn roi(&self) -> Roi {
        let rotation = Roi::rotation_between(self.keypoints[0], self.keypoints[1]);
        Roi::around_box(self.bbox, rotation, 1.5)
    }
}

/// An SSD anchor centre in the tensor's unit square (all anchors have unit size).
#[derive(Debug, Clone, Copy)]
struct Anchor {
    x: f32,
    y: f32,
}

/// The short-range detector: its network and anchors, built once and shared.
#[derive(Debug, Clone)]
pub struct Detector {
    network: Network,
    anchors: Vec<Anchor>,
}

impl Detector {
    /// The detector on a loaded network.
    pub fn new(network: Network) -> Detector {
        Detector {
            network,
            anchors: anchors(),
        }
    }

    /// Faces in `image`, best first, at most `max_faces`.
    ///
    /// # Errors
    /// [`NetworkError`] when inference fails.
    pub fn detect(
        &self,
        image: &RgbImage,
        max_faces: usize,
    ) -> Result<Vec<Detection>, NetworkError> {
        let roi = Roi::letterbox(image.width(), image.height());
        let input = crop(image, &roi, DETECTOR_SIZE, (-1.0, 1.0), Border::Zero);
        let outputs = self.network.run(input)?;
        let [regressors, scores] = &outputs[..] else {
            return Err(NetworkError::Tract(format!(
                "the detector gave {} outputs, expected 2",
                outputs.len()
            )));
        };
        let raw = self.decode(regressors, scores)?;
        let mut faces = weighted_nms(raw, NMS_IOU);
        faces.truncate(max_faces);
        Ok(faces.into_iter().map(|d| unletterbox(&d, &roi)).collect())
    }

    /// Candidates in the tensor's unit square with scores ≥ [`MIN_SCORE`].
    fn decode(&self, regressors: &[f32], scores: &[f32]) -> Result<Vec<Detection>, NetworkError> {
        let n = self.anchors.len();
        if regressors.len() != n * NUM_COORDS || scores.len() != n {
            return Err(NetworkError::Tract(format!(
                "the detector's outputs have {} and {} values, expected {} and {n}",
                regressors.len(),
                scores.len(),
                n * NUM_COORDS
            )));
        }
        let s = DETECTOR_SIZE as f32;
        let mut out = Vec::new();
        for (k, anchor) in self.anchors.iter().enumerate() {
            let score = sigmoid(scores[k].clamp(-SCORE_CLIP, SCORE_CLIP));
            if !(score >= MIN_SCORE) {
                continue;
            }
            let r = &regressors[k * NUM_COORDS..(k + 1) * NUM_COORDS];
            let (xc, yc) = (r[0] / s + anchor.x, r[1] / s + anchor.y);
            let (w, h) = (r[2] / s, r[3] / s);
            let mut keypoints = [[0.0; 2]; NUM_KEYPOINTS];
            for (j, kp) in keypoints.iter_mut().enumerate() {
                *kp = [r[4 + 2 * j] / s + anchor.x, r[5 + 2 * j] / s + anchor.y];
            }
            out.push(Detection {
                score,
                bbox: [xc - w / 2.0, yc - h / 2.0, xc + w / 2.0, yc + h / 2.0],
                keypoints,
            });
        }
        Ok(out)
    }
}

/// The 896 anchors of MediaPipe's short-range face detector (`SsdAnchorsCalculator` with 4 layers,
/// strides 8, 16, 16, 16, offsets 0.5, one aspect ratio plus the interpolated one, fixed size):
/// layers with the same stride share one grid, so each cell of the 16×16 grid has 2 anchors and
/// each cell of the 8×8 grid 6.
fn anchors() -> Vec<Anchor> {
    let strides = [8usize, 16, 16, 16];
    let mut out = Vec::with_capacity(896);
    let mut layer = 0;
    while layer < strides.len() {
        let mut per_cell = 0;
        let mut last = layer;
        while last < strides.len() && strides[last] == strides[layer] {
            per_cell += 2; // aspect ratio 1 and the interpolated scale
            last += 1;
        }
        let grid = DETECTOR_SIZE.div_ceil(strides[layer]);
        for y in 0..grid {
            for x in 0..grid {
                for _ in 0..per_cell {
                    out.push(Anchor {
                        x: (x as f32 + 0.5) / grid as f32,
                        y: (y as f32 + 0.5) / grid as f32,
                    });
                }
            }
        }
        layer = last;
    }
    out
}

fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let ix = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let iy = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = ix * iy;
    let union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// MediaPipe's weighted non-maximum suppression: the best remaining candidate absorbs every
/// candidate overlapping it by more than `threshold` (itself included); its box and keypoints
/// become their score-weighted mean, its score stays its own.
fn weighted_nms(mut candidates: Vec<Detection>, threshold: f32) -> Vec<Detection> {
    candidates.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut out = Vec::new();
    while let Some(best) = candidates.first().cloned() {
        let (group, rest): (Vec<Detection>, Vec<Detection>) = candidates
            .into_iter()
            .partition(|c| iou(&c.bbox, &best.bbox) > threshold);
        let total: f32 = group.iter().map(|c| c.score).sum();
        let mut merged = best.clone();
        if total > 0.0 {
            merged.bbox = [0.0; 4];
            merged.keypoints = [[0.0; 2]; NUM_KEYPOINTS];
            for c in &group {
                let w = c.score / total;
                for k in 0..4 {
                    merged.bbox[k] += w * c.bbox[k];
                }
                for (m, p) in merged.keypoints.iter_mut().zip(&c.keypoints) {
                    m[0] += w * p[0];
                    m[1] += w * p[1];
                }
            }
        }
        out.push(merged);
        if group.is_empty() {
            break;
        }
        candidates = rest;
    }
    out
}

/// A detection in the letterboxed tensor's unit square, in image pixels.
fn unletterbox(d: &Detection, roi: &Roi) -> Detection {
    let [x0, y0] = roi.to_image(d.bbox[0], d.bbox[1]);
    let [x1, y1] = roi.to_image(d.bbox[2], d.bbox[3]);
    Detection {
        score: d.score,
        bbox: [x0, y0, x1, y1],
        keypoints: d.keypoints.map(|[u, v]| roi.to_image(u, v)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn there_are_896_anchors_on_two_grids() {
        let a = anchors();
        assert_eq!(a.len(), 896);
        // the first two sit in the first cell of the 16×16 grid, the last in the last 8×8 cell
        assert!((a[0].x - 0.5 / 16.0).abs() < 1e-7 && (a[1].x - a[0].x).abs() < 1e-7);
        assert!((a[895].x - 7.5 / 8.0).abs() < 1e-7 && (a[895].y - 7.5 / 8.0).abs() < 1e-7);
        assert!((a[512].x - 0.5 / 8.0).abs() < 1e-7);
    }

    fn det(score: f32, x0: f32) -> Detection {
        Detection {
            score,
            bbox: [x0, 0.0, x0 + 1.0, 1.0],
            keypoints: [[x0, 0.0]; NUM_KEYPOINTS],
        }
    }

    #[test]
    fn weighted_nms_merges_overlaps_and_keeps_apart_faces() {
        let out = weighted_nms(vec![det(0.6, 0.2), det(0.9, 0.0), det(0.8, 5.0)], 0.3);
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].score, 0.9);
        // the merged box is the score-weighted mean of the two overlapping ones
        let x0 = (0.9 * 0.0 + 0.6 * 0.2) / 1.5;
        assert!((out[0].bbox[0] - x0).abs() < 1e-6);
        assert_eq!(out[1].bbox[0], 5.0);
    }

    #[test]
    fn iou_of_disjoint_and_equal_boxes() {
        assert_eq!(iou(&[0.0, 0.0, 1.0, 1.0], &[2.0, 2.0, 3.0, 3.0]), 0.0);
        assert!((iou(&[0.0, 0.0, 1.0, 1.0], &[0.0, 0.0, 1.0, 1.0]) - 1.0).abs() < 1e-6);
    }
}
