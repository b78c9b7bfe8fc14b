//! What a sequence of frames carries, the pool of streams for stateless
//! callers, and clips.

use super::prepared::{HandleFrame, Prepared};
use super::{CheckedInput, Rig, RigError, RigFrame};
use crate::deform::{DeformError, WarmStart, Workspace};
use crate::pose::Pose;
use crate::smoothing::OneEuroState;
use std::sync::Mutex;

/// What a sequence of frames carries.
#[derive(Debug, Default)]
pub struct Stream {
    pub(super) warm: Option<WarmStart>,
    pub(super) ws: Workspace,
    pub(super) filter: OneEuroState,
    /// The head pose's temporal prior (`pose_smoothing`).
    pub(super) pose_filter: OneEuroState,
    /// The last trusted poses of 2D and 3D frames.
    pub(super) last_pose2: Option<Pose>,
    pub(super) last_pose3: Option<Pose>,
    /// The last dense frame's expression coefficients and its capture
    /// time (seconds), the next frame's temporal prior (`expression_drift`).
    pub(super) last_coefficients: Option<(Vec<f64>, Option<f64>)>,
    /// A pooled stream serving unnamed single frames: frames that need not
    /// be one sequence, so no temporal prior carries between them.
    pub(super) independent: bool,
    /// Frames this stream has solved.
    pub frames: u64,
}

impl Stream {
    /// Bytes held beyond the frame vectors (for memory accounting).
    pub fn extra_bytes(&self) -> usize {
        self.ws.extra_bytes()
    }
}

#[derive(Debug, Default)]
pub(super) struct PoolSlot {
    pub(super) key: Option<String>,
    pub(super) last: Vec<f64>,
    pub(super) stream: Option<Stream>,
    pub(super) used: u64,
}

pub(super) const POOL: usize = 8;

/// Streams for unnamed single frames and batches, reused so a frame starts warm: up to
/// [`POOL`] streams, each with the key it last served (a client's `stream`) and its last input.
///
/// Why a `Mutex`: a [`Rig`] is shared (`Arc`) by every request on its session while frames run
/// in parallel on the blocking pool, and each takes a stream out for its solve. The lock is held
/// only to take a slot out and to put it back, never during a solve, so it is never contended for
/// long; a poisoned lock is recovered, because a slot is plain data that a panic cannot leave
/// half-written.
#[derive(Debug, Default)]
pub(super) struct StreamPool {
    slots: Mutex<Vec<PoolSlot>>,
}

