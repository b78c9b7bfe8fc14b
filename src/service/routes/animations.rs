//! `POST /v1/sessions/{id}/animations`: a whole clip as one answer.

use crate::engine::pipeline::RigFrame;
use crate::output::animation::Encoding;
use crate::service::AppState;
use crate::service::auth::Caller;
use crate::service::error::ApiError;
use crate::service::frame_json::{
    FrameOutput, FrameRequest, Precision, frame_fields, to_input, weights_f32_le,
};
use crate::service::http::{
    glb_response, json_body, not_acceptable, octet_response, positions_f32_le, require_targets,
};
use crate::service::negotiate::{self, Output};
use crate::service::routes::sessions::session;
use crate::service::store::SessionEntry;
use axum::Extension;
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::{Value, json};

/// A whole clip.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct AnimationRequest {
    /// Frames per second of the clip (default 25).
    #[serde(default)]
    pub fps: Option<f64>,
    /// The frames, each as `/frames` takes it.
    pub frames: Vec<FrameRequest>,
    /// `basis` (default), `frames`, or `rig` (the mesh's own morph
    /// targets, driven by fitted weights).
    #[serde(default)]
    pub encoding: Encoding,
    /// Largest vertex error of the basis encoding, as a fraction of the
    /// bounding-box diagonal (default 1e-4).
    #[serde(default)]
    pub tolerance: Option<f64>,
    /// Exaggeration for frames that give none (default 1).
    #[serde(default)]
    pub exaggeration: Option<f64>,
}

/// `POST /v1/sessions/{id}/animations`
pub(crate) async fn post_animation(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Response, ApiError> {
    let output = negotiate::choose_from(
        headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()),
        &negotiate::OFFERED_GLB_FIRST,
    )
    .ok_or_else(not_acceptable)?;
    let req: AnimationRequest = json_body(&headers, body)?;
    state
        .auth
        .debit(&caller, req.frames.len().saturating_sub(1));
    let e = session(&state, &caller.tenant.key(&id)).await?;
    let fps = req.fps.unwrap_or(crate::output::animation::DEFAULT_FPS);
    if !(fps.is_finite() && fps > 0.0 && fps <= 1000.0) {
        return Err(ApiError::invalid(format!("fps = {fps} must be in (0, 1000]")).at("fps"));
    }
    check_frame_count(req.frames.len(), state.config.max_animation_frames)?;
    let tol = req
        .tolerance
        .unwrap_or(crate::output::animation::DEFAULT_BASIS_TOLERANCE);
    if !(tol.is_finite() && tol > 0.0 && tol <= 0.1) {
        return Err(ApiError::invalid(format!(
            "tolerance = {tol} must be in (0, 0.1] (a fraction of the bounding-box diagonal)"
        ))
        .at("tolerance"));
    }
    let n = e.session().rest_positions().len();
    let max_out = state.config.max_output_bytes;
    check_clip_size(req.frames.len(), n, output, max_out)?;
    if req.encoding == Encoding::Rig {
        require_targets(&e, "encoding")?;
    }
    let mut inputs = Vec::with_capacity(req.frames.len());
    for (k, f) in req.frames.iter().enumerate() {
        if f.output.is_some() {
            return Err(ApiError::invalid(
                "output is a /frames option; a clip's frames give their weights with \"encoding\": \"rig\"",
            )
            .at(format!("frames[{k}].output")));
        }
        inputs.push(to_input(&e.rig, f, req.exaggeration).map_err(|err| err.in_frame(k))?);
    }
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let st = state.clone();
    state
        .run_job(move || -> Result<Response, ApiError> {
            let frames = crate::engine::pipeline::solve_clip(&e.rig, &inputs, threads)
                .map_err(|(k, err)| ApiError::from(err).in_frame(k))?;
            for f in &frames {
                st.metrics.observe_frame(&f.frame.stats);
            }
            clip_response(&e, frames, output, req.encoding, tol, fps, max_out)
        })
        .await?
}

/// Refuses an empty list of frames (422) and one longer than `limit` (413).
///
/// # Errors
/// As above, naming `frames`.
pub(crate) fn check_frame_count(count: usize, limit: usize) -> Result<(), ApiError> {
    if count > limit {
        return Err(ApiError::too_large(format!(
            "frames has {count} entries, more than the limit of {limit} per request"
        ))
        .at("frames"));
    }
    if count == 0 {
        return Err(ApiError::invalid("frames is empty").at("frames"));
    }
    Ok(())
}

/// Refuses, before any solve, a clip whose solved positions (f64, 24 bytes
/// a vertex a frame, the encoders' working set) or whose encoded answer
/// (JSON about 72 bytes a vertex a frame, binary 12) would pass the output
/// limit. A GLB's encoded size is checked again after encoding.
///
/// # Errors
/// 413 naming `frames`.
pub(crate) fn check_clip_size(
    frames: usize,
    n: usize,
    output: Output,
    max_out: usize,
) -> Result<(), ApiError> {
    let per = match output {
        Output::Json => 72,
        Output::Binary => 12,
        Output::Glb => 0,
    };
    let working = frames.saturating_mul(n).saturating_mul(24);
    let encoded = frames.saturating_mul(n).saturating_mul(per);
    let need = working.max(encoded);
    if need > max_out {
        return Err(ApiError::too_large(format!(
            "{frames} frames of {n} vertices need about {need} bytes (solved positions and the encoded answer), more than the output limit of {max_out} bytes; send fewer frames per request"
        ))
        .at("frames"));
    }
    Ok(())
}

