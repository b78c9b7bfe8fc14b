//! `/healthz`, `/readyz`, `/metrics` and `/openapi.yaml`.

use super::OPENAPI_YAML;
use crate::service::AppState;
use crate::service::auth::{Caller, Role};
use crate::service::error::ApiError;
use axum::Extension;
use axum::extract::State;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use std::sync::atomic::Ordering;

pub(crate) async fn healthz() -> impl IntoResponse {
    axum::Json(serde_json::json!({"status": "ok"}))
}

pub(crate) async fn readyz(State(state): State<AppState>) -> Response {
    if state.ready.load(Ordering::SeqCst) {
        let (sessions, bytes) = state.store.usage();
        axum::Json(
            serde_json::json!({"status": "ready", "sessions": sessions, "session_bytes": bytes}),
        )
        .into_response()
    } else {
        ApiError::busy("shutting down", 5).into_response()
    }
}

/// `/metrics`: for an admin key when keys are configured (403 for a user).
pub(crate) async fn metrics_text(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
) -> Response {
    if caller.role != Role::Admin {
        return ApiError::new(
            axum::http::StatusCode::FORBIDDEN,
            "/metrics is for admin keys; this key's role is user",
        )
        .into_response();
    }
    state.refresh_gauges();
    let mut r = state.metrics.encode().into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
    );
    r
}

pub(crate) async fn openapi() -> Response {
    let mut r = OPENAPI_YAML.into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/yaml"),
    );
    r
}
