//! `/v1/landmarks`: faces and their 468 landmarks on one image (static mode), no session needed.

use crate::face::Face;
use crate::service::AppState;
use crate::service::error::ApiError;
use crate::service::http::{body_error, content_type, decode_rgb_image, face_models};
use crate::service::routes::samples::{QueryResult, query};
use axum::body::Bytes;
use axum::extract::{FromRequest, Request, State};
use axum::response::{IntoResponse, Response};
use serde_json::{Value, json};

/// Faces one request may ask for.
pub(crate) const MAX_FACES: usize = 16;

/// Options of `POST /v1/landmarks` (query string).
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct LandmarksQuery {
    /// Faces to return at most, best first (1 to 16; default 1).
    pub max_faces: Option<usize>,
}

/// A model output for JSON, to 1/1000 (pixels for coordinates: the models agree with MediaPipe to
/// about 1/100 pixel), so an f32 is not written with the seventeen digits of its f64 widening.
pub(crate) fn milli(x: f32) -> f64 {
    (f64::from(x) * 1000.0).round() / 1000.0
}

/// Landmarks for JSON, `[x, y, z]` each to 1/1000 pixel.
pub(crate) fn points_json(points: &[[f32; 3]]) -> Value {
    Value::Array(points.iter().map(|p| json!(p.map(milli))).collect())
}

/// A face as the API gives it: MediaPipe's pixel convention (x, y pixels with y down;
/// z = z_norm × width, negative toward the camera).
pub(crate) fn face_json(f: &Face) -> Value {
    json!({"score": milli(f.score), "box": f.bbox.map(milli), "presence": milli(f.landmarks.presence), "landmarks": points_json(&f.landmarks.points)})
}

/// `POST /v1/landmarks`: one `image/png` or `image/jpeg` body.
pub(crate) async fn post_landmarks(
    State(state): State<AppState>,
    q: QueryResult<LandmarksQuery>,
    req: Request,
) -> Result<Response, ApiError> {
    let max_faces = query(q)?.max_faces.unwrap_or(1);
    if !(1..=MAX_FACES).contains(&max_faces) {
        return Err(ApiError::invalid(format!(
            "max_faces = {max_faces} must be between 1 and {MAX_FACES}"
        ))
        .at("max_faces"));
    }
    let ct = content_type(req.headers());
    if ct != "image/png" && ct != "image/jpeg" {
        return Err(ApiError::unsupported_media(format!(
            "Content-Type '{ct}' is not accepted here; send one image/png or image/jpeg body"
        )));
    }
    let bytes = Bytes::from_request(req, &state).await.map_err(body_error)?;
    state
        .run_job(move || -> Result<Response, ApiError> {
            let img = decode_rgb_image(&bytes, "body")?;
            let faces = face_models()?
                .faces(&img, max_faces)
                .map_err(ApiError::internal)?;
            let faces: Vec<Value> = faces.iter().map(face_json).collect();
            Ok(
                axum::Json(json!({"width": img.width(), "height": img.height(), "faces": faces}))
                    .into_response(),
            )
        })
        .await?
}
