//! The session recipe: a create request (JSON or multipart) read into a
//! plan on the async side, then built into a session on the job pool.

use crate::engine::deform::Attachment;
use crate::engine::mesh::gltf_in::GltfSource;
use crate::engine::mesh::json::FlatMesh;
use crate::engine::mesh::{self, Mesh, MeshFormat, MeshLimits};
use crate::engine::pipeline::{
    Anchors, DEFAULT_IMPLAUSIBLE_FRACTION, HandleSpec, Rig, RigConfig, RigSpec,
};
use crate::service::AppState;
use crate::service::error::{ApiError, parse_json};
use crate::service::http::{body_error, content_type, decode_image};
use crate::service::spec::{
    AnchorsSpec, LandmarkSpec, OptionsSpec, SessionSpec, point_ids, vertex_ids,
};
use crate::service::store::SessionEntry;
use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Request};
use axum::http::StatusCode;
use serde_json::{Value, json};
use std::sync::{Arc, Mutex};

/// Everything needed to build a session, parsed and checked on the async
/// side (cheap), built on the blocking pool (expensive).
pub(crate) struct Plan {
    pub(crate) mesh_bytes: Option<(Vec<u8>, Option<String>)>,
    pub(crate) image_bytes: Option<Vec<u8>>,
    pub(crate) req: SessionSpec,
    /// The config JSON as sent (the body, or the multipart part), kept in
    /// the session's stored definition.
    pub(crate) config_raw: Vec<u8>,
}

/// Where the session's mesh and handles come from: the mesh, its glTF
/// source, the feature vertices, their reference points and the mouth
/// corners (positions in `features`).
pub(crate) struct Source {
    mesh: Mesh,
    gltf: Option<GltfSource>,
    features: Vec<usize>,
    reference: Option<Vec<[f64; 2]>>,
    mouth: [usize; 2],
}

/// Builds the session `id` from `plan` (blocking: import, factorisation),
/// stage by stage: the source, anchors, the reference image, the handles,
/// the rig, the summary.
///
/// # Errors
/// 4xx naming the field at fault.
pub(crate) fn build(
    plan: Plan,
    limits: MeshLimits,
    sample: Option<Arc<crate::samples::SampleFace>>,
    key: crate::service::tenant::StoreKey,
    max_factor_bytes: usize,
) -> Result<SessionEntry, ApiError> {
    let id = key.id().to_string();
    let t0 = std::time::Instant::now();
    let spec = plan.req;
    let options = spec.options.clone().unwrap_or_default();
    let mut deform = options.deform.clone();
    // refused after the symbolic analysis, before the numeric work, when
    // the factor cannot fit in the whole session budget
    deform.max_factor_bytes = Some(max_factor_bytes);
    let source = resolve_source(&spec, plan.mesh_bytes, sample.as_deref(), &limits)?;
    let anchors = anchors(&spec, &source.mesh)?;
    let (reference_image, image_bytes) =
        reference_image(&spec, plan.image_bytes, sample.as_deref())?;
    let (mut handles, landmark_summary) = handles(&spec, &source)?;
    let face_points = face_points(&spec, handles.attachments.len());
    let client_reference = handles.reference.is_some();
    let mut reference_detected = false;
    if let (Some(bytes), None) = (&image_bytes, &handles.reference) {
        let Some(map) = &face_points else {
            return Err(ApiError::invalid(
                "reference_image needs reference_points (or landmarks.reference): the points' positions on it (faces are detected only for 16-feature and mediapipe-scheme sessions)",
            )
            .at("reference_points"));
        };
        handles.reference = Some(detected_reference(bytes, map)?);
        reference_detected = true;
    }
    let image_size = reference_image
        .as_ref()
        .map(|i| (i.width as u32, i.height as u32));
    let config = rig_config(&spec, &options, image_size, reference_detected)?;
    let has_reference_points = handles.reference.is_some();
    let handle_points: Vec<crate::engine::deform::Attachment> =
        handles.attachments.iter().flatten().copied().collect();
    let spec_rig = RigSpec {
        handles,
        anchors,
        options: deform,
        config,
    };
    let anchors_auto = matches!(spec_rig.anchors, Anchors::Auto);
    let rig = Rig::from_spec(&source.mesh, spec_rig)?;
    let reference_pyramid =
        reference_image.map(|img| Arc::new(crate::track::Tracker::default().pyramid(img)));
    let blendshapes = crate::output::blendshapes::BlendshapeFit::new(&source.mesh, &handle_points);
    let bytes = rig.session.summary().session_bytes
        + blendshapes.as_ref().map_or(0, |b| b.bytes())
        + source.mesh.morph_targets.len() * source.mesh.positions.len() * 12
        + source.mesh.positions.len() * 32
        + source.mesh.triangles.len() * 12
        + source
            .gltf
            .as_ref()
            .map_or(0, |g| g.buffers.iter().map(Vec::len).sum::<usize>())
        + reference_pyramid.as_ref().map_or(0, |p| p.bytes());
    let summary = summary_json(SummaryParts {
        id: &id,
        sample: sample.as_ref().map(|f| f.kind.name()),
        rig: &rig,
        source: &source,
        anchors_auto,
        landmarks: landmark_summary,
        session_bytes: bytes,
        has_reference_points,
        has_reference_image: reference_pyramid.is_some(),
        blendshapes: blendshapes.as_ref(),
        build_ms: t0.elapsed().as_secs_f64() * 1e3,
    });
    Ok(SessionEntry {
        id,
        key,
        rig,
        mesh: source.mesh,
        gltf: source.gltf,
        blendshapes,
        summary,
        bytes,
        reference: reference_pyramid,
        tracks: Mutex::new(std::collections::HashMap::new()),
        face_points,
        default_method: if client_reference {
            crate::service::store::TrackMethod::Lk
        } else {
            crate::service::store::TrackMethod::Landmarks
        },
        extra_bytes: std::sync::atomic::AtomicUsize::new(0),
        checked: Mutex::new(std::time::Instant::now()),
    })
}

