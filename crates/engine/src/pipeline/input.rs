//! A frame's input: what was measured, and how to treat it; and the same
//! input checked against its rig ([`CheckedInput`]), which is what the
//! pipeline runs, so a frame cannot fail on its input's shape once checked.

use super::{Rig, RigError, input};
use crate::smoothing::OneEuro;
use crate::transfer::TransferError;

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

    /// The field that carries this kind of measurement in a frame request.
    pub fn field(&self) -> &'static str {
        match self {
            Measurement::Points2d(_) => "points",
            Measurement::Points3d(_) => "landmarks",
            Measurement::Displacements2d(_) => "displacements",
            Measurement::Displacements3d(_) => "displacements_3d",
        }
    }

    /// Numbers a point.
    fn dim(&self) -> usize {
        match self {
            Measurement::Points2d(_) | Measurement::Displacements2d(_) => 2,
            _ => 3,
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
    /// The temporal prior on the head pose for this frame: `None` takes
    /// the rig's default ([`crate::pipeline::RigConfig::pose_smoothing`]),
    /// `Some(None)` turns it off.
    pub pose_smoothing: Option<Option<OneEuro>>,
    /// The temporal prior on a dense joint fit's expression for this frame:
    /// `None` takes the rig's default
    /// ([`crate::pipeline::RigConfig::expression_drift`]),
    /// `Some(None)` turns it off.
    pub expression_drift: Option<Option<f64>>,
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
            pose_smoothing: None,
            expression_drift: None,
            time: None,
            warm_start: true,
        }
    }
}

/// How far beyond the frame or the face an input may reach: 100 × the
/// reference image's size (or the reference points' extent) for pixels,
/// 100 × the face's size for mesh units. Without a reference, pixels are
/// held to 10⁶.
pub(crate) const REACH: f64 = 100.0;

/// Pixel values allowed when the rig knows no image size.
const MAX_PIXELS_WITHOUT_REFERENCE: f64 = 1e6;

/// Largest exaggeration ratio, either sign.
pub(crate) const MAX_EXAGGERATION: f64 = 10.0;

/// A [`FrameInput`] checked against one rig: one value per point, every
/// value finite and within [`REACH`], the exaggeration within
/// ±[`MAX_EXAGGERATION`], the smoothing settings valid. Only
/// [`Rig::check`] makes one.
#[derive(Debug, Clone)]
pub struct CheckedInput(FrameInput);

impl CheckedInput {
    /// The input.
    pub fn input(&self) -> &FrameInput {
        &self.0
    }
}

impl Rig {
    /// Checks `frame` against this rig (see [`CheckedInput`]).
    ///
    /// # Errors
    /// [`RigError`] naming the field, and the index at fault.
    pub fn check(&self, frame: FrameInput) -> Result<CheckedInput, RigError> {
        let m = &frame.measurement;
        let field = m.field();
        let n = self.point_count();
        if m.len() != n {
            return Err(TransferError::Count {
                field,
                expected: n,
                got: m.len(),
            }
            .into());
        }
        let r = frame.exaggeration;
        if !(r.is_finite() && (-MAX_EXAGGERATION..=MAX_EXAGGERATION).contains(&r)) {
            return Err(TransferError::Exaggeration(r).into());
        }
        let flat = m.flat();
        if let Some(k) = flat.iter().position(|x| !x.is_finite()) {
            return Err(TransferError::NonFinite {
                field,
                index: k / m.dim(),
            }
            .into());
        }
        let limit = match m {
            Measurement::Displacements3d(_) => Reach::Face(self.face_size()),
            _ => Reach::Image(self.reference.image_extent),
        };
        check_reach(m, &flat, limit)?;
        if let Some(Some(s)) = frame.pose_smoothing {
            s.validate().map_err(|e| input("pose_smoothing", e))?;
        }
        if let Some(Some(d)) = frame.expression_drift {
            check_drift(d).map_err(|e| input("expression_drift", e))?;
        }
        if let Some(Some(s)) = frame.smoothing {
            s.validate().map_err(|e| input("smoothing", e))?;
        }
        Ok(CheckedInput(frame))
    }
}

/// What a frame's values may reach: [`REACH`] times the face's size (mesh units, for 3D
/// displacements), or times the reference image's extent (pixels; `None`: no reference).
#[derive(Debug, Clone, Copy)]
enum Reach {
    Face(f64),
    Image(Option<f64>),
}

/// Refuses values far beyond the image or the face: they can only be a
/// client's mistake, and would solve to meaningless positions.
fn check_reach(m: &Measurement, flat: &[f64], reach: Reach) -> Result<(), RigError> {
    let (limit, unit, what) = match reach {
        Reach::Face(size) => (REACH * size, "mesh units", "the face"),
        Reach::Image(extent) => (
            extent.map_or(MAX_PIXELS_WITHOUT_REFERENCE, |e| REACH * e),
            "pixels",
            "the reference image or points",
        ),
    };
    let dim = m.dim();
    match flat.iter().position(|x| !(x.abs() <= limit)) {
        None => Ok(()),
        Some(k) => Err(input(
            format!("{}[{}]", m.field(), k / dim),
            format!(
                "has {:.4e} {unit}, beyond {limit:.4e} ({REACH} × the size of {what})",
                flat[k]
            ),
        )),
    }
}

/// The largest `expression_drift`: beyond it the prior pulls less than a
/// thousandth of the data, and is as good as off.
pub(crate) const MAX_EXPRESSION_DRIFT: f64 = 100.0;

/// Refuses an `expression_drift` that is not a positive finite fraction up
/// to [`MAX_EXPRESSION_DRIFT`].
///
/// # Errors
/// What is wrong with `d`, for the client.
pub fn check_drift(d: f64) -> Result<(), String> {
    if d.is_finite() && d > 0.0 && d <= MAX_EXPRESSION_DRIFT {
        Ok(())
    } else {
        Err(format!(
            "must be a number in (0, {MAX_EXPRESSION_DRIFT}] (a fraction of a coefficient's prior scale per frame), got {d}"
        ))
    }
}
