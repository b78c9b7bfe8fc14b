//! The face table: the models in video mode on the real Megamind clip against Google's MediaPipe
//! (`mp.solutions.face_mesh`, `refine_landmarks=False`, run on the same frames by
//! `tools/reference/mediapipe_reference.py`; its output is committed beside it), and their cost
//! per frame at two video sizes. Run beside `drift` (`VISAGE_BENCH_ONLY=face,drift`) for the
//! Lucas–Kanade tracker's cost in the same run.

use super::percentile;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;
use visage::face::roi::{Border, crop};
use visage::face::{FaceModels, VideoState};

/// MediaPipe's own landmarks for the clip, per frame (`None`: it found no face).
fn reference() -> Result<Vec<Option<Vec<[f64; 3]>>>, String> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tools/reference/megamind.mediapipe-plain.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).map_err(|e| e.to_string())?;
            Ok(serde_json::from_value(v["landmarks"].clone()).ok())
        })
        .collect()
}

fn frames(data: &Path) -> Result<Vec<image::RgbImage>, String> {
    let dir = data.join("video/megamind/frames");
    let mut names: Vec<_> = std::fs::read_dir(&dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "jpg"))
        .collect();
    names.sort();
    names
        .iter()
        .map(|p| {
            image::open(p)
                .map(|i| i.to_rgb8())
                .map_err(|e| e.to_string())
        })
        .collect()
}

/// The table.
pub(super) fn face_table(data: &Path) -> Result<String, String> {
    let models = FaceModels::load().map_err(|e| e.to_string())?;
    let frames = frames(data)?;
    let reference = reference()?;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nFace models in video mode on the Megamind clip ({} frames, 720×528) against MediaPipe 0.10.21 (`face_mesh`, video mode, `refine_landmarks=False`)\n",
        frames.len()
    );
    let mut state = VideoState::default();
    let (mut both, mut ours_only, mut theirs_only, mut detections) = (0, 0, 0, 0);
    let (mut means, mut maxes) = (Vec::new(), Vec::new());
    for (img, r) in frames.iter().zip(&reference) {
        let face = state.step(&models, img).map_err(|e| e.to_string())?;
        match (face, r) {
            (Some(f), Some(r)) => {
                both += 1;
                detections += usize::from(f.detected);
                let d: Vec<f64> = f
                    .landmarks
                    .points
                    .iter()
                    .zip(r)
                    .map(|(p, q)| (f64::from(p[0]) - q[0]).hypot(f64::from(p[1]) - q[1]))
                    .collect();
                means.push(d.iter().sum::<f64>() / d.len() as f64);
                maxes.push(d.iter().copied().fold(0.0, f64::max));
            }
            (Some(_), None) => ours_only += 1,
            (None, Some(_)) => theirs_only += 1,
            (None, None) => {}
        }
    }
    let worst = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
    let _ = writeln!(
        s,
        "| frames with a face, both / ours only / MediaPipe's only | detector runs | per-frame mean distance, median / worst (px) | per-frame max distance, median / worst (px) |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|");
    let _ = writeln!(
        s,
        "| {both} / {ours_only} / {theirs_only} | {detections} | {:.3} / {:.3} | {:.3} / {:.3} |",
        percentile(&mut means.clone(), 0.5),
        worst(&means),
        percentile(&mut maxes.clone(), 0.5),
        worst(&maxes)
    );
    let _ = writeln!(
        s,
        "\nCost per frame on one core, median over the clip's frames resized (ms): the detector (letterbox crop and network), the landmark model (crop and network), the landmark crop alone, and a whole video-mode frame (the region from the previous landmarks), before the mesh.\n"
    );
    let _ = writeln!(
        s,
        "| frame size | detector | landmarker | landmark crop | video-mode frame |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|");
    for (w, h) in [(640u32, 480u32), (1280, 720)] {
        let sized: Vec<image::RgbImage> = frames
            .iter()
            .step_by(3)
            .map(|f| image::imageops::resize(f, w, h, image::imageops::FilterType::Triangle))
            .collect();
        let (mut det, mut lm, mut cr, mut whole) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut state = VideoState::default();
        for img in &sized {
            let t = Instant::now();
            let d = models.detector.detect(img, 1).map_err(|e| e.to_string())?;
            det.push(t.elapsed().as_secs_f64() * 1e3);
            if let Some(d) = d.first() {
                let roi = d.roi();
                let t = Instant::now();
                let _ = crop(img, &roi, 192, (0.0, 1.0), Border::Replicate);
                cr.push(t.elapsed().as_secs_f64() * 1e3);
                let t = Instant::now();
                let _ = models
                    .landmarker
                    .landmarks(img, &roi)
                    .map_err(|e| e.to_string())?;
                lm.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let t = Instant::now();
            let f = state.step(&models, img).map_err(|e| e.to_string())?;
            if f.is_some_and(|f| !f.detected) {
                whole.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        let _ = writeln!(
            s,
            "| {w}×{h} | {:.2} | {:.2} | {:.2} | {:.2} |",
            percentile(&mut det, 0.5),
            percentile(&mut lm, 0.5),
            percentile(&mut cr, 0.5),
            percentile(&mut whole, 0.5)
        );
    }
    let t = Instant::now();
    let _ = FaceModels::load().map_err(|e| e.to_string())?;
    let _ = writeln!(
        s,
        "\nLoading and optimising both models once per process: {:.0} ms.",
        t.elapsed().as_secs_f64() * 1e3
    );
    Ok(s)
}