/// The mesh and features: a built-in sample's (any of its fields can be
/// overridden), or an upload's (multipart part or JSON buffers, with
/// `features` and `mouth_corners` required).
fn resolve_source(
    spec: &SessionSpec,
    mesh_bytes: Option<(Vec<u8>, Option<String>)>,
    sample: Option<&crate::samples::SampleFace>,
    limits: &MeshLimits,
) -> Result<Source, ApiError> {
    match (mesh_bytes, &spec.mesh, spec.sample.as_deref()) {
        (None, None, Some(_)) => {
            let face = sample.ok_or_else(|| ApiError::internal("sample missing"))?;
            sample_source(spec, face)
        }
        (mesh_bytes, flat, None) => upload_source(spec, mesh_bytes, flat.clone(), limits),
        (Some(_), _, Some(_)) | (_, Some(_), Some(_)) => {
            Err(ApiError::invalid("give either a mesh or \"sample\", not both").at("sample"))
        }
    }
    .and_then(|s| {
        if s.features.is_empty() || s.features.len() > 1024 {
            return Err(ApiError::invalid(format!(
                "features has {} entries; between 1 and 1024 are accepted (the paper uses 16)",
                s.features.len()
            ))
            .at("features"));
        }
        Ok(s)
    })
}

/// A built-in sample face, its features and reference points unless the
/// spec gives its own.
fn sample_source(
    spec: &SessionSpec,
    face: &crate::samples::SampleFace,
) -> Result<Source, ApiError> {
    let features = match &spec.features {
        Some(f) => vertex_ids("features", f)?,
        None => face.features.clone(),
    };
    let reference = spec.reference_points.clone().or_else(|| {
        spec.features
            .is_none()
            .then(|| face.reference_points.clone())
    });
    let mouth = match spec.mouth_corners {
        Some(m) => point_ids("mouth_corners", m)?,
        None => crate::samples::MOUTH_CORNERS,
    };
    Ok(Source {
        mesh: face.mesh.clone(),
        gltf: None,
        features,
        reference,
        mouth,
    })
}

