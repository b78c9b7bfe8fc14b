//! Prometheus metrics (text exposition at `/metrics`). Names follow
//! Prometheus conventions; labels are route templates, never session ids.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

/// Labels of request metrics.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    /// Route template, e.g. `/v1/sessions/{id}/frames`.
    pub route: String,
    /// HTTP method.
    pub method: String,
    /// Status code.
    pub status: u16,
}

/// Labels of latency histograms.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RouteLabels {
    /// Route template.
    pub route: String,
}

fn latency_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.0005, 2.0, 16))
}

/// All service metrics and their registry.
pub struct Metrics {
    registry: Registry,
    /// `visage_http_requests_total{route,method,status}`
    pub requests: Family<RequestLabels, Counter>,
    /// `visage_http_request_duration_seconds{route}`
    pub latency: Family<RouteLabels, Histogram, fn() -> Histogram>,
    /// `visage_sessions_active`
    pub sessions: Gauge,
    /// `visage_session_bytes`
    pub session_bytes: Gauge,
    /// `visage_solve_duration_seconds`
    pub solve: Histogram,
    /// `visage_solve_iterations`
    pub iterations: Histogram,
    /// `visage_session_build_duration_seconds`
    pub build: Histogram,
    /// `visage_sessions_evicted_total`
    pub evicted: Counter,
    /// `visage_store_definitions`
    pub definitions: Gauge,
    /// `visage_store_bytes`
    pub definition_bytes: Gauge,
    /// `visage_store_corrupt_total`
    pub store_corrupt: Counter,
    /// `visage_sessions_rebuilt_total`
    pub rebuilds: Counter,
    /// `visage_streams_open`: WebSocket streams open now.
    pub streams_open: Gauge,
    /// `visage_stream_frames_dropped`: stream frames replaced by a newer one before they were solved.
    pub stream_dropped: Counter,
    /// `visage_stream_detections`: stream images run through face detection (once a frame,
    /// whatever the number of sessions it drives).
    pub stream_detections: Counter,
    /// `visage_jobs_running`: CPU jobs holding a slot now.
    pub jobs_running: Gauge,
    /// `visage_jobs_waiting`: CPU jobs waiting for a slot now.
    pub jobs_waiting: Gauge,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Metrics")
    }
}

/// Registers `metric` under `name` with its `help` text; the metric.
fn metric<M: prometheus_client::registry::Metric + Clone>(
    registry: &mut Registry,
    name: &str,
    help: &str,
    metric: M,
) -> M {
    registry.register(name, help, metric.clone());
    metric
}

/// The WebSocket streams' metrics: open, frames dropped, detections.
fn stream_metrics(r: &mut Registry) -> (Gauge, Counter, Counter) {
    let streams_open = metric(
        r,
        "visage_streams_open",
        "WebSocket streams open now",
        Gauge::default(),
    );
    let stream_dropped = metric(
        r,
        "visage_stream_frames_dropped",
        "Stream frames replaced by a newer one before they were solved (latest wins)",
        Counter::default(),
    );
    let stream_detections = metric(
        r,
        "visage_stream_detections",
        "Stream images run through face detection (once a frame, however many sessions it drives)",
        Counter::default(),
    );
    (streams_open, stream_dropped, stream_detections)
}

/// The definition store's metrics: definitions, bytes, corrupt, rebuilds.
fn store_metrics(r: &mut Registry) -> (Gauge, Gauge, Counter, Counter) {
    let definitions = metric(
        r,
        "visage_store_definitions",
        "Session definitions in the store",
        Gauge::default(),
    );
    let definition_bytes = metric(
        r,
        "visage_store_bytes",
        "Bytes of session definitions in the store",
        Gauge::default(),
    );
    let store_corrupt = metric(
        r,
        "visage_store_corrupt",
        "Stored definitions found unreadable",
        Counter::default(),
    );
    let rebuilds = metric(
        r,
        "visage_sessions_rebuilt",
        "Sessions rebuilt from their stored definition (after a restart or an eviction)",
        Counter::default(),
    );
    (definitions, definition_bytes, store_corrupt, rebuilds)
}

impl Default for Metrics {
    fn default() -> Self {
        let r = &mut Registry::default();
        let (streams_open, stream_dropped, stream_detections) = stream_metrics(r);
        let jobs_running = metric(
            r,
            "visage_jobs_running",
            "CPU jobs holding a slot now",
            Gauge::default(),
        );
        let jobs_waiting = metric(
            r,
            "visage_jobs_waiting",
            "CPU jobs waiting for a slot now",
            Gauge::default(),
        );
        let (definitions, definition_bytes, store_corrupt, rebuilds) = store_metrics(r);
        let requests = metric(
            r,
            "visage_http_requests",
            "HTTP requests by route, method and status",
            Family::<RequestLabels, Counter>::default(),
        );
        let latency = metric(
            r,
            "visage_http_request_duration_seconds",
            "HTTP request latency by route",
            Family::<RouteLabels, Histogram, fn() -> Histogram>::new_with_constructor(
                latency_histogram as fn() -> Histogram,
            ),
        );
        let sessions = metric(
            r,
            "visage_sessions_active",
            "Live deformation sessions",
            Gauge::default(),
        );
        let session_bytes = metric(
            r,
            "visage_session_bytes",
            "Bytes held by live sessions",
            Gauge::default(),
        );
        let solve = metric(
            r,
            "visage_solve_duration_seconds",
            "Time to solve one frame",
            Histogram::new(exponential_buckets(0.0005, 2.0, 14)),
        );
        let iterations = metric(
            r,
            "visage_solve_iterations",
            "Linear solves per frame",
            Histogram::new([1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 20.0, 30.0, 50.0]),
        );
        let build = metric(
            r,
            "visage_session_build_duration_seconds",
            "Time to import, build and factor a session",
            Histogram::new(exponential_buckets(0.005, 2.0, 14)),
        );
        let evicted = metric(
            r,
            "visage_sessions_evicted",
            "Sessions evicted to stay within the memory budget",
            Counter::default(),
        );
        Metrics {
            registry: std::mem::take(r),
            requests,
            latency,
            sessions,
            session_bytes,
            solve,
            iterations,
            build,
            evicted,
            definitions,
            definition_bytes,
            store_corrupt,
            rebuilds,
            jobs_running,
            jobs_waiting,
            streams_open,
            stream_dropped,
            stream_detections,
        }
    }
}

impl Metrics {
    /// Records one solved frame: its solve time (seconds) and fixed-point
    /// iterations.
    pub fn observe_frame(&self, stats: &crate::engine::deform::FrameStats) {
        self.solve.observe(stats.solve_ms / 1e3);
        self.iterations.observe(stats.iterations as f64);
    }

    /// Text exposition format.
    pub fn encode(&self) -> String {
        let mut s = String::new();
        let _ = prometheus_client::encoding::text::encode(&mut s, &self.registry);
        s
    }
}
