//! Overload: at four times the configured concurrency plus queue, the
//! excess gets 503 with Retry-After and problem+json, memory stays within
//! the session budget plus a stated margin, and the server is healthy
//! afterwards. Its own test binary, so the process's peak RSS is this
//! test's alone.

use serde_json::{Value, json};
use visage::service::Config;

mod common;
use common::{small, start};

fn status_kb(field: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(field))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn excess_requests_get_503_and_memory_stays_bounded() {
    const BUDGET: usize = 64 << 20;
    const MARGIN_MB: u64 = 300;
    let s = start(Config {
        max_concurrent_solves: 2,
        max_queue: 4,
        max_session_bytes: BUDGET,
        ..small()
    })
    .await;
    let id = s.sample().await;
    let base_kb = status_kb("VmRSS:");
    let face = visage::samples::SampleFace::procedural(2000);
    let frames: Vec<Value> = (0..150)
        .map(|k| json!({"points": face.clip_points(k as f64 * 0.02)}))
        .collect();
    let body = json!({"frames": frames});
    // 4 × (2 running + 4 queued)
    let mut tasks = Vec::new();
    for _ in 0..24 {
        let client = s.client.clone();
        let url = s.url(&format!("/v1/sessions/{id}/animations"));
        let body = body.clone();
        tasks.push(tokio::spawn(async move {
            let r = client
                .post(url)
                .header("accept", "application/octet-stream")
                .json(&body)
                .send()
                .await
                .unwrap();
            let status = r.status().as_u16();
            let retry = r.headers().contains_key("retry-after");
            let ct = r
                .headers()
                .get("content-type")
                .map(|v| v.to_str().unwrap_or("").to_string())
                .unwrap_or_default();
            let _ = r.bytes().await;
            (status, retry, ct)
        }));
    }
    let mut ok = 0;
    let mut busy = 0;
    for t in tasks {
        let (status, retry, ct) = t.await.unwrap();
        match status {
            200 => ok += 1,
            503 => {
                busy += 1;
                assert!(retry, "503 without Retry-After");
                assert_eq!(ct, "application/problem+json");
            }
            other => panic!("unexpected status {other}"),
        }
    }
    assert!(ok >= 6, "{ok} served");
    assert!(busy >= 1, "nothing was refused");
    let peak_mb = status_kb("VmHWM:") / 1024;
    let grown = peak_mb.saturating_sub(base_kb / 1024);
    eprintln!(
        "overload: {ok} served, {busy} refused, peak RSS grew {grown} MB over {} MB",
        base_kb / 1024
    );
    assert!(
        grown <= (BUDGET >> 20) as u64 + MARGIN_MB,
        "peak RSS grew {grown} MB, more than the budget + {MARGIN_MB} MB"
    );
    // healthy afterwards
    let r = s.client.get(s.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let r = s
        .frame(
            &id,
            "application/json",
            json!({"points": face.clip_points(0.3)}),
        )
        .await;
    assert_eq!(r.status(), 200);
}