/// An uploaded mesh (OBJ, glTF, GLB or JSON buffers) and its features.
fn upload_source(
    spec: &SessionSpec,
    mesh_bytes: Option<(Vec<u8>, Option<String>)>,
    flat: Option<FlatMesh>,
    limits: &MeshLimits,
) -> Result<Source, ApiError> {
    let (mesh, gltf) = match (mesh_bytes, flat) {
        (Some((bytes, ct)), None) => {
            let format = MeshFormat::detect(ct.as_deref(), &bytes);
            let imported = mesh::import(&bytes, format, limits, spec.gltf_mesh)?;
            (imported.mesh, imported.gltf)
        }
        (None, Some(flat)) => (flat.into_mesh(limits)?, None),
        (Some(_), Some(_)) => return Err(ApiError::invalid("give the mesh either as the multipart part 'mesh' or as the JSON field 'mesh', not both").at("mesh")),
        (None, None) => return Err(ApiError::invalid("a mesh is required: the JSON field 'mesh', a multipart part 'mesh', or \"sample\": \"face\"").at("mesh")),
    };
    let features = spec.features.as_deref().ok_or_else(|| {
        ApiError::invalid("features is required: the feature vertex indices, in upload order")
            .at("features")
    })?;
    let mouth = spec.mouth_corners.ok_or_else(|| {
        ApiError::invalid("mouth_corners is required: two positions in features (e.g. [12, 13])")
            .at("mouth_corners")
    })?;
    Ok(Source {
        mesh,
        gltf,
        features: vertex_ids("features", features)?,
        reference: spec.reference_points.clone(),
        mouth: point_ids("mouth_corners", mouth)?,
    })
}

/// The anchors: automatic, or a list no longer than the mesh.
fn anchors(spec: &SessionSpec, mesh: &Mesh) -> Result<Anchors, ApiError> {
    match &spec.anchors {
        None | Some(AnchorsSpec::Auto) => Ok(Anchors::Auto),
        Some(AnchorsSpec::List(list)) => {
            if list.len() > mesh.positions.len() {
                return Err(ApiError::invalid(
                    "anchors has more entries than the mesh has vertices",
                )
                .at("anchors"));
            }
            Ok(Anchors::List(vertex_ids("anchors", list)?))
        }
    }
}

/// The neutral video frame: a multipart part, base64 in the spec, or the
/// sample's rendered reference when the sample keeps its own features.
/// Which landmark each session point is, when faces can be detected for this session: the 16
/// features' MediaPipe ids, or the `mediapipe` scheme's points.
fn face_points(spec: &SessionSpec, points: usize) -> Option<crate::face::PointMap> {
    use crate::engine::landmarks::Scheme;
    match &spec.landmarks {
        Some(l) if l.scheme == Scheme::Mediapipe => Some(crate::face::PointMap::mediapipe()),
        Some(_) => None,
        None => (points == crate::engine::landmarks::MEDIAPIPE_FEATURES.len())
            .then(crate::face::PointMap::features),
    }
}

/// The session points on the reference image, from the face detected on it (3D, pixels), by
/// the rule of a detection track's frames (video mode, its landmarks settled on their own
/// region), so the reference image sent again as a frame gives the neutral mesh.
fn detected_reference(
    bytes: &[u8],
    map: &crate::face::PointMap,
) -> Result<Vec<Option<Vec<f64>>>, ApiError> {
    let img = crate::service::http::decode_rgb_image(bytes, "reference_image")?;
    let face = crate::face::VideoState::default()
        .step(crate::service::http::face_models()?, &img)
        .map_err(ApiError::internal)?;
    let Some(face) = face else {
        return Err(ApiError::invalid(
            "no face was found on reference_image; send a frame with the face in view, or give reference_points",
        )
        .at("reference_image"));
    };
    Ok(map
        .points(&face.landmarks.points)
        .into_iter()
        .map(|p| p.map(|p| p.to_vec()))
        .collect())
}

