//! The per-point pyramidal Lucas–Kanade iteration (spec §4.4) and the
//! forward–backward check (§4.6).

use super::image::GrayImage;
use super::pyramid::{Level, Pyramid};
use serde::{Deserialize, Serialize};

/// Tracker settings; defaults are OpenCV's.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerParams {
    /// Window side, pixels (odd; default 21).
    pub window: usize,
    /// Pyramid levels above the base (default 3).
    pub max_level: usize,
    /// Iterations per level at most (default 30).
    pub max_iterations: usize,
    /// Stop when a step is shorter than this, pixels (default 0.01).
    pub epsilon: f64,
    /// Minimum eigenvalue of the structure tensor in OpenCV's units
    /// (default 1e-4, i.e. 0.1024 (intensity/px)² per pixel).
    pub min_eigen_threshold: f64,
    /// Forward–backward round-trip error above which a point is lost,
    /// pixels (default 1; `None` disables the check).
    pub forward_backward: Option<f64>,
}

impl Default for TrackerParams {
    fn default() -> Self {
        Self {
            window: 21,
            max_level: 3,
            max_iterations: 30,
            epsilon: 0.01,
            min_eigen_threshold: 1e-4,
            forward_backward: Some(1.0),
        }
    }
}

/// The outcome for one point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointStatus {
    /// Tracked.
    Tracked,
    /// The window left the image.
    LostOutOfImage,
    /// Too little texture (structure tensor below the threshold).
    LostFlat,
    /// The forward–backward check failed.
    LostDiverged,
}

/// One tracked point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrackedPoint {
    /// New position, pixels (y down).
    pub position: [f64; 2],
    /// Outcome.
    pub status: PointStatus,
    /// Mean absolute intensity difference over the window (8-bit units).
    pub error: f64,
    /// Forward–backward round-trip distance, pixels (0 when unchecked).
    pub forward_backward: f64,
}

/// A configured tracker.
#[derive(Debug, Clone, Copy, Default)]
pub struct Tracker {
    /// Settings.
    pub params: TrackerParams,
}

/// Bilinear sample of a derivative array, zero outside the image.
#[inline]
fn sample_zero(a: &[f32], w: usize, h: usize, x: f64, y: f64) -> f32 {
    let (x0, y0) = (x.floor(), y.floor());
    let (ax, ay) = ((x - x0) as f32, (y - y0) as f32);
    let (xi, yi) = (x0 as isize, y0 as isize);
    let at = |dx: isize, dy: isize| -> f32 {
        let (px, py) = (xi + dx, yi + dy);
        if px < 0 || py < 0 || px as usize >= w || py as usize >= h {
            0.0
        } else {
            a[py as usize * w + px as usize]
        }
    };
    (at(0, 0) * (1.0 - ax) + at(1, 0) * ax) * (1.0 - ay)
        + (at(0, 1) * (1.0 - ax) + at(1, 1) * ax) * ay
}

fn outside(p: [f64; 2], hw: f64, win: usize, img: &GrayImage) -> bool {
    let x = (p[0] - hw).floor();
    let y = (p[1] - hw).floor();
    x < -(win as f64) || y < -(win as f64) || x >= img.width as f64 || y >= img.height as f64
}

impl Tracker {
    /// A tracker with `params`.
    pub fn new(params: TrackerParams) -> Tracker {
        Tracker { params }
    }

    /// Builds the pyramid this tracker needs for `image`.
    pub fn pyramid(&self, image: GrayImage) -> Pyramid {
        Pyramid::new(image, self.params.max_level, self.params.window)
    }

