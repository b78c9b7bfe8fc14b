//! Drift correction against the reference image: each point's reference
//! patch, warped by the frame's affine motion of the face, is registered
//! onto the current frame by inverse-compositional Lucas–Kanade (Baker &
//! Matthews), the template-update-with-correction strategy of Matthews,
//! Ishikawa & Baker (2004): frame-to-frame tracking gives the start, the
//! reference template gives the answer, so the error stays bounded instead
//! of adding up.
//!
//! Conventions: image pixels, y down. The affine maps reference-image
//! coordinates to current-frame coordinates, `c = M·r + t`.
//!
//! * The template is the reference patch around the point's reference
//!   position, resampled through `M⁻¹` so it looks as the face does now
//!   (turned, scaled, shifted). Only the translation is solved for; the
//!   template's shape comes from the affine.
//! * Both patches are normalised to zero mean and unit variance, so the
//!   shading changes of a turning head do not pull the point.
//! * Each point's warp is the affine fitted to the tracked points near it
//!   (Gaussian weights of reach 0.8 × the points' RMS spread), not the
//!   whole face's: under a turning head the near and far sides of the face
//!   foreshorten differently. With too few points found, the face's affine.
//! * Two levels (half resolution, then full), window 15 by default. On the
//!   sample clips with head motion (exact ground truth) 15 beat 21 and 31
//!   (the larger windows straddle depth edges: the nose, the brow ridge),
//!   and the local warps beat one affine: last-20-frame error 0.55 → 0.40 px
//!   on the procedural face, 0.90 → 0.79 px on the ICT face.
//! * Texture: a point whose reference window is nearly flat (the smaller
//!   eigenvalue of its structure tensor, Shi & Tomasi's trackability,
//!   under `min_texture` × the median over the track's points, default
//!   0.12; [`texture`]) cannot be followed by its appearance: neither
//!   frame-to-frame Lucas–Kanade nor the template can tell where it went
//!   along the flat directions, so what it would report is drift, which
//!   the mesh would show as fake expression. Such a point is not tracked:
//!   every frame it is predicted from the head's pose and its textured
//!   neighbours' motion ([`crate::track::ImageTrack::advance`]), and is
//!   missing for the mesh. The case is real: on the Megamind clip
//!   MediaPipe puts three brow points on the bare skin under the painted
//!   brows (relative texture 0.055, 0.081, 0.099; no point of the rendered
//!   sample clips is under 0.19, the next on Megamind is 0.22), and
//!   tracked there they drifted 12–14 px over the shot. The threshold sits
//!   in that gap; it changes nothing on the sample clips.
//! * Acceptance: the corrected point lies within `max_shift` pixels of the
//!   start (default 8), and the zero-mean normalised cross-correlation of
//!   the patches there is at least `min_score` (default 0.75). A point
//!   whose appearance changed too much (a mouth opening) keeps its
//!   frame-to-frame position for that frame.

use super::image::GrayImage;
use super::pyramid::Pyramid;
use serde::{Deserialize, Serialize};

/// Settings of the drift correction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CorrectionParams {
    /// Window side, pixels (odd; default 21).
    pub window: usize,
    /// Pyramid levels used, from the top (default 2: half and full
    /// resolution).
    pub levels: usize,
    /// Gauss–Newton iterations per level at most (default 20).
    pub max_iterations: usize,
    /// Largest accepted correction, pixels (default 8).
    pub max_shift: f64,
    /// Smallest accepted normalised cross-correlation (default 0.75).
    pub min_score: f64,
    /// Reach σ of each template's local warp, as a multiple of the RMS
    /// distance of the reference points from their centroid (default 0.8;
    /// 0: one affine for the whole face). See [`Affine::fit_local`].
    pub local_sigma: f64,
    /// Smallest relative trackability ([`texture`]) of a point that is
    /// tracked (default 0.12; 0 tracks every point). A point under it is
    /// predicted every frame and missing for the mesh.
    pub min_texture: f64,
}

impl CorrectionParams {
    /// The defaults, as a constant (other settings are written as changes
    /// of it).
    pub const DEFAULT: CorrectionParams = CorrectionParams {
        window: 15,
        levels: 2,
        max_iterations: 20,
        max_shift: 8.0,
        min_score: 0.75,
        local_sigma: 0.8,
        min_texture: 0.12,
    };
}

impl Default for CorrectionParams {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// A 2D affine map `c = m·r + t`, pixels.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Affine {
    /// Linear part, row-major.
    pub m: [[f64; 2]; 2],
    /// Translation, pixels.
    pub t: [f64; 2],
}

