//! The end-to-end table: the face the person makes, measured against truth
//! through the client's default path.
//!
//! Faces are rendered with the sample's painted skin (brows, eyes, lips,
//! nostrils on ICT-FaceKit's neutral face), 640×480: neutral, then real ICT
//! expressions rising to their full weight, held, and falling back. Each
//! clip is sent as PNG frames to a detection track (`{"method":
//! "landmarks"}`) on a session a client makes from the plain OBJ and its 16
//! features, over HTTP, with every default. The answers are compared with
//! the true meshes. Nothing here was tuned on; [`HELD_OUT`] expressions are
//! reported apart because the expression model never saw them.
//!
//! Measures, over ICT's face area (vertices 0–6705):
//! * *error ÷ do-nothing*: mean vertex error over the expression frames
//!   (weight ≥ 0.5) divided by the truth's own mean displacement there;
//!   whole face, and where the truth moves (over 10 % of its largest move);
//! * *gain*: the least-squares share of the true motion that the answer
//!   carries where the truth moves, `Σ⟨a − r, t − r⟩ / Σ|t − r|²` (1: all
//!   of it arrives; 0: none; negative: the wrong way);
//! * *hold*: the mean distance from the neutral on the neutral frames after
//!   the expression, and their *jitter* (mean per-frame change), mesh units.

use super::expression::HELD_OUT;
use super::http::{Conn, connect, serve_loopback};
use super::ict::{FACE_AREA, Ict};
use super::{ICT_FEATURES, percentile};
use nalgebra::{Rotation3, Vector3};
use serde_json::{Value, json};
use std::fmt::Write as _;
use visage::samples::{self, SampleFace};

/// Frames per clip (25 frames/s): 5 neutral, 7 rising, 6 held, 7 falling,
/// 5 neutral.
const CLIP: usize = 30;

/// The single expressions of the table (ICT names).
const SINGLES: [&str; 16] = [
    "jawOpen",
    "mouthSmile_L",
    "mouthSmile_R",
    "browInnerUp_L",
    "browInnerUp_R",
    "eyeBlink_L",
    "eyeBlink_R",
    "mouthFunnel",
    "mouthPucker",
    "browDown_L",
    "mouthFrown_L",
    "eyeWide_L",
    "noseSneer_L",
    "mouthStretch_L",
    "cheekPuff_L",
    "browOuterUp_R",
];

/// The expression weight of frame `k`.
fn weight(k: usize) -> f64 {
    let ramp = |x: f64| 0.5 - 0.5 * (std::f64::consts::PI * x.clamp(0.0, 1.0)).cos();
    match k {
        0..5 => 0.0,
        5..12 => ramp((k - 4) as f64 / 7.0),
        12..18 => 1.0,
        18..25 => ramp((25 - k) as f64 / 7.0),
        _ => 0.0,
    }
}

/// One clip: per frame, the rendered face's positions and the truth (the
/// avatar's expression, in its own head frame).
struct Clip {
    label: String,
    held_out: bool,
    shown: Vec<Vec<[f64; 3]>>,
    truth: Vec<Vec<[f64; 3]>>,
    weights: Vec<f64>,
}

/// `rest` plus the weighted displacements of `parts` (expression index, weight).
fn blend(ict: &Ict, parts: &[(usize, f64)], w: f64) -> Vec<[f64; 3]> {
    let rest = &ict.neutral.positions;
    let mut p = rest.clone();
    for &(e, k) in parts {
        let ex = &ict.expressions[e].1.positions;
        for ((q, a), r) in p.iter_mut().zip(ex).zip(rest) {
            for c in 0..3 {
                q[c] += w * k * (a[c] - r[c]);
            }
        }
    }
    p
}

/// The face area's centroid, the pivot of head turns.
fn centre(p: &[[f64; 3]]) -> Vector3<f64> {
    p.iter()
        .take(FACE_AREA)
        .fold(Vector3::zeros(), |a, q| a + Vector3::from(*q))
        / FACE_AREA as f64
}

