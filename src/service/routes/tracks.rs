//! `/v1/sessions/{id}/tracks`: image tracks, video streams on a session.

use crate::engine::pipeline::NeutralMode;
use crate::engine::pipeline::RigFrame;
use crate::face::{DetectionTrack, NeutralChoice, TrackedFace};
use crate::service::AppState;
use crate::service::auth::Caller;
use crate::service::error::ApiError;
use crate::service::frame_json::{FrameOutput, Precision, frame_fields, weights_f32_le};
use crate::service::http::{
    body_error, content_type, decode_image, glb_for, glb_response, not_acceptable, octet_response,
    persist_error, positions_f32_le, require_targets,
};
use crate::service::ids::new_id;
use crate::service::negotiate::{self, Output};
use crate::service::recipe::neutral_json;
use crate::service::routes::frames::weights_response;
use crate::service::routes::landmarks::{milli, points_json};
use crate::service::routes::samples::{QueryResult, query};
use crate::service::store::{SessionEntry, Snapshot, Track, TrackMethod, TrackState};
use crate::service::tenant::StoreKey;
use crate::track::{CorrectionParams, ImageTrack, Tracker};
use axum::Extension;
use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde_json::{Value, json};
use std::sync::Arc;

pub(crate) fn track_json(id: &str, s: &Snapshot, e: &SessionEntry) -> Value {
    match s {
        Snapshot::Lk(s) => {
            json!({"id": id, "method": "lk", "frames": s.frames, "points": s.points, "status": s.status, "confidence": s.confidence, "texture": s.texture})
        }
        Snapshot::Landmarks { detection: d } => {
            let own = d.uses_own_neutral(&e.rig);
            let neutral = if own {
                DetectionTrack::neutral_of(&e.rig, d)
                    .ok()
                    .flatten()
                    .map_or(Value::Null, |r| neutral_json(&r))
            } else {
                neutral_json(e.rig.reference())
            };
            json!({
                "id": id,
                "method": "landmarks",
                "frames": d.frames,
                "points": d.points,
                "status": d.status,
                "reference": if own { TrackReference::FirstFrame } else { TrackReference::Session },
                "neutral": neutral,
                "neutral_refine": d.neutral_refine,
                "neutral_revision": d.neutral_revision,
            })
        }
    }
}

/// A track's state as stored beside its session's definition
/// (`tracks/<session>/<track>`), written after every frame before the
/// answer: any replica can resume the track from it and the reference
/// image. JSON, about 1 KB for 16 points.
#[derive(serde::Serialize, serde::Deserialize)]
pub(crate) struct TrackRecord {
    /// Format version (1).
    version: u32,
    /// The process that wrote it ([`super::Shared::instance`]).
    writer: String,
    /// The small state.
    snapshot: Snapshot,
    /// The `Idempotency-Key` of the last batch, if it had one.
    #[serde(default)]
    last_key: Option<String>,
    /// The state before the last batch, kept when it had a key: a request
    /// repeating the key is run again from here, so a retried batch gets
    /// the same frame numbers.
    #[serde(default)]
    before: Option<Snapshot>,
}

/// Stores `s` as the state of `track` (blocking: the store's I/O), with
/// the batch's idempotency key and the state before it.
pub(crate) fn save(
    state: &AppState,
    key: &StoreKey,
    track: &str,
    s: &TrackState,
    last: Option<(String, Snapshot)>,
) -> Result<(), ApiError> {
    let (last_key, before) = last.unzip();
    let record = TrackRecord {
        version: 1,
        writer: state.instance.clone(),
        snapshot: s.snapshot(),
        last_key,
        before,
    };
    let bytes = serde_json::to_vec(&record).map_err(ApiError::internal)?;
    state
        .definitions
        .put_track(key, track, &bytes)
        .map_err(persist_error)
}

/// The stored state of `track` (blocking), `None` when it is not stored.
pub(crate) fn load(
    state: &AppState,
    key: &StoreKey,
    track: &str,
) -> Result<Option<TrackRecord>, ApiError> {
    let Some(bytes) = state
        .definitions
        .get_track(key, track)
        .map_err(persist_error)?
    else {
        return Ok(None);
    };
    match serde_json::from_slice::<TrackRecord>(&bytes) {
        Ok(r) if r.version == 1 => Ok(Some(r)),
        Ok(r) => Err(ApiError::not_found(format!(
            "track '{track}' cannot be resumed: its stored state has version {}",
            r.version
        ))),
        Err(e) => {
            state.metrics.store_corrupt.inc();
            Err(ApiError::not_found(format!(
                "track '{track}' cannot be resumed: its stored state is unreadable ({e})"
            )))
        }
    }
}

