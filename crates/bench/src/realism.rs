//! Realism tables: landmark schemes and anchors against the ICT
//! expressions, head poses with synthetic truth, the real Megamind clip,
//! smoothing's jitter and lag, and the pipeline's cost beyond the solves.
//!
//! All inputs come from `../shared/data` when it is there (the tables say
//! so when it is not). Fidelity is the mean vertex error over ICT's narrow
//! face area (vertices 0–6705) divided by the do-nothing error (the
//! expression's own displacement), averaged over the expressions: 1 is no
//! better than not moving, 0 is exact.

use super::ict::{FACE_AREA, Ict, attachments, face_centre, face_error, load_ict, point_at};
use super::{ms, percentile};
use nalgebra::{Rotation3, Vector3};
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;
use visage::engine::deform::{Attachment, DeformOptions, DeformationSession, Workspace};
use visage::engine::geom::{norm, sub};
use visage::engine::pipeline::{
    Anchors, FrameInput, HandleSpec, Measurement, Rig, RigConfig, Stream,
};
use visage::engine::pose::Camera;

/// Landmark schemes × anchors × X–Y/3D input on the ICT expressions.
fn ict_table(ict: &Ict) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nICT fidelity by handles and anchors: error ÷ do-nothing, mean over {} expressions (0 exact, 1 no better than rest)\n",
        ict.expressions.len()
    );
    let _ = writeln!(
        s,
        "| handles | anchors | held vertices | X–Y | 3D | build ms |"
    );
    let _ = writeln!(s, "|---|---|---:|---:|---:|---:|");
    let mut notes = Vec::new();
    for scheme in ["16 features", "iBUG 68", "468 MediaPipe (automatic)"] {
        let Ok((atts, note)) = attachments(ict, scheme) else {
            continue;
        };
        if !note.is_empty() {
            notes.push(format!("{scheme}: {note}"));
        }
        let kept: Vec<Attachment> = atts.iter().flatten().copied().collect();
        for (label, factor, sweep) in [
            ("none", None, false),
            (
                "auto (default)",
                Some(visage::engine::deform::anchors::AUTO_ANCHOR_FACTOR),
                false,
            ),
            ("auto, factor 0.6", Some(0.6), true),
            ("auto, factor 1.2", Some(1.2), true),
            ("auto, factor 1.5", Some(1.5), true),
        ] {
            if scheme != "16 features" && sweep {
                continue;
            }
            let t = Instant::now();
            let anchors = match factor {
                None => Vec::new(),
                Some(f) => {
                    let mut verts = Vec::new();
                    for a in &kept {
                        match *a {
                            Attachment::Vertex(v) => verts.push(v),
                            Attachment::Triangle { vertices, .. } => verts.extend(vertices),
                        }
                    }
                    let pts: Vec<[f64; 3]> = kept
                        .iter()
                        .map(|a| point_at(a, &ict.neutral.positions))
                        .collect();
                    visage::engine::deform::anchors::auto_anchors(
                        &ict.neutral,
                        &verts,
                        &pts,
                        f,
                        1e-6,
                    )
                }
            };
            let Ok(session) = DeformationSession::with_attachments(
                &ict.neutral,
                "landmarks",
                &kept,
                &anchors,
                DeformOptions::default(),
            ) else {
                continue;
            };
            let build = ms(t);
            let mut ws = Workspace::default();
            let mut ratio = [0.0f64; 2];
            for (_, expr) in &ict.expressions {
                let base = face_error(&ict.neutral.positions, &expr.positions);
                let d3: Vec<[f64; 3]> = kept
                    .iter()
                    .map(|a| {
                        sub(
                            point_at(a, &expr.positions),
                            point_at(a, &ict.neutral.positions),
                        )
                    })
                    .collect();
                let dxy: Vec<[f64; 3]> = d3.iter().map(|d| [d[0], d[1], 0.0]).collect();
                for (k, d) in [dxy, d3].iter().enumerate() {
                    if let Ok(f) = session.solve(d, None, &mut ws) {
                        ratio[k] += face_error(&f.positions, &expr.positions) / base;
                    }
                }
            }
            let n = ict.expressions.len().max(1) as f64;
            let _ = writeln!(
                s,
                "| {scheme} | {label} | {} | {:.3} | {:.3} | {build:.0} |",
                anchors.len(),
                ratio[0] / n,
                ratio[1] / n
            );
        }
    }
    for n in notes {
        let _ = writeln!(s, "\n{n}");
    }
    s
}