    /// Tracks `points` from `prev` to `next`, starting from `guesses` (or
    /// the points themselves).
    pub fn track(
        &self,
        prev: &Pyramid,
        next: &Pyramid,
        points: &[[f64; 2]],
        guesses: Option<&[[f64; 2]]>,
    ) -> Vec<TrackedPoint> {
        let forward: Vec<TrackedPoint> = points
            .iter()
            .enumerate()
            .map(|(k, &p)| self.track_one(prev, next, p, guesses.map_or(p, |g| g[k])))
            .collect();
        let Some(limit) = self.params.forward_backward else {
            return forward;
        };
        forward
            .into_iter()
            .zip(points)
            .map(|(mut f, &p)| {
                if f.status == PointStatus::Tracked {
                    let back = self.track_one(next, prev, f.position, p);
                    f.forward_backward = ((back.position[0] - p[0]).powi(2)
                        + (back.position[1] - p[1]).powi(2))
                    .sqrt();
                    if back.status != PointStatus::Tracked || f.forward_backward > limit {
                        f.status = PointStatus::LostDiverged;
                    }
                }
                f
            })
            .collect()
    }

    fn track_one(
        &self,
        prev: &Pyramid,
        next: &Pyramid,
        point: [f64; 2],
        guess: [f64; 2],
    ) -> TrackedPoint {
        let p = &self.params;
        let win = p.window.max(3) | 1;
        let hw = ((win - 1) / 2) as f64;
        let levels = prev.levels.len().min(next.levels.len());
        let top = levels.saturating_sub(1);
        let mut status = PointStatus::Tracked;
        let mut g = [
            guess[0] / f64::from(1u32 << top),
            guess[1] / f64::from(1u32 << top),
        ];
        let mut ipatch = vec![0.0f32; win * win];
        let mut gx = vec![0.0f32; win * win];
        let mut gy = vec![0.0f32; win * win];
        let thr = (p.min_eigen_threshold * 1024.0) as f32;
        for l in (0..levels).rev() {
            if l != top {
                g = [2.0 * g[0], 2.0 * g[1]];
            }
            let s = f64::from(1u32 << l);
            let u = [point[0] / s, point[1] / s];
            let Level {
                image: i_img,
                ix,
                iy,
            } = &prev.levels[l];
            let j_img = &next.levels[l].image;
            if outside(u, hw, win, i_img) {
                if l == 0 {
                    status = PointStatus::LostOutOfImage;
                }
                continue;
            }
            let (x0, y0) = (u[0] - hw, u[1] - hw);
            let (mut a11, mut a12, mut a22) = (0.0f32, 0.0f32, 0.0f32);
            for r in 0..win {
                for c in 0..win {
                    let (x, y) = (x0 + c as f64, y0 + r as f64);
                    let k = r * win + c;
                    ipatch[k] = i_img.bilinear(x, y);
                    gx[k] = sample_zero(ix, i_img.width, i_img.height, x, y);
                    gy[k] = sample_zero(iy, i_img.width, i_img.height, x, y);
                    a11 += gx[k] * gx[k];
                    a12 += gx[k] * gy[k];
                    a22 += gy[k] * gy[k];
                }
            }
            let n = (win * win) as f32;
            let min_eig = (a11 + a22 - ((a11 - a22).powi(2) + 4.0 * a12 * a12).sqrt()) / (2.0 * n);
            let det = a11 * a22 - a12 * a12;
            if min_eig < thr || det < f32::EPSILON {
                if l == 0 {
                    status = PointStatus::LostFlat;
                }
                continue;
            }
            let inv_det = 1.0 / f64::from(det);
            let patch = Patch {
                values: &ipatch,
                gx: &gx,
                gy: &gy,
                a: [a11, a12, a22],
                inv_det,
            };
            let (v, lost) = self.iterate(&patch, j_img, g, hw, win);
            if lost && l == 0 {
                status = PointStatus::LostOutOfImage;
            }
            g = v;
        }
        let mut error = 0.0;
        if status == PointStatus::Tracked {
            match patch_error(prev, next, point, g, hw, win) {
                Some(e) => error = e,
                None => status = PointStatus::LostOutOfImage,
            }
        }
        TrackedPoint {
            position: g,
            status,
            error,
            forward_backward: 0.0,
        }
    }

