//! The session description a client sends, parsed once into typed values:
//! [`SessionSpec`]. Every field that the old code kept as loose JSON
//! (`anchors`, `options`, `smoothing`) has its own type, parsed from JSON
//! with the same details as before, so the build never looks at raw JSON.
//! Client integers (vertex and point ids) are converted to `usize` checked,
//! once, by [`vertex_ids`] and [`point_ids`].

use crate::engine::deform::DeformOptions;
use crate::engine::landmarks::Scheme;
use crate::engine::mesh::json::FlatMesh;
use crate::engine::pipeline::{HeadPoseMode, NeutralMode};
use crate::engine::pose::Camera;
use crate::engine::smoothing::OneEuro;
use crate::engine::transfer::ProjectionFrame;
use crate::service::error::ApiError;
use serde::Deserialize;
use serde_json::Value;

/// The session description, as JSON body or multipart `config` part.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SessionSpec {
    /// A mesh as flat JSON buffers.
    #[serde(default)]
    pub(crate) mesh: Option<FlatMesh>,
    /// A built-in sample face instead of a mesh.
    #[serde(default)]
    pub(crate) sample: Option<String>,
    /// Vertex count of `"sample": "procedural"`.
    #[serde(default)]
    pub(crate) vertices: Option<u64>,
    /// The feature vertices, in upload order (client integers).
    #[serde(default)]
    pub(crate) features: Option<Vec<u64>>,
    /// The mouth corners as positions in `features`.
    #[serde(default)]
    pub(crate) mouth_corners: Option<[u64; 2]>,
    /// The features on the neutral frame, pixels (y down).
    #[serde(default)]
    pub(crate) reference_points: Option<Vec<[f64; 2]>>,
    /// `"auto"` (default), or a list of vertex ids (`[]`: none).
    #[serde(default)]
    pub(crate) anchors: Option<AnchorsSpec>,
    /// A landmark scheme: the session's handles become its points.
    #[serde(default)]
    pub(crate) landmarks: Option<LandmarkSpec>,
    /// `remove` (default) or `ignore` (the paper).
    #[serde(default)]
    pub(crate) head_pose: Option<HeadPoseMode>,
    /// `estimate` or `reference`: how the neutral face is had from the
    /// reference frame (default: `estimate` for a detected reference,
    /// `reference` for points the client gives).
    #[serde(default)]
    pub(crate) neutral: Option<NeutralMode>,
    /// A pinhole camera for perspective pose fits.
    #[serde(default)]
    pub(crate) camera: Option<Camera>,
    /// Default One-Euro smoothing of point input (off when absent).
    #[serde(default)]
    pub(crate) smoothing: Option<SmoothingSpec>,
    /// Default temporal prior on a stream's head pose (off when absent).
    #[serde(default)]
    pub(crate) pose_smoothing: Option<PoseSmoothingSpec>,
    /// Default temporal prior on a stream's dense joint expression fit: a
    /// number, or `false` for off (default
    /// [`crate::engine::pipeline::DEFAULT_EXPRESSION_DRIFT`]).
    #[serde(default)]
    pub(crate) expression_drift: Option<DriftSpec>,
    /// Fraction of the face size past which a frame is flagged implausible.
    #[serde(default)]
    pub(crate) implausible_fraction: Option<f64>,
    /// The solver's options, with the transfer's `projection` and `scale`.
    #[serde(default)]
    pub(crate) options: Option<OptionsSpec>,
    /// Which glTF mesh to take (all of the default scene's when absent).
    #[serde(default)]
    pub(crate) gltf_mesh: Option<usize>,
    /// The neutral video frame (PNG or JPEG), base64, for image tracks.
    #[serde(default)]
    pub(crate) reference_image: Option<String>,
}

/// A landmark scheme at session creation.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct LandmarkSpec {
    /// Which scheme the points follow.
    pub(crate) scheme: Scheme,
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

/// `anchors`: found automatically, or these vertices (client integers).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(try_from = "Value")]
pub(crate) enum AnchorsSpec {
    /// `"auto"`.
    Auto,
    /// A list of vertex ids (`[]`: none).
    List(Vec<u64>),
}

impl TryFrom<Value> for AnchorsSpec {
    type Error = String;

    fn try_from(v: Value) -> Result<Self, String> {
        match v {
            Value::String(a) if a == "auto" => Ok(AnchorsSpec::Auto),
            Value::Array(list) => list
                .iter()
                .enumerate()
                .map(|(k, v)| {
                    v.as_u64().ok_or_else(|| {
                        format!("anchors[{k}] must be a vertex id (a non-negative integer)")
                    })
                })
                .collect::<Result<Vec<u64>, String>>()
                .map(AnchorsSpec::List),
            _ => Err("anchors must be \"auto\" or a list of vertex ids ([] holds nothing)".into()),
        }
    }
}

/// `options`: the solver's [`DeformOptions`] plus the transfer's
/// `projection` (the mesh's right and up as the camera sees them) and
/// `scale` (mesh units per pixel, overriding f3/f2).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(try_from = "Value")]
pub(crate) struct OptionsSpec {
    /// The solver's options.
    pub(crate) deform: DeformOptions,
    /// The mesh's right and up in the image.
    pub(crate) projection: ProjectionFrame,
    /// Explicit mesh units per pixel.
    pub(crate) scale: Option<f64>,
}

