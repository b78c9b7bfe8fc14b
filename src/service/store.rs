//! The session store: factored sessions by id, bounded by total bytes with
//! least-recently-used eviction.

use crate::engine::deform::DeformationSession;
use crate::engine::mesh::Mesh;
use crate::engine::mesh::gltf_in::GltfSource;
use crate::engine::pipeline::Rig;
use crate::service::tenant::StoreKey;
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex};

/// One live session and what its outputs need.
#[derive(Debug)]
pub struct SessionEntry {
    /// Random, unguessable id.
    pub id: String,
    /// Where the session lives: its tenant's space and its id. The store
    /// maps are keyed by it, so another tenant never finds it.
    pub key: crate::service::tenant::StoreKey,
    /// The factored system with its point map, pose model and transfer;
    /// it also owns the pool of warm streams that stateless frames use.
    pub rig: Rig,
    /// The uploaded mesh (triangles and UVs for GLB output).
    pub mesh: Mesh,
    /// The uploaded glTF asset, when the upload was glTF.
    pub gltf: Option<GltfSource>,
    /// The weight fit of the mesh's own morph targets, when it has any.
    pub blendshapes: Option<crate::output::blendshapes::BlendshapeFit>,
    /// Summary returned by the API.
    pub summary: serde_json::Value,
    /// Bytes charged against the store budget.
    pub bytes: usize,
    /// Pyramid of the neutral video frame, built once (tracks start from it).
    pub reference: Option<Arc<crate::track::Pyramid>>,
    /// Image tracks on this session, by id.
    pub tracks: Mutex<HashMap<String, Arc<Track>>>,
    /// Which of the face models' 468 landmarks each session point is, when detection tracks can
    /// serve this session (16 features, or the `mediapipe` scheme).
    pub face_points: Option<crate::face::PointMap>,
    /// The track method when `POST .../tracks` names none: `lk` when the client gave the
    /// reference points (as before detection existed), else `landmarks`.
    pub default_method: TrackMethod,
    /// Bytes beyond `bytes` held now: the tracks' frame pyramids and the
    /// warm streams' caches. Charged against the budget by
    /// [`SessionStore::recharge`].
    pub extra_bytes: std::sync::atomic::AtomicUsize,
    /// When this replica last saw the session's definition in the store
    /// (built, created or checked).
    pub checked: Mutex<std::time::Instant>,
}

impl SessionEntry {
    /// The blendshape weights of a solved frame, when the mesh has morph
    /// targets, and the milliseconds the fit took.
    pub fn weights(
        &self,
        f: &crate::engine::pipeline::RigFrame,
    ) -> Option<(crate::output::blendshapes::Weights, f64)> {
        let fit = self.blendshapes.as_ref()?;
        let t = std::time::Instant::now();
        let w = fit.fit(
            &self.mesh.positions,
            &f.frame.positions,
            &f.measured,
            f.depth,
        );
        Some((w, t.elapsed().as_secs_f64() * 1e3))
    }

    /// What the tracks and warm streams hold now, bytes: one frame pyramid
    /// (the size of the reference's) per track, its kept frames, plus each
    /// stream's caches.
    pub fn measure_extra(&self) -> usize {
        let per_track = self.reference.as_ref().map_or(0, |r| r.bytes());
        let tracks = self.tracks.lock().map_or(0, |g| {
            g.values()
                .map(|t| {
                    per_track
                        + t.state.try_lock().map_or(0, |s| s.stream().extra_bytes())
                        + t.kept.lock().map_or(0, |k| k.bytes())
                })
                .sum()
        });
        tracks + self.rig.pool_bytes()
    }

    /// Bytes charged against the budget now.
    pub fn charged(&self) -> usize {
        self.bytes + self.extra_bytes.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The factored deformation system.
    pub fn session(&self) -> &DeformationSession {
        &self.rig.session
    }
}

/// One video stream on a session: its previous frame and points.
#[derive(Debug)]
pub struct Track {
    /// Random id.
    pub id: String,
    /// The stream's state. An async mutex, held for a whole frame, so
    /// frames of one track are processed one at a time in arrival order
    /// (tokio's mutex is fair: waiters are served first come, first served).
    pub state: Arc<tokio::sync::Mutex<TrackState>>,
    /// The latest answered frames, for a clip made without sending them
    /// again. A plain mutex: held only to push or copy, never across a
    /// solve.
    pub kept: Mutex<KeptFrames>,
}

impl Track {
    /// A new track `id` in `state`, keeping up to `keep` frames.
    pub fn new(id: String, state: TrackState, keep: usize) -> Track {
        Track {
            id,
            state: Arc::new(tokio::sync::Mutex::new(state)),
            kept: Mutex::new(KeptFrames::new(keep)),
        }
    }

