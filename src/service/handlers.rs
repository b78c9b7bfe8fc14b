//! Route handlers: parse, hand the work to the engine off the async
//! threads, encode the answer.

use super::AppState;
use super::error::{ApiError, json_error};
use super::frames::{FrameRequest, stats_headers, stats_json, to_input};
use super::negotiate::{self, Output};
use super::persist::{Definition, PersistError};
use super::store::{Missing, SessionEntry};
use crate::engine::deform::{Attachment, DeformOptions};
use crate::engine::mesh::json::FlatMesh;
use crate::engine::mesh::{self, Mesh, MeshFormat, MeshLimits};
use crate::engine::pipeline::RigFrame;
use crate::engine::pipeline::{Anchors, HandleSpec, Rig, RigConfig};
use crate::engine::transfer::ProjectionFrame;
use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Path, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::{Value, json};
use std::sync::{Arc, Mutex};

/// The session description, as JSON body or multipart `config` part.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateRequest {
    #[serde(default)]
    mesh: Option<FlatMesh>,
    #[serde(default)]
    sample: Option<String>,
    /// Vertex count of `"sample": "procedural"`.
    #[serde(default)]
    vertices: Option<u64>,
    #[serde(default)]
    features: Option<Vec<u64>>,
    #[serde(default)]
    mouth_corners: Option<[u64; 2]>,
    #[serde(default)]
    reference_points: Option<Vec<[f64; 2]>>,
    /// `"auto"` (default), or a list of vertex ids (`[]`: none).
    #[serde(default)]
    anchors: Option<Value>,
    /// A landmark scheme: the session's handles become its points.
    #[serde(default)]
    landmarks: Option<LandmarkConfig>,
    /// `remove` (default) or `ignore` (the paper).
    #[serde(default)]
    head_pose: Option<crate::engine::pipeline::HeadPoseMode>,
    /// A pinhole camera for perspective pose fits.
    #[serde(default)]
    camera: Option<crate::engine::pose::Camera>,
    /// Default One-Euro smoothing of point input (off when absent).
    #[serde(default)]
    smoothing: Option<Value>,
    /// Fraction of the face size past which a frame is flagged implausible.
    #[serde(default)]
    implausible_fraction: Option<f64>,
    #[serde(default)]
    options: Option<Value>,
    #[serde(default)]
    gltf_mesh: Option<usize>,
    /// The neutral video frame (PNG or JPEG), base64, for image tracks.
    #[serde(default)]
    reference_image: Option<String>,
}

/// A landmark scheme at session creation.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LandmarkConfig {
    scheme: crate::engine::landmarks::Scheme,
    /// Per point, its vertex (`null`: not attached). Required except for
    /// `mediapipe`, which finds them itself.
    #[serde(default)]
    vertices: Option<Vec<Option<u64>>>,
    /// The neutral frame's points, `[x, y]` or `[x, y, z]` pixels.
    #[serde(default)]
    reference: Option<Vec<Option<Vec<f64>>>>,
    /// Mouth corners as point ids (`custom` only; the others know theirs).
    #[serde(default)]
    mouth_corners: Option<[u64; 2]>,
}

pub(super) fn content_type(headers: &HeaderMap) -> String {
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

pub(super) fn body_error(e: axum::extract::rejection::BytesRejection) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(format!("the request body is too large: {e}"))
    } else {
        ApiError::bad_request(format!("could not read the request body: {e}"))
    }
}

pub(super) fn missing(id: &str, m: Missing) -> ApiError {
    match m {
        Missing::Unknown => ApiError::not_found(format!(
            "session '{id}' does not exist (it may have been deleted)"
        )),
        Missing::Evicted => ApiError::not_found(format!(
            "session '{id}' was evicted to stay within the session memory budget; create it again"
        )),
    }
}

