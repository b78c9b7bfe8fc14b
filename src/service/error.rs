//! The service's one error type, mapped to RFC 9457 problem+json once.

use crate::engine::deform::DeformError;
use crate::engine::deform::factor::FactorError;
use crate::engine::mesh::MeshError;
use crate::engine::transfer::TransferError;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde_json::json;

/// An HTTP error with a problem+json body. `detail` names the field and
/// value at fault; internal failures are logged, never echoed.
#[derive(Debug, Clone)]
pub struct ApiError {
    /// HTTP status.
    pub status: StatusCode,
    /// Human-readable explanation naming the field and value.
    pub detail: String,
    /// JSON pointer or field name at fault, when known.
    pub pointer: Option<String>,
    /// Seconds for `Retry-After` (503, 429).
    pub retry_after: Option<u64>,
    /// The `WWW-Authenticate` challenge of a 401.
    pub challenge: Option<&'static str>,
}

impl ApiError {
    /// A new error.
    pub fn new(status: StatusCode, detail: impl Into<String>) -> ApiError {
        ApiError {
            status,
            detail: detail.into(),
            pointer: None,
            retry_after: None,
            challenge: None,
        }
    }
    /// 400 Bad Request: malformed syntax.
    pub fn bad_request(detail: impl Into<String>) -> ApiError {
        Self::new(StatusCode::BAD_REQUEST, detail)
    }
    /// 422 Unprocessable Content: well-formed but invalid.
    pub fn invalid(detail: impl Into<String>) -> ApiError {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, detail)
    }
    /// 404 Not Found.
    pub fn not_found(detail: impl Into<String>) -> ApiError {
        Self::new(StatusCode::NOT_FOUND, detail)
    }
    /// 413 Content Too Large.
    pub fn too_large(detail: impl Into<String>) -> ApiError {
        Self::new(StatusCode::PAYLOAD_TOO_LARGE, detail)
    }
    /// 415 Unsupported Media Type.
    pub fn unsupported_media(detail: impl Into<String>) -> ApiError {
        Self::new(StatusCode::UNSUPPORTED_MEDIA_TYPE, detail)
    }
    /// 503 with `Retry-After`.
    pub fn busy(detail: impl Into<String>, retry_after: u64) -> ApiError {
        ApiError {
            retry_after: Some(retry_after),
            ..Self::new(StatusCode::SERVICE_UNAVAILABLE, detail)
        }
    }
    /// 500 for a server fault; the cause is logged, not sent.
    pub fn internal(cause: impl std::fmt::Display) -> ApiError {
        tracing::error!(%cause, "internal error");
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal error; it has been logged",
        )
    }
    /// Sets the `WWW-Authenticate` challenge.
    pub fn challenge(mut self, challenge: &'static str) -> ApiError {
        self.challenge = Some(challenge);
        self
    }
    /// Sets the field at fault.
    pub fn at(mut self, pointer: impl Into<String>) -> ApiError {
        self.pointer = Some(pointer.into());
        self
    }

    /// The error as one of frame `k` of a batch or clip: its detail and
    /// pointer under `frames[k]`.
    pub fn in_frame(self, k: usize) -> ApiError {
        let pointer = Some(match &self.pointer {
            Some(p) => format!("frames[{k}].{p}"),
            None => format!("frames[{k}]"),
        });
        ApiError {
            detail: format!("frames[{k}]: {}", self.detail),
            pointer,
            ..self
        }
    }
}

/// The problem+json body for `status` and `detail`.
pub fn problem_body(status: StatusCode, detail: &str, pointer: Option<&str>) -> serde_json::Value {
    let mut v = json!({
        "type": "about:blank",
        "title": status.canonical_reason().unwrap_or("Error"),
        "status": status.as_u16(),
        "detail": detail,
    });
    if let Some(p) = pointer {
        v["pointer"] = json!(p);
    }
    v
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = problem_body(self.status, &self.detail, self.pointer.as_deref()).to_string();
        let mut resp = (self.status, body).into_response();
        resp.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if let Some(s) = self.retry_after {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        if let Some(c) = self.challenge {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static(c));
        }
        resp
    }
}

