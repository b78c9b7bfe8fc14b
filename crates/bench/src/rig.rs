//! The rig table: the ICT face uploaded as a GLB whose morph targets are
//! the 12 real ICT expressions, driven through the service on loopback
//! (the client's path with its defaults: GLB upload, auto
//! anchors, head-pose removal, `output: weights`), by each expression's
//! handle motion and by MediaPipe landmarks through the automatic
//! correspondence; then blends of two expressions; then the fit's cost at
//! 52 targets, and what a frame and a clip weigh on the wire.
//!
//! Nothing here was tuned on: the fit's constants (`RIDGE`,
//! `ZERO_FRACTION`) were set before these figures were first run.

use super::http::{Conn, connect, serve_loopback};
use super::ict::Ict;
use super::{ICT_FEATURES, percentile};
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::time::Instant;
use visage::engine::mesh::MorphTarget;
use visage::output::animation::MorphSet;
use visage::output::blendshapes::BlendshapeFit;

/// Orthographic pixels per mesh unit of the synthetic camera, and the
/// image point of the mesh origin.
const PX: f64 = 23.0;
const CENTRE: [f64; 2] = [360.0, 300.0];

/// A mesh point as MediaPipe would report it: pixels, y down, z in pixels
/// negative toward the camera (the face looks down +Z).
fn pixel(p: [f64; 3]) -> [f64; 3] {
    [CENTRE[0] + PX * p[0], CENTRE[1] - PX * p[1], -PX * p[2]]
}

/// One POST to the service under test; the status and body.
async fn call(
    app: &Conn,
    path: &str,
    content_type: &str,
    accept: &str,
    body: Vec<u8>,
) -> Result<(u16, Vec<u8>), String> {
    let (status, body, _, _) = app.send("POST", path, content_type, accept, body).await?;
    Ok((status, body))
}

/// Creates a session from `glb` and `config` (multipart); its summary.
async fn create(app: &Conn, glb: &[u8], config: &Value) -> Result<Value, String> {
    let boundary = "visage-bench-boundary";
    let mut body = Vec::new();
    body.extend(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"mesh\"; filename=\"face.glb\"\r\nContent-Type: model/gltf-binary\r\n\r\n").bytes());
    body.extend_from_slice(glb);
    body.extend(format!("\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"config\"\r\nContent-Type: application/json\r\n\r\n{config}\r\n--{boundary}--\r\n").bytes());
    let (status, out) = call(
        app,
        "/v1/sessions",
        &format!("multipart/form-data; boundary={boundary}"),
        "application/json",
        body,
    )
    .await?;
    let v: Value = serde_json::from_slice(&out).map_err(|e| e.to_string())?;
    if status != 201 {
        return Err(format!("create: {status} {v}"));
    }
    Ok(v)
}

/// A landmark attachment as the summary lists it, evaluated on `p`.
fn attached(a: &Value, p: &[[f64; 3]]) -> Option<[f64; 3]> {
    if let Some(v) = a["vertex"].as_u64() {
        return p.get(v as usize).copied();
    }
    let tri = a["triangle"].as_array()?;
    let w = a["weights"].as_array()?;
    let mut q = [0.0; 3];
    for (v, wt) in tri.iter().zip(w) {
        let v = p.get(v.as_u64()? as usize)?;
        let wt = wt.as_f64()?;
        for k in 0..3 {
            q[k] += wt * v[k];
        }
    }
    Some(q)
}

/// An attachment evaluated on `p`.
fn at(a: &visage::engine::deform::Attachment, p: &[[f64; 3]]) -> [f64; 3] {
    use visage::engine::deform::Attachment;
    match *a {
        Attachment::Vertex(v) => p[v],
        Attachment::Triangle { vertices, weights } => {
            let mut q = [0.0; 3];
            for (v, w) in vertices.iter().zip(weights) {
                for k in 0..3 {
                    q[k] += w * p[*v][k];
                }
            }
            q
        }
    }
}

/// The input kinds the table drives the rig with.
#[derive(Clone, Copy)]
enum Drive {
    /// The 16 features' true 3D motion (`displacements_3d`, no pose fit).
    Handles3d,
    /// The 16 features projected to pixels (`points`, pose removal on).
    Points2d,
    /// MediaPipe's 468 points, 3D pixels, through the automatic
    /// correspondence (pose removal on).
    Landmarks3d,
}

