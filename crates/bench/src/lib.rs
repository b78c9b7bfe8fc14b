//! `visage-bench`: the benchmark tables (speed, memory, fidelity, tracking,
//! detection, HTTP), its own crate and binary, outside the shipped service.
//!
//!
//! For the procedural face at several sizes and for every mesh file given on
//! the command line it prints import, operator, assembly and factorisation
//! times, factor size, one 3-column solve, per-frame times (median and p95
//! over a smooth 100-frame expression sequence, cold and warm-started),
//! solves per frame and memory. For the ICT-FaceKit face it also prints the
//! fidelity against the twelve real expressions. Single thread, wall clock.

mod e2e;
pub(crate) mod expression;
pub mod expression_model;
mod face;
mod http;
mod ict;
mod megamind;
mod megamind_neutral;
mod neutral;
pub mod realism;
mod rig;
mod speed;
mod tracking;

pub use http::http_load;
pub use speed::speed_table;
pub use tracking::{correction_name, corrections, drift_table, tracking_table};

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;
use visage::engine::deform::factor::Solve3Scratch;
use visage::engine::deform::{DeformOptions, DeformationSession, Workspace};
use visage::engine::mesh::{self, Mesh, MeshLimits};
use visage::samples::{self, SampleFace};

pub use visage::engine::landmarks::MEDIAPIPE_FEATURES;
pub use visage::samples::ICT_FEATURES;

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let k = ((v.len() - 1) as f64 * p).round() as usize;
    v[k]
}

/// Peak resident set size of this process so far, MB (Linux; 0 elsewhere).
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(0.0)
}

/// One row of the table.
struct Row {
    name: String,
    vertices: usize,
    triangles: usize,
    import_ms: f64,
    session: DeformationSession,
    solve_ms: f64,
    bare_ms: (f64, f64),
    cold: (f64, f64, f64),
    warm: (f64, f64, f64),
    peak_mb: f64,
}

/// The smooth expression sequence on a mesh whose features follow the
/// sample order: the sample clip scaled by the mouth-width ratio.
pub fn sequence(session: &DeformationSession, frames: usize) -> Vec<Vec<[f64; 3]>> {
    let rest = session.feature_rest();
    let width = if rest.len() == 16 {
        visage::engine::geom::norm(visage::engine::geom::sub(rest[13], rest[12])) / 5.0
    } else {
        session.summary().diagonal / 25.0
    };
    (0..frames)
        .map(|k| {
            let d = samples::clip_displacements(k as f64 / 25.0 % samples::CLIP_SECONDS);
            (0..rest.len())
                .map(|j| visage::engine::geom::scale(d[j % 16], width))
                .collect()
        })
        .collect()
}

fn time_frames(session: &DeformationSession, seq: &[Vec<[f64; 3]>], warm: bool) -> (f64, f64, f64) {
    time_frames_interleaved(&[session], seq, warm)[0]
}

/// `max_i ‖a_i − b_i‖`, the largest distance between matching vertices.
fn max_distance(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| visage::engine::geom::norm(visage::engine::geom::sub(*p, *q)))
        .fold(0.0, f64::max)
}

/// Median and p95 ms per frame and mean solves, for each session, with the
/// sessions' frames interleaved so all of them see the same machine load.
fn time_frames_interleaved(
    sessions: &[&DeformationSession],
    seq: &[Vec<[f64; 3]>],
    warm: bool,
) -> Vec<(f64, f64, f64)> {
    let k = sessions.len();
    let mut ws: Vec<Workspace> = (0..k).map(|_| Workspace::default()).collect();
    let mut times = vec![Vec::new(); k];
    let mut iters = vec![Vec::new(); k];
    let mut prev = vec![None; k];
    for d in seq {
        for (i, session) in sessions.iter().enumerate() {
            let t = Instant::now();
            let start = if warm { prev[i].as_ref() } else { None };
            let Ok(frame) = session.solve(d, start, &mut ws[i]) else {
                continue;
            };
            times[i].push(ms(t));
            iters[i].push(frame.stats.iterations as f64);
            prev[i] = Some(frame.warm);
        }
    }
    times
        .iter_mut()
        .zip(&iters)
        .map(|(t, it)| {
            (
                percentile(&mut t.clone(), 0.5),
                percentile(t, 0.95),
                it.iter().sum::<f64>() / it.len().max(1) as f64,
            )
        })
        .collect()
}

