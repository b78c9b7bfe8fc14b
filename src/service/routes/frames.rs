//! `POST /v1/sessions/{id}/frames`: one frame in, one frame out; or a
//! batch (`{"frames": [...]}`) in, its frames out in order.

use crate::engine::pipeline::{On, RigFrame, solve_batch};
use crate::service::AppState;
use crate::service::auth::Caller;
use crate::service::error::ApiError;
use crate::service::frame_json::{
    FittedWeights, FrameOutput, FrameRequest, Precision, frame_fields, stats_headers, to_input,
    weights_f32_le,
};
use crate::service::http::{
    glb_for, glb_response, json_body, not_acceptable, octet_response, positions_f32_le,
    require_targets,
};
use crate::service::negotiate::{self, Output};
use crate::service::routes::samples::{QueryResult, query};
use crate::service::routes::sessions::{recharge, session};
use crate::service::store::SessionEntry;
use axum::Extension;
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::{Value, json};

/// One solved frame in the negotiated format: its positions (and weights
/// in JSON, when the mesh has morph targets), or with
/// [`FrameOutput::Weights`] only the weights (JSON, little-endian f32, or
/// the asset posed by them as GLB).
pub(crate) fn frame_response(
    e: &SessionEntry,
    f: &RigFrame,
    output: Output,
    mode: FrameOutput,
    precision: Precision,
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
        Output::Json => {
            axum::Json(frame_fields(f, weights.as_ref(), mode, precision)).into_response()
        }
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
        Output::Json => axum::Json(frame_fields(
            f,
            Some(fitted),
            FrameOutput::Weights,
            Precision::default(),
        ))
        .into_response(),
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

/// The query of `POST …/frames`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct FramesQuery {
    /// Decimal places of JSON positions (0 to 9; default every digit).
    precision: Option<u8>,
}

/// `POST /v1/sessions/{id}/frames`
pub(crate) async fn post_frame(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    q: QueryResult<FramesQuery>,
    headers: HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Response, ApiError> {
    let precision = Precision::parse(query(q)?.precision)?;
    let output = negotiate::choose(headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()))
        .ok_or_else(not_acceptable)?;
    let body = body.map(|b| (is_batch(&b), b));
    if let Ok((true, _)) = &body {
        let req: FrameBatchRequest = json_body(&headers, body.map(|(_, b)| b))?;
        return post_batch(state, caller, id, (output, precision), req).await;
    }
    let req: FrameRequest = json_body(&headers, body.map(|(_, b)| b))?;
    let e = session(&state, &caller.tenant.key(&id)).await?;
    let mode = req.output.unwrap_or_default();
    if mode == FrameOutput::Weights {
        require_targets(&e, "output")?;
    }
    let input = to_input(&e.rig, &req, None)?;
    let st = state.clone();
    let resp = state
        .run_job(move || -> Result<Response, ApiError> {
            let f = e.rig.run(&input, On::pooled(req.stream.as_deref()))?;
            st.metrics.observe_frame(&f.frame.stats);
            let r = frame_response(&e, &f, output, mode, precision);
            let _ = recharge(&st, &e);
            r
        })
        .await??;
    Ok(resp)
}

/// A batch of frames for one stream, solved in order in one job.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct FrameBatchRequest {
    /// The frames, each as a single `/frames` request takes it (without
    /// `stream` and `output`, which are the batch's).
    pub frames: Vec<FrameRequest>,
    /// The stream the frames continue (as a single frame's `stream`).
    #[serde(default)]
    pub stream: Option<String>,
    /// `positions` (default) or `weights`, for every frame.
    #[serde(default)]
    pub output: Option<FrameOutput>,
    /// Exaggeration for frames that give none (default 1).
    #[serde(default)]
    pub exaggeration: Option<f64>,
}

/// Whether a `/frames` body is a batch: a JSON object with a `frames`
/// member. Anything else (also JSON that does not parse) goes to the
/// single-frame parser, which says what is wrong.
fn is_batch(body: &[u8]) -> bool {
    #[derive(Deserialize)]
    struct Probe {
        #[serde(default)]
        frames: Option<serde::de::IgnoredAny>,
    }
    serde_json::from_slice::<Probe>(body).is_ok_and(|p| p.frames.is_some())
}