    /// Keeps the answered frame `index` (numbers count from 1, as answers
    /// do).
    pub fn keep(&self, index: usize, frame: &crate::engine::pipeline::RigFrame) {
        if let Ok(mut k) = self.kept.lock() {
            k.keep(index, frame.handle_frame());
        }
    }
}

/// A track's latest answered frames, as what their solves took (the
/// handles' displacements, their mask and the head pose, about 25 bytes a
/// handle), so that `GET …/tracks/{t}/animation` can solve them again
/// into a clip. At most `cap` frames, the oldest dropped first. Held in
/// memory by the replica that answered them, for as long as the track is
/// held there (deleted, evicted with its session, or a restart: gone); not
/// part of the track's stored state.
#[derive(Debug)]
pub struct KeptFrames {
    frames: VecDeque<(usize, crate::engine::pipeline::HandleFrame)>,
    cap: usize,
}

impl KeptFrames {
    /// Empty, holding at most `cap` frames.
    pub fn new(cap: usize) -> KeptFrames {
        KeptFrames {
            frames: VecDeque::new(),
            cap,
        }
    }

    /// Keeps frame `index`. A frame numbered at or before the last kept
    /// (a retried batch, answered again from the state before it) replaces
    /// the frames from its number on.
    pub fn keep(&mut self, index: usize, frame: crate::engine::pipeline::HandleFrame) {
        if self.cap == 0 {
            return;
        }
        while self.frames.back().is_some_and(|(k, _)| *k >= index) {
            self.frames.pop_back();
        }
        self.frames.push_back((index, frame));
        while self.frames.len() > self.cap {
            self.frames.pop_front();
        }
    }

    /// The kept frames numbered `from..=to` (either end open), in order,
    /// with their numbers.
    pub fn select(
        &self,
        from: Option<usize>,
        to: Option<usize>,
    ) -> Vec<(usize, crate::engine::pipeline::HandleFrame)> {
        self.frames
            .iter()
            .filter(|(k, _)| from.is_none_or(|f| *k >= f) && to.is_none_or(|t| *k <= t))
            .cloned()
            .collect()
    }

    /// The first and last kept frames' numbers, `None` when none is kept.
    pub fn span(&self) -> Option<(usize, usize)> {
        Some((self.frames.front()?.0, self.frames.back()?.0))
    }

    /// The most frames kept.
    pub fn limit(&self) -> usize {
        self.cap
    }

    /// Frames kept.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether no frame is kept.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.frames.iter().map(|(_, f)| f.bytes() + 8).sum()
    }
}

/// A track's state: the paper's Lucas–Kanade points, or faces found by detection.
#[derive(Debug)]
pub enum TrackState {
    /// `"method": "lk"`: the session's points followed by pyramidal Lucas–Kanade.
    Lk(Box<crate::track::ImageTrack>),
    /// `"method": "landmarks"`: every frame's face detected, its landmarks through the pipeline.
    Landmarks(Box<crate::face::DetectionTrack>),
}

/// A track's small, stored state (either method's).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum Snapshot {
    /// A Lucas–Kanade track's (the format stored before detection tracks existed).
    Lk(crate::track::TrackSnapshot),
    /// A detection track's.
    Landmarks {
        /// The detection state.
        detection: crate::face::DetectionSnapshot,
    },
}

impl Snapshot {
    /// Frames processed.
    pub fn frames(&self) -> usize {
        match self {
            Snapshot::Lk(s) => s.frames,
            Snapshot::Landmarks { detection } => detection.frames,
        }
    }
}

impl TrackState {
    /// The small state to store.
    pub fn snapshot(&self) -> Snapshot {
        match self {
            TrackState::Lk(t) => Snapshot::Lk(t.snapshot()),
            TrackState::Landmarks(t) => Snapshot::Landmarks {
                detection: t.snapshot.clone(),
            },
        }
    }

    /// The pipeline stream.
    pub fn stream(&self) -> &crate::engine::pipeline::Stream {
        match self {
            TrackState::Lk(t) => &t.stream,
            TrackState::Landmarks(t) => &t.stream,
        }
    }

    /// Frames processed.
    pub fn frames(&self) -> usize {
        match self {
            TrackState::Lk(t) => t.frames,
            TrackState::Landmarks(t) => t.snapshot.frames,
        }
    }
}

/// How a track follows the face.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackMethod {
    /// Face detection and 468 landmarks on every frame (video mode).
    Landmarks,
    /// The paper's pyramidal Lucas–Kanade from the reference points.
    Lk,
}

/// Why a lookup failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Missing {
    /// Never existed (or deleted).
    Unknown,
    /// Evicted to stay within the memory budget.
    Evicted,
}

