//! Hostile input that used to take the process down or wedge it: a tiny GLB
//! declaring billions of indices, and requests dropped while they wait for
//! a CPU slot.

mod common;
use common::{small, start};

use serde_json::json;
use std::time::{Duration, Instant};
use visage::service::Config;

/// A GLB: one triangle, and an indices accessor that is sparse, has no
/// buffer view and declares `count` indices.
fn glb_with_index_count(count: u64) -> Vec<u8> {
    let mut bin: Vec<u8> = Vec::new();
    for p in [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] {
        for x in p {
            bin.extend_from_slice(&x.to_le_bytes());
        }
    }
    bin.extend_from_slice(&0u32.to_le_bytes()); // sparse index
    bin.extend_from_slice(&1u32.to_le_bytes()); // sparse value
    let doc = json!({
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "buffers": [{"byteLength": bin.len()}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 4},
            {"buffer": 0, "byteOffset": 40, "byteLength": 4}
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
             "min": [0.0, 0.0, 0.0], "max": [1.0, 1.0, 0.0]},
            {"componentType": 5125, "count": count, "type": "SCALAR",
             "sparse": {"count": 1, "indices": {"bufferView": 1, "componentType": 5125},
                        "values": {"bufferView": 2}}}
        ]
    });
    let mut json = doc.to_string().into_bytes();
    while !json.len().is_multiple_of(4) {
        json.push(b' ');
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin);
    out
}

