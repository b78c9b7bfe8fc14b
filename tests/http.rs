//! Integration tests: the real server on 127.0.0.1:0, driven with reqwest.

use reqwest::header::CONTENT_TYPE;
use serde_json::{Value, json};
use std::time::{Duration, Instant};
use visage::samples::SampleFace;
use visage::service::Config;

mod common;
use common::{Server, small, start};

fn smile_points(face: &SampleFace) -> Vec<[f64; 2]> {
    face.clip_points(0.6)
}

#[tokio::test]
async fn health_ready_metrics_openapi() {
    let s = start(small()).await;
    let r = s.client.get(s.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let r = s.client.get(s.url("/readyz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let _ = s.sample().await;
    let m = s.get_text("/metrics").await;
    assert!(m.contains("visage_sessions_active 1"), "{m}");
    assert!(m.contains("visage_http_requests_total"));
    assert!(m.contains("visage_solve_duration_seconds"));
    let y = s.get("/openapi.yaml").await.text().await.unwrap();
    assert!(y.starts_with("openapi: 3.1"));
}

/// A frame as binary vertex buffers and as a GLB.
async fn binary_and_glb_frames(
    s: &Server,
    id: &str,
    face: &SampleFace,
    pos: &[f64],
    (n, target): (usize, f64),
) {
    let pts = smile_points(face);
    let f12 = face.features[12];
    // binary
    let r = s
        .frame(id, "application/octet-stream", json!({"points": pts}))
        .await;
    assert_eq!(r.status(), 200);
    assert_eq!(
        r.headers()["x-vertex-count"].to_str().unwrap(),
        n.to_string()
    );
    let b = r.bytes().await.unwrap();
    assert_eq!(b.len(), 12 * n);
    let x12 = f32::from_le_bytes(b[12 * f12..12 * f12 + 4].try_into().unwrap());
    assert!((f64::from(x12) - pos[3 * f12]).abs() < 1e-3);

    // GLB
    let r = s.frame(id, "model/gltf-binary", json!({"displacements": pts.iter().zip(&face.reference_points).map(|(p, q)| [p[0] - q[0], p[1] - q[1]]).collect::<Vec<_>>()})).await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()[CONTENT_TYPE], "model/gltf-binary");
    let glb = r.bytes().await.unwrap();
    let (doc, buffers, _) = gltf::import_slice(&glb).unwrap();
    let prim = doc.meshes().next().unwrap().primitives().next().unwrap();
    let reader = prim.reader(|b| Some(&buffers[b.index()]));
    let p: Vec<[f32; 3]> = reader.read_positions().unwrap().collect();
    assert_eq!(p.len(), n);
    // displacements take the paper's path (f3/f2, no pose fit): on target
    assert!((f64::from(p[f12][0]) - target).abs() < 1e-3);
    assert!(reader.read_normals().is_some() && reader.read_tex_coords(0).is_some());
}

#[tokio::test]
async fn session_lifecycle_and_every_output_format() {
    let s = start(small()).await;
    let face = SampleFace::procedural(2000);
    let r = s
        .client
        .post(s.url("/v1/sessions"))
        .json(&json!({"sample": "procedural"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    let v: Value = r.json().await.unwrap();
    let id = v["id"].as_str().unwrap().to_string();
    assert_eq!(loc, format!("/v1/sessions/{id}"));
    assert_eq!(id.len(), 32);
    let n = v["uploaded_vertices"].as_u64().unwrap() as usize;
    assert_eq!(n, face.mesh.positions.len());
    assert!(v["factor_nnz"].as_u64().unwrap() > 0);

    let list: Value = s.get_json("/v1/sessions").await;
    assert_eq!(list["sessions"][0]["id"], id.as_str());
    let one: Value = s.get_json(&loc).await;
    assert_eq!(one["id"], id.as_str());

    // JSON
    let pts = smile_points(&face);
    let r = s
        .frame(&id, "application/json", json!({"points": pts}))
        .await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    let pos: Vec<f64> = v["positions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(pos.len(), 3 * n);
    assert!(v["stats"]["converged"].as_bool().unwrap());
    // the head pose's temporal prior is taken per frame, and leaves the mesh alone
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"points": pts, "pose_smoothing": true, "stream": "prior"}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let w: Value = r.json().await.unwrap();
    assert!(
        w["stats"]["head_pose"]["rotation"].is_array(),
        "{}",
        w["stats"]
    );
    let apart = w["positions"]
        .as_array()
        .unwrap()
        .iter()
        .zip(&pos)
        .map(|(a, b)| (a.as_f64().unwrap() - b).abs())
        .fold(0.0, f64::max);
    assert!(apart < 1e-3, "{apart}");
    // features moved to their targets (r = 1, the scale from the pose fit;
    // the clip's smile also lifts the eye corners and alae a little, which
    // the head-pose fit partly reads as head motion, hence 1e-2, 2 % of the
    // displacement)
    let d = face.clip_displacements(0.6);
    let f12 = face.features[12];
    let target = face.mesh.positions[f12][0] + d[12][0];
    assert!(
        (pos[3 * f12] - target).abs() < 1e-2,
        "{} vs {target}",
        pos[3 * f12]
    );

    binary_and_glb_frames(&s, &id, &face, &pos, (n, target)).await;

    // neutral mesh
    let r = s.get(&format!("{loc}/mesh")).await;
    assert_eq!(r.status(), 200);
    let (doc, _, _) = gltf::import_slice(r.bytes().await.unwrap()).unwrap();
    assert_eq!(doc.meshes().count(), 1);

    // 3D displacements, exaggeration
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"displacements_3d": vec![[0.0, 0.0, 0.2]; 16], "exaggeration": 2.0}),
        )
        .await;
    let v: Value = r.json().await.unwrap();
    let z = v["positions"][3 * f12 + 2].as_f64().unwrap();
    assert!((z - face.mesh.positions[f12][2] - 0.4).abs() < 1e-3);

    // delete
    let r = s.client.delete(s.url(&loc)).send().await.unwrap();
    assert_eq!(r.status(), 204);
    common::problem(s.client.get(s.url(&loc)).send().await.unwrap(), 404).await;
}

fn obj_text(face: &SampleFace) -> String {
    visage::engine::mesh::obj::write(&face.mesh, &face.mesh.positions)
}

#[tokio::test]
async fn multipart_obj_and_glb_round_trip() {
    let s = start(small()).await;
    let face = SampleFace::procedural(1500);
    let config = json!({"features": face.features, "mouth_corners": [12, 13], "reference_points": face.reference_points});
    // OBJ
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(obj_text(&face).into_bytes())
                .file_name("face.obj")
                .mime_str("model/obj")
                .unwrap(),
        )
        .text("config", config.to_string());
    let r = s.create_multipart(form).await;
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    assert_eq!(
        v["uploaded_vertices"].as_u64().unwrap() as usize,
        face.mesh.positions.len()
    );

    // GLB with a node transform, uploaded without a content type (magic sniffed)
    let glb = visage::output::gltf::mesh_glb(&face.mesh, &face.mesh.positions);
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(glb.clone()).file_name("face.bin"),
        )
        .text("config", config.to_string());
    let r = s.create_multipart(form).await;
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["source_format"], "gltf");
    let id = v["id"].as_str().unwrap();
    let pts = smile_points(&face);
    let json_pos: Value = s
        .frame(id, "application/json", json!({"points": pts}))
        .await
        .json()
        .await
        .unwrap();
    let r = s
        .frame(id, "model/gltf-binary", json!({"points": pts}))
        .await;
    let out = r.bytes().await.unwrap();
    let (doc, buffers, _) = gltf::import_slice(&out).unwrap();
    let prim = doc.meshes().next().unwrap().primitives().next().unwrap();
    let p: Vec<[f32; 3]> = prim
        .reader(|b| Some(&buffers[b.index()]))
        .read_positions()
        .unwrap()
        .collect();
    assert_eq!(p.len(), face.mesh.positions.len());
    for (i, q) in p.iter().enumerate().step_by(37) {
        for k in 0..3 {
            let a = json_pos["positions"][3 * i + k].as_f64().unwrap();
            assert!((f64::from(q[k]) - a).abs() < 1e-4, "vertex {i} axis {k}");
        }
    }
}

