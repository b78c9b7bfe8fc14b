//! Blendshape weights out: a rigged GLB (the procedural face with targets
//! made from the session's own solved frames) uploaded, its targets listed,
//! known weights recovered from frames, rig clips valid and small, and the
//! 422s of a session without targets.

mod common;

use common::{Server, assert_valid, small, start};
use reqwest::header::ACCEPT;
use serde_json::{Value, json};
use visage::output::animation::MorphSet;
use visage::samples::SampleFace;

const NAMES: [&str; 3] = ["blendShape1.jawOpen", "browInnerUp", "mouthSmile_L"];

/// Three 3D feature-displacement patterns (mesh units).
fn patterns(face: &SampleFace) -> Vec<Vec<[f64; 3]>> {
    let n = face.features.len();
    let mut jaw = vec![[0.0; 3]; n];
    jaw[15] = [0.0, -0.6, 0.1];
    jaw[12] = [0.05, -0.2, 0.0];
    jaw[13] = [-0.05, -0.2, 0.0];
    let mut brow = vec![[0.0; 3]; n];
    brow[1] = [0.0, 0.4, 0.0];
    brow[2] = [0.0, 0.4, 0.0];
    let mut smile = vec![[0.0; 3]; n];
    smile[13] = [0.3, 0.25, -0.05];
    vec![jaw, brow, smile]
}

fn blend(p: &[Vec<[f64; 3]>], w: &[f64]) -> Vec<[f64; 3]> {
    (0..p[0].len())
        .map(|i| {
            let mut d = [0.0; 3];
            for (k, pk) in p.iter().enumerate() {
                for a in 0..3 {
                    d[a] += w[k] * pk[i][a];
                }
            }
            d
        })
        .collect()
}

async fn solved(s: &Server, id: &str, d: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let r = s
        .frame(id, "application/json", json!({"displacements_3d": d}))
        .await;
    let v: Value = r.json().await.unwrap();
    v["positions"]
        .as_array()
        .unwrap()
        .chunks(3)
        .map(|c| [0, 1, 2].map(|a| c[a].as_f64().unwrap()))
        .collect()
}

/// The procedural face as a GLB whose targets are the plain session's
/// solves of [`patterns`], named with ARKit spellings.
async fn rigged_glb(s: &Server, face: &SampleFace) -> Vec<u8> {
    let config = json!({"mesh": flat(face), "features": face.features, "mouth_corners": [12, 13]});
    let (st, v) = s.create(config).await;
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let rest = &face.mesh.positions;
    let mut targets = Vec::new();
    for p in patterns(face) {
        let pos = solved(s, &id, &p).await;
        targets.push(
            pos.iter()
                .zip(rest)
                .map(|(a, b)| [0, 1, 2].map(|k| (a[k] - b[k]) as f32))
                .collect(),
        );
    }
    let morph = MorphSet {
        targets,
        weights: vec![vec![0.0; 3]],
        max_error: 0.0,
        names: NAMES.iter().map(|n| n.to_string()).collect(),
    };
    visage::output::gltf::animated_glb(None, &face.mesh, rest, &morph, 25.0, None).unwrap()
}

fn flat(face: &SampleFace) -> Value {
    json!({
        "positions": face.mesh.positions.iter().flatten().collect::<Vec<_>>(),
        "indices": face.mesh.triangles.iter().flatten().collect::<Vec<_>>(),
    })
}

async fn upload(s: &Server, glb: Vec<u8>, face: &SampleFace) -> Value {
    let config = json!({"features": face.features, "mouth_corners": [12, 13]});
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(glb)
                .file_name("face.glb")
                .mime_str("model/gltf-binary")
                .unwrap(),
        )
        .text("config", config.to_string());
    let r = s.create_multipart(form).await;
    assert_eq!(r.status(), 201);
    r.json().await.unwrap()
}

async fn weights(s: &Server, id: &str, d: &[[f64; 3]]) -> Value {
    let r = s
        .frame(
            id,
            "application/json",
            json!({"displacements_3d": d, "output": "weights"}),
        )
        .await;
    assert_eq!(r.status(), 200);
    r.json().await.unwrap()
}

