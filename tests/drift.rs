//! Image tracks on the procedural sample clip with head motion (exact
//! ground truth from the renderer): the reference-template correction keeps
//! the error bounded where frame-to-frame tracking drifts.

use visage::samples::tracking::{sample_rig, track_sample_clip};
use visage::samples::{CLIP_FRAMES, ClipMotion, SampleClip, SampleFace};
use visage::track::CorrectionParams;

#[test]
fn drift_correction_bounds_the_error_under_head_motion() {
    let face = std::sync::Arc::new(SampleFace::procedural(4000));
    let rig = sample_rig(&face).unwrap();
    let clip = SampleClip::new(face.clone(), ClipMotion::Head).unwrap();
    let plain = track_sample_clip(&rig, &clip, None).unwrap();
    let corrected = track_sample_clip(&rig, &clip, Some(&CorrectionParams::default())).unwrap();
    let last = CLIP_FRAMES - 20..CLIP_FRAMES;
    let (p, c) = (plain.mean_error(last.clone()), corrected.mean_error(last));
    eprintln!("last 20 frames: frame to frame {p:.3} px, corrected {c:.3} px");
    assert!(c < 0.7 * p, "correction {c} px vs frame to frame {p} px");
    assert!(c <= 0.5, "corrected error {c} px over the last 20 frames");
    // the error does not grow: the last 20 frames are no worse than 2× the first 20
    let early = corrected.mean_error(1..21);
    assert!(c < 2.0 * early.max(0.2), "early {early} px, late {c} px");
    // most points are confirmed against the reference
    let confirmed = corrected
        .status
        .iter()
        .flatten()
        .filter(|s| **s == visage::track::TrackStatus::Corrected)
        .count();
    assert!(
        confirmed > 16 * CLIP_FRAMES * 3 / 4,
        "{confirmed} corrected point-frames"
    );
    // no point goes unmeasured for more than 10 frames in a row
    for k in 0..16 {
        let mut run = 0;
        for f in &corrected.status {
            run = if f[k].measured() { 0 } else { run + 1 };
            assert!(run <= 10, "point {k} unmeasured for {run} frames");
        }
    }
}

/// A feature on bare skin: the nose tip is painted over in every frame
/// with a flat disc, shaded by a gradient fixed to the screen (as light is),
/// so its window has nothing of its own to follow. The default correction
/// finds it untrackable in the reference image and predicts it every frame
/// from the head's pose and its textured neighbours (missing for the mesh).
/// The pose matters: the nose tip stands out of the face, so under a turning
/// head it moves more than its neighbours (the face's affine motion put it
/// 7.7 px off over the last 20 frames; the pose, 1.5 px).
#[test]
fn a_point_on_flat_skin_is_predicted_from_the_pose_and_its_neighbours() {
    use std::sync::Arc;
    use visage::track::TrackStatus;
    use visage::track::{GrayImage, Tracker};
    const K: usize = 8; // nose tip
    let face = Arc::new(SampleFace::procedural(4000));
    let rig = sample_rig(&face).unwrap();
    let clip = SampleClip::new(face.clone(), ClipMotion::Head).unwrap();
    let at_rest = rig.reference().reference_px().unwrap()[K].unwrap();
    let paint = |mut img: image::RgbImage, at: [f64; 2]| {
        let (w, h) = img.dimensions();
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (f64::from(x) - at[0], f64::from(y) - at[1]);
                if dx * dx + dy * dy <= 14.0 * 14.0 {
                    let v = (150.0 + 0.6 * f64::from(x) - 0.4 * f64::from(y)).clamp(0.0, 255.0);
                    img.put_pixel(x, y, image::Rgb([v as u8; 3]));
                }
            }
        }
        GrayImage::from_rgb(&img)
    };
    let tracker = Tracker::default();
    let reference = Arc::new(tracker.pyramid(paint(clip.reference_image(), at_rest)));
    let mut track = visage::track::ImageTrack::start(&rig, reference).unwrap();
    let texture = track.texture[K].unwrap();
    let (mut err, mut others, mut predicted) = (Vec::new(), Vec::new(), 0);
    for n in 0..CLIP_FRAMES {
        let img = paint(clip.frame_image(n).unwrap(), clip.points[n][K]);
        let correction = CorrectionParams::default();
        track
            .advance(&rig, &tracker, Some(&correction), img, "frame")
            .unwrap();
        let d = |k: usize| {
            let (p, q) = (track.points[k], clip.points[n][k]);
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()
        };
        err.push(d(K));
        others.extend((0..16).filter(|&k| k != K).map(d));
        predicted += usize::from(track.status[K] == TrackStatus::Predicted);
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (late, others) = (mean(&err[CLIP_FRAMES - 20..]), mean(&others));
    eprintln!(
        "nose tip texture {texture:.3}, {late:.2} px over the last 20 frames; other points {others:.2} px"
    );
    assert!(
        texture < CorrectionParams::default().min_texture,
        "texture {texture}"
    );
    assert_eq!(predicted, CLIP_FRAMES, "predicted in {predicted} frames");
    assert!(late < 2.5, "predicted nose tip {late} px from the truth");
    assert!(others < 0.8, "the other points {others} px from the truth");
}
