//! The HTTP service: a thin axum layer over the engine.
//!
//! * [`app`] builds the router from an [`AppState`] (tests drive it on a real
//!   socket at `127.0.0.1:0`).
//! * [`error::ApiError`] is the one error type; every rejection, including
//!   unknown routes, wrong methods, over-limit bodies and timeouts, leaves as
//!   RFC 9457 `application/problem+json`.
//! * CPU-heavy work (import, factorisation, solves, GLB encoding) runs on the
//!   blocking pool behind a semaphore, so health checks answer while big
//!   sessions build; past the queue bound requests get 503 + `Retry-After`.
//! * Definitions and track states live in a [`persist::Definitions`] store
//!   (a directory, an S3 bucket through [`persist::s3`], or memory). Replicas that
//!   share one store are interchangeable: any of them builds a session it
//!   does not hold from its definition, resumes a track from its stored
//!   state, and notices a deletion within `store_recheck_ms`. Routing is
//!   left to a load balancer hashing the session id (`deploy/nginx.conf`).

pub mod auth;
pub mod error;
mod frame_json;
mod http;
mod ids;
mod jobs;
pub mod metrics;
pub mod negotiate;
pub mod persist;
mod recipe;
mod routes;
mod spec;
pub mod store;
pub mod tenant;

pub use routes::{OPENAPI_YAML, app, routes};

use crate::samples::{ClipMotion, SampleClip, SampleFace, SampleKind};
use axum::extract::{MatchedPath, Request, State};
use axum::http::{StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use error::ApiError;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};
use tokio::sync::Semaphore;

tokio::task_local! {
    /// The tenant whose request the current task serves (set by the key
    /// check), so the job pool can take tenants in turn.
    static JOB_TENANT: Arc<str>;
}

/// Why the service could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// The definition store could not be opened.
    #[error(transparent)]
    Store(#[from] persist::PersistError),
    /// The keys file could not be read or parsed.
    #[error("API keys: {0}")]
    Keys(#[from] auth::KeyFileError),
    /// A non-loopback address without keys or `--insecure-no-auth`.
    #[error(
        "{0} is not a loopback address and no API keys are configured: set VISAGE_API_KEYS_FILE (see docs/security.md; `visage key --tenant NAME` makes a key), or pass --insecure-no-auth to serve every client as one open tenant"
    )]
    Open(std::net::SocketAddr),
}