#[tokio::test]
async fn known_weights_come_back_from_a_rigged_glb() {
    let s = start(small()).await;
    let face = SampleFace::procedural(1500);
    let glb = rigged_glb(&s, &face).await;
    assert_valid(&glb, "rigged test asset");
    let summary = upload(&s, glb, &face).await;
    assert_eq!(summary["morph_targets"], json!(NAMES), "{summary}");
    assert_eq!(summary["rig"], "custom");
    let id = summary["id"].as_str().unwrap();
    let p = patterns(&face);
    for truth in [
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, 0.0],
        [0.5, 0.3, 0.0],
        [0.2, 0.7, 0.6],
    ] {
        let v = weights(&s, id, &blend(&p, &truth)).await;
        assert!(v.get("positions").is_none());
        let got: Vec<f64> = v["weights"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        for (g, t) in got.iter().zip(truth) {
            assert!((g - t).abs() <= 0.02, "weights {got:?} for {truth:?}");
        }
        assert!(v["stats"]["weights_residual_rms"].as_f64().unwrap() >= 0.0);
    }
    // positions answers carry the weights too
    let r = s
        .frame(id, "application/json", json!({"displacements_3d": p[0]}))
        .await;
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["weights"].as_array().unwrap().len(), 3);
    assert!(v["positions"].is_array());
    // binary: little-endian f32, one a target
    let r = s
        .frame(
            id,
            "application/octet-stream",
            json!({"displacements_3d": p[1], "output": "weights"}),
        )
        .await;
    assert_eq!(r.headers()["x-target-count"], "3");
    let b = r.bytes().await.unwrap();
    assert_eq!(b.len(), 12);
    let w1 = f32::from_le_bytes([b[4], b[5], b[6], b[7]]);
    assert!((w1 - 1.0).abs() < 0.02, "{w1}");
    // GLB: the asset posed by its own targets
    let r = s
        .frame(
            id,
            "model/gltf-binary",
            json!({"displacements_3d": p[2], "output": "weights"}),
        )
        .await;
    let glb = r.bytes().await.unwrap().to_vec();
    assert_valid(&glb, "rig pose");
    let parsed = gltf::Gltf::from_slice(&glb).unwrap();
    let mesh = parsed.meshes().next().unwrap();
    let w = mesh.weights().unwrap();
    assert!((w[2] - 1.0).abs() < 0.02 && w[0].abs() < 0.02, "{w:?}");
}

