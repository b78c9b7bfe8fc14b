//! Head pose: the rigid motion of the head in a frame, fitted robustly to
//! the handles' image points, so that the mesh receives expression only.
//!
//! # Conventions
//! * Model points `X` are mesh units in the head frame (mesh axes: y up, the
//!   face looking down +Z, the camera on +Z).
//! * Image points are pixels, origin top-left, y down.
//! * 3D image points (MediaPipe's convention, used by every landmark
//!   scheme) are `(x, y, z)` pixels with y down and z negative toward the
//!   camera; internally they are turned into the right-handed frame
//!   `(x, −y, −z)`, whose axes are parallel to the mesh's.
//! * A [`Pose`] maps head-frame points into that camera frame:
//!   weak perspective `u = s·(RX)ₓ + cᵤ`, `v = −s·(RX)ᵧ + c_v`; full
//!   perspective, with the posed point `q = RX + T` (mesh units, camera at
//!   the origin looking down −Z): `u = c_x + f·qₓ/(−q_z)`,
//!   `v = c_y − f·qᵧ/(−q_z)`.
//!
//! # Fitting
//! Weighted Gauss–Newton on the rotation (a left-multiplied axis-angle
//! increment), scale and translation, started from the nearest
//! scaled-orthographic camera of the weighted affine fit (2D) or from the
//! weighted Umeyama similarity (3D). Points carry prior weights (points
//! that move with expression, the mouth, jaw and brows, weigh little) and
//! are reweighted each round by a Cauchy function of their residual over a
//! robust scale (1.4826 × the weighted median absolute residual, at least
//! `min_sigma` pixels), the iteratively reweighted least squares that
//! MediaPipe's face-geometry module performs with fixed weights in its
//! weighted Procrustes.

mod joint;
mod rigid3d;

pub(crate) use rigid3d::{camera_frame, fit_3d, head_displacement_3d};

pub(crate) use joint::{
    ALTERNATIONS, ExpressionBasis, ExpressionFit, fit_2d_with_expression, fit_3d_with_expression,
};

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// A pinhole camera for full-perspective fits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Focal length, pixels.
    pub focal_px: f64,
    /// Principal point, pixels (y down); `None` takes the reference image's
    /// centre.
    #[serde(default)]
    pub center: Option<[f64; 2]>,
}

/// How 2D points are projected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Projection {
    /// Scaled orthographic (default): no camera needed.
    Weak,
    /// Pinhole with known focal length and principal point (pixels).
    Perspective {
        /// focal length, pixels
        focal_px: f64,
        /// principal point, pixels
        center: [f64; 2],
    },
}

/// A head pose: head frame to camera frame (see the module conventions).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation of the head frame.
    pub rotation: Rotation3<f64>,
    /// Pixels per mesh unit (weak perspective and 3D), or `f / depth` for
    /// a perspective fit.
    pub scale: f64,
    /// Weak perspective and 3D: the image position `(cᵤ, c_v)` (and depth
    /// offset, 3D) of the head-frame origin, pixels, in the `(x, −y, −z)`
    /// frame for 3D. Perspective: `T`, mesh units.
    pub translation: Vector3<f64>,
}

impl Pose {
    /// The rotation as a unit quaternion `[x, y, z, w]`.
    pub fn quaternion(&self) -> [f64; 4] {
        let q = UnitQuaternion::from_rotation_matrix(&self.rotation);
        [q.i, q.j, q.k, q.w]
    }
}

/// The angle of a rotation, radians, robust near 0 (through the
/// quaternion: `2·atan2(|v|, |w|)`; the matrix trace formula loses half the
/// digits there and can give NaN).
pub fn rotation_angle(r: &Rotation3<f64>) -> f64 {
    let q = UnitQuaternion::from_rotation_matrix(r);
    2.0 * q.imag().norm().atan2(q.w.abs())
}

/// Why a pose could not be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseError {
    /// Fewer than four usable points (three for 3D input).
    #[error("only {0} points are present; a head pose needs at least 4 (3 with depth)")]
    TooFewPoints(usize),
    /// Too few of the points that do not move with expression (eye
    /// corners, nose) are present to trust a fit.
    #[error(
        "only {0} of the rigid points (those that move little with expression: eye corners, nose, temples) are present; a trusted head pose needs at least {1}"
    )]
    TooFewRigid(usize, usize),
    /// The points are degenerate (collinear, or all weights zero).
    #[error("the points are degenerate (collinear or coincident), so no head pose fits them")]
    Degenerate,
}

