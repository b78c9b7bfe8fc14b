//! The session description a client sends, parsed once into typed values.

use crate::engine::deform::DeformOptions;
use crate::engine::mesh::json::FlatMesh;
use crate::engine::transfer::ProjectionFrame;
use crate::service::error::ApiError;
use serde::Deserialize;
use serde_json::Value;

/// The session description, as JSON body or multipart `config` part.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct CreateRequest {
    #[serde(default)]
    pub(crate) mesh: Option<FlatMesh>,
    #[serde(default)]
    pub(crate) sample: Option<String>,
    /// Vertex count of `"sample": "procedural"`.
    #[serde(default)]
    pub(crate) vertices: Option<u64>,
    #[serde(default)]
    pub(crate) features: Option<Vec<u64>>,
    #[serde(default)]
    pub(crate) mouth_corners: Option<[u64; 2]>,
    #[serde(default)]
    pub(crate) reference_points: Option<Vec<[f64; 2]>>,
    /// `"auto"` (default), or a list of vertex ids (`[]`: none).
    #[serde(default)]
    pub(crate) anchors: Option<Value>,
    /// A landmark scheme: the session's handles become its points.
    #[serde(default)]
    pub(crate) landmarks: Option<LandmarkConfig>,
    /// `remove` (default) or `ignore` (the paper).
    #[serde(default)]
    pub(crate) head_pose: Option<crate::engine::pipeline::HeadPoseMode>,
    /// A pinhole camera for perspective pose fits.
    #[serde(default)]
    pub(crate) camera: Option<crate::engine::pose::Camera>,
    /// Default One-Euro smoothing of point input (off when absent).
    #[serde(default)]
    pub(crate) smoothing: Option<Value>,
    /// Fraction of the face size past which a frame is flagged implausible.
    #[serde(default)]
    pub(crate) implausible_fraction: Option<f64>,
    #[serde(default)]
    pub(crate) options: Option<Value>,
    #[serde(default)]
    pub(crate) gltf_mesh: Option<usize>,
    /// The neutral video frame (PNG or JPEG), base64, for image tracks.
    #[serde(default)]
    pub(crate) reference_image: Option<String>,
}

/// A landmark scheme at session creation.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct LandmarkConfig {
    pub(crate) scheme: crate::engine::landmarks::Scheme,
    /// Per point, its vertex (`null`: not attached). Required except for
    /// `mediapipe`, which finds them itself.
    #[serde(default)]
    pub(crate) vertices: Option<Vec<Option<u64>>>,
    /// The neutral frame's points, `[x, y]` or `[x, y, z]` pixels.
    #[serde(default)]
    pub(crate) reference: Option<Vec<Option<Vec<f64>>>>,
    /// Mouth corners as point ids (`custom` only; the others know theirs).
    #[serde(default)]
    pub(crate) mouth_corners: Option<[u64; 2]>,
}

pub(crate) fn to_index_list(v: &[u64]) -> Vec<usize> {
    v.iter()
        .map(|&x| usize::try_from(x).unwrap_or(usize::MAX))
        .collect()
}

pub(crate) fn split_options(
    v: Option<Value>,
) -> Result<(DeformOptions, ProjectionFrame, Option<f64>), ApiError> {
    let Some(mut v) = v else {
        return Ok((DeformOptions::default(), ProjectionFrame::default(), None));
    };
    let Some(obj) = v.as_object_mut() else {
        return Err(ApiError::invalid("options must be an object").at("options"));
    };
    let projection = match obj.remove("projection") {
        Some(p) => serde_json::from_value(p).map_err(|e| {
            ApiError::invalid(format!("options.projection: {e}")).at("options.projection")
        })?,
        None => ProjectionFrame::default(),
    };
    let scale = match obj.remove("scale") {
        None | Some(Value::Null) => None,
        Some(s) => Some(s.as_f64().ok_or_else(|| {
            ApiError::invalid("options.scale must be a number (mesh units per pixel)")
                .at("options.scale")
        })?),
    };
    let opts: DeformOptions = serde_json::from_value(v)
        .map_err(|e| ApiError::invalid(format!("options: {e}")).at("options"))?;
    Ok((opts, projection, scale))
}