impl From<MeshError> for ApiError {
    fn from(e: MeshError) -> Self {
        match e {
            MeshError::TooLarge { .. } => ApiError::too_large(format!("mesh: {e}")).at("mesh"),
            MeshError::Parse { .. } => ApiError::bad_request(format!("mesh: {e}")).at("mesh"),
            _ => ApiError::invalid(format!("mesh: {e}")).at("mesh"),
        }
    }
}

impl From<DeformError> for ApiError {
    fn from(e: DeformError) -> Self {
        match e {
            DeformError::Mesh(m) => m.into(),
            DeformError::WorkerFailed => ApiError::internal(e),
            DeformError::Cancelled(_) => ApiError::busy(e.to_string(), 1),
            DeformError::NoUsableTriangle(_) => ApiError::invalid(format!("mesh: {e}")).at("mesh"),
            DeformError::Factor(FactorError::OutOfMemory | FactorError::TooLarge { .. }) => {
                ApiError::too_large(e.to_string())
            }
            DeformError::IndexOutOfRange { field, .. }
            | DeformError::Unreferenced { field, .. }
            | DeformError::Duplicate { field, .. } => ApiError::invalid(e.to_string()).at(field),
            DeformError::BadOption { field, .. } => {
                ApiError::invalid(e.to_string()).at(format!("options.{field}"))
            }
            DeformError::TargetCount { field, .. } | DeformError::NonFinite { field, .. } => {
                ApiError::invalid(e.to_string()).at(field)
            }
            _ => ApiError::invalid(e.to_string()),
        }
    }
}

impl From<TransferError> for ApiError {
    fn from(e: TransferError) -> Self {
        let field = match &e {
            TransferError::Count { field, .. } | TransferError::NonFinite { field, .. } => {
                (*field).to_string()
            }
            TransferError::MouthCorners(_) => "mouth_corners".into(),
            TransferError::Frame => "options.projection".into(),
            TransferError::Exaggeration(_) => "exaggeration".into(),
            TransferError::Missing(_) => "reference_points".into(),
        };
        ApiError::invalid(e.to_string()).at(field)
    }
}

impl From<crate::engine::pipeline::RigError> for ApiError {
    fn from(e: crate::engine::pipeline::RigError) -> Self {
        use crate::engine::pipeline::RigError;
        match e {
            RigError::Transfer(t) => t.into(),
            RigError::Deform(d) => d.into(),
            RigError::Pose(_) => ApiError::invalid(e.to_string()),
            RigError::Expression(_) => ApiError::internal(e),
            RigError::Input { ref field, .. } => {
                let f = field.clone();
                ApiError::invalid(e.to_string()).at(f)
            }
        }
    }
}

impl From<crate::engine::landmarks::LandmarkError> for ApiError {
    fn from(e: crate::engine::landmarks::LandmarkError) -> Self {
        use crate::engine::landmarks::LandmarkError;
        match e {
            LandmarkError::Canonical(_) => ApiError::internal(e),
            _ => ApiError::invalid(format!("landmarks: {e}")).at("landmarks.vertices"),
        }
    }
}

/// Maps a JSON parse error to 400 (syntax) or 422 (shape), with position.
pub fn json_error(what: &str, e: &serde_json::Error) -> ApiError {
    use serde_json::error::Category;
    let msg = format!("{what}: {e}");
    match e.classify() {
        Category::Data => ApiError::invalid(msg),
        _ => ApiError::bad_request(msg),
    }
}

/// Parses `bytes` as JSON into `T`; a data error names the field it is at
/// (`points[3]`, `landmarks.reference[2]`) in the detail and the pointer.
///
/// # Errors
/// 400 for malformed JSON, 422 for JSON of the wrong shape.
pub fn parse_json<T: serde::de::DeserializeOwned>(what: &str, bytes: &[u8]) -> Result<T, ApiError> {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let value = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        if path.is_empty() || path == "." {
            json_error(what, &inner)
        } else {
            json_error(&format!("{what}: {path}"), &inner).at(path)
        }
    })?;
    de.end().map_err(|e| json_error(what, &e))?;
    Ok(value)
}