pub(super) fn new_id() -> String {
    let mut b = [0u8; 16];
    if getrandom::fill(&mut b).is_err() {
        // getrandom only fails without an OS entropy source; fall back to
        // time and address entropy rather than refusing service.
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        b.copy_from_slice(&t.to_le_bytes());
    }
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn to_index_list(v: &[u64]) -> Vec<usize> {
    v.iter()
        .map(|&x| usize::try_from(x).unwrap_or(usize::MAX))
        .collect()
}

/// Everything needed to build a session, parsed and checked on the async
/// side (cheap), built on the blocking pool (expensive).
struct Plan {
    mesh_bytes: Option<(Vec<u8>, Option<String>)>,
    image_bytes: Option<Vec<u8>>,
    req: CreateRequest,
    /// The config JSON as sent (the body, or the multipart part), kept in
    /// the session's stored definition.
    config_raw: Vec<u8>,
}

/// Largest image accepted (pixels), for the reference image and frames.
pub const MAX_IMAGE_PIXELS: u64 = 40_000_000;

pub(super) fn decode_image(bytes: &[u8], field: &str) -> Result<crate::track::GrayImage, ApiError> {
    crate::track::decode(bytes, MAX_IMAGE_PIXELS).map_err(|e| match e {
        crate::track::DecodeError::TooLarge { .. } => {
            ApiError::too_large(format!("{field}: {e}")).at(field.to_string())
        }
        crate::track::DecodeError::Corrupt(_) => {
            ApiError::bad_request(format!("{field}: {e}")).at(field.to_string())
        }
    })
}

fn split_options(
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

/// The mesh, its glTF source, features, reference points and mouth corners.
type Resolved = (
    Mesh,
    Option<mesh::gltf_in::GltfSource>,
    Vec<usize>,
    Option<Vec<[f64; 2]>>,
    [usize; 2],
);

fn build(
    plan: Plan,
    limits: MeshLimits,
    sample: Option<Arc<crate::samples::SampleFace>>,
    id: String,
    max_factor_bytes: usize,
) -> Result<SessionEntry, ApiError> {
    let t0 = std::time::Instant::now();
    let req = plan.req;
    let (mut options, projection, scale) = split_options(req.options)?;
    // refused after the symbolic analysis, before the numeric work, when
    // the factor cannot fit in the whole session budget
    options.max_factor_bytes = Some(max_factor_bytes);
    let (mesh, gltf, features, reference, mouth): Resolved = match (
        plan.mesh_bytes,
        req.mesh,
        req.sample.as_deref(),
    ) {
        (None, None, Some(_)) => {
            let face = sample
                .clone()
                .ok_or_else(|| ApiError::internal("sample missing"))?;
            let features = match &req.features {
                Some(f) => to_index_list(f),
                None => face.features.clone(),
            };
            let reference = req.reference_points.clone().or_else(|| {
                req.features
                    .is_none()
                    .then(|| face.reference_points.clone())
            });
            let mouth = req
                .mouth_corners
                .map(|m| m.map(|x| x as usize))
                .unwrap_or(crate::samples::MOUTH_CORNERS);
            (face.mesh.clone(), None, features, reference, mouth)
        }
        (mesh_bytes, flat, None) => {
            let (mesh, gltf) = match (mesh_bytes, flat) {
                (Some((bytes, ct)), None) => {
                    let format = MeshFormat::detect(ct.as_deref(), &bytes);
                    let imported = mesh::import(&bytes, format, &limits, req.gltf_mesh)?;
                    (imported.mesh, imported.gltf)
                }
                (None, Some(flat)) => (flat.into_mesh(&limits)?, None),
                (Some(_), Some(_)) => return Err(ApiError::invalid("give the mesh either as the multipart part 'mesh' or as the JSON field 'mesh', not both").at("mesh")),
                (None, None) => return Err(ApiError::invalid("a mesh is required: the JSON field 'mesh', a multipart part 'mesh', or \"sample\": \"face\"").at("mesh")),
            };
            let features = to_index_list(req.features.as_deref().ok_or_else(|| {
                ApiError::invalid(
                    "features is required: the feature vertex indices, in upload order",
                )
                .at("features")
            })?);
            let mouth = req.mouth_corners.ok_or_else(|| {
                ApiError::invalid(
                    "mouth_corners is required: two positions in features (e.g. [12, 13])",
                )
                .at("mouth_corners")
            })?;
            (
                mesh,
                gltf,
                features,
                req.reference_points.clone(),
                mouth.map(|x| usize::try_from(x).unwrap_or(usize::MAX)),
            )
        }
        (Some(_), _, Some(_)) | (_, Some(_), Some(_)) => {
            return Err(
                ApiError::invalid("give either a mesh or \"sample\", not both").at("sample"),
            );
        }
    };
    if features.is_empty() || features.len() > 1024 {
        return Err(ApiError::invalid(format!(
            "features has {} entries; between 1 and 1024 are accepted (the paper uses 16)",
            features.len()
        ))
        .at("features"));
    }
    let anchors = match &req.anchors {
        None => Anchors::Auto,
        Some(Value::String(a)) if a == "auto" => Anchors::Auto,
        Some(Value::Array(list)) => {
            if list.len() > mesh.positions.len() {
                return Err(ApiError::invalid(
                    "anchors has more entries than the mesh has vertices",
                )
                .at("anchors"));
            }
            let mut out = Vec::with_capacity(list.len());
            for (k, v) in list.iter().enumerate() {
                let i = v.as_u64().ok_or_else(|| {
                    ApiError::invalid(format!(
                        "anchors[{k}] must be a vertex id (a non-negative integer)"
                    ))
                    .at(format!("anchors[{k}]"))
                })?;
                out.push(usize::try_from(i).unwrap_or(usize::MAX));
            }
            Anchors::List(out)
        }
        Some(_) => {
            return Err(ApiError::invalid(
                "anchors must be \"auto\" or a list of vertex ids ([] holds nothing)",
            )
            .at("anchors"));
        }
    };
    let image_bytes = match (plan.image_bytes, &req.reference_image) {
        (Some(b), _) => Some(b),
        (None, Some(b64)) => {
            use base64::Engine as _;
            Some(
                base64::engine::general_purpose::STANDARD
                    .decode(b64.trim())
                    .map_err(|e| {
                        ApiError::bad_request(format!("reference_image is not valid base64: {e}"))
                            .at("reference_image")
                    })?,
            )
        }
        (None, None) => None,
    };
    let reference_image = match (image_bytes, &sample) {
        (Some(b), _) => Some(decode_image(&b, "reference_image")?),
        (None, Some(face))
            if req.sample.is_some() && req.features.is_none() && req.landmarks.is_none() =>
        {
            let img = face.render(&face.mesh.positions);
            Some(crate::track::GrayImage::from_rgb(&img))
        }
        _ => None,
    };
    let image_size = reference_image
        .as_ref()
        .map(|i| (i.width as u32, i.height as u32));
    // the handles: the features, or a landmark scheme's points
    let (handles, landmark_summary) = match &req.landmarks {
        None => (
            HandleSpec {
                field: "features",
                attachments: features
                    .iter()
                    .map(|&v| Some(Attachment::Vertex(v)))
                    .collect(),
                reference: reference
                    .as_ref()
                    .map(|r| r.iter().map(|p| Some(p.to_vec())).collect()),
                mouth_corners: mouth,
            },
            Value::Null,
        ),
        Some(lm) => landmark_handles(lm, &mesh, &features)?,
    };
    if reference_image.is_some() && handles.reference.is_none() {
        return Err(ApiError::invalid(
            "reference_image needs reference_points (or landmarks.reference): the points' positions on it",
        )
        .at("reference_points"));
    }
    let smoothing = match &req.smoothing {
        None => None,
        Some(v) => super::frames::parse_smoothing(v, "smoothing")?,
    };
    let implausible_fraction = req.implausible_fraction.unwrap_or(0.25);
    if !(implausible_fraction.is_finite()
        && implausible_fraction > 0.0
        && implausible_fraction <= 10.0)
    {
        return Err(ApiError::invalid(format!(
            "implausible_fraction = {implausible_fraction} must be in (0, 10] (a fraction of the face size)"
        ))
        .at("implausible_fraction"));
    }
    let config = RigConfig {
        head_pose: req.head_pose.unwrap_or_default(),
        head_pose_explicit: req.head_pose.is_some(),
        camera: req.camera,
        image_size,
        smoothing,
        implausible_fraction,
        projection,
        scale,
    };
    let rig = Rig::new(&mesh, &handles, &anchors, options, config)?;
    let reference_pyramid =
        reference_image.map(|img| Arc::new(crate::track::Tracker::default().pyramid(img)));
    let s = rig.session.summary();
    let bytes = s.session_bytes
        + mesh.positions.len() * 32
        + mesh.triangles.len() * 12
        + gltf
            .as_ref()
            .map(|g: &mesh::gltf_in::GltfSource| g.buffers.iter().map(Vec::len).sum::<usize>())
            .unwrap_or(0)
        + reference_pyramid.as_ref().map_or(0, |p| p.bytes());
    let summary = json!({
        "id": id,
        "sample": sample.as_ref().map(|f| f.kind.name()),
        "uploaded_vertices": s.uploaded_vertices,
        "welded_vertices": s.welded_vertices,
        "solve_vertices": s.solve_vertices,
        "triangles": s.triangles,
        "components": s.components,
        "held_components": s.held_components,
        "features": s.features,
        "points": rig.point_count(),
        "feature_vertices": features,
        "mouth_corners": mouth,
        "reference_points": reference,
        "anchors": s.anchors,
        "anchors_mode": if matches!(anchors, Anchors::Auto) { "auto" } else { "list" },
        "head_pose": if rig.removes_head_pose() { "remove" } else { "ignore" },
        "landmarks": landmark_summary,
        "factor_nnz": s.factor_nnz,
        "factor_bytes": s.factor_bytes,
        "session_bytes": bytes,
        "degenerate_triangles": s.degenerate_triangles,
        "collapsed_triangles": s.collapsed_triangles,
        "boundary_edges": s.boundary_edges,
        "nonmanifold_edges": s.nonmanifold_edges,
        "tolerance": s.tolerance,
        "contraction_rate": s.contraction_rate,
        "source_format": if gltf.is_some() { "gltf" } else { "mesh" },
        "has_reference_points": handles.reference.is_some(),
        "has_reference_image": reference_pyramid.is_some(),
        "build_ms": t0.elapsed().as_secs_f64() * 1e3,
        "timings": s.timings,
    });
    Ok(SessionEntry {
        id,
        rig,
        mesh,
        gltf,
        summary,
        bytes,
        reference: reference_pyramid,
        tracks: Mutex::new(std::collections::HashMap::new()),
        extra_bytes: std::sync::atomic::AtomicUsize::new(0),
        checked: Mutex::new(std::time::Instant::now()),
    })
}

/// The handles of a landmark scheme and the summary's `landmarks` object.
fn landmark_handles(
    lm: &LandmarkConfig,
    mesh: &Mesh,
    features: &[usize],
) -> Result<(HandleSpec, Value), ApiError> {
    use crate::engine::landmarks::{MEDIAPIPE_FACE_POINTS, Scheme};
    let reference = lm.reference.clone().ok_or_else(|| {
        ApiError::invalid(
            "landmarks.reference is required: the neutral frame's points, [x, y] or [x, y, z] pixels",
        )
        .at("landmarks.reference")
    })?;
    let count = match (lm.scheme.points(), &lm.vertices) {
        (Some(n), _) => n,
        (None, Some(v)) => v.len(),
        (None, None) => {
            return Err(ApiError::invalid(
                "landmarks.vertices is required for scheme custom: one vertex id (or null) per point",
            )
            .at("landmarks.vertices"));
        }
    };
    if count == 0 || count > 4096 {
        return Err(ApiError::invalid(format!(
            "landmarks has {count} points; between 1 and 4096 are accepted"
        ))
        .at("landmarks.vertices"));
    }
    if reference.len() != count {
        return Err(ApiError::invalid(format!(
            "landmarks.reference has {} entries but scheme {:?} has {count} points",
            reference.len(),
            lm.scheme
        ))
        .at("landmarks.reference"));
    }
    let (attachments, fit) = match &lm.vertices {
        Some(v) => {
            let ok = v.len() == count
                || (lm.scheme == Scheme::Mediapipe && v.len() == MEDIAPIPE_FACE_POINTS);
            if !ok {
                return Err(ApiError::invalid(format!(
                    "landmarks.vertices has {} entries but scheme {:?} has {count} points",
                    v.len(),
                    lm.scheme
                ))
                .at("landmarks.vertices"));
            }
            let mut a: Vec<Option<Attachment>> = v
                .iter()
                .map(|x| x.map(|i| Attachment::Vertex(usize::try_from(i).unwrap_or(usize::MAX))))
                .collect();
            a.resize(count, None);
            for (i, x) in a.iter_mut().enumerate() {
                if lm.scheme.ignored(i) {
                    *x = None;
                }
            }
            (a, Value::Null)
        }
        None if lm.scheme == Scheme::Mediapipe => {
            let c = crate::engine::landmarks::correspond_mediapipe(mesh, features)?;
            let fit = json!({
                "residual_rms": c.residual_rms,
                "alignment_rms": c.alignment_rms,
                "ms": c.ms,
            });
            (c.attachments, fit)
        }
        None => {
            return Err(ApiError::invalid(format!(
                "landmarks.vertices is required for scheme {:?}: one vertex id (or null) per point; only mediapipe finds them automatically",
                lm.scheme
            ))
            .at("landmarks.vertices"));
        }
    };
    // a point without a reference position cannot be used
    let mut attachments = attachments;
    for (i, r) in reference.iter().enumerate() {
        if r.is_none() {
            attachments[i] = None;
        }
    }
    let mouth = match (lm.mouth_corners, lm.scheme.mouth_corners()) {
        (Some(m), _) => m.map(|x| usize::try_from(x).unwrap_or(usize::MAX)),
        (None, Some(m)) => m,
        (None, None) => {
            return Err(ApiError::invalid(
                "landmarks.mouth_corners is required for scheme custom: the two mouth-corner point ids",
            )
            .at("landmarks.mouth_corners"));
        }
    };
    let listed: Vec<Value> = attachments
        .iter()
        .map(|a| match a {
            None => Value::Null,
            Some(Attachment::Vertex(v)) => json!({"vertex": v}),
            Some(Attachment::Triangle { vertices, weights }) => {
                json!({"triangle": vertices, "weights": weights})
            }
        })
        .collect();
    let attached = attachments.iter().filter(|a| a.is_some()).count();
    let ignored = (0..count).filter(|&i| lm.scheme.ignored(i)).count();
    let summary = json!({
        "scheme": lm.scheme,
        "points": count,
        "attached": attached,
        "dropped": count - attached - ignored,
        "ignored": ignored,
        "fit": fit,
        "attachments": listed,
    });
    Ok((
        HandleSpec {
            field: "landmarks",
            attachments,
            reference: Some(reference),
            mouth_corners: mouth,
        },
        summary,
    ))
}

async fn read_multipart(mut mp: Multipart) -> Result<Plan, ApiError> {
    let mut mesh_bytes = None;
    let mut image_bytes = None;
    let mut config: Option<CreateRequest> = None;
    let mut config_raw = Vec::new();
    while let Some(field) = mp.next_field().await.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::too_large(format!("multipart: {e}"))
        } else {
            ApiError::bad_request(format!("multipart: {e}"))
        }
    })? {
        let name = field.name().unwrap_or("").to_string();
        let ct = field.content_type().map(str::to_string);
        let data = field.bytes().await.map_err(|e| {
            if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::too_large(format!("multipart part '{name}': {e}"))
            } else {
                ApiError::bad_request(format!("multipart part '{name}': {e}"))
            }
        })?;
        match name.as_str() {
            "mesh" => {
                let ct = ct.filter(|c| c != "application/octet-stream");
                mesh_bytes = Some((data.to_vec(), ct));
            }
            "reference_image" => image_bytes = Some(data.to_vec()),
            "config" => {
                config = Some(
                    serde_json::from_slice(&data)
                        .map_err(|e| json_error("config", &e).at("config"))?,
                );
                config_raw = data.to_vec();
            }
            other => {
                return Err(ApiError::invalid(format!(
                    "unknown multipart part '{other}'; expected 'mesh', 'config' and optionally 'reference_image'"
                ))
                .at(other.to_string()));
            }
        }
    }
    let req = config.ok_or_else(|| {
        ApiError::invalid("the multipart part 'config' (JSON) is missing").at("config")
    })?;
    if mesh_bytes.is_none() && req.mesh.is_none() && req.sample.is_none() {
        return Err(ApiError::invalid("the multipart part 'mesh' is missing").at("mesh"));
    }
    Ok(Plan {
        mesh_bytes,
        image_bytes,
        req,
        config_raw,
    })
}

