//! `visage demo`: the whole pipeline offline on the built-in sample clip.
//!
//! Renders the scripted clip, tracks the 16 features frame to frame from the
//! reference image, transfers the tracked displacements onto the sample
//! face, and writes into the output folder: `frames.bin` (little-endian f32
//! x, y, z per vertex, frame after frame), `clip.glb` (the animated GLB,
//! basis encoding), `contact_sheet.png` (source frames above renders of the
//! deformed mesh, every 10th frame) and `report.txt` (tracking error against
//! ground truth, solves per frame).

use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;
use visage::output::animation::MorphSet;
use visage::samples::tracking::{sample_rig, track_sample_clip};
use visage::samples::{self, ClipMotion, SampleClip, SampleFace};
use visage::track::CorrectionParams;

/// Runs the demo into `out` (created if missing) on `face`, with the head
/// still or moving; returns the report text.
///
/// # Errors
/// I/O or engine errors, as text.
pub fn run(out: &Path, face: Arc<SampleFace>, motion: ClipMotion) -> Result<String, String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let clip = SampleClip::new(face.clone(), motion).map_err(|e| e.to_string())?;
    let rig = sample_rig(&face)?;
    let session = &rig.session;
    let tracked = track_sample_clip(&rig, &clip, Some(&CorrectionParams::default()))?;
    let mut sources = Vec::new();
    let mut bin = Vec::new();
    for (n, positions) in tracked.positions.iter().enumerate() {
        for p in positions {
            for x in p {
                bin.extend_from_slice(&(*x as f32).to_le_bytes());
            }
        }
        if n % 10 == 0 {
            sources.push((
                clip.frame_image(n).ok_or("missing frame")?,
                positions.clone(),
            ));
        }
    }
    let frames = &tracked.positions;
    let solves = tracked.solves;
    let lost = tracked.unmeasured();
    std::fs::write(out.join("frames.bin"), &bin).map_err(|e| e.to_string())?;
    let morph = MorphSet::basis(
        &face.mesh.positions,
        frames,
        1e-4 * session.summary().diagonal,
    );
    let glb = visage::output::gltf::animated_glb(
        None,
        &face.mesh,
        &face.mesh.positions,
        &morph,
        25.0,
        None,
    )
    .map_err(|e| e.to_string())?;
    std::fs::write(out.join("clip.glb"), &glb).map_err(|e| e.to_string())?;
    // contact sheet: source frame above the render of the deformed mesh
    let (w, h) = (samples::IMAGE_WIDTH / 2, samples::IMAGE_HEIGHT / 2);
    let mut sheet = image::RgbImage::new(w * sources.len() as u32, 2 * h);
    for (i, (src, pos)) in sources.iter().enumerate() {
        let rendered =
            visage::output::render::render(&face.mesh, pos, &|_| [0.75, 0.75, 0.78], &face.camera);
        for (row, img) in [(0, src), (1, &rendered)] {
            let small = image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle);
            image::imageops::replace(
                &mut sheet,
                &small,
                i64::from(w) * i as i64,
                i64::from(h) * row,
            );
        }
    }
    sheet
        .save(out.join("contact_sheet.png"))
        .map_err(|e| e.to_string())?;
    let mut report = String::new();
    let _ = writeln!(
        report,
        "visage demo: {} frames of the sample clip (head motion: {motion:?}), {} face of {} vertices",
        samples::CLIP_FRAMES,
        face.kind.name(),
        face.mesh.positions.len()
    );
    let _ = writeln!(
        report,
        "tracking: mean error {:.3} px against ground truth (last 20 frames {:.3} px), {lost} point-frames not measured",
        tracked.mean_error(0..samples::CLIP_FRAMES),
        tracked.mean_error(samples::CLIP_FRAMES - 20..samples::CLIP_FRAMES)
    );
    let _ = writeln!(
        report,
        "deformation: {:.2} solves per frame (warm-started)",
        solves as f64 / samples::CLIP_FRAMES as f64
    );
    let _ = writeln!(
        report,
        "clip.glb: {} morph targets, {:.2} MB, max vertex error {:.2e} mesh units",
        morph.targets.len(),
        glb.len() as f64 / 1e6,
        morph.max_error
    );
    let _ = writeln!(
        report,
        "wrote frames.bin, clip.glb, contact_sheet.png to {}",
        out.display()
    );
    std::fs::write(out.join("report.txt"), &report).map_err(|e| e.to_string())?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    #[test]
    fn demo_writes_its_outputs_and_tracks_well() {
        let dir = std::env::temp_dir().join(format!("visage-demo-{}", std::process::id()));
        let face = std::sync::Arc::new(visage::samples::SampleFace::procedural(1500));
        let report = super::run(&dir, face, visage::samples::ClipMotion::None).unwrap();
        for f in ["frames.bin", "clip.glb", "contact_sheet.png", "report.txt"] {
            assert!(dir.join(f).exists(), "{f} missing");
        }
        let err: f64 = report
            .split("mean error ")
            .nth(1)
            .and_then(|s| s.split(' ').next())
            .and_then(|s| s.parse().ok())
            .unwrap();
        assert!(err < 0.5, "{report}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
