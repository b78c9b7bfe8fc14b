//! The 3D head pose: a robust weighted similarity between the head-frame model and 3D image
//! points (MediaPipe's convention, turned into the right-handed `(x, −y, −z)` frame), started
//! from Umeyama's closed form. Conventions as in the parent module.

use super::{FitSettings, Pose, PoseError, PoseFit, reweight};
use nalgebra::{Matrix3, Rotation3, Vector3};

/// MediaPipe-convention 3D point (pixels, y down, z toward the camera
/// negative) in the right-handed frame `(x, −y, −z)`.
pub(crate) fn camera_frame(p: [f64; 3]) -> Vector3<f64> {
    Vector3::new(p[0], -p[1], -p[2])
}

/// Fits a similarity `Y ≈ s·R·X + c` to 3D image points (MediaPipe
/// convention, pixels), robustly, with prior weights (0 = absent).
///
/// # Errors
/// [`PoseError`] for fewer than 3 weighted points or degenerate input.
pub(crate) fn fit_3d(
    model: &[[f64; 3]],
    points: &[[f64; 3]],
    prior: &[f64],
    settings: &FitSettings,
) -> Result<PoseFit, PoseError> {
    let used = prior.iter().filter(|&&w| w > 0.0).count();
    if used < 3 {
        return Err(PoseError::TooFewPoints(used));
    }
    let ys: Vec<Vector3<f64>> = points.iter().map(|&p| camera_frame(p)).collect();
    let mut weights = prior.to_vec();
    let mut robust = vec![1.0; model.len()];
    for round in 0..=settings.rounds {
        let pose = umeyama(model, &ys, &weights)?;
        let res: Vec<f64> = model
            .iter()
            .zip(&ys)
            .map(|(x, y)| {
                (pose.scale * (pose.rotation * Vector3::from(*x)) + pose.translation - y).norm()
            })
            .collect();
        if round == settings.rounds {
            return Ok(PoseFit::new(pose, &res, &robust, prior));
        }
        robust = reweight(&res, prior, settings, settings.min_sigma);
        weights = robust.iter().zip(prior).map(|(r, p)| r * p).collect();
    }
    Err(PoseError::Degenerate)
}

/// Weighted Umeyama similarity.
fn umeyama(model: &[[f64; 3]], ys: &[Vector3<f64>], w: &[f64]) -> Result<Pose, PoseError> {
    let wsum: f64 = w.iter().sum();
    if !(wsum > 0.0) {
        return Err(PoseError::Degenerate);
    }
    let mut xm = Vector3::zeros();
    let mut ym = Vector3::zeros();
    for i in 0..model.len() {
        xm += w[i] * Vector3::from(model[i]);
        ym += w[i] * ys[i];
    }
    xm /= wsum;
    ym /= wsum;
    let mut cov = Matrix3::zeros();
    let mut var = 0.0;
    for i in 0..model.len() {
        let x = Vector3::from(model[i]) - xm;
        let y = ys[i] - ym;
        cov += w[i] * y * x.transpose();
        var += w[i] * x.norm_squared();
    }
    if !(var > 0.0) {
        return Err(PoseError::Degenerate);
    }
    let svd = cov.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(PoseError::Degenerate);
    };
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * vt;
    let sv = svd.singular_values;
    let s = (sv[0] * d[(0, 0)] + sv[1] * d[(1, 1)] + sv[2] * d[(2, 2)]) / var;
    if !(s > 0.0) || !s.is_finite() {
        return Err(PoseError::Degenerate);
    }
    let rotation = Rotation3::from_matrix_unchecked(r);
    Ok(Pose {
        rotation,
        scale: s,
        translation: ym - s * (rotation * xm),
    })
}

/// Head-frame 3D displacement (mesh units) that moves `x` onto the 3D
/// image point `y` (MediaPipe convention) under a 3D pose.
pub(crate) fn head_displacement_3d(pose: &Pose, x: [f64; 3], y: [f64; 3]) -> [f64; 3] {
    let posed = pose.scale * (pose.rotation * Vector3::from(x)) + pose.translation;
    let d = pose.rotation.inverse() * (camera_frame(y) - posed) / pose.scale;
    [d.x, d.y, d.z]
}
