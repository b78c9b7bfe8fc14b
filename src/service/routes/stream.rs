//! `GET /v1/sessions/{id}/stream`: a WebSocket of frames in and faces out,
//! optionally driving several avatars from one video (the paper's
//! imitation).
//!
//! * **In:** a binary message is a frame image (JPEG or PNG) for the
//!   stream's track; a text message is a JSON frame as `/frames` takes it
//!   (points, displacements, landmarks, with `time`). Every client message
//!   has a number, counting from 0.
//! * **Out:** one message per target session per answered frame: JSON
//!   (`?format=json`) `{"frame", "session", "positions" | "weights",
//!   "stats"}`, or binary: a 64-byte header then f32 values (see
//!   [`binary_answer`]). A frame that fails answers `{"error": problem}`.
//! * **Latest wins.** While a frame is being solved, newer messages replace
//!   the one waiting (one at most), so a stream that sends faster than it is
//!   answered drops stale frames instead of queueing them; each answer says
//!   how many were dropped before it.
//! * **State.** The stream runs on a track (`?track=` continues one, else a
//!   new one is made and named in the `x-track-id` header of the upgrade),
//!   stored every half second and at the end, so a client that reconnects,
//!   through another replica too, continues it.
//! * **Imitation.** `?also=ID,ID:1.5` (at most 16) solves each frame on
//!   those sessions too, with an optional exaggeration each: an image is
//!   detected once, on the stream's track, and its face drives every target
//!   from the person's first frame as their neutral.

use crate::engine::pipeline::On;
use crate::face::{DetectionTrack, NeutralChoice, TrackedFace};
use crate::service::AppState;
use crate::service::auth::Caller;
use crate::service::error::{ApiError, problem_body};
use crate::service::frame_json::{FrameOutput, FrameRequest, Precision, frame_fields, to_input};
use crate::service::http::require_targets;
use crate::service::routes::samples::{QueryResult, query};
use crate::service::routes::sessions::session;
use crate::service::routes::tracks::{
    CreateTrack, TrackReference, find_track, new_track, process, save, single_image, sync,
};
use crate::service::store::{SessionEntry, Track, TrackMethod, TrackState};
use axum::Extension;
use axum::body::Bytes;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, State};
use axum::http::HeaderValue;
use axum::response::Response;
use serde_json::{Value, json};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Most sessions one stream drives besides its own.
pub(crate) const MAX_ALSO: usize = 16;

/// Close codes (RFC 6455 §7.4).
mod close {
    /// The server is draining: reconnect (to another replica).
    pub(super) const RECONNECT: u16 = 1012;
    /// The client went quiet (no message or pong for a minute).
    pub(super) const IDLE: u16 = 1001;
    /// Unusable input that ends the stream.
    pub(super) const POLICY: u16 = 1008;
}

/// Query of `GET /v1/sessions/{id}/stream`.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct StreamQuery {
    /// `binary` (default) or `json`.
    format: Option<StreamFormat>,
    /// `positions` (default) or `weights`.
    output: Option<FrameOutput>,
    /// Other sessions to drive: `ID` or `ID:exaggeration`, comma-separated.
    also: Option<String>,
    /// A track of this session to continue (default: a new one).
    track: Option<String>,
    /// The new track's reference: `session` or `first_frame` (as `POST .../tracks`).
    reference: Option<TrackReference>,
    /// The new track's method: `landmarks` (the default when the session's points are the face
    /// models') or `lk`.
    method: Option<TrackMethod>,
    /// This session's exaggeration (default 1).
    exaggeration: Option<f64>,
    /// With binary positions: the face's landmarks after each answer.
    #[serde(default)]
    landmarks: bool,
    /// Decimal places of JSON positions (`format=json`; 0 to 9, default every digit).
    precision: Option<u8>,
    /// The API key, for browsers, which cannot set a WebSocket's
    /// `Authorization` header (RFC 6750 §2.3): accepted here so the query
    /// parses, and read from the raw query by the key check before routing.
    #[serde(rename = "access_token")]
    _access_token: Option<String>,
}