/// Runs every realism table that its data allows.
///
/// `VISAGE_BENCH_ONLY` (a comma list of `ict`, `expr`, `neutral`, `pose`, `cost`, `rig`,
/// `megamind`, `face`, `smoothing`, `drift`) runs only those tables;
/// `VISAGE_BENCH_QUICK` leaves out the slow cases (the expression table's
/// moving heads, the Megamind table's image and detection tracks).
pub fn run(data: &Path) -> String {
    let only = std::env::var("VISAGE_BENCH_ONLY").ok();
    let want = |t: &str| {
        only.as_deref()
            .is_none_or(|o| o.split(',').any(|x| x.trim() == t))
    };
    let mut out = String::new();
    match load_ict(data) {
        Ok(ict) => {
            if want("ict") {
                out.push_str(&ict_table(&ict));
            }
            if want("expr") {
                out.push_str(&super::expression::expression_table(&ict));
            }
            if want("motion") {
                out.push_str(&super::expression::motion_table(&ict));
            }
            if want("neutral") {
                out.push_str(&super::neutral::neutral_table(&ict));
                match super::megamind_neutral::megamind_neutral(data, &ict) {
                    Ok(t) => out.push_str(&t),
                    Err(e) => {
                        let _ = writeln!(out, "\n(Megamind neutral table failed: {e})");
                    }
                }
            }
            if want("pose") {
                out.push_str(&pose_table(&ict));
            }
            if want("cost") {
                out.push_str(&cost_table(&ict));
            }
            if want("e2e") {
                match super::e2e::e2e_table(&ict) {
                    Ok(t) => out.push_str(&t),
                    Err(e) => {
                        let _ = writeln!(out, "\n(end-to-end table failed: {e})");
                    }
                }
            }
            if want("rig") {
                match super::rig::rig_table(&ict, data) {
                    Ok(t) => out.push_str(&t),
                    Err(e) => {
                        let _ = writeln!(out, "\n(rig table failed: {e})");
                    }
                }
            }
        }
        Err(e) => {
            let _ = writeln!(out, "\n(ICT tables skipped: {e})");
        }
    }
    match load_ict(data).and_then(|ict| {
        if want("megamind") {
            super::megamind::megamind(data, &ict)
        } else {
            Ok(String::new())
        }
    }) {
        Ok(s) => out.push_str(&s),
        Err(e) => {
            let _ = writeln!(out, "\n(Megamind table skipped: {e})");
        }
    }
    if want("face") {
        match super::face::face_table(data) {
            Ok(t) => out.push_str(&t),
            Err(e) => {
                let _ = writeln!(out, "\n(face table skipped: {e})");
            }
        }
    }
    if want("smoothing") {
        out.push_str(&smoothing_table());
    }
    if want("drift") {
        out.push_str(&super::drift_table());
    }
    out
}

#[derive(Clone, Copy)]
enum Cam {
    Ortho,
    Lens,
}

/// 50 mm-like lens: f = 1400 px, head at 60 mesh units (≈ cm).
const LENS_F: f64 = 1400.0;
const LENS_DEPTH: f64 = 60.0;
/// Orthographic pixels per mesh unit (matches the lens at 60 cm).
const ORTHO_SCALE: f64 = LENS_F / LENS_DEPTH;