impl Affine {
    /// Applies the map.
    pub fn apply(&self, r: [f64; 2]) -> [f64; 2] {
        [
            self.m[0][0] * r[0] + self.m[0][1] * r[1] + self.t[0],
            self.m[1][0] * r[0] + self.m[1][1] * r[1] + self.t[1],
        ]
    }

    /// Inverse of the linear part (`None` when singular).
    pub(crate) fn inverse_linear(&self) -> Option<[[f64; 2]; 2]> {
        let [[a, b], [c, d]] = self.m;
        let det = a * d - b * c;
        (det.abs() > 1e-9).then(|| [[d / det, -b / det], [-c / det, a / det]])
    }

    /// Weighted least-squares affine from `src` to `dst` (at least three
    /// points not on a line), then two Huber reweightings (threshold
    /// `huber` pixels) so points that moved with expression count less.
    pub fn fit(src: &[[f64; 2]], dst: &[[f64; 2]], huber: f64) -> Option<Affine> {
        if src.len() < 3 || src.len() != dst.len() {
            return None;
        }
        huber_fit(src, dst, &vec![1.0; src.len()], huber)
    }

    /// The affine that fits best near `centre`: as [`Affine::fit`], each
    /// correspondence also weighted by `exp(−|src − centre|² / 2σ²)`, so
    /// that a point's template follows the face's local foreshortening (a
    /// turning head shrinks the near cheek less than the far one) rather
    /// than the whole face's average.
    pub(crate) fn fit_local(
        src: &[[f64; 2]],
        dst: &[[f64; 2]],
        centre: [f64; 2],
        sigma: f64,
        huber: f64,
    ) -> Option<Affine> {
        if src.len() < 4 || src.len() != dst.len() || !(sigma > 0.0) {
            return None;
        }
        let near: Vec<f64> = src
            .iter()
            .map(|s| {
                let d2 = (s[0] - centre[0]).powi(2) + (s[1] - centre[1]).powi(2);
                (-d2 / (2.0 * sigma * sigma)).exp()
            })
            .collect();
        huber_fit(src, dst, &near, huber)
    }
}

/// Three rounds of iteratively reweighted least squares: each
/// correspondence weighs `base` times its Huber weight (1 within `huber`
/// pixels of the fit, `huber / residual` beyond).
fn huber_fit(src: &[[f64; 2]], dst: &[[f64; 2]], base: &[f64], huber: f64) -> Option<Affine> {
    let mut w = base.to_vec();
    let mut a = None;
    for _ in 0..3 {
        let fit = weighted_affine(src, dst, &w)?;
        for (k, wk) in w.iter_mut().enumerate() {
            let p = fit.apply(src[k]);
            let r = ((p[0] - dst[k][0]).powi(2) + (p[1] - dst[k][1]).powi(2)).sqrt();
            *wk = base[k] * if r <= huber { 1.0 } else { huber / r };
        }
        a = Some(fit);
    }
    a
}

fn weighted_affine(src: &[[f64; 2]], dst: &[[f64; 2]], w: &[f64]) -> Option<Affine> {
    // normal equations of [x y 1]·[a b t] per output coordinate
    let mut n = [[0.0f64; 3]; 3];
    let mut bx = [0.0f64; 3];
    let mut by = [0.0f64; 3];
    for ((s, d), &wk) in src.iter().zip(dst).zip(w) {
        let v = [s[0], s[1], 1.0];
        for i in 0..3 {
            for j in 0..3 {
                n[i][j] += wk * v[i] * v[j];
            }
            bx[i] += wk * v[i] * d[0];
            by[i] += wk * v[i] * d[1];
        }
    }
    let m = nalgebra::Matrix3::from_fn(|i, j| n[i][j]);
    let lu = m.lu();
    let sx = lu.solve(&nalgebra::Vector3::from(bx))?;
    let sy = lu.solve(&nalgebra::Vector3::from(by))?;
    let out = Affine {
        m: [[sx[0], sx[1]], [sy[0], sy[1]]],
        t: [sx[2], sy[2]],
    };
    let finite = out.m.iter().flatten().chain(&out.t).all(|x| x.is_finite());
    (finite && out.inverse_linear().is_some()).then_some(out)
}

/// Side of the window [`texture`] measures, pixels (the correction's
/// default window).
pub(super) const TEXTURE_WINDOW: usize = CorrectionParams::DEFAULT.window;

