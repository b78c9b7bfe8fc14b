//! A frame's input: what was measured, and how to treat it.

use crate::engine::smoothing::OneEuro;

/// What a frame measured, per input point.
#[derive(Debug, Clone, PartialEq)]
pub enum Measurement {
    /// Image points, pixels (y down); `None` = missed.
    Points2d(Vec<Option<[f64; 2]>>),
    /// Image points with depth, MediaPipe's convention; `None` = missed.
    Points3d(Vec<Option<[f64; 3]>>),
    /// Displacements from the reference points, pixels (the paper's path:
    /// no pose, `f3/f2`).
    Displacements2d(Vec<[f64; 2]>),
    /// Displacements in mesh units, head frame.
    Displacements3d(Vec<[f64; 3]>),
}

impl Measurement {
    /// The values flattened, missing as 0 (for matching streams).
    pub(super) fn flat(&self) -> Vec<f64> {
        match self {
            Measurement::Points2d(p) => p.iter().flat_map(|q| q.unwrap_or([0.0; 2])).collect(),
            Measurement::Points3d(p) => p.iter().flat_map(|q| q.unwrap_or([0.0; 3])).collect(),
            Measurement::Displacements2d(p) => p.iter().flatten().copied().collect(),
            Measurement::Displacements3d(p) => p.iter().flatten().copied().collect(),
        }
    }

    pub(super) fn len(&self) -> usize {
        match self {
            Measurement::Points2d(p) => p.len(),
            Measurement::Points3d(p) => p.len(),
            Measurement::Displacements2d(p) => p.len(),
            Measurement::Displacements3d(p) => p.len(),
        }
    }
}

/// One frame's input.
#[derive(Debug, Clone)]
pub struct FrameInput {
    /// What was measured.
    pub measurement: Measurement,
    /// Exaggeration ratio `r` (1: as measured).
    pub exaggeration: f64,
    /// Smoothing for this frame: `None` takes the rig's default,
    /// `Some(None)` turns it off.
    pub smoothing: Option<Option<OneEuro>>,
    /// Capture time, seconds (for smoothing; `None`: one frame period
    /// after the last).
    pub time: Option<f64>,
    /// Start from the stream's previous state (default true).
    pub warm_start: bool,
}

impl FrameInput {
    /// An input with the defaults.
    pub fn new(measurement: Measurement) -> FrameInput {
        FrameInput {
            measurement,
            exaggeration: 1.0,
            smoothing: None,
            time: None,
            warm_start: true,
        }
    }
}