/// Which built-in sample a create asks for, with the procedural face's
/// vertex count when it differs from the configured one.
fn sample_request(
    req: &CreateRequest,
    limits: &MeshLimits,
) -> Result<Option<(crate::samples::SampleKind, Option<usize>)>, ApiError> {
    use crate::samples::SampleKind;
    let Some(name) = req.sample.as_deref() else {
        return match req.vertices {
            None => Ok(None),
            Some(_) => Err(ApiError::invalid(
                "vertices applies only to \"sample\": \"procedural\"",
            )
            .at("vertices")),
        };
    };
    let kind = SampleKind::parse(name).ok_or_else(|| {
        ApiError::invalid(format!(
            "sample = '{name}' is not a built-in sample; they are 'face' (the ICT-FaceKit face) and 'procedural'"
        ))
        .at("sample")
    })?;
    match (kind, req.vertices) {
        (_, None) => Ok(Some((kind, None))),
        (SampleKind::Face, Some(_)) => Err(ApiError::invalid(
            "vertices applies only to \"sample\": \"procedural\"; the ICT face has 11,248",
        )
        .at("vertices")),
        (SampleKind::Procedural, Some(n)) => {
            let n = usize::try_from(n).unwrap_or(usize::MAX);
            if n < 500 {
                return Err(ApiError::invalid(format!(
                    "vertices = {n}: the procedural face needs at least 500"
                ))
                .at("vertices"));
            }
            // the generator lands within a few per cent of the target
            if n.saturating_add(n / 10) > limits.max_vertices {
                return Err(ApiError::too_large(format!(
                    "vertices = {n} is over this server's limit of {} vertices",
                    limits.max_vertices
                ))
                .at("vertices"));
            }
            Ok(Some((kind, Some(n))))
        }
    }
}

