//! The head pose fitted jointly with a linear expression model at the
//! points: `points ≈ pose(model + Σⱼ cⱼ·bⱼ) + residual`, so a brow raise is
//! explained by the brow components, not by a pitch.
//!
//! Alternation: with the coefficients `c` fixed, the robust pose fit of the
//! module runs on the expressed model `model + B·c`; with the pose fixed,
//! `c` is the ridge solution `(Σₖ wₖ JₖᵀJₖ + diag(ν²/σⱼ²))·c = Σₖ wₖ Jₖᵀ eₖ`
//! over the points, where `eₖ` is point `k`'s residual from the neutral
//! model, `Jₖ` maps coefficients to that residual (3D: the basis itself in
//! the head frame; 2D: the projection's Jacobian times the basis), `wₖ` a
//! robust weight of what the basis leaves of the point's residual (absent
//! points weigh nothing),
//! `σⱼ` the coefficient's prior scale and `ν` the noise of what the basis
//! does not explain. Starting from `c = 0` the first pass is the plain fit.
//!
//! Two options serve noisy real points ([`ExpressionBasis::noise_from_fit`],
//! [`ExpressionBasis::previous`]): `ν` estimated from the frame's own
//! leftover, so points noisier than the model's are trusted less, and a
//! stream's temporal prior, a ridge toward the previous frame's
//! coefficients as strong as the points are noisy.

use super::{
    FitSettings, PoseError, PoseFit, Projection, camera_frame, fit_2d, fit_3d, jacobian_x, project,
};
use nalgebra::{DMatrix, DVector, Vector3};

/// Alternations between the pose and the coefficients (the default of
/// [`ExpressionBasis::alternations`]).
pub(crate) const ALTERNATIONS: usize = 4;

/// A linear expression model at a fit's points, in the model's frame.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ExpressionBasis<'a> {
    /// Per component, per point: its displacement, mesh units (the model's
    /// axes).
    pub components: &'a [Vec<[f64; 3]>],
    /// Per component: its coefficient's prior standard deviation.
    pub sigma: &'a [f64],
    /// Standard deviation of what the basis does not explain, mesh units
    /// (sets the ridge: a smaller noise trusts the basis more).
    pub noise: f64,
    /// Pose fits at most ([`ALTERNATIONS`] by default); 1 fits the pose
    /// plainly and the coefficients at that pose (for sparse point sets,
    /// where the basis could mimic a head turn).
    pub alternations: usize,
    /// Estimate `noise` from the frame (at least `noise`): 1.4826 × the
    /// median of what the first ridge solution leaves of the points'
    /// residuals, an empirical-Bayes reading of the ridge. Clean points
    /// keep the model's ridge; detector noise strengthens it.
    pub noise_from_fit: bool,
    /// A stream's temporal prior: the previous frame's coefficients and
    /// how far a coefficient may move from them since, as a fraction of its
    /// prior scale (the ridge toward them is `(η/(drift·σⱼ))²`, with `η`
    /// the points' own noise: what the frame's leftover spread has beyond
    /// `noise`, in quadrature, so clean points are not held back). `None`
    /// fits the frame on its own.
    pub previous: Option<(&'a [f64], f64)>,
}

/// A joint fit: the pose, the expression coefficients and each point's
/// expression offset `Σⱼ cⱼ·bⱼ` (mesh units, the model's axes).
#[derive(Debug, Clone)]
pub(crate) struct ExpressionFit {
    /// The pose fit on the expressed model.
    pub fit: PoseFit,
    /// Per component: its coefficient.
    pub coefficients: Vec<f64>,
    /// Per point: the basis's offset, mesh units.
    pub offsets: Vec<[f64; 3]>,
}

impl ExpressionFit {
    /// A plain pose fit as a joint fit with no expression.
    pub(crate) fn plain(fit: PoseFit) -> ExpressionFit {
        let n = fit.robust.len();
        ExpressionFit {
            fit,
            coefficients: Vec::new(),
            offsets: vec![[0.0; 3]; n],
        }
    }
}