impl Drive {
    fn label(self) -> &'static str {
        match self {
            Drive::Handles3d => "16 features, true 3D motion (displacements_3d)",
            Drive::Points2d => "16 features, 2D pixels (points; pose removal)",
            Drive::Landmarks3d => {
                "468 MediaPipe landmarks, 3D pixels (automatic correspondence; pose removal)"
            }
        }
    }
}

/// What one drive kind needs: its session and how to make a frame.
struct Driven {
    id: String,
    atts: Vec<Value>,
}

fn frame_for(drive: Drive, d: &Driven, neutral: &[[f64; 3]], posed: &[[f64; 3]]) -> Value {
    match drive {
        Drive::Handles3d => {
            let disp: Vec<[f64; 3]> = ICT_FEATURES
                .iter()
                .map(|&v| [0, 1, 2].map(|k| posed[v][k] - neutral[v][k]))
                .collect();
            json!({"displacements_3d": disp})
        }
        Drive::Points2d => {
            let pts: Vec<[f64; 2]> = ICT_FEATURES
                .iter()
                .map(|&v| {
                    let p = pixel(posed[v]);
                    [p[0], p[1]]
                })
                .collect();
            json!({"points": pts})
        }
        Drive::Landmarks3d => {
            let lm: Vec<Option<[f64; 3]>> = d
                .atts
                .iter()
                .map(|a| attached(a, posed).map(pixel))
                .collect();
            json!({"landmarks": lm})
        }
    }
}

/// The rig's positions at `w` over the expressions.
fn blend(ict: &Ict, w: &[(usize, f64)]) -> Vec<[f64; 3]> {
    let n = &ict.neutral.positions;
    (0..n.len())
        .map(|i| {
            let mut p = n[i];
            for &(e, wt) in w {
                let q = ict.expressions[e].1.positions[i];
                for k in 0..3 {
                    p[k] += wt * (q[k] - n[i][k]);
                }
            }
            p
        })
        .collect()
}

/// Sessions for every drive kind on the rigged GLB.
async fn sessions(app: &Conn, glb: &[u8], ict: &Ict) -> Result<[Driven; 2], String> {
    let feats: Vec<[f64; 2]> = ICT_FEATURES
        .iter()
        .map(|&v| {
            let p = pixel(ict.neutral.positions[v]);
            [p[0], p[1]]
        })
        .collect();
    let plain = create(
        app,
        glb,
        &json!({"features": ICT_FEATURES, "mouth_corners": [12, 13], "reference_points": feats}),
    )
    .await?;
    // the landmark session: the reference is the neutral through the same
    // automatic correspondence the service makes (its summary lists it)
    let c = visage::engine::landmarks::correspond_mediapipe(&ict.neutral, &ICT_FEATURES)
        .map_err(|e| e.to_string())?;
    let reference: Vec<Option<[f64; 3]>> = c
        .attachments
        .iter()
        .map(|a| a.map(|a| pixel(at(&a, &ict.neutral.positions))))
        .collect();
    let lm = create(
        app,
        glb,
        &json!({"features": ICT_FEATURES, "mouth_corners": [12, 13],
                "landmarks": {"scheme": "mediapipe", "reference": reference}}),
    )
    .await?;
    let id = |v: &Value| v["id"].as_str().unwrap_or_default().to_string();
    Ok([
        Driven {
            id: id(&plain),
            atts: Vec::new(),
        },
        Driven {
            id: id(&lm),
            atts: lm["landmarks"]["attachments"]
                .as_array()
                .cloned()
                .unwrap_or_default(),
        },
    ])
}

/// The table (through the service on loopback).
///
/// # Errors
/// When a request fails.
pub(super) fn rig_table(ict: &Ict, data: &std::path::Path) -> Result<String, String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    rt.block_on(rig_async(ict, data))
}

