//! Shared helpers of the integration tests: the real server on
//! 127.0.0.1:0 and a reqwest client.
#![allow(dead_code)]

use reqwest::header::ACCEPT;
use serde_json::{Value, json};
use visage::service::{Config, Shared, app};

pub(crate) struct Server {
    pub base: String,
    pub client: reqwest::Client,
}

pub(crate) async fn start(config: Config) -> Server {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let state = Shared::new(config);
    tokio::spawn(async move {
        axum::serve(listener, app(state)).await.unwrap();
    });
    Server {
        base: format!("http://{addr}"),
        client: reqwest::Client::new(),
    }
}

pub(crate) fn small() -> Config {
    Config {
        sample_vertices: 2000,
        ..Config::default()
    }
}

impl Server {
    /// `GET path`.
    pub(crate) async fn get(&self, path: &str) -> reqwest::Response {
        self.client.get(self.url(path)).send().await.unwrap()
    }

    /// `POST /v1/sessions/{id}/tracks` without a body.
    pub(crate) async fn post_track(&self, id: &str) -> reqwest::Response {
        self.client
            .post(self.url(&format!("/v1/sessions/{id}/tracks")))
            .send()
            .await
            .unwrap()
    }

    /// Creates a track on session `id` with `body` (`Value::Null`: none):
    /// its id.
    pub(crate) async fn track(&self, id: &str, body: Value) -> String {
        let mut req = self
            .client
            .post(self.url(&format!("/v1/sessions/{id}/tracks")));
        if !body.is_null() {
            req = req.json(&body);
        }
        created_id(req.send().await.unwrap()).await
    }

    pub(crate) fn url(&self, p: &str) -> String {
        format!("{}{p}", self.base)
    }
    pub(crate) async fn create(&self, body: Value) -> (reqwest::StatusCode, Value) {
        let r = self
            .client
            .post(self.url("/v1/sessions"))
            .json(&body)
            .send()
            .await
            .unwrap();
        let s = r.status();
        (s, r.json().await.unwrap_or(Value::Null))
    }
    /// GET `path` and parse the body as JSON.
    pub(crate) async fn get_text(&self, path: &str) -> String {
        self.client
            .get(self.url(path))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    }

    /// GET `path` and return the status code.
    pub(crate) async fn status(&self, path: &str) -> u16 {
        self.client
            .get(self.url(path))
            .send()
            .await
            .unwrap()
            .status()
            .as_u16()
    }

    /// GET `path` and return the body's bytes.
    pub(crate) async fn get_bytes(&self, path: &str) -> Vec<u8> {
        self.client
            .get(self.url(path))
            .send()
            .await
            .unwrap()
            .bytes()
            .await
            .unwrap()
            .to_vec()
    }

    /// The value of metric `name` (a line `name value` of `/metrics`).
    pub(crate) async fn metric(&self, name: &str) -> f64 {
        let text = self.get_text("/metrics").await;
        text.lines()
            .find_map(|l| {
                l.strip_prefix(name)
                    .filter(|r| r.starts_with(' '))
                    .and_then(|r| r.trim().parse().ok())
            })
            .unwrap_or(0.0)
    }

    /// Waits until metric `name` satisfies `ok`: an ordering barrier for
    /// tests (no fixed sleeps). Panics after 60 s.
    pub(crate) async fn wait_metric(&self, name: &str, ok: impl Fn(f64) -> bool) {
        let t = std::time::Instant::now();
        loop {
            if ok(self.metric(name).await) {
                return;
            }
            assert!(
                t.elapsed() < std::time::Duration::from_secs(60),
                "{name} never reached the expected value"
            );
            tokio::task::yield_now().await;
            tokio::time::sleep(std::time::Duration::from_millis(2)).await;
        }
    }