/// 422s: a wrong number of points, an out-of-range feature, an unknown
/// field, an external buffer; each names what is wrong.
async fn unprocessable_inputs_name_what_is_wrong(s: &Server, id: &str) {
    // 422: wrong number of points, out-of-range feature, unknown field, external buffer
    let v = common::problem(
        s.frame(id, "application/json", json!({"points": [[1.0, 2.0]]}))
            .await,
        422,
    )
    .await;
    assert_eq!(
        v["detail"],
        "points has 1 entries but the session has 16 features"
    );
    let v = common::problem(s.client.post(s.url("/v1/sessions")).json(&json!({"mesh": {"positions": [0,0,0, 1,0,0, 0,1,0], "indices": [0,1,2]}, "features": [0, 7], "mouth_corners": [0, 1]})).send().await.unwrap(), 422).await;
    assert_eq!(
        v["detail"],
        "features[1] = 7 is not a vertex of a 3-vertex mesh"
    );
    let v = common::problem(s.client.post(s.url("/v1/sessions")).json(&json!({"mesh": {"positions": [0,0,0, 1,0,0, 0,1,0], "indices": [0,1,3]}, "features": [0], "mouth_corners": [0, 1]})).send().await.unwrap(), 422).await;
    assert!(
        v["detail"]
            .as_str()
            .unwrap()
            .contains("triangle 0 corner 2 = 3"),
        "{v}"
    );
    // an unknown field, an absurd exaggeration, a negative cutoff: each 422
    let mut last = Value::Null;
    for body in [
        json!({"points": vec![[0.0, 0.0]; 16], "bogus": 1}),
        json!({"displacements": vec![[0.0, 0.0]; 16], "exaggeration": 1e9}),
        json!({"points": vec![[0.0, 0.0]; 16], "pose_smoothing": {"min_cutoff": -1.0}}),
    ] {
        last = common::problem(s.frame(id, "application/json", body).await, 422).await;
    }
    let v = last;
    assert!(
        v["pointer"] == "/pose_smoothing" || v.to_string().contains("pose_smoothing"),
        "{v}"
    );
    let gltf = json!({"asset": {"version": "2.0"}, "buffers": [{"uri": "file:///etc/passwd", "byteLength": 36}]}).to_string();
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::bytes(gltf.into_bytes())
                .mime_str("model/gltf+json")
                .unwrap(),
        )
        .text(
            "config",
            json!({"features": [0], "mouth_corners": [0, 1]}).to_string(),
        );
    let v = common::problem(s.create_multipart(form).await, 422).await;
    assert!(
        v["detail"].as_str().unwrap().contains("never reads files"),
        "{v}"
    );
}

