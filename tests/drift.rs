//! Image tracks on the procedural sample clip with head motion (exact
//! ground truth from the renderer): the reference-template correction keeps
//! the error bounded where frame-to-frame tracking drifts.

use visage::demo::{sample_rig, track_sample_clip};
use visage::sample::{CLIP_FRAMES, ClipMotion, SampleClip, SampleFace};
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
        .filter(|s| **s == visage::pipeline::TrackStatus::Corrected)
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