/// The clips of the table: singles, a blend, a head turn during a smile,
/// a clip that starts mid-expression, and another person's face.
fn clips(ict: &Ict) -> Vec<Clip> {
    let index = |n: &str| ict.expressions.iter().position(|(m, _)| m == n);
    let mut out = Vec::new();
    let make = |label: String, parts: Vec<(usize, f64)>, held: bool| {
        let weights: Vec<f64> = (0..CLIP).map(weight).collect();
        let truth: Vec<Vec<[f64; 3]>> = weights.iter().map(|&w| blend(ict, &parts, w)).collect();
        Clip {
            label,
            held_out: held,
            shown: truth.clone(),
            truth,
            weights,
        }
    };
    for name in SINGLES {
        if let Some(e) = index(name) {
            out.push(make(
                name.to_string(),
                vec![(e, 1.0)],
                HELD_OUT.contains(&name),
            ));
        }
    }
    let (Some(jaw), Some(sl), Some(sr)) = (
        index("jawOpen"),
        index("mouthSmile_L"),
        index("mouthSmile_R"),
    ) else {
        return out;
    };
    out.push(make(
        "blend: jawOpen 0.6 + smile 0.5".into(),
        vec![(jaw, 0.6), (sl, 0.5), (sr, 0.5)],
        false,
    ));
    // a head turn of ±15° yaw while smiling: the truth stays in the head frame
    let mut turn = make(
        "smile, head turning ±15°".into(),
        vec![(sl, 1.0), (sr, 1.0)],
        false,
    );
    let c = centre(&ict.neutral.positions);
    for (k, p) in turn.shown.iter_mut().enumerate() {
        let yaw = 15f64.to_radians() * (2.0 * std::f64::consts::PI * k as f64 / CLIP as f64).sin();
        let r = Rotation3::from_euler_angles(0.0, yaw, 0.0);
        for q in p.iter_mut() {
            *q = (c + r * (Vector3::from(*q) - c)).into();
        }
    }
    out.push(turn);
    // the first frame mid-expression: 0.6 jaw + 0.5 smile, falling to neutral, then a smile
    let mut mid = make(
        "starts mid-expression (0.6 jaw + 0.5 smile)".into(),
        vec![],
        false,
    );
    for k in 0..CLIP {
        let start = if k < 8 { 1.0 - k as f64 / 8.0 } else { 0.0 };
        let smile = weight(k);
        let p = blend(
            ict,
            &[
                (jaw, 0.6 * start),
                (sl, 0.5 * start + smile),
                (sr, 0.5 * start + smile),
            ],
            1.0,
        );
        mid.truth[k] = p.clone();
        mid.shown[k] = p;
        mid.weights[k] = start.max(smile);
    }
    out.push(mid);
    // another person: a longer, narrower face with a fuller mouth making the same smile
    let mut other = make(
        "another person's face, smiling".into(),
        vec![(sl, 1.0), (sr, 1.0)],
        false,
    );
    for p in other.shown.iter_mut() {
        for q in p.iter_mut() {
            let dy = q[1] - c.y;
            q[0] = c.x + 0.93 * (q[0] - c.x);
            q[1] = c.y + 1.06 * dy;
        }
    }
    out.push(other);
    out
}

/// Per-clip figures.
#[derive(Default)]
struct Figures {
    ratio_face: f64,
    ratio_moving: f64,
    gain: f64,
    hold: f64,
    jitter: f64,
    faceless: usize,
}

