//! The router: one file a resource.

pub(crate) mod animations;
pub(crate) mod frames;
pub(crate) mod health;
pub(crate) mod landmarks;
pub(crate) mod samples;
pub(crate) mod sessions;
pub(crate) mod stream;
pub(crate) mod track_clips;
pub(crate) mod tracks;
pub(crate) mod web;

use super::AppState;
use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::handler::Handler;
use axum::http::StatusCode;
use axum::middleware;
use axum::routing::{MethodFilter, MethodRouter, on};
use std::time::Duration;

/// The OpenAPI document, embedded at build time.
pub const OPENAPI_YAML: &str = include_str!("../../../openapi/openapi.yaml");

/// The HTTP methods the service routes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Verb {
    Get,
    Post,
    Delete,
}

impl Verb {
    fn filter(self) -> MethodFilter {
        match self {
            Verb::Get => MethodFilter::GET,
            Verb::Post => MethodFilter::POST,
            Verb::Delete => MethodFilter::DELETE,
        }
    }
    fn name(self) -> &'static str {
        match self {
            Verb::Get => "get",
            Verb::Post => "post",
            Verb::Delete => "delete",
        }
    }
}

/// Whether a route needs a key (when keys are configured).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Access {
    Open,
    Keyed,
}

/// One route: method, path in the router's syntax (`{*file}` for a
/// wildcard), access, and its handler.
struct Route {
    verb: Verb,
    path: &'static str,
    access: Access,
    handler: MethodRouter<AppState>,
}

fn route<H, T>(verb: Verb, path: &'static str, access: Access, handler: H) -> Route
where
    H: Handler<T, AppState>,
    T: 'static,
{
    Route {
        verb,
        path,
        access,
        handler: on(verb.filter(), handler),
    }
}

/// Every route of the service: the one table the router is built from and
/// the route list is read from.
fn table() -> Vec<Route> {
    use Access::{Keyed, Open};
    use Verb::{Delete, Get, Post};
    vec![
        route(Get, "/", Open, web::page),
        route(Get, "/viewer", Open, web::page),
        route(Get, "/web/{*file}", Open, web::web_file),
        route(Get, "/healthz", Open, health::healthz),
        route(Get, "/readyz", Open, health::readyz),
        route(Get, "/openapi.yaml", Open, health::openapi),
        route(Get, "/metrics", Keyed, health::metrics_text),
        route(Post, "/v1/landmarks", Keyed, landmarks::post_landmarks),
        route(Post, "/v1/sessions", Keyed, sessions::create_session),
        route(Get, "/v1/sessions", Keyed, sessions::list_sessions),
        route(Get, "/v1/sessions/{id}", Keyed, sessions::get_session),
        route(Delete, "/v1/sessions/{id}", Keyed, sessions::delete_session),
        route(Get, "/v1/sessions/{id}/mesh", Keyed, sessions::get_mesh),
        route(Post, "/v1/sessions/{id}/frames", Keyed, frames::post_frame),
        route(
            Post,
            "/v1/sessions/{id}/animations",
            Keyed,
            animations::post_animation,
        ),
        route(Get, "/v1/sessions/{id}/stream", Keyed, stream::open_stream),
        route(
            Post,
            "/v1/sessions/{id}/tracks",
            Keyed,
            tracks::create_track,
        ),
        route(
            Get,
            "/v1/sessions/{id}/tracks/{track}",
            Keyed,
            tracks::get_track,
        ),
        route(
            Delete,
            "/v1/sessions/{id}/tracks/{track}",
            Keyed,
            tracks::delete_track,
        ),
        route(
            Post,
            "/v1/sessions/{id}/tracks/{track}/frames",
            Keyed,
            tracks::post_track_frames,
        ),
        route(
            Post,
            "/v1/sessions/{id}/tracks/{track}/animation",
            Keyed,
            track_clips::post_track_animation,
        ),
        route(
            Get,
            "/v1/sessions/{id}/tracks/{track}/animation",
            Keyed,
            track_clips::get_track_animation,
        ),
        route(Get, "/v1/samples/photo.png", Keyed, samples::sample_photo),
        route(
            Get,
            "/v1/samples/{sample}/reference.png",
            Keyed,
            samples::sample_reference,
        ),
        route(
            Get,
            "/v1/samples/{sample}/frames/{file}",
            Keyed,
            samples::sample_frame,
        ),
        route(
            Get,
            "/v1/samples/{sample}/points",
            Keyed,
            samples::sample_points,
        ),
        route(
            Get,
            "/v1/samples/{sample}/rigged.glb",
            Keyed,
            samples::sample_rigged,
        ),
    ]
}

/// Every route of the service as (method, OpenAPI path template, open to
/// callers without a key), read from the table the router is built from.
pub fn routes() -> Vec<(&'static str, String, bool)> {
    table()
        .into_iter()
        .map(|r| {
            (
                r.verb.name(),
                r.path.replace("{*", "{"),
                r.access == Access::Open,
            )
        })
        .collect()
}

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
    let (mut open, mut keyed) = (Router::new(), Router::new());
    for r in table() {
        match r.access {
            Access::Open => open = open.route(r.path, r.handler),
            Access::Keyed => keyed = keyed.route(r.path, r.handler),
        }
    }
    let keyed = keyed.route_layer(middleware::from_fn_with_state(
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