/// How answers are encoded.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
enum StreamFormat {
    /// A 32-byte header, then little-endian f32 values.
    #[default]
    Binary,
    /// Text messages of JSON.
    Json,
}

/// One session a stream drives.
struct Target {
    entry: Arc<SessionEntry>,
    exaggeration: f64,
    /// Its own detection state for images (the primary's is the track's).
    detection: Option<DetectionTrack>,
}

/// What a stream answers with, fixed at open.
#[derive(Clone, Copy)]
struct Shape {
    format: StreamFormat,
    output: FrameOutput,
    landmarks: bool,
    precision: Precision,
}

/// `GET /v1/sessions/{id}/stream`: checks everything it can before the
/// upgrade (sessions, track, options), so a bad stream is a 4xx, not a
/// socket that closes.
pub(crate) async fn open_stream(
    State(state): State<AppState>,
    Extension(caller): Extension<Caller>,
    Path(id): Path<String>,
    q: QueryResult<StreamQuery>,
    ws: WebSocketUpgrade,
) -> Result<Response, ApiError> {
    let q = query(q)?;
    let x = q.exaggeration.unwrap_or(1.0);
    if !(x.is_finite() && (0.0..=10.0).contains(&x)) {
        return Err(
            ApiError::invalid(format!("exaggeration = {x} must be in [0, 10]")).at("exaggeration"),
        );
    }
    let e = session(&state, &caller.tenant.key(&id)).await?;
    let shape = Shape {
        format: q.format.unwrap_or_default(),
        output: q.output.unwrap_or_default(),
        landmarks: q.landmarks,
        precision: Precision::parse(q.precision)?,
    };
    if shape.landmarks
        && (shape.format == StreamFormat::Json || shape.output == FrameOutput::Weights)
    {
        return Err(ApiError::invalid("landmarks=true adds the face's landmarks to binary answers of positions (format=binary)").at("landmarks"));
    }
    let track = match &q.track {
        Some(t) => {
            let track = find_track(&state, &e, &id, t).await?;
            // once, at open: the stream then holds the track, and stores it as it goes
            let mut guard = track.state.clone().lock_owned().await;
            let (st, entry, ids) = (state.clone(), e.clone(), (id.clone(), t.clone()));
            tokio::task::spawn_blocking(move || {
                sync(&st, &entry, (&ids.0, &ids.1), None, &mut guard)
            })
            .await
            .map_err(ApiError::internal)??;
            track
        }
        None => {
            // a stream's images go to a detection track when the session can take one
            let method = q
                .method
                .or(e.face_points.is_some().then_some(TrackMethod::Landmarks));
            let req = CreateTrack {
                method,
                reference: q.reference,
                ..CreateTrack::default()
            };
            new_track(&state, &e, &req).await?
        }
    };
    let detects = matches!(*track.state.lock().await, TrackState::Landmarks(_));
    let mut targets = vec![Target {
        entry: e.clone(),
        exaggeration: x,
        detection: None,
    }];
    for (k, (tid, tx)) in parse_also(q.also.as_deref())?.into_iter().enumerate() {
        let t = session(&state, &caller.tenant.key(&tid))
            .await
            .map_err(|err| ApiError {
                pointer: Some(format!("also[{k}]")),
                ..err
            })?;
        let detection = match (&t.face_points, detects) {
            (Some(map), true) => Some(DetectionTrack::new(
                map,
                NeutralChoice {
                    first_frame: true,
                    refine: false,
                },
            )),
            _ => None,
        };
        targets.push(Target {
            entry: t,
            exaggeration: tx.unwrap_or(x),
            detection,
        });
    }
    if shape.output == FrameOutput::Weights {
        for (k, t) in targets.iter().enumerate() {
            require_targets(&t.entry, "output").map_err(|err| match k {
                0 => err,
                _ => err.at(format!("also[{}]", k - 1)),
            })?;
        }
    }
    let track_id = track.id.clone();
    let max = state.config.max_body_bytes;
    let mut resp =
        ws.max_message_size(max)
            .max_frame_size(max)
            .on_upgrade(move |socket| async move {
                state.metrics.streams_open.inc();
                let mut s = Stream {
                    state: state.clone(),
                    caller,
                    id,
                    track,
                    targets: Arc::new(std::sync::Mutex::new(targets)),
                    shape,
                    dropped: 0,
                    saved: Instant::now(),
                    dirty: false,
                };
                s.run(socket).await;
                state.metrics.streams_open.dec();
            });
    if let Ok(v) = HeaderValue::from_str(&track_id) {
        resp.headers_mut().insert("x-track-id", v);
    }
    Ok(resp)
}