pub(crate) fn no_track(id: &str, track: &str) -> ApiError {
    ApiError::not_found(format!("track '{track}' does not exist on session '{id}'"))
}

/// Runs blocking store I/O off the async threads.
pub(crate) async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(ApiError::internal)?
}

/// Track `track` of session `e`: held here, or resumed from its stored
/// state (it was created or last moved on by another replica, or before a
/// restart).
pub(crate) async fn find_track(
    state: &AppState,
    e: &Arc<SessionEntry>,
    id: &str,
    track: &str,
) -> Result<Arc<Track>, ApiError> {
    if let Some(t) = e.tracks.lock().ok().and_then(|g| g.get(track).cloned()) {
        return Ok(t);
    }
    let (st, key, tk) = (state.clone(), e.key.clone(), track.to_string());
    let Some(record) = blocking(move || load(&st, &key, &tk)).await? else {
        return Err(no_track(id, track));
    };
    let resumed = Arc::new(Track::new(
        track.to_string(),
        resume(e, record.snapshot).ok_or_else(|| no_track(id, track))??,
        state.config.keep_track_frames,
    ));
    let t = {
        let mut g = e.tracks.lock().map_err(|_| no_track(id, track))?;
        if g.len() >= MAX_TRACKS && !g.contains_key(track) {
            return Err(too_many_tracks());
        }
        g.entry(track.to_string()).or_insert(resumed).clone()
    };
    crate::service::routes::sessions::recharge(state, e)?;
    tracing::info!(session = %id, track = %track, "track resumed from its stored state");
    Ok(t)
}

/// A track's state from its stored snapshot: `None` when this session cannot hold that kind
/// (an LK track without the reference image).
fn resume(e: &SessionEntry, snapshot: Snapshot) -> Option<Result<TrackState, ApiError>> {
    Some(match snapshot {
        Snapshot::Lk(s) => {
            let reference = e.reference.clone()?;
            ImageTrack::resume(&e.rig, reference, s)
                .map(|t| TrackState::Lk(Box::new(t)))
                .map_err(ApiError::from)
        }
        Snapshot::Landmarks { detection } => DetectionTrack::neutral_of(&e.rig, &detection)
            .map(|n| TrackState::Landmarks(Box::new(DetectionTrack::resume(detection, n))))
            .map_err(ApiError::from),
    })
}

/// The body of `POST .../tracks`.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct CreateTrack {
    /// `landmarks` or `lk`; the session's default when absent.
    #[serde(default)]
    pub(crate) method: Option<TrackMethod>,
    /// `session` or `first_frame` (landmarks tracks only): where the track's reference frame
    /// comes from. The default is the session's reference when it has one, else the first frame.
    /// `neutral` is its former name, still taken.
    #[serde(default, alias = "neutral")]
    pub(crate) reference: Option<TrackReference>,
    /// Refine the neutral from calmer frames of the same face (landmarks tracks only; the
    /// reference is then the track's first frame). Off by default.
    #[serde(default)]
    pub(crate) neutral_refine: bool,
}

/// Where a detection track's reference frame comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum TrackReference {
    /// The session's reference (`reference_points`, `landmarks.reference`, or the face detected
    /// on its `reference_image`).
    Session,
    /// The track's first frame with a face: a webcam's face, not the reference image's.
    FirstFrame,
}

/// The request's `Idempotency-Key` (at most 255 visible ASCII characters).
pub(crate) fn idempotency_key(h: &axum::http::HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(v) = h.get("idempotency-key") else {
        return Ok(None);
    };
    match v.to_str() {
        Ok(k) if (1..=255).contains(&k.len()) && k.bytes().all(|b| (0x21..=0x7e).contains(&b)) => {
            Ok(Some(k.to_string()))
        }
        _ => Err(ApiError::bad_request(
            "Idempotency-Key must be 1 to 255 visible ASCII characters",
        )
        .at("Idempotency-Key")),
    }
}

/// Tracks one session holds at most.
pub(crate) const MAX_TRACKS: usize = 64;

