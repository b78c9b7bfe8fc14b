//! `/v1/sessions/{id}/tracks/{track}/animation`: a track's frames as one
//! clip, from images sent with the request (`POST`) or from the frames the
//! track has answered (`GET`).

use crate::service::AppState;
use crate::service::auth::Caller;
use crate::service::error::ApiError;
use crate::service::http::{content_type, not_acceptable, require_targets};
use crate::service::negotiate;
use crate::service::routes::samples::{AnimationQuery, QueryResult, query};
use crate::service::routes::tracks::{advance, find_track, idempotency_key, read_images};
use axum::Extension;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::Response;

/// `POST /v1/sessions/{id}/tracks/{track}/animation`: a multipart body of
/// frame images (or one image), tracked in order, returned as one clip
/// (animated GLB by default).
pub(crate) async fn post_track_animation(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path((id, track)): Path<(String, String)>,
    q: QueryResult<AnimationQuery>,
    req: Request,
) -> Result<Response, ApiError> {
    let q = query(q)?;
    let accept = req
        .headers()
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let output = negotiate::choose_from(accept.as_deref(), &negotiate::OFFERED_GLB_FIRST)
        .ok_or_else(not_acceptable)?;
    let (fps, tol) = clip_options(q.fps, q.tolerance)?;
    let ct = content_type(req.headers());
    let key = idempotency_key(req.headers())?;
    let e = crate::service::routes::sessions::session(&state, &caller.tenant.key(&id)).await?;
    if q.encoding == Some(crate::output::animation::Encoding::Rig) {
        require_targets(&e, "encoding")?;
    }
    let t = find_track(&state, &e, &id, &track).await?;
    let (images, _) = read_images(&ct, req, &state).await?;
    state.auth.debit(&caller, images.len().saturating_sub(1));
    let limit = state.config.max_animation_frames;
    if images.len() > limit {
        return Err(ApiError::too_large(format!(
            "the body holds {} frames, more than the limit of {limit} per request",
            images.len()
        ))
        .at("frames"));
    }
    let max_out = state.config.max_output_bytes;
    crate::service::routes::animations::check_clip_size(
        images.len(),
        e.session().rest_positions().len(),
        output,
        max_out,
    )?;
    let guard = t.state.clone().lock_owned().await;
    let st = state.clone();
    state
        .run_job(move || -> Result<Response, ApiError> {
            let mut guard = guard;
            let frames = advance(&st, &e, (&id, &t), key.as_deref(), &mut guard, &images)?
                .into_iter()
                .map(|d| d.frame)
                .collect();
            crate::service::routes::animations::clip_response(
                &e,
                frames,
                output,
                q.encoding.unwrap_or_default(),
                tol,
                fps,
                max_out,
            )
        })
        .await?
}

/// A clip's frame rate and basis tolerance, checked, with their defaults.
fn clip_options(fps: Option<f64>, tolerance: Option<f64>) -> Result<(f64, f64), ApiError> {
    let fps = fps.unwrap_or(crate::output::animation::DEFAULT_FPS);
    if !(fps.is_finite() && fps > 0.0 && fps <= 1000.0) {
        return Err(ApiError::invalid(format!("fps = {fps} must be in (0, 1000]")).at("fps"));
    }
    let tol = tolerance.unwrap_or(crate::output::animation::DEFAULT_BASIS_TOLERANCE);
    if !(tol.is_finite() && tol > 0.0 && tol <= 0.1) {
        return Err(
            ApiError::invalid(format!("tolerance = {tol} must be in (0, 0.1]")).at("tolerance"),
        );
    }
    Ok((fps, tol))
}

/// The query of `GET …/tracks/{track}/animation`.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct KeptClipQuery {
    /// Frames per second (default 25).
    fps: Option<f64>,
    /// `basis` (default), `frames` or `rig`.
    encoding: Option<crate::output::animation::Encoding>,
    /// Basis tolerance, fraction of the diagonal (default 1e-4).
    tolerance: Option<f64>,
    /// The first frame's number (as answers number them, from 1); default the first kept.
    from: Option<usize>,
    /// The last frame's number; default the last kept.
    to: Option<usize>,
}

/// `GET /v1/sessions/{id}/tracks/{track}/animation`: the frames this track
/// has answered (its latest `keep_track_frames`, held by this replica),
/// solved again into one clip, as `POST …/animation` answers. 409 when the
/// track holds no frames in the range.
pub(crate) async fn get_track_animation(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path((id, track)): Path<(String, String)>,
    q: QueryResult<KeptClipQuery>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let q = query(q)?;
    let accept = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok());
    let output =
        negotiate::choose_from(accept, &negotiate::OFFERED_GLB_FIRST).ok_or_else(not_acceptable)?;
    let (fps, tol) = clip_options(q.fps, q.tolerance)?;
    if let (Some(from), Some(to)) = (q.from, q.to)
        && from > to
    {
        return Err(ApiError::invalid(format!("from = {from} is after to = {to}")).at("from"));
    }
    let e = crate::service::routes::sessions::session(&state, &caller.tenant.key(&id)).await?;
    if q.encoding == Some(crate::output::animation::Encoding::Rig) {
        require_targets(&e, "encoding")?;
    }
    let t = find_track(&state, &e, &id, &track).await?;
    let (kept, span) = match t.kept.lock() {
        Ok(k) => (k.select(q.from, q.to), k.span()),
        Err(_) => return Err(ApiError::internal("a track's kept frames were poisoned")),
    };
    let Some(first) = kept.first().map(|(k, _)| *k) else {
        let held = match span {
            Some((a, b)) => format!("it holds frames {a} to {b}"),
            None => "it holds none: post frames to its /frames first (a track resumed on another replica, or after a restart, starts with none)".into(),
        };
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            format!("track '{track}' has no kept frames in the range asked for; {held}"),
        ));
    };
    let last = kept.last().map_or(first, |(k, _)| *k);
    let max_out = state.config.max_output_bytes;
    crate::service::routes::animations::check_clip_size(
        kept.len(),
        e.session().rest_positions().len(),
        output,
        max_out,
    )?;
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    state
        .run_job(move || -> Result<Response, ApiError> {
            let frames: Vec<_> = kept.into_iter().map(|(_, f)| f).collect();
            let solved = crate::engine::pipeline::solve_handle_frames(&e.rig, &frames, threads)
                .map_err(|(k, err)| ApiError::from(err).in_frame(k))?;
            let mut r = crate::service::routes::animations::clip_response(
                &e,
                solved,
                output,
                q.encoding.unwrap_or_default(),
                tol,
                fps,
                max_out,
            )?;
            let range = format!("{first}-{last}");
            if let Ok(v) = HeaderValue::from_str(&range) {
                r.headers_mut().insert("x-frame-range", v);
            }
            Ok(r)
        })
        .await?
}
