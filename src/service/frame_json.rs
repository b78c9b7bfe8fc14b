//! A frame request's JSON, its conversion into a pipeline input, and the
//! frame's stats in JSON and headers.

use super::error::ApiError;
use crate::engine::pipeline::{CheckedInput, FrameInput, Measurement, Rig, RigFrame};
use crate::engine::smoothing::OneEuro;
use axum::http::{HeaderMap, HeaderValue};
use serde::Deserialize;
use serde_json::{Value, json};

/// One frame's input (exactly one of `points`, `displacements`,
/// `displacements_3d`, `landmarks`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct FrameRequest {
    /// Tracked points, pixels (y down), one per session point.
    #[serde(default)]
    pub points: Option<Vec<[f64; 2]>>,
    /// Displacements from the reference points, pixels (y down).
    #[serde(default)]
    pub displacements: Option<Vec<[f64; 2]>>,
    /// Displacements in mesh units (x, y, z), head frame.
    #[serde(default)]
    pub displacements_3d: Option<Vec<[f64; 3]>>,
    /// Detector points: `[x, y]` or `[x, y, z]` pixels (MediaPipe's
    /// convention for z), `null` for a point the detector missed.
    #[serde(default)]
    pub landmarks: Option<Vec<Option<Vec<f64>>>>,
    /// Per point, whether it was detected (`false` = missing), for
    /// `points` or `landmarks`.
    #[serde(default)]
    pub presence: Option<Vec<bool>>,
    /// Exaggeration ratio r (default 1).
    #[serde(default)]
    pub exaggeration: Option<f64>,
    /// Warm-start from the stream's last frame (default true).
    #[serde(default)]
    pub warm_start: Option<bool>,
    /// One-Euro smoothing for this frame: settings, or `false` to turn the
    /// session's default off.
    #[serde(default)]
    pub smoothing: Option<Value>,
    /// The head pose's temporal prior for this frame: One-Euro settings,
    /// or `false` to turn the session's default off.
    #[serde(default)]
    pub pose_smoothing: Option<Value>,
    /// The temporal prior on a stream's dense joint expression fit for this
    /// frame: a number, or `false` to turn the session's default off.
    #[serde(default)]
    pub expression_drift: Option<Value>,
    /// Capture time, seconds (smoothing).
    #[serde(default)]
    pub time: Option<f64>,
    /// A client's stream key: frames with the same key share warm starts
    /// and smoothing state.
    #[serde(default)]
    pub stream: Option<String>,
    /// What the answer holds: `positions` (default) or `weights` (the
    /// avatar's own morph-target weights only). `/frames` only.
    #[serde(default)]
    pub output: Option<FrameOutput>,
}

/// What a frame's answer holds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(super) enum FrameOutput {
    /// The solved vertex positions (and the weights, when the session's
    /// mesh has morph targets).
    #[default]
    Positions,
    /// Only the weights of the mesh's own morph targets.
    Weights,
}

/// How many decimal places JSON positions keep (`?precision=N`, 0 to 9,
/// mesh units): each coordinate is rounded to a multiple of 10^-N, so the
/// sample face's 11,248 vertices take about 8 bytes a number at N = 4
/// instead of about 19 with every digit (the default, f64 round trip).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) struct Precision(Option<u8>);

impl Precision {
    /// The most decimal places asked for.
    pub(super) const MAX: u8 = 9;

    /// `?precision=` checked: `None` keeps every digit.
    ///
    /// # Errors
    /// 422 at `precision` over [`Precision::MAX`].
    pub(super) fn parse(places: Option<u8>) -> Result<Precision, ApiError> {
        match places {
            Some(n) if n > Self::MAX => Err(ApiError::invalid(format!(
                "precision = {n} decimal places; at most {} are kept (f32 binary answers are smaller still)",
                Self::MAX
            ))
            .at("precision")),
            n => Ok(Precision(n)),
        }
    }

    /// `x` to this precision.
    pub(super) fn round(self, x: f64) -> f64 {
        match self.0 {
            Some(n) => {
                let scale = 10f64.powi(i32::from(n));
                let r = (x * scale).round() / scale;
                // a sign on zero carries nothing
                if r == 0.0 { 0.0 } else { r }
            }
            None => x,
        }
    }
}

/// A solved frame's weight fit: the weights and the milliseconds it took.
pub(super) type FittedWeights = (crate::output::blendshapes::Weights, f64);