/// What goes over the wire: one frame as positions and as weights, and a
/// 10 s rig clip against the asset.
async fn wire_rows(ict: &Ict, app: &Conn, d: &Driven, glb: &[u8]) -> Result<String, String> {
    let posed = blend(ict, &[(0, 0.5), (6, 0.5)]);
    let frame = frame_for(Drive::Points2d, d, &ict.neutral.positions, &posed);
    let path = format!("/v1/sessions/{}/frames", d.id);
    let mut sizes = Vec::new();
    for (accept, out) in [
        ("application/json", "positions"),
        ("application/octet-stream", "positions"),
        ("application/json", "weights"),
        ("application/octet-stream", "weights"),
    ] {
        let mut f = frame.clone();
        f["output"] = json!(out);
        let (_, body) = call(
            app,
            &path,
            "application/json",
            accept,
            f.to_string().into_bytes(),
        )
        .await?;
        sizes.push((accept, out, body.len()));
    }
    let frames: Vec<Value> = (0..250)
        .map(|i| {
            let t = i as f64 / 25.0;
            let w = [
                (0, 0.5 + 0.5 * (2.0 * t).sin()),
                (6, 0.5 + 0.5 * (3.0 * t).cos()),
            ];
            frame_for(Drive::Points2d, d, &ict.neutral.positions, &blend(ict, &w))
        })
        .collect();
    let t = Instant::now();
    let (status, clip) = call(
        app,
        &format!("/v1/sessions/{}/animations", d.id),
        "application/json",
        "model/gltf-binary",
        json!({"frames": frames, "encoding": "rig"})
            .to_string()
            .into_bytes(),
    )
    .await?;
    let clip_s = t.elapsed().as_secs_f64();
    let mut s = String::from(
        "\nOn the wire (ICT face, 11,248 vertices, 12 targets):\n\n| answer | bytes |\n|---|---:|\n",
    );
    for (accept, out, n) in sizes {
        let _ = writeln!(s, "| one frame, {out}, {accept} | {n} |");
    }
    let _ = writeln!(s, "| the uploaded asset (GLB) | {} |", glb.len());
    let _ = writeln!(
        s,
        "| a 10 s clip (250 frames), encoding rig, GLB (status {status}, {clip_s:.1} s) | {} ({:+} beyond the asset) |",
        clip.len(),
        clip.len() as i64 - glb.len() as i64
    );
    Ok(s)
}

/// The fit's own cost at 52 targets on the 11k face: the 12 expressions
/// cut into local parts (each part the expression's motion on one region
/// of the face), as a real ARKit rig's targets are local.
fn cost_rows(ict: &Ict) -> String {
    let mut mesh = ict.neutral.clone();
    let rest = &ict.neutral.positions;
    let (lo, hi) = visage::engine::mesh::bounds(rest);
    let mut targets = Vec::new();
    'outer: for (name, m) in &ict.expressions {
        for part in 0..5 {
            if targets.len() == 52 {
                break 'outer;
            }
            let x0 = lo[0] + (hi[0] - lo[0]) * part as f64 / 5.0;
            let x1 = lo[0] + (hi[0] - lo[0]) * (part + 1) as f64 / 5.0;
            let deltas = m
                .positions
                .iter()
                .zip(rest)
                .map(|(a, b)| {
                    if (x0..x1).contains(&b[0]) {
                        [0, 1, 2].map(|k| (a[k] - b[k]) as f32)
                    } else {
                        [0.0; 3]
                    }
                })
                .collect();
            targets.push(MorphTarget {
                name: format!("{name}.{part}"),
                deltas,
            });
        }
    }
    while targets.len() < 52 {
        let t = targets[targets.len() % 12].clone();
        targets.push(t);
    }
    let nnz: usize = targets
        .iter()
        .map(|t| t.deltas.iter().filter(|d| **d != [0.0; 3]).count())
        .sum();
    let dense: Vec<MorphTarget> = (0..52)
        .map(|j| {
            let (_, m) = &ict.expressions[j % 12];
            MorphTarget {
                name: format!("dense{j}"),
                deltas: m
                    .positions
                    .iter()
                    .zip(rest)
                    .map(|(a, b)| {
                        [0, 1, 2].map(|k| ((a[k] - b[k]) * (1.0 + j as f64 * 0.01)) as f32 + 1e-3)
                    })
                    .collect(),
            }
        })
        .collect();
    let mut s = String::from(
        "\nThe weight fit's cost per frame (11,248 vertices, 52 targets; preparation once per session):\n\n| targets | nonzero displacements | prepare ms | fit ms median | p95 |\n|---|---:|---:|---:|---:|\n",
    );
    for (label, set) in [
        ("52 local (12 expressions × regions)", targets),
        ("52 dense (every vertex moves)", dense),
    ] {
        mesh.morph_targets = set;
        let nz: usize = mesh
            .morph_targets
            .iter()
            .map(|t| t.deltas.iter().filter(|d| **d != [0.0; 3]).count())
            .sum();
        let t = Instant::now();
        let Some(fit) = BlendshapeFit::new(&mesh, &[]) else {
            continue;
        };
        let prep = t.elapsed().as_secs_f64() * 1e3;
        let mut times = Vec::new();
        for (_, e) in ict.expressions.iter().cycle().take(200) {
            let t = Instant::now();
            let w = fit.fit_surface(rest, &e.positions);
            std::hint::black_box(&w);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let _ = writeln!(
            s,
            "| {label} | {nz} | {prep:.1} | {:.3} | {:.3} |",
            percentile(&mut times, 0.5),
            percentile(&mut times, 0.95)
        );
    }
    let _ = nnz;
    s
}

