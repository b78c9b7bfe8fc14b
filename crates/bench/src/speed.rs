//! The speed table: the built-in ICT face as a client's default session
//! makes it, its solves per frame (cold, warm), ms per frame in the engine
//! and over HTTP (binary and JSON output, one client), and the paper's
//! method in NumPy + CHOLMOD (`tools/reference/paper_reference.py`) on the
//! same clip in the same run, with the largest difference of its answers
//! from visage's.

use super::http::{connect, create_sample_session, request, serve_loopback};
use super::{max_distance, ms, percentile, sequence, time_frames, time_frames_interleaved};
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;
use visage::engine::deform::factor::Solve3Scratch;
use visage::engine::deform::{
    DeformOptions, DeformationSession, FactorPrecision, WarmStart, Workspace,
};
use visage::samples::{self, SampleFace};

/// Frames of the clip in the side-by-side comparison (2 s at 25 frames/s).
const FRAMES: usize = 50;

/// The speed table. The reference runs when `VISAGE_REFERENCE_PYTHON`
/// names a Python with numpy, scipy and scikit-sparse (the script is
/// `tools/reference/paper_reference.py`, or `VISAGE_REFERENCE_SCRIPT`).
pub fn speed_table() -> String {
    let mut out = String::new();
    let face = match SampleFace::ict() {
        Ok(f) => f,
        Err(e) => return format!("error: built-in face: {e}\n"),
    };
    let options = DeformOptions::default();
    let anchors = face.auto_anchors(options.weld_tolerance);
    let t = Instant::now();
    let session = match DeformationSession::new(&face.mesh, &face.features, &anchors, options) {
        Ok(s) => s,
        Err(e) => return format!("error: built-in face session: {e}\n"),
    };
    let build_ms = ms(t);
    let seq = sequence(&session, 100);
    let cold = time_frames(&session, &seq, false);
    let warm = time_frames(&session, &seq, true);
    let memory = memory_sweep(&face, &anchors, &seq);
    let levers = lever_sweep(&face, &anchors, &seq);
    let batch = batch_solves(&face, &anchors);
    let stream = warm_answers(&session, &seq);
    let spread = warm_spread(&stream);
    let lagged = lagged_starts(&session, &seq, &stream);
    let exact = exactness(&face, &anchors, &session, &seq[..FRAMES]);
    let http = http_frames(&face);
    let _ = writeln!(
        out,
        "\nSpeed: the built-in ICT face ({} vertices) as a session makes it (auto anchors, f32 factor), the sample clip at 25 frames/s\n\n| measure | value |\n|---|---:|\n| build ms | {build_ms:.0} |\n| contraction rate ρ (the session's: with the slow region when kept) | {:.3} |\n| solves per frame, cold (100 frames, each from rest) | {:.2} |\n| solves per frame, warm (100 frames, one stream) | {:.2} |\n| engine ms per frame, cold median | {:.2} |\n| engine ms per frame, warm median | {:.2} |",
        face.mesh.positions.len(),
        session.summary().contraction_rate,
        cold.2,
        warm.2,
        cold.0,
        warm.0,
    );
    let _ = writeln!(
        out,
        "| slow region: vertices; plain rate → rate with its Newton block | {}; {:.3} → {:.3} |",
        session.summary().slow_region_vertices,
        session.summary().plain_contraction_rate,
        session.summary().contraction_rate,
    );
    let _ = writeln!(
        out,
        "| start response: handle coordinates measured at build, ms of the build | {}; {:.0} |",
        session.summary().response_columns,
        session.summary().timings.response_ms,
    );
    lever_rows(&mut out, levers);
    memory_rows(&mut out, memory);
    batch_rows(&mut out, batch);
    let _ = writeln!(
        out,
        "| warm frames taking 1 / 2 / 3 / 4 or more solves (of {}) | {} / {} / {} / {} |",
        seq.len(),
        spread[0],
        spread[1],
        spread[2],
        spread[3]
    );
    for (lag, with_history, state_only) in lagged {
        let _ = writeln!(
            out,
            "| a frame started from the answer {lag} frame(s) back: solves per frame with the stream's history / from the state alone | {with_history:.2} / {state_only:.2} |"
        );
    }
    match exact {
        Ok((c, w)) => {
            let _ = writeln!(
                out,
                "| largest distance to the fixed point (a 1e-9 solve), {FRAMES} frames, cold / warm (tolerances) | {c:.2} / {w:.2} |"
            );
        }
        Err(e) => {
            let _ = writeln!(out, "| distance to the fixed point | error: {e} |");
        }
    }
    let visage_http = http_rows(&mut out, &http);
    reference_rows(&mut out, &session, &seq[..FRAMES], visage_http);
    out
}

