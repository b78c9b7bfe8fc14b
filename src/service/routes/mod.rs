//! The router: one file a resource.

pub(crate) mod animations;
pub(crate) mod frames;
pub(crate) mod health;
pub(crate) mod landmarks;
pub(crate) mod samples;
pub(crate) mod sessions;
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

/// Builds the router.
pub fn app(state: AppState) -> Router {
    use axum::routing::post;
    let timeout = Duration::from_secs(state.config.request_timeout_secs.max(1));
    Router::new()
        .route("/", get(web::page))
        .route("/viewer", get(web::page))
        .route("/web/{*file}", get(web::web_file))
        .route("/healthz", get(health::healthz))
        .route("/readyz", get(health::readyz))
        .route("/metrics", get(health::metrics_text))
        .route("/openapi.yaml", get(health::openapi))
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
        .layer(DefaultBodyLimit::max(state.config.max_body_bytes))
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            timeout,
        ))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            super::observe,
        ))
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}
