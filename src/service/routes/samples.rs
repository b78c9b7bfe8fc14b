//! `/v1/samples/...`: the built-in sample face's reference image, clip
//! frames and ground-truth points.

use crate::service::AppState;
use crate::service::error::ApiError;
use axum::extract::{Path, State};
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use serde_json::json;
use std::sync::Arc;

pub(crate) fn png_response(bytes: Vec<u8>) -> Response {
    let mut r = bytes.into_response();
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static("image/png"));
    r
}

/// A query string as parsed by axum, or why not.
pub(crate) type QueryResult<T> =
    Result<axum::extract::Query<T>, axum::extract::rejection::QueryRejection>;

/// The parsed query, or a 400 problem naming what was wrong.
pub(crate) fn query<T>(q: QueryResult<T>) -> Result<T, ApiError> {
    q.map(|axum::extract::Query(v)| v)
        .map_err(|err| ApiError::bad_request(format!("query string: {err}")))
}

/// Query of the sample clip routes: `?motion=head` turns the head.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SampleQuery {
    /// `none` (default) or `head`.
    #[serde(default)]
    pub motion: crate::samples::ClipMotion,
}

pub(crate) fn sample_kind(name: &str) -> Result<crate::samples::SampleKind, ApiError> {
    crate::samples::SampleKind::parse(name).ok_or_else(|| {
        ApiError::not_found(format!(
            "there is no built-in sample '{name}'; the samples are 'face' (the ICT-FaceKit face) and 'procedural'"
        ))
    })
}

pub(crate) async fn clip(
    state: &AppState,
    name: &str,
    motion: crate::samples::ClipMotion,
) -> Result<Arc<crate::samples::SampleClip>, ApiError> {
    let kind = sample_kind(name)?;
    let st = state.clone();
    state.run_job(move || st.sample_clip(kind, motion)).await?
}

/// `GET /v1/samples/{sample}/reference.png`
pub(crate) async fn sample_reference(
    State(state): State<AppState>,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    let kind = sample_kind(&name)?;
    let st = state.clone();
    let png = state
        .run_job(move || -> Result<Vec<u8>, ApiError> {
            let face = st.sample(kind)?;
            Ok(crate::samples::png(&face.render(&face.mesh.positions)))
        })
        .await??;
    Ok(png_response(png))
}

/// `GET /v1/samples/photo.png`: a real face photo (public domain) to try `/v1/landmarks` and
/// detection tracks on.
pub(crate) async fn sample_photo() -> Response {
    png_response(crate::samples::PHOTO_PNG.to_vec())
}

/// `GET /v1/samples/{sample}/rigged.glb`: the sample face with ARKit-named
/// demo morph targets, to upload as a rigged avatar.
pub(crate) async fn sample_rigged(
    State(state): State<AppState>,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    let kind = sample_kind(&name)?;
    let st = state.clone();
    let glb = state.run_job(move || st.sample_rigged(kind)).await??;
    Ok(crate::service::http::glb_response(glb.as_ref().clone()))
}

/// `GET /v1/samples/{sample}/frames/{n}.png`
pub(crate) async fn sample_frame(
    State(state): State<AppState>,
    Path((name, file)): Path<(String, String)>,
    q: QueryResult<SampleQuery>,
) -> Result<Response, ApiError> {
    let q = query(q)?;
    let (n, jpeg) = file
        .strip_suffix(".png")
        .map(|n| (n, false))
        .or_else(|| file.strip_suffix(".jpg").map(|n| (n, true)))
        .and_then(|(n, jpeg)| Some((n.parse::<usize>().ok()?, jpeg)))
        .filter(|&(n, _)| n < crate::samples::CLIP_FRAMES)
        .ok_or_else(|| {
            ApiError::not_found(format!(
                "frame '{file}' does not exist; the clip has frames 0.png to {}.png (or .jpg)",
                crate::samples::CLIP_FRAMES - 1
            ))
        })?;
    let c = clip(&state, &name, q.motion).await?;
    let bytes = state
        .run_job(move || {
            c.frame_image(n).map(|i| {
                if jpeg {
                    crate::samples::jpeg(&i)
                } else {
                    crate::samples::png(&i)
                }
            })
        })
        .await?
        .ok_or_else(|| ApiError::not_found("no such frame"))?;
    if jpeg {
        let mut r = bytes.into_response();
        r.headers_mut()
            .insert(header::CONTENT_TYPE, HeaderValue::from_static("image/jpeg"));
        return Ok(r);
    }
    Ok(png_response(bytes))
}

/// `GET /v1/samples/{sample}/points`
pub(crate) async fn sample_points(
    State(state): State<AppState>,
    Path(name): Path<String>,
    q: QueryResult<SampleQuery>,
) -> Result<Response, ApiError> {
    let q = query(q)?;
    let c = clip(&state, &name, q.motion).await?;
    Ok(axum::Json(json!({
        "sample": c.face.kind.name(),
        "motion": match c.motion {
            crate::samples::ClipMotion::None => "none",
            crate::samples::ClipMotion::Head => "head",
        },
        "vertices": c.face.mesh.positions.len(),
        "fps": 25,
        "frames": crate::samples::CLIP_FRAMES,
        "width": c.face.camera.width,
        "height": c.face.camera.height,
        "feature_names": crate::samples::FEATURE_NAMES,
        "features": c.face.features,
        "reference_points": c.face.reference_points,
        "points": c.points,
    }))
    .into_response())
}

/// Clip options of a track animation (query string).
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct AnimationQuery {
    /// Frames per second (default 25).
    pub fps: Option<f64>,
    /// `basis` (default) or `frames`.
    pub encoding: Option<crate::output::animation::Encoding>,
    /// Basis tolerance, fraction of the diagonal (default 1e-4).
    pub tolerance: Option<f64>,
}
