//! The tracking tables: drift on the rendered sample clips with exact
//! truth, and the tracker's cost.

use super::{ms, percentile};
use std::fmt::Write as _;
use std::time::Instant;
use visage::samples::{self, SampleFace};

/// The drift correction before local warps (window 21, one affine for the
/// face, every point tracked).
pub(crate) const WINDOW21_ONE_AFFINE: visage::track::CorrectionParams =
    visage::track::CorrectionParams {
        window: 21,
        local_sigma: 0.0,
        min_texture: 0.0,
        ..visage::track::CorrectionParams::DEFAULT
    };

/// The drift correction before the texture test (window 15, local warps,
/// every point tracked however flat its window).
pub(crate) const EVERY_POINT_TRACKED: visage::track::CorrectionParams =
    visage::track::CorrectionParams {
        min_texture: 0.0,
        ..visage::track::CorrectionParams::DEFAULT
    };

/// The settings the track tables run, oldest first: frame to frame, the
/// two earlier corrections, the default.
pub fn corrections() -> [Option<visage::track::CorrectionParams>; 4] {
    [
        None,
        Some(WINDOW21_ONE_AFFINE),
        Some(EVERY_POINT_TRACKED),
        Some(visage::track::CorrectionParams::default()),
    ]
}

/// How the tables name a correction setting.
pub fn correction_name(c: Option<&visage::track::CorrectionParams>) -> &'static str {
    match c {
        None => "none (frame to frame)",
        Some(c) if *c == WINDOW21_ONE_AFFINE => "reference, 21 px, one affine",
        Some(c) if *c == EVERY_POINT_TRACKED => {
            "reference, 15 px, local warps, every point tracked"
        }
        Some(c) if *c == visage::track::CorrectionParams::default() => {
            "reference, 15 px, local warps, flat windows predicted (default)"
        }
        Some(_) => "reference (other settings)",
    }
}