/// Settings of the robust fit.
#[derive(Debug, Clone, Copy)]
pub(crate) struct FitSettings {
    /// Reweighting rounds (0: plain weighted least squares).
    pub rounds: usize,
    /// Gauss–Newton steps per round.
    pub steps: usize,
    /// Cauchy constant, in robust-scale units.
    pub cauchy: f64,
    /// Smallest robust scale, pixels (detector noise).
    pub min_sigma: f64,
}

impl Default for FitSettings {
    fn default() -> Self {
        Self {
            rounds: 10,
            steps: 6,
            cauchy: 2.5,
            min_sigma: 0.75,
        }
    }
}

impl FitSettings {
    /// The settings for 3D landmarks fitted with an expression model: the
    /// fit has hundreds of points in three coordinates, so it affords a
    /// harder Cauchy constant (1.5) and a smaller noise floor (0.25 px),
    /// which reject an expression the basis does not span instead of
    /// reading it as head motion (measured in `visage-bench`, "Pose apart
    /// from expression").
    pub(crate) fn landmarks_3d() -> FitSettings {
        FitSettings {
            cauchy: 1.5,
            min_sigma: 0.25,
            ..FitSettings::default()
        }
    }
}

/// A fitted pose with its per-point robust weights.
#[derive(Debug, Clone)]
pub(crate) struct PoseFit {
    /// The pose.
    pub pose: Pose,
    /// The final robust factor per point, in `[0, 1]` (0 for absent points).
    pub robust: Vec<f64>,
    /// RMS image residual of the points with full prior weight, pixels.
    pub rms_px: f64,
}

/// Image point of model point `x` under `pose` and `projection` (pixels, y
/// down).
pub fn project(pose: &Pose, projection: Projection, x: [f64; 3]) -> [f64; 2] {
    let p = pose.rotation * Vector3::from(x);
    match projection {
        Projection::Weak => [
            pose.scale * p.x + pose.translation.x,
            -pose.scale * p.y + pose.translation.y,
        ],
        Projection::Perspective { focal_px, center } => {
            let q = p + pose.translation;
            let d = (-q.z).max(1e-9);
            [
                center[0] + focal_px * q.x / d,
                center[1] - focal_px * q.y / d,
            ]
        }
    }
}

/// The head-frame displacement `d` (mesh units, `d_z = 0`) that moves the
/// model point `x` onto the image point `u` under `pose`: Newton steps on
/// the 2×2 system `J_xy(x + d)·δ = u − project(x + d)` (one step is exact
/// under weak perspective; three under perspective). Falls back to the
/// least-norm 3D step when the face is seen edge-on.
pub(crate) fn head_displacement(
    pose: &Pose,
    projection: Projection,
    x: [f64; 3],
    u: [f64; 2],
) -> [f64; 3] {
    let steps = match projection {
        Projection::Weak => 1,
        Projection::Perspective { .. } => 3,
    };
    let mut d = [0.0f64; 3];
    for _ in 0..steps {
        let at = [x[0] + d[0], x[1] + d[1], x[2] + d[2]];
        let j = jacobian_x(pose, projection, at);
        let p = project(pose, projection, at);
        let e = Vector2::new(u[0] - p[0], u[1] - p[1]);
        let b = j.fixed_columns::<2>(0).into_owned();
        let step = if b.determinant().abs() > 0.05 * j.norm_squared()
            && let Some(inv) = b.try_inverse()
        {
            let s = inv * e;
            [s.x, s.y, 0.0]
        } else {
            let jt = j.transpose();
            match (j * jt).try_inverse() {
                Some(inv) => {
                    let s = jt * inv * e;
                    [s.x, s.y, s.z]
                }
                None => [0.0; 3],
            }
        };
        for k in 0..3 {
            d[k] += step[k];
        }
    }
    d
}

/// `∂ project / ∂ x` (2×3) at the model point `x`.
pub(crate) fn jacobian_x(pose: &Pose, projection: Projection, x: [f64; 3]) -> SMatrix<f64, 2, 3> {
    let r = pose.rotation.matrix();
    match projection {
        Projection::Weak => {
            let mut j = SMatrix::<f64, 2, 3>::zeros();
            for c in 0..3 {
                j[(0, c)] = pose.scale * r[(0, c)];
                j[(1, c)] = -pose.scale * r[(1, c)];
            }
            j
        }
        Projection::Perspective { focal_px, .. } => {
            pinhole_jacobian(
                focal_px,
                pose.rotation * Vector3::from(x) + pose.translation,
            ) * r
        }
    }
}

