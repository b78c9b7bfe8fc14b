//! A real client: every kind of GLB the service writes, loaded through
//! three.js's GLTFLoader in headless Chromium (Debian's package), with the
//! clips played to mid-clip. Checks that the morphed geometry there matches
//! the frame GLB for the same input within the reported error, that the
//! console holds no warning or error, and that the normals are unit length.
//! The screenshot is kept at `target/browser/screenshot.png`.
//!
//! Set-up happens on first use: `three` and `playwright-core` are installed
//! with npm into `target/browser`; Chromium is installed with apt-get when it
//! is missing and the test runs as root. Otherwise the test fails and says
//! what to install; it never skips.

use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::{Server, max_diff, small, start};

const THREE: &str = "three@0.187.0";
const PLAYWRIGHT: &str = "playwright-core@1.65.2";

fn browser_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("target")
        .join("browser")
}

fn install() {
    let dir = browser_dir();
    let modules = dir.join("node_modules");
    if !(modules.join("three").exists() && modules.join("playwright-core").exists()) {
        std::fs::create_dir_all(&dir).unwrap();
        let st = Command::new("npm")
            .args(["install", "--no-audit", "--no-fund", "--silent", "--prefix"])
            .arg(&dir)
            .args([THREE, PLAYWRIGHT])
            .status()
            .expect("npm is needed to install three and playwright-core");
        assert!(st.success(), "npm install {THREE} {PLAYWRIGHT} failed");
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_js_loads_and_plays_every_glb_the_service_writes() {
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
    // an uploaded GLB's round trip: the neutral GLB as a game asset
    let config = json!({
        "features": v["feature_vertices"],
        "mouth_corners": v["mouth_corners"],
        "reference_points": v["reference_points"],
    });
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(neutral.clone())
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
        &s,
        &format!("/v1/sessions/{up_id}/frames"),
        "model/gltf-binary",
        mid,
    )
    .await;
    save("roundtrip.glb", &round.bytes().await.unwrap());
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

    let out = tokio::task::spawn_blocking({
        let dir = dir.clone();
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
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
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
