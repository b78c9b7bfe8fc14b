//! Scale-out and failover: three replicas of the real binary behind NGINX
//! running `deploy/nginx.conf` as committed (only the upstream addresses and
//! the listen port are rewritten), sharing one definition store: an
//! S3-compatible server on loopback (moto's server mode, from PyPI) or one
//! `file://` directory.
//!
//! The S3 run creates 100 sessions through NGINX, streams frames to all of
//! them, `kill -9`s one replica mid-stream and checks that every session
//! keeps answering, that the frames after the failover equal those before
//! for the same inputs (within the tolerance), that an image track moves to
//! another replica with its frame numbers and its accuracy, that a deletion
//! reaches every replica within the recheck bound, and that the restarted
//! replica rejoins. It writes its figures (failed requests, recovery time,
//! build-on-miss latency, frames/s through NGINX with 1 and 3 replicas) to
//! `target/cluster-report.md`.
//!
//! NGINX (Debian's nginx-light) and moto are installed when missing: moto
//! into `target/moto`, NGINX with apt-get when running as root. Set
//! `VISAGE_NGINX` to use another nginx binary.

use serde_json::{Value, json};
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

mod common;
#[path = "cluster/harness.rs"]
mod harness;
use common::max_diff;
use harness::{
    ADMIN_KEY, Backend, Cluster, Nginx, OTHER_KEY, keyed_client, start_nginx, target_dir,
};

