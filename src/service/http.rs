//! Helpers shared by the routes: bodies, content types, images, binary
//! answers and the error mappings of lookups and the store.

use crate::service::error::{ApiError, parse_json};
use crate::service::negotiate::{self};
use crate::service::persist::PersistError;
use crate::service::store::{Missing, SessionEntry};
use axum::body::Bytes;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

pub(crate) fn content_type(headers: &HeaderMap) -> String {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase()
}

pub(crate) fn body_error(e: axum::extract::rejection::BytesRejection) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(format!("the request body is too large: {e}"))
    } else {
        ApiError::bad_request(format!("could not read the request body: {e}"))
    }
}

pub(crate) fn missing(id: &str, m: Missing) -> ApiError {
    match m {
        Missing::Unknown => ApiError::not_found(format!(
            "session '{id}' does not exist (it may have been deleted)"
        )),
        Missing::Evicted => ApiError::not_found(format!(
            "session '{id}' was evicted to stay within the session memory budget; create it again"
        )),
    }
}

/// Largest image accepted (pixels), for the reference image and frames.
pub(super) const MAX_IMAGE_PIXELS: u64 = 40_000_000;

pub(crate) fn decode_image(bytes: &[u8], field: &str) -> Result<crate::track::GrayImage, ApiError> {
    crate::track::decode(bytes, MAX_IMAGE_PIXELS).map_err(|e| match e {
        crate::track::DecodeError::TooLarge { .. } => {
            ApiError::too_large(format!("{field}: {e}")).at(field.to_string())
        }
        crate::track::DecodeError::Corrupt(_) => {
            ApiError::invalid(format!("{field}: {e}")).at(field.to_string())
        }
    })
}

/// Decodes a frame image for the face models: 413 past the pixel limit (from the header, before
/// decoding), 422 when it is not a whole PNG or JPEG (truncated, corrupt) or a side is under
/// [`crate::face::MIN_IMAGE_SIDE`] pixels.
pub(crate) fn decode_rgb_image(bytes: &[u8], field: &str) -> Result<image::RgbImage, ApiError> {
    let img = crate::track::decode_rgb(bytes, MAX_IMAGE_PIXELS).map_err(|e| match e {
        crate::track::DecodeError::TooLarge { .. } => {
            ApiError::too_large(format!("{field}: {e}")).at(field.to_string())
        }
        crate::track::DecodeError::Corrupt(_) => {
            ApiError::invalid(format!("{field}: {e}")).at(field.to_string())
        }
    })?;
    let min = crate::face::MIN_IMAGE_SIDE;
    if img.width() < min || img.height() < min {
        return Err(ApiError::invalid(format!(
            "{field}: the image is {}×{} pixels; faces are found on images of at least {min}×{min}",
            img.width(),
            img.height()
        ))
        .at(field.to_string()));
    }
    Ok(img)
}

/// The face models, loaded once per process (a failure is a broken build: 500).
pub(crate) fn face_models() -> Result<&'static crate::face::FaceModels, ApiError> {
    crate::face::FaceModels::shared().map_err(ApiError::internal)
}

/// The store's errors as HTTP: 507 when full, 503 when the backend fails.
pub(crate) fn persist_error(e: PersistError) -> ApiError {
    match e {
        PersistError::Full { .. } => ApiError::new(
            StatusCode::INSUFFICIENT_STORAGE,
            format!("{e}; delete sessions or raise VISAGE_STORE_MAX_BYTES"),
        ),
        other => {
            tracing::error!(error = %other, "session store failed");
            ApiError::busy(format!("{other}"), 5)
        }
    }
}

pub(crate) fn glb_for(
    e: &SessionEntry,
    positions: &[[f64; 3]],
    pose: Option<&crate::engine::pipeline::HeadPose>,
) -> Result<Vec<u8>, ApiError> {
    crate::output::gltf::posed_glb(e.gltf.as_ref(), &e.mesh, positions, pose)
        .map_err(ApiError::internal)
}

/// The session's weight fit, or the 422 a request for weights gets when
/// its mesh has no morph targets (`field`: `output` or `encoding`).
///
/// # Errors
/// 422 naming `field`.
pub(crate) fn require_targets<'a>(
    e: &'a SessionEntry,
    field: &str,
) -> Result<&'a crate::output::blendshapes::BlendshapeFit, ApiError> {
    e.blendshapes.as_ref().ok_or_else(|| {
        ApiError::invalid(
            "this session's mesh has no morph targets, so there are no weights to answer with; upload a GLB or glTF whose mesh has morph targets, or give mesh.morph_targets",
        )
        .at(field.to_string())
    })
}

/// An `application/octet-stream` answer with count headers (`x-frame-count`,
/// `x-vertex-count`, `x-target-count`).
pub(crate) fn octet_response(bytes: Vec<u8>, counts: &[(&'static str, usize)]) -> Response {
    let mut r = bytes.into_response();
    let h = r.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/octet-stream"),
    );
    for &(name, n) in counts {
        h.insert(name, HeaderValue::from(n));
    }
    r
}

pub(crate) fn glb_response(bytes: Vec<u8>) -> Response {
    let mut r = bytes.into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("model/gltf-binary"),
    );
    r
}

/// Little-endian f32 x, y, z per vertex.
pub(super) fn positions_f32_le(p: &[[f64; 3]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(p.len() * 12);
    for v in p {
        for x in v {
            out.extend_from_slice(&(*x as f32).to_le_bytes());
        }
    }
    out
}

pub(crate) fn not_acceptable() -> ApiError {
    let offered: Vec<&str> = negotiate::OFFERED.iter().map(|o| o.0).collect();
    ApiError::new(
        StatusCode::NOT_ACCEPTABLE,
        format!(
            "none of the Accept types can be produced; offered: {}",
            offered.join(", ")
        ),
    )
}

/// Checks that the body is JSON and parses it: 415 for another content
/// type, 400/422 for bad JSON, 413 past the body limit.
pub(crate) fn json_body<T: serde::de::DeserializeOwned>(
    headers: &HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<T, ApiError> {
    let ct = content_type(headers);
    if ct != "application/json" {
        return Err(ApiError::unsupported_media(format!(
            "Content-Type '{ct}' is not accepted here; send application/json"
        )));
    }
    let body = body.map_err(body_error)?;
    parse_json("request body", &body)
}