    /// Lucas–Kanade iterations at one level from `g`: the refined position,
    /// and whether the window left the image `j_img` (the iteration stops
    /// there).
    fn iterate(
        &self,
        patch: &Patch<'_>,
        j_img: &GrayImage,
        g: [f64; 2],
        hw: f64,
        win: usize,
    ) -> ([f64; 2], bool) {
        let p = &self.params;
        let [a11, a12, a22] = patch.a;
        let mut v = g;
        let mut prev_delta: Option<[f64; 2]> = None;
        for j in 0..p.max_iterations {
            if outside(v, hw, win, j_img) {
                return (v, true);
            }
            let (vx, vy) = (v[0] - hw, v[1] - hw);
            let (mut b1, mut b2) = (0.0f32, 0.0f32);
            for r in 0..win {
                for c in 0..win {
                    let k = r * win + c;
                    let diff = patch.values[k] - j_img.bilinear(vx + c as f64, vy + r as f64);
                    b1 += diff * patch.gx[k];
                    b2 += diff * patch.gy[k];
                }
            }
            let (b1, b2) = (f64::from(b1), f64::from(b2));
            let delta = [
                (f64::from(a22) * b1 - f64::from(a12) * b2) * patch.inv_det,
                (f64::from(a11) * b2 - f64::from(a12) * b1) * patch.inv_det,
            ];
            v = [v[0] + delta[0], v[1] + delta[1]];
            if delta[0] * delta[0] + delta[1] * delta[1] <= p.epsilon * p.epsilon {
                break;
            }
            if let Some(pd) = prev_delta
                && j > 0
                && (delta[0] + pd[0]).abs() < 0.01
                && (delta[1] + pd[1]).abs() < 0.01
            {
                v = [v[0] - delta[0] / 2.0, v[1] - delta[1] / 2.0];
                break;
            }
            prev_delta = Some(delta);
        }
        (v, false)
    }
}

/// A level's template window: its intensities and gradients, the gradient
/// matrix `[a11, a12, a22]` and the inverse of its determinant.
struct Patch<'a> {
    values: &'a [f32],
    gx: &'a [f32],
    gy: &'a [f32],
    a: [f32; 3],
    inv_det: f64,
}