/// Reads a create request (JSON body or multipart) into a plan.
async fn read_create(state: &AppState, req: Request) -> Result<Plan, ApiError> {
    let ct = content_type(req.headers());
    match ct.as_str() {
        "application/json" => {
            let body = Bytes::from_request(req, state).await.map_err(body_error)?;
            let r: CreateRequest =
                serde_json::from_slice(&body).map_err(|e| json_error("request body", &e))?;
            Ok(Plan {
                mesh_bytes: None,
                image_bytes: None,
                req: r,
                config_raw: body.to_vec(),
            })
        }
        "multipart/form-data" => {
            let mp = Multipart::from_request(req, state)
                .await
                .map_err(|e| ApiError::bad_request(format!("multipart: {e}")))?;
            read_multipart(mp).await
        }
        other => Err(ApiError::unsupported_media(format!(
            "Content-Type '{other}' is not accepted here; send application/json or multipart/form-data"
        ))),
    }
}

/// Builds a plan into a session with `id` on the job pool.
async fn build_entry(state: &AppState, plan: Plan, id: String) -> Result<SessionEntry, ApiError> {
    let limits = MeshLimits {
        max_vertices: state.config.max_vertices,
        max_triangles: state.config.max_vertices.saturating_mul(4),
    };
    let sample = sample_request(&plan.req, &limits)?;
    let max_factor_bytes = state.config.max_session_bytes;
    let t = std::time::Instant::now();
    let job_state = state.clone();
    let entry = state
        .run_job(move || {
            let face = match sample {
                None => None,
                Some((kind, None)) => Some(job_state.sample(kind)?),
                Some((_, Some(n))) => Some(Arc::new(crate::samples::SampleFace::procedural(n))),
            };
            build(plan, limits, face, id, max_factor_bytes)
        })
        .await??;
    state.metrics.build.observe(t.elapsed().as_secs_f64());
    Ok(entry)
}