/// Structure tensor `[gxx, gxy, gyy]` of `image` in the `window`-sided
/// square around `point` (pixels, y down): sums of products of
/// central-difference gradients, grey levels² per pixel².
pub(super) fn structure_at(image: &GrayImage, point: [f64; 2], window: usize) -> [f64; 3] {
    let hw = (window.max(3) / 2) as isize;
    let mut h = [0.0f64; 3];
    for i in -hw..=hw {
        for j in -hw..=hw {
            let (x, y) = (point[0] + j as f64, point[1] + i as f64);
            let gx = 0.5 * f64::from(image.bilinear(x + 1.0, y) - image.bilinear(x - 1.0, y));
            let gy = 0.5 * f64::from(image.bilinear(x, y + 1.0) - image.bilinear(x, y - 1.0));
            h[0] += gx * gx;
            h[1] += gx * gy;
            h[2] += gy * gy;
        }
    }
    h
}

/// The smaller eigenvalue of the symmetric `[a, b, d]`.
fn smaller_eigenvalue(h: [f64; 3]) -> f64 {
    let tr = h[0] + h[2];
    let dd = ((h[0] - h[2]).powi(2) + 4.0 * h[1] * h[1]).sqrt();
    0.5 * (tr - dd)
}

/// Relative trackability of each point of `image` (pixels, y down;
/// `None`: no point): the smaller eigenvalue of the structure tensor of
/// its [`TEXTURE_WINDOW`] window (Shi & Tomasi, *Good features to track*,
/// 1994), divided by the median of those over the points given. Relative,
/// so it does not depend on the video's contrast; 1 is a typical point of
/// this face, 0 a flat window. `None` where no point is given, and
/// everywhere when the median is 0.
pub(super) fn texture(image: &GrayImage, points: &[Option<[f64; 2]>]) -> Vec<Option<f64>> {
    let l: Vec<Option<f64>> = points
        .iter()
        .map(|p| p.map(|p| smaller_eigenvalue(structure_at(image, p, TEXTURE_WINDOW)).max(0.0)))
        .collect();
    let mut sorted: Vec<f64> = l.iter().flatten().copied().collect();
    sorted.sort_by(f64::total_cmp);
    let median = match sorted.len() {
        0 => 0.0,
        n if n % 2 == 1 => sorted[n / 2],
        n => 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]),
    };
    if !(median > 0.0) {
        return vec![None; points.len()];
    }
    l.into_iter().map(|v| v.map(|v| v / median)).collect()
}

/// What a registration found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Registration {
    /// The registered position in the current frame, pixels.
    pub position: [f64; 2],
    /// Normalised cross-correlation of template and frame there, in [−1, 1].
    pub score: f64,
    /// Whether it passed the acceptance test.
    pub accepted: bool,
}

/// The mean of `v` and the inverse of its standard deviation (`None` when
/// flat).
fn moments(v: &[f32]) -> Option<(f32, f32)> {
    let n = v.len() as f32;
    let mean = v.iter().sum::<f32>() / n;
    let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / n;
    (!(var < 1e-6)).then(|| (mean, 1.0 / var.sqrt()))
}

/// Makes `v` zero-mean and unit-variance in place (`false` when flat).
fn normalise(v: &mut [f32]) -> bool {
    let Some((mean, inv)) = moments(v) else {
        return false;
    };
    for x in v.iter_mut() {
        *x = (*x - mean) * inv;
    }
    true
}

/// A registration template: the normalised window and its gradient, by
/// the same factors.
struct Template {
    values: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
}

/// The `win`×`win` template of `image` around `r0` sampled through `m_inv`
/// (current offsets to reference offsets), normalised to zero mean and
/// unit variance; `None` for a flat window.
fn warped_template(
    image: &GrayImage,
    r0: [f64; 2],
    m_inv: [[f64; 2]; 2],
    win: usize,
) -> Option<Template> {
    let hw = (win / 2) as isize;
    let ext = win + 2; // one pixel more each side for the template gradient
    let mut tmpl_ext = vec![0.0f32; ext * ext];
    for i in 0..ext {
        for j in 0..ext {
            let (u, v) = ((j as isize - hw - 1) as f64, (i as isize - hw - 1) as f64);
            let x = r0[0] + m_inv[0][0] * u + m_inv[0][1] * v;
            let y = r0[1] + m_inv[1][0] * u + m_inv[1][1] * v;
            tmpl_ext[i * ext + j] = image.bilinear(x, y);
        }
    }
    let mut values = vec![0.0f32; win * win];
    for i in 0..win {
        for j in 0..win {
            values[i * win + j] = tmpl_ext[(i + 1) * ext + j + 1];
        }
    }
    let (mean, inv) = moments(&values)?;
    let (mut gx, mut gy) = (vec![0.0f32; win * win], vec![0.0f32; win * win]);
    for i in 0..win {
        for j in 0..win {
            let at = |di: usize, dj: usize| tmpl_ext[(i + di) * ext + j + dj];
            gx[i * win + j] = 0.5 * (at(1, 2) - at(1, 0)) * inv;
            gy[i * win + j] = 0.5 * (at(2, 1) - at(0, 1)) * inv;
            values[i * win + j] = (values[i * win + j] - mean) * inv;
        }
    }
    Some(Template { values, gx, gy })
}