/// Median ms of one n×3 solve with the session's own solve (visage's
/// kernel), and with faer's solve on the same factor (NaN for an f32
/// factor, which faer cannot apply), alternated so both see the same load.
fn bare_solve_ms(session: &DeformationSession) -> (f64, f64) {
    let f = session.factor();
    let mut s = Solve3Scratch::default();
    let mut rhs: Vec<[f64; 3]> = (0..f.dim())
        .map(|i| [1.0, (i % 7) as f64, -(i as f64).sqrt()])
        .collect();
    let (mut own, mut faer) = (Vec::new(), Vec::new());
    for _ in 0..15 {
        let t = Instant::now();
        f.solve3(&mut rhs, &mut s);
        own.push(ms(t));
        let t = Instant::now();
        if f.solve3_faer(&mut rhs, &mut s) {
            faer.push(ms(t));
        }
    }
    (percentile(&mut own, 0.5), percentile(&mut faer, 0.5))
}

fn one_solve_ms(session: &DeformationSession) -> f64 {
    // One iteration = one 3-column solve plus O(#F) right-hand-side work.
    let mut ws = Workspace::default();
    let d = vec![[0.0; 3]; session.feature_count()];
    let mut times: Vec<f64> = (0..15)
        .map(|_| {
            let t = Instant::now();
            let _ = session.solve(&d, None, &mut ws);
            ms(t)
        })
        .collect();
    percentile(&mut times, 0.5)
}

fn measure(
    name: String,
    mesh: Mesh,
    features: &[usize],
    import_ms: f64,
    options: &DeformOptions,
    anchors: &[usize],
) -> Result<Row, String> {
    let session = DeformationSession::new(&mesh, features, anchors, options.clone())
        .map_err(|e| format!("{name}: {e}"))?;
    let peak_mb = peak_rss_mb();
    let seq = sequence(&session, 100);
    let solve_ms = one_solve_ms(&session);
    let bare_ms = bare_solve_ms(&session);
    let cold = time_frames(&session, &seq, false);
    let warm = time_frames(&session, &seq, true);
    Ok(Row {
        name,
        vertices: mesh.positions.len(),
        triangles: mesh.triangles.len(),
        import_ms,
        session,
        solve_ms,
        bare_ms,
        cold,
        warm,
        peak_mb,
    })
}

fn load_file(path: &Path) -> Result<(Mesh, f64), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let t = Instant::now();
    let imported = mesh::import(
        &bytes,
        mesh::MeshFormat::detect(None, &bytes),
        &MeshLimits::default(),
        None,
    )
    .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok((imported.mesh, ms(t)))
}

/// Features for a mesh file: ICT or MediaPipe ids when the vertex count
/// matches, else 16 vertices spread by farthest-point sampling.
pub fn features_for(mesh: &Mesh) -> Vec<usize> {
    match mesh.positions.len() {
        11248 | 26719 => ICT_FEATURES.to_vec(),
        468 => MEDIAPIPE_FEATURES.to_vec(),
        n => {
            let mut used = vec![false; n];
            for t in &mesh.triangles {
                for &i in t {
                    used[i as usize] = true;
                }
            }
            let first = (0..n).find(|&i| used[i]).unwrap_or(0);
            let mut chosen = vec![first];
            let mut dist: Vec<f64> = mesh
                .positions
                .iter()
                .map(|p| {
                    visage::engine::geom::norm(visage::engine::geom::sub(*p, mesh.positions[first]))
                })
                .collect();
            while chosen.len() < 16.min(n) {
                let next = (0..n)
                    .filter(|&i| used[i])
                    .max_by(|&a, &b| dist[a].total_cmp(&dist[b]))
                    .unwrap_or(0);
                chosen.push(next);
                for (i, d) in dist.iter_mut().enumerate() {
                    *d = d.min(visage::engine::geom::norm(visage::engine::geom::sub(
                        mesh.positions[i],
                        mesh.positions[next],
                    )));
                }
            }
            chosen
        }
    }
}

