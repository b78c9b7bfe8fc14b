//! How faces move with expression, at any set of handles: a prior on how
//! much each point of a face moves, and a low-dimensional linear basis of
//! how it moves, for the head-pose fit to tell expression from head motion.
//!
//! The model is data (`assets/ict-facekit/expression_model.json`, MIT, made
//! by `visage expression-model` from ICT-FaceKit's development expressions
//! and their mirror images, through the automatic MediaPipe correspondence
//! on the ICT face). It lives in *face coordinates*: a point's offset from
//! the mouth-corner midpoint in mouth widths, along the face's right, up and
//! toward-camera directions. A rig carries it to its own handles by their
//! rest positions in the same coordinates ([`FaceFrame`]), interpolating
//! the model's nearest points, so every landmark scheme (MediaPipe, iBUG 68,
//! 16 features, a custom list) gets the same model.

use crate::geom::{add, cross, dot, norm, normalize_or, scale, sub};
use serde::{Deserialize, Serialize};
use std::sync::OnceLock;

/// The shipped model (JSON, see the module doc).
pub(crate) const MODEL_JSON: &str =
    include_str!("../../../assets/ict-facekit/expression_model.json");

/// How many of the model's nearest points a handle interpolates.
const NEIGHBOURS: usize = 4;

/// The expression model as stored: every array is per model point.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpressionModel {
    /// Where the data came from (free text).
    pub source: String,
    /// The expressions fitted on (their mirror images were added).
    pub expressions: Vec<String>,
    /// Per point: face coordinates `[right, up, toward]`, mouth widths.
    pub points: Vec<[f64; 3]>,
    /// Per point: RMS length of its displacement over the fitted
    /// expressions and mirrors, mouth widths.
    pub motion: Vec<f64>,
    /// Per component: its standard deviation over the fitted expressions
    /// (the coefficient's prior scale, for unit-norm components).
    pub sigma: Vec<f64>,
    /// Per component, per point: the displacement `[right, up, toward]`
    /// (the component has unit norm over all points).
    pub basis: Vec<Vec<[f64; 3]>>,
}

/// Why the shipped model could not be had.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExpressionError {
    /// The shipped JSON does not parse or its arrays disagree in length.
    #[error("the shipped expression model is invalid: {0}")]
    Invalid(String),
}

/// The shipped model (parsed once).
///
/// # Errors
/// [`ExpressionError::Invalid`] if the shipped JSON is broken.
pub fn model() -> Result<&'static ExpressionModel, ExpressionError> {
    static MODEL: OnceLock<Result<ExpressionModel, String>> = OnceLock::new();
    MODEL
        .get_or_init(|| {
            let m: ExpressionModel = serde_json::from_str(MODEL_JSON).map_err(|e| e.to_string())?;
            m.check()?;
            Ok(m)
        })
        .as_ref()
        .map_err(|e| ExpressionError::Invalid(e.clone()))
}

impl ExpressionModel {
    fn check(&self) -> Result<(), String> {
        let n = self.points.len();
        if n == 0 || self.motion.len() != n || self.sigma.len() != self.basis.len() {
            return Err("points, motion and sigma disagree".into());
        }
        if self.basis.iter().any(|b| b.len() != n) {
            return Err("a component's length is not the points'".into());
        }
        Ok(())
    }

    /// The model at handles whose rest positions are `rest` (mesh units),
    /// seen in `frame`: each handle takes the inverse-distance blend of the
    /// model's [`NEIGHBOURS`] nearest points in face coordinates.
    pub fn at_handles(&self, rest: &[[f64; 3]], frame: &FaceFrame) -> HandleModel {
        let k = self.basis.len();
        let mut motion = Vec::with_capacity(rest.len());
        let mut basis = vec![Vec::with_capacity(rest.len()); k];
        for &p in rest {
            let q = frame.to_face(p);
            let blend = self.nearest(q);
            motion.push(blend.iter().map(|&(i, w)| w * self.motion[i]).sum::<f64>() * frame.width);
            for (c, b) in basis.iter_mut().enumerate() {
                let mut d = [0.0; 3];
                for &(i, w) in &blend {
                    d = add(d, scale(self.basis[c][i], w));
                }
                b.push(frame.in_mesh_axes(d));
            }
        }
        HandleModel {
            motion,
            basis,
            sigma: self.sigma.clone(),
        }
    }

    /// The nearest model points to `q` (face coordinates) with their
    /// inverse-distance weights (summing to 1; one point at weight 1 when
    /// `q` sits on it).
    fn nearest(&self, q: [f64; 3]) -> Vec<(usize, f64)> {
        let mut best: Vec<(f64, usize)> = Vec::with_capacity(NEIGHBOURS + 1);
        for (i, &p) in self.points.iter().enumerate() {
            let d = norm(sub(p, q));
            if best.len() < NEIGHBOURS || d < best[best.len() - 1].0 {
                let at = best.partition_point(|&(e, _)| e <= d);
                best.insert(at, (d, i));
                best.truncate(NEIGHBOURS);
            }
        }
        if best.first().is_some_and(|&(d, _)| d < 1e-9) {
            return vec![(best[0].1, 1.0)];
        }
        let total: f64 = best.iter().map(|&(d, _)| 1.0 / d).sum();
        best.iter().map(|&(d, i)| (i, (1.0 / d) / total)).collect()
    }
}