/// Charges what `e`'s tracks and warm streams hold now against the
/// session budget, evicting other sessions' factors if needed.
///
/// # Errors
/// 413 when this session alone would exceed the whole budget.
pub(super) fn recharge(state: &AppState, e: &SessionEntry) -> Result<(), ApiError> {
    let evicted = state.store.recharge(e).map_err(|budget| {
        ApiError::too_large(format!(
            "this session's tracks and streams would take it past the whole session memory budget of {budget} bytes; delete tracks first"
        ))
    })?;
    state.metrics.evicted.inc_by(evicted.len() as u64);
    for id in &evicted {
        tracing::info!(session = %id, "factor evicted (memory budget); its definition stays stored");
    }
    state.refresh_gauges();
    Ok(())
}

/// Puts a built session in memory, evicting others' factors to make room.
fn admit(state: &AppState, entry: Arc<SessionEntry>) -> Result<(), ApiError> {
    let evicted = state.store.insert(entry.clone()).map_err(|budget| ApiError::too_large(format!("this session needs {} bytes, more than the whole session memory budget of {budget} bytes", entry.bytes)))?;
    state.metrics.evicted.inc_by(evicted.len() as u64);
    for id in &evicted {
        tracing::info!(session = %id, "factor evicted (memory budget); its definition stays stored");
    }
    state.refresh_gauges();
    Ok(())
}