/// Service configuration (flags and environment).
#[derive(Debug, Clone, clap::Args)]
pub struct Config {
    /// Address to listen on.
    #[arg(long, env = "VISAGE_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: String,
    /// Largest request body, bytes.
    #[arg(long, env = "VISAGE_MAX_BODY_BYTES", default_value_t = 64 << 20)]
    pub max_body_bytes: usize,
    /// Largest mesh, vertices.
    #[arg(long, env = "VISAGE_MAX_VERTICES", default_value_t = 2_000_000)]
    pub max_vertices: usize,
    /// Memory budget for all sessions, bytes; least-recently-used sessions are evicted past it.
    #[arg(long, env = "VISAGE_MAX_SESSION_BYTES", default_value_t = 2 << 30)]
    pub max_session_bytes: usize,
    /// CPU-heavy jobs (builds, solves) running at once; 0 = number of cores.
    #[arg(long, env = "VISAGE_MAX_CONCURRENT_SOLVES", default_value_t = 0)]
    pub max_concurrent_solves: usize,
    /// Jobs allowed to wait for a slot before requests get 503.
    #[arg(long, env = "VISAGE_MAX_QUEUE", default_value_t = 256)]
    pub max_queue: usize,
    /// Request timeout, seconds.
    #[arg(long, env = "VISAGE_REQUEST_TIMEOUT_SECS", default_value_t = 120)]
    pub request_timeout_secs: u64,
    /// Most frames in one animation request.
    #[arg(long, env = "VISAGE_MAX_ANIMATION_FRAMES", default_value_t = 3000)]
    pub max_animation_frames: usize,
    /// Frames a track keeps for `GET …/tracks/{t}/animation` (its latest;
    /// about 25 bytes a handle each, in this replica's memory). 0 keeps none.
    #[arg(long, env = "VISAGE_KEEP_TRACK_FRAMES", default_value_t = 1500)]
    pub keep_track_frames: usize,
    /// Largest response body an animation may produce, bytes.
    #[arg(long, env = "VISAGE_MAX_OUTPUT_BYTES", default_value_t = 512 << 20)]
    pub max_output_bytes: usize,
    /// Where session definitions are kept: `file://<directory>`,
    /// `s3://<bucket>/<prefix>` (credentials and endpoint from the standard
    /// AWS variables) or `memory:` (nothing survives a restart). The library
    /// default is `memory:`; the binary's is `file://./visage-data`.
    #[arg(long, env = "VISAGE_STORE", default_value = "file://./visage-data")]
    pub store: String,
    /// Largest total size of stored definitions, bytes; past it a create
    /// answers 507.
    #[arg(long, env = "VISAGE_STORE_MAX_BYTES", default_value_t = 10 << 30)]
    pub store_max_bytes: u64,
    /// Milliseconds a replica trusts that a session it holds is still
    /// stored; past it the next request checks the store (a `stat` or a
    /// `HEAD`), so a session deleted through another replica stops
    /// answering here within this bound. 0 checks on every request.
    #[arg(long, env = "VISAGE_STORE_RECHECK_MS", default_value_t = 1000)]
    pub store_recheck_ms: u64,
    /// Default vertex count of `{"sample": "procedural"}`.
    #[arg(long, env = "VISAGE_SAMPLE_VERTICES", default_value_t = 13_000)]
    pub sample_vertices: usize,
    /// Seconds a client has to send a request's headers (also closes idle
    /// keep-alive connections).
    #[arg(long, env = "VISAGE_HEADER_TIMEOUT_SECS", default_value_t = 10)]
    pub header_timeout_secs: u64,
    /// Open connections at most (kept below the file-descriptor limit);
    /// past it new connections wait in the listen backlog.
    #[arg(long, env = "VISAGE_MAX_CONNECTIONS", default_value_t = 512)]
    pub max_connections: usize,
    /// Seconds `/readyz` answers 503 after SIGTERM before the listener
    /// closes, so an orchestrator sees the drain.
    #[arg(long, env = "VISAGE_DRAIN_SECS", default_value_t = 5)]
    pub drain_secs: u64,
    /// Seconds requests in flight get after the drain before the process
    /// exits anyway.
    #[arg(long, env = "VISAGE_SHUTDOWN_GRACE_SECS", default_value_t = 20)]
    pub shutdown_grace_secs: u64,
    /// File of API keys, one `TENANT ROLE SHA256HEX [quota=value ...]` a
    /// line (docs/security.md). With it, every route but health, the page
    /// and the contract needs `Authorization: Bearer <key>`.
    #[arg(long, env = "VISAGE_API_KEYS_FILE")]
    pub api_keys_file: Option<std::path::PathBuf>,
    /// Seconds between re-reads of the keys file (it is also re-read on
    /// SIGHUP); 0 re-reads only on SIGHUP.
    #[arg(long, env = "VISAGE_API_KEYS_RELOAD_SECS", default_value_t = 10)]
    pub api_keys_reload_secs: u64,
    /// Serve without keys on a non-loopback address (every client is one
    /// open tenant). Without keys the service otherwise binds only loopback.
    #[arg(long, env = "VISAGE_INSECURE_NO_AUTH")]
    pub insecure_no_auth: bool,
    /// Origins that browsers may call the API from (CORS), comma-separated,
    /// e.g. `https://app.example.com`; empty (the default) sends no CORS
    /// headers, so only same-origin pages can read answers.
    #[arg(long, env = "VISAGE_CORS_ORIGINS", value_delimiter = ',')]
    pub cors_origins: Vec<String>,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            addr: "127.0.0.1:8080".into(),
            max_body_bytes: 64 << 20,
            max_vertices: 2_000_000,
            max_session_bytes: 2 << 30,
            max_concurrent_solves: 0,
            max_queue: 256,
            request_timeout_secs: 120,
            max_animation_frames: 3000,
            keep_track_frames: 1500,
            max_output_bytes: 512 << 20,
            sample_vertices: 13_000,
            store: "memory:".into(),
            store_max_bytes: 10 << 30,
            store_recheck_ms: 1000,
            header_timeout_secs: 10,
            max_connections: 512,
            drain_secs: 5,
            shutdown_grace_secs: 20,
            api_keys_file: None,
            api_keys_reload_secs: 10,
            insecure_no_auth: false,
            cors_origins: Vec::new(),
        }
    }
}