/// Measures `answers` against the clip's truth.
fn measure(ict: &Ict, clip: &Clip, answers: &[Option<Vec<[f64; 3]>>]) -> Figures {
    let rest = &ict.neutral.positions;
    let d = |a: [f64; 3], b: [f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    let peak = (0..CLIP)
        .max_by(|&a, &b| clip.weights[a].total_cmp(&clip.weights[b]))
        .unwrap_or(0);
    let largest = (0..FACE_AREA)
        .map(|v| d(clip.truth[peak][v], rest[v]))
        .fold(0.0, f64::max);
    let moving: Vec<usize> = (0..FACE_AREA)
        .filter(|&v| d(clip.truth[peak][v], rest[v]) > 0.1 * largest)
        .collect();
    let mut f = Figures::default();
    let (mut err_face, mut size_face, mut err_mov, mut size_mov) = (0.0, 0.0, 0.0, 0.0);
    let (mut dot, mut norm2) = (0.0, 0.0);
    for ((answer, t), &w) in answers.iter().zip(&clip.truth).zip(&clip.weights) {
        let Some(a) = answer else {
            f.faceless += 1;
            continue;
        };
        if w < 0.5 {
            continue;
        }
        for v in 0..FACE_AREA {
            err_face += d(a[v], t[v]);
            size_face += d(t[v], rest[v]);
        }
        for &v in &moving {
            err_mov += d(a[v], t[v]);
            size_mov += d(t[v], rest[v]);
            for c in 0..3 {
                dot += (a[v][c] - rest[v][c]) * (t[v][c] - rest[v][c]);
                norm2 += (t[v][c] - rest[v][c]).powi(2);
            }
        }
    }
    f.ratio_face = err_face / size_face.max(1e-300);
    f.ratio_moving = err_mov / size_mov.max(1e-300);
    f.gain = dot / norm2.max(1e-300);
    // the neutral frames after the expression
    let holds: Vec<&Vec<[f64; 3]>> = (25..CLIP).filter_map(|k| answers[k].as_ref()).collect();
    let mean_dist = |a: &[[f64; 3]], b: &[[f64; 3]]| {
        (0..FACE_AREA).map(|v| d(a[v], b[v])).sum::<f64>() / FACE_AREA as f64
    };
    f.hold = holds
        .iter()
        .map(|a| mean_dist(a, &clip.truth[CLIP - 1]))
        .sum::<f64>()
        / holds.len().max(1) as f64;
    f.jitter = holds.windows(2).map(|w| mean_dist(w[0], w[1])).sum::<f64>()
        / holds.len().saturating_sub(1).max(1) as f64;
    f
}

/// Which session the clips run on.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Path {
    /// The client's default: the plain OBJ and its 16 features.
    Features,
    /// The `mediapipe` scheme (468 points found on the mesh from the 16
    /// features), with the rendered neutral as the reference image.
    MediaPipe,
    /// The default with `head_pose: ignore`: what the pose fit costs (or
    /// gives) when the head does not move.
    NoPose,
}

/// Creates the session of `path` (the neutral render `reference`, PNG,
/// goes with the `mediapipe` scheme).
async fn session(conn: &Conn, path: Path, reference: &[u8]) -> Result<String, String> {
    let boundary = "visage-bench-e2e";
    let config = match path {
        Path::Features => {
            json!({"features": ICT_FEATURES, "mouth_corners": samples::MOUTH_CORNERS})
        }
        Path::MediaPipe => {
            json!({"features": ICT_FEATURES, "mouth_corners": samples::MOUTH_CORNERS, "landmarks": {"scheme": "mediapipe"}})
        }
        Path::NoPose => {
            json!({"features": ICT_FEATURES, "mouth_corners": samples::MOUTH_CORNERS, "head_pose": "ignore"})
        }
    };
    let mut body = Vec::new();
    body.extend(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"mesh\"; filename=\"face.obj\"\r\nContent-Type: model/obj\r\n\r\n").bytes());
    body.extend_from_slice(samples::ICT_FACE_OBJ.as_bytes());
    if path == Path::MediaPipe {
        body.extend(format!("\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"reference_image\"; filename=\"neutral.png\"\r\nContent-Type: image/png\r\n\r\n").bytes());
        body.extend_from_slice(reference);
    }
    body.extend(format!("\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"config\"\r\nContent-Type: application/json\r\n\r\n{config}\r\n--{boundary}--\r\n").bytes());
    let ct = format!("multipart/form-data; boundary={boundary}");
    let (status, out, _, _) = conn
        .send("POST", "/v1/sessions", &ct, "application/json", body)
        .await?;
    let v: Value = serde_json::from_slice(&out).map_err(|e| e.to_string())?;
    if status != 201 {
        return Err(format!("create: {status} {v}"));
    }
    Ok(v["id"].as_str().unwrap_or_default().to_string())
}

