//! Realism tables: landmark schemes and anchors against the ICT
//! expressions, head poses with synthetic truth, the real Megamind clip,
//! smoothing's jitter and lag, and the pipeline's cost beyond the solves.
//!
//! All inputs come from `../shared/data` when it is there (the tables say
//! so when it is not). Fidelity is the mean vertex error over ICT's narrow
//! face area (vertices 0–6705) divided by the do-nothing error (the
//! expression's own displacement), averaged over the expressions: 1 is no
//! better than not moving, 0 is exact.

use super::{ICT_FEATURES, load_file, ms, percentile};
use nalgebra::{Rotation3, Vector3};
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;
use visage::engine::deform::{Attachment, DeformOptions, DeformationSession, Workspace};
use visage::engine::geom::{norm, sub};
use visage::engine::landmarks::{self, MEDIAPIPE_FEATURES, MEDIAPIPE_POINTS};
use visage::engine::mesh::Mesh;
use visage::engine::pipeline::{
    Anchors, FrameInput, HandleSpec, Measurement, Rig, RigConfig, Stream,
};
use visage::engine::pose::{Camera, rotation_angle};
use visage::track::VideoTracking;

/// Narrow face area of ICT-FaceKit.
const FACE_AREA: usize = 6706;

struct Ict {
    neutral: Mesh,
    expressions: Vec<(String, Mesh)>,
    ibug68: Vec<usize>,
}

fn load_ict(data: &Path) -> Result<Ict, String> {
    let dir = data.join("ict-facekit");
    let (neutral, _) = load_file(&dir.join("face_neutral_tri.obj"))?;
    let mut entries: Vec<_> = std::fs::read_dir(dir.join("expressions"))
        .map_err(|e| e.to_string())?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "obj"))
        .collect();
    entries.sort();
    let mut expressions = Vec::new();
    for p in entries {
        let (m, _) = load_file(&p)?;
        if m.positions.len() == neutral.positions.len() {
            let name = p
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            expressions.push((name, m));
        }
    }
    let json: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join("vertex_indices.json")).map_err(|e| e.to_string())?,
    )
    .map_err(|e| e.to_string())?;
    let ibug68: Vec<usize> = json["idx_to_landmark_verts"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_u64())
                .map(|v| v as usize)
                .collect()
        })
        .unwrap_or_default();
    Ok(Ict {
        neutral,
        expressions,
        ibug68,
    })
}

/// A scheme's attachments on the ICT face.
fn attachments(ict: &Ict, scheme: &str) -> Result<(Vec<Option<Attachment>>, String), String> {
    Ok(match scheme {
        "16 features" => (
            ICT_FEATURES
                .iter()
                .map(|&v| Some(Attachment::Vertex(v)))
                .collect(),
            String::new(),
        ),
        "iBUG 68" => (
            ict.ibug68
                .iter()
                .map(|&v| Some(Attachment::Vertex(v)))
                .collect(),
            String::new(),
        ),
        _ => {
            let c = landmarks::correspond_mediapipe(&ict.neutral, &ICT_FEATURES)
                .map_err(|e| e.to_string())?;
            let kept = c.attachments.iter().filter(|a| a.is_some()).count();
            let note = format!(
                "correspondence {:.1} ms, {kept} of 468 attached, fit residual {:.3} (alignment {:.3}) mesh units",
                c.ms, c.residual_rms, c.alignment_rms
            );
            (c.attachments, note)
        }
    })
}

fn point_at(a: &Attachment, p: &[[f64; 3]]) -> [f64; 3] {
    match *a {
        Attachment::Vertex(v) => p[v],
        Attachment::Triangle { vertices, weights } => {
            let mut q = [0.0; 3];
            for k in 0..3 {
                for c in 0..3 {
                    q[c] += weights[k] * p[vertices[k]][c];
                }
            }
            q
        }
    }
}

