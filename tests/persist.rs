//! Sessions survive restarts: definitions in a `file://` store, rebuilt on
//! first use with the same id and the same answers; a process killed during
//! a create leaves nothing half-written; a full store answers 507; a
//! corrupt entry is a 404 with a detail and a metric; an evicted factor is
//! rebuilt from its definition.

use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{Server, free_port, max_diff, small, start};

fn store_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("visage-persist-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// The real binary on `port` with its store in `dir`.
fn spawn(dir: &Path, port: u16) -> Child {
    Command::new(env!("CARGO_BIN_EXE_visage"))
        .env("VISAGE_ADDR", format!("127.0.0.1:{port}"))
        .env("VISAGE_STORE", format!("file://{}", dir.display()))
        .env("VISAGE_SAMPLE_VERTICES", "2000")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("the visage binary")
}

async fn wait_ready(port: u16) -> Server {
    let s = Server {
        base: format!("http://127.0.0.1:{port}"),
        client: reqwest::Client::new(),
    };
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(30) {
        if let Ok(r) = s.client.get(s.url("/healthz")).send().await
            && r.status() == 200
        {
            return s;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("the server did not start");
}

async fn positions(s: &Server, id: &str, body: &Value) -> (Vec<f64>, f64) {
    let r = s.frame(id, "application/json", body.clone()).await;
    assert_eq!(r.status(), 200, "frame on {id}");
    let v: Value = r.json().await.unwrap();
    let p = v["positions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    (p, 0.0)
}

fn obj_of(face: &visage::samples::SampleFace) -> String {
    let mut s = String::new();
    for p in &face.mesh.positions {
        s.push_str(&format!("v {} {} {}\n", p[0], p[1], p[2]));
    }
    for t in &face.mesh.triangles {
        s.push_str(&format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1));
    }
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_survive_a_restart_of_the_process_with_the_same_answers() {
    let dir = store_dir("restart");
    let port = free_port();
    let mut child = spawn(&dir, port);
    let s = wait_ready(port).await;
    let face = visage::samples::SampleFace::procedural(2000);
    let (st, a) = s.create(json!({"sample": "procedural"})).await;
    assert_eq!(st, 201, "{a}");
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::text(obj_of(&face))
                .file_name("face.obj")
                .mime_str("model/obj")
                .unwrap(),
        )
        .text(
            "config",
            json!({"features": face.features, "mouth_corners": [12, 13], "reference_points": face.reference_points}).to_string(),
        );
    let r = s.create_multipart(form).await;
    assert_eq!(r.status(), 201);
    let b: Value = r.json().await.unwrap();
    let ids = [
        a["id"].as_str().unwrap().to_string(),
        b["id"].as_str().unwrap().to_string(),
    ];
    let frame = json!({"points": face.clip_points(0.9)});
    let mut before = Vec::new();
    for id in &ids {
        before.push(positions(&s, id, &frame).await.0);
    }
    let tolerance = a["tolerance"].as_f64().unwrap();
    child.kill().unwrap();
    child.wait().unwrap();

    let mut child = spawn(&dir, port);
    let s = wait_ready(port).await;
    let list = s.get_json("/v1/sessions").await;
    let mut stored: Vec<String> = list["stored"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_str().unwrap().to_string())
        .collect();
    stored.sort();
    let mut want = ids.to_vec();
    want.sort();
    assert_eq!(stored, want, "{list}");
    for (id, b) in ids.iter().zip(&before) {
        let summary = s.get_json(&format!("/v1/sessions/{id}")).await;
        assert_eq!(summary["id"], id.as_str());
        let (after, _) = positions(&s, id, &frame).await;
        let d = max_diff(&after, b);
        assert!(
            d <= 2.0 * tolerance,
            "{id}: {d} after the restart, tolerance {tolerance}"
        );
    }
    let metrics = s.get_text("/metrics").await;
    assert!(
        metrics.contains("visage_sessions_rebuilt_total 2"),
        "{metrics}"
    );
    // DELETE removes the definition: gone after the next restart too
    let r = s
        .client
        .delete(s.url(&format!("/v1/sessions/{}", ids[0])))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    child.kill().unwrap();
    child.wait().unwrap();
    let mut child = spawn(&dir, port);
    let s = wait_ready(port).await;
    assert_eq!(s.status(&format!("/v1/sessions/{}", ids[0])).await, 404);
    assert_eq!(s.status(&format!("/v1/sessions/{}", ids[1])).await, 200);
    child.kill().unwrap();
    child.wait().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_create_killed_midway_leaves_nothing_half_written() {
    let dir = store_dir("kill");
    let port = free_port();
    let mut child = spawn(&dir, port);
    let s = wait_ready(port).await;
    // a big build, killed while it runs
    let client = s.client.clone();
    let url = s.url("/v1/sessions");
    let pending = tokio::spawn(async move {
        client
            .post(url)
            .json(&json!({"sample": "procedural", "vertices": 150_000}))
            .send()
            .await
    });
    s.wait_metric("visage_jobs_running", |v| v == 1.0).await;
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        pending.await.unwrap().is_err(),
        "the create cannot have finished"
    );
    // and what a kill during the write itself leaves: a temporary file
    std::fs::write(
        dir.join(".0123456789abcdef0123456789abcdef.x.tmp"),
        b"visage-defin",
    )
    .unwrap();
    let mut child = spawn(&dir, port);
    let s = wait_ready(port).await;
    let list = s.get_json("/v1/sessions").await;
    assert_eq!(list["stored"], json!([]), "{list}");
    assert_eq!(list["sessions"], json!([]));
    let left: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
    assert!(left.is_empty(), "left in the store: {left:?}");
    assert_eq!(
        s.status("/v1/sessions/0123456789abcdef0123456789abcdef")
            .await,
        404
    );
    child.kill().unwrap();
    child.wait().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn corrupt_entries_full_stores_and_evicted_factors() {
    let dir = store_dir("limits");
    let url = format!("file://{}", dir.display());
    let s = start(visage::service::Config {
        store: url.clone(),
        store_max_bytes: 4000,
        // room for one 2000-vertex session's factor, not two
        max_session_bytes: 10 << 20,
        ..small()
    })
    .await;
    let (st, a) = s.create(json!({"sample": "procedural"})).await;
    assert_eq!(st, 201, "{a}");
    let id = a["id"].as_str().unwrap().to_string();
    // a mesh upload does not fit in 4000 bytes of store: 507, nothing lost
    let face = visage::samples::SampleFace::procedural(600);
    let form = reqwest::multipart::Form::new()
        .part(
            "mesh",
            reqwest::multipart::Part::text(obj_of(&face))
                .file_name("f.obj")
                .mime_str("model/obj")
                .unwrap(),
        )
        .text(
            "config",
            json!({"features": face.features, "mouth_corners": [12, 13]}).to_string(),
        );
    let r = s.create_multipart(form).await;
    assert_eq!(r.status(), 507);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: Value = r.json().await.unwrap();
    assert!(
        p["detail"]
            .as_str()
            .unwrap()
            .contains("VISAGE_STORE_MAX_BYTES"),
        "{p}"
    );
    assert_eq!(s.status(&format!("/v1/sessions/{id}")).await, 200);

    // an evicted factor comes back from its definition
    let (st, b) = s
        .create(json!({"sample": "procedural", "vertices": 1500}))
        .await;
    assert_eq!(st, 201, "{b}");
    let m = s.get_text("/metrics").await;
    assert!(m.contains("visage_sessions_evicted_total 1"), "{m}");
    let pts = json!({"points": visage::samples::SampleFace::procedural(2000).clip_points(0.5)});
    let r = s.frame(&id, "application/json", pts).await;
    assert_eq!(r.status(), 200, "the evicted session answers");
    let m = s.get_text("/metrics").await;
    assert!(m.contains("visage_sessions_rebuilt_total 1"), "{m}");

    // a corrupted definition: 404 with a detail, counted; the server lives on
    let file = dir.join(format!("{id}.def"));
    let mut bytes = std::fs::read(&file).unwrap();
    let n = bytes.len();
    bytes.truncate(n - 3);
    std::fs::write(&file, bytes).unwrap();
    let s2 = start(visage::service::Config {
        store: url,
        ..small()
    })
    .await;
    let r = s2.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(r.status(), 404);
    let p: Value = r.json().await.unwrap();
    assert!(
        p["detail"].as_str().unwrap().contains("cannot be restored"),
        "{p}"
    );
    let m = s2.get_text("/metrics").await;
    assert!(m.contains("visage_store_corrupt_total 1"), "{m}");
    let r = s2.client.get(s2.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let _ = std::fs::remove_dir_all(&dir);
}