#[tokio::test]
async fn rig_clips_animate_the_assets_own_targets() {
    let s = start(small()).await;
    let face = SampleFace::procedural(1500);
    let glb = rigged_glb(&s, &face).await;
    let asset_len = glb.len();
    let summary = upload(&s, glb, &face).await;
    let id = summary["id"].as_str().unwrap();
    let p = patterns(&face);
    let frames: Vec<Value> = (0..250)
        .map(|k| {
            let t = k as f64 / 25.0;
            let w = [
                0.5 + 0.5 * (t * 2.0).sin(),
                0.5 + 0.5 * (t * 3.0).cos(),
                0.3,
            ];
            json!({"displacements_3d": blend(&p, &w)})
        })
        .collect();
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/animations")))
        .header(ACCEPT, "model/gltf-binary")
        .json(&json!({"frames": frames, "encoding": "rig"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["x-encoding"], "rig");
    let clip = r.bytes().await.unwrap().to_vec();
    assert_valid(&clip, "rig clip");
    // 10 s of 3 weights: a few KB beyond the asset, no new targets
    assert!(
        clip.len() < asset_len + 16 * 1024,
        "{} vs {asset_len}",
        clip.len()
    );
    let parsed = gltf::Gltf::from_slice(&clip).unwrap();
    let mesh = parsed.meshes().next().unwrap();
    assert_eq!(mesh.primitives().next().unwrap().morph_targets().len(), 3);
    let anim = parsed.animations().next().unwrap();
    assert!(anim.channels().any(|c| matches!(
        c.target().property(),
        gltf::animation::Property::MorphTargetWeights
    )));
    // JSON: weights per frame and the target names
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/animations")))
        .header(ACCEPT, "application/json")
        .json(&json!({"frames": frames[..3], "encoding": "rig"}))
        .send()
        .await
        .unwrap();
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["targets"], json!(NAMES));
    assert_eq!(v["frames"].as_array().unwrap().len(), 3);
    assert!(v["frames"][0]["positions"].is_null());
    assert_eq!(v["frames"][0]["weights"].as_array().unwrap().len(), 3);
}

#[tokio::test]
async fn no_targets_no_weights() {
    let s = start(small()).await;
    let id = s.sample().await;
    let summary = s.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(summary["morph_targets"], json!([]));
    assert!(summary["rig"].is_null());
    let face = SampleFace::procedural(2000);
    let d = vec![[0.0; 3]; face.features.len()];
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"displacements_3d": d, "output": "weights"}),
        )
        .await;
    assert_eq!(r.status(), 422);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let v: Value = r.json().await.unwrap();
    assert!(
        v["detail"].as_str().unwrap().contains("morph targets"),
        "{v}"
    );
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/animations")))
        .json(&json!({"frames": [{"displacements_3d": d}], "encoding": "rig"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
}

#[tokio::test]
async fn json_meshes_carry_targets_and_bad_ones_are_refused() {
    let s = start(small()).await;
    let face = SampleFace::procedural(800);
    let n = face.mesh.positions.len();
    let lift: Vec<f64> = face
        .mesh
        .positions
        .iter()
        .flat_map(|p| [0.0, 0.1 * (-(p[0] * p[0]) / 4.0).exp(), 0.0])
        .collect();
    let mut mesh = flat(&face);
    mesh["morph_targets"] = json!([{"name": "lift", "positions": lift}]);
    let (st, v) = s
        .create(json!({"mesh": mesh, "features": face.features, "mouth_corners": [12, 13]}))
        .await;
    assert_eq!(st, 201, "{v}");
    assert_eq!(v["morph_targets"], json!(["lift"]));
    let id = v["id"].as_str().unwrap();
    // the clip on our own mesh document validates
    let frames: Vec<Value> = (0..5)
        .map(
            |k| json!({"displacements_3d": vec![[0.0, 0.05 * k as f64, 0.0]; face.features.len()]}),
        )
        .collect();
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/animations")))
        .json(&json!({"frames": frames, "encoding": "rig"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_valid(&r.bytes().await.unwrap(), "rig clip of a JSON mesh");
    // a target of the wrong length, and a non-finite one
    mesh["morph_targets"] = json!([{"name": "short", "positions": [0.0, 1.0, 2.0]}]);
    let (st, v) = s
        .create(json!({"mesh": mesh, "features": face.features, "mouth_corners": [12, 13]}))
        .await;
    assert_eq!(st, 422, "{v}");
    assert!(
        v["detail"].as_str().unwrap().contains("morph_targets"),
        "{v}"
    );
    let mut bad = vec![0.0f64; 3 * n];
    bad[7] = 1e308 * 10.0;
    mesh["morph_targets"] = json!([{"name": "inf", "positions": bad}]);
    let body = serde_json::to_string(
        &json!({"mesh": mesh, "features": face.features, "mouth_corners": [12, 13]}),
    )
    .unwrap()
    .replace("null", "1e999");
    let r = s
        .client
        .post(s.url("/v1/sessions"))
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .unwrap();
    assert!(r.status().is_client_error(), "{}", r.status());
}

#[tokio::test]
async fn the_sample_face_comes_as_a_rigged_glb() {
    let s = start(small()).await;
    let glb = s.get_bytes("/v1/samples/procedural/rigged.glb").await;
    assert_valid(&glb, "rigged sample");
    let pts = s.get_json("/v1/samples/procedural/points").await;
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(glb)
                .file_name("rigged.glb")
                .mime_str("model/gltf-binary")
                .unwrap(),
        )
        .text(
            "config",
            json!({"features": pts["features"], "mouth_corners": [12, 13], "reference_points": pts["reference_points"]}).to_string(),
        );
    let r = s.create_multipart(form).await;
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    let names = visage::samples::rigged::demo_names();
    assert_eq!(v["morph_targets"], json!(names));
    let id = v["id"].as_str().unwrap();
    let face = SampleFace::procedural(2000);
    for k in [0, 1, 5] {
        let d = visage::samples::rigged::demo_motion(&face, k);
        let w = weights(&s, id, &d).await;
        let w: Vec<f64> = w["weights"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert!((w[k] - 1.0).abs() < 0.05, "{}: {w:?}", names[k]);
    }
    assert_eq!(s.status("/v1/samples/nope/rigged.glb").await, 404);
}

#[tokio::test]
async fn arkits_52_names_make_an_arkit_rig() {
    let s = start(small()).await;
    let face = SampleFace::procedural(800);
    let n = face.mesh.positions.len();
    let targets: Vec<Value> = visage::output::blendshapes::ARKIT_52
        .iter()
        .enumerate()
        .map(|(k, name)| {
            let mut p = vec![0.0f64; 3 * n];
            p[3 * (k % n) + 1] = 0.1;
            json!({"name": format!("blendShape1.{name}"), "positions": p})
        })
        .collect();
    let mut mesh = flat(&face);
    mesh["morph_targets"] = json!(targets);
    let (st, v) = s
        .create(json!({"mesh": mesh, "features": face.features, "mouth_corners": [12, 13]}))
        .await;
    assert_eq!(st, 201, "{v}");
    assert_eq!(v["rig"], "arkit");
    assert_eq!(v["morph_targets"].as_array().unwrap().len(), 52);
    let w = weights(&s, v["id"].as_str().unwrap(), &vec![[0.0; 3]; 16]).await;
    assert_eq!(w["weights"].as_array().unwrap().len(), 52);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn image_tracks_answer_with_weights_too() {
    let s = start(small()).await;
    let glb = s.get_bytes("/v1/samples/procedural/rigged.glb").await;
    let reference = s.get_bytes("/v1/samples/procedural/reference.png").await;
    let pts = s.get_json("/v1/samples/procedural/points").await;
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(glb)
                .file_name("rigged.glb")
                .mime_str("model/gltf-binary")
                .unwrap(),
        )
        .part(
            "reference_image",
            reqwest::multipart::Part::bytes(reference)
                .file_name("reference.png")
                .mime_str("image/png")
                .unwrap(),
        )
        .text(
            "config",
            json!({"features": pts["features"], "mouth_corners": [12, 13], "reference_points": pts["reference_points"]}).to_string(),
        );
    let r = s.create_multipart(form).await;
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    let id = v["id"].as_str().unwrap();
    let r = s.post_track(id).await;
    let track: Value = r.json().await.unwrap();
    let track = track["id"].as_str().unwrap();
    let frame = s.get_bytes("/v1/samples/procedural/frames/40.png").await;
    let post = |accept: &'static str, q: &'static str| {
        s.client
            .post(s.url(&format!("/v1/sessions/{id}/tracks/{track}/frames{q}")))
            .header("content-type", "image/png")
            .header("accept", accept)
            .body(frame.clone())
            .send()
    };
    let r = post("application/json", "?output=weights").await.unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert!(v.get("positions").is_none(), "{v}");
    assert_eq!(v["weights"].as_array().unwrap().len(), 9);
    assert_eq!(v["frame"], 1);
    // the same frame with positions also carries the weights
    let r = post("application/json", "").await.unwrap();
    let v: Value = r.json().await.unwrap();
    assert!(v["positions"].is_array() && v["weights"].is_array());
    // binary weights: 9 little-endian f32
    let r = post("application/octet-stream", "?output=weights")
        .await
        .unwrap();
    assert_eq!(r.headers()["x-target-count"], "9");
    assert_eq!(r.bytes().await.unwrap().len(), 36);
    // the rig clip of a track
    let form = reqwest::multipart::Form::new()
        .part(
            "f0",
            reqwest::multipart::Part::bytes(frame.clone())
                .mime_str("image/png")
                .unwrap(),
        )
        .part(
            "f1",
            reqwest::multipart::Part::bytes(frame.clone())
                .mime_str("image/png")
                .unwrap(),
        );
    let r = s
        .client
        .post(s.url(&format!(
            "/v1/sessions/{id}/tracks/{track}/animation?encoding=rig"
        )))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["x-encoding"], "rig");
    assert_valid(&r.bytes().await.unwrap(), "track rig clip");
    // weights from a session without targets: 422
    let plain = s.sample().await;
    let r = s.post_track(&plain).await;
    let t: Value = r.json().await.unwrap();
    let r = s
        .client
        .post(s.url(&format!(
            "/v1/sessions/{plain}/tracks/{}/frames?output=weights",
            t["id"].as_str().unwrap()
        )))
        .header("content-type", "image/png")
        .body(frame.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
}