/// [`fit_3d`] with an expression model: 3D image points (MediaPipe
/// convention, pixels).
///
/// # Errors
/// As [`fit_3d`].
pub(crate) fn fit_3d_with_expression(
    model: &[[f64; 3]],
    points: &[[f64; 3]],
    prior: &[f64],
    basis: &ExpressionBasis<'_>,
    settings: &FitSettings,
) -> Result<ExpressionFit, PoseError> {
    let ys: Vec<Vector3<f64>> = points.iter().map(|&p| camera_frame(p)).collect();
    let k = basis.components.len();
    let mut rows = Rows::new(3, model.len(), k);
    // the basis itself is the Jacobian (the identity map of offsets), the
    // same at every pose
    for (col, b) in rows.j.iter_mut().zip(basis.components) {
        for (i, v) in b.iter().enumerate().take(model.len()) {
            col[3 * i..3 * i + 3].copy_from_slice(v);
        }
    }
    alternate(model, basis, |expressed| {
        let fit = fit_3d(expressed, points, prior, settings)?;
        let inv = fit.pose.rotation.inverse();
        // per point: the residual from the neutral model in the head frame
        for (i, x) in model.iter().enumerate() {
            let q = inv * (ys[i] - fit.pose.translation) / fit.pose.scale - Vector3::from(*x);
            rows.e[3 * i..3 * i + 3].copy_from_slice(&[q.x, q.y, q.z]);
        }
        let c = coefficients(&mut rows, &fit.robust, basis, 1.0);
        Ok((fit, c))
    })
}

/// [`fit_2d`] with an expression model: 2D image points (pixels, y down).
///
/// # Errors
/// As [`fit_2d`].
pub(crate) fn fit_2d_with_expression(
    model: &[[f64; 3]],
    image: &[[f64; 2]],
    prior: &[f64],
    projection: Projection,
    basis: &ExpressionBasis<'_>,
    settings: &FitSettings,
) -> Result<ExpressionFit, PoseError> {
    let k = basis.components.len();
    let mut rows = Rows::new(2, model.len(), k);
    alternate(model, basis, |expressed| {
        let fit = fit_2d(expressed, image, prior, projection, settings)?;
        let mut gain = 0.0;
        for (i, x) in model.iter().enumerate() {
            let p = project(&fit.pose, projection, *x);
            let jx = jacobian_x(&fit.pose, projection, *x);
            gain += jx.norm_squared() / 2.0;
            rows.e[2 * i] = image[i][0] - p[0];
            rows.e[2 * i + 1] = image[i][1] - p[1];
            for (col, b) in rows.j.iter_mut().zip(basis.components) {
                let v = jx * Vector3::from(b[i]);
                col[2 * i] = v.x;
                col[2 * i + 1] = v.y;
            }
        }
        // pixels per mesh unit, for the noise
        let units = (gain / model.len().max(1) as f64).sqrt();
        let c = coefficients(&mut rows, &fit.robust, basis, units);
        Ok((fit, c))
    })
}

/// The coefficient problem's rows: per point its residual from the neutral
/// model (`dim` rows of `e`) and, per component, the residual a unit
/// coefficient explains (the same rows of `j[component]`; columns are
/// contiguous, so the Gram matrix is dot products of long vectors).
struct Rows {
    dim: usize,
    e: Vec<f64>,
    j: Vec<Vec<f64>>,
    /// Scratch: the per-row weights of [`ridge`].
    row_weight: Vec<f64>,
}

impl Rows {
    fn new(dim: usize, n: usize, k: usize) -> Rows {
        Rows {
            dim,
            e: vec![0.0; n * dim],
            j: vec![vec![0.0; n * dim]; k],
            row_weight: vec![0.0; n * dim],
        }
    }
}

/// Coefficient changes below this (in units of the largest prior scale)
/// end the alternation.
const SETTLED: f64 = 1e-4;

/// The alternation: `step` fits the pose to an expressed model and returns
/// the fit and the coefficients it implies.
fn alternate(
    model: &[[f64; 3]],
    basis: &ExpressionBasis<'_>,
    mut step: impl FnMut(&[[f64; 3]]) -> Result<(PoseFit, Vec<f64>), PoseError>,
) -> Result<ExpressionFit, PoseError> {
    let k = basis.components.len();
    let top = basis.sigma.iter().copied().fold(0.0, f64::max);
    let mut c = vec![0.0; k];
    let mut expressed = model.to_vec();
    let mut fit = None;
    for _ in 0..basis.alternations.max(1) {
        let (f, next) = step(&expressed)?;
        fit = Some(f);
        let change = next
            .iter()
            .zip(&c)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        c = next;
        if k == 0 || change <= SETTLED * top {
            break;
        }
        expressed = express(model, basis, &c);
    }
    let fit = match fit {
        Some(f) => f,
        None => step(&expressed)?.0,
    };
    let offsets = express(&vec![[0.0; 3]; model.len()], basis, &c);
    Ok(ExpressionFit {
        fit,
        coefficients: c,
        offsets,
    })
}

