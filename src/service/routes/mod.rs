//! The router: one file a resource.

pub(crate) mod animations;
pub(crate) mod frames;
pub(crate) mod health;
pub(crate) mod landmarks;
pub(crate) mod samples;
pub(crate) mod sessions;
pub(crate) mod stream;
pub(crate) mod tracks;
pub(crate) mod web;

use super::AppState;
use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::StatusCode;
use axum::middleware;
use axum::routing::get;
use std::time::Duration;

/// The OpenAPI document, embedded at build time.
pub const OPENAPI_YAML: &str = include_str!("../../../openapi/openapi.yaml");

/// Every route of the service as (method, path template), for the spec test.
pub const ROUTES: &[(&str, &str)] = &[
    ("get", "/"),
    ("get", "/viewer"),
    ("get", "/web/{file}"),
    ("get", "/healthz"),
    ("get", "/readyz"),
    ("get", "/metrics"),
    ("get", "/openapi.yaml"),
    ("post", "/v1/landmarks"),
    ("post", "/v1/sessions"),
    ("get", "/v1/sessions"),
    ("get", "/v1/sessions/{id}"),
    ("delete", "/v1/sessions/{id}"),
    ("get", "/v1/sessions/{id}/mesh"),
    ("post", "/v1/sessions/{id}/frames"),
    ("post", "/v1/sessions/{id}/animations"),
    ("get", "/v1/sessions/{id}/stream"),
    ("post", "/v1/sessions/{id}/tracks"),
    ("get", "/v1/sessions/{id}/tracks/{track}"),
    ("delete", "/v1/sessions/{id}/tracks/{track}"),
    ("post", "/v1/sessions/{id}/tracks/{track}/frames"),
    ("post", "/v1/sessions/{id}/tracks/{track}/animation"),
    ("get", "/v1/samples/photo.png"),
    ("get", "/v1/samples/{sample}/reference.png"),
    ("get", "/v1/samples/{sample}/frames/{file}"),
    ("get", "/v1/samples/{sample}/points"),
    ("get", "/v1/samples/{sample}/rigged.glb"),
];

/// Whether POSTs to the route template `path` carry frames (they count in
/// the tenant's `fps` quota).
pub(crate) fn takes_frames(path: &str) -> bool {
    matches!(
        path,
        "/v1/landmarks"
            | "/v1/sessions/{id}/frames"
            | "/v1/sessions/{id}/animations"
            | "/v1/sessions/{id}/tracks/{track}/frames"
            | "/v1/sessions/{id}/tracks/{track}/animation"
    )
}

/// Builds the router: health, the page and the contract are open; every
/// other route needs a key when keys are configured.
pub fn app(state: AppState) -> Router {
    let timeout = Duration::from_secs(state.config.request_timeout_secs.max(1));
    let open = Router::new()
        .route("/", get(web::page))
        .route("/viewer", get(web::page))
        .route("/web/{*file}", get(web::web_file))
        .route("/healthz", get(health::healthz))
        .route("/readyz", get(health::readyz))
        .route("/openapi.yaml", get(health::openapi));
    let keyed = api_routes().route_layer(middleware::from_fn_with_state(
        state.clone(),
        super::require_key,
    ));
    let mut router = open
        .merge(keyed)
        .layer(DefaultBodyLimit::max(state.config.max_body_bytes))
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            timeout,
        ))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            super::observe,
        ))
        .layer(tower_http::trace::TraceLayer::new_for_http());
    if let Some(cors) = cors(&state.config.cors_origins) {
        router = router.layer(cors);
    }
    router.with_state(state)
}

/// The CORS layer for an allow-list of origins; `None` (no CORS headers,
/// the default) when the list is empty.
fn cors(origins: &[String]) -> Option<tower_http::cors::CorsLayer> {
    use axum::http::{HeaderName, HeaderValue, Method, header};
    let allowed: Vec<HeaderValue> = origins
        .iter()
        .map(|o| o.trim())
        .filter(|o| !o.is_empty())
        .filter_map(|o| HeaderValue::from_str(o).ok())
        .collect();
    if allowed.is_empty() {
        return None;
    }
    // every x- header an answer may carry, so a page on an allowed origin can read them
    let exposed = [
        "x-converged",
        "x-face",
        "x-frame-count",
        "x-head-pose",
        "x-implausible",
        "x-implausible-reason",
        "x-iterations",
        "x-landmark-count",
        "x-max-displacement",
        "x-max-feature-error",
        "x-max-move",
        "x-missing-points",
        "x-neutral-revision",
        "x-pose-rms-px",
        "x-settled",
        "x-solve-ms",
        "x-target-count",
        "x-vertex-count",
        "retry-after",
    ]
    .map(HeaderName::from_static);
    Some(
        tower_http::cors::CorsLayer::new()
            .allow_origin(allowed)
            .allow_methods([Method::GET, Method::POST, Method::DELETE])
            .allow_headers([
                header::AUTHORIZATION,
                header::CONTENT_TYPE,
                header::ACCEPT,
                HeaderName::from_static("idempotency-key"),
            ])
            .expose_headers(exposed)
            .max_age(Duration::from_secs(600)),
    )
}

/// The routes that need a key (when keys are configured).
fn api_routes() -> Router<AppState> {
    use axum::routing::post;
    Router::new()
        .route("/metrics", get(health::metrics_text))
        .route("/v1/landmarks", post(landmarks::post_landmarks))
        .route(
            "/v1/sessions",
            post(sessions::create_session).get(sessions::list_sessions),
        )
        .route(
            "/v1/sessions/{id}",
            get(sessions::get_session).delete(sessions::delete_session),
        )
        .route("/v1/sessions/{id}/mesh", get(sessions::get_mesh))
        .route("/v1/sessions/{id}/frames", post(frames::post_frame))
        .route(
            "/v1/sessions/{id}/animations",
            post(animations::post_animation),
        )
        .route("/v1/sessions/{id}/stream", get(stream::open_stream))
        .route("/v1/sessions/{id}/tracks", post(tracks::create_track))
        .route(
            "/v1/sessions/{id}/tracks/{track}",
            get(tracks::get_track).delete(tracks::delete_track),
        )
        .route(
            "/v1/sessions/{id}/tracks/{track}/frames",
            post(tracks::post_track_frames),
        )
        .route(
            "/v1/sessions/{id}/tracks/{track}/animation",
            post(tracks::post_track_animation),
        )
        .route("/v1/samples/photo.png", get(samples::sample_photo))
        .route(
            "/v1/samples/{sample}/reference.png",
            get(samples::sample_reference),
        )
        .route(
            "/v1/samples/{sample}/frames/{file}",
            get(samples::sample_frame),
        )
        .route("/v1/samples/{sample}/points", get(samples::sample_points))
        .route(
            "/v1/samples/{sample}/rigged.glb",
            get(samples::sample_rigged),
        )
}