impl TryFrom<Value> for OptionsSpec {
    type Error = String;

    fn try_from(mut v: Value) -> Result<Self, String> {
        let Some(obj) = v.as_object_mut() else {
            return Err("options must be an object".into());
        };
        let projection = match obj.remove("projection") {
            Some(p) => serde_json::from_value(p).map_err(|e| format!("options.projection: {e}"))?,
            None => ProjectionFrame::default(),
        };
        let scale = match obj.remove("scale") {
            None | Some(Value::Null) => None,
            Some(s) => Some(
                s.as_f64()
                    .ok_or("options.scale must be a number (mesh units per pixel)")?,
            ),
        };
        let deform = serde_json::from_value(v).map_err(|e| format!("options: {e}"))?;
        Ok(OptionsSpec {
            deform,
            projection,
            scale,
        })
    }
}

/// `smoothing`: One-Euro settings, `true` for the defaults, `false` or
/// `null` for off.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(try_from = "Value")]
pub(crate) struct SmoothingSpec(pub(crate) Option<OneEuro>);

impl TryFrom<Value> for SmoothingSpec {
    type Error = String;

    fn try_from(v: Value) -> Result<Self, String> {
        smoothing_from(&v, "smoothing").map(SmoothingSpec)
    }
}

/// `pose_smoothing`: the head pose's temporal prior, One-Euro settings in
/// pixels as for `smoothing` (`true` for the defaults, `false` or `null`
/// for off).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(try_from = "Value")]
pub(crate) struct PoseSmoothingSpec(pub(crate) Option<OneEuro>);

impl TryFrom<Value> for PoseSmoothingSpec {
    type Error = String;

    fn try_from(v: Value) -> Result<Self, String> {
        smoothing_from(&v, "pose_smoothing").map(PoseSmoothingSpec)
    }
}

/// `expression_drift`: a number in (0, 100], `true` for the default, or
/// `false` for off.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(try_from = "Value")]
pub(crate) struct DriftSpec(pub(crate) Option<f64>);

impl TryFrom<Value> for DriftSpec {
    type Error = String;

    fn try_from(v: Value) -> Result<Self, String> {
        drift_from(&v, "expression_drift").map(DriftSpec)
    }
}

/// Parses an `expression_drift` value named `field` in errors: a number
/// (validated), `true` for the default, `false` for off.
///
/// # Errors
/// What is wrong, naming `field`.
pub(crate) fn drift_from(v: &Value, field: &str) -> Result<Option<f64>, String> {
    match v {
        Value::Bool(false) => Ok(None),
        Value::Bool(true) => Ok(Some(crate::engine::pipeline::DEFAULT_EXPRESSION_DRIFT)),
        Value::Number(n) => {
            let d = n.as_f64().unwrap_or(f64::NAN);
            crate::engine::pipeline::check_drift(d).map_err(|e| format!("{field} {e}"))?;
            Ok(Some(d))
        }
        _ => Err(format!("{field} must be a number, true or false")),
    }
}

/// Parses a `smoothing` value named `field` in errors: an object of
/// One-Euro settings (validated), `true` for the defaults, or `false` /
/// `null` for off.
///
/// # Errors
/// What is wrong, naming `field`.
pub(crate) fn smoothing_from(v: &Value, field: &str) -> Result<Option<OneEuro>, String> {
    match v {
        Value::Bool(false) | Value::Null => Ok(None),
        Value::Bool(true) => Ok(Some(OneEuro::default())),
        Value::Object(_) => {
            let s: OneEuro =
                serde_json::from_value(v.clone()).map_err(|e| format!("{field}: {e}"))?;
            s.validate().map_err(|e| format!("{field}: {e}"))?;
            Ok(Some(s))
        }
        _ => Err(format!(
            "{field} must be an object {{\"min_cutoff\", \"beta\", \"d_cutoff\", \"rate\"}}, true or false"
        )),
    }
}

/// Client vertex ids as upload-order indices, checked: an id past
/// `usize` is a 422 naming `field[k]` (an id past the mesh is the engine's
/// 422, which names the mesh's size).
///
/// # Errors
/// 422 naming the entry.
pub(crate) fn vertex_ids(field: &str, ids: &[u64]) -> Result<Vec<usize>, ApiError> {
    ids.iter()
        .enumerate()
        .map(|(k, &x)| {
            usize::try_from(x).map_err(|_| {
                ApiError::invalid(format!(
                    "{field}[{k}] = {x} is not a vertex id on this machine"
                ))
                .at(format!("{field}[{k}]"))
            })
        })
        .collect()
}

/// Two client point ids (mouth corners) as indices, checked.
///
/// # Errors
/// 422 naming `field`.
pub(crate) fn point_ids(field: &str, ids: [u64; 2]) -> Result<[usize; 2], ApiError> {
    let one = |x: u64| {
        usize::try_from(x).map_err(|_| {
            ApiError::invalid(format!("{field} = {x} is not a point id")).at(field.to_string())
        })
    };
    Ok([one(ids[0])?, one(ids[1])?])
}