/// Another tenant, on every replica and through NGINX, finds none of
/// `ids`: 404 on each, an empty list, and its deletes remove nothing.
async fn other_tenant_sees_nothing(c: &Cluster, base: &str, ids: &[String]) {
    let other = keyed_client(OTHER_KEY);
    let live = (0..3).filter(|k| c.replicas[*k].is_some());
    for k in live {
        let v: Value = other
            .get(c.replica_url(k, "/v1/sessions"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        assert_eq!(v, json!({"sessions": [], "stored": []}), "replica {k}");
        for id in ids.iter().take(5) {
            let r = other
                .get(c.replica_url(k, &format!("/v1/sessions/{id}")))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 404, "replica {k}, session {id}");
        }
    }
    let r = other
        .delete(format!("{base}/v1/sessions/{}", ids[0]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let r = c
        .client
        .get(format!("{base}/v1/sessions/{}", ids[0]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "the owner's session is still there");
}

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Opens a WebSocket stream through NGINX with the admin's key: the socket
/// and the stream's track (`x-track-id`).
async fn open_stream(base: &str, query: &str) -> Result<(Socket, String), String> {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let url = format!("{}{query}", base.replace("http://", "ws://"));
    let mut req = url.into_client_request().map_err(|e| e.to_string())?;
    req.headers_mut().insert(
        "authorization",
        format!("Bearer {ADMIN_KEY}")
            .parse()
            .map_err(|_| "header".to_string())?,
    );
    let (ws, resp) = tokio_tungstenite::connect_async(req)
        .await
        .map_err(|e| e.to_string())?;
    let track = resp
        .headers()
        .get("x-track-id")
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .to_string();
    Ok((ws, track))
}

/// One image frame on a stream; its answer.
async fn stream_frame(ws: &mut Socket, image: Vec<u8>) -> Value {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    ws.send(Message::Binary(image.into())).await.unwrap();
    loop {
        match tokio::time::timeout(Duration::from_secs(30), ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => return serde_json::from_str(&t).unwrap(),
            Ok(Some(Ok(_))) => continue,
            other => panic!("no stream answer: {other:?}"),
        }
    }
}

/// A stream's track continues on another replica after its replica is
/// killed: the client reconnects through NGINX with `track=` and the
/// track's frame count carries on from its stored state.
async fn stream_survives_a_kill(c: &mut Cluster, base: &str, id: &str, report: &mut String) {
    let (mut ws, track) = open_stream(
        base,
        &format!("/v1/sessions/{id}/stream?format=json&method=lk"),
    )
    .await
    .unwrap();
    let client = c.client.clone();
    let mut frames = Vec::new();
    for n in 1..=4 {
        frames.push(png(&client, base, n).await);
    }
    for f in &frames[..3] {
        let a = stream_frame(&mut ws, f.clone()).await;
        assert!(a.get("positions").is_some(), "{a}");
    }
    // the stream stores its track every half second
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let mut holder = None;
    for k in 0..3 {
        if c.replicas[k].is_some() && c.metric(k, "visage_streams_open").await > 0.0 {
            holder = Some(k);
        }
    }
    let holder = holder.expect("a replica holds the stream");
    c.kill(holder);
    let t = Instant::now();
    let query = format!("/v1/sessions/{id}/stream?format=json&track={track}");
    let mut ws = loop {
        if let Ok((ws, again)) = open_stream(base, &query).await {
            assert_eq!(again, track);
            break ws;
        }
        assert!(t.elapsed() < Duration::from_secs(10), "no reconnect");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let a = stream_frame(&mut ws, frames[3].clone()).await;
    let reconnect = t.elapsed().as_secs_f64();
    assert!(a.get("positions").is_some(), "{a}");
    drop(ws);
    tokio::time::sleep(Duration::from_millis(600)).await;
    let state: Value = client
        .get(format!("{base}/v1/sessions/{id}/tracks/{track}"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(state["frames"], 4, "the track carried over: {state}");
    assert!(reconnect < 2.0, "reconnected and answered in {reconnect} s");
    writeln!(
        report,
        "- a WebSocket stream whose replica was killed reconnected through NGINX with its track and answered {reconnect:.2} s after the kill; the track went on from frame 3 to 4"
    )
    .unwrap();
    let p = c.spawn(holder);
    c.replicas[holder] = Some(p);
    c.wait_healthy(holder).await;
}

/// The displacement input number `r` (pixels) for session number `s`.
fn input(s: usize, r: usize, features: usize) -> Value {
    let d: Vec<[f64; 2]> = (0..features)
        .map(|j| {
            let a = 0.7 * r as f64 + 0.37 * s as f64 + j as f64;
            [2.5 * a.sin(), 1.5 * (1.3 * a).cos()]
        })
        .collect();
    json!({ "displacements": d })
}

/// POSTs a frame; the positions, or the status / error.
async fn frame(
    client: &reqwest::Client,
    base: &str,
    id: &str,
    body: &Value,
) -> Result<Vec<f64>, String> {
    let r = client
        .post(format!("{base}/v1/sessions/{id}/frames"))
        .header("accept", "application/json")
        .json(body)
        .send()
        .await
        .map_err(|e| e.to_string())?;
    if r.status() != 200 {
        return Err(format!(
            "{} {}",
            r.status(),
            r.text().await.unwrap_or_default()
        ));
    }
    let v: Value = r.json().await.map_err(|e| e.to_string())?;
    Ok(v["positions"]
        .as_array()
        .ok_or("no positions")?
        .iter()
        .filter_map(Value::as_f64)
        .collect())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// One round: input `r` to every session through `base`, 8 at a time.
/// (session index, result, seconds since `t0` when it finished).
async fn round(
    client: &reqwest::Client,
    base: &str,
    ids: &[String],
    r: usize,
    features: usize,
    t0: Instant,
) -> Vec<(usize, Result<Vec<f64>, String>, f64)> {
    let gate = Arc::new(tokio::sync::Semaphore::new(8));
    let mut set = tokio::task::JoinSet::new();
    for (s, id) in ids.iter().enumerate() {
        let (client, base, id, gate) = (client.clone(), base.to_string(), id.clone(), gate.clone());
        set.spawn(async move {
            let _p = gate.acquire_owned().await.unwrap();
            let out = frame(&client, &base, &id, &input(s, r, features)).await;
            (s, out, t0.elapsed().as_secs_f64())
        });
    }
    let mut out = Vec::new();
    while let Some(x) = set.join_next().await {
        out.push(x.unwrap());
    }
    out.sort_by_key(|x| x.0);
    out
}

/// Frames/s through `base` on `ids` for `secs` with 4 clients.
async fn throughput(
    client: &reqwest::Client,
    base: &str,
    ids: &[String],
    features: usize,
    secs: f64,
) -> f64 {
    let t0 = Instant::now();
    let done = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let mut set = tokio::task::JoinSet::new();
    for c in 0..4 {
        let (client, base, ids, done) =
            (client.clone(), base.to_string(), ids.to_vec(), done.clone());
        set.spawn(async move {
            let mut k = c;
            while t0.elapsed().as_secs_f64() < secs {
                let s = k % ids.len();
                if frame(&client, &base, &ids[s], &input(s, k, features))
                    .await
                    .is_ok()
                {
                    done.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                k += 4;
            }
        });
    }
    while set.join_next().await.is_some() {}
    done.load(std::sync::atomic::Ordering::Relaxed) as f64 / t0.elapsed().as_secs_f64()
}

async fn create(client: &reqwest::Client, base: &str) -> (String, Value) {
    let r = client
        .post(format!("{base}/v1/sessions"))
        .json(&json!({"sample": "procedural"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    (v["id"].as_str().unwrap().to_string(), v)
}

async fn png(client: &reqwest::Client, base: &str, n: usize) -> Vec<u8> {
    let r = client
        .get(format!("{base}/v1/samples/procedural/frames/{n}.png"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    r.bytes().await.unwrap().to_vec()
}

/// Posts clip frame `n` to a track; (status, body).
async fn track_frame(
    client: &reqwest::Client,
    base: &str,
    (id, track): (&str, &str),
    image: Vec<u8>,
    key: &str,
) -> (u16, Value) {
    let r = client
        .post(format!("{base}/v1/sessions/{id}/tracks/{track}/frames"))
        .header("content-type", "image/png")
        .header("accept", "application/json")
        .header("idempotency-key", key)
        .body(image)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// Posts clip frames `range` to a track in order (key `f<n>`), checking
/// that each answers 200 as frame n + 1; each frame's point error, px.
async fn clip_frames(
    client: &reqwest::Client,
    base: &str,
    track: (&str, &str),
    range: std::ops::Range<usize>,
    truth: &Value,
) -> Vec<f64> {
    let mut errors = Vec::new();
    for n in range {
        let image = png(client, base, n).await;
        let (st, v) = track_frame(client, base, track, image, &format!("f{n}")).await;
        assert_eq!(st, 200, "track frame {n}: {v}");
        assert_eq!(v["frame"], n + 1, "frame numbers continue");
        errors.push(point_error(&v, truth, n));
    }
    errors
}

/// Mean distance (px) of a track frame's points from the clip's truth.
fn point_error(v: &Value, truth: &Value, n: usize) -> f64 {
    let mut sum = 0.0;
    for k in 0..16 {
        let p = &v["points"][k];
        let t = &truth["points"][n][k];
        let dx = p[0].as_f64().unwrap() - t[0].as_f64().unwrap();
        let dy = p[1].as_f64().unwrap() - t[1].as_f64().unwrap();
        sum += (dx * dx + dy * dy).sqrt();
    }
    sum / 16.0
}

/// The whole failover scenario on `sessions` sessions; the report's lines.
/// One scenario's cluster, its proxy, and what its phases share.
struct Run {
    c: Cluster,
    client: reqwest::Client,
    _lb: Nginx,
    base: String,
    report: String,
    ids: Vec<String>,
    tolerance: f64,
    features: usize,
    t0: Instant,
}

impl Run {
    /// `sessions` creates spread over the replicas; each session then lives
    /// where its id hashes.
    async fn create_sessions(&mut self, sessions: usize) {
        let t = Instant::now();
        for _ in 0..sessions {
            let (id, v) = create(&self.client, &self.base).await;
            self.tolerance = v["tolerance"].as_f64().unwrap();
            self.features = v["points"].as_u64().unwrap() as usize;
            self.ids.push(id);
        }
        writeln!(
            self.report,
            "- {sessions} creates through NGINX: {:.2} s",
            t.elapsed().as_secs_f64()
        )
        .unwrap();
    }

    /// The sessions each replica holds now.
    async fn held_all(&self) -> Vec<Vec<String>> {
        let mut held = Vec::new();
        for k in 0..3 {
            held.push(self.c.held(k).await);
        }
        held
    }

    /// Rounds 0..4 before the failover: the answers to compare with.
    async fn rounds_before(&mut self) -> Vec<Vec<Vec<f64>>> {
        self.t0 = Instant::now();
        let mut before = Vec::new();
        for r in 0..4 {
            let out = round(
                &self.client,
                &self.base,
                &self.ids,
                r,
                self.features,
                self.t0,
            )
            .await;
            let mut answers = Vec::new();
            for (s, res, _) in out {
                answers.push(res.unwrap_or_else(|e| panic!("session {s} round {r}: {e}")));
            }
            before.push(answers);
        }
        before
    }

    /// Build-on-miss: a frame on a replica that does not hold the session,
    /// against the next frame there.
    async fn build_on_miss(&mut self, held: &[Vec<String>]) {
        let (mut miss, mut warm) = (Vec::new(), Vec::new());
        // (under load the proxy's retries can leave a session on every replica: those have no miss)
        let missing_somewhere = self
            .ids
            .iter()
            .enumerate()
            .filter_map(|(s, id)| (0..3).find(|k| !held[*k].contains(id)).map(|k| (s, id, k)));
        for (s, id, k) in missing_somewhere.take(10) {
            let base_k = self.c.replica_url(k, "");
            for times in [&mut miss, &mut warm] {
                let t = Instant::now();
                frame(&self.client, &base_k, id, &input(s, 0, self.features))
                    .await
                    .unwrap();
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        writeln!(
            self.report,
            "- build on miss (a frame on a replica without the factor, {} vertices): median {:.1} ms, against {:.1} ms for the next frame there",
            600,
            median(miss),
            median(warm)
        )
        .unwrap();
    }

    /// An image track on session `tid`: its id and the sample's true points.
    async fn start_track(&self, tid: &str) -> (String, Value) {
        let (client, base) = (&self.client, &self.base);
        let truth: Value = client
            .get(format!("{base}/v1/samples/procedural/points"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let r = client
            .post(format!("{base}/v1/sessions/{tid}/tracks"))
            .send()
            .await
            .unwrap();
        let track = common::created_id(r).await;
        (track, truth)
    }

    /// Kill -9 of `victim` mid-stream: rounds 4..12 go on, repeating the
    /// inputs of rounds 0..4; none may fail or change.
    async fn kill_mid_stream(&mut self, victim: usize, before: &[Vec<Vec<f64>>], moved: usize) {
        let total_before = self.ids.len() * 4;
        let (mut failed, mut total, mut mismatch) = (0, 0, 0.0f64);
        let mut last_failure = None::<f64>;
        let mut kill_at = 0.0;
        for r in 4..12 {
            if r == 6 {
                kill_at = self.t0.elapsed().as_secs_f64();
                self.c.kill(victim);
            }
            let out = round(
                &self.client,
                &self.base,
                &self.ids,
                r % 4,
                self.features,
                self.t0,
            )
            .await;
            for (s, res, at) in out {
                total += 1;
                match res {
                    Ok(p) => mismatch = mismatch.max(max_diff(&p, &before[r % 4][s])),
                    Err(e) => {
                        failed += 1;
                        last_failure = Some(at);
                        eprintln!("session {s} round {r}: {e}");
                    }
                }
            }
        }
        let recovery = last_failure.map_or(0.0, |t| t - kill_at);
        let tolerance = self.tolerance;
        writeln!(
            self.report,
            "- kill -9 of replica {victim} ({moved} of {} sessions hash to it) mid-stream: {failed} of {total} frames failed after the kill (none of {total_before} before), recovery {recovery:.2} s; the largest difference from the answers before the kill for the same input: {mismatch:.2e} (tolerance {tolerance:.0e})",
            self.ids.len(),
        )
        .unwrap();
        assert_eq!(failed, 0, "frames must be retried on the next replica");
        assert!(
            mismatch <= 2.0 * tolerance,
            "frames changed after the failover: {mismatch}"
        );
    }

    /// The track goes on on another replica: frame numbers continue,
    /// accuracy holds, and a retried batch gets the same frame number.
    async fn track_after_kill(&mut self, track: (&str, &str), truth: &Value, err_before: &[f64]) {
        let (client, base) = (&self.client, &self.base);
        let err_after = clip_frames(client, base, track, 4..8, truth).await;
        let (st, v) = track_frame(client, base, track, png(client, base, 7).await, "f7").await;
        assert_eq!(st, 200);
        assert_eq!(
            v["frame"], 8,
            "a retry with the same key is not a new frame"
        );
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        writeln!(
            self.report,
            "- image track on a session of the killed replica: mean point error {:.3} px over frames 1-4, {:.3} px over frames 5-8 on the replica it moved to (resumed from the stored state and the reference image); frame numbers continued 5..8, and a batch resent with the same Idempotency-Key got frame 8 again",
            mean(err_before),
            mean(&err_after)
        )
        .unwrap();
        assert!(
            mean(&err_after) <= mean(err_before) + 0.5,
            "the resumed track lost accuracy: {err_before:?} then {err_after:?}"
        );
    }

    /// The restarted replica rejoins: after fail_timeout NGINX sends its
    /// sessions back, and their answers equal those before the kill.
    async fn rejoin(&mut self, victim: usize, moved: &[usize], before: &[Vec<Vec<f64>>]) {
        let p = self.c.spawn(victim);
        self.c.replicas[victim] = Some(p);
        self.c.wait_healthy(victim).await;
        let t = Instant::now();
        let rejoined_at = loop {
            tokio::time::sleep(Duration::from_millis(500)).await;
            let out = round(
                &self.client,
                &self.base,
                &self.ids,
                1,
                self.features,
                self.t0,
            )
            .await;
            for (s, res, _) in &out {
                let p = res
                    .as_ref()
                    .unwrap_or_else(|e| panic!("session {s} after the restart: {e}"));
                assert!(max_diff(p, &before[1][*s]) <= 2.0 * self.tolerance);
            }
            let back = self.c.held(victim).await;
            if moved.iter().all(|s| back.contains(&self.ids[*s])) {
                break t.elapsed().as_secs_f64();
            }
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "replica {victim} never got its sessions back"
            );
        };
        let frames_on_rejoined = self
            .c
            .metric(victim, "visage_solve_duration_seconds_count")
            .await;
        assert!(frames_on_rejoined > 0.0);
        writeln!(
            self.report,
            "- replica {victim} restarted: it held its sessions again {rejoined_at:.1} s after it was ready (NGINX's fail_timeout is 5 s) and had solved {frames_on_rejoined} frames, all equal to the answers before the kill"
        )
        .unwrap();
    }

    /// DELETE through NGINX reaches a replica that still holds the factor:
    /// a session of the victim was built on another replica during the
    /// failover.
    async fn delete_reaches_every_holder(&mut self, victim: usize, moved: &[usize]) {
        let mut found = None;
        for k in (0..3).filter(|k| *k != victim) {
            let h = self.c.held(k).await;
            if let Some(s) = moved.iter().find(|s| h.contains(&self.ids[**s])) {
                found = Some((k, self.ids[*s].clone()));
                break;
            }
        }
        let (other, gone) = found.expect("the failover built the victim's sessions elsewhere");
        let r = self
            .client
            .delete(format!("{}/v1/sessions/{gone}", self.base))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 204);
        let t = Instant::now();
        loop {
            let r = self
                .client
                .get(self.c.replica_url(other, &format!("/v1/sessions/{gone}")))
                .send()
                .await
                .unwrap();
            if r.status() == 404 {
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(3),
                "replica {other} still serves a deleted session"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        writeln!(
            self.report,
            "- a session deleted through NGINX answered 404 on another replica that held its factor {:.2} s later (VISAGE_STORE_RECHECK_MS=500)",
            t.elapsed().as_secs_f64()
        )
        .unwrap();
    }

    /// Frames per second through one replica and through three.
    async fn throughput_rows(&mut self) {
        let (client, features) = (&self.client, self.features);
        let lb1 = start_nginx(&self.c.dir, &self.c.ports[..1], client).await;
        let base1 = format!("http://127.0.0.1:{}", lb1.port);
        let hot: Vec<String> = self.ids.iter().skip(10).take(12).cloned().collect();
        for (s, id) in hot.iter().enumerate() {
            frame(client, &base1, id, &input(s, 0, features))
                .await
                .unwrap();
        }
        let one = throughput(client, &base1, &hot, features, 4.0).await;
        let three = throughput(client, &self.base, &hot, features, 4.0).await;
        writeln!(
            self.report,
            "- frames/s through NGINX, 4 clients, 12 sessions of 600 vertices, debug build, 2 cores: {one:.0} with 1 replica, {three:.0} with 3 (ratio {:.2}; on 2 cores it mostly shows the overhead)",
            three / one
        )
        .unwrap();
    }
}

/// Each session's home (where its id hashes): the other replica that
/// built it for its frames, or the one that `created` it; the replica most
/// sessions hash to, and those sessions.
fn homes(ids: &[String], created: &[usize], held: &[Vec<String>]) -> (usize, Vec<usize>) {
    let home: Vec<usize> = ids
        .iter()
        .zip(created)
        .map(|(id, &m)| {
            (0..3)
                .find(|k| *k != m && held[*k].contains(id))
                .unwrap_or(m)
        })
        .collect();
    let victim = (0..3)
        .max_by_key(|k| home.iter().filter(|h| **h == *k).count())
        .unwrap();
    let moved: Vec<usize> = (0..ids.len()).filter(|s| home[*s] == victim).collect();
    assert!(
        !moved.is_empty(),
        "the hash gave replica {victim} no session"
    );
    (victim, moved)
}

async fn scenario(name: &str, s3: bool, sessions: usize, measure_throughput: bool) -> String {
    let c = Cluster::start(name, s3).await;
    let client = c.client.clone();
    let lb = start_nginx(&c.dir, &c.ports, &client).await;
    let base = format!("http://127.0.0.1:{}", lb.port);
    let backend = if s3 {
        "S3 (moto on loopback)"
    } else {
        "one shared file:// directory"
    };
    let mut run = Run {
        c,
        client,
        _lb: lb,
        base,
        report: format!("### {sessions} sessions, 3 replicas, store: {backend}\n\n"),
        ids: Vec::new(),
        tolerance: 0.0,
        features: 0,
        t0: Instant::now(),
    };
    run.create_sessions(sessions).await;
    // where each session was created (creates spread by request id)
    let after_create = run.held_all().await;
    let created: Vec<usize> = run
        .ids
        .iter()
        .map(|id| (0..3).find(|k| after_create[*k].contains(id)).unwrap())
        .collect();
    let before = run.rounds_before().await;
    let held = run.held_all().await;
    let (victim, moved) = homes(&run.ids, &created, &held);
    run.build_on_miss(&held).await;
    // an image track on a session of the victim: frames 0..3 before the failover
    let tid = run.ids[moved[0]].clone();
    let (track, truth) = run.start_track(&tid).await;
    let err_before = clip_frames(&run.client, &run.base, (&tid, &track), 0..4, &truth).await;
    run.kill_mid_stream(victim, &before, moved.len()).await;
    run.track_after_kill((&tid, &track), &truth, &err_before)
        .await;
    run.rejoin(victim, &moved, &before).await;
    // the track came back too, and still continues
    let (st, v) = track_frame(
        &run.client,
        &run.base,
        (&tid, &track),
        png(&run.client, &run.base, 8).await,
        "f8",
    )
    .await;
    assert_eq!(st, 200, "{v}");
    assert_eq!(v["frame"], 9);
    // after the failover, ownership holds on every replica (S3 or the directory)
    other_tenant_sees_nothing(&run.c, &run.base, &run.ids).await;
    run.report.push_str("- another tenant's key, on every replica after the failover: every session 404, an empty list, its DELETE 404\n");
    run.delete_reaches_every_holder(victim, &moved).await;
    if measure_throughput {
        run.throughput_rows().await;
    }
    let (streamed, _) = create(&run.client, &run.base).await;
    stream_survives_a_kill(&mut run.c, &run.base, &streamed, &mut run.report).await;
    if let Backend::S3 { endpoint, .. } = &run.c.backend {
        run.report.push_str(&store_times(endpoint, &run.c.dir));
    }
    run.report.push('\n');
    run.report
}

/// Store write and read times of a 13k-vertex session's definition (its
/// OBJ as uploaded and its reference image), in one directory and in S3.
fn store_times(endpoint: &str, dir: &Path) -> String {
    use visage::service::persist::{Definition, Definitions};
    let face = visage::samples::SampleFace::procedural(13_000);
    let mut obj = String::new();
    for p in &face.mesh.positions {
        writeln!(obj, "v {} {} {}", p[0], p[1], p[2]).unwrap();
    }
    for t in &face.mesh.triangles {
        writeln!(obj, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1).unwrap();
    }
    let image = visage::samples::png(&face.render(&face.mesh.positions));
    let def = |k: usize| Definition {
        id: format!("{k:032x}"),
        config: br#"{"features":[0],"mouth_corners":[0,1]}"#.to_vec(),
        mesh: Some((obj.clone().into_bytes(), Some("model/obj".into()))),
        image: Some(image.clone()),
        summary: json!({}),
    };
    let bytes = def(0).encode().len();
    let s3 = visage::service::persist::s3::S3Store::open_with(
        "s3://visage/timing",
        &[
            ("aws_endpoint", endpoint),
            ("aws_allow_http", "true"),
            ("aws_access_key_id", "visage"),
            ("aws_secret_access_key", "visage-secret"),
            ("aws_region", "us-east-1"),
        ],
    )
    .unwrap();
    let stores = [
        (
            "file://",
            Definitions::open(&format!("file://{}", dir.join("timing").display()), 1 << 34)
                .unwrap(),
        ),
        (
            "s3:// (moto)",
            Definitions::with_backend(Box::new(s3), 1 << 34).unwrap(),
        ),
    ];
    let mut out = format!(
        "- store times of a 13k-vertex definition ({:.2} MB: OBJ as uploaded + reference PNG), median of 9:",
        bytes as f64 / 1e6
    );
    for (name, store) in &stores {
        let (mut put, mut get) = (Vec::new(), Vec::new());
        for k in 0..9 {
            let d = def(k + 1);
            let t = Instant::now();
            let key = visage::service::tenant::Tenant::public().key(&d.id);
            store.put(&key, &d).unwrap();
            put.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            assert_eq!(store.get(&key).unwrap().unwrap(), d);
            get.push(t.elapsed().as_secs_f64() * 1e3);
        }
        write!(
            out,
            " {name} write {:.1} ms, read {:.1} ms;",
            median(put),
            median(get)
        )
        .unwrap();
    }
    out.pop();
    out.push('\n');
    out
}

fn write_report(name: &str, text: &str) {
    let path = target_dir().join(format!("cluster-report-{name}.md"));
    let _ = std::fs::write(&path, text);
    eprintln!("{text}");
}

/// The two clusters take turns: each measures on a quiet machine.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_replicas_on_s3_survive_a_kill_9() {
    let _turn = SERIAL.lock().await;
    let text = scenario("s3", true, 100, true).await;
    write_report("s3", &text);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_replicas_on_one_directory_behave_the_same() {
    let _turn = SERIAL.lock().await;
    let text = scenario("dir", false, 30, false).await;
    write_report("dir", &text);
}