/// Shared state of all handlers.
#[derive(Debug)]
pub struct Shared {
    /// Configuration in force.
    pub config: Config,
    /// Live sessions.
    pub store: store::SessionStore,
    /// Prometheus metrics.
    pub metrics: metrics::Metrics,
    /// Bounds CPU-heavy jobs to the cores we have, so a burst of builds
    /// cannot starve frames or the async workers; tenants take free slots
    /// in turn.
    jobs: Arc<jobs::FairPool>,
    /// Jobs waiting for a slot (all tenants').
    pub waiting: AtomicUsize,
    /// API keys and quotas.
    pub auth: auth::Auth,
    /// The built-in sample faces (ICT, procedural at the configured size),
    /// built on first use.
    samples: [OnceLock<Arc<SampleFace>>; 2],
    /// The sample clips (solved frames and ground truth) per face and head
    /// motion, built on first use.
    clips: [OnceLock<Arc<SampleClip>>; 4],
    /// The sample faces as rigged GLBs (demo morph targets), built on first
    /// use.
    rigged: [OnceLock<Arc<Vec<u8>>>; 2],
    /// Cleared when shutdown starts, so `/readyz` drains traffic.
    pub ready: AtomicBool,
    /// Session definitions (what rebuilds a session after a restart).
    pub definitions: persist::Definitions,
    /// One async lock per session being rebuilt, so concurrent requests
    /// share one build.
    building: std::sync::Mutex<std::collections::HashMap<String, Arc<tokio::sync::Mutex<()>>>>,
    /// This process's random id: the writer of the track states it stores,
    /// so that it can tell when another replica has moved a track on.
    pub instance: String,
}

/// Handle to the shared state.
pub type AppState = Arc<Shared>;

impl Shared {
    /// State for `config`, opening its definition store and reading its
    /// keys file.
    ///
    /// # Errors
    /// When `config.store` is not a known URL or its directory cannot be
    /// opened, or the keys file cannot be read or parsed.
    pub fn try_new(config: Config) -> Result<AppState, StartError> {
        let definitions = persist::Definitions::open(&config.store, config.store_max_bytes)?;
        let auth = match &config.api_keys_file {
            Some(path) => auth::Auth::from_file(path)?,
            None => auth::Auth::open(),
        };
        Ok(Self::with_parts(config, definitions, auth))
    }

    /// State for `config`; a store that cannot be opened is logged and
    /// replaced by `memory:`, and a keys file that cannot be read refuses
    /// every key until it can (use [`Shared::try_new`] to refuse instead).
    pub fn new(config: Config) -> AppState {
        let definitions = persist::Definitions::open(&config.store, config.store_max_bytes)
            .unwrap_or_else(|e| {
                tracing::error!(error = %e, "definition store unavailable; keeping definitions in memory");
                persist::Definitions::memory(config.store_max_bytes)
            });
        let auth = match &config.api_keys_file {
            Some(path) => auth::Auth::from_file(path).unwrap_or_else(|e| {
                tracing::error!(error = %e, "keys file unusable; every key is refused until it is fixed");
                auth::Auth::closed(path)
            }),
            None => auth::Auth::open(),
        };
        Self::with_parts(config, definitions, auth)
    }

