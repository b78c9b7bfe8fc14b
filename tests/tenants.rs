//! API keys and tenants on the real server: every route and method, two
//! tenants, no key, a wrong key and a revoked key; ownership after a
//! restart; quotas; the timing of another tenant's id against an absent one.

use reqwest::StatusCode;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use visage::service::{AppState, Config, Shared, app, routes};

mod common;

const A: &str = "key-of-tenant-a";
const A2: &str = "second-key-of-tenant-a";
const B: &str = "key-of-tenant-b";
const ADMIN: &str = "key-of-the-admin";
const REVOKED: &str = "key-revoked-at-reload";
const LIMITED: &str = "key-of-a-limited-tenant";
const ABSENT: &str = "0123456789abcdef0123456789abcdef";

/// The tests of this file time requests: they run one at a time, so that
/// one's servers do not load the other's measurements.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn sha(s: &str) -> String {
    use std::fmt::Write as _;
    // the test computes the digest itself (SHA-256 from the standard
    // FIPS 180-4 description would be long; ring is in the tree already)
    ring::digest::digest(&ring::digest::SHA256, s.as_bytes())
        .as_ref()
        .iter()
        .fold(String::new(), |mut o, b| {
            let _ = write!(o, "{b:02x}");
            o
        })
}

fn keys_file(dir: &Path, revoked: bool) -> PathBuf {
    let mut text = format!(
        "# tenant role sha256 [quotas]\nacme user {}\nacme user {}\nglobex user {}  # second tenant\nops admin {}\nsmall user {} sessions=1 fps=2 burst=2\n",
        sha(A),
        sha(A2),
        sha(B),
        sha(ADMIN),
        sha(LIMITED)
    );
    if !revoked {
        text.push_str(&format!("acme user {}\n", sha(REVOKED)));
    }
    let path = dir.join("keys");
    std::fs::write(&path, text).unwrap();
    path
}

struct Server {
    base: String,
    state: AppState,
    client: reqwest::Client,
}

async fn start(dir: &Path) -> Server {
    let config = Config {
        sample_vertices: 2000,
        store: format!("file://{}", dir.join("store").display()),
        api_keys_file: Some(dir.join("keys")),
        ..Config::default()
    };
    let state = Shared::try_new(config).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let s = state.clone();
    tokio::spawn(async move { axum::serve(listener, app(s)).await.unwrap() });
    Server {
        base,
        state,
        client: reqwest::Client::new(),
    }
}

impl Server {
    fn req(&self, method: &str, path: &str, key: Option<&str>) -> reqwest::RequestBuilder {
        let url = format!("{}{path}", self.base);
        let r = match method {
            "get" => self.client.get(url),
            "post" => self.client.post(url),
            "delete" => self.client.delete(url),
            m => panic!("method {m}"),
        };
        match key {
            Some(k) => r.bearer_auth(k),
            None => r,
        }
    }

    async fn json(&self, method: &str, path: &str, key: &str, body: Value) -> (StatusCode, Value) {
        let r = self
            .req(method, path, Some(key))
            .json(&body)
            .send()
            .await
            .unwrap();
        let s = r.status();
        (s, r.json().await.unwrap_or(Value::Null))
    }

