//! 2D image measurements to 3D handle displacements (paper §3.2 and §5).
//!
//! Image coordinates are pixels with y down; mesh coordinates are mesh
//! units with y up. A displacement `e = (du, dv)` of feature `j` (tracked
//! point minus its neutral reference point) becomes the 3D displacement
//! `r·s·(du·ê_u + dv·ê_v)` where `s = f3/f2` is the ratio of the mouth-corner
//! distances (mesh, measured in the projection plane / reference image),
//! `r` the exaggeration ratio, and `ê_u`, `ê_v` the mesh directions of image
//! +x and +y. By default `ê_u = +X` (right) and `ê_v = −Y` (image y is down,
//! mesh y is up), for a face looking down +Z seen by a camera on +Z.

use crate::geom::{cross, dot, norm, normalize_or, scale, sub};
use serde::{Deserialize, Serialize};

/// The mesh's right and up directions as seen by the camera.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ProjectionFrame {
    /// Mesh direction of image right (default `[1, 0, 0]`).
    pub right: [f64; 3],
    /// Mesh direction of image up (default `[0, 1, 0]`).
    pub up: [f64; 3],
}

impl Default for ProjectionFrame {
    fn default() -> Self {
        Self {
            right: [1.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
        }
    }
}

/// Why a mapping could not be built or applied (all 422 in the service).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransferError {
    /// Wrong number of reference points or measurements.
    #[error("{field} has {got} entries but the session has {expected} features")]
    Count {
        /// field name
        field: &'static str,
        /// features
        expected: usize,
        /// entries given
        got: usize,
    },
    /// A non-finite number.
    #[error("{field}[{index}] is not finite")]
    NonFinite {
        /// field name
        field: &'static str,
        /// entry
        index: usize,
    },
    /// Mouth corners are invalid.
    #[error("mouth_corners: {0}")]
    MouthCorners(String),
    /// The projection frame is degenerate.
    #[error("projection: right and up must be non-zero and not parallel")]
    Frame,
    /// The session lacks what this input needs (reference points or a scale).
    #[error(
        "this session was created without reference_points, so {0} frames are not possible; send displacements_3d, or create the session with reference_points (or options.scale for pixel displacements)"
    )]
    Missing(&'static str),
    /// Exaggeration out of range.
    #[error("exaggeration = {0:.4e} must be finite and in [-10, 10]")]
    Exaggeration(f64),
}

/// The per-session 2D→3D map.
///
/// Without reference points only displacements work: 3D ones always, 2D
/// ones when an explicit scale was given.
#[derive(Debug, Clone)]
pub struct Transfer {
    features: usize,
    reference: Option<Vec<[f64; 2]>>,
    /// Mesh units per pixel (`f3/f2`, or the explicit override).
    scale: Option<f64>,
    e_u: [f64; 3],
    e_v: [f64; 3],
}

/// Checks an input list: its length, finiteness, and the exaggeration.
fn check_input<const K: usize>(
    field: &'static str,
    expected: usize,
    v: &[[f64; K]],
    exaggeration: Option<f64>,
) -> Result<(), TransferError> {
    if v.len() != expected {
        return Err(TransferError::Count {
            field,
            expected,
            got: v.len(),
        });
    }
    if let Some(index) = v.iter().position(|p| p.iter().any(|x| !x.is_finite())) {
        return Err(TransferError::NonFinite { field, index });
    }
    if let Some(r) = exaggeration
        && !(r.is_finite() && (-10.0..=10.0).contains(&r))
    {
        return Err(TransferError::Exaggeration(r));
    }
    Ok(())
}

impl Transfer {
    /// Builds the map from the features' neutral image positions (pixels,
    /// optional), their rest positions on the mesh (mesh units), the two
    /// mouth-corner positions within the feature list, the projection frame
    /// and an optional explicit scale (mesh units per pixel) overriding
    /// `f3/f2`.
    ///
    /// # Errors
    /// [`TransferError`] naming the field.
    pub fn new(
        reference: Option<&[[f64; 2]]>,
        feature_rest: &[[f64; 3]],
        mouth_corners: [usize; 2],
        frame: ProjectionFrame,
        scale_override: Option<f64>,
    ) -> Result<Transfer, TransferError> {
        let n = feature_rest.len();
        if let Some(r) = reference {
            check_input("reference_points", n, r, None)?;
        }
        let [a, b] = mouth_corners;
        if a >= n || b >= n || a == b {
            return Err(TransferError::MouthCorners(format!(
                "[{a}, {b}] must be two different positions in the {n}-entry features list"
            )));
        }
        let right = normalize_or(frame.right, [0.0; 3]);
        let up0 = normalize_or(frame.up, [0.0; 3]);
        if norm(right) == 0.0 || norm(up0) == 0.0 || norm(cross(right, up0)) < 1e-6 {
            return Err(TransferError::Frame);
        }
        // Orthonormalise up against right.
        let up = normalize_or(sub(up0, scale(right, dot(up0, right))), up0);
        let scale_v = match (scale_override, reference) {
            (Some(s), _) if s.is_finite() && s > 0.0 => Some(s),
            (Some(s), _) => {
                return Err(TransferError::MouthCorners(format!(
                    "scale = {s} must be positive"
                )));
            }
            (None, None) => None,
            (None, Some(reference)) => {
                let f2 = ((reference[a][0] - reference[b][0]).powi(2)
                    + (reference[a][1] - reference[b][1]).powi(2))
                .sqrt();
                let d = sub(feature_rest[a], feature_rest[b]);
                let f3 = (dot(d, right).powi(2) + dot(d, up).powi(2)).sqrt();
                if !(f2 > 1e-9) {
                    return Err(TransferError::MouthCorners(format!(
                        "the reference points of features {a} and {b} coincide, so f2 = 0"
                    )));
                }
                if !(f3 > 0.0) {
                    return Err(TransferError::MouthCorners(format!(
                        "features {a} and {b} coincide on the mesh in the projection plane, so f3 = 0"
                    )));
                }
                Some(f3 / f2)
            }
        };
        Ok(Transfer {
            features: n,
            reference: reference.map(<[_]>::to_vec),
            scale: scale_v,
            e_u: right,
            e_v: scale(up, -1.0),
        })
    }