    fn with_parts(config: Config, definitions: persist::Definitions, auth: auth::Auth) -> AppState {
        let permits = if config.max_concurrent_solves == 0 {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2)
        } else {
            config.max_concurrent_solves
        };
        let state = Arc::new(Shared {
            store: store::SessionStore::new(config.max_session_bytes),
            metrics: metrics::Metrics::default(),
            jobs: jobs::FairPool::new(permits, config.max_queue),
            waiting: AtomicUsize::new(0),
            auth,
            samples: Default::default(),
            clips: Default::default(),
            rigged: Default::default(),
            ready: AtomicBool::new(true),
            definitions,
            building: Default::default(),
            instance: ids::new_id(),
            config,
        });
        state.refresh_gauges();
        state
    }

    /// The rebuild lock of session `id`.
    pub(crate) fn building_gate(&self, id: &str) -> Arc<tokio::sync::Mutex<()>> {
        let mut g = self.building.lock().unwrap_or_else(|p| p.into_inner());
        g.entry(id.to_string()).or_default().clone()
    }

    /// Drops the rebuild lock of `id` once nobody holds or waits for it.
    pub(crate) fn release_gate(&self, id: &str) {
        let mut g = self.building.lock().unwrap_or_else(|p| p.into_inner());
        if g.get(id).is_some_and(|m| Arc::strong_count(m) <= 2) {
            g.remove(id);
        }
    }

    /// A built-in sample face (built once; the procedural one at
    /// `config.sample_vertices`). CPU work of up to ~100 ms on first use.
    ///
    /// # Errors
    /// 500 if the compiled-in ICT asset did not parse (a test guards it).
    pub fn sample(&self, kind: SampleKind) -> Result<Arc<SampleFace>, ApiError> {
        let slot = &self.samples[kind as usize];
        if let Some(f) = slot.get() {
            return Ok(f.clone());
        }
        let face = match kind {
            SampleKind::Face => SampleFace::ict().map_err(|e| {
                ApiError::internal(format!("the built-in ICT face did not load: {e}"))
            })?,
            SampleKind::Procedural => SampleFace::procedural(self.config.sample_vertices),
        };
        Ok(slot.get_or_init(|| Arc::new(face)).clone())
    }

    /// A sample clip (built once per face and motion; CPU work of about a
    /// second on the ICT face, so call it from a job).
    ///
    /// # Errors
    /// As [`Shared::sample`], or a deformation error.
    pub fn sample_clip(
        &self,
        kind: SampleKind,
        motion: ClipMotion,
    ) -> Result<Arc<SampleClip>, ApiError> {
        let slot = &self.clips[kind as usize * 2 + motion as usize];
        if let Some(c) = slot.get() {
            return Ok(c.clone());
        }
        let clip = SampleClip::new(self.sample(kind)?, motion)?;
        Ok(slot.get_or_init(|| Arc::new(clip)).clone())
    }

    /// A sample face as a rigged GLB (built once per face: a factorisation
    /// and nine solves, so call it from a job).
    ///
    /// # Errors
    /// As [`Shared::sample`], or a deformation error.
    pub fn sample_rigged(&self, kind: SampleKind) -> Result<Arc<Vec<u8>>, ApiError> {
        let slot = &self.rigged[kind as usize];
        if let Some(g) = slot.get() {
            return Ok(g.clone());
        }
        let glb =
            crate::samples::rigged::rigged_glb(self.sample(kind)?.as_ref()).map_err(
                |e| match e {
                    crate::samples::rigged::RiggedError::Deform(d) => ApiError::from(d),
                    crate::samples::rigged::RiggedError::Write(w) => ApiError::internal(w),
                },
            )?;
        Ok(slot.get_or_init(|| Arc::new(glb)).clone())
    }

    /// Runs CPU-heavy `f` on the blocking pool once a job slot is free
    /// (tenants take slots in turn: see [`jobs`]).
    ///
    /// The wait is counted by a drop guard, so a request that is dropped
    /// while it waits (client gone, timeout) gives its place back; the
    /// permit moves into the blocking task and lives exactly as long as
    /// the CPU work, even when the request is cancelled meanwhile.
    ///
    /// # Errors
    /// 503 when the tenant's queue is full; 500 if the job panicked.
    pub async fn run_job<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, ApiError> {
        /// Uncounts a waiting job however its wait ends.
        struct Waiting<'a>(
            &'a AtomicUsize,
            &'a prometheus_client::metrics::gauge::Gauge,
        );
        impl Drop for Waiting<'_> {
            fn drop(&mut self) {
                self.0.fetch_sub(1, Ordering::SeqCst);
                self.1.dec();
            }
        }
        self.waiting.fetch_add(1, Ordering::SeqCst);
        self.metrics.jobs_waiting.inc();
        let waiting = Waiting(&self.waiting, &self.metrics.jobs_waiting);
        let tenant = JOB_TENANT
            .try_with(Arc::clone)
            .unwrap_or_else(|_| Arc::from(tenant::PUBLIC));
        let permit = self.jobs.acquire(&tenant).await.map_err(|queued| {
            ApiError::busy(
                format!("{queued} of your jobs are already waiting for a CPU slot; retry shortly"),
                1,
            )
        })?;
        drop(waiting);
        /// Cancels the job's token if the request is dropped before the
        /// job finishes (client gone, request timeout).
        struct CancelOnDrop(Option<crate::engine::cancel::Token>);
        impl Drop for CancelOnDrop {
            fn drop(&mut self) {
                if let Some(t) = self.0.take() {
                    t.cancel();
                }
            }
        }
        let token = crate::engine::cancel::Token::default();
        let mut guard = CancelOnDrop(Some(token.clone()));
        /// Counts a job as running for as long as the CPU work lasts.
        struct Running(prometheus_client::metrics::gauge::Gauge);
        impl Drop for Running {
            fn drop(&mut self) {
                self.0.dec();
            }
        }
        self.metrics.jobs_running.inc();
        let running = Running(self.metrics.jobs_running.clone());
        let out = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let _running = running;
            crate::engine::cancel::scope(Some(token), f)
        })
        .await
        .map_err(ApiError::internal);
        guard.0 = None;
        out
    }

    pub(crate) fn refresh_gauges(&self) {
        let (n, bytes) = self.store.usage();
        self.metrics.sessions.set(n as i64);
        self.metrics.session_bytes.set(bytes as i64);
        let (d, dbytes) = self.definitions.usage();
        self.metrics.definitions.set(d as i64);
        self.metrics.definition_bytes.set(dbytes as i64);
    }
}