/// A solved frame's JSON fields: `positions` (not for
/// [`FrameOutput::Weights`]), `weights` when the session has morph targets,
/// and `stats` (with the fit's `weights_residual_rms`, mesh units, and
/// `weights_ms`).
pub(super) fn frame_fields(
    f: &RigFrame,
    w: Option<&FittedWeights>,
    mode: FrameOutput,
    precision: Precision,
) -> serde_json::Map<String, Value> {
    let mut out = serde_json::Map::new();
    if mode == FrameOutput::Positions {
        let flat: Vec<f64> = f
            .frame
            .positions
            .iter()
            .flatten()
            .map(|&x| precision.round(x))
            .collect();
        out.insert("positions".into(), json!(flat));
    }
    let mut stats = stats_json(f);
    if let Some((w, ms)) = w {
        out.insert("weights".into(), json!(w.weights));
        stats["weights_residual_rms"] = json!(w.residual_rms);
        stats["weights_ms"] = json!(ms);
    }
    out.insert("stats".into(), stats);
    out
}

/// Little-endian f32 weights, one a target.
pub(super) fn weights_f32_le(w: &[f32]) -> Vec<u8> {
    w.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Parses a `smoothing` value: an object of One-Euro settings, or `false`
/// / `null` for off.
///
/// # Errors
/// 422 naming `field`.
pub(super) fn parse_smoothing(v: &Value, field: &str) -> Result<Option<OneEuro>, ApiError> {
    crate::service::spec::smoothing_from(v, field)
        .map_err(|e| ApiError::invalid(e).at(field.to_string()))
}

/// The pipeline input of a frame request, checked against `rig` (counts,
/// finite values within reach, exaggeration, smoothing): parsed once, here.
/// `exaggeration` is the default when the frame gives none.
///
/// # Errors
/// 422 naming the field and index at fault.
pub(super) fn to_input(
    rig: &Rig,
    f: &FrameRequest,
    exaggeration: Option<f64>,
) -> Result<CheckedInput, ApiError> {
    let given = usize::from(f.points.is_some())
        + usize::from(f.displacements.is_some())
        + usize::from(f.displacements_3d.is_some())
        + usize::from(f.landmarks.is_some());
    if given != 1 {
        return Err(ApiError::invalid(format!(
            "give exactly one of points, displacements, displacements_3d, landmarks ({given} given)"
        )));
    }
    let n = rig.point_count();
    check_presence(f, n)?;
    let here = |i: usize| f.presence.as_ref().is_none_or(|p| p[i]);
    let measurement = if let Some(p) = &f.points {
        Measurement::Points2d(
            p.iter()
                .enumerate()
                .map(|(i, q)| here(i).then_some(*q))
                .collect(),
        )
    } else if let Some(d) = &f.displacements {
        Measurement::Displacements2d(d.clone())
    } else if let Some(d) = &f.displacements_3d {
        Measurement::Displacements3d(d.clone())
    } else {
        landmarks(f.landmarks.as_deref().unwrap_or_default(), n, &here)?
    };
    let smoothing = f
        .smoothing
        .as_ref()
        .map(|v| parse_smoothing(v, "smoothing"))
        .transpose()?;
    let pose_smoothing = f
        .pose_smoothing
        .as_ref()
        .map(|v| parse_smoothing(v, "pose_smoothing"))
        .transpose()?;
    let expression_drift = f
        .expression_drift
        .as_ref()
        .map(|v| {
            crate::service::spec::drift_from(v, "expression_drift")
                .map_err(|e| ApiError::invalid(e).at("expression_drift"))
        })
        .transpose()?;
    if let Some(t) = f.time
        && !t.is_finite()
    {
        return Err(ApiError::invalid("time must be finite (seconds)").at("time"));
    }
    if let Some(s) = &f.stream
        && s.len() > 128
    {
        return Err(ApiError::invalid("stream must be at most 128 characters").at("stream"));
    }
    let input = FrameInput {
        measurement,
        exaggeration: f.exaggeration.or(exaggeration).unwrap_or(1.0),
        smoothing,
        pose_smoothing,
        expression_drift,
        time: f.time,
        warm_start: f.warm_start.unwrap_or(true),
    };
    Ok(rig.check(input)?)
}

/// `presence` has one entry a point and goes with points or landmarks.
fn check_presence(f: &FrameRequest, n: usize) -> Result<(), ApiError> {
    let Some(p) = &f.presence else {
        return Ok(());
    };
    if p.len() != n {
        return Err(ApiError::invalid(format!(
            "presence has {} entries but the session takes {n} points",
            p.len()
        ))
        .at("presence"));
    }
    if f.points.is_none() && f.landmarks.is_none() {
        return Err(ApiError::invalid("presence goes with points or landmarks").at("presence"));
    }
    Ok(())
}

/// Detector points: `n` entries of `[x, y]` or `[x, y, z]` (all with depth
/// or none) or `null`, finite; 3D when they have depth. `here(i)`: point
/// `i` is present.
fn landmarks(
    lm: &[Option<Vec<f64>>],
    n: usize,
    here: &dyn Fn(usize) -> bool,
) -> Result<Measurement, ApiError> {
    if lm.len() != n {
        return Err(ApiError::invalid(format!(
            "landmarks has {} entries but the session takes {n} points",
            lm.len()
        ))
        .at("landmarks"));
    }
    let mut dim = None;
    for (i, p) in lm.iter().enumerate() {
        let Some(p) = p else { continue };
        if !(p.len() == 2 || p.len() == 3) {
            return Err(ApiError::invalid(format!(
                "landmarks[{i}] has {} numbers; give [x, y] or [x, y, z] (pixels), or null",
                p.len()
            ))
            .at(format!("landmarks[{i}]")));
        }
        if let Some(k) = p.iter().position(|x| !x.is_finite()) {
            return Err(
                ApiError::invalid(format!("landmarks[{i}][{k}] is not finite"))
                    .at(format!("landmarks[{i}]")),
            );
        }
        match dim {
            None => dim = Some(p.len()),
            Some(d) if d != p.len() => {
                return Err(ApiError::invalid(format!(
                    "landmarks[{i}] has {} numbers but earlier points have {d}; give all points with depth or none",
                    p.len()
                ))
                .at(format!("landmarks[{i}]")));
            }
            _ => {}
        }
    }
    Ok(if dim == Some(3) {
        Measurement::Points3d(
            lm.iter()
                .enumerate()
                .map(|(i, p)| p.as_ref().filter(|_| here(i)).map(|p| [p[0], p[1], p[2]]))
                .collect(),
        )
    } else {
        Measurement::Points2d(
            lm.iter()
                .enumerate()
                .map(|(i, p)| p.as_ref().filter(|_| here(i)).map(|p| [p[0], p[1]]))
                .collect(),
        )
    })
}

/// A frame's stats as JSON: the solver's, the head pose and the quality.
pub(super) fn stats_json(f: &RigFrame) -> Value {
    let s = &f.frame.stats;
    json!({
        "iterations": s.iterations,
        "max_move": s.max_move,
        "fixed_point_distance": s.fixed_point_distance.is_finite().then_some(s.fixed_point_distance),
        "max_feature_error": s.max_feature_error,
        "converged": s.converged,
        "settled": s.settled.as_str(),
        "solve_ms": s.solve_ms,
        "head_pose": f.head_pose,
        "pose_rms_px": f.quality.pose_rms_px,
        "outliers": f.quality.outliers,
        "missing": f.quality.missing,
        "expression_share": f.quality.expression_share,
        "expression_residual": f.quality.expression_residual,
        "max_displacement": f.quality.max_displacement,
        "implausible": f.quality.implausible,
        "implausible_reason": f.quality.implausible_reason.map(|r| r.as_str()),
        "pose_held": f.quality.pose_held,
    })
}

/// The same stats as `x-*` headers of a binary answer.
pub(super) fn stats_headers(h: &mut HeaderMap, f: &RigFrame) {
    let s = &f.frame.stats;
    h.insert("x-iterations", HeaderValue::from(s.iterations));
    for (name, v) in [
        ("x-max-move", s.max_move),
        ("x-max-feature-error", s.max_feature_error),
        ("x-solve-ms", s.solve_ms),
        ("x-max-displacement", f.quality.max_displacement),
    ] {
        if let Ok(v) = HeaderValue::from_str(&format!("{v:e}")) {
            h.insert(name, v);
        }
    }
    let flag = |b: bool| HeaderValue::from_static(if b { "true" } else { "false" });
    h.insert("x-converged", flag(s.converged));
    h.insert("x-implausible", flag(f.quality.implausible));
    h.insert("x-settled", HeaderValue::from_static(s.settled.as_str()));
    if let Some(r) = f.quality.implausible_reason {
        h.insert("x-implausible-reason", HeaderValue::from_static(r.as_str()));
    }
    if let Some(rms) = f.quality.pose_rms_px
        && let Ok(v) = HeaderValue::from_str(&format!("{rms:e}"))
    {
        h.insert("x-pose-rms-px", v);
    }
    if let Some(p) = &f.head_pose
        && let Ok(v) = HeaderValue::from_str(&json!(p).to_string())
    {
        h.insert("x-head-pose", v);
    }
    if !f.quality.missing.is_empty() {
        h.insert(
            "x-missing-points",
            HeaderValue::from(f.quality.missing.len()),
        );
    }
}