fn table(rows: &[Row]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "| mesh | V | F | import ms | weld ms | operators ms | assembly ms | symbolic ms | numeric ms | build ms | factor nnz | factor MB | session MB | peak RSS MB | n×3 solve ms | 1 iteration ms | frame cold med/p95 ms | solves cold (mean) | frame warm med/p95 ms | solves warm (mean) |"
    );
    let _ = writeln!(
        s,
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    );
    for r in rows {
        let m = r.session.summary();
        let t = m.timings;
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {:.1} | {:.1} | {:.0} | {:.2} | {:.2} | {:.2} / {:.2} | {:.2} | {:.2} / {:.2} | {:.2} |",
            r.name,
            r.vertices,
            r.triangles,
            r.import_ms,
            t.weld_ms,
            t.operators_ms,
            t.assembly_ms,
            t.symbolic_ms,
            t.numeric_ms,
            r.import_ms + t.total_ms,
            m.factor_nnz,
            m.factor_bytes as f64 / 1e6,
            m.session_bytes as f64 / 1e6,
            r.peak_mb,
            r.bare_ms.0,
            r.solve_ms,
            r.cold.0,
            r.cold.1,
            r.cold.2,
            r.warm.0,
            r.warm.1,
            r.warm.2
        );
    }
    s
}

/// Animated GLB of a clip of the sample face: solve time, encoding time,
/// size and largest vertex error of both encodings.
pub fn animation_table(vertices: usize, frames: usize) -> String {
    use visage::engine::deform::solve_sequence;
    use visage::output::animation::MorphSet;
    let face = SampleFace::procedural(vertices);
    let Ok(session) =
        DeformationSession::new(&face.mesh, &face.features, &[], DeformOptions::default())
    else {
        return String::new();
    };
    let disps: Vec<Vec<[f64; 3]>> = (0..frames)
        .map(|k| samples::clip_displacements(k as f64 / 25.0 % samples::CLIP_SECONDS))
        .collect();
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let t = Instant::now();
    let Ok(solved) = solve_sequence(&session, &disps, threads) else {
        return String::new();
    };
    let solve_ms = ms(t);
    let t1 = Instant::now();
    let Ok(_) = solve_sequence(&session, &disps, 1) else {
        return String::new();
    };
    let solve1_ms = ms(t1);
    let positions: Vec<Vec<[f64; 3]>> = solved.into_iter().map(|f| f.positions).collect();
    let rest = session.rest_positions();
    let diag = session.summary().diagonal;
    let mut s = format!(
        "\nAnimation: sample face {} vertices, {frames} frames at 25 fps; solving the clip took {solve1_ms:.0} ms on 1 thread, {solve_ms:.0} ms on {threads}\n\n| encoding | morph targets | encode + GLB ms | GLB MB | max vertex error (mesh units) | error / diagonal |\n|---|---:|---:|---:|---:|---:|\n",
        face.mesh.positions.len()
    );
    for (name, build) in [
        ("frames", None),
        ("basis (tolerance 1e-4 diag)", Some(1e-4 * diag)),
    ] {
        let t = Instant::now();
        let morph = match build {
            None => MorphSet::frames(rest, &positions, 0.0),
            Some(tol) => MorphSet::basis(rest, &positions, tol),
        };
        let Ok(glb) =
            visage::output::gltf::animated_glb(None, &face.mesh, rest, &morph, 25.0, None)
        else {
            continue;
        };
        let _ = writeln!(
            s,
            "| {name} | {} | {:.0} | {:.2} | {:.2e} | {:.1e} |",
            morph.targets.len(),
            ms(t),
            glb.len() as f64 / 1e6,
            morph.max_error,
            morph.max_error / diag
        );
    }
    s
}

/// Factor storage and solve kernel on the procedural faces: f64 values
/// with faer's solve and with visage's kernel, against f32 storage with
/// f64 residual correction (the default).
fn precision_table(sizes: &[usize]) -> String {
    use visage::engine::deform::FactorPrecision;
    let mut s = String::from(
        "\nFactor storage and solve kernel (warm frames of the smooth clip)\n\n| mesh | factor | solve | factor MB | session MB | n×3 solve ms | frame warm med/p95 ms | solves warm (mean) |\n|---|---|---|---:|---:|---:|---:|---:|\n",
    );
    for &n in sizes {
        let face = SampleFace::procedural(n);
        let build = |factor_precision| {
            DeformationSession::new(
                &face.mesh,
                &face.features,
                &[],
                DeformOptions {
                    factor_precision,
                    ..Default::default()
                },
            )
        };
        let (Ok(double), Ok(single)) = (
            build(FactorPrecision::Double),
            build(FactorPrecision::Single),
        ) else {
            continue;
        };
        let seq = sequence(&double, 100);
        let (own64, faer) = bare_solve_ms(&double);
        let (own32, _) = bare_solve_ms(&single);
        let warm = time_frames_interleaved(&[&double, &single], &seq, true);
        let k = n / 1000;
        for (session, label, solve, w) in [
            (&double, "f64", own64, warm[0]),
            (&single, "f32 + f64 residual", own32, warm[1]),
        ] {
            let m = session.summary();
            let (mb, smb) = (m.factor_bytes as f64 / 1e6, m.session_bytes as f64 / 1e6);
            if label == "f64" {
                let _ = writeln!(
                    s,
                    "| sample face {k}k | f64 | faer | {mb:.1} | {smb:.1} | {faer:.2} | – | – |"
                );
            }
            let _ = writeln!(
                s,
                "| sample face {k}k | {label} | visage kernel | {mb:.1} | {smb:.1} | {solve:.2} | {:.2} / {:.2} | {:.2} |",
                w.0, w.1, w.2
            );
        }
    }
    s
}