/// The rows of the solver's levers, each interleaved with the default.
fn lever_rows(
    out: &mut String,
    levers: Result<Vec<(&'static str, f64, FrameTimes, FrameTimes)>, String>,
) {
    match levers {
        Ok(rows) => {
            for (label, build, cold, warm) in rows {
                let _ = writeln!(
                    out,
                    "| {label}, interleaved: build ms, cold ms median / solves, warm ms median / solves | {build:.0}, {:.2} / {:.2}, {:.2} / {:.2} |",
                    cold.0, cold.2, warm.0, warm.2
                );
            }
        }
        Err(e) => {
            let _ = writeln!(out, "| levers | error: {e} |");
        }
    }
}

/// The rows of Anderson's memory sweep.
fn memory_rows(out: &mut String, memory: Result<Vec<(usize, FrameTimes)>, String>) {
    match memory {
        Ok(rows) => {
            for (m, (median, _, solves)) in rows {
                let _ = writeln!(
                    out,
                    "| Anderson memory {m}, interleaved: warm ms per frame median, solves per frame | {median:.2}, {solves:.2} |"
                );
            }
        }
        Err(e) => {
            let _ = writeln!(out, "| Anderson memory | error: {e} |");
        }
    }
}

/// The rows of bare solves: our n×3 kernel and faer's batched solve.
fn batch_rows(out: &mut String, batch: Result<BatchSolves, String>) {
    match batch {
        Ok(b) => {
            let _ = writeln!(
                out,
                "| bare solve, f64 factor: visage's n×3 kernel ms | {:.2} |",
                b.own_ms
            );
            for (frames, per_frame) in b.faer {
                let _ = writeln!(
                    out,
                    "| bare solve, f64 factor, faer n×{}: ms per frame ({frames} frames against one read of the factor) | {per_frame:.2} |",
                    3 * frames
                );
            }
        }
        Err(e) => {
            let _ = writeln!(out, "| batched solves | error: {e} |");
        }
    }
}

/// The HTTP rows; the binary run's median ms per frame.
fn http_rows(out: &mut String, http: &Result<HttpFrames, String>) -> Option<f64> {
    match http {
        Ok(h) => {
            for (label, r) in [("binary", &h.binary), ("JSON", &h.json)] {
                let _ = writeln!(
                    out,
                    "| HTTP {label}, one client, {FRAMES} frames: ms per frame median | {:.2} |\n| HTTP {label}: frames/s | {:.0} |\n| HTTP {label}: response bytes | {} |",
                    r.median_ms, r.frames_per_s, r.bytes
                );
            }
            let _ = writeln!(
                out,
                "| HTTP binary: server solve ms median / solves per frame (headers) | {:.2} / {:.2} |",
                h.binary.solve_ms, h.binary.solves
            );
            let _ = writeln!(
                out,
                "| JSON encoding and transfer: ms per frame over binary | {:.2} |",
                h.json.median_ms - h.binary.median_ms
            );
            for (size, r) in &h.batched {
                let _ = writeln!(
                    out,
                    "| HTTP binary, batches of {size} frames: ms per frame median / frames/s / solves per frame | {:.2} / {:.0} / {:.2} |",
                    r.median_ms, r.frames_per_s, r.solves
                );
            }
            Some(h.binary.median_ms)
        }
        Err(e) => {
            let _ = writeln!(out, "| HTTP | error: {e} |");
            None
        }
    }
}

/// The rows of the NumPy + CHOLMOD reference, when it runs.
fn reference_rows(
    out: &mut String,
    session: &DeformationSession,
    seq: &[Vec<[f64; 3]>],
    visage_http: Option<f64>,
) {
    match reference(session, seq) {
        Ok(Some(r)) => {
            let _ = writeln!(
                out,
                "| reference (NumPy + CHOLMOD, spec §2.5, warm): build ms | {:.0} |\n| reference: ms per frame median | {:.1} |\n| reference: solves per frame | {:.2} |\n| reference / visage HTTP binary, per frame | {} |\n| largest vertex difference, reference − visage engine (mesh units; tolerances) | {:.2e}; {:.2} |",
                r.build_ms,
                r.median_ms,
                r.solves,
                visage_http.map_or("–".into(), |v| format!("{:.1}×", r.median_ms / v)),
                r.max_difference,
                r.max_difference / session.tolerance(),
            );
        }
        Ok(None) => {
            out.push_str(
                "| reference | not run: set VISAGE_REFERENCE_PYTHON (docs/performance.md) |\n",
            );
        }
        Err(e) => {
            let _ = writeln!(out, "| reference | error: {e} |");
        }
    }
}

/// Median and p95 ms per frame and mean solves per frame.
type FrameTimes = (f64, f64, f64);

/// Anderson memories to compare in the speed table.
const MEMORIES: [usize; 4] = [5, 10, 15, 20];

/// One session of the face per set of options.
fn sessions_with(
    face: &SampleFace,
    anchors: &[usize],
    options: impl IntoIterator<Item = DeformOptions>,
) -> Result<Vec<DeformationSession>, String> {
    options
        .into_iter()
        .map(|o| {
            DeformationSession::new(&face.mesh, &face.features, anchors, o)
                .map_err(|e| e.to_string())
        })
        .collect()
}

/// Warm frames of the clip for each Anderson memory in [`MEMORIES`], the
/// sessions' frames interleaved so all see the same machine load.
fn memory_sweep(
    face: &SampleFace,
    anchors: &[usize],
    seq: &[Vec<[f64; 3]>],
) -> Result<Vec<(usize, FrameTimes)>, String> {
    let sessions = sessions_with(
        face,
        anchors,
        MEMORIES.iter().map(|&m| DeformOptions {
            anderson_memory: m,
            ..DeformOptions::default()
        }),
    )?;
    let refs: Vec<&DeformationSession> = sessions.iter().collect();
    let rows = time_frames_interleaved(&refs, seq, true);
    Ok(MEMORIES.iter().copied().zip(rows).collect())
}

/// The build's two levers, each off and on with the other at its default
/// (the slow region's Newton block, the start response), their frames
/// interleaved: (label, build ms, cold, warm).
fn lever_sweep(
    face: &SampleFace,
    anchors: &[usize],
    seq: &[Vec<[f64; 3]>],
) -> Result<Vec<(&'static str, f64, FrameTimes, FrameTimes)>, String> {
    let d = DeformOptions::default;
    let variants = [
        (
            "slow region off",
            DeformOptions {
                slow_region: false,
                ..d()
            },
        ),
        (
            "slow region on",
            DeformOptions {
                slow_region: true,
                ..d()
            },
        ),
        (
            "start response off",
            DeformOptions {
                start_response: false,
                ..d()
            },
        ),
        (
            "start response on",
            DeformOptions {
                start_response: true,
                ..d()
            },
        ),
    ];
    let mut build = Vec::new();
    let mut sessions = Vec::new();
    for (_, o) in &variants {
        let t = Instant::now();
        sessions.extend(sessions_with(face, anchors, [o.clone()])?);
        build.push(ms(t));
    }
    let refs: Vec<&DeformationSession> = sessions.iter().collect();
    let cold = time_frames_interleaved(&refs, seq, false);
    let warm = time_frames_interleaved(&refs, seq, true);
    Ok(variants
        .iter()
        .zip(build)
        .zip(cold.into_iter().zip(warm))
        .map(|(((label, _), b), (c, w))| (*label, b, c, w))
        .collect())
}

/// Bare solves of an f64 factor of the same system: visage's n×3 kernel,
/// and faer's generic solve with `3 × frames` columns, per frame.
struct BatchSolves {
    own_ms: f64,
    faer: Vec<(usize, f64)>,
}

/// Frames per batch measured in [`batch_solves`].
const BATCHES: [usize; 4] = [1, 2, 4, 8];

/// What one read of the factor for several frames is worth: each width
/// timed 15 times, all widths alternated so they see the same load.
fn batch_solves(face: &SampleFace, anchors: &[usize]) -> Result<BatchSolves, String> {
    let options = DeformOptions {
        factor_precision: FactorPrecision::Double,
        ..DeformOptions::default()
    };
    let session = DeformationSession::new(&face.mesh, &face.features, anchors, options)
        .map_err(|e| e.to_string())?;
    let f = session.factor();
    let n = f.dim();
    let mut scratch: Vec<Solve3Scratch> =
        BATCHES.iter().map(|_| Solve3Scratch::default()).collect();
    let mut own_scratch = Solve3Scratch::default();
    let mut rhs3: Vec<[f64; 3]> = (0..n)
        .map(|i| [1.0, (i % 7) as f64, -(i as f64).sqrt()])
        .collect();
    let mut times = vec![Vec::new(); BATCHES.len()];
    let mut own = Vec::new();
    for _ in 0..15 {
        let t = Instant::now();
        f.solve3(&mut rhs3, &mut own_scratch);
        own.push(ms(t));
        for ((k, s), ts) in BATCHES.iter().zip(&mut scratch).zip(&mut times) {
            let mut cm: Vec<f64> = (0..3 * k * n).map(|i| ((i % 97) as f64).sin()).collect();
            let t = Instant::now();
            if !f.solve_columns(&mut cm, 3 * k, s) {
                return Err("the f64 factor did not take the columns".into());
            }
            ts.push(ms(t) / *k as f64);
        }
    }
    Ok(BatchSolves {
        own_ms: percentile(&mut own, 0.5),
        faer: BATCHES
            .iter()
            .zip(&mut times)
            .map(|(&k, t)| (k, percentile(t, 0.5)))
            .collect(),
    })
}

/// The largest distance of cold and of warm answers from the fixed point,
/// in tolerances, against a session of the same system solved to 1e-9.
fn exactness(
    face: &SampleFace,
    anchors: &[usize],
    session: &DeformationSession,
    seq: &[Vec<[f64; 3]>],
) -> Result<(f64, f64), String> {
    let tight = DeformationSession::new(
        &face.mesh,
        &face.features,
        anchors,
        DeformOptions {
            tolerance: 1e-9,
            max_iterations: 1000,
            ..session.options().clone()
        },
    )
    .map_err(|e| e.to_string())?;
    let (mut cold, mut warm) = (0.0f64, 0.0f64);
    let (mut ws, mut wt) = (Workspace::default(), Workspace::default());
    let mut prev = None;
    for d in seq {
        let exact = tight.solve(d, None, &mut wt).map_err(|e| e.to_string())?;
        let c = session
            .solve(d, None, &mut Workspace::default())
            .map_err(|e| e.to_string())?;
        let w = session
            .solve(d, prev.as_ref(), &mut ws)
            .map_err(|e| e.to_string())?;
        cold = cold.max(max_distance(&c.positions, &exact.positions));
        warm = warm.max(max_distance(&w.positions, &exact.positions));
        prev = Some(w.warm);
    }
    Ok((cold / session.tolerance(), warm / session.tolerance()))
}

/// One HTTP run's figures.
struct HttpRun {
    median_ms: f64,
    frames_per_s: f64,
    solve_ms: f64,
    solves: f64,
    bytes: usize,
}

/// Binary and JSON runs of the same clip, each on its own session, and
/// the binary run again as batches (`{"frames": [...]}` requests).
struct HttpFrames {
    binary: HttpRun,
    json: HttpRun,
    /// Frames per batch, and the run (`median_ms` per frame: a batch's
    /// latency ÷ its frames).
    batched: Vec<(usize, HttpRun)>,
}

/// Frames per request of the batched HTTP runs.
const HTTP_BATCHES: [usize; 2] = [5, 25];

/// Posts the clip's tracked points to the real router on loopback, one
/// keep-alive client, once with binary and once with JSON output.
fn http_frames(face: &SampleFace) -> Result<HttpFrames, String> {
    let rt = tokio::runtime::Runtime::new().map_err(|e| e.to_string())?;
    rt.block_on(async move {
        let addr = serve_loopback().await?;
        let mut runs = Vec::new();
        for accept in ["application/octet-stream", "application/json"] {
            let mut s = connect(addr).await?;
            let v = create_sample_session(&mut s, face).await?;
            let id = v["id"].as_str().unwrap_or("").to_string();
            let path = format!("/v1/sessions/{id}/frames");
            let (mut lat, mut solve, mut iters, mut bytes) = (Vec::new(), Vec::new(), 0.0, 0);
            let t = Instant::now();
            for k in 0..FRAMES {
                let pts = face.clip_points(k as f64 / 25.0 % samples::CLIP_SECONDS);
                let body = serde_json::json!({ "points": pts }).to_string();
                let t1 = Instant::now();
                let (status, b, it, sm) = request(&mut s, "POST", &path, accept, &body).await?;
                if status != 200 {
                    return Err(format!("frame: {status} {}", String::from_utf8_lossy(&b)));
                }
                lat.push(ms(t1));
                solve.push(sm);
                iters += it;
                bytes = b.len();
            }
            let secs = t.elapsed().as_secs_f64();
            runs.push(HttpRun {
                median_ms: percentile(&mut lat, 0.5),
                frames_per_s: FRAMES as f64 / secs,
                solve_ms: percentile(&mut solve, 0.5),
                solves: iters / FRAMES as f64,
                bytes,
            });
        }
        let json = runs.pop().ok_or("no JSON run")?;
        let binary = runs.pop().ok_or("no binary run")?;
        let mut batched = Vec::new();
        for size in HTTP_BATCHES {
            batched.push((size, http_batched(addr, face, size).await?));
        }
        Ok(HttpFrames {
            binary,
            json,
            batched,
        })
    })
}

/// The clip's frames as batches of `size` frames, binary output, on a
/// session of their own: one stream key, one request per batch.
async fn http_batched(
    addr: std::net::SocketAddr,
    face: &SampleFace,
    size: usize,
) -> Result<HttpRun, String> {
    let accept = "application/octet-stream";
    let mut s = connect(addr).await?;
    let v = create_sample_session(&mut s, face).await?;
    let id = v["id"].as_str().unwrap_or("").to_string();
    let path = format!("/v1/sessions/{id}/frames");
    let (mut lat, mut iters, mut bytes) = (Vec::new(), 0.0, 0);
    let t = Instant::now();
    let mut k = 0;
    while k < FRAMES {
        let frames: Vec<serde_json::Value> = (k..(k + size).min(FRAMES))
            .map(|j| {
                let pts = face.clip_points(j as f64 / 25.0 % samples::CLIP_SECONDS);
                serde_json::json!({ "points": pts })
            })
            .collect();
        let n = frames.len();
        let body = serde_json::json!({ "frames": frames, "stream": "bench" }).to_string();
        let t1 = Instant::now();
        let (status, b, it, _) = request(&mut s, "POST", &path, accept, &body).await?;
        if status != 200 {
            return Err(format!("batch: {status} {}", String::from_utf8_lossy(&b)));
        }
        lat.push(ms(t1) / n as f64);
        iters += it;
        bytes = b.len();
        k += n;
    }
    let secs = t.elapsed().as_secs_f64();
    Ok(HttpRun {
        median_ms: percentile(&mut lat, 0.5),
        frames_per_s: FRAMES as f64 / secs,
        solve_ms: 0.0,
        solves: iters / FRAMES as f64,
        bytes,
    })
}

/// The reference's figures.
struct Reference {
    build_ms: f64,
    median_ms: f64,
    solves: f64,
    max_difference: f64,
}

/// Runs the NumPy + CHOLMOD reference on `frames` (engine displacements)
/// and compares its answers with visage's warm stream on the same frames.
/// `Ok(None)` when no reference Python is configured.
fn reference(
    session: &DeformationSession,
    frames: &[Vec<[f64; 3]>],
) -> Result<Option<Reference>, String> {
    let Ok(python) = std::env::var("VISAGE_REFERENCE_PYTHON") else {
        return Ok(None);
    };
    let script = std::env::var("VISAGE_REFERENCE_SCRIPT")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from("tools/reference/paper_reference.py"));
    let system = session.system_export();
    let features: Vec<usize> = system
        .features
        .iter()
        .map(|f| f.ok_or("a feature inside a triangle: the reference takes vertices"))
        .collect::<Result<_, _>>()?;
    let o = session.options();
    let job = serde_json::json!({
        "vertices": system.positions,
        "triangles": system.triangles,
        "features": features,
        "anchors": system.anchors,
        "handle_weight": o.handle_weight,
        "anchor_weight": system.anchor_weight,
        "regularizer": session.summary().regularizer,
        "tolerance": o.tolerance,
        "max_iterations": o.max_iterations,
        "frames": frames,
    });
    let dir = std::env::temp_dir();
    let job_path = dir.join(format!("visage-reference-{}.json", std::process::id()));
    let out_path = dir.join(format!("visage-reference-{}.f32", std::process::id()));
    std::fs::write(&job_path, job.to_string()).map_err(|e| e.to_string())?;
    let run = std::process::Command::new(&python)
        .arg(&script)
        .arg(&job_path)
        .arg(&out_path)
        .output()
        .map_err(|e| format!("{python}: {e}"));
    let _ = std::fs::remove_file(&job_path);
    let run = run?;
    if !run.status.success() {
        return Err(format!(
            "{}: {}",
            script.display(),
            String::from_utf8_lossy(&run.stderr)
                .lines()
                .last()
                .unwrap_or("failed")
        ));
    }
    let bytes = std::fs::read(&out_path).map_err(|e| e.to_string());
    let _ = std::fs::remove_file(&out_path);
    let bytes = bytes?;
    let report: serde_json::Value =
        serde_json::from_slice(&run.stdout).map_err(|e| format!("reference output: {e}"))?;
    let mut times: Vec<f64> = report["ms"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
        .unwrap_or_default();
    let solves: Vec<f64> = report["solves"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
        .unwrap_or_default();
    let n = system.positions.len();
    if bytes.len() != frames.len() * n * 12 {
        return Err(format!("reference wrote {} bytes", bytes.len()));
    }
    // visage's answers on the same frames, one warm stream
    let mut ws = Workspace::default();
    let mut warm = None;
    let mut max_difference = 0.0f64;
    for (k, d) in frames.iter().enumerate() {
        let frame = session
            .solve(d, warm.as_ref(), &mut ws)
            .map_err(|e| e.to_string())?;
        for (i, p) in frame.warm.solve_positions().iter().enumerate() {
            let o = (k * n + i) * 12;
            let mut d2 = 0.0;
            for a in 0..3 {
                let b = &bytes[o + 4 * a..o + 4 * a + 4];
                let r = f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64;
                d2 += (r - p[a]) * (r - p[a]);
            }
            max_difference = max_difference.max(d2.sqrt());
        }
        warm = Some(frame.warm);
    }
    Ok(Some(Reference {
        build_ms: report["build_ms"].as_f64().unwrap_or(f64::NAN),
        median_ms: percentile(&mut times, 0.5),
        solves: solves.iter().sum::<f64>() / solves.len().max(1) as f64,
        max_difference,
    }))
}

/// The clip's frames as one warm stream: each answer's warm state and its
/// solves, up to the first frame that fails.
fn warm_answers(session: &DeformationSession, seq: &[Vec<[f64; 3]>]) -> Vec<(WarmStart, usize)> {
    let mut out: Vec<(WarmStart, usize)> = Vec::with_capacity(seq.len());
    let mut ws = Workspace::default();
    for d in seq {
        let Ok(f) = session.solve(d, out.last().map(|(w, _)| w), &mut ws) else {
            break;
        };
        out.push((f.warm, f.stats.iterations));
    }
    out
}

/// How many frames of a warm stream took 1, 2, 3 and 4 or more solves.
fn warm_spread(stream: &[(WarmStart, usize)]) -> [usize; 4] {
    let mut out = [0; 4];
    for &(_, iterations) in stream {
        out[iterations.clamp(1, 4) - 1] += 1;
    }
    out
}

/// Lags measured in [`lagged_starts`].
const LAGS: [usize; 3] = [1, 2, 4];

/// What a lockstep batch would cost in solves. In lockstep every frame of
/// a batch starts before the one before it is answered, so frame `j`
/// starts from an answer `j` frames back. Per lag `d`: mean solves per
/// frame starting from the answer `d` frames back, (1) with the stream's
/// history (its secant pairs and Anderson's, which a batch could carry
/// over: the clip taken every `d`-th frame, one stream) and (2) with a
/// fresh workspace (the state alone), from `stream`'s answers.
fn lagged_starts(
    session: &DeformationSession,
    seq: &[Vec<[f64; 3]>],
    stream: &[(WarmStart, usize)],
) -> Vec<(usize, f64, f64)> {
    if stream.len() != seq.len() {
        return Vec::new();
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    LAGS.iter()
        .map(|&lag| {
            let mut ws = Workspace::default();
            let mut prev = None;
            let mut with_history = Vec::new();
            for (j, d) in seq.iter().step_by(lag).enumerate() {
                if let Ok(f) = session.solve(d, prev.as_ref(), &mut ws) {
                    // the first frames build the history up
                    if j > 2 {
                        with_history.push(f.stats.iterations as f64);
                    }
                    prev = Some(f.warm);
                }
            }
            let state_only: Vec<f64> = (LAGS[LAGS.len() - 1]..seq.len())
                .filter_map(|k| {
                    session
                        .solve(&seq[k], Some(&stream[k - lag].0), &mut Workspace::default())
                        .ok()
                        .map(|f| f.stats.iterations as f64)
                })
                .collect();
            (lag, mean(&with_history), mean(&state_only))
        })
        .collect()
}