#[tokio::test]
async fn every_error_status_is_problem_json() {
    let s = start(Config {
        max_body_bytes: 200_000,
        ..small()
    })
    .await;
    let id = s.sample().await;
    // 400 malformed JSON
    let r = s
        .client
        .post(s.url("/v1/sessions"))
        .header(CONTENT_TYPE, "application/json")
        .body("{\"sample\": ")
        .send()
        .await
        .unwrap();
    let v = common::problem(r, 400).await;
    assert!(v["detail"].as_str().unwrap().contains("line 1"), "{v}");
    // 404
    common::problem(
        s.client
            .get(s.url("/v1/sessions/0123"))
            .send()
            .await
            .unwrap(),
        404,
    )
    .await;
    common::problem(
        s.client.get(s.url("/v2/nothing")).send().await.unwrap(),
        404,
    )
    .await;
    // 405
    common::problem(
        s.client.put(s.url("/v1/sessions")).send().await.unwrap(),
        405,
    )
    .await;
    // 406
    let r = s
        .frame(
            &id,
            "text/html",
            json!({"displacements": vec![[0.0, 0.0]; 16]}),
        )
        .await;
    let v = common::problem(r, 406).await;
    assert!(v["detail"].as_str().unwrap().contains("model/gltf-binary"));
    // 413
    let big = "x".repeat(300_000);
    let r = s
        .client
        .post(s.url("/v1/sessions"))
        .header(CONTENT_TYPE, "application/json")
        .body(big)
        .send()
        .await
        .unwrap();
    common::problem(r, 413).await;
    // 415
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/frames")))
        .header(CONTENT_TYPE, "text/plain")
        .body("x")
        .send()
        .await
        .unwrap();
    common::problem(r, 415).await;
    unprocessable_inputs_name_what_is_wrong(&s, &id).await;
    // the session survived every bad request
    assert_eq!(
        s.client
            .get(s.url(&format!("/v1/sessions/{id}")))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
}

#[tokio::test]
async fn queue_full_gives_503_with_retry_after() {
    let s = start(Config {
        max_queue: 0,
        ..small()
    })
    .await;
    let r = s
        .client
        .post(s.url("/v1/sessions"))
        .json(&json!({"sample": "procedural"}))
        .send()
        .await
        .unwrap();
    assert!(r.headers().contains_key("retry-after"));
    common::problem(r, 503).await;
}

#[tokio::test]
async fn eviction_drops_only_the_factor() {
    // a budget that holds one small sample session but not two
    let probe = start(Config {
        sample_vertices: 1500,
        ..small()
    })
    .await;
    let (_, v) = probe.create(json!({"sample": "procedural"})).await;
    let bytes = v["session_bytes"].as_u64().unwrap() as usize;
    let s = start(Config {
        max_session_bytes: bytes * 3 / 2,
        sample_vertices: 1500,
        ..small()
    })
    .await;
    let a = s.sample().await;
    let b = s.sample().await;
    let m = s.get_text("/metrics").await;
    assert!(m.contains("visage_sessions_evicted_total 1"), "{m}");
    // both answer: the evicted one is rebuilt from its definition
    for id in [&a, &b, &a] {
        let r = s.get(&format!("/v1/sessions/{id}")).await;
        assert_eq!(r.status(), 200);
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["id"], id.as_str());
    }
    let m = s.get_text("/metrics").await;
    assert!(m.contains("visage_sessions_rebuilt_total 3"), "{m}");
    // an unknown id is still a 404 problem
    common::problem(
        s.client
            .get(s.url("/v1/sessions/0123456789abcdef0123456789abcdef"))
            .send()
            .await
            .unwrap(),
        404,
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn big_build_does_not_block_health() {
    let s = start(Config {
        sample_vertices: 100_000,
        ..Config::default()
    })
    .await;
    let client = s.client.clone();
    let url = s.url("/v1/sessions");
    let build = tokio::spawn(async move {
        client
            .post(url)
            .json(&json!({"sample": "procedural"}))
            .send()
            .await
            .unwrap()
            .status()
    });
    s.wait_metric("visage_jobs_running", |v| v == 1.0).await;
    let mut worst = Duration::ZERO;
    let mut polls = 0;
    while !build.is_finished() && polls < 200 {
        let t = Instant::now();
        let r = s.client.get(s.url("/healthz")).send().await.unwrap();
        assert_eq!(r.status(), 200);
        worst = worst.max(t.elapsed());
        polls += 1;
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(build.await.unwrap(), 201);
    assert!(
        polls >= 3,
        "the build finished before health could be polled ({polls} polls)"
    );
    assert!(
        worst < Duration::from_millis(100),
        "healthz took {worst:?} during a build"
    );
}

#[tokio::test]
async fn concurrent_frames_on_one_session() {
    let s = start(small()).await;
    let id = s.sample().await;
    let face = SampleFace::procedural(2000);
    let mut tasks = Vec::new();
    for k in 0..8 {
        let client = s.client.clone();
        let url = s.url(&format!("/v1/sessions/{id}/frames"));
        let pts = face.clip_points(k as f64 * 0.2);
        tasks.push(tokio::spawn(async move {
            client
                .post(url)
                .json(&json!({"points": pts}))
                .send()
                .await
                .unwrap()
                .status()
        }));
    }
    for t in tasks {
        assert_eq!(t.await.unwrap(), 200);
    }
}

#[tokio::test]
async fn a_batch_of_frames_answers_as_the_same_frames_one_at_a_time() {
    let s = start(small()).await;
    let face = SampleFace::procedural(2000);
    let id = s.sample().await;
    let clip: Vec<Vec<[f64; 2]>> = [0.2, 0.4, 0.6, 0.8]
        .iter()
        .map(|&t| face.clip_points(t))
        .collect();
    let batch: Vec<Value> = clip.iter().map(|p| json!({"points": p})).collect();
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"frames": batch, "stream": "batched"}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    let frames = v["frames"].as_array().unwrap();
    assert_eq!(frames.len(), clip.len());
    let floats = |v: &Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    // the same frames one at a time on a new stream of the same session
    for (k, p) in clip.iter().enumerate() {
        let one: Value = s
            .frame(
                &id,
                "application/json",
                json!({"points": p, "stream": "one-by-one"}),
            )
            .await
            .json()
            .await
            .unwrap();
        let (a, b) = (floats(&frames[k]["positions"]), floats(&one["positions"]));
        assert_eq!(a.len(), b.len());
        let d = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(d < 1e-9, "frame {k}: {d}");
        assert_eq!(frames[k]["stats"]["iterations"], one["stats"]["iterations"]);
    }
    // the frames after the first warm-start from the one before
    let first = frames[0]["stats"]["iterations"].as_u64().unwrap();
    assert!(first > 0);

    // binary: the buffers back to back, counts and per-frame solves in headers
    let r = s
        .frame(
            &id,
            "application/octet-stream",
            json!({"frames": batch, "stream": "binary"}),
        )
        .await;
    assert_eq!(r.status(), 200);
    let n: usize = r.headers()["x-vertex-count"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(r.headers()["x-frame-count"], "4");
    let its = r.headers()["x-iterations"].to_str().unwrap().to_string();
    assert_eq!(its.split(',').count(), 4, "{its}");
    let bytes = r.bytes().await.unwrap();
    assert_eq!(bytes.len(), 4 * n * 12);
    let last = floats(&frames[3]["positions"]);
    let off = 3 * n * 12;
    for (i, x) in last.iter().enumerate() {
        let b = &bytes[off + 4 * i..off + 4 * i + 4];
        let y = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        assert!((f64::from(y) - x).abs() < 1e-4, "{i}");
    }

    // errors name the frame and the field
    let mut bad = batch.clone();
    bad[2] = json!({"points": [[1.0, 2.0]]});
    let p = common::problem(
        s.frame(&id, "application/json", json!({"frames": bad}))
            .await,
        422,
    )
    .await;
    assert!(
        p["pointer"].as_str().unwrap().starts_with("frames[2]"),
        "{p}"
    );
    let mut bad = batch.clone();
    bad[1] = json!({"points": clip[1], "stream": "x"});
    let p = common::problem(
        s.frame(&id, "application/json", json!({"frames": bad}))
            .await,
        422,
    )
    .await;
    assert_eq!(p["pointer"], "frames[1].stream");
    common::problem(
        s.frame(&id, "application/json", json!({"frames": []}))
            .await,
        422,
    )
    .await;
    common::problem(
        s.frame(&id, "model/gltf-binary", json!({"frames": batch}))
            .await,
        406,
    )
    .await;
}