/// Checks the request's API key and puts its [`auth::Caller`] into the
/// request. A frame route takes its first frame from the tenant's rate
/// quota here, before the body is read, so a flood is refused cheaply.
async fn require_key(State(state): State<AppState>, mut req: Request, next: Next) -> Response {
    let stream = req
        .extensions()
        .get::<MatchedPath>()
        .is_some_and(|p| p.as_str() == "/v1/sessions/{id}/stream");
    let token = stream
        .then(|| access_token(req.uri().query().unwrap_or("")))
        .flatten();
    let caller = match state
        .auth
        .authenticate_or_token(req.headers(), token.as_deref())
    {
        Ok(c) => c,
        Err(e) => return e.into_response(),
    };
    let frames = req.method() == axum::http::Method::POST
        && req
            .extensions()
            .get::<MatchedPath>()
            .is_some_and(|p| routes::takes_frames(p.as_str()));
    if frames && let Err(e) = state.auth.charge_frames(&caller, 1) {
        return e.into_response();
    }
    let tenant: Arc<str> = Arc::from(caller.tenant.name());
    req.extensions_mut().insert(caller);
    JOB_TENANT.scope(tenant, next.run(req)).await
}

/// The `access_token` parameter of a query string, percent-decoded.
fn access_token(query: &str) -> Option<String> {
    query.split('&').find_map(|kv| {
        let v = kv.strip_prefix("access_token=")?;
        let bytes = v.as_bytes();
        let mut out = Vec::with_capacity(bytes.len());
        let mut i = 0;
        while i < bytes.len() {
            match bytes[i] {
                b'%' if i + 2 < bytes.len() => {
                    let hex = std::str::from_utf8(&bytes[i + 1..i + 3]).ok()?;
                    out.push(u8::from_str_radix(hex, 16).ok()?);
                    i += 3;
                }
                b'+' => {
                    out.push(b' ');
                    i += 1;
                }
                b => {
                    out.push(b);
                    i += 1;
                }
            }
        }
        String::from_utf8(out).ok()
    })
}