fn face_error(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    (0..FACE_AREA).map(|i| norm(sub(a[i], b[i]))).sum::<f64>() / FACE_AREA as f64
}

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
/// `VISAGE_BENCH_ONLY` (a comma list of `ict`, `pose`, `cost`, `megamind`,
/// `smoothing`, `drift`) runs only those tables.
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
            if want("pose") {
                out.push_str(&pose_table(&ict));
            }
            if want("cost") {
                out.push_str(&cost_table(&ict));
            }
        }
        Err(e) => {
            let _ = writeln!(out, "\n(ICT tables skipped: {e})");
        }
    }
    match load_ict(data).and_then(|ict| {
        if want("megamind") {
            megamind(data, &ict)
        } else {
            Ok(String::new())
        }
    }) {
        Ok(s) => out.push_str(&s),
        Err(e) => {
            let _ = writeln!(out, "\n(Megamind table skipped: {e})");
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
/// A rig on the ICT face for the Megamind clip: `dense` is the MediaPipe
/// scheme (mouth corners are landmarks 61 and 291), else the 16 features.
fn megamind_rig(
    ict: &Ict,
    field: &'static str,
    attachments: Vec<Option<Attachment>>,
    reference: Vec<Option<Vec<f64>>>,
    dense: bool,
    mode: visage::engine::pipeline::HeadPoseMode,
) -> Result<Rig, String> {
    Rig::new(
        &ict.neutral,
        &HandleSpec {
            field,
            attachments,
            reference: Some(reference),
            mouth_corners: if dense { [61, 291] } else { [12, 13] },
        },
        &Anchors::Auto,
        DeformOptions::default(),
        RigConfig {
            head_pose: mode,
            ..Default::default()
        },
    )
    .map_err(|e| e.to_string())
}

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
        "| handles | expression | camera | rotation error mean / max ° | expression rel RMS mean / max (vs the same expression, no head motion) |"
    );
    let _ = writeln!(s, "|---|---|---|---:|---:|");
    let centre = {
        let (lo, hi) = visage::engine::mesh::bounds(&ict.neutral.positions[..FACE_AREA]);
        Vector3::new(
            0.5 * (lo[0] + hi[0]),
            0.5 * (lo[1] + hi[1]),
            0.5 * (lo[2] + hi[2]),
        )
    };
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
            let Ok(rig) = synthetic_rig(ict, &atts, cam, centre) else {
                continue;
            };
            let mut rot = Vec::new();
            let mut rel = Vec::new();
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
                    rig.frame(&FrameInput::new(m), &mut Stream::default())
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
                for yaw in [-30.0f64, 0.0, 30.0] {
                    for pitch in [-20.0f64, 20.0] {
                        for roll in [-15.0f64, 0.0, 15.0] {
                            if yaw == 0.0 && roll == 0.0 && pitch < 0.0 {
                                continue;
                            }
                            let r = Rotation3::from_euler_angles(
                                pitch.to_radians(),
                                yaw.to_radians(),
                                roll.to_radians(),
                            );
                            let sc = 1.0 + yaw / 300.0;
                            let t = [pitch, roll];
                            let Ok(out) = frame(&r, sc, t) else {
                                continue;
                            };
                            let Some(hp) = out.head_pose else { continue };
                            let q = nalgebra::UnitQuaternion::from_quaternion(
                                nalgebra::Quaternion::new(
                                    hp.rotation[3],
                                    hp.rotation[0],
                                    hp.rotation[1],
                                    hp.rotation[2],
                                ),
                            );
                            rot.push(
                                rotation_angle(&(q.to_rotation_matrix().inverse() * r))
                                    .to_degrees(),
                            );
                            let num: f64 = out
                                .frame
                                .positions
                                .iter()
                                .zip(&still.frame.positions)
                                .take(FACE_AREA)
                                .map(|(a, b)| norm(sub(*a, *b)).powi(2))
                                .sum();
                            rel.push((num / den.max(1e-300)).sqrt());
                        }
                    }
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
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
            let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
            let _ = writeln!(
                s,
                "| {scheme} | {expression} | {cam_label} | {:.2} / {:.2} | {:.3} / {:.3} |",
                mean(&rot),
                max(&rot),
                mean(&rel),
                max(&rel)
            );
        }
    }
    s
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
            let Ok(out) = rig.frame(&FrameInput::new(m), &mut stream) else {
                continue;
            };
            total.push(ms(t));
            solve.push(out.frame.stats.solve_ms);
        }
        let over: Vec<f64> = total.iter().zip(&solve).map(|(a, b)| a - b).collect();
        let _ = writeln!(
            s,
            "| ICT face, {scheme} | {} | {:.3} | {:.3} | {:.3} |",
            atts.len(),
            percentile(&mut total, 0.5),
            percentile(&mut solve, 0.5),
            percentile(&mut over.clone(), 0.5)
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

/// Per-frame figures of a clip run, and their table row.
#[derive(Default)]
struct ClipStats {
    yaw: Vec<f64>,
    pitch: Vec<f64>,
    roll: Vec<f64>,
    largest: Vec<f64>,
    times: Vec<f64>,
    solves: Vec<f64>,
    jitter: Vec<f64>,
    unconverged: usize,
    implausible: usize,
    held: usize,
    prev: Option<Vec<[f64; 3]>>,
}

impl ClipStats {
    fn add(&mut self, out: &visage::engine::pipeline::RigFrame, ms: f64) {
        self.times.push(ms);
        self.solves.push(out.frame.stats.iterations as f64);
        self.unconverged += usize::from(!out.frame.stats.converged);
        if let Some(hp) = out.head_pose {
            let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                hp.rotation[3],
                hp.rotation[0],
                hp.rotation[1],
                hp.rotation[2],
            ));
            let (r, p, y) = q.euler_angles();
            self.pitch.push(r.to_degrees());
            self.yaw.push(p.to_degrees());
            self.roll.push(y.to_degrees());
        }
        self.largest.push(out.quality.max_displacement);
        self.implausible += usize::from(out.quality.implausible);
        self.held += usize::from(out.quality.pose_held);
        if let Some(p) = &self.prev {
            let n = out.displacements.len().max(1) as f64;
            self.jitter.push(
                out.displacements
                    .iter()
                    .zip(p)
                    .map(|(a, b)| norm(sub(*a, *b)))
                    .sum::<f64>()
                    / n,
            );
        }
        self.prev = Some(out.displacements.clone());
    }

    fn row(&self, label: &str, mode: visage::engine::pipeline::HeadPoseMode) -> String {
        let range = |v: &[f64]| {
            if v.is_empty() {
                "–".to_string()
            } else {
                format!(
                    "{:.0} … {:.0}",
                    v.iter().copied().fold(f64::INFINITY, f64::min),
                    v.iter().copied().fold(f64::NEG_INFINITY, f64::max)
                )
            }
        };
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        format!(
            "| {label} | {mode:?} | {} | {} | {} | {:.2} / {:.2} / {:.2} | {:.4} | {} / {} | {:.2} | {:.2} ({}) |\n",
            range(&self.yaw),
            range(&self.pitch),
            range(&self.roll),
            percentile(&mut self.largest.clone(), 0.5),
            percentile(&mut self.largest.clone(), 0.95),
            self.largest.iter().copied().fold(0.0, f64::max),
            mean(&self.jitter),
            self.implausible,
            self.held,
            percentile(&mut self.times.clone(), 0.5),
            mean(&self.solves),
            self.unconverged
        )
    }
}