#[tokio::test]
async fn a_tiny_glb_declaring_billions_of_indices_is_refused_fast() {
    let s = common::start(common::small()).await;
    for count in [3_000_000_000u64, 1 << 30, u64::from(u32::MAX)] {
        let glb = glb_with_index_count(count);
        assert!(glb.len() < 1024);
        let t = Instant::now();
        let form = reqwest::multipart::Form::new()
            .part(
                "mesh",
                reqwest::multipart::Part::bytes(glb)
                    .mime_str("model/gltf-binary")
                    .unwrap(),
            )
            .text(
                "config",
                json!({"features": [0], "mouth_corners": [0, 1]}).to_string(),
            );
        let r = s.create_multipart(form).await;
        let status = r.status().as_u16();
        let ct = r.headers()["content-type"].to_str().unwrap().to_string();
        let body: serde_json::Value = r.json().await.unwrap();
        assert!(
            (400..500).contains(&status),
            "count {count}: {status} {body}"
        );
        assert_eq!(ct, "application/problem+json");
        assert!(
            t.elapsed() < Duration::from_secs(2),
            "took {:?}",
            t.elapsed()
        );
    }
    // the server is still there
    let r = s.client.get(s.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
}

/// Requests that give up while they wait for a slot must give their place
/// in the queue back; otherwise the queue fills with ghosts and every job
/// route answers 503 for ever.
#[tokio::test]
async fn dropped_waiting_requests_do_not_wedge_the_queue() {
    let s = common::start(Config {
        sample_vertices: 60_000,
        max_concurrent_solves: 1,
        max_queue: 4,
        ..Config::default()
    })
    .await;
    for _round in 0..2 {
        // a slow job holds the only slot
        let client = s.client.clone();
        let url = s.url("/v1/sessions");
        let slow = tokio::spawn(async move {
            client
                .post(url)
                .json(&json!({"sample": "procedural"}))
                .send()
                .await
                .map(|r| r.status().as_u16())
        });
        s.wait_metric("visage_jobs_running", |v| v == 1.0).await;
        // impatient clients: they queue, then give up (dropped once all
        // four are counted as waiting)
        let mut waiters = Vec::new();
        for _ in 0..4 {
            let client = s.client.clone();
            let url = s.url("/v1/sessions");
            waiters.push(tokio::spawn(async move {
                let _ = client
                    .post(url)
                    .json(&json!({"sample": "procedural"}))
                    .send()
                    .await;
            }));
        }
        s.wait_metric("visage_jobs_waiting", |v| v == 4.0).await;
        for w in &waiters {
            w.abort();
        }
        s.wait_metric("visage_jobs_waiting", |v| v == 0.0).await;
        assert_eq!(slow.await.unwrap().unwrap(), 201);
    }
    // 8 waiters were dropped over two rounds, twice the queue bound: a
    // patient request is still served
    let r = s
        .client
        .post(s.url("/v1/sessions"))
        .json(&json!({"sample": "procedural"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap_or_default());
}

/// The output limit holds for the encoded size in every format, checked
/// before any frame is solved.
#[tokio::test]
async fn clip_output_limit_covers_json_and_the_working_set() {
    let s = common::start(Config {
        sample_vertices: 2000,
        max_output_bytes: 1 << 20,
        ..Config::default()
    })
    .await;
    let id = s.sample().await;
    let n = s.get_json(&format!("/v1/sessions/{id}")).await["uploaded_vertices"]
        .as_u64()
        .unwrap() as usize;
    let frame = json!({"displacements_3d": vec![[0.0, 0.0, 0.01]; 16]});
    // JSON: about 72 bytes a vertex a frame
    let frames = (1 << 20) / (72 * n) + 1;
    let body = json!({"frames": vec![frame.clone(); frames]});
    let post = |accept: &'static str, body: serde_json::Value| {
        s.client
            .post(s.url(&format!("/v1/sessions/{id}/animations")))
            .header("accept", accept)
            .json(&body)
            .send()
    };
    let r = post("application/json", body.clone()).await.unwrap();
    assert_eq!(r.status(), 413, "{}", r.text().await.unwrap_or_default());
    // the same frames as binary fit
    let r = post("application/octet-stream", body).await.unwrap();
    assert_eq!(r.status(), 200);
    // GLB: the solved positions themselves (24 bytes a vertex a frame)
    let frames = (1 << 20) / (24 * n) + 1;
    let r = post("model/gltf-binary", json!({"frames": vec![frame; frames]}))
        .await
        .unwrap();
    assert_eq!(r.status(), 413);
}

#[tokio::test]
async fn a_mesh_without_a_usable_triangle_is_refused() {
    let s = common::start(common::small()).await;
    // three collinear vertices, two triangles of zero area
    let (status, v) = s
        .create(json!({
            "mesh": {"positions": [0, 0, 0, 1, 0, 0, 2, 0, 0, 3, 0, 0], "indices": [0, 1, 2, 1, 2, 3]},
            "features": [0], "mouth_corners": [0, 1], "anchors": []
        }))
        .await;
    assert_eq!(status, 422, "{v}");
    assert!(
        v["detail"].as_str().unwrap().contains("no usable triangle"),
        "{v}"
    );
}

#[tokio::test]
async fn client_chosen_methods_are_not_metric_labels() {
    let s = common::start(common::small()).await;
    let m = reqwest::Method::from_bytes(b"BREW").unwrap();
    let r = s.client.request(m, s.url("/healthz")).send().await.unwrap();
    assert!(r.status().is_client_error());
    let text = s.get_text("/metrics").await;
    assert!(!text.contains("BREW"));
    assert!(text.contains("method=\"other\""), "{text}");
}

/// The real accept loop (`serve_listener`), with a shutdown trigger.
async fn start_real(
    config: Config,
) -> (
    String,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<()>,
) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let state = visage::service::Shared::new(config);
    let task = tokio::spawn(async move {
        visage::service::serve_listener(listener, state, async {
            let _ = rx.await;
        })
        .await
        .unwrap();
    });
    (format!("http://{addr}"), tx, task)
}

#[tokio::test]
async fn slow_headers_are_cut_off() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (base, _tx, _task) = start_real(Config {
        header_timeout_secs: 1,
        ..common::small()
    })
    .await;
    let addr = base.trim_start_matches("http://").to_string();
    let mut c = tokio::net::TcpStream::connect(&addr).await.unwrap();
    c.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    let t = Instant::now();
    let mut buf = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(5), c.read_to_end(&mut buf)).await;
    assert!(read.is_ok(), "the connection was still open after 5 s");
    assert!(t.elapsed() < Duration::from_secs(4), "{:?}", t.elapsed());
    // and the server still answers others
    let r = reqwest::get(format!("{base}/healthz")).await.unwrap();
    assert_eq!(r.status(), 200);
}