/// Image tracks through the sample clips (still and head motion, both
/// faces) with and without drift correction, against ground truth.
pub fn drift_table() -> String {
    use visage::samples::tracking::{sample_rig, track_sample_clip};
    let mut s = String::from(
        "\nImage tracks on the rendered sample clips (16 features, 640×480, 100 frames), error against ground truth\n\n| face | head | correction | mean px frames 1–10 | mean px clip | ratio | mean px last 20 | worst px | not measured (point-frames) | longest unmeasured run | track ms median (no solve) |\n|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let faces = [SampleFace::ict().ok(), Some(SampleFace::procedural(13_000))];
    for face in faces.into_iter().flatten() {
        let face = std::sync::Arc::new(face);
        let Ok(rig) = sample_rig(&face) else {
            continue;
        };
        for motion in [samples::ClipMotion::None, samples::ClipMotion::Head] {
            let Ok(clip) = samples::SampleClip::new(face.clone(), motion) else {
                continue;
            };
            for correction in corrections() {
                let Ok(t) = track_sample_clip(&rig, &clip, correction.as_ref()) else {
                    continue;
                };
                let early = t.mean_error(1..11);
                let all = t.mean_error(0..samples::CLIP_FRAMES);
                let last = t.mean_error(samples::CLIP_FRAMES - 20..samples::CLIP_FRAMES);
                let worst = t.errors.iter().flatten().copied().fold(0.0, f64::max);
                let mut longest = 0;
                for k in 0..16 {
                    let mut run = 0;
                    for f in &t.status {
                        run = if f[k].measured() { 0 } else { run + 1 };
                        longest = longest.max(run);
                    }
                }
                if std::env::var("VISAGE_BENCH_DEBUG").is_ok() {
                    let per: Vec<String> = (0..16)
                        .map(|k| {
                            let e: f64 = t.errors[80..].iter().map(|f| f[k]).sum::<f64>() / 20.0;
                            let c = t.status[80..]
                                .iter()
                                .filter(|f| f[k] == visage::track::TrackStatus::Corrected)
                                .count();
                            format!("{k}:{e:.2}/{c}")
                        })
                        .collect();
                    eprintln!(
                        "{:?} {:?} {}: {}",
                        face.kind,
                        motion,
                        correction.is_some(),
                        per.join(" ")
                    );
                }
                let mut ms = t.track_ms.clone();
                let _ = writeln!(
                    s,
                    "| {} | {:?} | {} | {early:.3} | {all:.3} | {:.2} | {last:.3} | {worst:.2} | {} | {longest} | {:.2} |",
                    face.kind.name(),
                    motion,
                    correction_name(correction.as_ref()),
                    all / early.max(1e-9),
                    t.unmeasured(),
                    percentile(&mut ms, 0.5)
                );
            }
        }
    }
    s
}

/// Tracker speed (16 points, 640×480, single thread, decode excluded),
/// decode times, and accuracy on the rendered sample clip against ground truth.
pub fn tracking_table() -> String {
    use visage::track::{GrayImage, PointStatus, Tracker, TrackerParams, decode};
    let face = std::sync::Arc::new(SampleFace::procedural(13_000));
    let Ok(clip) = samples::SampleClip::new(face.clone(), samples::ClipMotion::None) else {
        return String::new();
    };
    let mut s = String::from(
        "\nTracking: 16 points on 640×480 frames of the rendered sample clip (100 frames, sequential, single thread)\n\n| tracker | track ms median / p95 (decode excluded) | pyramid ms median | mean error px | worst px | lost points |\n|---|---:|---:|---:|---:|---:|\n",
    );
    let frames: Vec<image::RgbImage> = (0..samples::CLIP_FRAMES)
        .filter_map(|n| clip.frame_image(n))
        .collect();
    for (name, params) in [
        ("defaults + forward-backward", TrackerParams::default()),
        (
            "defaults, no forward-backward",
            TrackerParams {
                forward_backward: None,
                ..Default::default()
            },
        ),
    ] {
        let tr = Tracker::new(params);
        let mut prev = tr.pyramid(GrayImage::from_rgb(&clip.reference_image()));
        let mut pts = face.reference_points.clone();
        let (mut times, mut pyr_times) = (Vec::new(), Vec::new());
        let (mut sum, mut count, mut worst, mut lost) = (0.0, 0, 0.0f64, 0);
        for (n, img) in frames.iter().enumerate() {
            let g = GrayImage::from_rgb(img);
            let t0 = Instant::now();
            let next = tr.pyramid(g);
            pyr_times.push(ms(t0));
            let t1 = Instant::now();
            let out = tr.track(&prev, &next, &pts, None);
            times.push(ms(t1));
            for (k, o) in out.iter().enumerate() {
                if o.status == PointStatus::Tracked {
                    pts[k] = o.position;
                } else {
                    lost += 1;
                }
                let e = ((pts[k][0] - clip.points[n][k][0]).powi(2)
                    + (pts[k][1] - clip.points[n][k][1]).powi(2))
                .sqrt();
                sum += e;
                count += 1;
                worst = worst.max(e);
            }
            prev = next;
        }
        let _ = writeln!(
            s,
            "| {name} | {:.2} / {:.2} | {:.2} | {:.3} | {:.3} | {lost} |",
            percentile(&mut times.clone(), 0.5),
            percentile(&mut times, 0.95),
            percentile(&mut pyr_times, 0.5),
            sum / f64::from(count.max(1)),
            worst
        );
    }
    let frame = &frames[frames.len() / 2];
    let mut png = Vec::new();
    let mut jpg = Vec::new();
    let _ = frame.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png);
    let _ = frame.write_to(
        &mut std::io::Cursor::new(&mut jpg),
        image::ImageFormat::Jpeg,
    );
    for (name, bytes) in [("PNG", &png), ("JPEG", &jpg)] {
        let mut t: Vec<f64> = (0..10)
            .map(|_| {
                let t0 = Instant::now();
                let _ = decode(bytes, 1 << 26);
                ms(t0)
            })
            .collect();
        let _ = writeln!(
            s,
            "\n{name} decode of a 640×480 frame ({} KB): {:.2} ms median",
            bytes.len() / 1024,
            percentile(&mut t, 0.5)
        );
    }
    s
}