/// The `win`×`win` window of `image` centred on `p` into `out`.
fn sample_window(image: &GrayImage, p: [f64; 2], win: usize, out: &mut [f32]) {
    let hw = (win / 2) as isize;
    for i in 0..win {
        for j in 0..win {
            let (u, v) = ((j as isize - hw) as f64, (i as isize - hw) as f64);
            out[i * win + j] = image.bilinear(p[0] + u, p[1] + v);
        }
    }
}

/// Registers the reference patch at `reference_point` (reference image
/// pixels), warped by `m_inv` (current offsets to reference offsets), onto
/// `current` starting at `start` (current pixels).
pub(super) fn register(
    reference: &Pyramid,
    reference_point: [f64; 2],
    m_inv: [[f64; 2]; 2],
    current: &Pyramid,
    start: [f64; 2],
    params: &CorrectionParams,
) -> Registration {
    let win = params.window.max(5) | 1;
    let levels = params
        .levels
        .clamp(1, reference.levels.len().min(current.levels.len()).max(1));
    let mut patch = vec![0.0f32; win * win];
    let mut pos = start;
    let mut score = -1.0f64;
    for l in (0..levels).rev() {
        let s = f64::from(1u32 << l);
        let (r_img, c_img) = (&reference.levels[l].image, &current.levels[l].image);
        let r0 = [reference_point[0] / s, reference_point[1] / s];
        let Some(t) = warped_template(r_img, r0, m_inv, win) else {
            return Registration {
                position: start,
                score: 0.0,
                accepted: false,
            };
        };
        let (tmpl, gx, gy) = (&t.values, &t.gx, &t.gy);
        let n = tmpl.len() as f32;
        let (mut h11, mut h12, mut h22) = (0.0f64, 0.0f64, 0.0f64);
        for k in 0..win * win {
            let (a, b) = (f64::from(gx[k]), f64::from(gy[k]));
            h11 += a * a;
            h12 += a * b;
            h22 += b * b;
        }
        let det = h11 * h22 - h12 * h12;
        if det.abs() < 1e-9 {
            continue;
        }
        let mut p = [pos[0] / s, pos[1] / s];
        for _ in 0..params.max_iterations {
            sample_window(c_img, p, win, &mut patch);
            if !normalise(&mut patch) {
                break;
            }
            let (mut b1, mut b2) = (0.0f64, 0.0f64);
            for k in 0..win * win {
                let e = f64::from(patch[k] - tmpl[k]);
                b1 += f64::from(gx[k]) * e;
                b2 += f64::from(gy[k]) * e;
            }
            // inverse compositional: the template moves by Δ, the point by −Δ
            let dx = (h22 * b1 - h12 * b2) / det;
            let dy = (h11 * b2 - h12 * b1) / det;
            p = [p[0] - dx, p[1] - dy];
            if !(p[0].is_finite() && p[1].is_finite()) {
                return Registration {
                    position: start,
                    score: 0.0,
                    accepted: false,
                };
            }
            if dx * dx + dy * dy < 1e-4 {
                break;
            }
        }
        pos = [p[0] * s, p[1] * s];
        if l == 0 {
            sample_window(c_img, p, win, &mut patch);
            score = if normalise(&mut patch) {
                let dot: f32 = patch.iter().zip(tmpl).map(|(a, b)| a * b).sum();
                f64::from(dot / n).clamp(-1.0, 1.0)
            } else {
                0.0
            };
        }
    }
    let shift = ((pos[0] - start[0]).powi(2) + (pos[1] - start[1]).powi(2)).sqrt();
    let (w, h) = current.size();
    let inside = pos[0] >= 0.0 && pos[1] >= 0.0 && pos[0] < w as f64 && pos[1] < h as f64;
    Registration {
        position: pos,
        score,
        accepted: inside && shift <= params.max_shift && score >= params.min_score,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::GrayImage;

    fn textured(w: usize, h: usize, warp: impl Fn(f64, f64) -> (f64, f64)) -> GrayImage {
        GrayImage::from_fn(w, h, |x, y| {
            let (u, v) = warp(x, y);
            120.0
                + 50.0 * (0.21 * u).sin() * (0.17 * v).cos()
                + 30.0 * (0.05 * u + 0.11 * v).sin()
                + 20.0 * (0.37 * u - 0.23 * v).cos()
        })
    }

    #[test]
    fn texture_is_zero_on_a_ramp_and_near_one_on_texture() {
        // left half textured, right half a linear ramp in x: its structure
        // tensor is [c², 0, 0] exactly, so the smaller eigenvalue is 0
        let img = GrayImage::from_fn(200, 100, |x, y| {
            if x < 100.0 {
                120.0
                    + 50.0 * (0.21 * x).sin() * (0.17 * y).cos()
                    + 30.0 * (0.37 * x - 0.23 * y).cos()
            } else {
                60.0 + 0.8 * x
            }
        });
        let pts = [
            Some([30.0, 40.0]),
            Some([50.0, 60.0]),
            Some([70.0, 35.0]),
            Some([150.0, 50.0]),
            None,
        ];
        let t = texture(&img, &pts);
        assert!(t[3].is_some_and(|v| v.abs() < 1e-6), "{t:?}");
        for v in &t[..3] {
            assert!(v.is_some_and(|v| (0.3..3.0).contains(&v)), "{t:?}");
        }
        assert_eq!(t[4], None);
        // the median of a flat image is 0: nothing is classified
        let flat = GrayImage::from_fn(50, 50, |_, _| 100.0);
        assert_eq!(texture(&flat, &pts[..2]), vec![None, None]);
    }

    #[test]
    fn affine_fit_recovers_a_similarity_and_ignores_one_outlier() {
        let truth = Affine {
            m: [[0.9, -0.2], [0.2, 0.9]],
            t: [12.0, -5.0],
        };
        let src: Vec<[f64; 2]> = (0..10)
            .map(|k| [30.0 * (k % 4) as f64, 25.0 * (k / 4) as f64])
            .collect();
        let mut dst: Vec<[f64; 2]> = src.iter().map(|&p| truth.apply(p)).collect();
        dst[3][1] += 40.0;
        let fit = Affine::fit(&src, &dst, 2.0).unwrap();
        for k in [0, 5, 9] {
            let p = fit.apply(src[k]);
            let q = truth.apply(src[k]);
            assert!(
                (p[0] - q[0]).abs() < 1.0 && (p[1] - q[1]).abs() < 1.0,
                "{p:?} {q:?}"
            );
        }
    }

    #[test]
    fn registration_finds_a_turned_brighter_patch_from_a_drifted_start() {
        // the current frame is the reference rotated by 12°, scaled 1.1,
        // shifted, and brighter with more contrast
        let (c, s) = (
            12f64.to_radians().cos() * 1.1,
            12f64.to_radians().sin() * 1.1,
        );
        let a = Affine {
            m: [[c, -s], [s, c]],
            t: [15.0, 8.0],
        };
        let inv = a.inverse_linear().unwrap();
        let reference = Pyramid::new(textured(200, 160, |x, y| (x, y)), 3, 21);
        let current_img = {
            let r = textured(200, 160, |x, y| (x, y));
            GrayImage::from_fn(200, 160, |x, y| {
                let (u, v) = (x - a.t[0], y - a.t[1]);
                let rx = inv[0][0] * u + inv[0][1] * v;
                let ry = inv[1][0] * u + inv[1][1] * v;
                1.3 * f64::from(r.bilinear(rx, ry)) + 10.0
            })
        };
        let current = Pyramid::new(current_img, 3, 21);
        let rp = [90.0, 70.0];
        let truth = a.apply(rp);
        let start = [truth[0] + 4.0, truth[1] - 3.0];
        let r = register(
            &reference,
            rp,
            inv,
            &current,
            start,
            &CorrectionParams::default(),
        );
        assert!(r.accepted, "{r:?}");
        let err = ((r.position[0] - truth[0]).powi(2) + (r.position[1] - truth[1]).powi(2)).sqrt();
        assert!(err < 0.1, "error {err} px, {r:?}");
        assert!(r.score > 0.95);
    }
}