/// `POST /v1/sessions`: builds the session, stores its definition
/// (atomically, before answering), then answers 201.
pub async fn create_session(
    State(state): State<AppState>,
    req: Request,
) -> Result<Response, ApiError> {
    let plan = read_create(&state, req).await?;
    let mut def = Definition {
        id: new_id(),
        config: plan.config_raw.clone(),
        mesh: plan.mesh_bytes.clone(),
        image: plan.image_bytes.clone(),
        summary: Value::Null,
    };
    let entry = Arc::new(build_entry(&state, plan, def.id.clone()).await?);
    def.summary = entry.summary.clone();
    let st = state.clone();
    tokio::task::spawn_blocking(move || st.definitions.put(&def))
        .await
        .map_err(ApiError::internal)?
        .map_err(persist_error)?;
    state.refresh_gauges();
    admit(&state, entry.clone())?;
    let mut resp = (StatusCode::CREATED, axum::Json(entry.summary.clone())).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("/v1/sessions/{}", entry.id)) {
        resp.headers_mut().insert(header::LOCATION, v);
    }
    Ok(resp)
}

/// The store's errors as HTTP: 507 when full, 503 when the backend fails.
pub(super) fn persist_error(e: PersistError) -> ApiError {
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

/// A session by id: in memory, or rebuilt from its stored definition (the
/// first request after a restart or an eviction builds it; concurrent ones
/// wait for that one build).
pub(super) async fn session(state: &AppState, id: &str) -> Result<Arc<SessionEntry>, ApiError> {
    if let Ok(e) = state.store.get(id) {
        return still_stored(state, e).await;
    }
    let gate = state.building_gate(id);
    let _g = gate.lock().await;
    let result = async {
        if let Ok(e) = state.store.get(id) {
            return Ok(e);
        }
        let st = state.clone();
        let key = id.to_string();
        let def = tokio::task::spawn_blocking(move || st.definitions.get(&key))
            .await
            .map_err(ApiError::internal)?;
        let def = match def {
            Ok(Some(d)) => d,
            Ok(None) => return Err(missing(id, Missing::Unknown)),
            Err(e @ PersistError::Corrupt { .. }) => {
                tracing::error!(session = %id, error = %e, "stored definition unreadable");
                state.metrics.store_corrupt.inc();
                return Err(ApiError::not_found(format!(
                    "session '{id}' cannot be restored: {e}"
                )));
            }
            Err(e) => return Err(persist_error(e)),
        };
        let req: CreateRequest = serde_json::from_slice(&def.config).map_err(|e| {
            state.metrics.store_corrupt.inc();
            ApiError::not_found(format!(
                "session '{id}' cannot be restored: its stored config no longer parses ({e})"
            ))
        })?;
        let plan = Plan {
            mesh_bytes: def.mesh,
            image_bytes: def.image,
            req,
            config_raw: def.config,
        };
        let entry = Arc::new(build_entry(state, plan, id.to_string()).await?);
        state.metrics.rebuilds.inc();
        tracing::info!(session = %id, "rebuilt from its stored definition");
        admit(state, entry.clone())?;
        Ok(entry)
    }
    .await;
    state.release_gate(id);
    result
}

/// `e` if its definition is still stored. A shared store is checked when
/// this replica last looked more than `store_recheck_ms` ago: another
/// replica may have deleted the session.
async fn still_stored(
    state: &AppState,
    e: Arc<SessionEntry>,
) -> Result<Arc<SessionEntry>, ApiError> {
    let recheck = std::time::Duration::from_millis(state.config.store_recheck_ms);
    let due = e.checked.lock().map_or(true, |t| t.elapsed() >= recheck);
    if !due || !state.definitions.shared() {
        return Ok(e);
    }
    let st = state.clone();
    let key = e.id.clone();
    let found = tokio::task::spawn_blocking(move || st.definitions.exists(&key))
        .await
        .map_err(ApiError::internal)?
        .map_err(persist_error)?;
    if found {
        if let Ok(mut t) = e.checked.lock() {
            *t = std::time::Instant::now();
        }
        return Ok(e);
    }
    state.store.remove(&e.id);
    state.refresh_gauges();
    tracing::info!(session = %e.id, "deleted from the store by another replica; dropped here");
    Err(ApiError::not_found(format!(
        "session '{}' was deleted",
        e.id
    )))
}

/// `GET /v1/sessions`: the summaries of sessions in memory, and the ids
/// of stored sessions whose factor is not built now (any request to one
/// builds it).
pub async fn list_sessions(State(state): State<AppState>) -> Response {
    if state.definitions.shared() {
        // other replicas' sessions too
        let st = state.clone();
        if let Ok(Err(e)) = tokio::task::spawn_blocking(move || st.definitions.refresh()).await {
            tracing::warn!(error = %e, "listing the session store failed");
        }
    }
    let live = state.store.list();
    let live_ids: std::collections::HashSet<&str> = live.iter().map(|e| e.id.as_str()).collect();
    let mut stored: Vec<String> = state
        .definitions
        .ids()
        .into_iter()
        .filter(|id| !live_ids.contains(id.as_str()))
        .collect();
    stored.sort();
    let list: Vec<Value> = live.iter().map(|e| e.summary.clone()).collect();
    axum::Json(json!({ "sessions": list, "stored": stored })).into_response()
}

/// `GET /v1/sessions/{id}`
pub async fn get_session(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let e = session(&state, &id).await?;
    Ok(axum::Json(e.summary.clone()).into_response())
}

/// `DELETE /v1/sessions/{id}`
pub async fn delete_session(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let st = state.clone();
    let key = id.clone();
    let stored = tokio::task::spawn_blocking(move || st.definitions.delete(&key))
        .await
        .map_err(ApiError::internal)?
        .map_err(persist_error)?;
    let live = state.store.remove(&id);
    if !(stored || live) {
        return Err(missing(
            &id,
            state.store.get(&id).err().unwrap_or(Missing::Unknown),
        ));
    }
    state.refresh_gauges();
    Ok(StatusCode::NO_CONTENT.into_response())
}

pub(super) fn glb_for(
    e: &SessionEntry,
    positions: &[[f64; 3]],
    pose: Option<&crate::engine::pipeline::HeadPose>,
) -> Result<Vec<u8>, ApiError> {
    crate::output::gltf::posed_glb(e.gltf.as_ref(), &e.mesh, positions, pose)
        .map_err(ApiError::internal)
}

pub(super) fn glb_response(bytes: Vec<u8>) -> Response {
    let mut r = bytes.into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("model/gltf-binary"),
    );
    r
}