    /// Mesh units per pixel, when known.
    pub fn scale(&self) -> Option<f64> {
        self.scale
    }

    /// The neutral reference points, pixels, when given.
    pub fn reference(&self) -> Option<&[[f64; 2]]> {
        self.reference.as_deref()
    }

    /// Pixel displacements to 3D displacements (mesh units).
    ///
    /// # Errors
    /// [`TransferError`] for a wrong count, non-finite values, an
    /// exaggeration outside `[-10, 10]`, or an unknown scale.
    pub(crate) fn map_displacements(
        &self,
        d: &[[f64; 2]],
        exaggeration: f64,
    ) -> Result<Vec<[f64; 3]>, TransferError> {
        check_input("displacements", self.features, d, Some(exaggeration))?;
        let s = self.scale.ok_or(TransferError::Missing("displacements"))? * exaggeration;
        Ok(d.iter()
            .map(|e| [0, 1, 2].map(|k| s * (e[0] * self.e_u[k] + e[1] * self.e_v[k])))
            .collect())
    }

    /// Tracked points (pixels) to 3D displacements: `points − reference`.
    ///
    /// # Errors
    /// As [`Transfer::map_displacements`], naming `points`.
    pub(crate) fn map_points(
        &self,
        p: &[[f64; 2]],
        exaggeration: f64,
    ) -> Result<Vec<[f64; 3]>, TransferError> {
        check_input("points", self.features, p, Some(exaggeration))?;
        let reference = self
            .reference
            .as_deref()
            .ok_or(TransferError::Missing("points"))?;
        let d: Vec<[f64; 2]> = p
            .iter()
            .zip(reference)
            .map(|(q, r)| [q[0] - r[0], q[1] - r[1]])
            .collect();
        self.map_displacements(&d, exaggeration)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two() -> Transfer {
        let rest = [[-2.5, 0.0, 1.0], [2.5, 0.0, 1.0]];
        let reference = [[100.0, 200.0], [150.0, 200.0]];
        Transfer::new(
            Some(&reference),
            &rest,
            [0, 1],
            ProjectionFrame::default(),
            None,
        )
        .unwrap()
    }

    #[test]
    fn scale_is_mouth_width_ratio_and_v_flips() {
        let t = two();
        assert!((t.scale().unwrap() - 0.1).abs() < 1e-15);
        let d = t
            .map_displacements(&[[10.0, 10.0], [0.0, 0.0]], 2.0)
            .unwrap();
        assert!((d[0][0] - 2.0).abs() < 1e-12 && (d[0][1] + 2.0).abs() < 1e-12 && d[0][2] == 0.0);
    }

    #[test]
    fn points_at_reference_give_zero() {
        let t = two();
        let d = t
            .map_points(&[[100.0, 200.0], [150.0, 200.0]], 1.0)
            .unwrap();
        assert!(d.iter().all(|v| v.iter().all(|&x| x == 0.0)));
    }

    #[test]
    fn errors_name_fields() {
        let t = two();
        assert!(matches!(
            t.map_points(&[[0.0, 0.0]], 1.0),
            Err(TransferError::Count {
                field: "points",
                ..
            })
        ));
        assert!(matches!(
            t.map_displacements(&[[f64::NAN, 0.0], [0.0, 0.0]], 1.0),
            Err(TransferError::NonFinite { index: 0, .. })
        ));
    }

    proptest::proptest! {
        #[test]
        fn map_is_linear(a in -50.0f64..50.0, b in -50.0f64..50.0, c in -50.0f64..50.0, r in 0.1f64..3.0) {
            let t = two();
            let d1 = t.map_displacements(&[[a, b], [c, 0.0]], r).unwrap();
            let d2 = t.map_displacements(&[[2.0 * a, 2.0 * b], [2.0 * c, 0.0]], r).unwrap();
            for k in 0..2 { for m in 0..3 { proptest::prop_assert!((2.0 * d1[k][m] - d2[k][m]).abs() < 1e-9); } }
        }
    }
}