/// Image points of `points` under rotation `r` about `centre`: orthographic
/// with `scale` times the base pixels per unit and a pixel shift `t`; or
/// through the lens, the head moved rigidly by `t` pixels' worth at its
/// depth and brought closer by the factor `scale`.
fn shoot(
    points: &[[f64; 3]],
    centre: Vector3<f64>,
    r: &Rotation3<f64>,
    scale: f64,
    t: [f64; 2],
    cam: Cam,
) -> Vec<[f64; 2]> {
    points
        .iter()
        .map(|p| {
            let q = r * (Vector3::from(*p) - centre);
            match cam {
                Cam::Ortho => [
                    360.0 + t[0] + scale * ORTHO_SCALE * q.x,
                    264.0 + t[1] - scale * ORTHO_SCALE * q.y,
                ],
                Cam::Lens => {
                    let depth = LENS_DEPTH / scale;
                    let q = q + Vector3::new(t[0] * depth / LENS_F, -t[1] * depth / LENS_F, 0.0);
                    let z = depth - q.z;
                    [360.0 + LENS_F * q.x / z, 264.0 - LENS_F * q.y / z]
                }
            }
        })
        .collect()
}

fn synthetic_rig(
    ict: &Ict,
    atts: &[Option<Attachment>],
    cam: Cam,
    centre: Vector3<f64>,
) -> Result<Rig, String> {
    let rest: Vec<[f64; 3]> = atts
        .iter()
        .map(|a| a.map_or([0.0; 3], |a| point_at(&a, &ict.neutral.positions)))
        .collect();
    let reference = shoot(&rest, centre, &Rotation3::identity(), 1.0, [0.0; 2], cam);
    let mouth = if atts.len() == 16 {
        [12, 13]
    } else {
        [61, 291]
    };
    Rig::new(
        &ict.neutral,
        &HandleSpec {
            field: "landmarks",
            attachments: atts.to_vec(),
            reference: Some(
                reference
                    .iter()
                    .zip(atts)
                    .map(|(p, a)| a.map(|_| p.to_vec()))
                    .collect(),
            ),
            mouth_corners: mouth,
        },
        &Anchors::Auto,
        DeformOptions::default(),
        RigConfig {
            camera: match cam {
                Cam::Ortho => None,
                Cam::Lens => Some(Camera {
                    focal_px: LENS_F,
                    center: Some([360.0, 264.0]),
                }),
            },
            ..Default::default()
        },
    )
    .map_err(|e| e.to_string())
}