/// `ID` or `ID:exaggeration`, comma-separated, at most [`MAX_ALSO`].
fn parse_also(also: Option<&str>) -> Result<Vec<(String, Option<f64>)>, ApiError> {
    let Some(also) = also.filter(|a| !a.trim().is_empty()) else {
        return Ok(Vec::new());
    };
    let items: Vec<&str> = also.split(',').map(str::trim).collect();
    if items.len() > MAX_ALSO {
        return Err(ApiError::invalid(format!(
            "also names {} sessions; a stream drives at most {MAX_ALSO} besides its own",
            items.len()
        ))
        .at("also"));
    }
    items
        .into_iter()
        .enumerate()
        .map(|(k, item)| {
            let (sid, x) = match item.split_once(':') {
                None => (item, None),
                Some((sid, x)) => {
                    let v = x
                        .parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite() && (0.0..=10.0).contains(v))
                        .ok_or_else(|| {
                            ApiError::invalid(format!(
                                "also[{k}] = '{item}': the exaggeration after ':' must be a number in [0, 10]"
                            ))
                            .at(format!("also[{k}]"))
                        })?;
                    (sid, Some(v))
                }
            };
            Ok((sid.to_string(), x))
        })
        .collect()
}

/// One client message waiting to be solved.
struct Pending {
    number: usize,
    received: Instant,
    body: Message,
}

/// An open stream.
struct Stream {
    state: AppState,
    caller: Caller,
    id: String,
    track: Arc<Track>,
    /// The sessions it drives; locked by the one frame job at a time.
    targets: Arc<std::sync::Mutex<Vec<Target>>>,
    shape: Shape,
    /// Frames dropped since the last answer (latest wins).
    dropped: u32,
    saved: Instant,
    /// Whether the track moved on since it was last stored.
    dirty: bool,
}

/// A solved frame's answers, one message a target.
type Answers = Vec<Message>;

impl Stream {
    async fn run(&mut self, mut socket: WebSocket) {
        let mut pending: Option<Pending> = None;
        let mut job: Option<tokio::task::JoinHandle<Answers>> = None;
        let mut count = 0usize;
        let mut last_heard = Instant::now();
        let mut tick = tokio::time::interval(Duration::from_millis(250));
        let mut last_ping = Instant::now();
        let why = loop {
            if job.is_none()
                && let Some(p) = pending.take()
            {
                job = Some(self.start(p));
            }
            tokio::select! {
                msg = socket.recv() => {
                    let Some(Ok(msg)) = msg else {
                        // gone, or a protocol error (tungstenite answers an
                        // oversized message with close 1009 itself)
                        break None;
                    };
                    last_heard = Instant::now();
                    match msg {
                        Message::Text(_) | Message::Binary(_) => {
                            let number = count;
                            count += 1;
                            if let Err(err) = self.state.auth.charge_frames(&self.caller, 1) {
                                self.dropped += 1;
                                let _ = socket.send(error_message(number, &self.id, &err)).await;
                                continue;
                            }
                            if pending.replace(Pending { number, received: last_heard, body: msg }).is_some() {
                                self.dropped += 1;
                                self.state.metrics.stream_dropped.inc();
                            }
                        }
                        Message::Close(_) => break None,
                        Message::Ping(_) | Message::Pong(_) => {}
                    }
                }
                done = async { match job.as_mut() { Some(h) => h.await, None => std::future::pending().await } } => {
                    job = None;
                    match done {
                        Ok(answers) => {
                            for a in answers {
                                if socket.send(a).await.is_err() {
                                    return self.finish().await;
                                }
                            }
                        }
                        Err(err) => {
                            tracing::error!(error = %err, "a stream's frame job failed");
                            break Some((close::POLICY, "internal error; it has been logged".to_string()));
                        }
                    }
                }
                _ = tick.tick() => {
                    if !self.state.ready.load(std::sync::atomic::Ordering::SeqCst) {
                        break Some((close::RECONNECT, "server draining; reconnect".to_string()));
                    }
                    if last_heard.elapsed() > Duration::from_secs(60) {
                        break Some((close::IDLE, "no message or pong for 60 s".to_string()));
                    }
                    if last_ping.elapsed() > Duration::from_secs(20) {
                        last_ping = Instant::now();
                        let _ = socket.send(Message::Ping(Bytes::from_static(b"visage"))).await;
                    }
                    if self.dirty && self.saved.elapsed() > Duration::from_millis(500) && job.is_none() {
                        self.store().await;
                    }
                }
            }
        };
        if let Some(h) = job.take() {
            let _ = h.await;
        }
        if let Some((code, reason)) = why {
            let _ = socket
                .send(Message::Close(Some(CloseFrame {
                    code,
                    reason: reason.into(),
                })))
                .await;
        }
        self.finish().await;
    }