#[tokio::test]
async fn sigterm_drains_with_readyz_503_then_exits() {
    let (base, tx, task) = start_real(Config {
        drain_secs: 1,
        shutdown_grace_secs: 2,
        ..common::small()
    })
    .await;
    let client = reqwest::Client::new();
    assert_eq!(
        client
            .get(format!("{base}/readyz"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    tx.send(()).unwrap();
    // the drain starts when the signal is handled: poll until it shows
    let mut seen = None;
    for _ in 0..500 {
        let r = client.get(format!("{base}/readyz")).send().await.unwrap();
        if r.status() == 503 {
            seen = Some(r.status());
            break;
        }
        tokio::task::yield_now().await;
    }
    assert_eq!(
        seen.map(|s| s.as_u16()),
        Some(503),
        "readyz during the drain"
    );
    let t = Instant::now();
    tokio::time::timeout(Duration::from_secs(6), task)
        .await
        .expect("the server exits after drain and grace")
        .unwrap();
    assert!(t.elapsed() < Duration::from_secs(5));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_factor_over_the_budget_is_refused_before_the_numeric_work() {
    let s = start(Config {
        max_session_bytes: 300_000,
        ..small()
    })
    .await;
    let t = Instant::now();
    let (st, v) = s
        .create(json!({"sample": "procedural", "vertices": 20_000}))
        .await;
    assert_eq!(st, 413, "{v}");
    assert!(
        v["detail"].as_str().unwrap().contains("symbolic analysis"),
        "{v}"
    );
    assert!(t.elapsed() < Duration::from_secs(20));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tracks_and_their_pyramids_count_against_the_budget() {
    let s = start(small()).await;
    let id = s.sample().await;
    let base = s.metric("visage_session_bytes").await;
    let mut tracks = Vec::new();
    for _ in 0..4 {
        let r = s.post_track(&id).await;
        assert_eq!(r.status(), 201);
        let v: serde_json::Value = r.json().await.unwrap();
        tracks.push(v["id"].as_str().unwrap().to_string());
    }
    let with = s.metric("visage_session_bytes").await;
    // a 640×480 pyramid: image and two derivatives, f32, about 4/3 of the base
    let pyramid = 640.0 * 480.0 * 12.0;
    assert!(with - base >= 4.0 * pyramid, "{base} → {with}");
    for t in &tracks {
        let r = s
            .client
            .delete(s.url(&format!("/v1/sessions/{id}/tracks/{t}")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 204);
    }
    let after = s.metric("visage_session_bytes").await;
    assert!((after - base).abs() < pyramid, "{base} → {after}");

    // a budget with room for the session and two tracks: the third is refused
    let s = start(Config {
        max_session_bytes: base as usize + (2.5 * pyramid * 1.34) as usize,
        ..small()
    })
    .await;
    let id = s.sample().await;
    let mut codes = Vec::new();
    for _ in 0..3 {
        let r = s.post_track(&id).await;
        codes.push(r.status().as_u16());
    }
    assert_eq!(codes, [201, 201, 413]);
}

/// The timed-out clip's face: 2,000 vertices take tens of seconds for its
/// 4000 frames in a debug build, but under a second in a release build.
const CLIP_FACE_VERTICES: usize = if cfg!(debug_assertions) { 2000 } else { 8000 };

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_timed_out_clip_stops_and_frees_its_cpu_slot() {
    let s = start(Config {
        request_timeout_secs: 1,
        max_concurrent_solves: 1,
        max_animation_frames: 5000,
        // a face big enough that the clip outlasts the deadline in a
        // release build too, small enough that a debug build makes the
        // session within it
        sample_vertices: CLIP_FACE_VERTICES,
        max_output_bytes: 1 << 30,
        ..small()
    })
    .await;
    let id = s.sample().await;
    let face = visage::samples::SampleFace::procedural(CLIP_FACE_VERTICES);
    // 4000 different frames: seconds of solving in either build
    let frames: Vec<serde_json::Value> = (0..4000)
        .map(|k| json!({"points": face.clip_points(k as f64 * 0.013 % 4.0)}))
        .collect();
    let t = Instant::now();
    let r = s
        .client
        .post(s.url(&format!("/v1/sessions/{id}/animations")))
        .header("accept", "application/octet-stream")
        .json(&json!({"frames": frames}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 408);
    // the only CPU slot is free again soon: the clip stopped at the deadline
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"points": face.clip_points(0.5)}),
        )
        .await;
    assert_eq!(r.status(), 200);
    assert!(
        t.elapsed() < Duration::from_secs(6),
        "the frame waited {:?} behind the abandoned clip",
        t.elapsed()
    );
}

/// The error importing a glTF document (the import must fail).
fn gltf_error(json: &[u8]) -> visage::engine::mesh::MeshError {
    visage::engine::mesh::import(
        json,
        visage::engine::mesh::MeshFormat::Gltf,
        &Default::default(),
        None,
    )
    .unwrap_err()
}

/// Found by the gltf fuzz target: a primitive naming an accessor that does
/// not exist made gltf-json's validation panic.
#[test]
fn a_gltf_naming_a_missing_accessor_is_a_parse_error() {
    let json =
        r#"{"asset":{"version":"2.0"},"meshes":[{"primitives":[{"attributes":{"POSITION":0}}]}]}"#;
    let err = gltf_error(json.as_bytes());
    assert!(
        err.to_string().contains("not one of the 0 accessors"),
        "{err}"
    );
}

/// Found by the gltf fuzz target: float indices reached an `unreachable!`
/// in gltf's index reader.
#[test]
fn a_gltf_with_float_indices_is_a_parse_error() {
    let json = r#"{"asset":{"version":"2.0"},"buffers":[{"byteLength":48,"uri":"data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAAAAAAAAAAgD8AAABA"}],"bufferViews":[{"buffer":0,"byteLength":36},{"buffer":0,"byteOffset":36,"byteLength":12}],"accessors":[{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]},{"bufferView":1,"componentType":5126,"count":3,"type":"SCALAR"}],"meshes":[{"primitives":[{"attributes":{"POSITION":0},"indices":1}]}]}"#;
    let err = gltf_error(json.as_bytes());
    assert!(
        err.to_string().contains("indices are SCALAR unsigned"),
        "{err}"
    );
}

/// Found by the gltf fuzz target: an image with a bufferView and no
/// mimeType (or with neither a uri nor a bufferView) reached an `unwrap`
/// in gltf's `Image::source`.
#[test]
fn a_gltf_image_without_mime_type_is_a_parse_error() {
    for image in [r#"{"bufferView":0}"#, r#"{}"#] {
        let json = format!(
            r#"{{"asset":{{"version":"2.0"}},"buffers":[{{"byteLength":4,"uri":"data:application/octet-stream;base64,AAAAAA=="}}],"bufferViews":[{{"buffer":0,"byteLength":4}}],"images":[{image}]}}"#
        );
        let err = gltf_error(json.as_bytes());
        assert!(
            err.to_string().contains("images[0] needs"),
            "{image}: {err}"
        );
    }
}

/// A POST refused before its body is read (an unknown track, before a
/// 1 MB image) says `connection: close`, so a keep-alive client never sends
/// its next request into the closing connection: every next request on the
/// same client answers.
#[tokio::test]
async fn an_early_refusal_closes_the_connection_and_the_client_carries_on() {
    let server = start(small()).await;
    let id = server.sample().await;
    let body = vec![0u8; 1 << 20];
    for round in 0..30 {
        let r = server
            .client
            .post(server.url(&format!("/v1/sessions/{id}/tracks/nope/frames")))
            .header("content-type", "image/png")
            .body(body.clone())
            .send()
            .await
            .unwrap_or_else(|e| panic!("round {round}: the refused request failed: {e}"));
        assert_eq!(r.status(), 404);
        assert_eq!(
            r.headers().get("connection").and_then(|v| v.to_str().ok()),
            Some("close")
        );
        let _ = r.bytes().await;
        let next = server
            .client
            .get(server.url(&format!("/v1/sessions/{id}")))
            .send()
            .await
            .unwrap_or_else(|e| panic!("round {round}: the next request failed: {e}"));
        assert_eq!(next.status(), 200);
    }
}

/// A glTF triangle with `targets` morph targets, each `count` entries
/// long (3 is right; the bytes hold 3 deltas).
fn gltf_with_targets(targets: usize, count: u64) -> Vec<u8> {
    use base64::Engine as _;
    let mut bin: Vec<u8> = Vec::new();
    for x in [0.0f32, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0] {
        bin.extend_from_slice(&x.to_le_bytes());
    }
    for x in [0.0f32, 0.0, 0.1, 0.0, 0.0, 0.1, 0.0, 0.0, 0.1] {
        bin.extend_from_slice(&x.to_le_bytes());
    }
    let uri = format!(
        "data:application/octet-stream;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(&bin)
    );
    let t: Vec<serde_json::Value> = (0..targets).map(|_| json!({"POSITION": 1})).collect();
    json!({
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": bin.len(), "uri": uri}],
        "bufferViews": [{"buffer": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 36}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5126, "count": count, "type": "VEC3", "min": [0, 0, 0.1], "max": [0, 0, 0.1]}
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "targets": t}],
                    "extras": {"targetNames": ["lift"]}}]
    })
    .to_string()
    .into_bytes()
}