/// A face's coordinate frame in mesh units: the mouth-corner midpoint, the
/// mouth width and the face's right, up and toward-camera directions (an
/// orthonormal right-handed frame; toward = right × up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaceFrame {
    /// Mouth-corner midpoint, mesh units.
    pub mouth: [f64; 3],
    /// Mouth width, mesh units.
    pub width: f64,
    /// Unit right, up and toward-camera directions (mesh axes).
    pub axes: [[f64; 3]; 3],
}

impl FaceFrame {
    /// The frame of a face with mouth corners `a`, `b` (mesh units) seen
    /// with `right` and `up` (mesh directions; `up` is made orthogonal to
    /// `right`).
    pub fn new(a: [f64; 3], b: [f64; 3], right: [f64; 3], up: [f64; 3]) -> FaceFrame {
        let right = normalize_or(right, [1.0, 0.0, 0.0]);
        let up0 = normalize_or(up, [0.0, 1.0, 0.0]);
        let up = normalize_or(sub(up0, scale(right, dot(up0, right))), [0.0, 1.0, 0.0]);
        FaceFrame {
            mouth: scale(add(a, b), 0.5),
            width: norm(sub(a, b)).max(f64::MIN_POSITIVE),
            axes: [right, up, cross(right, up)],
        }
    }

    /// A mesh point in face coordinates (mouth widths).
    pub fn to_face(&self, p: [f64; 3]) -> [f64; 3] {
        let d = sub(p, self.mouth);
        self.axes.map(|a| dot(d, a) / self.width)
    }

    /// A displacement in face coordinates (mouth widths) as a mesh vector
    /// (mesh units).
    pub(crate) fn in_mesh_axes(&self, d: [f64; 3]) -> [f64; 3] {
        let mut v = [0.0; 3];
        for (c, a) in self.axes.iter().enumerate() {
            v = add(v, scale(*a, d[c] * self.width));
        }
        v
    }
}

/// The expression model at a rig's handles, mesh units and mesh axes.
#[derive(Debug, Clone, PartialEq)]
pub struct HandleModel {
    /// Per handle: its RMS motion with expression, mesh units.
    pub motion: Vec<f64>,
    /// Per component, per handle: the component's displacement, mesh units.
    pub basis: Vec<Vec<[f64; 3]>>,
    /// Per component: the coefficient's prior standard deviation.
    pub sigma: Vec<f64>,
}

impl HandleModel {
    /// The rigidity prior of each handle for the pose fit: `1 / (1 +
    /// (motion / m₀)²)` with `m₀ = MOTION_SCALE` mouth widths, so a point
    /// that does not move with expression weighs 1 and one that moves a
    /// tenth of a mouth width weighs about 0.08.
    pub fn rigidity(&self, width: f64) -> Vec<f64> {
        let m0 = MOTION_SCALE * width;
        self.motion
            .iter()
            .map(|m| 1.0 / (1.0 + (m / m0).powi(2)))
            .collect()
    }
}

/// The motion, mouth widths, at which a handle's rigidity prior halves
/// (0.01 / 0.03 / 0.1 measured in `visage-bench`, "Pose apart from
/// expression"; 0.03 was best on the development expressions).
pub(crate) const MOTION_SCALE: f64 = 0.03;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_model_parses_and_is_orthonormal() {
        let m = model().unwrap();
        assert!(m.points.len() > 300);
        assert!(!m.basis.is_empty());
        for (a, ba) in m.basis.iter().enumerate() {
            for (b, bb) in m.basis.iter().enumerate() {
                let d: f64 = ba.iter().zip(bb).map(|(x, y)| dot(*x, *y)).sum();
                let want = if a == b { 1.0 } else { 0.0 };
                assert!((d - want).abs() < 1e-3, "components {a}, {b}: {d}");
            }
        }
    }

    #[test]
    fn face_frame_round_trips() {
        let f = FaceFrame::new(
            [-2.0, 0.0, 1.0],
            [2.0, 0.0, 1.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
        );
        assert_eq!(f.width, 4.0);
        assert_eq!(f.to_face([0.0, 4.0, 1.0]), [0.0, 1.0, 0.0]);
        assert_eq!(f.in_mesh_axes([0.0, 0.0, 1.0]), [0.0, 0.0, 4.0]);
    }

    #[test]
    fn a_handle_on_a_model_point_takes_that_point() {
        let m = model().unwrap();
        let f = FaceFrame::new(
            [-0.5, 0.0, 0.0],
            [0.5, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
        );
        let i = m.points.len() / 2;
        let h = m.at_handles(&[m.points[i]], &f);
        assert!((h.motion[0] - m.motion[i]).abs() < 1e-12);
        assert_eq!(h.basis[0][0], m.basis[0][i]);
    }
}