    /// Stores the track's state if it moved on.
    async fn finish(&mut self) {
        if self.dirty {
            self.store().await;
        }
    }

    async fn store(&mut self) {
        let key = match self.targets.lock() {
            Ok(t) => t[0].entry.key.clone(),
            Err(_) => return,
        };
        let (st, track) = (self.state.clone(), self.track.clone());
        let r = tokio::task::spawn_blocking(move || {
            let s = track.state.blocking_lock();
            save(&st, &key, &track.id, &s, None)
        })
        .await;
        if let Ok(Err(e)) = r {
            tracing::warn!(error = %e.detail, "storing a stream's track failed");
        }
        self.saved = Instant::now();
        self.dirty = false;
    }

    /// Solves `p` on every target in a job; answers what it can.
    fn start(&mut self, p: Pending) -> tokio::task::JoinHandle<Answers> {
        let dropped = std::mem::take(&mut self.dropped);
        let image = matches!(p.body, Message::Binary(_));
        self.dirty |= image;
        let targets = self.targets.clone();
        let (st, track, id, shape) = (
            self.state.clone(),
            self.track.clone(),
            self.id.clone(),
            self.shape,
        );
        let number = p.number;
        tokio::spawn(async move {
            let guard = image.then(|| track.state.clone());
            let guard = match guard {
                Some(m) => Some(m.lock_owned().await),
                None => None,
            };
            let job_state = st.clone();
            let run = st
                .run_job(move || {
                    let mut guard = guard;
                    let Ok(mut targets) = targets.lock() else {
                        return vec![error_message(
                            p.number,
                            &id,
                            &ApiError::internal("a stream's state was poisoned"),
                        )];
                    };
                    solve_all(
                        &job_state,
                        (&id, &track),
                        guard.as_deref_mut(),
                        &mut targets,
                        &p,
                        shape,
                        dropped,
                    )
                })
                .await;
            match run {
                Ok(out) => out,
                Err(err) => vec![error_message(number, "", &err)],
            }
        })
    }
}

