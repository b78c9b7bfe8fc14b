//! `POST /v1/sessions/{id}/frames`: one frame in, one frame out.

use crate::engine::pipeline::RigFrame;
use crate::service::AppState;
use crate::service::error::ApiError;
use crate::service::frame_json::{
    FittedWeights, FrameOutput, FrameRequest, frame_fields, stats_headers, to_input, weights_f32_le,
};
use crate::service::http::{
    glb_for, glb_response, json_body, not_acceptable, octet_response, positions_f32_le,
    require_targets,
};
use crate::service::negotiate::{self, Output};
use crate::service::routes::sessions::{recharge, session};
use crate::service::store::SessionEntry;
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, header};
use axum::response::{IntoResponse, Response};

/// One solved frame in the negotiated format: its positions (and weights
/// in JSON, when the mesh has morph targets), or with
/// [`FrameOutput::Weights`] only the weights (JSON, little-endian f32, or
/// the asset posed by them as GLB).
pub(crate) fn frame_response(
    e: &SessionEntry,
    f: &RigFrame,
    output: Output,
    mode: FrameOutput,
) -> Result<Response, ApiError> {
    // only answers that carry weights pay for the fit
    let weights = (mode == FrameOutput::Weights || output == Output::Json)
        .then(|| e.weights(f))
        .flatten();
    if mode == FrameOutput::Weights {
        require_targets(e, "output")?;
        if let Some(fitted) = &weights {
            return weights_response(e, f, fitted, output);
        }
    }
    Ok(match output {
        Output::Json => axum::Json(frame_fields(f, weights.as_ref(), mode)).into_response(),
        Output::Binary => {
            let mut r = octet_response(
                positions_f32_le(&f.frame.positions),
                &[("x-vertex-count", f.frame.positions.len())],
            );
            stats_headers(r.headers_mut(), f);
            r
        }
        Output::Glb => {
            let mut r = glb_response(glb_for(e, &f.frame.positions, f.head_pose.as_ref())?);
            stats_headers(r.headers_mut(), f);
            r
        }
    })
}

/// A frame's weights alone: JSON `{weights, stats}`, little-endian f32
/// with the stats as headers, or the asset posed by its own targets.
pub(crate) fn weights_response(
    e: &SessionEntry,
    f: &RigFrame,
    fitted: &FittedWeights,
    output: Output,
) -> Result<Response, ApiError> {
    let w = &fitted.0;
    Ok(match output {
        Output::Json => {
            axum::Json(frame_fields(f, Some(fitted), FrameOutput::Weights)).into_response()
        }
        Output::Binary => {
            let mut r = octet_response(
                weights_f32_le(&w.weights),
                &[("x-target-count", w.weights.len())],
            );
            stats_headers(r.headers_mut(), f);
            r
        }
        Output::Glb => {
            let glb = crate::output::gltf::rig_pose(
                e.gltf.as_ref(),
                &e.mesh,
                &w.weights,
                f.head_pose.as_ref(),
            )
            .map_err(ApiError::internal)?;
            let mut r = glb_response(glb);
            stats_headers(r.headers_mut(), f);
            r
        }
    })
}

/// `POST /v1/sessions/{id}/frames`
pub async fn post_frame(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Response, ApiError> {
    let output = negotiate::choose(headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()))
        .ok_or_else(not_acceptable)?;
    let req: FrameRequest = json_body(&headers, body)?;
    let e = session(&state, &id).await?;
    let mode = req.output.unwrap_or_default();
    if mode == FrameOutput::Weights {
        require_targets(&e, "output")?;
    }
    let input = to_input(&e.rig, &req, None)?;
    let st = state.clone();
    let resp = state
        .run_job(move || -> Result<Response, ApiError> {
            let f = e.rig.frame_pooled(&input, req.stream.as_deref())?;
            st.metrics.solve.observe(f.frame.stats.solve_ms / 1e3);
            st.metrics
                .iterations
                .observe(f.frame.stats.iterations as f64);
            let r = frame_response(&e, &f, output, mode);
            let _ = recharge(&st, &e);
            r
        })
        .await??;
    Ok(resp)
}