/// The reference image (grey, for Lucas–Kanade) and, when the client sent it, its bytes.
fn reference_image(
    spec: &SessionSpec,
    image_bytes: Option<Vec<u8>>,
    sample: Option<&crate::samples::SampleFace>,
) -> Result<(Option<crate::track::GrayImage>, Option<Vec<u8>>), ApiError> {
    let image_bytes = match (image_bytes, &spec.reference_image) {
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
    Ok(match (image_bytes, sample) {
        (Some(b), _) => (Some(decode_image(&b, "reference_image")?), Some(b)),
        (None, Some(face))
            if spec.sample.is_some() && spec.features.is_none() && spec.landmarks.is_none() =>
        {
            let img = face.render(&face.mesh.positions);
            (Some(crate::track::GrayImage::from_rgb(&img)), None)
        }
        _ => (None, None),
    })
}

/// The handles: the features, or a landmark scheme's points; with the
/// summary's `landmarks` object.
fn handles(spec: &SessionSpec, source: &Source) -> Result<(HandleSpec, Value), ApiError> {
    match &spec.landmarks {
        None => Ok((
            HandleSpec {
                field: "features",
                attachments: source
                    .features
                    .iter()
                    .map(|&v| Some(Attachment::Vertex(v)))
                    .collect(),
                reference: source
                    .reference
                    .as_ref()
                    .map(|r| r.iter().map(|p| Some(p.to_vec())).collect()),
                mouth_corners: source.mouth,
            },
            Value::Null,
        )),
        Some(lm) => landmark_handles(lm, &source.mesh, &source.features),
    }
}

/// The rig's settings from the spec.
fn rig_config(
    spec: &SessionSpec,
    options: &OptionsSpec,
    image_size: Option<(u32, u32)>,
    reference_detected: bool,
) -> Result<RigConfig, ApiError> {
    let implausible_fraction = spec
        .implausible_fraction
        .unwrap_or(DEFAULT_IMPLAUSIBLE_FRACTION);
    if !(implausible_fraction.is_finite()
        && implausible_fraction > 0.0
        && implausible_fraction <= 10.0)
    {
        return Err(ApiError::invalid(format!(
            "implausible_fraction = {implausible_fraction} must be in (0, 10] (a fraction of the face size)"
        ))
        .at("implausible_fraction"));
    }
    Ok(RigConfig {
        head_pose: spec.head_pose.unwrap_or_default(),
        head_pose_explicit: spec.head_pose.is_some(),
        camera: spec.camera,
        image_size,
        smoothing: spec.smoothing.and_then(|s| s.0),
        pose_smoothing: spec.pose_smoothing.and_then(|s| s.0),
        expression_drift: spec.expression_drift.map_or(
            Some(crate::engine::pipeline::DEFAULT_EXPRESSION_DRIFT),
            |d| d.0,
        ),
        implausible_fraction,
        projection: options.projection,
        scale: options.scale,
        neutral: spec.neutral,
        reference_detected,
        rigidity: crate::engine::pipeline::RigidityPrior::Learned,
    })
}

/// What the summary is made of.
struct SummaryParts<'a> {
    id: &'a str,
    sample: Option<&'static str>,
    rig: &'a Rig,
    source: &'a Source,
    anchors_auto: bool,
    landmarks: Value,
    session_bytes: usize,
    has_reference_points: bool,
    has_reference_image: bool,
    blendshapes: Option<&'a crate::output::blendshapes::BlendshapeFit>,
    build_ms: f64,
}

