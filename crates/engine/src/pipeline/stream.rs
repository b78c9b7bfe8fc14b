//! What a sequence of frames carries, the pool of streams for stateless
//! callers, and clips.

use super::{CheckedInput, Rig, RigError, RigFrame};
use crate::deform::{DeformError, WarmStart, Workspace};
use crate::pose::Pose;
use crate::smoothing::OneEuroState;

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

impl Rig {
    /// Runs one frame on a pooled stream: the one with `key`, or else the
    /// free one whose last input is nearest (a new one while fewer than 8
    /// exist).
    ///
    /// # Errors
    /// As [`Rig::frame_checked`].
    pub fn frame_pooled(
        &self,
        input_frame: &CheckedInput,
        key: Option<&str>,
    ) -> Result<RigFrame, RigError> {
        let flat = input_frame.input().measurement.flat();
        let (slot, mut stream) = self.take(&flat, key);
        // unnamed frames need not be one sequence: no prior between them
        stream.independent = key.is_none();
        let out = self.frame_checked(input_frame, &mut stream);
        self.put(slot, flat, key, stream);
        out
    }

    /// Runs a batch of frames, in order, on one pooled stream (chosen as
    /// [`Rig::frame_pooled`] chooses it for the first frame): each frame
    /// warm-starts from the one before, so the answers are those of the
    /// same frames sent one at a time with one stream key. The stream goes
    /// back to the pool with the last frame's input, also when a frame
    /// fails (the frames before it stand).
    ///
    /// # Errors
    /// The first failing frame's index and [`RigError`].
    pub fn frames_pooled(
        &self,
        inputs: &[CheckedInput],
        key: Option<&str>,
    ) -> Result<Vec<RigFrame>, (usize, RigError)> {
        let Some(first) = inputs.first() else {
            return Ok(Vec::new());
        };
        let (slot, mut stream) = self.take(&first.input().measurement.flat(), key);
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
            match self.frame_checked(f, &mut stream) {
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
        self.put(slot, last.input().measurement.flat(), key, stream);
        match failed {
            Some(e) => Err(e),
            None => Ok(out),
        }
    }

    fn lock_pool(&self) -> std::sync::MutexGuard<'_, Vec<PoolSlot>> {
        self.pool.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn take(&self, flat: &[f64], key: Option<&str>) -> (Option<usize>, Stream) {
        let mut g = self.lock_pool();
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

    fn put(&self, slot: Option<usize>, flat: Vec<f64>, key: Option<&str>, stream: Stream) {
        let Some(slot) = slot else { return };
        let mut g = self.lock_pool();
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
    pub fn pool_bytes(&self) -> usize {
        self.lock_pool()
            .iter()
            .filter_map(|s| s.stream.as_ref())
            .map(Stream::extra_bytes)
            .sum()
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
        prepared.push(rig.prepare(f, &mut input_state).map_err(|e| (k, e))?);
    }
    crate::cancel::in_chunks(
        &prepared,
        threads,
        |first, chunk| {
            let mut stream = Stream::default();
            let mut out = Vec::with_capacity(chunk.len());
            for (k, p) in chunk.iter().enumerate() {
                crate::cancel::check()
                    .map_err(|c| (first + k, RigError::Deform(DeformError::from(c))))?;
                out.push(
                    rig.solve_prepared(p.clone(), &mut stream)
                        .map_err(|e| (first + k, e))?,
                );
            }
            Ok(out)
        },
        |first| (first, RigError::Deform(DeformError::WorkerFailed)),
    )
}
