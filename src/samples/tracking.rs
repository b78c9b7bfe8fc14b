//! The sample clip through an image track, measured against its ground
//! truth (the demo, the bench and the drift tests share it).

use super::{SampleClip, SampleFace};
use crate::engine::deform::Attachment;
use crate::engine::pipeline::{Anchors, HandleSpec, Rig, RigConfig};
use crate::track::{CorrectionParams, GrayImage, TrackStatus, Tracker};
use std::sync::Arc;

/// The rig a sample session builds: the face's 16 features with their
/// reference points, automatic anchors, default options.
///
/// # Errors
/// Engine errors, as text.
pub fn sample_rig(face: &SampleFace) -> Result<Rig, String> {
    let reference = face
        .reference_points
        .iter()
        .map(|p| Some(p.to_vec()))
        .collect();
    feature_rig(face, Some(reference))
}

/// A default rig (auto anchors, default options) on the face's 16
/// features, with this `reference` frame (`None`: none, the first frame
/// a detection track sees becomes it).
///
/// # Errors
/// Engine errors, as text.
pub fn feature_rig(
    face: &SampleFace,
    reference: Option<Vec<Option<Vec<f64>>>>,
) -> Result<Rig, String> {
    Rig::new(
        &face.mesh,
        &HandleSpec {
            field: "features",
            attachments: face
                .features
                .iter()
                .map(|&v| Some(Attachment::Vertex(v)))
                .collect(),
            reference,
            mouth_corners: super::MOUTH_CORNERS,
        },
        &Anchors::Auto,
        Default::default(),
        RigConfig::default(),
    )
    .map_err(|e| e.to_string())
}

/// An image track through a sample clip, measured against its ground truth.
#[derive(Debug, Clone)]
pub struct ClipTracking {
    /// Per frame and point: distance from the ground truth, pixels.
    pub errors: Vec<Vec<f64>>,
    /// Per frame and point: the status.
    pub status: Vec<Vec<TrackStatus>>,
    /// Per frame: tracking time (pyramid, LK, correction; no solve), ms.
    pub track_ms: Vec<f64>,
    /// Per frame: the deformed positions.
    pub positions: Vec<Vec<[f64; 3]>>,
    /// Linear solves over the clip.
    pub solves: usize,
}

impl ClipTracking {
    /// Mean error over frames `range`, pixels.
    pub fn mean_error(&self, range: std::ops::Range<usize>) -> f64 {
        let v: Vec<f64> = self.errors
            [range.start.min(self.errors.len())..range.end.min(self.errors.len())]
            .iter()
            .flatten()
            .copied()
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    }

    /// Point-frames that were not measured (predicted or lost).
    pub fn unmeasured(&self) -> usize {
        self.status
            .iter()
            .flatten()
            .filter(|s| !s.measured())
            .count()
    }
}

/// Tracks every frame of `clip` from its reference image through `rig`
/// (drift correction with `correction`, none with `None`).
///
/// # Errors
/// Engine errors, as text.
pub fn track_sample_clip(
    rig: &Rig,
    clip: &SampleClip,
    correction: Option<&CorrectionParams>,
) -> Result<ClipTracking, String> {
    let tracker = Tracker::default();
    let reference = Arc::new(tracker.pyramid(GrayImage::from_rgb(&clip.reference_image())));
    let mut track = crate::track::ImageTrack::start(rig, reference).map_err(|e| e.to_string())?;
    let mut out = ClipTracking {
        errors: Vec::new(),
        status: Vec::new(),
        track_ms: Vec::new(),
        positions: Vec::new(),
        solves: 0,
    };
    for n in 0..super::CLIP_FRAMES {
        let img = GrayImage::from_rgb(&clip.frame_image(n).ok_or("missing frame")?);
        let t = std::time::Instant::now();
        let f = track
            .advance(rig, &tracker, correction, img, "frame")
            .map_err(|e| e.to_string())?;
        out.track_ms
            .push(t.elapsed().as_secs_f64() * 1e3 - f.frame.stats.solve_ms);
        out.errors.push(
            track
                .points
                .iter()
                .zip(&clip.points[n])
                .map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt())
                .collect(),
        );
        out.status.push(track.status.clone());
        out.solves += f.frame.stats.iterations;
        out.positions.push(f.frame.positions);
    }
    Ok(out)
}