pub(crate) fn too_many_tracks() -> ApiError {
    ApiError::new(
        StatusCode::CONFLICT,
        format!("this session already has {MAX_TRACKS} tracks; delete some first"),
    )
}

/// The new track's state, by `method`, `reference` and `neutral_refine`.
fn start(e: &SessionEntry, method: TrackMethod, req: &CreateTrack) -> Result<TrackState, ApiError> {
    let reference = req.reference;
    match method {
        TrackMethod::Lk if reference == Some(TrackReference::FirstFrame) => Err(ApiError::invalid(
            "reference first_frame is for landmarks tracks; an lk track starts from the session's reference points",
        )
        .at("reference")),
        TrackMethod::Lk if req.neutral_refine => Err(ApiError::invalid(
            "neutral_refine is for landmarks tracks; an lk track keeps the session's reference",
        )
        .at("neutral_refine")),
        TrackMethod::Lk => {
            let Some(reference) = e.reference.clone() else {
                return Err(ApiError::invalid("this session has no reference_image; create it with one (multipart part 'reference_image' or base64 field) to track frames with lk").at("reference_image"));
            };
            Ok(TrackState::Lk(Box::new(ImageTrack::start(&e.rig, reference)?)))
        }
        TrackMethod::Landmarks => {
            let Some(map) = &e.face_points else {
                return Err(ApiError::invalid("method landmarks needs a session whose points the face models give: 16 features, or the mediapipe landmark scheme; use method lk").at("method"));
            };
            if reference == Some(TrackReference::Session) && e.rig.reference().reference_px().is_none() {
                return Err(ApiError::invalid("reference session needs a session with a reference (reference_points, landmarks.reference or a reference_image with a face); omit it to take the first frame").at("reference"));
            }
            if req.neutral_refine && reference == Some(TrackReference::Session) {
                return Err(ApiError::invalid("neutral_refine takes the track's own frames as its neutral; it cannot keep the session's reference (omit reference, or give first_frame)").at("neutral_refine"));
            }
            if req.neutral_refine && e.rig.config().neutral == Some(NeutralMode::Reference) {
                return Err(ApiError::invalid("neutral_refine compares estimated expressions; this session chose neutral: reference").at("neutral_refine"));
            }
            let choice = NeutralChoice {
                first_frame: reference == Some(TrackReference::FirstFrame),
                refine: req.neutral_refine,
            };
            Ok(TrackState::Landmarks(Box::new(DetectionTrack::new(
                map, choice,
            ))))
        }
    }
}

/// `POST /v1/sessions/{id}/tracks`: an optional JSON body
/// `{"method": "landmarks" | "lk", "reference": "session" | "first_frame", "neutral_refine": bool}`.
pub(crate) async fn create_track(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    body: Bytes,
) -> Result<Response, ApiError> {
    let req: CreateTrack = if body.iter().all(u8::is_ascii_whitespace) {
        CreateTrack::default()
    } else {
        crate::service::error::parse_json("the track body", &body)?
    };
    let e = crate::service::routes::sessions::session(&state, &caller.tenant.key(&id)).await?;
    let track = new_track(&state, &e, &req).await?;
    let body = track_json(&track.id, &track.state.lock().await.snapshot(), &e);
    let mut r = (StatusCode::CREATED, axum::Json(body)).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("/v1/sessions/{id}/tracks/{}", track.id)) {
        r.headers_mut().insert(header::LOCATION, v);
    }
    Ok(r)
}

/// A new track on `e` as `req` describes, held here and stored.
///
/// # Errors
/// 422 for options the session cannot take, 409 past [`MAX_TRACKS`], the
/// store's errors.
pub(crate) async fn new_track(
    state: &AppState,
    e: &Arc<SessionEntry>,
    req: &CreateTrack,
) -> Result<Arc<Track>, ApiError> {
    let first = start(e, req.method.unwrap_or(e.default_method), req)?;
    let track = Arc::new(Track::new(new_id(), first, state.config.keep_track_frames));
    if let Ok(mut g) = e.tracks.lock() {
        if g.len() >= MAX_TRACKS {
            return Err(too_many_tracks());
        }
        g.insert(track.id.clone(), track.clone());
    }
    let forget = |err: ApiError| {
        if let Ok(mut g) = e.tracks.lock() {
            g.remove(&track.id);
        }
        err
    };
    crate::service::routes::sessions::recharge(state, e).map_err(forget)?;
    let (st, key, t) = (state.clone(), e.key.clone(), track.clone());
    blocking(move || save(&st, &key, &t.id, &t.state.blocking_lock(), None))
        .await
        .map_err(forget)?;
    Ok(track)
}