#[test]
fn morph_targets_are_read_and_their_bad_forms_refused() {
    let ok = visage::engine::mesh::import(
        &gltf_with_targets(1, 3),
        visage::engine::mesh::MeshFormat::Gltf,
        &Default::default(),
        None,
    )
    .unwrap();
    let t = &ok.mesh.morph_targets;
    assert_eq!(t.len(), 1);
    assert_eq!(t[0].name, "lift");
    assert_eq!(t[0].deltas[2], [0.0, 0.0, 0.1]);
    // a target with the wrong count
    let err = gltf_error(&gltf_with_targets(1, 2));
    assert!(
        err.to_string()
            .contains("has 2 entries but the primitive has 3"),
        "{err}"
    );
    // more targets than the limit: refused before any is read
    let err = gltf_error(&gltf_with_targets(257, 3));
    assert!(
        matches!(
            err,
            visage::engine::mesh::MeshError::TooLarge {
                what: "morph targets",
                ..
            }
        ),
        "{err}"
    );
}

#[tokio::test]
async fn too_many_json_targets_are_413_and_the_server_carries_on() {
    let s = start(small()).await;
    let one = json!({"name": "t", "positions": [0.0, 0.0, 0.1, 0.0, 0.0, 0.1, 0.0, 0.0, 0.1]});
    let mesh = json!({"positions": [0, 0, 0, 1, 0, 0, 0, 1, 0], "indices": [0, 1, 2],
                      "morph_targets": vec![one; 257]});
    let (status, v) = s
        .create(json!({"mesh": mesh, "features": [0], "mouth_corners": [0, 0]}))
        .await;
    assert_eq!(status, 413, "{v}");
    assert!(
        v["detail"].as_str().unwrap().contains("morph targets"),
        "{v}"
    );
    assert_eq!(s.status("/healthz").await, 200);
}