#[derive(Debug, Default)]
struct Inner {
    map: HashMap<String, (Arc<SessionEntry>, u64)>,
    tick: u64,
    bytes: usize,
    evicted: VecDeque<String>,
    evicted_set: HashSet<String>,
}

/// Sessions by [`StoreKey`] (tenant and id). The mutex guards only map
/// operations, never a solve.
#[derive(Debug)]
pub struct SessionStore {
    inner: Mutex<Inner>,
    budget: usize,
}

const EVICTED_MEMORY: usize = 10_000;

impl SessionStore {
    /// A store holding at most `budget` bytes of sessions.
    pub fn new(budget: usize) -> SessionStore {
        SessionStore {
            inner: Mutex::new(Inner::default()),
            budget,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Inserts, evicting least-recently-used sessions to make room.
    /// Returns the ids evicted, or `Err(budget)` when the entry alone is
    /// larger than the whole budget (nothing is evicted then).
    pub fn insert(&self, entry: Arc<SessionEntry>) -> Result<Vec<String>, usize> {
        let need = entry.charged();
        if need > self.budget {
            return Err(self.budget);
        }
        let mut g = self.lock();
        let scoped = entry.key.scoped();
        let out = Self::make_room(&mut g, self.budget, need, &scoped);
        g.tick += 1;
        let t = g.tick;
        g.bytes += need;
        g.map.insert(scoped, (entry, t));
        Ok(out)
    }

    /// Evicts least-recently-used sessions other than `keep` (a scoped key)
    /// until `need` more bytes fit; returns their scoped keys.
    fn make_room(g: &mut Inner, budget: usize, need: usize, keep: &str) -> Vec<String> {
        let mut out = Vec::new();
        while g.bytes + need > budget {
            let Some(victim) = g
                .map
                .iter()
                .filter(|(k, _)| k.as_str() != keep)
                .min_by_key(|(_, v)| v.1)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            if let Some((e, _)) = g.map.remove(&victim) {
                g.bytes -= e.charged().min(g.bytes);
            }
            if g.evicted.len() >= EVICTED_MEMORY
                && let Some(old) = g.evicted.pop_front()
            {
                g.evicted_set.remove(&old);
            }
            g.evicted.push_back(victim.clone());
            g.evicted_set.insert(victim.clone());
            out.push(victim);
        }
        out
    }

    /// Measures what `entry`'s tracks and streams hold now and charges it,
    /// evicting other sessions' factors when the budget is exceeded.
    /// Returns the evicted ids, or `Err(budget)` when this session alone
    /// would exceed the whole budget (nothing is charged then).
    pub fn recharge(&self, entry: &SessionEntry) -> Result<Vec<String>, usize> {
        use std::sync::atomic::Ordering::Relaxed;
        let extra = entry.measure_extra();
        if entry.bytes + extra > self.budget {
            return Err(self.budget);
        }
        let scoped = entry.key.scoped();
        let mut g = self.lock();
        if !g.map.contains_key(&scoped) {
            entry.extra_bytes.store(extra, Relaxed);
            return Ok(Vec::new());
        }
        let old = entry.extra_bytes.swap(extra, Relaxed);
        g.bytes = g.bytes.saturating_sub(old);
        let out = Self::make_room(&mut g, self.budget, extra, &scoped);
        g.bytes += extra;
        Ok(out)
    }

    /// Looks a session up in its tenant's space and marks it recently used.
    ///
    /// # Errors
    /// [`Missing`] saying whether it was evicted.
    pub fn get(&self, key: &StoreKey) -> Result<Arc<SessionEntry>, Missing> {
        let id = key.scoped();
        let mut g = self.lock();
        g.tick += 1;
        let t = g.tick;
        if let Some(v) = g.map.get_mut(&id) {
            v.1 = t;
            return Ok(v.0.clone());
        }
        Err(if g.evicted_set.contains(&id) {
            Missing::Evicted
        } else {
            Missing::Unknown
        })
    }

    /// Removes a session; `false` when absent.
    pub fn remove(&self, key: &StoreKey) -> bool {
        let mut g = self.lock();
        match g.map.remove(&key.scoped()) {
            Some((e, _)) => {
                g.bytes = g.bytes.saturating_sub(e.charged());
                true
            }
            None => false,
        }
    }

    /// All sessions, most recently used first.
    pub fn list(&self) -> Vec<Arc<SessionEntry>> {
        let g = self.lock();
        let mut v: Vec<_> = g.map.values().cloned().collect();
        v.sort_by_key(|e| std::cmp::Reverse(e.1));
        v.into_iter().map(|e| e.0).collect()
    }

    /// (live sessions, bytes held).
    pub fn usage(&self) -> (usize, usize) {
        let g = self.lock();
        (g.map.len(), g.bytes)
    }
}