/// `GET /v1/sessions/{id}/mesh`: the neutral mesh as GLB.
pub async fn get_mesh(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let e = session(&state, &id).await?;
    let bytes = state
        .run_job(move || glb_for(&e, e.session().rest_positions(), None))
        .await??;
    Ok(glb_response(bytes))
}

/// Little-endian f32 x, y, z per vertex.
pub fn positions_f32_le(p: &[[f64; 3]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(p.len() * 12);
    for v in p {
        for x in v {
            out.extend_from_slice(&(*x as f32).to_le_bytes());
        }
    }
    out
}

pub(super) fn not_acceptable() -> ApiError {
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
fn json_body<T: serde::de::DeserializeOwned>(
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
    serde_json::from_slice(&body).map_err(|err| json_error("request body", &err))
}

/// One solved frame in the negotiated format.
pub(super) fn frame_response(
    e: &SessionEntry,
    f: &RigFrame,
    output: Output,
) -> Result<Response, ApiError> {
    Ok(match output {
        Output::Json => {
            let flat: Vec<f64> = f.frame.positions.iter().flatten().copied().collect();
            axum::Json(json!({"positions": flat, "stats": stats_json(f)})).into_response()
        }
        Output::Binary => {
            let mut r = positions_f32_le(&f.frame.positions).into_response();
            let h = r.headers_mut();
            h.insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/octet-stream"),
            );
            h.insert("x-vertex-count", HeaderValue::from(f.frame.positions.len()));
            stats_headers(h, f);
            r
        }
        Output::Glb => {
            let mut r = glb_response(glb_for(e, &f.frame.positions, f.head_pose.as_ref())?);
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
    let input = to_input(&e.rig, &req, None)?;
    let st = state.clone();
    let resp = state
        .run_job(move || -> Result<Response, ApiError> {
            let f = e.rig.frame_pooled(&input, req.stream.as_deref())?;
            st.metrics.solve.observe(f.frame.stats.solve_ms / 1e3);
            st.metrics
                .iterations
                .observe(f.frame.stats.iterations as f64);
            let r = frame_response(&e, &f, output);
            let _ = recharge(&st, &e);
            r
        })
        .await??;
    Ok(resp)
}

/// A whole clip.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnimationRequest {
    /// Frames per second of the clip (default 25).
    #[serde(default)]
    pub fps: Option<f64>,
    /// The frames, each as `/frames` takes it.
    pub frames: Vec<FrameRequest>,
    /// `basis` (default) or `frames`.
    #[serde(default)]
    pub encoding: crate::output::animation::Encoding,
    /// Largest vertex error of the basis encoding, as a fraction of the
    /// bounding-box diagonal (default 1e-4).
    #[serde(default)]
    pub tolerance: Option<f64>,
    /// Exaggeration for frames that give none (default 1).
    #[serde(default)]
    pub exaggeration: Option<f64>,
}

/// `POST /v1/sessions/{id}/animations`
pub async fn post_animation(
    State(state): State<AppState>,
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
    let e = session(&state, &id).await?;
    let fps = req.fps.unwrap_or(25.0);
    if !(fps.is_finite() && fps > 0.0 && fps <= 1000.0) {
        return Err(ApiError::invalid(format!("fps = {fps} must be in (0, 1000]")).at("fps"));
    }
    let limit = state.config.max_animation_frames;
    if req.frames.len() > limit {
        return Err(ApiError::too_large(format!(
            "frames has {} entries, more than the limit of {limit} per request",
            req.frames.len()
        ))
        .at("frames"));
    }
    if req.frames.is_empty() {
        return Err(ApiError::invalid("frames is empty").at("frames"));
    }
    let tol = req.tolerance.unwrap_or(1e-4);
    if !(tol.is_finite() && tol > 0.0 && tol <= 0.1) {
        return Err(ApiError::invalid(format!(
            "tolerance = {tol} must be in (0, 0.1] (a fraction of the bounding-box diagonal)"
        ))
        .at("tolerance"));
    }
    let n = e.session().rest_positions().len();
    let max_out = state.config.max_output_bytes;
    check_clip_size(req.frames.len(), n, output, max_out)?;
    let mut inputs = Vec::with_capacity(req.frames.len());
    for (k, f) in req.frames.iter().enumerate() {
        inputs.push(
            to_input(&e.rig, f, req.exaggeration).map_err(|err| ApiError {
                detail: format!("frames[{k}]: {}", err.detail),
                ..err
            })?,
        );
    }
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let st = state.clone();
    state
        .run_job(move || -> Result<Response, ApiError> {
            let frames = crate::engine::pipeline::solve_clip(&e.rig, &inputs, threads).map_err(
                |(k, err)| {
                    let err = ApiError::from(err);
                    ApiError {
                        detail: format!("frames[{k}]: {}", err.detail),
                        ..err
                    }
                },
            )?;
            for f in &frames {
                st.metrics.solve.observe(f.frame.stats.solve_ms / 1e3);
                st.metrics
                    .iterations
                    .observe(f.frame.stats.iterations as f64);
            }
            clip_response(&e, frames, output, req.encoding, tol, fps, max_out)
        })
        .await?
}

/// Refuses, before any solve, a clip whose solved positions (f64, 24 bytes
/// a vertex a frame, the encoders' working set) or whose encoded answer
/// (JSON about 72 bytes a vertex a frame, binary 12) would pass the output
/// limit. A GLB's encoded size is checked again after encoding.
///
/// # Errors
/// 413 naming `frames`.
pub(super) fn check_clip_size(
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
pub(super) fn clip_response(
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
    Ok(match output {
        Output::Json => {
            let list: Vec<Value> = frames.iter().map(|f| json!({"positions": f.frame.positions.iter().flatten().copied().collect::<Vec<f64>>(), "stats": stats_json(f)})).collect();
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
                crate::output::animation::Encoding::Frames => {
                    crate::output::animation::MorphSet::frames(
                        rest,
                        &positions,
                        0.01 * tol * e.session().summary().diagonal,
                    )
                }
                crate::output::animation::Encoding::Basis => {
                    crate::output::animation::MorphSet::basis(
                        rest,
                        &positions,
                        tol * e.session().summary().diagonal,
                    )
                }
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
                    crate::output::animation::Encoding::Frames => "frames",
                    crate::output::animation::Encoding::Basis => "basis",
                }),
            );
            if let Ok(v) = HeaderValue::from_str(&format!("{:e}", morph.max_error)) {
                h.insert("x-max-error", v);
            }
            r
        }
    })
}
