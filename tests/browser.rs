//! A real client: every kind of GLB the service writes, loaded through
//! three.js's GLTFLoader in headless Chromium (Debian's package), with the
//! clips played to mid-clip. Checks that the morphed geometry there matches
//! the frame GLB for the same input within the reported error, that the
//! console holds no warning or error, and that the normals are unit length.
//! The screenshot is kept at `target/browser/screenshot.png`.
//!
//! The second test drives the service's own page (`GET /`) with a fake webcam: see
//! [`the_page_moves_the_face_from_a_webcam_and_plays_the_sample_clip`].
//!
//! Set-up happens on first use: `playwright-core` is installed with npm into
//! `target/browser` (three.js is the page's committed copy, `assets/web/three`); Chromium is installed with apt-get when it
//! is missing and the test runs as root. Otherwise the test fails and says
//! what to install; it never skips.

use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::{Server, max_diff, small, start};

/// The three.js the page serves, committed under `assets/web/three` (its NOTICE says how to update).
const THREE_VERSION: &str = "0.187.0";

/// One browser at a time: two Chromiums on two cores would time each other.
static ONE_BROWSER: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());
const PLAYWRIGHT: &str = "playwright-core@1.65.2";

fn browser_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("target")
        .join("browser")
}

fn install() {
    let dir = browser_dir();
    let modules = dir.join("node_modules");
    if !modules.join("playwright-core").exists() {
        std::fs::create_dir_all(&dir).unwrap();
        let st = Command::new("npm")
            .args(["install", "--no-audit", "--no-fund", "--silent", "--prefix"])
            .arg(&dir)
            .arg(PLAYWRIGHT)
            .status()
            .expect("npm is needed to install playwright-core");
        assert!(st.success(), "npm install {PLAYWRIGHT} failed");
    }
    let chromium = std::env::var("VISAGE_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    if !Path::new(&chromium).exists() {
        let root = Command::new("id")
            .arg("-u")
            .output()
            .map(|o| o.stdout.starts_with(b"0"))
            .unwrap_or(false);
        assert!(
            root,
            "Chromium is missing at {chromium}: install Debian's package (apt-get install chromium) or set VISAGE_CHROMIUM"
        );
        let st = Command::new("sh")
            .args([
                "-c",
                "apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null",
            ])
            .status()
            .expect("apt-get is needed to install Chromium");
        assert!(
            st.success() && Path::new(&chromium).exists(),
            "apt-get install chromium failed; install it by hand"
        );
    }
}

async fn post(s: &Server, path: &str, accept: &str, body: Value) -> reqwest::Response {
    let r = s
        .client
        .post(s.url(path))
        .header("accept", accept)
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "{path}");
    r
}

fn positions(report: &Value, case: &str) -> Vec<f64> {
    report["cases"][case]["positions"]
        .as_array()
        .unwrap_or_else(|| panic!("no positions for {case}: {report}"))
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// The neutral GLB uploaded as a game asset with the sample's features,
/// and the GLB of frame `mid` on it.
async fn roundtrip(s: &Server, v: &Value, neutral: &[u8], mid: Value) -> Vec<u8> {
    // an uploaded GLB's round trip: the neutral GLB as a game asset
    let config = json!({
        "features": v["feature_vertices"],
        "mouth_corners": v["mouth_corners"],
        "reference_points": v["reference_points"],
    });
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(neutral.to_vec())
                .file_name("face.glb")
                .mime_str("model/gltf-binary")
                .unwrap(),
        )
        .text("config", config.to_string());
    let r = s.create_multipart(form).await;
    assert_eq!(r.status(), 201);
    let up: Value = r.json().await.unwrap();
    let up_id = up["id"].as_str().unwrap();
    let round = post(
        s,
        &format!("/v1/sessions/{up_id}/frames"),
        "model/gltf-binary",
        mid,
    )
    .await;
    round.bytes().await.unwrap().to_vec()
}

