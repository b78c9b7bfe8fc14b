//! The Megamind neutral note: the real clip's first frame as the neutral,
//! taken as it is and with its expression estimated and taken away, and a
//! contact sheet of the frames, their crops and the meshes.

use super::ict::Ict;
use super::megamind::{Clip, ClipStats, ict_rig_with, point_ids};
use super::ms;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;
use visage::engine::deform::DeformOptions;
use visage::engine::pipeline::{FrameInput, HeadPoseMode, Measurement, On, RigConfig, Stream};

/// The Megamind clip's neutral note ([`neutral_note`]).
/// The 478 3D landmark frames with the first frame as the reference, its neutral taken as it is
/// and estimated ([`visage::engine::pipeline::NeutralMode`]): the two rows, the estimated
/// expression, and a contact sheet (source frames above both meshes) written to
/// `target/bench/megamind-neutral.jpg` when the frame images are there.
pub(super) fn megamind_neutral(data: &Path, ict: &Ict) -> Result<String, String> {
    let clip = Clip::load(data, ict)?;
    let have_images = clip.images.iter().all(|p| p.exists());
    neutral_note(ict, &clip, have_images)
}

fn neutral_note(ict: &Ict, clip: &Clip, have_images: bool) -> Result<String, String> {
    use visage::engine::pipeline::NeutralMode;
    let ids = point_ids(true);
    let pick = |lm: &[[f64; 3]]| -> Vec<Option<Vec<f64>>> {
        ids.iter().map(|&i| Some(lm[i].to_vec())).collect()
    };
    let shot: Vec<usize> = (clip.first..clip.shot_end).collect();
    let sheet_frames: Vec<usize> = (0..8).map(|k| shot[k * (shot.len() - 1) / 7]).collect();
    let mut s = String::from(
        "\n\nA neutral that is neutral, on the clip (478 landmarks, 3D, reference = the first frame, pose removed): the reference taken as the neutral, and its expression estimated and taken away (`neutral: estimate`, the default for a detected reference)\n\n| neutral | head pose | yaw range ° | pitch range ° | roll range ° | largest displacement median / p95 / max (mesh units) | jitter | frames implausible / pose held | ms per frame median | solves per frame mean (unconverged frames; stalled) |\n|---|---|---|---|---|---|---:|---:|---:|---:|\n",
    );
    let mut sheet_rows = Vec::new();
    let mut estimate_line = String::new();
    let mut revisions = Vec::new();
    for (label, mode, refine) in [
        ("reference", NeutralMode::Reference, false),
        ("estimate", NeutralMode::Estimate, false),
        ("estimate, neutral_refine", NeutralMode::Estimate, true),
    ] {
        let config = RigConfig {
            neutral: Some(mode),
            ..Default::default()
        };
        let rig = ict_rig_with(
            ict,
            "landmarks",
            clip.attachments(true),
            pick(&clip.reference),
            [61, 291],
            DeformOptions::default(),
            config,
        )?;
        if let Some(e) = rig.reference().expression() {
            let mut top: Vec<(usize, f64)> = e.coefficients.iter().copied().enumerate().collect();
            top.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()));
            estimate_line = format!(
                "\nThe reference's estimated expression: size {:.3} mesh units RMS over the 407 handles, residual {:.3} (the person's own shape, kept); largest coefficients {}.",
                e.size,
                e.residual,
                top.iter()
                    .take(4)
                    .map(|(j, c)| format!("c{j} = {c:+.2}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        let mut stream = Stream::default();
        let mut stats = ClipStats::default();
        let mut meshes = Vec::new();
        let mut current = rig.reference().clone();
        for (n, lm) in clip.lms.iter().enumerate() {
            let Some(lm) = lm else { continue };
            let points = pick(lm);
            let m = Measurement::Points3d(
                points
                    .iter()
                    .map(|p| p.as_ref().map(|p| [p[0], p[1], p[2]]))
                    .collect(),
            );
            let t = Instant::now();
            if refine && let Some(better) = rig.refine(&current, &points) {
                current = better;
                revisions.push(n);
            }
            let out = rig
                .check(FrameInput::new(m))
                .and_then(|c| rig.run(&c, On::stream(&mut stream).against(&current)));
            if let Ok(out) = out {
                stats.add(&out, ms(t));
                if sheet_frames.contains(&n) {
                    meshes.push(out.frame.positions.clone());
                }
            }
        }
        s.push_str(&stats.row(label, HeadPoseMode::Remove));
        sheet_rows.push(meshes);
    }
    s.push_str(&estimate_line);
    let _ = write!(
        s,
        " With neutral_refine the neutral changed {} times (at frames {}).",
        revisions.len(),
        revisions
            .iter()
            .map(usize::to_string)
            .collect::<Vec<_>>()
            .join(", ")
    );
    if have_images && sheet_rows.iter().all(|r| r.len() == sheet_frames.len()) {
        let path = Path::new("target")
            .join("bench")
            .join("megamind-neutral.jpg");
        neutral_sheet(ict, clip, &sheet_frames, &sheet_rows, &path)?;
        let _ = write!(
            s,
            "\nContact sheet (frames {}; source, then the mesh with the reference as the neutral, with it estimated, and refined): {}.",
            sheet_frames
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", "),
            path.display()
        );
    }
    s.push('\n');
    Ok(s)
}

/// Source frames above the meshes of each row.
fn neutral_sheet(
    ict: &Ict,
    clip: &Clip,
    frames: &[usize],
    rows: &[Vec<Vec<[f64; 3]>>],
    path: &Path,
) -> Result<(), String> {
    let (w, h) = (200u32, 220u32);
    let c = super::ict::face_centre(ict);
    let camera = visage::output::render::OrthoCamera {
        px_per_unit: 9.0,
        centre: [c.x, c.y],
        width: w,
        height: h,
    };
    let mut sheet = image::RgbImage::new(w * frames.len() as u32, h * (1 + rows.len() as u32));
    for (i, &n) in frames.iter().enumerate() {
        let src = image::open(&clip.images[n])
            .map_err(|e| format!("{}: {e}", clip.images[n].display()))?
            .to_rgb8();
        let face = face_crop(&src, clip.lms[n].as_deref().unwrap_or(&[]), w, h);
        image::imageops::replace(&mut sheet, &face, i64::from(w) * i as i64, 0);
        for (r, meshes) in rows.iter().enumerate() {
            let img = visage::output::render::render(
                &ict.neutral,
                &meshes[i],
                &|_| [0.75, 0.75, 0.78],
                &camera,
            );
            image::imageops::replace(
                &mut sheet,
                &img,
                i64::from(w) * i as i64,
                i64::from(h) * (r as i64 + 1),
            );
        }
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
    }
    sheet.save(path).map_err(|e| e.to_string())
}

/// The face in `img`: the landmarks' bounding box (pixels) with a margin, at the cell's aspect,
/// scaled to `w` × `h`.
fn face_crop(img: &image::RgbImage, lms: &[[f64; 3]], w: u32, h: u32) -> image::RgbImage {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in lms {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let (iw, ih) = (f64::from(img.width()), f64::from(img.height()));
    if !(lo[0] < hi[0] && lo[1] < hi[1]) {
        return image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle);
    }
    let cy = 0.5 * (lo[1] + hi[1]);
    let cx = 0.5 * (lo[0] + hi[0]);
    let ch = (1.3 * (hi[1] - lo[1])).min(ih);
    let cw = (ch * f64::from(w) / f64::from(h)).min(iw);
    let x0 = (cx - cw / 2.0).clamp(0.0, iw - cw);
    let y0 = (cy - ch / 2.0).clamp(0.0, ih - ch);
    let crop =
        image::imageops::crop_imm(img, x0 as u32, y0 as u32, cw as u32, ch as u32).to_image();
    image::imageops::resize(&crop, w, h, image::imageops::FilterType::Triangle)
}