/// Head poses with synthetic truth: ICT expressions' handles projected
/// under yaw ±30°, pitch ±20°, roll ±15°, with scale and translation.
fn pose_table(ict: &Ict) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nHead pose with synthetic truth: ICT expressions' handles under 30 poses (yaw ±30°, pitch ±20°, roll ±15°, scale 0.9–1.1, shifts), orthographic and through a 50 mm-like lens (f = 1400 px, 60 cm) with `camera` given\n"
    );
    let _ = writeln!(
        s,
        "| handles | expression | camera | rotation error mean / max ° | expression rel RMS median / mean / max (vs the same expression, no head motion) | median, development / held-out |"
    );
    let _ = writeln!(s, "|---|---|---|---:|---:|---:|");
    let centre = face_centre(ict);
    for (scheme, flat) in [
        ("16 features", true),
        ("16 features", false),
        ("468 MediaPipe (automatic)", true),
        ("468 MediaPipe (automatic)", false),
    ] {
        let Ok((atts, _)) = attachments(ict, scheme) else {
            continue;
        };
        let expression = if flat { "X–Y" } else { "3D" };
        for (cam, cam_label) in [
            (Cam::Ortho, "orthographic"),
            (Cam::Lens, "50 mm lens, camera given"),
        ] {
            let rig = match synthetic_rig(ict, &atts, cam, centre) {
                Ok(r) => r,
                Err(e) => {
                    let _ = writeln!(
                        s,
                        "| {scheme} | {expression} | {cam_label} | (failed: {e}) | |"
                    );
                    continue;
                }
            };
            let mut rot = Vec::new();
            let mut rel = Vec::new();
            // per expression sample: whether it is held out
            let mut held = Vec::new();
            for (name, expr) in &ict.expressions {
                let (r0, l0) = (rot.len(), rel.len());
                let pts: Vec<[f64; 3]> = atts
                    .iter()
                    .map(|a| {
                        a.map_or([0.0; 3], |a| {
                            let mut p = point_at(&a, &expr.positions);
                            if flat {
                                p[2] = point_at(&a, &ict.neutral.positions)[2];
                            }
                            p
                        })
                    })
                    .collect();
                let frame = |r: &Rotation3<f64>, sc: f64, t: [f64; 2]| {
                    let img = shoot(&pts, centre, r, sc, t, cam);
                    let m = Measurement::Points2d(
                        img.iter().zip(&atts).map(|(p, a)| a.map(|_| *p)).collect(),
                    );
                    rig.run(&FrameInput::new(m), &mut Stream::default())
                };
                let Ok(still) = frame(&Rotation3::identity(), 1.0, [0.0; 2]) else {
                    continue;
                };
                let den: f64 = still
                    .frame
                    .positions
                    .iter()
                    .zip(&ict.neutral.positions)
                    .take(FACE_AREA)
                    .map(|(a, b)| norm(sub(*a, *b)).powi(2))
                    .sum();
                for (r, sc, t) in super::expression::poses() {
                    let Ok(out) = frame(&r, sc, t) else {
                        continue;
                    };
                    let Some(hp) = out.head_pose else { continue };
                    rot.push(super::expression::rotation_error(&hp, &r));
                    let num: f64 = out
                        .frame
                        .positions
                        .iter()
                        .zip(&still.frame.positions)
                        .take(FACE_AREA)
                        .map(|(a, b)| norm(sub(*a, *b)).powi(2))
                        .sum();
                    rel.push((num / den.max(1e-300)).sqrt());
                    held.push(super::expression::HELD_OUT.contains(&name.as_str()));
                }
                if std::env::var("VISAGE_BENCH_DEBUG").is_ok() {
                    let k = (rot.len() - r0).max(1) as f64;
                    eprintln!(
                        "{scheme} {expression} {cam_label} {name}: rot {:.2} rel {:.3} den {den:.3}",
                        rot[r0..].iter().sum::<f64>() / k,
                        rel[l0..].iter().sum::<f64>() / k
                    );
                }
            }
            pose_row(&mut s, [scheme, expression, cam_label], &rot, &rel, &held);
        }
    }
    s
}

/// One row of the pose table: rotation errors and relative expression
/// errors, development and held-out apart.
fn pose_row(
    s: &mut String,
    [scheme, expression, cam_label]: [&str; 3],
    rot: &[f64],
    rel: &[f64],
    held: &[bool],
) {
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
    let part = |h: bool| -> Vec<f64> {
        rel.iter()
            .zip(held)
            .filter(|(_, x)| **x == h)
            .map(|(r, _)| *r)
            .collect()
    };
    let _ = writeln!(
        s,
        "| {scheme} | {expression} | {cam_label} | {:.2} / {:.2} | {:.3} / {:.3} / {:.3} | {:.3} / {:.3} |",
        mean(rot),
        max(rot),
        super::percentile(&mut rel.to_vec(), 0.5),
        mean(rel),
        max(rel),
        super::percentile(&mut part(false), 0.5),
        super::percentile(&mut part(true), 0.5),
    );
}