/// AMD against geometric nested dissection on the procedural faces up to
/// 50k vertices (the orderings compete; AMD is the default).
fn ordering_table(sizes: &[usize]) -> String {
    use visage::engine::deform::Ordering;
    let mut s = String::from(
        "\nFill-reducing ordering (procedural faces up to 50k)\n\n| mesh | ordering | symbolic ms | numeric ms | factor nnz | n×3 solve ms |\n|---|---|---:|---:|---:|---:|\n",
    );
    for &n in sizes.iter().filter(|&&n| n <= 50_000) {
        let face = SampleFace::procedural(n);
        for ordering in [Ordering::Amd, Ordering::NestedDissection] {
            let Ok(session) = DeformationSession::new(
                &face.mesh,
                &face.features,
                &[],
                DeformOptions {
                    ordering,
                    ..Default::default()
                },
            ) else {
                continue;
            };
            let f = session.factor();
            let _ = writeln!(
                s,
                "| sample face {}k | {ordering:?} | {:.1} | {:.1} | {} | {:.2} |",
                n / 1000,
                f.symbolic_ms,
                f.numeric_ms,
                f.nnz(),
                bare_solve_ms(&session).0
            );
        }
    }
    s
}

/// Fidelity of 16-feature transfer against the ICT expressions.
fn ict_fidelity(
    dir: &Path,
    neutral: &Mesh,
    label: &str,
    options: &DeformOptions,
    anchors: &[usize],
) -> Result<String, String> {
    let session = DeformationSession::new(neutral, &ICT_FEATURES, anchors, options.clone())
        .map_err(|e| e.to_string())?;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nICT fidelity ({label}): vertex error over vertices 0-6705, mesh units (about cm)\n"
    );
    let _ = writeln!(
        s,
        "| expression | do-nothing mean / p95 | XY features mean / p95 | 3D features mean / p95 | solves XY / 3D |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|");
    let entries = obj_files(dir)?;
    let mut ws = Workspace::default();
    let mut sums = [0.0f64; 3];
    for path in &entries {
        let (expr, _) = load_file(path)?;
        if expr.positions.len() != neutral.positions.len() {
            continue;
        }
        let range = 0..6706.min(expr.positions.len());
        let err = |pos: &[[f64; 3]]| -> (f64, f64) {
            let mut e: Vec<f64> = range
                .clone()
                .map(|i| {
                    visage::engine::geom::norm(visage::engine::geom::sub(pos[i], expr.positions[i]))
                })
                .collect();
            let mean = e.iter().sum::<f64>() / e.len() as f64;
            (mean, percentile(&mut e, 0.95))
        };
        let base = err(&neutral.positions);
        let d3: Vec<[f64; 3]> = ICT_FEATURES
            .iter()
            .map(|&f| visage::engine::geom::sub(expr.positions[f], neutral.positions[f]))
            .collect();
        let dxy: Vec<[f64; 3]> = d3.iter().map(|d| [d[0], d[1], 0.0]).collect();
        let fxy = session
            .solve(&dxy, None, &mut ws)
            .map_err(|e| e.to_string())?;
        let f3 = session
            .solve(&d3, None, &mut ws)
            .map_err(|e| e.to_string())?;
        let exy = err(&fxy.positions);
        let e3 = err(&f3.positions);
        sums[0] += base.0;
        sums[1] += exy.0;
        sums[2] += e3.0;
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let _ = writeln!(
            s,
            "| {name} | {:.4} / {:.4} | {:.4} / {:.4} | {:.4} / {:.4} | {} / {} |",
            base.0, base.1, exy.0, exy.1, e3.0, e3.1, fxy.stats.iterations, f3.stats.iterations
        );
    }
    let k = entries.len().max(1) as f64;
    let _ = writeln!(
        s,
        "| **mean** | {:.4} | {:.4} | {:.4} | |",
        sums[0] / k,
        sums[1] / k,
        sums[2] / k
    );
    Ok(s)
}