/// Runs `tests/support/browser.mjs` on the cases in `dir`: its report.
async fn run_browser(dir: &Path) -> Value {
    let out = tokio::task::spawn_blocking({
        let dir = dir.to_path_buf();
        move || {
            Command::new("node")
                .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/support/browser.mjs"))
                .arg(browser_dir())
                .arg(&dir)
                .arg(browser_dir())
                .output()
                .expect("node is needed for the browser test")
        }
    })
    .await
    .unwrap();
    assert!(
        out.status.success(),
        "the browser check failed (exit {:?}): {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_js_loads_and_plays_every_glb_the_service_writes() {
    let _one = ONE_BROWSER.lock().await;
    install();
    let s = start(small()).await;
    let (st, v) = s.create(json!({"sample": "face"})).await;
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let truth = s.get_json("/v1/samples/face/points").await;
    // five frames of the sample clip, mid-clip = the third (t = 2 / 25 s)
    let frames: Vec<Value> = (20..25)
        .map(|n| json!({"points": truth["points"][n]}))
        .collect();
    let mid = json!({"points": truth["points"][22]});
    let dir = browser_dir().join(format!("cases-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let save = |name: &str, bytes: &[u8]| std::fs::write(dir.join(name), bytes).unwrap();

    let neutral = s.get_bytes(&format!("/v1/sessions/{id}/mesh")).await;
    save("neutral.glb", &neutral);
    let frame = post(
        &s,
        &format!("/v1/sessions/{id}/frames"),
        "model/gltf-binary",
        mid.clone(),
    )
    .await;
    save("frame.glb", &frame.bytes().await.unwrap());
    let mut errors = std::collections::HashMap::new();
    for enc in ["basis", "frames"] {
        let r = post(
            &s,
            &format!("/v1/sessions/{id}/animations"),
            "model/gltf-binary",
            json!({"fps": 25, "encoding": enc, "frames": frames}),
        )
        .await;
        let e: f64 = r.headers()["x-max-error"]
            .to_str()
            .unwrap()
            .parse()
            .unwrap();
        errors.insert(enc, e);
        save(&format!("{enc}.glb"), &r.bytes().await.unwrap());
    }
    save("roundtrip.glb", &roundtrip(&s, &v, &neutral, mid).await);
    let t_mid = 2.0 / 25.0;
    // the avatar's own rig: a GLB with two named targets, a clip of weights
    let (rig_glb, rig_weights) = rig_clip(&s, &v).await;
    save("rig.glb", &rig_glb);
    let cases = json!({"cases": [
        {"name": "neutral", "glb": "neutral.glb"},
        {"name": "frame", "glb": "frame.glb"},
        {"name": "roundtrip", "glb": "roundtrip.glb"},
        {"name": "basis", "glb": "basis.glb", "time": t_mid},
        {"name": "frames", "glb": "frames.glb", "time": t_mid},
        {"name": "rig", "glb": "rig.glb", "time": t_mid},
    ]});
    save("cases.json", cases.to_string().as_bytes());

    let report = run_browser(&dir).await;
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(report["console"], json!([]), "console warnings or errors");
    for case in ["neutral", "frame", "roundtrip", "basis", "frames"] {
        let c = &report["cases"][case];
        assert!(
            c["restNormal"].as_f64().unwrap() < 1e-3,
            "{case}: rest normals {c:.0}"
        );
        assert_eq!(positions(&report, case).len(), 3 * 11_248, "{case}");
    }
    let frame = positions(&report, "frame");
    let neutral = positions(&report, "neutral");
    assert!(max_diff(&frame, &neutral) > 0.3, "the frame moves the face");
    // f32 storage of positions and of deltas, and two solves of the same
    // input each within the tolerance of the fixed point
    let f32_slack = 1e-4;
    let solver = 2.0 * v["tolerance"].as_f64().unwrap();
    for enc in ["basis", "frames"] {
        let c = &report["cases"][enc];
        assert_eq!(c["animations"], 1, "{enc}");
        let names = c["names"].as_array().unwrap();
        assert_eq!(
            names.len() as u64,
            c["targets"].as_u64().unwrap(),
            "{enc}: named targets"
        );
        let d = max_diff(&positions(&report, enc), &frame);
        assert!(
            d <= errors[enc] + solver + f32_slack,
            "{enc}: mid-clip differs from the frame GLB by {d}, reported error {} + solver {solver}",
            errors[enc]
        );
    }
    // at a key of the frames encoding the morphed normals are the frame's
    let n = report["cases"]["frames"]["morphNormal"].as_f64().unwrap();
    assert!(n < 1e-3, "frames clip: morphed normals off unit by {n}");
    let n = report["cases"]["basis"]["morphNormal"].as_f64().unwrap();
    assert!(n < 2e-2, "basis clip: morphed normals off unit by {n}");
    let d = max_diff(&positions(&report, "roundtrip"), &frame);
    assert!(
        d <= solver + f32_slack,
        "round trip differs from the sample's frame by {d}"
    );
    // the rig clip animates the asset's own targets, by name
    let rig = &report["cases"]["rig"];
    assert_eq!(rig["animations"], 1);
    assert_eq!(rig["names"], json!(["jawOpen", "browInnerUp"]));
    for (k, name) in ["jawOpen", "browInnerUp"].iter().enumerate() {
        let got = rig["influences"][name].as_f64().unwrap();
        assert!(
            (got - rig_weights[k]).abs() < 1e-4 && got > 0.1,
            "{name}: influence {got} at mid-clip, the service fitted {}",
            rig_weights[k]
        );
    }
    let shot = browser_dir().join("screenshot.png");
    assert!(shot.exists(), "no screenshot");
    eprintln!("browser screenshot: {}", shot.display());
}

/// The sample face as a rigged asset (two targets, the session's own
/// solves of a jaw and a brow motion), uploaded, and a five-frame rig clip
/// of blends of them; with the weights the service fitted to the middle
/// frame.
async fn rig_clip(s: &Server, sample: &Value) -> (Vec<u8>, Vec<f64>) {
    let id = sample["id"].as_str().unwrap();
    let face = visage::samples::SampleFace::ict().unwrap();
    let n = face.features.len();
    let mut jaw = vec![[0.0; 3]; n];
    jaw[15] = [0.0, -0.6, 0.1];
    let mut brow = vec![[0.0; 3]; n];
    brow[1] = [0.0, 0.4, 0.0];
    brow[2] = [0.0, 0.4, 0.0];
    let rest = &face.mesh.positions;
    let mut targets = Vec::new();
    for d in [&jaw, &brow] {
        let r = post(
            s,
            &format!("/v1/sessions/{id}/frames"),
            "application/json",
            json!({"displacements_3d": d}),
        )
        .await;
        let v: Value = r.json().await.unwrap();
        let p = v["positions"].as_array().unwrap();
        targets.push(
            (0..rest.len())
                .map(|i| [0, 1, 2].map(|a| (p[3 * i + a].as_f64().unwrap() - rest[i][a]) as f32))
                .collect(),
        );
    }
    let morph = visage::output::animation::MorphSet {
        targets,
        weights: vec![vec![0.0; 2]],
        max_error: 0.0,
        names: vec!["jawOpen".into(), "browInnerUp".into()],
    };
    let asset =
        visage::output::gltf::animated_glb(None, &face.mesh, rest, &morph, 25.0, None).unwrap();
    let config =
        json!({"features": sample["feature_vertices"], "mouth_corners": sample["mouth_corners"]});
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(asset)
                .file_name("rigged.glb")
                .mime_str("model/gltf-binary")
                .unwrap(),
        )
        .text("config", config.to_string());
    let r = s.create_multipart(form).await;
    assert_eq!(r.status(), 201);
    let up: Value = r.json().await.unwrap();
    let rid = up["id"].as_str().unwrap();
    let frames: Vec<Value> = (0..5)
        .map(|k| {
            let (a, b) = (0.2 * k as f64, 0.8 - 0.15 * k as f64);
            let d: Vec<[f64; 3]> = (0..n)
                .map(|i| [0, 1, 2].map(|c| a * jaw[i][c] + b * brow[i][c]))
                .collect();
            json!({"displacements_3d": d})
        })
        .collect();
    let path = format!("/v1/sessions/{rid}/animations");
    let body = json!({"fps": 25, "encoding": "rig", "frames": frames});
    let glb = post(s, &path, "model/gltf-binary", body.clone())
        .await
        .bytes()
        .await
        .unwrap()
        .to_vec();
    let v: Value = post(s, &path, "application/json", body)
        .await
        .json()
        .await
        .unwrap();
    let mid = v["frames"][2]["weights"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    (glb, mid)
}

/// The fake camera: the committed photo at 640 x 480 with its jaw opening and closing (everything
/// below the nose stretched down by up to 18 %), `frames` frames at 25 frames/s, as a y4m file
/// (4:2:0, full-range BT.601), which Chromium loops.
fn fake_camera(path: &Path, frames: usize) {
    let photo = image::load_from_memory(visage::samples::PHOTO_PNG)
        .unwrap()
        .to_rgb8();
    let (w, h) = (photo.width() * 2, photo.height() * 2);
    let mut out = format!("YUV4MPEG2 W{w} H{h} F25:1 Ip A1:1 C420jpeg\n").into_bytes();
    let cut = 135.0;
    for k in 0..frames {
        let open = (std::f64::consts::PI * k as f64 / frames as f64)
            .sin()
            .powi(2);
        let stretch = 1.0 + 0.18 * open;
        let rgb = |x: u32, y: u32| -> [f64; 3] {
            let py = f64::from(y) / 2.0;
            let sy = if py < cut {
                py
            } else {
                cut + (py - cut) / stretch
            };
            let sy = (sy as u32).min(photo.height() - 1);
            photo.get_pixel(x / 2, sy).0.map(f64::from)
        };
        out.extend_from_slice(b"FRAME\n");
        let (mut u, mut v) = (Vec::new(), Vec::new());
        for y in 0..h {
            for x in 0..w {
                let [r, g, b] = rgb(x, y);
                out.push(
                    (0.299 * r + 0.587 * g + 0.114 * b)
                        .round()
                        .clamp(0.0, 255.0) as u8,
                );
            }
        }
        for y in (0..h).step_by(2) {
            for x in (0..w).step_by(2) {
                let mut c = [0.0; 3];
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let p = rgb(x + dx, y + dy);
                    for a in 0..3 {
                        c[a] += p[a] / 4.0;
                    }
                }
                let [r, g, b] = c;
                u.push(
                    (128.0 - 0.168736 * r - 0.331264 * g + 0.5 * b)
                        .round()
                        .clamp(0.0, 255.0) as u8,
                );
                v.push(
                    (128.0 + 0.5 * r - 0.418688 * g - 0.081312 * b)
                        .round()
                        .clamp(0.0, 255.0) as u8,
                );
            }
        }
        out.extend_from_slice(&u);
        out.extend_from_slice(&v);
    }
    std::fs::write(path, out).unwrap();
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// The service's own page, as a user would use it, in headless Chromium with a fake webcam (the
/// photo, its jaw opening and closing): it creates a session from the sample face, runs webcam mode
/// (JPEG frames to a `landmarks` track, binary positions back, one frame in flight) over 40 frames,
/// plays the built-in sample clip to its end and downloads it as GLB, with no console warning or
/// error; then an upload the service refuses shows the service's words on the page. Prints the
/// frames/s and latency; with `VISAGE_VIEWER_URL` set it drives that server instead (how
/// `docs/performance.md` measures a release server). The screenshots are kept at
/// `target/browser/viewer-webcam.png` and `target/browser/viewer.png`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_moves_the_face_from_a_webcam_and_plays_the_sample_clip() {
    let _one = ONE_BROWSER.lock().await;
    install();
    let own;
    let url = match std::env::var("VISAGE_VIEWER_URL") {
        Ok(u) => u.trim_end_matches('/').to_string(),
        Err(_) => {
            own = start(small()).await;
            own.base.clone()
        }
    };
    let y4m = browser_dir().join(format!("camera-{}.y4m", std::process::id()));
    fake_camera(&y4m, 50);
    let out = tokio::task::spawn_blocking({
        let (url, y4m) = (url.clone(), y4m.clone());
        move || {
            Command::new("node")
                .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/support/viewer.mjs"))
                .arg(browser_dir())
                .arg(&url)
                .arg(&y4m)
                .arg(browser_dir())
                .output()
                .expect("node is needed for the browser test")
        }
    })
    .await
    .unwrap();
    let _ = std::fs::remove_file(&y4m);
    assert!(
        out.status.success(),
        "the page check failed (exit {:?}): {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stderr)
    );
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["console"], json!([]), "console warnings or errors");
    let log = report["webcam"]["log"].as_array().unwrap();
    assert!(log.len() >= 40, "{} webcam frames", log.len());
    assert!(
        log.iter().all(|f| f["face"] == true),
        "a webcam frame without a face"
    );
    // the jaw opens and closes: the mesh moves from frame to frame, and away from the neutral
    let moving = log
        .iter()
        .filter(|f| f["fromPrevious"].as_f64().unwrap() > 1e-3)
        .count();
    assert!(
        moving >= 20,
        "the mesh moved on only {moving} of {} frames",
        log.len()
    );
    let widest = log
        .iter()
        .map(|f| f["fromRest"].as_f64().unwrap())
        .fold(0.0, f64::max);
    assert!(
        widest > 0.1,
        "the mesh moved at most {widest} from the neutral"
    );
    assert_eq!(report["clip"]["frames"], 100, "the sample clip's frames");
    assert!(report["clip"]["plays"].as_u64().unwrap() >= 1);
    let d = &report["downloaded"];
    assert_eq!(d["name"], "clip.glb");
    assert_eq!(d["magic"], "glTF", "the download is not a GLB");
    assert!(d["bytes"].as_u64().unwrap() > 100_000, "{d}");
    // the refusal is the service's problem, in words
    let text = report["refusal"]["text"].as_str().unwrap();
    assert!(
        text.starts_with("Unprocessable Entity:") && text.contains("feature"),
        "the page showed: {text}"
    );
    // frames/s over the whole run, and the latency per frame (one frame in flight)
    let t: Vec<f64> = log.iter().map(|f| f["at"].as_f64().unwrap()).collect();
    let fps = 1000.0 * (t.len() - 1) as f64 / (t[t.len() - 1] - t[0]);
    let latency = median(
        log.iter()
            .map(|f| f["latencyMs"].as_f64().unwrap())
            .collect(),
    );
    let field = |k: &str| median(log.iter().map(|f| f[k].as_f64().unwrap()).collect());
    eprintln!(
        "webcam mode against {url}: {fps:.1} frames/s over {} frames; per frame (medians): round trip {latency:.1} ms (server solve {:.1} ms), capture and JPEG {:.1} ms, mesh update {:.1} ms",
        log.len(),
        field("solveMs"),
        field("captureMs"),
        field("applyMs"),
    );
    let shot = browser_dir().join("viewer.png");
    assert!(shot.exists(), "no screenshot");
    eprintln!("page screenshot: {}", shot.display());
}

/// The page and every file it loads are served from the binary, with their media types; three.js
/// is the version the NOTICE names; an unknown file is a 404 problem.
#[tokio::test]
async fn the_page_and_its_files_are_served_from_the_binary() {
    let s = start(small()).await;
    for path in ["/", "/viewer"] {
        let r = s.client.get(s.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        assert_eq!(r.headers()["content-type"], "text/html; charset=utf-8");
        let html = r.text().await.unwrap();
        assert!(html.contains("/web/viewer.js") && html.contains("importmap"));
    }
    let js = "text/javascript; charset=utf-8";
    for (path, media) in [
        ("/web/viewer.js", js),
        ("/web/viewer.css", "text/css; charset=utf-8"),
        ("/web/three/build/three.module.js", js),
        ("/web/three/build/three.core.js", js),
        ("/web/three/addons/controls/OrbitControls.js", js),
        ("/web/three/addons/loaders/GLTFLoader.js", js),
        ("/web/three/addons/utils/BufferGeometryUtils.js", js),
        ("/web/three/addons/utils/SkeletonUtils.js", js),
    ] {
        let r = s.client.get(s.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        assert_eq!(r.headers()["content-type"], media, "{path}");
        assert!(!r.bytes().await.unwrap().is_empty());
    }
    let core = s.get_text("/web/three/build/three.core.js").await;
    let minor = THREE_VERSION.split('.').nth(1).unwrap();
    assert!(
        core.contains(&format!("const REVISION = '{minor}';")),
        "three.js is not {THREE_VERSION}"
    );
    let r = s.get("/web/../Cargo.toml").await;
    assert_eq!(r.status(), 404);
    let r = s.client.get(s.url("/web/nothing.js")).send().await.unwrap();
    assert_eq!(r.status(), 404);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
}