/// Records request metrics and turns any bare error response (unknown
/// route, wrong method, body limit, timeout) into problem+json.
async fn observe(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_else(|| "unmatched".into());
    // a bounded label: a client-chosen method never becomes a new series
    let method = match *req.method() {
        axum::http::Method::GET => "GET",
        axum::http::Method::POST => "POST",
        axum::http::Method::PUT => "PUT",
        axum::http::Method::DELETE => "DELETE",
        axum::http::Method::HEAD => "HEAD",
        axum::http::Method::OPTIONS => "OPTIONS",
        axum::http::Method::PATCH => "PATCH",
        _ => "other",
    }
    .to_string();
    // a request that came with a body may leave part of it unread when it
    // is refused early (an unknown session or track before a 500 KB image);
    // the connection then cannot be reused, so the answer says so, and a
    // keep-alive client does not send its next request into a closing
    // connection
    let has_body = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.trim() != "0")
        || req.headers().contains_key(header::TRANSFER_ENCODING);
    let t = Instant::now();
    let mut resp = next.run(req).await;
    let status = resp.status();
    let is_problem = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/problem+json"));
    if (status.is_client_error() || status.is_server_error()) && !is_problem {
        let detail = match status {
            StatusCode::NOT_FOUND => "no such route; see /openapi.yaml".to_string(),
            StatusCode::METHOD_NOT_ALLOWED => format!("{method} is not allowed on {route}"),
            StatusCode::PAYLOAD_TOO_LARGE => format!(
                "the request body is larger than the limit of {} bytes",
                state.config.max_body_bytes
            ),
            StatusCode::REQUEST_TIMEOUT => format!(
                "the request took longer than {} s",
                state.config.request_timeout_secs
            ),
            s => s.canonical_reason().unwrap_or("error").to_string(),
        };
        let headers = resp.headers().clone();
        resp = ApiError::new(status, detail).into_response();
        if let Some(allow) = headers.get(header::ALLOW) {
            resp.headers_mut().insert(header::ALLOW, allow.clone());
        }
    }
    if has_body && (status.is_client_error() || status.is_server_error()) {
        resp.headers_mut().insert(
            header::CONNECTION,
            axum::http::HeaderValue::from_static("close"),
        );
    }
    state
        .metrics
        .requests
        .get_or_create(&metrics::RequestLabels {
            route: route.clone(),
            method,
            status: status.as_u16(),
        })
        .inc();
    state
        .metrics
        .latency
        .get_or_create(&metrics::RouteLabels { route })
        .observe(t.elapsed().as_secs_f64());
    resp
}

/// Binds `config.addr` and serves until SIGTERM or Ctrl-C, finishing
/// requests in flight.
///
/// # Errors
/// When the address cannot be bound, the store or the keys file cannot be
/// opened, or the address is not loopback and no keys are configured
/// (without `--insecure-no-auth`).
pub async fn serve(config: Config) -> std::io::Result<()> {
    let listener = tokio::net::TcpListener::bind(&config.addr).await?;
    let addr = listener.local_addr()?;
    let open = config.api_keys_file.is_none();
    if open && !addr.ip().is_loopback() && !config.insecure_no_auth {
        return Err(std::io::Error::other(StartError::Open(addr)));
    }
    let state = Shared::try_new(config).map_err(std::io::Error::other)?;
    match state.auth.file() {
        None if addr.ip().is_loopback() => tracing::warn!(
            %addr,
            "no API keys configured: open to every client of this machine (set VISAGE_API_KEYS_FILE to require keys)"
        ),
        None => {
            tracing::warn!(%addr, "--insecure-no-auth: open to every client that reaches this address")
        }
        Some(path) => tracing::info!(keys_file = %path.display(), "API keys required"),
    }
    tracing::info!(%addr, "visage listening");
    let (n, bytes) = state.definitions.usage();
    tracing::info!(store = %state.definitions.describe(), definitions = n, bytes, "session store opened");
    if state.definitions.shared() {
        tokio::spawn(refresh_store_index(Arc::downgrade(&state)));
    }
    if state.auth.enabled() {
        tokio::spawn(reload_keys(Arc::downgrade(&state)));
    }
    serve_listener(listener, state, shutdown_signal()).await
}

/// Reads the keys file again on SIGHUP and every `api_keys_reload_secs`.
async fn reload_keys(state: std::sync::Weak<Shared>) {
    let every = state.upgrade().map_or(0, |s| s.config.api_keys_reload_secs);
    #[cfg(unix)]
    let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()).ok();
    loop {
        let tick = async {
            if every == 0 {
                std::future::pending::<()>().await;
            }
            tokio::time::sleep(Duration::from_secs(every)).await;
        };
        #[cfg(unix)]
        let signal = async {
            match hup.as_mut() {
                Some(h) => {
                    h.recv().await;
                }
                None => std::future::pending::<()>().await,
            }
        };
        #[cfg(not(unix))]
        let signal = std::future::pending::<()>();
        let why = tokio::select! { () = tick => "interval", () = signal => "SIGHUP" };
        let Some(st) = state.upgrade() else { return };
        match st.auth.reload() {
            Ok(n) if why == "SIGHUP" => tracing::info!(keys = n, "keys file re-read (SIGHUP)"),
            Ok(_) => {}
            Err(e) => tracing::error!(error = %e, "keys file not re-read; the keys in force stay"),
        }
    }
}

