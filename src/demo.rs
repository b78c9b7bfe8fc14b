//! `visage demo`: the whole pipeline offline on the built-in sample clip.
//!
//! Renders the scripted clip, tracks the 16 features frame to frame from the
//! reference image, transfers the tracked displacements onto the sample
//! face, and writes into the output folder: `frames.bin` (little-endian f32
//! x, y, z per vertex, frame after frame), `clip.glb` (the animated GLB,
//! basis encoding), `contact_sheet.png` (source frames above renders of the
//! deformed mesh, every 10th frame) and `report.txt` (tracking error against
//! ground truth, solves per frame).
//!
//! `visage demo --video DIR` runs a folder of real frames instead (PNG or JPEG, in name order): the
//! face models find the face on every frame, a detection track drives the sample face (its first
//! frame with a face is the neutral), and the folder gets `clip.glb` and a contact sheet of the
//! frames with their detected landmarks drawn, above the mesh.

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
pub(crate) fn run(out: &Path, face: Arc<SampleFace>, motion: ClipMotion) -> Result<String, String> {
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
    let glb_bytes = write_clip(out, &face, &morph)?;
    let cell = (samples::IMAGE_WIDTH / 2, samples::IMAGE_HEIGHT / 2);
    write_contact_sheet(&out.join("contact_sheet.png"), &face, &sources, cell)?;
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
        glb_bytes as f64 / 1e6,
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

/// Writes a contact sheet to `path`: each source frame above the render of the mesh it drove, every
/// cell `cell` pixels (width, height).
fn write_contact_sheet(
    path: &Path,
    face: &SampleFace,
    cells: &[(image::RgbImage, Vec<[f64; 3]>)],
    (w, h): (u32, u32),
) -> Result<(), String> {
    let mut sheet = image::RgbImage::new(w * cells.len() as u32, 2 * h);
    for (i, (src, pos)) in cells.iter().enumerate() {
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
    sheet.save(path).map_err(|e| e.to_string())
}

/// The frame images of `dir`, PNG or JPEG, in name order.
fn frame_files(dir: &Path) -> Result<Vec<std::path::PathBuf>, String> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| matches!(x.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(format!("{}: no PNG or JPEG frames", dir.display()));
    }
    Ok(files)
}

/// `img` with `points` (pixels) drawn as small green crosses.
fn draw_points(img: &image::RgbImage, points: &[[f32; 3]]) -> image::RgbImage {
    let mut out = img.clone();
    let (w, h) = (out.width() as i64, out.height() as i64);
    for p in points {
        let (x, y) = (p[0].round() as i64, p[1].round() as i64);
        for (dx, dy) in [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)] {
            let (u, v) = (x + dx, y + dy);
            if (0..w).contains(&u) && (0..h).contains(&v) {
                out.put_pixel(u as u32, v as u32, image::Rgb([40, 255, 80]));
            }
        }
    }
    out
}

/// Runs a folder of real frames through a detection track on `face` into `out`; returns the report.
///
/// # Errors
/// I/O, model or engine errors, as text.
pub(crate) fn run_video(out: &Path, dir: &Path, face: Arc<SampleFace>) -> Result<String, String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let files = frame_files(dir)?;
    let rig = visage::samples::tracking::feature_rig(&face, None)?;
    let models = visage::face::FaceModels::load().map_err(|e| e.to_string())?;
    let map = visage::face::PointMap::features();
    let mut track = visage::face::DetectionTrack::new(&map, visage::face::NeutralChoice::default());
    let every = files.len().div_ceil(8).max(1);
    let (mut frames, mut sheet_cells, mut faceless, mut solves) = (Vec::new(), Vec::new(), 0, 0);
    let t0 = std::time::Instant::now();
    for (n, f) in files.iter().enumerate() {
        let img = image::open(f)
            .map_err(|e| format!("{}: {e}", f.display()))?
            .to_rgb8();
        let result = track
            .frame(&rig, &map, &models, &img)
            .map_err(|e| format!("{}: {e}", f.display()))?;
        solves += result.frame.frame.stats.iterations;
        faceless += usize::from(result.face.is_none());
        if n % every == 0 {
            let drawn = match &result.face {
                Some(face) => draw_points(&img, &face.landmarks.points),
                None => img.clone(),
            };
            sheet_cells.push((drawn, result.frame.frame.positions.clone()));
        }
        frames.push(result.frame.frame.positions);
    }
    let elapsed = t0.elapsed().as_secs_f64();
    let diagonal = rig.session.summary().diagonal;
    let morph = MorphSet::basis(&face.mesh.positions, &frames, 1e-4 * diagonal);
    let glb_bytes = write_clip(out, &face, &morph)?;
    write_contact_sheet(
        &out.join("contact_sheet.png"),
        &face,
        &sheet_cells,
        (240, 180),
    )?;
    let mut report = String::new();
    let _ = writeln!(
        report,
        "visage demo --video: {} frames from {} on the {} face ({} vertices), {faceless} without a face",
        files.len(),
        dir.display(),
        face.kind.name(),
        face.mesh.positions.len()
    );
    let _ = writeln!(
        report,
        "{:.1} ms per frame (face models and deformation), {:.2} solves per frame",
        1e3 * elapsed / files.len() as f64,
        solves as f64 / files.len() as f64
    );
    let _ = writeln!(
        report,
        "clip.glb: {} morph targets, {:.2} MB; wrote clip.glb, contact_sheet.png, report.txt to {}",
        morph.targets.len(),
        glb_bytes as f64 / 1e6,
        out.display()
    );
    std::fs::write(out.join("report.txt"), &report).map_err(|e| e.to_string())?;
    Ok(report)
}

/// Writes the clip as `clip.glb` in `out`, at 25 frames/s: its size in bytes.
fn write_clip(out: &Path, face: &SampleFace, morph: &MorphSet) -> Result<usize, String> {
    let glb = visage::output::gltf::animated_glb(
        None,
        &face.mesh,
        &face.mesh.positions,
        morph,
        25.0,
        None,
    )
    .map_err(|e| e.to_string())?;
    std::fs::write(out.join("clip.glb"), &glb).map_err(|e| e.to_string())?;
    Ok(glb.len())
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

    #[test]
    fn video_demo_tracks_a_folder_of_real_frames() {
        let base = std::env::temp_dir().join(format!("visage-video-{}", std::process::id()));
        let frames = base.join("frames");
        std::fs::create_dir_all(&frames).unwrap();
        let photo = image::load_from_memory(visage::samples::PHOTO_PNG).unwrap();
        photo.save(frames.join("000.png")).unwrap();
        photo.save(frames.join("001.png")).unwrap();
        image::RgbImage::new(64, 64)
            .save(frames.join("002.png"))
            .unwrap();
        let face = std::sync::Arc::new(visage::samples::SampleFace::procedural(1500));
        let report = super::run_video(&base.join("out"), &frames, face).unwrap();
        assert!(report.contains("3 frames"), "{report}");
        assert!(report.contains("1 without a face"), "{report}");
        for f in ["clip.glb", "contact_sheet.png", "report.txt"] {
            assert!(base.join("out").join(f).exists(), "{f} missing");
        }
        let _ = std::fs::remove_dir_all(&base);
    }
}