/// The pipeline's cost beyond the solves, 13k sample face and the ICT face
/// with 478 landmarks.
fn cost_table(ict: &Ict) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nPipeline cost beyond the solves (median over 200 frames of a small head turn; input → pose → transfer, solve excluded)\n"
    );
    let _ = writeln!(s, "| rig | points | frame ms | solve ms | pipeline ms |");
    let _ = writeln!(s, "|---|---:|---:|---:|---:|");
    let centre = Vector3::zeros();
    for scheme in ["16 features", "468 MediaPipe (automatic)"] {
        let Ok((atts, _)) = attachments(ict, scheme) else {
            continue;
        };
        let Ok(rig) = synthetic_rig(ict, &atts, Cam::Ortho, centre) else {
            continue;
        };
        let rest: Vec<[f64; 3]> = atts
            .iter()
            .map(|a| a.map_or([0.0; 3], |a| point_at(&a, &ict.neutral.positions)))
            .collect();
        let mut stream = Stream::default();
        let (mut total, mut solve) = (Vec::new(), Vec::new());
        for k in 0..200 {
            let r = Rotation3::from_euler_angles(0.0, 0.2 * (k as f64 * 0.05).sin(), 0.0);
            let img = shoot(&rest, centre, &r, 1.0, [0.0; 2], Cam::Ortho);
            let m =
                Measurement::Points2d(img.iter().zip(&atts).map(|(p, a)| a.map(|_| *p)).collect());
            let t = Instant::now();
            let Ok(out) = rig.run(&FrameInput::new(m), &mut stream) else {
                continue;
            };
            total.push(ms(t));
            solve.push(out.frame.stats.solve_ms);
        }
        let over: Vec<f64> = total.iter().zip(&solve).map(|(a, b)| a - b).collect();
        let _ = writeln!(
            s,
            "| ICT face, {scheme}, 2D points | {} | {:.3} | {:.3} | {:.3} |",
            atts.len(),
            percentile(&mut total, 0.5),
            percentile(&mut solve, 0.5),
            percentile(&mut over.clone(), 0.5)
        );
    }
    if let Ok((rig, frame)) = super::expression::mediapipe_3d(ict) {
        let mut stream = Stream::default();
        let (mut total, mut over) = (Vec::new(), Vec::new());
        for k in 0..200 {
            let m = frame(0.2 * (k as f64 * 0.05).sin());
            let t = Instant::now();
            let Ok(out) = rig.run(&FrameInput::new(m), &mut stream) else {
                continue;
            };
            total.push(ms(t));
            over.push(total[total.len() - 1] - out.frame.stats.solve_ms);
        }
        let _ = writeln!(
            s,
            "| ICT face, 468 MediaPipe (automatic), 3D landmarks | 478 | {:.3} | | {:.3} |",
            percentile(&mut total, 0.5),
            percentile(&mut over, 0.5)
        );
    }
    s
}

/// One-Euro jitter on a still segment and lag after a 10 px step.
fn smoothing_table() -> String {
    use visage::engine::smoothing::{OneEuro, OneEuroState};
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nSmoothing (One-Euro, 30 fps): jitter = RMS frame-to-frame change on a still point with ±1 px uniform noise; lag = frames until 90 % of a 10 px step\n"
    );
    let _ = writeln!(s, "| settings | jitter px | lag frames |");
    let _ = writeln!(s, "|---|---:|---:|");
    let settings: [(&str, Option<OneEuro>); 4] = [
        ("off", None),
        (
            "min_cutoff 1.0, beta 0.01 (recommended)",
            Some(OneEuro::default()),
        ),
        (
            "min_cutoff 0.5, beta 0.005",
            Some(OneEuro {
                min_cutoff: 0.5,
                beta: 0.005,
                ..OneEuro::default()
            }),
        ),
        (
            "min_cutoff 2.0, beta 0.05",
            Some(OneEuro {
                min_cutoff: 2.0,
                beta: 0.05,
                ..OneEuro::default()
            }),
        ),
    ];
    for (label, st) in settings {
        let mut state = OneEuroState::default();
        let mut seed = 99u64;
        let mut noise = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            2.0 * ((seed >> 11) as f64 / (1u64 << 53) as f64) - 1.0
        };
        let mut prev = None;
        let (mut sq, mut k) = (0.0, 0);
        for n in 0..300 {
            let mut v = [Some(100.0 + noise())];
            if let Some(st) = &st {
                state.filter(st, &mut v, None);
            }
            let x = v[0].unwrap_or(0.0);
            if n > 30
                && let Some(p) = prev
            {
                sq += (x - p) * (x - p);
                k += 1;
            }
            prev = Some(x);
        }
        let mut state = OneEuroState::default();
        let mut lag = 0;
        for n in 0..200 {
            let mut v = [Some(if n < 50 { 0.0 } else { 10.0 })];
            if let Some(st) = &st {
                state.filter(st, &mut v, None);
            }
            if n >= 50 && v[0].unwrap_or(0.0) >= 9.0 {
                lag = n - 50;
                break;
            }
        }
        let _ = writeln!(s, "| {label} | {:.3} | {lag} |", (sq / k as f64).sqrt());
    }
    s
}