/// Lists the store every minute, so that what other replicas wrote or
/// deleted counts in the byte limit and the gauges.
async fn refresh_store_index(state: std::sync::Weak<Shared>) {
    let mut every = tokio::time::interval(Duration::from_secs(60));
    every.tick().await;
    loop {
        every.tick().await;
        let Some(st) = state.upgrade() else { return };
        let s = st.clone();
        match tokio::task::spawn_blocking(move || s.definitions.refresh()).await {
            Ok(Ok(())) => st.refresh_gauges(),
            Ok(Err(e)) => tracing::warn!(error = %e, "listing the session store failed"),
            Err(e) => tracing::warn!(error = %e, "listing the session store panicked"),
        }
    }
}

/// Serves `state` on `listener` until `shutdown` completes, then drains:
/// `/readyz` answers 503 for `drain_secs` while connections are still
/// accepted, the listener closes, and requests in flight get
/// `shutdown_grace_secs` before this returns anyway.
///
/// Each connection gets a header-read timeout (a slow or idle client is
/// closed after `header_timeout_secs`), and at most `max_connections` are
/// open at once (the semaphore is taken before `accept`, so excess clients
/// wait in the kernel's backlog instead of exhausting file descriptors).
///
/// # Errors
/// Only from the listener's own accept errors that are not per-connection.
pub async fn serve_listener(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> std::io::Result<()> {
    use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
    let router = app(state.clone());
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let connections = Arc::new(Semaphore::new(state.config.max_connections.max(1)));
    let header_timeout = Duration::from_secs(state.config.header_timeout_secs.max(1));
    let mut shutdown = std::pin::pin!(shutdown);
    let mut drain_until: Option<tokio::time::Instant> = None;
    loop {
        let deadline = async {
            match drain_until {
                Some(t) => tokio::time::sleep_until(t).await,
                None => std::future::pending().await,
            }
        };
        let accept = async {
            let permit = connections.clone().acquire_owned().await;
            (permit, listener.accept().await)
        };
        tokio::select! {
            () = &mut shutdown, if drain_until.is_none() => {
                state.ready.store(false, Ordering::SeqCst);
                tracing::info!(drain_secs = state.config.drain_secs, "SIGTERM: /readyz is 503; draining");
                drain_until = Some(tokio::time::Instant::now() + Duration::from_secs(state.config.drain_secs));
            }
            () = deadline => break,
            (permit, accepted) = accept => {
                let Ok(permit) = permit else { break };
                let (stream, _) = match accepted {
                    Ok(s) => s,
                    Err(e) => {
                        // per-connection errors (e.g. EMFILE, reset): back off, go on
                        tracing::warn!(error = %e, "accept failed");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                };
                let service = hyper_util::service::TowerToHyperService::new(router.clone());
                let watcher = graceful.watcher();
                tokio::spawn(async move {
                    let _permit = permit;
                    // HTTP/1.1 with upgrades (the WebSocket stream); an upgraded connection
                    // leaves hyper, and its stream closes itself when the drain starts
                    let mut builder = hyper_util::server::conn::auto::Builder::new(TokioExecutor::new()).http1_only();
                    builder.http1().timer(TokioTimer::new()).header_read_timeout(header_timeout);
                    let conn = builder.serve_connection_with_upgrades(TokioIo::new(stream), service);
                    let _ = watcher.watch(conn).await;
                });
            }
        }
    }
    drop(listener);
    tracing::info!("listener closed; finishing requests in flight");
    let grace = Duration::from_secs(state.config.shutdown_grace_secs);
    if tokio::time::timeout(grace, graceful.shutdown())
        .await
        .is_err()
    {
        tracing::warn!("requests still running after the grace period; exiting anyway");
    }
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