/// `GET /v1/sessions/{id}/tracks/{track}`: the stored state when the store
/// is shared (another replica may have moved the track on), else this
/// process's.
pub(crate) async fn get_track(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path((id, track)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let e = crate::service::routes::sessions::session(&state, &caller.tenant.key(&id)).await?;
    if state.definitions.shared() {
        let (st, key, tk) = (state.clone(), e.key.clone(), track.clone());
        return match blocking(move || load(&st, &key, &tk)).await? {
            Some(r) => Ok(axum::Json(track_json(&track, &r.snapshot, &e)).into_response()),
            None => Err(no_track(&id, &track)),
        };
    }
    let t = find_track(&state, &e, &id, &track).await?;
    let mut body = track_json(&t.id, &t.state.lock().await.snapshot(), &e);
    body["kept"] = kept_json(&t);
    Ok(axum::Json(body).into_response())
}

/// What a track keeps for `GET …/animation`: how many frames, their
/// numbers' span (`null` when none) and the bound.
fn kept_json(t: &Track) -> Value {
    t.kept.lock().map_or(Value::Null, |k| {
        let span = k.span();
        json!({"frames": k.len(), "first": span.map(|s| s.0), "last": span.map(|s| s.1), "limit": k.limit()})
    })
}

/// `DELETE /v1/sessions/{id}/tracks/{track}`: here and in the store.
pub(crate) async fn delete_track(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path((id, track)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let e = crate::service::routes::sessions::session(&state, &caller.tenant.key(&id)).await?;
    let removed = e.tracks.lock().ok().and_then(|mut g| g.remove(&track));
    if removed.is_some() {
        let _ = crate::service::routes::sessions::recharge(&state, &e);
    }
    let (st, key, tk) = (state.clone(), e.key.clone(), track.clone());
    let stored = blocking(move || {
        st.definitions
            .delete_track(&key, &tk)
            .map_err(persist_error)
    })
    .await?;
    if removed.is_some() || stored {
        Ok(StatusCode::NO_CONTENT.into_response())
    } else {
        Err(no_track(&id, &track))
    }
}

/// One tracked and deformed frame.
pub(crate) struct TrackedFrame {
    /// The frame's number in its track.
    pub(crate) index: usize,
    /// The solved frame.
    pub(crate) frame: RigFrame,
    points: Vec<[f64; 2]>,
    /// Per point: `TrackStatus` (lk) or `DetectionStatus` (landmarks), as JSON.
    status: Value,
    /// Per point (lk only).
    confidence: Option<Vec<f64>>,
    /// The face found (landmarks tracks only; `Some(None)`: none on this frame).
    pub(crate) face: Option<Option<TrackedFace>>,
    /// The neutral's revision the frame was solved against (landmarks tracks only).
    neutral_revision: Option<u32>,
}

pub(crate) fn process(
    e: &SessionEntry,
    s: &mut TrackState,
    bytes: &[u8],
    index: usize,
) -> Result<TrackedFrame, ApiError> {
    crate::engine::cancel::check()
        .map_err(|c| ApiError::from(crate::engine::deform::DeformError::from(c)))?;
    let field = format!("frames[{index}]");
    match s {
        TrackState::Lk(s) => {
            let img = decode_image(bytes, &field)?;
            let frame = s.advance(
                &e.rig,
                &Tracker::default(),
                Some(&CorrectionParams::default()),
                img,
                &field,
            )?;
            Ok(TrackedFrame {
                index: s.frames,
                frame,
                points: s.points.clone(),
                status: json!(s.status),
                confidence: Some(s.confidence.clone()),
                face: None,
                neutral_revision: None,
            })
        }
        TrackState::Landmarks(s) => {
            let img = crate::service::http::decode_rgb_image(bytes, &field)?;
            let map = e.face_points.as_ref().ok_or_else(|| {
                ApiError::internal("a detection track on a session without face points")
            })?;
            let models = crate::service::http::face_models()?;
            let out = s
                .frame(&e.rig, map, models, &img)
                .map_err(|err| match err {
                    crate::face::track::DetectionError::Rig(r) => ApiError::from(r),
                    crate::face::track::DetectionError::Network(n) => ApiError::internal(n),
                })?;
            Ok(TrackedFrame {
                index: s.snapshot.frames,
                frame: out.frame,
                points: s.snapshot.points.clone(),
                status: json!(s.snapshot.status),
                confidence: None,
                face: Some(out.face),
                neutral_revision: Some(s.snapshot.neutral_revision),
            })
        }
    }
}

/// Brings `s` up to date with the stored state of `track` when the store
/// is shared (another replica may have moved the track on) or `key` names a
/// retried batch (blocking: the store's I/O).
///
/// # Errors
/// 404 when the track is no longer stored; the store's errors.
pub(crate) fn sync(
    st: &AppState,
    e: &SessionEntry,
    (id, track): (&str, &str),
    key: Option<&str>,
    s: &mut TrackState,
) -> Result<(), ApiError> {
    if st.definitions.shared() || key.is_some() {
        let record = load(st, &e.key, track)?.ok_or_else(|| no_track(id, track))?;
        let from = match (record.before, record.last_key) {
            (Some(before), Some(last)) if key == Some(last.as_str()) => Some(before),
            _ if record.writer != st.instance || record.snapshot.frames() != s.frames() => {
                Some(record.snapshot)
            }
            _ => None,
        };
        if let Some(resumed) = from.and_then(|snapshot| resume(e, snapshot)) {
            *s = resumed?;
        }
    }
    Ok(())
}

/// Runs `images` through track `track` in order (blocking): first brings
/// the state up to date with the store when it is shared (another replica
/// may have moved the track on: a failover, then this one rejoined; or
/// deleted it), then stores the state reached, before any answer, even
/// when a later image failed.
///
/// A batch with an `Idempotency-Key` equal to the last batch's is a retry
/// (its answer was lost, e.g. the replica died after storing the state):
/// it runs again from the state before that batch, so frame numbers do not
/// skip.
pub(crate) fn advance(
    st: &AppState,
    e: &SessionEntry,
    (id, t): (&str, &Track),
    key: Option<&str>,
    s: &mut TrackState,
    images: &[Bytes],
) -> Result<Vec<TrackedFrame>, ApiError> {
    let track = t.id.as_str();
    sync(st, e, (id, track), key, s)?;
    let before = s.snapshot();
    let mut done = Vec::with_capacity(images.len());
    let mut failed = None;
    for (k, img) in images.iter().enumerate() {
        match process(e, s, img, k) {
            Ok(d) => {
                st.metrics.observe_frame(&d.frame.frame.stats);
                t.keep(d.index, &d.frame);
                done.push(d);
            }
            Err(err) => {
                failed = Some(err);
                break;
            }
        }
    }
    if !done.is_empty() {
        save(st, &e.key, track, s, key.map(|k| (k.to_string(), before)))?;
    }
    match failed {
        Some(err) => Err(err),
        None => Ok(done),
    }
}

/// A tracked frame's JSON: its number, positions (unless `mode` is
/// weights), weights when the mesh has morph targets, stats, and the
/// tracked points with their status and confidence.
///
/// A weights-only answer is small (a few numbers a frame): it carries the
/// face's 468 landmarks only when `landmarks` asks for them.
pub(crate) fn frame_json(
    e: &SessionEntry,
    t: &TrackedFrame,
    (mode, precision): (FrameOutput, Precision),
    landmarks: bool,
) -> Value {
    let mut out = frame_fields(&t.frame, e.weights(&t.frame).as_ref(), mode, precision);
    out.insert("frame".into(), json!(t.index));
    // to 1/1000 pixel: far below any tracker's noise, and a small answer
    let points: Vec<[f64; 2]> = t
        .points
        .iter()
        .map(|p| p.map(|x| (x * 1000.0).round() / 1000.0))
        .collect();
    out.insert("points".into(), json!(points));
    out.insert("status".into(), t.status.clone());
    if let Some(c) = &t.confidence {
        out.insert("confidence".into(), json!(c));
    }
    if let Some(face) = &t.face {
        if let Some(Value::Object(stats)) = out.get_mut("stats") {
            stats.insert("face".into(), json!(face.is_some()));
            stats.insert("neutral_revision".into(), json!(t.neutral_revision));
        }
        out.insert(
            "face".into(),
            face.as_ref().map_or(
                Value::Null,
                |f| json!({"score": milli(f.score), "box": f.bbox.map(milli), "detected": f.detected}),
            ),
        );
        if mode == FrameOutput::Positions || landmarks {
            out.insert(
                "landmarks".into(),
                face.as_ref()
                    .map_or(Value::Null, |f| points_json(&f.landmarks.points)),
            );
        }
    }
    Value::Object(out)
}

/// Options of a track's frames (query string).
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct TrackFrameQuery {
    /// `positions` (default) or `weights`.
    pub output: Option<FrameOutput>,
    /// The face's 468 landmarks in the answer: with binary positions of one frame of a
    /// landmarks track they follow the positions (x, y, z as f32, pixels; `x-landmark-count` says
    /// how many, 0: no face); a JSON answer of weights carries them only with this (a JSON answer
    /// of positions always does).
    #[serde(default)]
    pub landmarks: bool,
    /// Decimal places of JSON positions (0 to 9; default every digit).
    pub precision: Option<u8>,
}

/// A binary answer: the frames' positions back to back (f32 x, y, z per vertex). One frame also
/// carries its stats as `x-*` headers, and with `landmarks` its face's landmarks after the
/// positions.
fn binary_frames(
    e: &SessionEntry,
    done: &[TrackedFrame],
    batch: bool,
    landmarks: bool,
) -> Response {
    let mut bytes: Vec<u8> = done
        .iter()
        .flat_map(|d| positions_f32_le(&d.frame.frame.positions))
        .collect();
    let face = done
        .first()
        .and_then(|d| d.face.as_ref())
        .and_then(Option::as_ref);
    let mut counts = vec![
        ("x-frame-count", done.len()),
        ("x-vertex-count", e.session().rest_positions().len()),
    ];
    if landmarks {
        let points = face.map_or(&[][..], |f| &f.landmarks.points[..]);
        for p in points {
            for x in p {
                bytes.extend_from_slice(&x.to_le_bytes());
            }
        }
        counts.push(("x-landmark-count", points.len()));
    }
    let mut r = octet_response(bytes, &counts);
    if let (false, Some(d)) = (batch, done.first()) {
        crate::service::frame_json::stats_headers(r.headers_mut(), &d.frame);
        if let Some(face) = &d.face {
            let v = if face.is_some() { "true" } else { "false" };
            r.headers_mut()
                .insert("x-face", HeaderValue::from_static(v));
        }
        if let Some(n) = d.neutral_revision {
            r.headers_mut()
                .insert("x-neutral-revision", HeaderValue::from(n));
        }
    }
    r
}

/// `POST /v1/sessions/{id}/tracks/{track}/frames`: one `image/png` or
/// `image/jpeg` body, or a `multipart/form-data` batch of images in order.
pub(crate) async fn post_track_frames(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path((id, track)): Path<(String, String)>,
    q: QueryResult<TrackFrameQuery>,
    req: Request,
) -> Result<Response, ApiError> {
    let q = query(q)?;
    let mode = q.output.unwrap_or_default();
    let precision = Precision::parse(q.precision)?;
    let with_landmarks = q.landmarks;
    let accept = req
        .headers()
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let output = negotiate::choose(accept.as_deref()).ok_or_else(not_acceptable)?;
    let ct = content_type(req.headers());
    let key = idempotency_key(req.headers())?;
    let e = crate::service::routes::sessions::session(&state, &caller.tenant.key(&id)).await?;
    if mode == FrameOutput::Weights {
        require_targets(&e, "output")?;
    }
    let t = find_track(&state, &e, &id, &track).await?;
    if with_landmarks && output == Output::Binary && mode == FrameOutput::Weights {
        return Err(ApiError::invalid(
            "landmarks=true adds the face's landmarks to a binary answer of positions, or to a JSON answer of weights; binary weights are the weights alone",
        )
        .at("landmarks"));
    }
    if with_landmarks && output == Output::Glb {
        return Err(
            ApiError::invalid("landmarks=true is for JSON or binary answers, not GLB")
                .at("landmarks"),
        );
    }
    let (images, batch) = read_images(&ct, req, &state).await?;
    state.auth.debit(&caller, images.len().saturating_sub(1));
    if with_landmarks && batch && output == Output::Binary {
        return Err(
            ApiError::invalid("landmarks=true is for one frame a request, not a batch")
                .at("landmarks"),
        );
    }
    if batch && output == Output::Glb {
        return Err(ApiError::new(
            StatusCode::NOT_ACCEPTABLE,
            "a batch of frames is offered as application/json or application/octet-stream; post frames one by one for GLB",
        ));
    }
    // frames of one track run one at a time, in arrival order
    let guard = t.state.clone().lock_owned().await;
    let st = state.clone();
    state
        .run_job(move || -> Result<Response, ApiError> {
            let mut guard = guard;
            let done = advance(&st, &e, (&id, &t), key.as_deref(), &mut guard, &images)
                .map_err(|err| if batch { err } else { single_image(err) })?;
            Ok(match output {
                Output::Json if batch => axum::Json(json!({"frames": done.iter().map(|d| frame_json(&e, d, (mode, precision), with_landmarks)).collect::<Vec<_>>()}))
                    .into_response(),
                Output::Json => axum::Json(frame_json(&e, &done[0], (mode, precision), with_landmarks)).into_response(),
                Output::Binary if mode == FrameOutput::Weights => {
                    let bytes: Vec<u8> = done
                        .iter()
                        .filter_map(|d| e.weights(&d.frame))
                        .flat_map(|(w, _)| weights_f32_le(&w.weights))
                        .collect();
                    let targets = e.blendshapes.as_ref().map_or(0, |b| b.names().len());
                    octet_response(
                        bytes,
                        &[("x-frame-count", done.len()), ("x-target-count", targets)],
                    )
                }
                Output::Glb if mode == FrameOutput::Weights => {
                    let f = &done[0].frame;
                    // the mode was checked against the session's targets on entry
                    let fitted = e
                        .weights(f)
                        .ok_or_else(|| ApiError::internal("the session's weight fit is missing"))?;
                    weights_response(&e, f, &fitted, Output::Glb)?
                }
                Output::Binary => binary_frames(&e, &done, batch, with_landmarks),
                Output::Glb => {
                    let f = &done[0].frame;
                    glb_response(glb_for(&e, &f.frame.positions, f.head_pose.as_ref())?)
                }
            })
        })
        .await?
}

/// A single image's error speaks of "the frame", not `frames[0]` (a batch's
/// errors name their frame).
pub(crate) fn single_image(mut err: ApiError) -> ApiError {
    if let Some(rest) = err.detail.strip_prefix("frames[0]: ") {
        err.detail = match rest.strip_prefix("is ") {
            Some(_) => format!("the frame {rest}"),
            None => format!("the frame: {rest}"),
        };
    }
    err.pointer = err.pointer.and_then(|p| match p.strip_prefix("frames[0]") {
        None => Some(p),
        Some("") => None,
        Some(rest) => Some(rest.trim_start_matches('.').to_string()),
    });
    err
}

/// Reads one image body, or a multipart batch of images in order.
pub(crate) async fn read_images(
    ct: &str,
    req: Request,
    state: &AppState,
) -> Result<(Vec<Bytes>, bool), ApiError> {
    Ok(match ct {
        "image/png" | "image/jpeg" => (
            vec![Bytes::from_request(req, state).await.map_err(body_error)?],
            false,
        ),
        "multipart/form-data" => {
            let mut mp = Multipart::from_request(req, state)
                .await
                .map_err(|err| ApiError::bad_request(format!("multipart: {err}")))?;
            let mut v = Vec::new();
            while let Some(f) = mp
                .next_field()
                .await
                .map_err(|err| ApiError::bad_request(format!("multipart: {err}")))?
            {
                v.push(f.bytes().await.map_err(|err| {
                    if err.status() == StatusCode::PAYLOAD_TOO_LARGE {
                        ApiError::too_large(format!("multipart: {err}"))
                    } else {
                        ApiError::bad_request(format!("multipart: {err}"))
                    }
                })?);
            }
            if v.is_empty() {
                return Err(ApiError::invalid("the multipart body holds no images").at("frames"));
            }
            (v, true)
        }
        other => {
            return Err(ApiError::unsupported_media(format!(
                "Content-Type '{other}' is not accepted here; send image/png, image/jpeg or multipart/form-data with several images"
            )));
        }
    })
}