/// Runs `frames` (PNG) through a new detection track: each frame's mesh,
/// `None` where no face was found.
async fn run_track(
    conn: &Conn,
    id: &str,
    frames: &[Vec<u8>],
) -> Result<(Vec<Option<Vec<[f64; 3]>>>, Vec<Value>), String> {
    let body = json!({"method": "landmarks"}).to_string().into_bytes();
    let path = format!("/v1/sessions/{id}/tracks");
    let (status, out, _, _) = conn
        .send("POST", &path, "application/json", "application/json", body)
        .await?;
    let v: Value = serde_json::from_slice(&out).map_err(|e| e.to_string())?;
    if status != 201 {
        return Err(format!("track: {status} {v}"));
    }
    let track = v["id"].as_str().unwrap_or_default();
    let path = format!("/v1/sessions/{id}/tracks/{track}/frames");
    let (mut answers, mut points) = (Vec::new(), Vec::new());
    for png in frames {
        let (status, out, _, _) = conn
            .send("POST", &path, "image/png", "application/json", png.clone())
            .await?;
        let v: Value = serde_json::from_slice(&out).map_err(|e| e.to_string())?;
        if status != 200 {
            return Err(format!("frame: {status} {v}"));
        }
        let detected = !v["face"].is_null();
        points.push(v["points"].clone());
        let p: Vec<f64> = v["positions"]
            .as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .unwrap_or_default();
        answers.push(
            (detected && !p.is_empty()).then(|| p.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()),
        );
    }
    Ok((answers, points))
}

/// With `VISAGE_BENCH_DEBUG`: the mouth's four features at the clip's peak,
/// as detected and as the truth projects them (pixels from the first
/// frame), to tell the detector's reading from the engine's.
fn debug_mouth(face: &SampleFace, clip: &Clip, points: &[Value], peak: usize) {
    if std::env::var("VISAGE_BENCH_DEBUG").is_err() {
        return;
    }
    let at = |k: usize, f: usize| -> Option<[f64; 2]> {
        let p = points.get(k)?.get(f)?.as_array()?;
        Some([p.first()?.as_f64()?, p.get(1)?.as_f64()?])
    };
    let mut line = format!("{}:", clip.label);
    for (name, f) in [
        ("R corner", 12),
        ("L corner", 13),
        ("upper", 14),
        ("lower", 15),
    ] {
        let v = face.features[f];
        let (t0, t1) = (
            face.camera.project(clip.shown[0][v]),
            face.camera.project(clip.shown[peak][v]),
        );
        let detected = at(0, f)
            .zip(at(peak, f))
            .map_or([f64::NAN; 2], |(a, b)| [b[0] - a[0], b[1] - a[1]]);
        line.push_str(&format!(
            " {name} detected ({:+.1}, {:+.1}) true ({:+.1}, {:+.1});",
            detected[0],
            detected[1],
            t1[0] - t0[0],
            t1[1] - t0[1]
        ));
    }
    eprintln!("{line}");
}

/// The table, and a contact sheet (input, truth, answer at each clip's
/// peak) written to `target/bench/e2e-sheet.png`.
///
/// # Errors
/// When the service cannot start or a request fails.
pub(super) fn e2e_table(ict: &Ict) -> Result<String, String> {
    let face = SampleFace::ict().map_err(|e| e.to_string())?;
    if face.mesh.positions.len() != ict.neutral.positions.len() {
        return Err("the sample face and the shared ICT neutral differ".into());
    }
    let clips = clips(ict);
    let rt = tokio::runtime::Runtime::new().map_err(|e| e.to_string())?;
    let mut out = String::new();
    let mut sheet = Vec::new();
    let neutral = samples::png(&face.render(&ict.neutral.positions));
    for path in [Path::Features, Path::MediaPipe, Path::NoPose] {
        let rows = rt.block_on(run_path(ict, &face, &clips, path, &neutral, &mut sheet))?;
        out.push_str(&format_table(&rows, path));
    }
    write_sheet(&sheet);
    Ok(out)
}