/// Mean absolute difference between the window at `point` in the previous
/// base image and at `g` in the next (`None` when `g`'s window leaves it).
fn patch_error(
    prev: &Pyramid,
    next: &Pyramid,
    point: [f64; 2],
    g: [f64; 2],
    hw: f64,
    win: usize,
) -> Option<f64> {
    let (i0, j0) = (&prev.levels[0].image, &next.levels[0].image);
    if outside(g, hw, win, j0) {
        return None;
    }
    let mut acc = 0.0f64;
    for r in 0..win {
        for c in 0..win {
            let a = i0.bilinear(point[0] - hw + c as f64, point[1] - hw + r as f64);
            let b = j0.bilinear(g[0] - hw + c as f64, g[1] - hw + r as f64);
            acc += f64::from((a - b).abs());
        }
    }
    Some(acc / (win * win) as f64)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A smooth random texture (sum of Gaussian blobs), intensities ≈ 20–220,
    /// evaluable anywhere so shifted and warped copies are exact.
    pub(crate) struct Texture(Vec<(f64, f64, f64, f64)>);

    impl Texture {
        pub(crate) fn new(w: f64, h: f64, seed: u64) -> Texture {
            let mut s = seed | 1;
            let mut rnd = move || {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 11) as f64 / (1u64 << 53) as f64
            };
            let blobs = ((w * h) / 60.0) as usize;
            Texture(
                (0..blobs)
                    .map(|_| {
                        (
                            rnd() * (w + 40.0) - 20.0,
                            rnd() * (h + 40.0) - 20.0,
                            2.5 + 3.0 * rnd(),
                            rnd() * 2.0 - 1.0,
                        )
                    })
                    .collect(),
            )
        }
        pub(crate) fn at(&self, x: f64, y: f64) -> f64 {
            let mut v = 120.0;
            for &(cx, cy, s, a) in &self.0 {
                let d2 = (x - cx).powi(2) + (y - cy).powi(2);
                if d2 < 36.0 * s * s {
                    v += 45.0 * a * (-d2 / (2.0 * s * s)).exp();
                }
            }
            v.clamp(20.0, 220.0)
        }
    }

    fn points() -> Vec<[f64; 2]> {
        (0..30)
            .map(|k| [60.0 + (k % 6) as f64 * 50.0, 50.0 + (k / 6) as f64 * 45.0])
            .collect()
    }

    fn mean_error(t: &[TrackedPoint], truth: &[[f64; 2]]) -> f64 {
        t.iter()
            .zip(truth)
            .map(|(a, b)| ((a.position[0] - b[0]).powi(2) + (a.position[1] - b[1]).powi(2)).sqrt())
            .sum::<f64>()
            / t.len() as f64
    }

    #[test]
    fn l1_l2_subpixel_translations() {
        let tex = Texture::new(400.0, 300.0, 7);
        let tr = Tracker::default();
        let i = tr.pyramid(GrayImage::from_fn(400, 300, |x, y| tex.at(x, y)));
        for d in [[0.37, -0.61], [2.3, 1.7], [-2.9, 0.4]] {
            let j = tr.pyramid(GrayImage::from_fn(400, 300, |x, y| {
                tex.at(x - d[0], y - d[1])
            }));
            let pts = points();
            let t = tr.track(&i, &j, &pts, None);
            let truth: Vec<[f64; 2]> = pts.iter().map(|p| [p[0] + d[0], p[1] + d[1]]).collect();
            assert!(t.iter().all(|p| p.status == PointStatus::Tracked), "{t:?}");
            let e = mean_error(&t, &truth);
            assert!(e <= 0.05, "shift {d:?}: mean error {e}");
        }
    }

    #[test]
    fn smooth_non_rigid_warp_up_to_10_px() {
        let tex = Texture::new(400.0, 300.0, 11);
        let tr = Tracker::default();
        let i = tr.pyramid(GrayImage::from_fn(400, 300, |x, y| tex.at(x, y)));
        let disp = |x: f64, y: f64| {
            [
                6.0 + 4.0 * (x / 90.0).sin(),
                -5.0 + 4.0 * (y / 70.0).cos() * (x / 150.0).sin(),
            ]
        };
        // J(x) = I(x − d(x)); a point p moves to q with q − d(q) = p
        let j = tr.pyramid(GrayImage::from_fn(400, 300, |x, y| {
            let d = disp(x, y);
            tex.at(x - d[0], y - d[1])
        }));
        let pts = points();
        let truth: Vec<[f64; 2]> = pts
            .iter()
            .map(|p| {
                let mut q = *p;
                for _ in 0..50 {
                    let d = disp(q[0], q[1]);
                    q = [p[0] + d[0], p[1] + d[1]];
                }
                q
            })
            .collect();
        let t = tr.track(&i, &j, &pts, None);
        let e = mean_error(&t, &truth);
        assert!(e <= 0.2, "warp mean error {e}");
    }

    #[test]
    fn l4_flat_and_off_image_points_are_lost_l5_identity_is_exact() {
        let tex = Texture::new(200.0, 150.0, 3);
        let tr = Tracker::default();
        let img = GrayImage::from_fn(200, 150, |x, y| if x < 100.0 { tex.at(x, y) } else { 90.0 });
        let i = tr.pyramid(img.clone());
        let j = tr.pyramid(img);
        let t = tr.track(
            &i,
            &j,
            &[[50.0, 75.0], [170.0, 75.0], [-40.0, -40.0], [5.0, 5.0]],
            None,
        );
        assert_eq!(t[0].status, PointStatus::Tracked);
        assert!(
            t[0].error < 1e-6
                && (t[0].position[0] - 50.0).abs() < 1e-6
                && t[0].forward_backward < 1e-6
        );
        assert_eq!(t[1].status, PointStatus::LostFlat);
        assert_eq!(t[2].status, PointStatus::LostOutOfImage);
        assert_eq!(t[3].status, PointStatus::Tracked);
        // a point walking off the right edge
        let jj = tr.pyramid(GrayImage::from_fn(200, 150, |x, y| tex.at(x - 80.0, y)));
        let ii = tr.pyramid(GrayImage::from_fn(200, 150, |x, y| tex.at(x, y)));
        let t = tr.track(&ii, &jj, &[[190.0, 75.0]], Some(&[[290.0, 75.0]]));
        assert_ne!(t[0].status, PointStatus::Tracked);
    }
}