/// Reweighting rounds of the coefficient fit.
const COEFFICIENT_ROUNDS: usize = 2;

/// The robust ridge solution for the coefficients (see the module doc):
/// every present point (`presence > 0`) starts at weight 1 and is
/// reweighted by a Cauchy function of what the basis leaves of its residual
/// (scale: 1.4826 × the median, at least the noise), so an outlier neither
/// drives the coefficients nor, as the pose fit's own robust factors would,
/// hides the very points an expression moves. `units` converts mesh units
/// into the residuals' units.
fn coefficients(
    rows: &mut Rows,
    presence: &[f64],
    basis: &ExpressionBasis<'_>,
    units: f64,
) -> Vec<f64> {
    let noise = basis.noise * units;
    let mut w: Vec<f64> = presence
        .iter()
        .map(|&p| if p > 0.0 { 1.0 } else { 0.0 })
        .collect();
    let mut ridge_noise = noise;
    // the points' own noise, once the first round's leftover shows it
    let mut temporal_noise = 0.0;
    let mut round = 0;
    loop {
        let (a, b) = gram(rows, &w, basis, ridge_noise);
        round += 1;
        if round == COEFFICIENT_ROUNDS {
            return match basis.previous {
                Some((previous, drift)) => {
                    let (a, b) = pull(a, b, basis.sigma, previous, drift, temporal_noise);
                    solve(a, b)
                }
                None => solve(a, b),
            };
        }
        let free = solve(a, b);
        let left = leftover(rows, &free);
        let mut kept: Vec<f64> = left
            .iter()
            .zip(&w)
            .filter(|(_, w)| **w > 0.0)
            .map(|(r, _)| *r)
            .collect();
        let mid = kept.len() / 2;
        let median = if kept.is_empty() {
            0.0
        } else {
            *kept.select_nth_unstable_by(mid, f64::total_cmp).1
        };
        let spread = (1.4826 * median).max(noise);
        if basis.noise_from_fit {
            ridge_noise = spread;
        }
        temporal_noise = detector_noise(1.4826 * median, noise);
        let scale = 2.5 * spread;
        for (wi, r) in w.iter_mut().zip(&left) {
            if *wi > 0.0 {
                *wi = 1.0 / (1.0 + (r / scale).powi(2));
            }
        }
    }
}

/// The part of a frame's leftover `spread` beyond the model's own `noise`
/// (both as standard deviations, so in quadrature): the points' noise,
/// which changes from frame to frame, where the model's misfit does not.
/// Clean points give 0, so a stream's temporal prior does not lag them.
fn detector_noise(spread: f64, noise: f64) -> f64 {
    (spread * spread - noise * noise).max(0.0).sqrt()
}

/// Per point, the length of its residual that `c` leaves.
fn leftover(rows: &Rows, c: &[f64]) -> Vec<f64> {
    let mut r = rows.e.clone();
    for (col, &cj) in rows.j.iter().zip(c) {
        r.iter_mut().zip(col).for_each(|(x, v)| *x -= cj * v);
    }
    r.chunks(rows.dim)
        .map(|v| v.iter().map(|x| x * x).sum::<f64>().sqrt())
        .collect()
}

/// The weighted ridge system for the coefficients: the upper triangle of
/// `JᵀWJ` and `JᵀWe` as dot products of the weighted columns, plus the
/// prior `(noise/σⱼ)²` on the diagonal.
fn gram(
    rows: &mut Rows,
    weights: &[f64],
    basis: &ExpressionBasis<'_>,
    noise: f64,
) -> (DMatrix<f64>, DVector<f64>) {
    let k = rows.j.len();
    let dim = rows.dim;
    for (r, w) in rows.row_weight.iter_mut().enumerate() {
        *w = weights[r / dim].max(0.0);
    }
    let mut a = DMatrix::<f64>::zeros(k, k);
    let mut b = DVector::<f64>::zeros(k);
    let mut wcol = vec![0.0; rows.e.len()];
    for p in 0..k {
        wcol.iter_mut()
            .zip(&rows.j[p])
            .zip(&rows.row_weight)
            .for_each(|((o, v), w)| *o = v * w);
        for q in p..k {
            let v = dot(&wcol, &rows.j[q]);
            a[(p, q)] = v;
            a[(q, p)] = v;
        }
        b[p] = dot(&wcol, &rows.e);
        let sigma = basis.sigma[p].max(f64::MIN_POSITIVE);
        a[(p, p)] += (noise / sigma).powi(2);
    }
    (a, b)
}