/// One message solved on every target (blocking).
fn solve_all(
    st: &AppState,
    (_, track): (&str, &Track),
    state: Option<&mut TrackState>,
    targets: &mut [Target],
    p: &Pending,
    shape: Shape,
    dropped: u32,
) -> Vec<Message> {
    let mut out = Vec::with_capacity(targets.len());
    let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
    let meta = |k: usize, face: Option<bool>, time: Option<f64>| Meta {
        number: p.number,
        dropped,
        time,
        server_ms: ms(p.received) as f32,
        face,
        session: k as u16,
    };
    match (&p.body, state) {
        (Message::Binary(bytes), Some(s)) => {
            let Some((first, rest)) = targets.split_first_mut() else {
                return out;
            };
            let primary = &first.entry;
            if let TrackState::Landmarks(d) = s {
                d.exaggeration = first.exaggeration;
            }
            let tracked = process(primary, s, bytes, 0);
            let tracked = match tracked {
                Ok(t) => t,
                Err(err) => {
                    out.push(error_message(p.number, &primary.id, &single_image(err)));
                    return out;
                }
            };
            st.metrics.observe_frame(&tracked.frame.frame.stats);
            st.metrics.stream_detections.inc();
            track.keep(tracked.index, &tracked.frame);
            let face: Option<TrackedFace> = tracked.face.clone().flatten();
            let found = tracked.face.as_ref().map(Option::is_some);
            out.push(answer(
                primary,
                &tracked.frame,
                meta(0, found, None),
                shape,
                face.as_ref(),
            ));
            for (k, t) in rest.iter_mut().enumerate() {
                let (Some(det), Some(map)) = (t.detection.as_mut(), t.entry.face_points.as_ref())
                else {
                    out.push(error_message(p.number, &t.entry.id, &ApiError::invalid("this session's points are not landmarks the face models give, so an image cannot drive it").at(format!("also[{k}]"))));
                    continue;
                };
                match det.solve(&t.entry.rig, map, face.clone(), t.exaggeration) {
                    Ok(f) => {
                        st.metrics.observe_frame(&f.frame.frame.stats);
                        out.push(answer(
                            &t.entry,
                            &f.frame,
                            meta(k + 1, found, None),
                            shape,
                            face.as_ref(),
                        ));
                    }
                    Err(err) => {
                        out.push(error_message(p.number, &t.entry.id, &ApiError::from(err)))
                    }
                }
            }
        }
        (Message::Text(text), _) => {
            let req: FrameRequest =
                match crate::service::error::parse_json("frame", text.as_bytes()) {
                    Ok(r) => r,
                    Err(err) => {
                        out.push(error_message(p.number, &targets[0].entry.id, &err));
                        return out;
                    }
                };
            for (k, t) in targets.iter().enumerate() {
                let e = &t.entry;
                let mut req_k = req.clone();
                if k > 0 || req_k.exaggeration.is_none() {
                    req_k.exaggeration = Some(t.exaggeration);
                }
                let key = format!("stream:{}", track.id);
                let solved = to_input(&e.rig, &req_k, None).and_then(|input| {
                    e.rig
                        .run(&input, On::pooled(Some(&key)))
                        .map_err(ApiError::from)
                });
                match solved {
                    Ok(f) => {
                        st.metrics.observe_frame(&f.frame.stats);
                        out.push(answer(e, &f, meta(k, None, req.time), shape, None));
                    }
                    Err(err) => out.push(error_message(p.number, &e.id, &err)),
                }
            }
        }
        _ => {}
    }
    out
}

/// What the header of an answer says besides its values.
struct Meta {
    number: usize,
    dropped: u32,
    time: Option<f64>,
    server_ms: f32,
    face: Option<bool>,
    session: u16,
}

/// One target's answer in the stream's format.
fn answer(
    e: &SessionEntry,
    f: &crate::engine::pipeline::RigFrame,
    m: Meta,
    shape: Shape,
    face: Option<&TrackedFace>,
) -> Message {
    let weights = (shape.output == FrameOutput::Weights || shape.format == StreamFormat::Json)
        .then(|| e.weights(f))
        .flatten();
    match shape.format {
        StreamFormat::Json => {
            let mut out = frame_fields(f, weights.as_ref(), shape.output, shape.precision);
            out.insert("frame".into(), json!(m.number));
            out.insert("session".into(), json!(e.id));
            if let Some(Value::Object(stats)) = out.get_mut("stats") {
                stats.insert("dropped".into(), json!(m.dropped));
                stats.insert("server_ms".into(), json!(m.server_ms));
                if let Some(found) = m.face {
                    stats.insert("face".into(), json!(found));
                }
                if let Some(t) = m.time {
                    stats.insert("time".into(), json!(t));
                }
            }
            Message::Text(Value::Object(out).to_string().into())
        }
        StreamFormat::Binary => {
            let values: Vec<f32> = match (&shape.output, &weights) {
                (FrameOutput::Weights, Some((w, _))) => w.weights.clone(),
                _ => f
                    .frame
                    .positions
                    .iter()
                    .flatten()
                    .map(|&x| x as f32)
                    .collect(),
            };
            let lm: &[[f32; 3]] = match (shape.landmarks, face) {
                (true, Some(face)) => &face.landmarks.points,
                _ => &[],
            };
            Message::Binary(binary_answer(&m, f, &values, lm).into())
        }
    }
}