/// The session's summary, as `GET /v1/sessions/{id}` answers it.
fn summary_json(p: SummaryParts<'_>) -> Value {
    let s = p.rig.session.summary();
    json!({
        "id": p.id,
        "sample": p.sample,
        "uploaded_vertices": s.uploaded_vertices,
        "welded_vertices": s.welded_vertices,
        "solve_vertices": s.solve_vertices,
        "triangles": s.triangles,
        "components": s.components,
        "held_components": s.held_components,
        "features": s.features,
        "points": p.rig.point_count(),
        "feature_vertices": p.source.features,
        "mouth_corners": p.source.mouth,
        "reference_points": p.source.reference,
        "anchors": s.anchors,
        "anchors_mode": if p.anchors_auto { "auto" } else { "list" },
        "head_pose": if p.rig.removes_head_pose() { "remove" } else { "ignore" },
        "neutral": neutral_json(p.rig.reference()),
        "landmarks": p.landmarks,
        "factor_nnz": s.factor_nnz,
        "factor_bytes": s.factor_bytes,
        "session_bytes": p.session_bytes,
        "degenerate_triangles": s.degenerate_triangles,
        "collapsed_triangles": s.collapsed_triangles,
        "boundary_edges": s.boundary_edges,
        "nonmanifold_edges": s.nonmanifold_edges,
        "tolerance": s.tolerance,
        "contraction_rate": s.contraction_rate,
        "plain_contraction_rate": s.plain_contraction_rate,
        "slow_region_vertices": s.slow_region_vertices,
        "response_columns": s.response_columns,
        "source_format": if p.source.gltf.is_some() { "gltf" } else { "mesh" },
        "has_reference_points": p.has_reference_points,
        "has_reference_image": p.has_reference_image,
        "morph_targets": p.blendshapes.map_or(&[][..], |b| b.names()),
        "rig": p.blendshapes.map(|b| b.kind()),
        "build_ms": p.build_ms,
        "timings": s.timings,
    })
}

/// How a reference frame's neutral was had, for a summary: `{"mode", "expression"}`, the
/// expression (when estimated) as its model coefficients, its size and the fit's residual (RMS
/// over the handles, mesh units). `null` before there is a reference.
pub(crate) fn neutral_json(r: &crate::engine::pipeline::RigReference) -> Value {
    if r.reference_px().is_none() {
        return Value::Null;
    }
    json!({
        "mode": r.mode(),
        "expression": r.expression().map(|e| json!({
            "coefficients": e.coefficients,
            "size": e.size,
            "residual": e.residual,
        })),
    })
}

/// The handles of a landmark scheme and the summary's `landmarks` object.
pub(crate) fn landmark_handles(
    lm: &LandmarkSpec,
    mesh: &Mesh,
    features: &[usize],
) -> Result<(HandleSpec, Value), ApiError> {
    use crate::engine::landmarks::{MEDIAPIPE_FACE_POINTS, Scheme};
    // the mediapipe scheme may leave the neutral to face detection (the reference image's face, or
    // a detection track's first frame); the other schemes' points are not detected here
    let reference = match (&lm.reference, lm.scheme) {
        (Some(r), _) => Some(r.clone()),
        (None, Scheme::Mediapipe) => None,
        (None, _) => {
            return Err(ApiError::invalid(
                "landmarks.reference is required: the neutral frame's points, [x, y] or [x, y, z] pixels",
            )
            .at("landmarks.reference"));
        }
    };
    let count = landmark_count(lm, reference.as_ref().map(Vec::len))?;
    let (mut attachments, fit) = landmark_attachments(lm, count, mesh, features)?;
    for (i, a) in attachments.iter_mut().enumerate() {
        let unseen = match &reference {
            // a point without a reference position cannot be used
            Some(r) => r[i].is_none(),
            // the face models give the 468 face points, not the 10 iris points
            None => i >= MEDIAPIPE_FACE_POINTS,
        };
        if unseen {
            *a = None;
        }
    }
    let mouth = match (lm.mouth_corners, lm.scheme.mouth_corners()) {
        (Some(m), _) => point_ids("landmarks.mouth_corners", m)?,
        (None, Some(m)) => m,
        (None, None) => {
            return Err(ApiError::invalid(
                "landmarks.mouth_corners is required for scheme custom: the two mouth-corner point ids",
            )
            .at("landmarks.mouth_corners"));
        }
    };
    let summary = landmark_summary(lm, count, &attachments, fit);
    Ok((
        HandleSpec {
            field: "landmarks",
            attachments,
            reference,
            mouth_corners: mouth,
        },
        summary,
    ))
}

