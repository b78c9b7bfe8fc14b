//! The session recipe: a create request (JSON or multipart) read into a
//! plan on the async side, then built into a session on the job pool.

use crate::engine::deform::Attachment;
use crate::engine::mesh::{self, Mesh, MeshFormat, MeshLimits};
use crate::engine::pipeline::{Anchors, HandleSpec, Rig, RigConfig};
use crate::service::AppState;
use crate::service::error::{ApiError, json_error, parse_json};
use crate::service::http::{body_error, content_type, decode_image};
use crate::service::spec::{CreateRequest, LandmarkConfig, split_options, to_index_list};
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
    pub(crate) req: CreateRequest,
    /// The config JSON as sent (the body, or the multipart part), kept in
    /// the session's stored definition.
    pub(crate) config_raw: Vec<u8>,
}

/// The mesh, its glTF source, features, reference points and mouth corners.
pub(crate) type Resolved = (
    Mesh,
    Option<mesh::gltf_in::GltfSource>,
    Vec<usize>,
    Option<Vec<[f64; 2]>>,
    [usize; 2],
);

pub(crate) fn build(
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
        Some(v) => crate::service::frame_json::parse_smoothing(v, "smoothing")?,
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
pub(crate) fn landmark_handles(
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

pub(crate) async fn read_multipart(mut mp: Multipart) -> Result<Plan, ApiError> {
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
pub(crate) fn sample_request(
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
pub(crate) async fn read_create(state: &AppState, req: Request) -> Result<Plan, ApiError> {
    let ct = content_type(req.headers());
    match ct.as_str() {
        "application/json" => {
            let body = Bytes::from_request(req, state).await.map_err(body_error)?;
            let r: CreateRequest = parse_json("request body", &body)?;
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
pub(crate) async fn build_entry(
    state: &AppState,
    plan: Plan,
    id: String,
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
            build(plan, limits, face, id, max_factor_bytes)
        })
        .await??;
    state.metrics.build.observe(t.elapsed().as_secs_f64());
    Ok(entry)
}