impl StreamPool {
    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<PoolSlot>> {
        self.slots.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Takes out the stream with `key`, or else the free unnamed one whose last input is nearest
    /// `flat`, or a new one: with the slot to put it back in (`None`: every slot is busy, the
    /// stream is not kept).
    pub(super) fn take(&self, flat: &[f64], key: Option<&str>) -> (Option<usize>, Stream) {
        let mut g = self.lock();
        let dist = |s: &PoolSlot| -> f64 {
            if s.last.len() != flat.len() {
                return f64::INFINITY;
            }
            s.last.iter().zip(flat).map(|(a, b)| (a - b).abs()).sum()
        };
        let best = match key {
            Some(k) => g
                .iter()
                .position(|s| s.stream.is_some() && s.key.as_deref() == Some(k)),
            None => g
                .iter()
                .enumerate()
                .filter(|(_, s)| s.stream.is_some() && s.key.is_none())
                .min_by(|a, b| dist(a.1).total_cmp(&dist(b.1)))
                .map(|(i, _)| i),
        };
        if let Some(i) = best {
            return (Some(i), g[i].stream.take().unwrap_or_default());
        }
        if g.len() < POOL {
            g.push(PoolSlot::default());
            return (Some(g.len() - 1), Stream::default());
        }
        // replace the least recently used free slot
        match g
            .iter()
            .enumerate()
            .filter(|(_, s)| s.stream.is_some())
            .min_by_key(|(_, s)| s.used)
            .map(|(i, _)| i)
        {
            Some(i) => {
                g[i].stream = None;
                (Some(i), Stream::default())
            }
            // every slot is in use by another request: a stream of its own,
            // not kept
            None => (None, Stream::default()),
        }
    }

    /// Puts `stream` back in `slot`, with the key and last input it served.
    pub(super) fn put(
        &self,
        slot: Option<usize>,
        flat: Vec<f64>,
        key: Option<&str>,
        stream: Stream,
    ) {
        let Some(slot) = slot else { return };
        let mut g = self.lock();
        let tick = g.iter().map(|s| s.used).max().unwrap_or(0) + 1;
        if let Some(s) = g.get_mut(slot) {
            *s = PoolSlot {
                key: key.map(str::to_string),
                last: flat,
                stream: Some(stream),
                used: tick,
            };
        }
    }

    /// Bytes held by the pooled streams beyond their frame vectors.
    pub(super) fn bytes(&self) -> usize {
        self.lock()
            .iter()
            .filter_map(|s| s.stream.as_ref())
            .map(Stream::extra_bytes)
            .sum()
    }
}

/// Runs a batch of frames, in order, on one pooled stream (chosen as [`super::On::pooled`] chooses it
/// for the first frame): each frame warm-starts from the one before, so the answers are those of
/// the same frames sent one at a time with one stream key. The stream goes back to the pool with
/// the last frame's input, also when a frame fails (the frames before it stand).
///
/// # Errors
/// The first failing frame's index and [`RigError`].
pub fn solve_batch(
    rig: &Rig,
    inputs: &[CheckedInput],
    key: Option<&str>,
) -> Result<Vec<RigFrame>, (usize, RigError)> {
    let Some(first) = inputs.first() else {
        return Ok(Vec::new());
    };
    let (slot, mut stream) = rig.pool.take(&first.input().measurement.flat(), key);
    // a batch is one sequence; without a key it starts its own
    stream.independent = false;
    if key.is_none() {
        stream.last_coefficients = None;
    }
    let mut out = Vec::with_capacity(inputs.len());
    let mut last = first;
    let mut failed = None;
    for (k, f) in inputs.iter().enumerate() {
        if let Err(c) = crate::cancel::check() {
            failed = Some((k, RigError::Deform(DeformError::from(c))));
            break;
        }
        match rig.run(f, &mut stream) {
            Ok(r) => {
                out.push(r);
                last = f;
            }
            Err(e) => {
                failed = Some((k, e));
                break;
            }
        }
    }
    rig.pool
        .put(slot, last.input().measurement.flat(), key, stream);
    match failed {
        Some(e) => Err(e),
        None => Ok(out),
    }
}

/// Solves a clip of inputs in order: the displacements on this thread,
/// frame after frame on one stream's input state (smoothing, the pose's
/// and the expression's temporal priors), then the solves warm-chained,
/// cut into one contiguous chunk per thread (the first frame of a chunk
/// starts cold; each frame converges to the same tolerance, so the chunks
/// agree, and the answers do not depend on the threads).
///
/// # Errors
/// The first failing frame's [`RigError`], with its index.
pub fn solve_clip(
    rig: &Rig,
    inputs: &[CheckedInput],
    threads: usize,
) -> Result<Vec<RigFrame>, (usize, RigError)> {
    let mut input_state = Stream::default();
    let mut prepared = Vec::with_capacity(inputs.len());
    for (k, f) in inputs.iter().enumerate() {
        crate::cancel::check().map_err(|c| (k, RigError::Deform(DeformError::from(c))))?;
        prepared.push(
            rig.prepare(&rig.reference, f, &mut input_state)
                .map_err(|e| (k, e))?,
        );
    }
    solve_in_chunks(rig, &prepared, threads, |p| p)
}

/// Solves a track's kept frames again, in order, as [`solve_clip`] solves
/// its prepared frames: warm-chained, one contiguous chunk per thread. The
/// answers agree with the frames' first answers to the solver's tolerance
/// (their warm starts differ).
///
/// # Errors
/// The first failing frame's [`RigError`], with its index.
pub fn solve_handle_frames(
    rig: &Rig,
    frames: &[HandleFrame],
    threads: usize,
) -> Result<Vec<RigFrame>, (usize, RigError)> {
    solve_in_chunks(rig, frames, threads, HandleFrame::prepared)
}

/// The solves of a clip's prepared frames, warm-chained within each
/// thread's contiguous chunk.
fn solve_in_chunks<T: Sync>(
    rig: &Rig,
    items: &[T],
    threads: usize,
    prepared: impl Fn(&T) -> &Prepared + Sync,
) -> Result<Vec<RigFrame>, (usize, RigError)> {
    crate::cancel::in_chunks(
        items,
        threads,
        |first, chunk| {
            let mut stream = Stream::default();
            let mut out = Vec::with_capacity(chunk.len());
            for (k, p) in chunk.iter().enumerate() {
                crate::cancel::check()
                    .map_err(|c| (first + k, RigError::Deform(DeformError::from(c))))?;
                out.push(
                    rig.solve_prepared(prepared(p).clone(), &mut stream)
                        .map_err(|e| (first + k, e))?,
                );
            }
            Ok(out)
        },
        |first| (first, RigError::Deform(DeformError::WorkerFailed)),
    )
}