/// The scheme's point count (a custom scheme's from its vertices), checked
/// against the reference's.
fn landmark_count(lm: &LandmarkSpec, references: Option<usize>) -> Result<usize, ApiError> {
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
    if let Some(references) = references.filter(|r| *r != count) {
        return Err(ApiError::invalid(format!(
            "landmarks.reference has {references} entries but scheme {:?} has {count} points",
            lm.scheme
        ))
        .at("landmarks.reference"));
    }
    Ok(count)
}

/// Each point's place on the mesh: the given vertices, or for MediaPipe the
/// automatic correspondence (with its fit for the summary).
fn landmark_attachments(
    lm: &LandmarkSpec,
    count: usize,
    mesh: &Mesh,
    features: &[usize],
) -> Result<(Vec<Option<Attachment>>, Value), ApiError> {
    use crate::engine::landmarks::{MEDIAPIPE_FACE_POINTS, Scheme};
    match &lm.vertices {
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
            let mut a: Vec<Option<Attachment>> = Vec::with_capacity(count);
            for (k, x) in v.iter().enumerate() {
                a.push(match x {
                    None => None,
                    Some(i) => Some(Attachment::Vertex(
                        vertex_ids(&format!("landmarks.vertices[{k}]"), &[*i])?[0],
                    )),
                });
            }
            a.resize(count, None);
            for (i, x) in a.iter_mut().enumerate() {
                if lm.scheme.ignored(i) {
                    *x = None;
                }
            }
            Ok((a, Value::Null))
        }
        None if lm.scheme == Scheme::Mediapipe => {
            let c = crate::engine::landmarks::correspond_mediapipe(mesh, features)?;
            let fit = json!({
                "residual_rms": c.residual_rms,
                "alignment_rms": c.alignment_rms,
                "ms": c.ms,
            });
            Ok((c.attachments, fit))
        }
        None => Err(ApiError::invalid(format!(
            "landmarks.vertices is required for scheme {:?}: one vertex id (or null) per point; only mediapipe finds them automatically",
            lm.scheme
        ))
        .at("landmarks.vertices")),
    }
}

/// The summary's `landmarks` object: counts and every attachment.
fn landmark_summary(
    lm: &LandmarkSpec,
    count: usize,
    attachments: &[Option<Attachment>],
    fit: Value,
) -> Value {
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
    json!({
        "scheme": lm.scheme,
        "points": count,
        "attached": attached,
        "dropped": count - attached - ignored,
        "ignored": ignored,
        "fit": fit,
        "attachments": listed,
    })
}

pub(crate) async fn read_multipart(mut mp: Multipart) -> Result<Plan, ApiError> {
    let mut mesh_bytes = None;
    let mut image_bytes = None;
    let mut config: Option<SessionSpec> = None;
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
                config = Some(parse_json("config", &data)?);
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
pub(crate) fn sample_request(
    req: &SessionSpec,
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
            let Ok(n) = usize::try_from(n) else {
                return Err(ApiError::too_large(format!(
                    "vertices = {n} is over this server's limit of {} vertices",
                    limits.max_vertices
                ))
                .at("vertices"));
            };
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
pub(crate) async fn read_create(state: &AppState, req: Request) -> Result<Plan, ApiError> {
    let ct = content_type(req.headers());
    match ct.as_str() {
        "application/json" => {
            let body = Bytes::from_request(req, state).await.map_err(body_error)?;
            let r: SessionSpec = parse_json("request body", &body)?;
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

/// Builds a plan into the session `key` on the job pool.
pub(crate) async fn build_entry(
    state: &AppState,
    plan: Plan,
    key: crate::service::tenant::StoreKey,
) -> Result<SessionEntry, ApiError> {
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
            build(plan, limits, face, key, max_factor_bytes)
        })
        .await??;
    state.metrics.build.observe(t.elapsed().as_secs_f64());
    Ok(entry)
}