    async fn list(&self, key: &str) -> Vec<String> {
        let (s, v) = self.json("get", "/v1/sessions", key, Value::Null).await;
        assert_eq!(s, 200);
        let mut ids: Vec<String> = v["sessions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["id"].as_str().unwrap().to_string())
            .chain(
                v["stored"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|s| s.as_str().unwrap().to_string()),
            )
            .collect();
        ids.sort();
        ids
    }
}

/// A request that would be valid for the owner, per route.
fn body_for(path: &str) -> Option<Value> {
    if path.ends_with("/frames") && !path.contains("tracks") {
        return Some(json!({"displacements": vec![[0.0, 0.0]; 16]}));
    }
    if path.ends_with("/animations") {
        return Some(json!({"frames": [{"displacements": vec![[0.0, 0.0]; 16]}]}));
    }
    None
}

/// Status, the problem's detail with the id replaced, and the headers that
/// could tell the two apart.
async fn answer(r: reqwest::Response, id: &str) -> (u16, String, Vec<String>) {
    let status = r.status().as_u16();
    let mut names: Vec<String> = r
        .headers()
        .keys()
        .map(|k| k.as_str().to_string())
        .filter(|k| k != "date" && k != "content-length")
        .collect();
    names.sort();
    let text = r.text().await.unwrap_or_default();
    (status, text.replace(id, "ID"), names)
}

/// One route without a key, with wrong and revoked keys (401 unless it is
/// open), and with tenant B's key on A's session `id` and `track`
/// (exactly as on ids nobody holds); whether the route takes a session id.
async fn check_route(
    s: &Server,
    (method, template, open): (&str, &str, bool),
    id: &str,
    track: &str,
) -> bool {
    // the open routes are exactly these (a route opened by mistake fails here)
    let expected_open = matches!(
        template,
        "/" | "/viewer" | "/web/{file}" | "/healthz" | "/readyz" | "/openapi.yaml"
    );
    assert_eq!(
        open, expected_open,
        "{method} {template}: open in the router"
    );
    let fill = |sid: &str, tid: &str| {
        template
            .replace("{id}", sid)
            .replace("{track}", tid)
            .replace("{file}", "0.png")
            .replace("{sample}", "procedural")
    };
    let path = fill(id, track);
    // no key, a wrong key, a revoked key: 401 with the Bearer challenge
    for key in [None, Some("not-a-key"), Some(REVOKED)] {
        let r = s.req(method, &path, key).send().await.unwrap();
        if open {
            assert_ne!(r.status(), 401, "{method} {template} is open");
            continue;
        }
        assert_eq!(r.status(), 401, "{method} {template} with {key:?}");
        let challenge = r.headers()["www-authenticate"].to_str().unwrap();
        assert!(challenge.starts_with("Bearer"), "{challenge}");
        assert!(
            r.headers()["content-type"]
                .to_str()
                .unwrap()
                .starts_with("application/problem+json")
        );
    }
    if !template.contains("{id}") {
        return false;
    }
    // tenant B on A's ids answers exactly as on ids nobody holds
    let send = |p: String| {
        let mut r = s.req(method, &p, Some(B));
        if let Some(b) = body_for(template) {
            r = r.json(&b);
        }
        if template.ends_with("/stream") {
            // a WebSocket handshake, which the server answers before upgrading
            r = r
                .header("connection", "upgrade")
                .header("upgrade", "websocket")
                .header("sec-websocket-version", "13")
                .header("sec-websocket-key", "dGhlIHNhbXBsZSBub25jZQ==");
        }
        r.send()
    };
    let theirs = answer(send(path.clone()).await.unwrap(), id).await;
    let absent = answer(send(fill(ABSENT, ABSENT)).await.unwrap(), ABSENT).await;
    let absent_track = answer(send(fill(id, ABSENT)).await.unwrap(), id).await;
    assert_eq!(theirs.0, 404, "{method} {template}: {}", theirs.1);
    assert_eq!(
        (theirs.0, &theirs.2),
        (absent.0, &absent.2),
        "{method} {template}"
    );
    assert_eq!(
        theirs.1,
        absent.1.replace(ABSENT, "ID"),
        "{method} {template}"
    );
    assert_eq!(absent_track.0, 404, "{method} {template}");
    true
}

/// A restart on the same store keeps ownership; another tenant's id
/// answers 404 as fast as an absent one.
async fn restart_keeps_ownership(dir: &Path, id: &str, bid: &str) {
    // a restart on the same store: ownership holds
    let s2 = start(dir).await;
    assert_eq!(s2.list(A).await, vec![id.to_string()]);
    assert_eq!(s2.list(B).await, vec![bid.to_string()]);
    let (st, _) = s2
        .json("get", &format!("/v1/sessions/{id}"), B, Value::Null)
        .await;
    assert_eq!(st, 404);
    let (st, _) = s2
        .json("get", &format!("/v1/sessions/{id}"), A, Value::Null)
        .await;
    assert_eq!(st, 200, "rebuilt for its owner");

    // timing: another tenant's id against an absent one, interleaved
    let (mut theirs, mut absent) = (Vec::new(), Vec::new());
    for k in 0..400 {
        let (p, out) = if k % 2 == 0 {
            (format!("/v1/sessions/{id}"), &mut theirs)
        } else {
            (format!("/v1/sessions/{ABSENT}"), &mut absent)
        };
        let t = std::time::Instant::now();
        let r = s2.req("get", &p, Some(B)).send().await.unwrap();
        assert_eq!(r.status(), 404);
        let _ = r.bytes().await;
        out.push(t.elapsed().as_secs_f64());
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (t, a) = (median(theirs), median(absent));
    eprintln!(
        "median 404: another tenant's id {:.0} us, an absent id {:.0} us ({:+.1} %)",
        t * 1e6,
        a * 1e6,
        (t / a - 1.0) * 100.0
    );
    assert!(
        (t / a - 1.0).abs() < 0.25,
        "another tenant's id {t} s vs absent {a} s"
    );
}

#[tokio::test]
async fn tenants_see_only_their_own_on_every_route() {
    let _serial = SERIAL.lock().await;
    let dir = std::env::temp_dir().join(format!("visage-tenants-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    keys_file(&dir, false);
    let s = start(&dir).await;
    let (st, a) = s
        .json("post", "/v1/sessions", A, json!({"sample": "procedural"}))
        .await;
    assert_eq!(st, 201, "{a}");
    let id = a["id"].as_str().unwrap().to_string();
    let r = s
        .req("post", &format!("/v1/sessions/{id}/tracks"), Some(A))
        .send()
        .await
        .unwrap();
    let track = common::created_id(r).await;
    // the revoked key works until the file is read again
    assert_eq!(s.list(REVOKED).await, vec![id.clone()]);
    keys_file(&dir, true);
    assert_eq!(s.state.auth.reload().unwrap(), 5);

    let mut checked = 0;
    for (method, template, open) in routes() {
        if check_route(&s, (method, &template, open), &id, &track).await {
            checked += 1;
        }
    }
    assert_eq!(checked, 12, "every route with a session id");
    // A's session and track survived B's deletes; A's second key sees them
    assert_eq!(s.list(A2).await, vec![id.clone()]);
    let r = s
        .req("get", &format!("/v1/sessions/{id}/tracks/{track}"), Some(A))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // lists: B sees none of A's, the admin sees all
    let (_, b) = s
        .json("post", "/v1/sessions", B, json!({"sample": "procedural"}))
        .await;
    let bid = b["id"].as_str().unwrap().to_string();
    assert_eq!(s.list(B).await, vec![bid.clone()]);
    assert_eq!(s.list(A).await, vec![id.clone()]);
    let mut both = vec![id.clone(), bid.clone()];
    both.sort();
    assert_eq!(s.list(ADMIN).await, both);
    // metrics: admin only
    assert_eq!(
        s.req("get", "/metrics", Some(A))
            .send()
            .await
            .unwrap()
            .status(),
        403
    );
    assert_eq!(
        s.req("get", "/metrics", Some(ADMIN))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );

    restart_keeps_ownership(&dir, &id, &bid).await;
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test]
async fn quotas_answer_429_naming_the_quota() {
    let _serial = SERIAL.lock().await;
    let dir = std::env::temp_dir().join(format!("visage-quotas-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    keys_file(&dir, false);
    let s = start(&dir).await;
    let (st, v) = s
        .json(
            "post",
            "/v1/sessions",
            LIMITED,
            json!({"sample": "procedural"}),
        )
        .await;
    assert_eq!(st, 201, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let r = s
        .req("post", "/v1/sessions", Some(LIMITED))
        .json(&json!({"sample": "procedural"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 429);
    assert!(r.headers().contains_key("retry-after"));
    let p: Value = r.json().await.unwrap();
    assert!(
        p["detail"].as_str().unwrap().contains("quota sessions"),
        "{p}"
    );
    // fps=2, burst=2: the third frame at once is refused, another tenant's is not
    let frame = json!({"displacements": vec![[0.0, 0.0]; 16]});
    let mut statuses = Vec::new();
    for _ in 0..3 {
        let (st, v) = s
            .json(
                "post",
                &format!("/v1/sessions/{id}/frames"),
                LIMITED,
                frame.clone(),
            )
            .await;
        statuses.push(st.as_u16());
        if st == 429 {
            assert!(v["detail"].as_str().unwrap().contains("quota fps"), "{v}");
        }
    }
    assert_eq!(statuses, vec![200, 200, 429]);
    let (st, _) = s
        .json("post", "/v1/sessions", A, json!({"sample": "procedural"}))
        .await;
    assert_eq!(st, 201, "another tenant is not limited");
    tokio::time::sleep(std::time::Duration::from_millis(1100)).await;
    let (st, _) = s
        .json("post", &format!("/v1/sessions/{id}/frames"), LIMITED, frame)
        .await;
    assert_eq!(st, 200, "the bucket refills");
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test]
async fn without_keys_the_service_is_open_and_refuses_other_addresses() {
    let _serial = SERIAL.lock().await;
    // open on loopback: no key needed
    let state = Shared::new(Config {
        sample_vertices: 2000,
        ..Config::default()
    });
    assert!(!state.auth.enabled());
    // a non-loopback address without keys does not start
    let err = visage::service::serve(Config {
        addr: "0.0.0.0:0".into(),
        ..Config::default()
    })
    .await
    .unwrap_err();
    assert!(err.to_string().contains("--insecure-no-auth"), "{err}");
}

/// Median latency of `n` sequential frames of `key` on `id`, while
/// `flooders` tasks of `flood_key` post frames on `flood_id` as fast as
/// they are answered. Returns (median seconds, the flood's 429 count).
async fn latency_under_flood(
    s: &Server,
    (key, id): (&str, &str),
    (flood_key, flood_id): (&str, &str),
    flooders: usize,
    n: usize,
) -> (f64, usize) {
    let frame = json!({"displacements": vec![[0.5, 0.25]; 16]});
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let refused = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let mut tasks = Vec::new();
    for _ in 0..flooders {
        let (client, url, body) = (
            s.client.clone(),
            format!("{}/v1/sessions/{flood_id}/frames", s.base),
            frame.clone(),
        );
        let (stop, refused, key) = (stop.clone(), refused.clone(), flood_key.to_string());
        tasks.push(tokio::spawn(async move {
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let r = client.post(&url).bearer_auth(&key).json(&body).send().await;
                if let Ok(r) = r {
                    if r.status() == 429 {
                        refused.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
                    }
                    let _ = r.bytes().await;
                }
            }
        }));
    }
    let mut times = Vec::with_capacity(n);
    for _ in 0..n {
        let t = std::time::Instant::now();
        let (st, _) = s
            .json(
                "post",
                &format!("/v1/sessions/{id}/frames"),
                key,
                frame.clone(),
            )
            .await;
        assert_eq!(st, 200);
        times.push(t.elapsed().as_secs_f64());
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for t in tasks {
        let _ = t.await;
    }
    times.sort_by(f64::total_cmp);
    (
        times[n / 2],
        refused.load(std::sync::atomic::Ordering::Relaxed),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_tenants_flood_does_not_starve_anothers_frames() {
    let _serial = SERIAL.lock().await;
    let dir = std::env::temp_dir().join(format!("visage-flood-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("keys"),
        format!(
            "calm user {}\nflood user {}\nlimited user {} fps=20\n",
            sha(A),
            sha(B),
            sha(LIMITED)
        ),
    )
    .unwrap();
    let config = Config {
        sample_vertices: 3000,
        store: "memory:".into(),
        api_keys_file: Some(dir.join("keys")),
        max_concurrent_solves: 1,
        ..Config::default()
    };
    let state = Shared::try_new(config).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let st = state.clone();
    tokio::spawn(async move { axum::serve(listener, app(st)).await.unwrap() });
    let s = Server {
        base,
        state,
        client: reqwest::Client::new(),
    };
    let mut ids = Vec::new();
    for key in [A, B, LIMITED] {
        let (st, v) = s
            .json("post", "/v1/sessions", key, json!({"sample": "procedural"}))
            .await;
        assert_eq!(st, 201, "{v}");
        ids.push(v["id"].as_str().unwrap().to_string());
    }
    let calm = (A, ids[0].as_str());
    let (alone, _) = latency_under_flood(&s, calm, (B, &ids[1]), 0, 60).await;
    // a flood within no quota: the fair pool lets the calm tenant's frame in
    // after at most one of the flood's (first come, first served would put
    // it behind all eight)
    let (fair, _) = latency_under_flood(&s, calm, (B, &ids[1]), 8, 60).await;
    // a flood past its frame rate: refused before any work
    let (quota, refused) = latency_under_flood(&s, calm, (LIMITED, &ids[2]), 8, 60).await;
    eprintln!(
        "calm tenant's frame, median: alone {:.2} ms; beside an unlimited flood of 8 clients {:.2} ms ({:.2}x); beside a flood past fps=20 {:.2} ms ({:.2}x, {refused} answered 429)",
        alone * 1e3,
        fair * 1e3,
        fair / alone,
        quota * 1e3,
        quota / alone
    );
    assert!(refused > 0, "the limited flood got 429s");
    // first come, first served would put the calm frame behind all eight
    // (about 9x); the bounds leave room for a loaded CI machine
    assert!(fair / alone < 6.0, "fair pool: {fair} vs {alone}");
    assert!(quota / alone < 2.0, "quota: {quota} vs {alone}");
    let _ = std::fs::remove_dir_all(&dir);
}