/// The ridge system with a pull toward `previous`: `(η/(drift·σⱼ))²` on
/// the diagonal and times `previous` on the right, `η` the points' noise.
fn pull(
    mut a: DMatrix<f64>,
    mut b: DVector<f64>,
    sigma: &[f64],
    previous: &[f64],
    drift: f64,
    noise: f64,
) -> (DMatrix<f64>, DVector<f64>) {
    for p in 0..b.len() {
        let s = sigma.get(p).copied().unwrap_or(0.0) * drift;
        let w = (noise / s.max(f64::MIN_POSITIVE)).powi(2);
        a[(p, p)] += w;
        b[p] += w * previous.get(p).copied().unwrap_or(0.0);
    }
    (a, b)
}

/// The solution of a ridge system (zero if it is singular).
fn solve(a: DMatrix<f64>, b: DVector<f64>) -> Vec<f64> {
    let k = b.len();
    match a.cholesky() {
        Some(ch) => ch.solve(&b).iter().copied().collect(),
        None => vec![0.0; k],
    }
}

/// `x · y`, four partial sums so the loop vectorises.
fn dot(x: &[f64], y: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let (xc, yc) = (x.chunks_exact(4), y.chunks_exact(4));
    let tail: f64 = xc
        .remainder()
        .iter()
        .zip(yc.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in xc.zip(yc) {
        for i in 0..4 {
            acc[i] += a[i] * b[i];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// `model + Σⱼ cⱼ·bⱼ` per point.
fn express(model: &[[f64; 3]], basis: &ExpressionBasis<'_>, c: &[f64]) -> Vec<[f64; 3]> {
    model
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let mut p = x;
            for (b, &cj) in basis.components.iter().zip(c) {
                for d in 0..3 {
                    p[d] += cj * b[i][d];
                }
            }
            p
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::{Pose, rotation_angle};
    use super::*;
    use nalgebra::Rotation3;

    /// A small face-like cloud, a one-component basis that raises its top
    /// points, and a frame that raises them under a turned head.
    /// Model points, basis components, pose.
    type Scene = (Vec<[f64; 3]>, Vec<Vec<[f64; 3]>>, Pose);

    fn scene() -> Scene {
        let mut model = Vec::new();
        for i in 0..8 {
            for j in 0..6 {
                let (x, y) = (f64::from(i) - 3.5, f64::from(j) - 2.5);
                model.push([x, y, 2.0 - 0.1 * (x * x + y * y)]);
            }
        }
        let raise: Vec<[f64; 3]> = model
            .iter()
            .map(|p| {
                if p[1] > 1.0 {
                    [0.0, 0.3, 0.0]
                } else {
                    [0.0; 3]
                }
            })
            .collect();
        let pose = Pose {
            rotation: Rotation3::from_euler_angles(0.1, -0.3, 0.05),
            scale: 20.0,
            translation: Vector3::new(300.0, -200.0, 0.0),
        };
        (model, vec![raise], pose)
    }

    #[test]
    fn a_raise_in_the_basis_is_not_read_as_a_pitch() {
        let (model, basis, pose) = scene();
        let c_true = 1.5;
        let points: Vec<[f64; 3]> = model
            .iter()
            .zip(&basis[0])
            .map(|(x, b)| {
                let p = Vector3::new(x[0] + c_true * b[0], x[1] + c_true * b[1], x[2]);
                let q = pose.scale * (pose.rotation * p) + pose.translation;
                [q.x, -q.y, -q.z]
            })
            .collect();
        let prior = vec![1.0; model.len()];
        let sigma = [1.0];
        let eb = ExpressionBasis {
            components: &basis,
            sigma: &sigma,
            noise: 1e-3,
            alternations: ALTERNATIONS,
            noise_from_fit: false,
            previous: None,
        };
        let settings = FitSettings::default();
        let plain = fit_3d(&model, &points, &prior, &settings).unwrap();
        let joint = fit_3d_with_expression(&model, &points, &prior, &eb, &settings).unwrap();
        let err = |p: &Pose| rotation_angle(&(p.rotation.inverse() * pose.rotation)).to_degrees();
        // four alternations converge linearly on this strongly coupled
        // scene (a quarter of the points raised): most of the way, not all
        let (e_joint, e_plain) = (err(&joint.fit.pose), err(&plain.pose));
        assert!(
            e_joint < 0.2 * e_plain,
            "joint {e_joint}°, plain {e_plain}°"
        );
        assert!((joint.coefficients[0] - c_true).abs() < 0.1 * c_true);
    }

    #[test]
    fn the_2d_fit_recovers_the_raise_and_its_depth() {
        let (model, mut basis, pose) = scene();
        // give the component depth, which 2D points cannot show head-on
        for (b, x) in basis[0].iter_mut().zip(&model) {
            if x[1] > 1.0 {
                b[2] = 0.2;
            }
        }
        let c_true = 1.0;
        let image: Vec<[f64; 2]> = model
            .iter()
            .zip(&basis[0])
            .map(|(x, b)| {
                let p = [
                    x[0] + c_true * b[0],
                    x[1] + c_true * b[1],
                    x[2] + c_true * b[2],
                ];
                project(&pose, Projection::Weak, p)
            })
            .collect();
        let prior = vec![1.0; model.len()];
        let sigma = [1.0];
        let eb = ExpressionBasis {
            components: &basis,
            sigma: &sigma,
            noise: 1e-3,
            alternations: ALTERNATIONS,
            noise_from_fit: false,
            previous: None,
        };
        let fit = fit_2d_with_expression(
            &model,
            &image,
            &prior,
            Projection::Weak,
            &eb,
            &FitSettings::default(),
        )
        .unwrap();
        assert!(
            (fit.coefficients[0] - c_true).abs() < 0.2,
            "{:?}",
            fit.coefficients
        );
        let top = model.iter().position(|p| p[1] > 1.0).unwrap();
        assert!((fit.offsets[top][2] - 0.2).abs() < 0.04);
    }

    /// The raised scene's points seen in 3D, with a deterministic spread of
    /// `noise` (image units) on every coordinate.
    fn raised_points(
        model: &[[f64; 3]],
        basis: &[[f64; 3]],
        pose: &Pose,
        c: f64,
        noise: f64,
    ) -> Vec<[f64; 3]> {
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        model
            .iter()
            .zip(basis)
            .map(|(x, b)| {
                let p = Vector3::new(x[0] + c * b[0], x[1] + c * b[1], x[2]);
                let q = pose.scale * (pose.rotation * p) + pose.translation;
                [
                    q.x + noise * next(),
                    -q.y + noise * next(),
                    -q.z + noise * next(),
                ]
            })
            .collect()
    }

    fn fitted_coefficient(noise: f64, previous: Option<(&[f64], f64)>) -> f64 {
        let (model, basis, pose) = scene();
        let points = raised_points(&model, &basis[0], &pose, 1.5, noise);
        let prior = vec![1.0; model.len()];
        let sigma = [1.0];
        let eb = ExpressionBasis {
            components: &basis,
            sigma: &sigma,
            noise: 0.05,
            alternations: ALTERNATIONS,
            noise_from_fit: true,
            previous,
        };
        fit_3d_with_expression(&model, &points, &prior, &eb, &FitSettings::default())
            .map(|f| f.coefficients[0])
            .unwrap_or(f64::NAN)
    }

    #[test]
    fn clean_points_are_not_held_back_by_the_previous_frame() {
        // a steady stream: the previous frame had nearly this expression
        // (1.5), and a strong prior toward it costs nothing
        let free = fitted_coefficient(0.0, None);
        let held = fitted_coefficient(0.0, Some((&[1.3], 0.01)));
        assert!((held - 1.5).abs() <= (free - 1.5).abs(), "{held} vs {free}");
    }

    #[test]
    fn noisy_points_are_pulled_toward_the_previous_frame() {
        let before = 0.5;
        let free = fitted_coefficient(2.0, None);
        let held = fitted_coefficient(2.0, Some((&[before], 0.01)));
        assert!((free - 1.5).abs() < 0.3, "{free}");
        assert!(
            (held - before).abs() < 0.5 * (free - before).abs(),
            "held {held}, free {free}"
        );
    }

    #[test]
    fn the_detector_noise_is_the_spread_beyond_the_models() {
        assert_eq!(detector_noise(0.5, 1.0), 0.0);
        assert!((detector_noise(5.0, 3.0) - 4.0).abs() < 1e-12);
    }
}