/// A solved frame: positions, the service's weights, the fit's ms.
type SolvedFrame = (Vec<[f64; 3]>, Vec<f64>, f64);

/// `frame` posted to session `id`'s `/frames` as JSON; its JSON answer,
/// an error unless 200.
async fn post_frame_json(app: &Conn, id: &str, frame: &Value) -> Result<Value, String> {
    let (status, out) = call(
        app,
        &format!("/v1/sessions/{id}/frames"),
        "application/json",
        "application/json",
        frame.to_string().into_bytes(),
    )
    .await?;
    let v: Value = serde_json::from_slice(&out).map_err(|e| e.to_string())?;
    if status != 200 {
        return Err(format!("frame: {status} {v}"));
    }
    Ok(v)
}

/// A frame through the router (JSON, positions): the solved positions, the
/// weights the service fitted, and the fit's ms.
async fn solve(app: &Conn, id: &str, frame: &Value) -> Result<SolvedFrame, String> {
    let v = post_frame_json(app, id, frame).await?;
    let nums = |x: &Value| -> Vec<f64> {
        x.as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .unwrap_or_default()
    };
    let flat = nums(&v["positions"]);
    let positions = flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    Ok((
        positions,
        nums(&v["weights"]),
        v["stats"]["weights_ms"].as_f64().unwrap_or(0.0),
    ))
}

/// The 12 expressions as morph targets of the neutral.
fn morph_targets(ict: &Ict) -> Vec<MorphTarget> {
    let rest = &ict.neutral.positions;
    ict.expressions
        .iter()
        .map(|(name, m)| MorphTarget {
            name: name.clone(),
            deltas: m
                .positions
                .iter()
                .zip(rest)
                .map(|(a, b)| [0, 1, 2].map(|k| (a[k] - b[k]) as f32))
                .collect(),
        })
        .collect()
}

/// The ICT face as a GLB with the 12 expressions as named targets.
fn rigged(ict: &Ict) -> Vec<u8> {
    let targets = morph_targets(ict);
    let morph = MorphSet {
        weights: vec![vec![0.0; targets.len()]],
        names: targets.iter().map(|t| t.name.clone()).collect(),
        targets: targets.into_iter().map(|t| t.deltas).collect(),
        max_error: 0.0,
    };
    let rest = &ict.neutral.positions;
    visage::output::gltf::animated_glb(None, &ict.neutral, rest, &morph, 25.0, None)
        .unwrap_or_default()
}

/// Expressions held out of the one choice made on this table (the
/// handles' share, [`visage::output::blendshapes::HANDLE_SHARE`]): every
/// third, by name order.
fn held_out(e: usize) -> bool {
    e % 3 == 2
}

/// One case: the true weights (expression, weight) and the posed mesh.
struct Case {
    truth: Vec<(usize, f64)>,
    posed: Vec<[f64; 3]>,
}

impl Case {
    fn held_out(&self) -> bool {
        self.truth.iter().any(|&(e, _)| held_out(e))
    }
}