/// Encodes a solved clip by `output`: JSON frames, concatenated binary
/// buffers, or one animated GLB (`encoding`, basis `tolerance` as a fraction
/// of the diagonal; the head pose as the root node's rotation and
/// translation channels), bounded by `max_out` bytes.
///
/// # Errors
/// 413 when the GLB is over `max_out`.
pub(crate) fn clip_response(
    e: &SessionEntry,
    frames: Vec<RigFrame>,
    output: Output,
    encoding: crate::output::animation::Encoding,
    tol: f64,
    fps: f64,
    max_out: usize,
) -> Result<Response, ApiError> {
    let count = frames.len();
    let n = e.session().rest_positions().len();
    if encoding == Encoding::Rig {
        return rig_clip_response(e, &frames, output, fps, max_out);
    }
    Ok(match output {
        Output::Json => {
            let list: Vec<Value> = frames
                .iter()
                .map(|f| {
                    Value::Object(frame_fields(
                        f,
                        e.weights(f).as_ref(),
                        FrameOutput::Positions,
                        Precision::default(),
                    ))
                })
                .collect();
            axum::Json(json!({"fps": fps, "frames": list})).into_response()
        }
        Output::Binary => {
            let mut bytes = Vec::with_capacity(count * n * 12);
            for f in &frames {
                bytes.extend(positions_f32_le(&f.frame.positions));
            }
            let mut r = bytes.into_response();
            let h = r.headers_mut();
            h.insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/octet-stream"),
            );
            h.insert("x-frame-count", HeaderValue::from(count));
            h.insert("x-vertex-count", HeaderValue::from(n));
            r
        }
        Output::Glb => {
            let poses: Option<Vec<crate::engine::pipeline::HeadPose>> = frames
                .iter()
                .map(|f| f.head_pose)
                .collect::<Option<Vec<_>>>();
            let positions: Vec<Vec<[f64; 3]>> =
                frames.into_iter().map(|f| f.frame.positions).collect();
            let rest = e.session().rest_positions();
            let morph = match encoding {
                Encoding::Frames => crate::output::animation::MorphSet::frames(
                    rest,
                    &positions,
                    0.01 * tol * e.session().summary().diagonal,
                ),
                Encoding::Basis | Encoding::Rig => crate::output::animation::MorphSet::basis(
                    rest,
                    &positions,
                    tol * e.session().summary().diagonal,
                ),
            };
            let glb = crate::output::gltf::animated_glb(
                e.gltf.as_ref(),
                &e.mesh,
                rest,
                &morph,
                fps,
                poses.as_deref(),
            )
            .map_err(ApiError::internal)?;
            if glb.len() > max_out {
                return Err(ApiError::too_large(format!(
                    "the animation GLB would be {} bytes, more than the output limit of {max_out} bytes; use encoding basis or fewer frames",
                    glb.len()
                )));
            }
            let mut r = glb_response(glb);
            let h = r.headers_mut();
            h.insert("x-frame-count", HeaderValue::from(count));
            h.insert("x-morph-targets", HeaderValue::from(morph.targets.len()));
            h.insert(
                "x-encoding",
                HeaderValue::from_static(match encoding {
                    Encoding::Frames => "frames",
                    Encoding::Basis | Encoding::Rig => "basis",
                }),
            );
            if let Ok(v) = HeaderValue::from_str(&format!("{:e}", morph.max_error)) {
                h.insert("x-max-error", v);
            }
            r
        }
    })
}

/// A clip on the avatar's own rig: per frame the fitted weights of the
/// mesh's targets, as JSON `{fps, targets, frames: [{weights, stats}]}`,
/// little-endian f32 (`x-frame-count` × `x-target-count`), or the uploaded
/// asset with one weight animation (GLB).
///
/// # Errors
/// 422 without morph targets; 413 when the GLB is over `max_out`.
fn rig_clip_response(
    e: &SessionEntry,
    frames: &[RigFrame],
    output: Output,
    fps: f64,
    max_out: usize,
) -> Result<Response, ApiError> {
    let fit = require_targets(e, "encoding")?;
    let fitted: Vec<_> = frames.iter().filter_map(|f| e.weights(f)).collect();
    Ok(match output {
        Output::Json => {
            let list: Vec<Value> = frames
                .iter()
                .zip(&fitted)
                .map(|(f, w)| {
                    Value::Object(frame_fields(
                        f,
                        Some(w),
                        FrameOutput::Weights,
                        Precision::default(),
                    ))
                })
                .collect();
            axum::Json(json!({"fps": fps, "targets": fit.names(), "frames": list})).into_response()
        }
        Output::Binary => {
            let bytes: Vec<u8> = fitted
                .iter()
                .flat_map(|(w, _)| weights_f32_le(&w.weights))
                .collect();
            octet_response(
                bytes,
                &[
                    ("x-frame-count", frames.len()),
                    ("x-target-count", fit.names().len()),
                ],
            )
        }
        Output::Glb => {
            let poses: Option<Vec<crate::engine::pipeline::HeadPose>> =
                frames.iter().map(|f| f.head_pose).collect();
            let weights: Vec<Vec<f32>> = fitted.into_iter().map(|(w, _)| w.weights).collect();
            let glb = crate::output::gltf::rig_clip(
                e.gltf.as_ref(),
                &e.mesh,
                &weights,
                fps,
                poses.as_deref(),
            )
            .map_err(ApiError::internal)?;
            if glb.len() > max_out {
                return Err(ApiError::too_large(format!(
                    "the animation GLB would be {} bytes, more than the output limit of {max_out} bytes; send fewer frames",
                    glb.len()
                )));
            }
            let mut r = glb_response(glb);
            let h = r.headers_mut();
            h.insert("x-frame-count", HeaderValue::from(frames.len()));
            h.insert("x-morph-targets", HeaderValue::from(fit.names().len()));
            h.insert("x-encoding", HeaderValue::from_static("rig"));
            r
        }
    })
}