/// Parses the Megamind clip's landmarks: per frame, 478 points or `None`.
fn megamind_landmarks(dir: &Path) -> Result<Vec<Option<Vec<[f64; 3]>>>, String> {
    let text = std::fs::read_to_string(dir.join("mediapipe_landmarks.jsonl"))
        .map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| e.to_string())?;
        out.push(v["landmarks"].as_array().map(|a| {
            a.iter()
                .map(|p| {
                    let q: Vec<f64> = p
                        .as_array()
                        .map(|x| x.iter().filter_map(|y| y.as_f64()).collect())
                        .unwrap_or_default();
                    [
                        q.first().copied().unwrap_or(0.0),
                        q.get(1).copied().unwrap_or(0.0),
                        q.get(2).copied().unwrap_or(0.0),
                    ]
                })
                .collect()
        }));
    }
    Ok(out)
}

/// The real clip: MediaPipe landmarks (478, 3D or X–Y) and the 16 features
/// (from the landmarks), with head pose removed or ignored.
fn megamind(data: &Path, ict: &Ict) -> Result<String, String> {
    let dir = data.join("video").join("megamind");
    let lms = megamind_landmarks(&dir)?;
    let first = lms.iter().position(Option::is_some).ok_or("no landmarks")?;
    // the clip has scene cuts (frames 98, 154, 200: another character, then
    // the first again from another camera); MediaPipe finds no face at the
    // first two, so the reference's shot ends at the next frame without one
    let shot_end = (first + 1..lms.len())
        .find(|&n| lms[n].is_none())
        .unwrap_or(lms.len());
    let reference = lms[first].clone().ok_or("no landmarks")?;
    let corr =
        landmarks::correspond_mediapipe(&ict.neutral, &ICT_FEATURES).map_err(|e| e.to_string())?;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nMegamind clip ({} frames, 720×528, MediaPipe landmarks; reference = frame {first}) on the ICT face\n",
        lms.len()
    );
    let _ = writeln!(
        s,
        "| input | head pose | yaw range ° | pitch range ° | roll range ° | largest displacement median / p95 / max (mesh units) | jitter (mean per-frame change of the displacements) | frames implausible / pose held | ms per frame median | solves per frame mean (unconverged frames) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---:|---:|---:|---:|");
    let mut track_note = String::new();
    let configs: [(&str, bool, bool, visage::engine::pipeline::HeadPoseMode); 6] = [
        (
            "478 landmarks, 3D",
            true,
            true,
            visage::engine::pipeline::HeadPoseMode::Remove,
        ),
        (
            "478 landmarks, 3D, One-Euro (recommended settings)",
            true,
            true,
            visage::engine::pipeline::HeadPoseMode::Remove,
        ),
        (
            "478 landmarks, X–Y",
            true,
            false,
            visage::engine::pipeline::HeadPoseMode::Remove,
        ),
        (
            "16 features, X–Y",
            false,
            false,
            visage::engine::pipeline::HeadPoseMode::Remove,
        ),
        (
            "16 features, X–Y",
            false,
            false,
            visage::engine::pipeline::HeadPoseMode::Ignore,
        ),
        (
            "478 landmarks, X–Y",
            true,
            false,
            visage::engine::pipeline::HeadPoseMode::Ignore,
        ),
    ];
    for (label, dense, depth, mode) in configs {
        let (atts, ids): (Vec<Option<Attachment>>, Vec<usize>) = if dense {
            (corr.attachments.clone(), (0..MEDIAPIPE_POINTS).collect())
        } else {
            (
                ICT_FEATURES
                    .iter()
                    .map(|&v| Some(Attachment::Vertex(v)))
                    .collect(),
                MEDIAPIPE_FEATURES.to_vec(),
            )
        };
        let pick = |lm: &[[f64; 3]]| -> Vec<Option<Vec<f64>>> {
            ids.iter()
                .map(|&i| {
                    let p = lm[i];
                    Some(if depth { p.to_vec() } else { vec![p[0], p[1]] })
                })
                .collect()
        };
        let rig = megamind_rig(
            ict,
            "landmarks",
            atts.clone(),
            pick(&reference),
            dense,
            mode,
        )?;
        let mut stream = Stream::default();
        let mut stats = ClipStats::default();
        for lm in lms.iter().flatten() {
            let pts = pick(lm);
            let m = if depth {
                Measurement::Points3d(
                    pts.iter()
                        .map(|p| p.as_ref().map(|p| [p[0], p[1], p[2]]))
                        .collect(),
                )
            } else {
                Measurement::Points2d(
                    pts.iter()
                        .map(|p| p.as_ref().map(|p| [p[0], p[1]]))
                        .collect(),
                )
            };
            let t = Instant::now();
            let mut input = FrameInput::new(m);
            input.warm_start = std::env::var("VISAGE_BENCH_COLD").is_err();
            if label.contains("One-Euro") {
                input.smoothing = Some(Some(visage::engine::smoothing::OneEuro::default()));
            }
            if let Ok(out) = rig.frame(&input, &mut stream) {
                stats.add(&out, ms(t));
            }
        }
        s.push_str(&stats.row(label, mode));
    }
    // the same clip through image tracks of the 16 features
    let frames_dir = dir.join("frames");
    let images: Vec<std::path::PathBuf> = (0..lms.len())
        .map(|i| frames_dir.join(format!("{i:03}.jpg")))
        .collect();
    if images.iter().all(|p| p.exists()) {
        for mode in [
            visage::engine::pipeline::HeadPoseMode::Remove,
            visage::engine::pipeline::HeadPoseMode::Ignore,
        ] {
            for dense in [false, true] {
                if dense && mode != visage::engine::pipeline::HeadPoseMode::Remove {
                    continue;
                }
                // the track's points: the 16 features, or every MediaPipe landmark
                // (their reference positions are the reference frame's landmarks)
                let ids: Vec<usize> = if dense {
                    (0..MEDIAPIPE_POINTS).collect()
                } else {
                    MEDIAPIPE_FEATURES.to_vec()
                };
                // where each of the 16 features is among the track's points
                let at: Vec<usize> = if dense {
                    MEDIAPIPE_FEATURES.to_vec()
                } else {
                    (0..16).collect()
                };
                let reference_px: Vec<Option<Vec<f64>>> = ids
                    .iter()
                    .map(|&i| Some(vec![reference[i][0], reference[i][1]]))
                    .collect();
                let attachments = if dense {
                    corr.attachments.clone()
                } else {
                    ICT_FEATURES
                        .iter()
                        .map(|&v| Some(Attachment::Vertex(v)))
                        .collect()
                };
                let rig = megamind_rig(ict, "features", attachments, reference_px, dense, mode)?;
                let decode = |p: &Path| -> Result<visage::track::GrayImage, String> {
                    visage::track::decode(&std::fs::read(p).map_err(|e| e.to_string())?, 1 << 26)
                        .map_err(|e| e.to_string())
                };
                let all = super::corrections();
                let corrections: &[Option<visage::track::CorrectionParams>] = if dense {
                    &all[2..]
                } else if mode == visage::engine::pipeline::HeadPoseMode::Remove {
                    &all
                } else {
                    &all[3..]
                };
                for correction in corrections {
                    let tracker = visage::track::Tracker::default();
                    let pyr = std::sync::Arc::new(tracker.pyramid(decode(&images[first])?));
                    let mut track = rig.start_track(pyr).map_err(|e| e.to_string())?;
                    let mut stats = ClipStats::default();
                    // per frame: (frame, per-point distance from MediaPipe)
                    let mut dist: Vec<(usize, Vec<f64>)> = Vec::new();
                    let mut runs = [0usize; 16];
                    let mut longest = [0usize; 16];
                    // each feature's relative texture, and whether this
                    // setting predicts it throughout
                    let texture: Vec<f64> = at
                        .iter()
                        .map(|&k| track.texture[k].unwrap_or(0.0))
                        .collect();
                    let flat: Vec<bool> = texture
                        .iter()
                        .map(|&t| correction.is_some_and(|c| t < c.min_texture))
                        .collect();
                    let mut track_ms = Vec::new();
                    for (n, path) in images.iter().enumerate().skip(first + 1) {
                        let img = decode(path)?;
                        let t = Instant::now();
                        let Ok(out) = rig.track_frame(
                            &tracker,
                            correction.as_ref(),
                            &mut track,
                            img,
                            "frame",
                        ) else {
                            continue;
                        };
                        track_ms.push(ms(t) - out.frame.stats.solve_ms);
                        if n < shot_end {
                            // a track follows one shot: the mesh is judged there
                            stats.add(&out, ms(t));
                            for k in 0..16 {
                                runs[k] = if track.status[at[k]].measured() {
                                    0
                                } else {
                                    runs[k] + 1
                                };
                                longest[k] = longest[k].max(runs[k]);
                            }
                        }
                        if let Some(lm) = &lms[n] {
                            let d: Vec<f64> = MEDIAPIPE_FEATURES
                                .iter()
                                .zip(&at)
                                .map(|(&i, &k)| {
                                    let p = track.points[k];
                                    ((lm[i][0] - p[0]).powi(2) + (lm[i][1] - p[1]).powi(2)).sqrt()
                                })
                                .collect();
                            if std::env::var("VISAGE_BENCH_DEBUG").is_ok() && correction.is_some() {
                                let m = track.status.iter().filter(|s| s.measured()).count();
                                let c = track
                                    .status
                                    .iter()
                                    .filter(|s| **s == visage::track::TrackStatus::Corrected)
                                    .count();
                                eprintln!(
                                    "frame {n}: {:.1} px, {m} measured, {c} corrected",
                                    d.iter().sum::<f64>() / 16.0
                                );
                            }
                            dist.push((n, d));
                        }
                    }
                    let label = format!(
                        "{}, image track ({})",
                        if dense {
                            "478 landmarks (errors of the 16 features)"
                        } else {
                            "16 features"
                        },
                        super::correction_name(correction.as_ref())
                    );
                    s.push_str(&stats.row(&label, mode));
                    if mode == visage::engine::pipeline::HeadPoseMode::Remove {
                        // which frames: 0 = frames 1–10, 1 = the reference's shot, 2 = the clip
                        let mean = |k: Option<usize>, span: u8| {
                            let v: Vec<f64> = dist
                                .iter()
                                .filter(|(n, _)| match span {
                                    0 => *n <= first + 10,
                                    1 => *n < shot_end,
                                    _ => true,
                                })
                                .flat_map(|(_, d)| match k {
                                    Some(k) => vec![d[k]],
                                    None => d.clone(),
                                })
                                .collect();
                            v.iter().sum::<f64>() / v.len().max(1) as f64
                        };
                        let _ = write!(
                            track_note,
                            "\n\nImage track vs MediaPipe, {label}: mean distance, px, over frames {}–{}, over the reference's shot (frames {}–{}, up to the first scene cut) and over the whole clip (three more shots, two of another character); the shot's ratio to frames 1–10 (1.0 = no drift); longest run of frames a point was not measured within the shot (a point whose reference window is flat, relative texture under the setting's minimum, is predicted in every frame by design: \"flat\"; the all row counts the others); track ms median (no solve) {:.2}\n\n| point | texture | frames 1–10 | shot | ratio | clip | longest unmeasured run in shot |\n|---|---:|---:|---:|---:|---:|---:|\n| all | | {:.2} | {:.2} | {:.2} | {:.2} | {} |",
                            first + 1,
                            first + 10,
                            first + 1,
                            shot_end - 1,
                            percentile(&mut track_ms, 0.5),
                            mean(None, 0),
                            mean(None, 1),
                            mean(None, 1) / mean(None, 0).max(1e-9),
                            mean(None, 2),
                            (0..16)
                                .filter(|&k| !flat[k])
                                .map(|k| longest[k])
                                .max()
                                .unwrap_or(0)
                        );
                        for (k, name) in visage::samples::FEATURE_NAMES.iter().enumerate() {
                            let _ = write!(
                                track_note,
                                "\n| {name} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {} |",
                                texture[k],
                                mean(Some(k), 0),
                                mean(Some(k), 1),
                                mean(Some(k), 1) / mean(Some(k), 0).max(1e-9),
                                mean(Some(k), 2),
                                if flat[k] {
                                    "flat".to_string()
                                } else {
                                    longest[k].to_string()
                                }
                            );
                        }
                    }
                }
            }
        }
    }
    s.push_str(&track_note);
    let _ = writeln!(
        s,
        "\nThe landmark rows cover the whole clip (MediaPipe detects every frame); the image-track rows cover the reference's shot (frames {}–{}), since a track from one reference image cannot follow the clip's other shots. For scale: the largest real ICT expression displacement in the set is about 1.4 mesh units; the face is about 47 units across.",
        first + 1,
        shot_end - 1
    );
    Ok(s)
}