/// How well weights `w` match a case: the mean error of the true weights,
/// the largest false weight, whether the true targets are the largest.
fn score(c: &Case, w: &[f64]) -> (f64, f64, bool) {
    let t: Vec<usize> = c.truth.iter().map(|&(e, _)| e).collect();
    let err = c
        .truth
        .iter()
        .map(|&(e, v)| (w.get(e).copied().unwrap_or(0.0) - v).abs())
        .sum::<f64>()
        / c.truth.len().max(1) as f64;
    let false_max = (0..w.len())
        .filter(|j| !t.contains(j))
        .map(|j| w[j])
        .fold(0.0, f64::max);
    let mut order: Vec<usize> = (0..w.len()).collect();
    order.sort_by(|&a, &b| w[b].total_cmp(&w[a]));
    let top = order.iter().take(t.len()).all(|j| t.contains(j));
    (err, false_max, top)
}

/// Singles at weight 1, then blends of two at 0.7 and 0.4 (each
/// expression in two blends).
fn cases(ict: &Ict) -> Vec<Case> {
    let k = ict.expressions.len();
    let singles = (0..k).map(|e| vec![(e, 1.0)]);
    let blends = (0..k).map(|e| vec![(e, 0.7), ((e + 5) % k, 0.4)]);
    singles
        .chain(blends)
        .map(|truth| Case {
            posed: blend(ict, &truth),
            truth,
        })
        .collect()
}

/// A row's figures over `cases` with weights `w`.
fn row(cases: &[&Case], w: &[&Vec<f64>]) -> String {
    let scores: Vec<(f64, f64, bool)> = cases.iter().zip(w).map(|(c, w)| score(c, w)).collect();
    let n = scores.len().max(1) as f64;
    format!(
        "{}/{} | {:.3} | {:.3} | {:.3} | {:.3}",
        scores.iter().filter(|s| s.2).count(),
        scores.len(),
        scores.iter().map(|s| s.0).sum::<f64>() / n,
        scores.iter().map(|s| s.0).fold(0.0, f64::max),
        scores.iter().map(|s| s.1).sum::<f64>() / n,
        scores.iter().map(|s| s.1).fold(0.0, f64::max),
    )
}

/// Every case through one drive: positions and the service's weights,
/// and the fit's ms.
async fn solve_all(
    app: &Conn,
    drive: Drive,
    d: &Driven,
    ict: &Ict,
    all: &[Case],
) -> Result<Vec<SolvedFrame>, String> {
    let mut out = Vec::with_capacity(all.len());
    for c in all {
        let frame = frame_for(drive, d, &ict.neutral.positions, &c.posed);
        out.push(solve(app, &d.id, &frame).await?);
    }
    Ok(out)
}