/// The clips through one session kind: a row per clip; the default
/// path's peaks go on the contact sheet.
async fn run_path(
    ict: &Ict,
    face: &SampleFace,
    clips: &[Clip],
    path: Path,
    neutral: &[u8],
    sheet: &mut Vec<[image::RgbImage; 3]>,
) -> Result<Vec<(String, bool, Figures)>, String> {
    let mut rows = Vec::new();
    {
        let conn = connect(serve_loopback().await?).await?;
        let id = session(&conn, path, neutral).await?;
        for clip in clips {
            let frames: Vec<Vec<u8>> = clip
                .shown
                .iter()
                .map(|p| samples::png(&face.render(p)))
                .collect();
            let (answers, points) = run_track(&conn, &id, &frames).await?;
            let f = measure(ict, clip, &answers);
            let peak = (0..CLIP)
                .max_by(|&a, &b| clip.weights[a].total_cmp(&clip.weights[b]))
                .unwrap_or(0);
            if path == Path::Features {
                debug_mouth(face, clip, &points, peak);
                sheet.push([
                    face.render(&clip.shown[peak]),
                    face.render(&clip.truth[peak]),
                    answers[peak]
                        .as_ref()
                        .map_or_else(|| image::RgbImage::new(640, 480), |a| face.render(a)),
                ]);
            }
            rows.push((clip.label.clone(), clip.held_out, f));
        }
    }
    Ok(rows)
}

/// The table's text: a row per clip, then the means of the single
/// expressions, development and held-out apart.
fn format_table(rows: &[(String, bool, Figures)], path: Path) -> String {
    let session = match path {
        Path::Features => "a session of the plain OBJ and its 16 features, every default",
        Path::MediaPipe => {
            "a `mediapipe`-scheme session (468 points found from the 16 features) with the rendered neutral as its reference image"
        }
        Path::NoPose => {
            "the default session with `head_pose: ignore` (a diagnostic: the head turns in one clip)"
        }
    };
    let mut s = format!(
        "\nEnd to end: rendered ICT faces (painted skin, 640×480, 30 frames: neutral → expression → neutral) as PNG frames through a detection track on {session}, over HTTP\n\n| clip | error ÷ do-nothing, face / where it moves | gain | hold error | hold jitter | frames without a face |\n|---|---:|---:|---:|---:|---:|\n",
    );
    for (label, held, f) in rows {
        let mark = if *held { " (held out)" } else { "" };
        let _ = writeln!(
            s,
            "| {label}{mark} | {:.2} / {:.2} | {:.2} | {:.3} | {:.4} | {} |",
            f.ratio_face, f.ratio_moving, f.gain, f.hold, f.jitter, f.faceless
        );
    }
    for held in [false, true] {
        let singles: Vec<&Figures> = rows
            .iter()
            .filter(|(l, h, _)| *h == held && SINGLES.contains(&l.as_str()))
            .map(|(_, _, f)| f)
            .collect();
        if singles.is_empty() {
            continue;
        }
        let n = singles.len() as f64;
        let mean = |g: fn(&Figures) -> f64| singles.iter().map(|f| g(f)).sum::<f64>() / n;
        let mut moving: Vec<f64> = singles.iter().map(|f| f.ratio_moving).collect();
        let worst = moving.iter().copied().fold(0.0, f64::max);
        let _ = writeln!(
            s,
            "| **mean, {} single expressions ({})** | {:.2} / {:.2} (median {:.2}, worst {:.2}) | {:.2} (lowest {:.2}) | {:.3} | {:.4} | |",
            singles.len(),
            if held { "held out" } else { "development" },
            mean(|f| f.ratio_face),
            mean(|f| f.ratio_moving),
            percentile(&mut moving, 0.5),
            worst,
            mean(|f| f.gain),
            singles.iter().map(|f| f.gain).fold(f64::INFINITY, f64::min),
            mean(|f| f.hold),
            mean(|f| f.jitter),
        );
    }
    s
}

/// Writes the contact sheet: a row per clip of input, truth and answer, at
/// half size.
fn write_sheet(rows: &[[image::RgbImage; 3]]) {
    let (w, h) = (320u32, 240u32);
    let mut sheet = image::RgbImage::new(3 * w, h * rows.len().max(1) as u32);
    for (r, imgs) in rows.iter().enumerate() {
        for (c, img) in imgs.iter().enumerate() {
            let small = image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle);
            image::imageops::overlay(
                &mut sheet,
                &small,
                i64::from(c as u32 * w),
                i64::from(r as u32 * h),
            );
        }
    }
    let dir = std::path::Path::new("target/bench");
    let _ = std::fs::create_dir_all(dir);
    let _ = sheet.save(dir.join("e2e-sheet.png"));
}
