//! A stream's per-thread scratch for solving frames.

use super::missing::MissingCorrection;
use super::start::Motion;
use crate::deform::anderson::Anderson;
use crate::deform::factor::Solve3Scratch;

/// Per-thread scratch for solving frames; reuse it across frames.
#[derive(Debug, Default)]
pub struct Workspace {
    pub(super) scratch: Solve3Scratch,
    pub(super) frame_rhs: Vec<[f64; 3]>,
    pub(super) b: Vec<[f64; 3]>,
    pub(super) targets: Vec<[f64; 3]>,
    pub(super) centroids: Vec<[f64; 3]>,
    pub(super) full: Vec<[f64; 3]>,
    pub(super) x: Vec<f64>,
    pub(super) g: Vec<f64>,
    pub(super) f: Vec<f64>,
    pub(super) next: Vec<f64>,
    /// The slow region's Newton step of the current iteration.
    pub(super) slow_step: Vec<f64>,
    /// The frame's best sane iterate so far (the guard's; see `Guard`).
    pub(super) best: Vec<f64>,
    /// The current frame iterates the plain map: the slow region's block,
    /// made at rest, was slower than the plain map here.
    pub(super) slow_off: bool,
    pub(super) anderson: Option<Anderson>,
    pub(super) motion: Motion,
    /// The low-rank correction for the current frame's missing handles,
    /// kept while the next frames miss the same ones.
    pub(super) missing: Option<MissingCorrection>,
}

impl Workspace {
    /// Bytes held beyond the per-frame vectors (the missing-point
    /// correction), for memory accounting.
    pub fn extra_bytes(&self) -> usize {
        self.missing.as_ref().map_or(0, MissingCorrection::bytes)
    }

    /// The last step `Φ(x) − x` of the latest frame, flattened free unknowns.
    pub(super) fn take_last_step(&mut self) -> Vec<f64> {
        std::mem::take(&mut self.f)
    }

    /// Forgets what the stream carried into the next frame (Anderson's
    /// secants, the motion model's pairs and last state): after a frame
    /// with no sane answer, the next starts clean.
    pub(super) fn forget_stream(&mut self) {
        self.anderson = None;
        self.motion = Motion::default();
    }

    /// Whether handle `k` is missing in the current frame.
    pub(super) fn is_missing(&self, k: usize) -> bool {
        self.missing.as_ref().is_some_and(|m| m.is_missing(k))
    }
}
