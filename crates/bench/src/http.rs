//! The HTTP load table: frames per second through the real service on
//! loopback, and the bench's HTTP client (reqwest).

use super::{ms, percentile};
use std::fmt::Write as _;
use std::time::Instant;
use visage::samples::{self, SampleFace};

/// A client of the service under test: one keep-alive connection (reqwest,
/// at most one idle connection kept) to `base`.
#[derive(Clone)]
pub(super) struct Conn {
    client: reqwest::Client,
    base: String,
}

impl Conn {
    /// One request: status, body, and the `x-iterations` (summed over a
    /// batch's frames) and `x-solve-ms` headers (0 when absent).
    pub(super) async fn send(
        &self,
        method: &str,
        path: &str,
        content_type: &str,
        accept: &str,
        body: Vec<u8>,
    ) -> Result<(u16, Vec<u8>, f64, f64), String> {
        let method = reqwest::Method::from_bytes(method.as_bytes()).map_err(|e| e.to_string())?;
        let resp = self
            .client
            .request(method, format!("{}{path}", self.base))
            .header("content-type", content_type)
            .header("accept", accept)
            .body(body)
            .send()
            .await
            .map_err(|e| e.to_string())?;
        let header = |name: &str| {
            resp.headers()
                .get(name)
                .and_then(|v| v.to_str().ok())
                .map(str::to_string)
        };
        // a batch lists one count per frame: their sum
        let iters = header("x-iterations").map_or(0.0, |v| {
            v.split(',')
                .map(|x| x.trim().parse::<f64>().unwrap_or(0.0))
                .sum()
        });
        let solve_ms = header("x-solve-ms")
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or(0.0);
        let status = resp.status().as_u16();
        let body = resp.bytes().await.map_err(|e| e.to_string())?;
        Ok((status, body.to_vec(), iters, solve_ms))
    }
}

/// One JSON request on `conn`: status, body, and the `x-iterations` and
/// `x-solve-ms` headers (0 when absent).
pub(super) async fn request(
    conn: &mut Conn,
    method: &str,
    path: &str,
    accept: &str,
    body: &str,
) -> Result<(u16, Vec<u8>, f64, f64), String> {
    conn.send(
        method,
        path,
        "application/json",
        accept,
        body.as_bytes().to_vec(),
    )
    .await
}

/// Starts the service with `config` on a loopback port of the current
/// runtime; its address.
pub(super) async fn serve_with(
    config: visage::service::Config,
) -> Result<std::net::SocketAddr, String> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .map_err(|e| e.to_string())?;
    let addr = listener.local_addr().map_err(|e| e.to_string())?;
    let state = visage::service::Shared::new(config);
    tokio::spawn(async move {
        let _ = axum::serve(listener, visage::service::app(state)).await;
    });
    Ok(addr)
}

/// Starts the service (default configuration) on a loopback port of the
/// current runtime; its address.
pub(super) async fn serve_loopback() -> Result<std::net::SocketAddr, String> {
    serve_with(visage::service::Config::default()).await
}

/// A keep-alive client of `addr`.
pub(super) async fn connect(addr: std::net::SocketAddr) -> Result<Conn, String> {
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(1)
        .build()
        .map_err(|e| e.to_string())?;
    Ok(Conn {
        client,
        base: format!("http://{addr}"),
    })
}

/// Creates a session from the built-in sample `face` on `conn`: the
/// service's answer (`id`, `uploaded_vertices`, …).
pub(super) async fn create_sample_session(
    conn: &mut Conn,
    face: &SampleFace,
) -> Result<serde_json::Value, String> {
    let body = serde_json::json!({"sample": face.kind.name()}).to_string();
    let (status, body, _, _) =
        request(conn, "POST", "/v1/sessions", "application/json", &body).await?;
    if status != 201 {
        return Err(format!(
            "create: {status} {}",
            String::from_utf8_lossy(&body)
        ));
    }
    serde_json::from_slice(&body).map_err(|e| e.to_string())
}

/// HTTP load benchmark: starts the service on loopback, creates the 13k
/// sample session and posts `frames` frames of the clip from `clients`
/// concurrent keep-alive connections, binary output. Returns a table.
///
/// # Errors
/// When the server cannot start or a request fails.
pub fn http_load(clients: usize, frames: usize) -> Result<String, String> {
    let rt = tokio::runtime::Runtime::new().map_err(|e| e.to_string())?;
    rt.block_on(async move {
        let addr = serve_loopback().await?;
        let mut out = format!("\nHTTP load: the built-in samples, {clients} concurrent keep-alive clients, binary output, clip frames as tracked points\n\n| sample | vertices | frames | seconds | frames/s | latency median ms | latency p95 ms | solves per frame | server solve median ms |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|\n");
        for (name, face) in [
            ("procedural", SampleFace::procedural(13_000)),
            ("face (ICT)", SampleFace::ict().map_err(|e| e.to_string())?),
        ] {
        let mut s = connect(addr).await?;
        let v = create_sample_session(&mut s, &face).await?;
        let id = v["id"].as_str().unwrap_or("").to_string();
        let vertices = v["uploaded_vertices"].as_u64().unwrap_or(0);
        let per = frames / clients;
        let t = Instant::now();
        let mut tasks = Vec::new();
        for c in 0..clients {
            let id = id.clone();
            let face = face.clone();
            tasks.push(tokio::spawn(async move {
                let mut s = connect(addr).await?;
                let mut lat = Vec::new();
                let mut solves = Vec::new();
                for k in 0..per {
                    let tt = (c * per + k) as f64 / 25.0 % samples::CLIP_SECONDS;
                    let pts = face.clip_points(tt);
                    let body = serde_json::json!({ "points": pts }).to_string();
                    let t1 = Instant::now();
                    let (status, b, iters, solve_ms) = request(&mut s, "POST", &format!("/v1/sessions/{id}/frames"), "application/octet-stream", &body).await?;
                    if status != 200 {
                        return Err(format!("frame: {status} {}", String::from_utf8_lossy(&b)));
                    }
                    lat.push(ms(t1));
                    solves.push((iters, solve_ms));
                }
                Ok::<(Vec<f64>, Vec<(f64, f64)>), String>((lat, solves))
            }));
        }
        let mut all = Vec::new();
        let mut solves = Vec::new();
        for t in tasks {
            let (l, s) = t.await.map_err(|e| e.to_string())??;
            all.extend(l);
            solves.extend(s);
        }
        let mean_iters = solves.iter().map(|s| s.0).sum::<f64>() / solves.len().max(1) as f64;
        let mut solve_ms: Vec<f64> = solves.iter().map(|s| s.1).collect();
        let solve_med = percentile(&mut solve_ms, 0.5);
        let secs = t.elapsed().as_secs_f64();
        let n = all.len();
        let med = percentile(&mut all.clone(), 0.5);
        let p95 = percentile(&mut all, 0.95);
        let _ = writeln!(
            out,
            "| {name} | {vertices} | {n} | {secs:.2} | {:.0} | {med:.2} | {p95:.2} | {mean_iters:.2} | {solve_med:.2} |",
            n as f64 / secs
        );
        }
        Ok(out)
    })
}