/// Checks a batch and turns its frames into pipeline inputs.
fn batch_inputs(
    state: &AppState,
    e: &SessionEntry,
    output: Output,
    req: &FrameBatchRequest,
) -> Result<Vec<crate::engine::pipeline::CheckedInput>, ApiError> {
    if output == Output::Glb {
        return Err(ApiError::new(
            axum::http::StatusCode::NOT_ACCEPTABLE,
            "a batch of frames answers application/json or application/octet-stream; for a clip as one glTF use POST /v1/sessions/{id}/animations",
        ));
    }
    crate::service::routes::animations::check_frame_count(
        req.frames.len(),
        state.config.max_animation_frames,
    )?;
    if req.stream.as_ref().is_some_and(|s| s.chars().count() > 128) {
        return Err(ApiError::invalid("stream must be at most 128 characters").at("stream"));
    }
    let n = e.session().rest_positions().len();
    crate::service::routes::animations::check_clip_size(
        req.frames.len(),
        n,
        output,
        state.config.max_output_bytes,
    )?;
    if req.output == Some(FrameOutput::Weights) {
        require_targets(e, "output")?;
    }
    let mut inputs = Vec::with_capacity(req.frames.len());
    for (k, f) in req.frames.iter().enumerate() {
        for (given, field) in [
            (f.stream.is_some(), "stream"),
            (f.output.is_some(), "output"),
        ] {
            if given {
                return Err(ApiError::invalid(format!(
                    "frames[{k}]: {field} belongs to the batch, not to one of its frames"
                ))
                .at(format!("frames[{k}].{field}")));
            }
        }
        inputs.push(to_input(&e.rig, f, req.exaggeration).map_err(|err| err.in_frame(k))?);
    }
    Ok(inputs)
}

/// `POST /v1/sessions/{id}/frames` with `{"frames": [...]}`: the frames
/// solved in order on one stream, answered as `{"frames": [...]}` (each
/// as a single frame's JSON) or as the frames' buffers back to back.
async fn post_batch(
    state: AppState,
    caller: Caller,
    id: String,
    (output, precision): (Output, Precision),
    req: FrameBatchRequest,
) -> Result<Response, ApiError> {
    state
        .auth
        .debit(&caller, req.frames.len().saturating_sub(1));
    let e = session(&state, &caller.tenant.key(&id)).await?;
    let inputs = batch_inputs(&state, &e, output, &req)?;
    let mode = req.output.unwrap_or_default();
    let st = state.clone();
    state
        .run_job(move || -> Result<Response, ApiError> {
            let frames = solve_batch(&e.rig, &inputs, req.stream.as_deref())
                .map_err(|(k, err)| ApiError::from(err).in_frame(k))?;
            for f in &frames {
                st.metrics.observe_frame(&f.frame.stats);
            }
            let _ = recharge(&st, &e);
            batch_response(&e, &frames, output, mode, precision)
        })
        .await?
}

/// A solved batch: JSON `{"frames": [...]}`, or binary, the frames'
/// little-endian f32 positions (or weights) back to back, with the counts
/// and each frame's solves and convergence as comma-separated headers.
fn batch_response(
    e: &SessionEntry,
    frames: &[RigFrame],
    output: Output,
    mode: FrameOutput,
    precision: Precision,
) -> Result<Response, ApiError> {
    let weights: Vec<Option<FittedWeights>> = frames
        .iter()
        .map(|f| {
            (mode == FrameOutput::Weights || output == Output::Json)
                .then(|| e.weights(f))
                .flatten()
        })
        .collect();
    if output == Output::Json {
        let list: Vec<Value> = frames
            .iter()
            .zip(&weights)
            .map(|(f, w)| Value::Object(frame_fields(f, w.as_ref(), mode, precision)))
            .collect();
        return Ok(axum::Json(json!({ "frames": list })).into_response());
    }
    let (bytes, count) = match mode {
        FrameOutput::Positions => {
            let mut bytes = Vec::new();
            for f in frames {
                bytes.extend(positions_f32_le(&f.frame.positions));
            }
            (
                bytes,
                (
                    "x-vertex-count",
                    frames.first().map_or(0, |f| f.frame.positions.len()),
                ),
            )
        }
        FrameOutput::Weights => {
            let mut bytes = Vec::new();
            let mut targets = 0;
            for w in weights.iter().flatten() {
                targets = w.0.weights.len();
                bytes.extend(weights_f32_le(&w.0.weights));
            }
            (bytes, ("x-target-count", targets))
        }
    };
    let mut r = octet_response(bytes, &[("x-frame-count", frames.len()), count]);
    let list = |f: &dyn Fn(&RigFrame) -> String| frames.iter().map(f).collect::<Vec<_>>().join(",");
    for (name, v) in [
        (
            "x-iterations",
            list(&|f| f.frame.stats.iterations.to_string()),
        ),
        (
            "x-converged",
            list(&|f| f.frame.stats.converged.to_string()),
        ),
    ] {
        if let Ok(v) = axum::http::HeaderValue::from_str(&v) {
            r.headers_mut().insert(name, v);
        }
    }
    Ok(r)
}