/// Vertices of the ICT face far from the features, used as anchors in the
/// "anchored" variant: the outer boundary ring (scalp, ears, neck edge) —
/// every boundary vertex farther than 40% of the diagonal from the nose tip.
pub fn ict_anchors(mesh: &Mesh) -> Vec<usize> {
    let adj = visage::engine::laplacian::topology::FaceAdjacency::new(&mesh.triangles);
    let nose = mesh.positions[ICT_FEATURES[8]];
    let diag = mesh.diagonal();
    let mut out = Vec::new();
    let mut mark = vec![false; mesh.positions.len()];
    for (f, t) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            if adj.nbr[f][k] == visage::engine::laplacian::topology::FaceAdjacency::NONE {
                for v in [t[k], t[(k + 1) % 3]] {
                    let v = v as usize;
                    if !mark[v]
                        && visage::engine::geom::norm(visage::engine::geom::sub(
                            mesh.positions[v],
                            nose,
                        )) > 0.4 * diag
                    {
                        mark[v] = true;
                        out.push(v);
                    }
                }
            }
        }
    }
    out
}

/// Runs the benchmark: procedural sizes (`sizes`), then each file.
pub fn run(files: &[String], sizes: &[usize]) -> String {
    let options = DeformOptions::default();
    let mut out = String::new();
    let mut rows = Vec::new();
    for &n in sizes {
        let t = Instant::now();
        let face = SampleFace::procedural(n);
        let gen_ms = ms(t);
        match measure(
            format!("sample face {}k", n / 1000),
            face.mesh,
            &face.features,
            gen_ms,
            &options,
            &[],
        ) {
            Ok(r) => rows.push(r),
            Err(e) => {
                let _ = writeln!(out, "error: {e}");
            }
        }
    }
    // the default sample, as a session builds it (auto anchors)
    let t = Instant::now();
    match SampleFace::ict() {
        Ok(face) => {
            let parse_ms = ms(t);
            let anchors = face.auto_anchors(options.weld_tolerance);
            match measure(
                "built-in face (ICT, auto anchors)".into(),
                face.mesh,
                &face.features,
                parse_ms,
                &options,
                &anchors,
            ) {
                Ok(r) => rows.push(r),
                Err(e) => {
                    let _ = writeln!(out, "error: {e}");
                }
            }
        }
        Err(e) => {
            let _ = writeln!(out, "error: built-in face: {e}");
        }
    }
    for f in files {
        let path = Path::new(f);
        match load_file(path) {
            Ok((mesh, import_ms)) => {
                let features = features_for(&mesh);
                let name = path
                    .file_name()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default();
                match measure(name, mesh, &features, import_ms, &options, &[]) {
                    Ok(r) => rows.push(r),
                    Err(e) => {
                        let _ = writeln!(out, "error: {e}");
                    }
                }
            }
            Err(e) => {
                let _ = writeln!(out, "error: {e}");
            }
        }
    }
    out.push_str(&table(&rows));
    out.push_str(&precision_table(sizes));
    out.push_str(&ordering_table(sizes));
    out.push_str(&animation_table(13_000, 250));
    out.push_str(&tracking_table());
    out.push_str(&drift_table());
    for f in files {
        let path = Path::new(f);
        let Some(dir) = path.parent().map(|p| p.join("expressions")) else {
            continue;
        };
        if !dir.is_dir() {
            continue;
        }
        let Ok((mesh, _)) = load_file(path) else {
            continue;
        };
        if mesh.positions.len() != 11248 {
            continue;
        }
        for (label, opts, anchors) in [
            (
                "defaults: dual, fixed boundary, soft w_h = 10, eps = 1e-6",
                options.clone(),
                vec![],
            ),
            (
                "anchored: defaults + outer boundary ring held at rest",
                options.clone(),
                ict_anchors(&mesh),
            ),
        ] {
            match ict_fidelity(&dir, &mesh, label, &opts, &anchors) {
                Ok(s) => out.push_str(&s),
                Err(e) => {
                    let _ = writeln!(out, "error: {e}");
                }
            }
        }
    }
    out
}

/// The `.obj` files in `dir`, in name order.
pub(crate) fn obj_files(dir: &Path) -> Result<Vec<std::path::PathBuf>, String> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "obj"))
        .collect();
    entries.sort();
    Ok(entries)
}