/// `∂(u, v)/∂q` of the pinhole projection at the posed point `q` (camera
/// at the origin looking down −Z; `v` points down).
fn pinhole_jacobian(focal_px: f64, q: Vector3<f64>) -> SMatrix<f64, 2, 3> {
    let d = (-q.z).max(1e-9);
    SMatrix::<f64, 2, 3>::new(
        focal_px / d,
        0.0,
        focal_px * q.x / (d * d),
        0.0,
        -focal_px / d,
        -focal_px * q.y / (d * d),
    )
}

fn skew(v: Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Weighted median of `v` (weights `w`; entries of weight ≤ 0 are left
/// out): the smallest value at which the cumulative weight in ascending
/// order reaches half the total; 0 when no weight is positive.
///
/// A weighted quickselect, O(n) expected: the partition around the middle
/// element keeps the half that holds the median, carrying the weight left
/// behind it.
fn weighted_median(v: &[f64], w: &[f64]) -> f64 {
    let mut items: Vec<(f64, f64)> = v
        .iter()
        .zip(w)
        .filter(|(_, w)| **w > 0.0)
        .map(|(&v, &w)| (v, w))
        .collect();
    let total: f64 = items.iter().map(|p| p.1).sum();
    let target = 0.5 * total;
    let (mut lo, mut hi, mut below) = (0, items.len(), 0.0);
    while lo < hi {
        let part = &mut items[lo..hi];
        let mid = part.len() / 2;
        part.select_nth_unstable_by(mid, |a, b| a.0.total_cmp(&b.0));
        let left: f64 = part[..mid].iter().map(|p| p.1).sum();
        if below + left >= target {
            hi = lo + mid;
        } else if below + left + part[mid].1 >= target {
            return part[mid].0;
        } else {
            below += left + part[mid].1;
            lo += mid + 1;
        }
    }
    // only when rounding kept the running sum under half the total: the
    // largest value
    items.iter().map(|p| p.0).reduce(f64::max).unwrap_or(0.0)
}

/// Cauchy reweighting from residual norms: `1 / (1 + (r/(cσ))²)`.
fn reweight(res: &[f64], prior: &[f64], settings: &FitSettings, min_sigma: f64) -> Vec<f64> {
    let sigma = (1.4826 * weighted_median(res, prior)).max(min_sigma);
    let c = settings.cauchy * sigma;
    res.iter()
        .zip(prior)
        .map(|(&r, &p)| {
            if p > 0.0 {
                1.0 / (1.0 + (r / c).powi(2))
            } else {
                0.0
            }
        })
        .collect()
}

/// Fits a pose to 2D image points `image` (pixels, y down) of the model
/// points `model` (mesh units), with prior weights `prior` (0 = absent).
///
/// # Errors
/// [`PoseError`] for fewer than 4 weighted points or degenerate input.
pub(crate) fn fit_2d(
    model: &[[f64; 3]],
    image: &[[f64; 2]],
    prior: &[f64],
    projection: Projection,
    settings: &FitSettings,
) -> Result<PoseFit, PoseError> {
    let n = model.len();
    let used = prior.iter().filter(|&&w| w > 0.0).count();
    if used < 4 {
        return Err(PoseError::TooFewPoints(used));
    }
    let mut pose = init_weak(model, image, prior)?;
    if let Projection::Perspective { focal_px, center } = projection {
        // weak-perspective scale s ≈ f / depth, image offset ≈ f·T_xy/depth
        let depth = focal_px / pose.scale;
        pose.translation = Vector3::new(
            (pose.translation.x - center[0]) * depth / focal_px,
            -(pose.translation.y - center[1]) * depth / focal_px,
            -depth,
        );
    }
    let mut weights = prior.to_vec();
    let mut robust = vec![1.0; n];
    let mut settled = false;
    for round in 0..=settings.rounds {
        for _ in 0..settings.steps {
            let Some(delta) = gauss_newton_2d(&pose, projection, model, image, &weights) else {
                break;
            };
            pose = apply_step(pose, projection, &delta);
            if delta.norm() < 1e-10 {
                break;
            }
        }
        let res: Vec<f64> = (0..n)
            .map(|i| {
                let p = project(&pose, projection, model[i]);
                ((p[0] - image[i][0]).powi(2) + (p[1] - image[i][1]).powi(2)).sqrt()
            })
            .collect();
        // stop at the last round, or one round after the weights settled
        if round == settings.rounds || settled {
            return Ok(PoseFit::new(pose, &res, &robust, prior));
        }
        let next = reweight(&res, prior, settings, settings.min_sigma);
        settled = round > 0 && next.iter().zip(&robust).all(|(a, b)| (a - b).abs() < 1e-3);
        robust = next;
        weights = robust.iter().zip(prior).map(|(r, p)| r * p).collect();
    }
    Err(PoseError::Degenerate)
}

impl PoseFit {
    /// The fit's record from the final residuals and robust factors (0 for
    /// absent points).
    fn new(pose: Pose, res: &[f64], robust: &[f64], prior: &[f64]) -> PoseFit {
        PoseFit {
            rms_px: rms_of_rigid(res, prior),
            robust: robust
                .iter()
                .zip(prior)
                .map(|(&r, &p)| if p > 0.0 { r } else { 0.0 })
                .collect(),
            pose,
        }
    }
}

/// A point counts as rigid (for the fit's RMS and the trust check) when its
/// prior weight is at least this fraction of the largest.
pub(crate) const RIGID_FRACTION: f64 = 0.5;

/// RMS of `res` over the rigid points ([`RIGID_FRACTION`]).
fn rms_of_rigid(res: &[f64], prior: &[f64]) -> f64 {
    let top = prior.iter().copied().fold(0.0, f64::max);
    let (mut s, mut k) = (0.0, 0usize);
    for (&r, &p) in res.iter().zip(prior) {
        if p > 0.0 && p >= RIGID_FRACTION * top {
            s += r * r;
            k += 1;
        }
    }
    (s / k.max(1) as f64).sqrt()
}

/// Nearest scaled-orthographic camera of the weighted affine fit.
fn init_weak(model: &[[f64; 3]], image: &[[f64; 2]], w: &[f64]) -> Result<Pose, PoseError> {
    let wsum: f64 = w.iter().sum();
    if !(wsum > 0.0) {
        return Err(PoseError::Degenerate);
    }
    let mut xm = Vector3::zeros();
    let mut um = Vector2::zeros();
    for i in 0..model.len() {
        xm += w[i] * Vector3::from(model[i]);
        um += w[i] * Vector2::new(image[i][0], -image[i][1]);
    }
    xm /= wsum;
    um /= wsum;
    let mut sxx = Matrix3::zeros();
    let mut sux = SMatrix::<f64, 2, 3>::zeros();
    for i in 0..model.len() {
        let x = Vector3::from(model[i]) - xm;
        let u = Vector2::new(image[i][0], -image[i][1]) - um;
        sxx += w[i] * x * x.transpose();
        sux += w[i] * u * x.transpose();
    }
    // regularise the (often nearly planar) model covariance
    let tr = sxx.trace();
    if !(tr > 0.0) {
        return Err(PoseError::Degenerate);
    }
    let sxx = sxx + Matrix3::identity() * (1e-3 * tr);
    let a = sux * sxx.try_inverse().ok_or(PoseError::Degenerate)?;
    let svd = a.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(PoseError::Degenerate);
    };
    let s = 0.5 * (svd.singular_values[0] + svd.singular_values[1]);
    if !(s > 0.0) || !s.is_finite() {
        return Err(PoseError::Degenerate);
    }
    let m = u * vt; // 2×3, orthonormal rows
    let r0 = Vector3::new(m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let r1 = Vector3::new(m[(1, 0)], m[(1, 1)], m[(1, 2)]);
    let r2 = r0.cross(&r1);
    let rot = Matrix3::from_rows(&[r0.transpose(), r1.transpose(), r2.transpose()]);
    let rotation = Rotation3::from_matrix(&rot);
    let c = um - s * Vector2::new((rotation * xm).x, (rotation * xm).y);
    Ok(Pose {
        rotation,
        scale: s,
        translation: Vector3::new(c.x, -c.y, 0.0),
    })
}

/// One weighted Gauss–Newton step: `[ω (3), then scale + c (weak) or T
/// (perspective)]`.
fn gauss_newton_2d(
    pose: &Pose,
    projection: Projection,
    model: &[[f64; 3]],
    image: &[[f64; 2]],
    w: &[f64],
) -> Option<SVector<f64, 6>> {
    let mut h = SMatrix::<f64, 6, 6>::zeros();
    let mut g = SVector::<f64, 6>::zeros();
    for i in 0..model.len() {
        if !(w[i] > 0.0) {
            continue;
        }
        let x = Vector3::from(model[i]);
        let rx = pose.rotation * x;
        let p = project(pose, projection, model[i]);
        let e = Vector2::new(image[i][0] - p[0], image[i][1] - p[1]);
        // d(rx)/dω for R ← exp(ω)R is −[Rx]×
        let drx = -skew(rx);
        let mut j = SMatrix::<f64, 2, 6>::zeros();
        match projection {
            Projection::Weak => {
                let pr = SMatrix::<f64, 2, 3>::new(pose.scale, 0.0, 0.0, 0.0, -pose.scale, 0.0);
                j.fixed_view_mut::<2, 3>(0, 0).copy_from(&(pr * drx));
                j[(0, 3)] = rx.x;
                j[(1, 3)] = -rx.y;
                j[(0, 4)] = 1.0;
                j[(1, 5)] = 1.0;
            }
            Projection::Perspective { focal_px, .. } => {
                let dq = pinhole_jacobian(focal_px, rx + pose.translation);
                j.fixed_view_mut::<2, 3>(0, 0).copy_from(&(dq * drx));
                j.fixed_view_mut::<2, 3>(0, 3).copy_from(&dq);
            }
        }
        h += w[i] * j.transpose() * j;
        g += w[i] * j.transpose() * e;
    }
    let damp = 1e-9 * h.trace().max(1e-300);
    let h = h + SMatrix::<f64, 6, 6>::identity() * damp;
    let delta = h.cholesky()?.solve(&g);
    delta.iter().all(|x| x.is_finite()).then_some(delta)
}

fn apply_step(pose: Pose, projection: Projection, delta: &SVector<f64, 6>) -> Pose {
    let omega = Vector3::new(delta[0], delta[1], delta[2]);
    let rotation = Rotation3::new(omega) * pose.rotation;
    match projection {
        Projection::Weak => Pose {
            rotation,
            scale: (pose.scale + delta[3]).max(1e-12),
            translation: pose.translation + Vector3::new(delta[4], delta[5], 0.0),
        },
        Projection::Perspective { focal_px, .. } => {
            let translation = pose.translation + Vector3::new(delta[3], delta[4], delta[5]);
            Pose {
                rotation,
                scale: focal_px / (-translation.z).max(1e-9),
                translation,
            }
        }
    }
}

/// Which fit a pose came from (their translations differ in meaning).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseKind {
    /// [`fit_2d`] with [`Projection::Weak`]: translation = image offset, pixels.
    Weak,
    /// [`fit_2d`] with [`Projection::Perspective`]: translation = `T`, mesh units.
    Perspective,
    /// [`fit_3d`]: translation in the `(x, −y, −z)` pixel frame.
    Similarity3d,
}

/// The pose of a frame relative to the reference frame's: the rotation
/// `R_rel = R_ref⁻¹·R` (head frame, mesh axes), the translation `t` in mesh
/// units such that the head posed by `R_rel·p + t` and seen through the
/// reference frame's camera lands where the frame shows it (weak
/// perspective: no depth component), and the image scale relative to the
/// reference (1 at the reference; larger when the head comes closer).
pub fn relative(reference: &Pose, frame: &Pose, kind: PoseKind) -> (Rotation3<f64>, [f64; 3], f64) {
    let inv = reference.rotation.inverse();
    let r_rel = inv * frame.rotation;
    let t = match kind {
        PoseKind::Perspective => inv * (frame.translation - reference.translation),
        PoseKind::Weak => {
            let mut dc = frame.translation - reference.translation;
            dc.y = -dc.y;
            dc.z = 0.0;
            inv * dc / reference.scale
        }
        PoseKind::Similarity3d => {
            inv * (frame.translation - reference.translation) / reference.scale
        }
    };
    (r_rel, [t.x, t.y, t.z], frame.scale / reference.scale)
}

#[cfg(test)]
mod tests;