/// Size of a binary answer's header, bytes.
pub(crate) const HEADER_BYTES: usize = 64;

/// A binary answer: a 64-byte little-endian header, then `values` as f32
/// (positions x, y, z per vertex in upload order, mesh units, or weights in
/// the mesh's target order), then `landmarks` as f32 x, y, z (image pixels,
/// y down).
///
/// | bytes | field |
/// |---|---|
/// | 0–3 | u32: the client message's number |
/// | 4–7 | u32: frames dropped before this one (latest wins) |
/// | 8–15 | f64: the frame's `time` (seconds), NaN when it had none |
/// | 16–19 | f32: server milliseconds from receipt to answer |
/// | 20–21 | u16 flags: 1 face found, 2 converged, 4 implausible, 8 dropped before, 16 head pose |
/// | 22–23 | u16: which session, 0 the stream's own, k the k-th of `also` |
/// | 24–27 | u32: number of f32 values |
/// | 28–31 | u32: number of landmarks (3 f32 each) |
/// | 32–47 | 4 f32: the head pose's rotation, a unit quaternion x, y, z, w (mesh axes) |
/// | 48–59 | 3 f32: its translation, mesh units |
/// | 60–63 | f32: its image scale relative to the reference |
fn binary_answer(
    m: &Meta,
    f: &crate::engine::pipeline::RigFrame,
    values: &[f32],
    landmarks: &[[f32; 3]],
) -> Vec<u8> {
    let mut flags = 0u16;
    if m.face == Some(true) {
        flags |= 1;
    }
    if f.frame.stats.converged {
        flags |= 2;
    }
    if f.quality.implausible {
        flags |= 4;
    }
    if m.dropped > 0 {
        flags |= 8;
    }
    let pose = f.head_pose.as_ref();
    if pose.is_some() {
        flags |= 16;
    }
    let identity = crate::engine::pipeline::HeadPose::IDENTITY;
    let pose = pose.unwrap_or(&identity);
    let mut out = Vec::with_capacity(HEADER_BYTES + 4 * (values.len() + 3 * landmarks.len()));
    out.extend_from_slice(&(m.number as u32).to_le_bytes());
    out.extend_from_slice(&m.dropped.to_le_bytes());
    out.extend_from_slice(&m.time.unwrap_or(f64::NAN).to_le_bytes());
    out.extend_from_slice(&m.server_ms.to_le_bytes());
    out.extend_from_slice(&flags.to_le_bytes());
    out.extend_from_slice(&m.session.to_le_bytes());
    out.extend_from_slice(&(values.len() as u32).to_le_bytes());
    out.extend_from_slice(&(landmarks.len() as u32).to_le_bytes());
    for x in pose
        .rotation
        .iter()
        .chain(&pose.translation)
        .chain([&pose.scale])
    {
        out.extend_from_slice(&(*x as f32).to_le_bytes());
    }
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    for p in landmarks {
        for x in p {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
    out
}

/// `{"error": problem}` for client message `number` on `session`.
fn error_message(number: usize, session: &str, err: &ApiError) -> Message {
    let mut problem = problem_body(err.status, &err.detail, err.pointer.as_deref());
    problem["frame"] = json!(number);
    if !session.is_empty() {
        problem["session"] = json!(session);
    }
    Message::Text(json!({ "error": problem }).to_string().into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn also_takes_ids_and_exaggerations_and_is_bounded() {
        assert!(parse_also(None).unwrap().is_empty());
        assert_eq!(
            parse_also(Some("a, b:1.5")).unwrap(),
            vec![("a".to_string(), None), ("b".to_string(), Some(1.5))]
        );
        let e = parse_also(Some("a:x")).unwrap_err();
        assert_eq!(e.pointer.as_deref(), Some("also[0]"));
        let many = vec!["a"; MAX_ALSO + 1].join(",");
        assert!(parse_also(Some(&many)).is_err());
    }
}