/// The handles' share swept on the same solved frames: mean true-weight
/// error over the development and the held-out cases.
fn sweep(
    ict: &Ict,
    all: &[Case],
    solved: &[SolvedFrame],
    atts: &[visage::engine::deform::Attachment],
    depth: bool,
) -> Vec<(f64, f64, f64)> {
    let mut mesh = ict.neutral.clone();
    mesh.morph_targets = morph_targets(ict);
    let mut rows = Vec::new();
    for share in [0.0, 1.0, 3.0, 10.0, 30.0, 100.0] {
        let Some(fit) = BlendshapeFit::with_handle_share(&mesh, atts, share) else {
            continue;
        };
        let ws: Vec<Vec<f64>> = solved
            .iter()
            .map(|(p, _, _)| {
                let w = fit.fit(&ict.neutral.positions, p, &[], depth);
                w.weights.iter().map(|&x| f64::from(x)).collect()
            })
            .collect();
        let mean = |held: bool| {
            let v: Vec<f64> = (0..all.len())
                .filter(|&i| all[i].held_out() == held)
                .map(|i| score(&all[i], &ws[i]).0)
                .collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        rows.push((share, mean(false), mean(true)));
    }
    rows
}

async fn rig_async(ict: &Ict, data: &std::path::Path) -> Result<String, String> {
    use visage::engine::deform::Attachment;
    let app = connect(serve_loopback().await?).await?;
    let glb = rigged(ict);
    let [plain, lm] = sessions(&app, &glb, ict).await?;
    let k = ict.expressions.len();
    let all = cases(ict);
    let held: Vec<&str> = (0..k)
        .filter(|&e| held_out(e))
        .map(|e| ict.expressions[e].0.as_str())
        .collect();
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nRig weights: the ICT face as a GLB with its {k} expressions as morph targets, through the router (session defaults; JSON frames carry the weights)\n\nHeld out of the one choice made here (the handles' share): {}, and every blend that uses one.\n",
        held.join(", ")
    );
    let _ = writeln!(
        s,
        "| input | cases | true targets largest | true weight error mean | max | largest false weight mean | max |\n|---|---|---:|---:|---:|---:|---:|"
    );
    let lm_atts: Vec<Attachment> =
        visage::engine::landmarks::correspond_mediapipe(&ict.neutral, &ICT_FEATURES)
            .map_err(|e| e.to_string())?
            .attachments
            .into_iter()
            .flatten()
            .collect();
    let feat_atts: Vec<Attachment> = ICT_FEATURES
        .iter()
        .map(|&v| Attachment::Vertex(v))
        .collect();
    let mut sweeps = Vec::new();
    let mut fit_ms = Vec::new();
    let mut per_expr = Vec::new();
    for drive in [Drive::Handles3d, Drive::Points2d, Drive::Landmarks3d] {
        let (d, atts) = match drive {
            Drive::Landmarks3d => (&lm, &lm_atts),
            _ => (&plain, &feat_atts),
        };
        let solved = solve_all(&app, drive, d, ict, &all).await?;
        fit_ms.extend(solved.iter().map(|x| x.2));
        for (label, blends, held) in [
            ("singles, development", false, false),
            ("singles, held out", false, true),
            ("blends, development", true, false),
            ("blends, held out", true, true),
        ] {
            let idx: Vec<usize> = (0..all.len())
                .filter(|&i| (i >= k) == blends && all[i].held_out() == held)
                .collect();
            let cs: Vec<&Case> = idx.iter().map(|&i| &all[i]).collect();
            let ws: Vec<&Vec<f64>> = idx.iter().map(|&i| &solved[i].1).collect();
            let _ = writeln!(s, "| {} | {label} | {} |", drive.label(), row(&cs, &ws));
        }
        if matches!(drive, Drive::Landmarks3d) {
            per_expr = (0..k).map(|e| solved[e].1.clone()).collect();
        }
        let depth = !matches!(drive, Drive::Points2d);
        sweeps.push((drive, sweep(ict, &all, &solved, atts, depth)));
    }
    let _ = writeln!(
        s,
        "\nThe handles' share (how much the measured handles weigh against the surface), chosen on the development cases: mean true-weight error over singles and blends, the same solved frames refitted\n\n| input | share | development | held out |\n|---|---:|---:|---:|"
    );
    for (drive, rows) in &sweeps {
        for (share, dev, held) in rows {
            let mark = if (*share - visage::output::blendshapes::HANDLE_SHARE).abs() < 1e-9 {
                " (default)"
            } else {
                ""
            };
            let _ = writeln!(
                s,
                "| {} | {share}{mark} | {dev:.3} | {held:.3} |",
                drive.label()
            );
        }
    }
    let _ = writeln!(
        s,
        "\nPer expression, 468 landmarks (true weight, then the largest false one and its target):\n\n| expression | held out | true weight | largest false | on |\n|---|---|---:|---:|---|"
    );
    for (e, w) in per_expr.iter().enumerate() {
        let (fk, fv) = (0..w.len())
            .filter(|&j| j != e)
            .map(|j| (j, w[j]))
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((e, 0.0));
        let _ = writeln!(
            s,
            "| {} | {} | {:.3} | {fv:.3} | {} |",
            ict.expressions[e].0,
            if held_out(e) { "yes" } else { "" },
            w.get(e).copied().unwrap_or(0.0),
            ict.expressions[fk].0
        );
    }
    let _ = writeln!(
        s,
        "\nThe fit inside the service, 12 targets, 11,248 vertices: median {:.3} ms a frame",
        percentile(&mut fit_ms, 0.5)
    );
    s.push_str(&wire_rows(ict, &app, &plain, &glb).await?);
    match clip_rows(ict, &app, &glb, data).await {
        Ok(t) => s.push_str(&t),
        Err(e) => {
            let _ = writeln!(s, "\n(real clip rows skipped: {e})");
        }
    }
    s.push_str(&cost_rows(ict));
    Ok(s)
}

/// The clip's frames through the rig session, in one stream: per frame the
/// weights, the fit's residual and its ms.
async fn clip_run(
    app: &Conn,
    id: &str,
    lms: &[Option<Vec<[f64; 3]>>],
    smoothing: bool,
) -> Result<(Vec<Vec<f64>>, Vec<f64>, Vec<f64>), String> {
    let (mut all, mut residual, mut ms) = (Vec::new(), Vec::new(), Vec::new());
    let stream = format!("megamind-{smoothing}");
    for (n, lm) in lms.iter().enumerate() {
        let Some(lm) = lm else { continue };
        let frame = json!({"landmarks": lm, "output": "weights", "stream": stream,
                           "smoothing": smoothing, "time": n as f64 / 25.0});
        let v = post_frame_json(app, id, &frame).await?;
        let w: Vec<f64> = v["weights"]
            .as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .unwrap_or_default();
        residual.push(v["stats"]["weights_residual_rms"].as_f64().unwrap_or(0.0));
        ms.push(v["stats"]["weights_ms"].as_f64().unwrap_or(0.0));
        all.push(w);
    }
    Ok((all, residual, ms))
}

/// The real Megamind clip's MediaPipe landmarks (its first shot, the first
/// frame as the reference) driving the rig through the router: which
/// targets it uses, how steady the weights are, what they leave out.
async fn clip_rows(
    ict: &Ict,
    app: &Conn,
    glb: &[u8],
    data: &std::path::Path,
) -> Result<String, String> {
    let lms = super::megamind::megamind_landmarks(&data.join("video").join("megamind"))?;
    let first = lms.iter().position(Option::is_some).ok_or("no landmarks")?;
    let end = (first + 1..lms.len())
        .find(|&n| lms[n].is_none())
        .unwrap_or(lms.len());
    let reference = lms[first].clone().ok_or("no landmarks")?;
    let v = create(
        app,
        glb,
        &json!({"features": ICT_FEATURES, "mouth_corners": [12, 13],
                "landmarks": {"scheme": "mediapipe", "reference": reference}}),
    )
    .await?;
    let id = v["id"].as_str().unwrap_or_default().to_string();
    let k = ict.expressions.len();
    let mut runs = Vec::new();
    for smoothing in [false, true] {
        runs.push(clip_run(app, &id, &lms[first..end], smoothing).await?);
    }
    let (all, _, _) = &runs[0];
    let n = all.len().max(1) as f64;
    let mean: Vec<f64> = (0..k)
        .map(|j| {
            all.iter()
                .map(|w| w.get(j).copied().unwrap_or(0.0))
                .sum::<f64>()
                / n
        })
        .collect();
    let peak: Vec<f64> = (0..k)
        .map(|j| {
            all.iter()
                .map(|w| w.get(j).copied().unwrap_or(0.0))
                .fold(0.0, f64::max)
        })
        .collect();
    let mut s = format!(
        "\nThe real Megamind clip ({} frames of its first shot, MediaPipe's landmarks, reference = frame {first}) driving the rig through the router (no truth: what the weights do)\n\n| target | mean weight | largest |\n|---|---:|---:|\n",
        all.len()
    );
    let mut order: Vec<usize> = (0..k).collect();
    order.sort_by(|&a, &b| mean[b].total_cmp(&mean[a]));
    for &j in &order {
        let _ = writeln!(
            s,
            "| {} | {:.3} | {:.3} |",
            ict.expressions[j].0, mean[j], peak[j]
        );
    }
    let _ = writeln!(
        s,
        "\n| landmarks | largest frame-to-frame weight change, median | p95 | residual median (mesh units) | p95 | fit ms median |\n|---|---:|---:|---:|---:|---:|"
    );
    for (label, (all, residual, ms)) in ["as detected", "One-Euro smoothed (`\"smoothing\": true`)"]
        .iter()
        .zip(runs)
    {
        let mut jitter: Vec<f64> = all
            .windows(2)
            .map(|p| {
                p[0].iter()
                    .zip(&p[1])
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max)
            })
            .collect();
        let (mut residual, mut ms) = (residual, ms);
        let _ = writeln!(
            s,
            "| {label} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
            percentile(&mut jitter, 0.5),
            percentile(&mut jitter, 0.95),
            percentile(&mut residual.clone(), 0.5),
            percentile(&mut residual, 0.95),
            percentile(&mut ms, 0.5),
        );
    }
    Ok(s)
}