    pub(crate) async fn get_json(&self, path: &str) -> Value {
        self.client
            .get(self.url(path))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    }
    pub(crate) async fn sample(&self) -> String {
        let (s, v) = self.create(json!({"sample": "procedural"})).await;
        assert_eq!(s, 201, "{v}");
        v["id"].as_str().unwrap().to_string()
    }
    pub(crate) async fn frame(&self, id: &str, accept: &str, body: Value) -> reqwest::Response {
        self.client
            .post(self.url(&format!("/v1/sessions/{id}/frames")))
            .header(ACCEPT, accept)
            .json(&body)
            .send()
            .await
            .unwrap()
    }
    pub(crate) async fn create_multipart(
        &self,
        form: reqwest::multipart::Form,
    ) -> reqwest::Response {
        self.client
            .post(self.url("/v1/sessions"))
            .multipart(form)
            .send()
            .await
            .unwrap()
    }
}

/// Validates GLB bytes with the Khronos glTF validator (npm package
/// `gltf-validator`, installed into `target/gltf-validator` on first use)
/// and returns its report. Panics when node or npm is missing: the check is
/// part of the test suite, not optional.
pub(crate) fn gltf_validate(glb: &[u8]) -> Value {
    use std::process::Command;
    use std::sync::Mutex;
    static INSTALL: Mutex<()> = Mutex::new(());
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = root.join("target").join("gltf-validator");
    {
        let _g = INSTALL.lock().unwrap_or_else(|p| p.into_inner());
        if !dir.join("node_modules").join("gltf-validator").exists() {
            std::fs::create_dir_all(&dir).unwrap();
            let st = Command::new("npm")
                .args(["install", "--no-audit", "--no-fund", "--silent", "--prefix"])
                .arg(&dir)
                .arg("gltf-validator@2.0.0-dev.3.10")
                .status()
                .expect("npm is needed to install the Khronos glTF validator");
            assert!(st.success(), "npm install gltf-validator failed");
        }
    }
    let file = dir.join(
        format!(
            "check-{}-{:?}.glb",
            std::process::id(),
            std::thread::current().id()
        )
        .replace(['(', ')'], ""),
    );
    std::fs::write(&file, glb).unwrap();
    let out = Command::new("node")
        .arg(root.join("tests").join("support").join("validate-gltf.js"))
        .arg(&dir)
        .arg(&file)
        .output()
        .expect("node is needed to run the Khronos glTF validator");
    let _ = std::fs::remove_file(&file);
    assert!(
        out.status.success(),
        "validator failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Asserts a validator report has no errors and no warnings.
pub(crate) fn assert_valid(glb: &[u8], what: &str) {
    let r = gltf_validate(glb);
    assert_eq!(r["errors"], 0, "{what}: {r}");
    assert_eq!(r["warnings"], 0, "{what}: {r}");
}

/// A free TCP port on 127.0.0.1.
pub(crate) fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Largest absolute difference of two equally long vectors.
pub(crate) fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// The `id` of a `201 Created` answer.
pub(crate) async fn created_id(r: reqwest::Response) -> String {
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    v["id"].as_str().unwrap().to_string()
}

/// An RFC 9457 answer of `status`: `application/problem+json`, the status
/// in the body too, and a detail; the body.
pub(crate) async fn problem(r: reqwest::Response, status: u16) -> Value {
    assert_eq!(r.status().as_u16(), status);
    assert_eq!(
        r.headers()["content-type"].to_str().unwrap(),
        "application/problem+json"
    );
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["status"], status);
    assert!(v["detail"].as_str().is_some_and(|d| !d.is_empty()), "{v}");
    v
}

/// An RFC 9457 answer of any status: the status and the body.
pub(crate) async fn any_problem(r: reqwest::Response) -> (u16, Value) {
    let status = r.status().as_u16();
    (status, problem(r, status).await)
}

/// A JSON clip's frames' positions (`{"frames": [{"positions": [...]}]}`).
pub(crate) fn clip_positions(v: &Value) -> Vec<Vec<f64>> {
    v["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            f["positions"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect()
}
