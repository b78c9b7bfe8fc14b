//! Gaussian image pyramid with Scharr derivatives (spec §4.2–4.3).

use super::image::GrayImage;

/// One level: the image and its derivatives in true per-pixel units
/// (Scharr / 32), zero outside the image.
#[derive(Debug, Clone)]
pub struct Level {
    /// Intensities.
    pub image: GrayImage,
    /// ∂I/∂x.
    pub ix: Vec<f32>,
    /// ∂I/∂y.
    pub iy: Vec<f32>,
}

/// Levels 0 (full size) to `max_level`, each half the size of the one below.
#[derive(Debug, Clone)]
pub struct Pyramid {
    /// The levels, finest first.
    pub levels: Vec<Level>,
}

/// `pyrDown`: 5-tap `[1 4 6 4 1]/16` separable filter, reflect-101 borders,
/// even samples kept; size `((w+1)/2, (h+1)/2)`.
pub(super) fn pyr_down(src: &GrayImage) -> GrayImage {
    let (w, h) = (src.width, src.height);
    let (dw, dh) = (w.div_ceil(2), h.div_ceil(2));
    let d = &src.data;
    // horizontal pass at even columns
    let mut tmp = vec![0.0f32; dw * h];
    for y in 0..h {
        let row = &d[y * w..(y + 1) * w];
        let out = &mut tmp[y * dw..(y + 1) * dw];
        for (x, o) in out.iter_mut().enumerate() {
            let cx = 2 * x;
            *o = if cx >= 2 && cx + 2 < w {
                (row[cx - 2] + row[cx + 2] + 4.0 * (row[cx - 1] + row[cx + 1]) + 6.0 * row[cx])
                    * (1.0 / 16.0)
            } else {
                let p = |k: isize| row[super::image::reflect101(cx as isize + k, w)];
                (p(-2) + p(2) + 4.0 * (p(-1) + p(1)) + 6.0 * p(0)) * (1.0 / 16.0)
            };
        }
    }
    let mut data = vec![0.0f32; dw * dh];
    for y in 0..dh {
        let cy = 2 * y as isize;
        let r = |k: isize| super::image::reflect101(cy + k, h) * dw;
        let (r0, r1, r2, r3, r4) = (r(-2), r(-1), r(0), r(1), r(2));
        let out = &mut data[y * dw..(y + 1) * dw];
        for (x, o) in out.iter_mut().enumerate() {
            *o =
                (tmp[r0 + x] + tmp[r4 + x] + 4.0 * (tmp[r1 + x] + tmp[r3 + x]) + 6.0 * tmp[r2 + x])
                    * (1.0 / 16.0);
        }
    }
    GrayImage {
        width: dw,
        height: dh,
        data,
    }
}

/// Scharr derivatives `(∂x, ∂y)` divided by 32, reflect-101 inside the image.
pub(super) fn scharr(img: &GrayImage) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (img.width, img.height);
    let mut ix = vec![0.0f32; w * h];
    let mut iy = vec![0.0f32; w * h];
    let d = &img.data;
    for y in 0..h {
        let up = super::image::reflect101(y as isize - 1, h) * w;
        let mid = y * w;
        let down = super::image::reflect101(y as isize + 1, h) * w;
        for x in 0..w {
            let (l, r) = if x >= 1 && x + 1 < w {
                (x - 1, x + 1)
            } else {
                (
                    super::image::reflect101(x as isize - 1, w),
                    super::image::reflect101(x as isize + 1, w),
                )
            };
            let gx = 3.0 * (d[up + r] - d[up + l])
                + 10.0 * (d[mid + r] - d[mid + l])
                + 3.0 * (d[down + r] - d[down + l]);
            let gy = 3.0 * (d[down + l] - d[up + l])
                + 10.0 * (d[down + x] - d[up + x])
                + 3.0 * (d[down + r] - d[up + r]);
            ix[mid + x] = gx * (1.0 / 32.0);
            iy[mid + x] = gy * (1.0 / 32.0);
        }
    }
    (ix, iy)
}

#[cfg(test)]
fn pyr_down_reference(src: &GrayImage) -> GrayImage {
    const K: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
    let (dw, dh) = (src.width.div_ceil(2), src.height.div_ceil(2));
    GrayImage::from_fn(dw, dh, |x, y| {
        let mut acc = 0.0f64;
        for (a, ka) in K.iter().enumerate() {
            for (b, kb) in K.iter().enumerate() {
                acc += f64::from(ka * kb)
                    * f64::from(src.at_reflect(
                        2 * x as isize + b as isize - 2,
                        2 * y as isize + a as isize - 2,
                    ));
            }
        }
        acc
    })
}

impl Pyramid {
    /// Builds up to `max_level` levels above the base, stopping early (as
    /// OpenCV does) when a level would not be larger than the window.
    pub fn new(image: GrayImage, max_level: usize, window: usize) -> Pyramid {
        let mut images = vec![image];
        while images.len() <= max_level {
            let last = &images[images.len() - 1];
            let (nw, nh) = (last.width.div_ceil(2), last.height.div_ceil(2));
            if nw <= window || nh <= window {
                break;
            }
            let next = pyr_down(last);
            images.push(next);
        }
        let levels = images
            .into_iter()
            .map(|image| {
                let (ix, iy) = scharr(&image);
                Level { image, ix, iy }
            })
            .collect();
        Pyramid { levels }
    }

    /// Bytes held by the levels (images and derivatives).
    pub fn bytes(&self) -> usize {
        self.levels
            .iter()
            .map(|l| 4 * (l.image.data.len() + l.ix.len() + l.iy.len()))
            .sum()
    }

    /// Width and height of the finest level, pixels.
    pub fn size(&self) -> (usize, usize) {
        self.levels
            .first()
            .map(|l| (l.image.width, l.image.height))
            .unwrap_or((0, 0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pyr_down_preserves_constants_and_sizes() {
        let img = GrayImage::from_fn(641, 480, |_, _| 77.0);
        let d = pyr_down(&img);
        assert_eq!((d.width, d.height), (321, 240));
        assert!(d.data.iter().all(|&v| (v - 77.0).abs() < 1e-4));
    }

    #[test]
    fn l7_pyr_down_matches_the_5x5_formula() {
        let img = GrayImage::from_fn(37, 23, |x, y| ((x * 7.0 + y * 13.0) % 17.0) * 10.0);
        let a = pyr_down(&img);
        let b = pyr_down_reference(&img);
        assert_eq!((a.width, a.height), (19, 12));
        for (p, q) in a.data.iter().zip(&b.data) {
            assert!((p - q).abs() < 1e-3, "{p} vs {q}");
        }
    }

    #[test]
    fn scharr_of_a_ramp_is_its_slope() {
        let img = GrayImage::from_fn(20, 10, |x, y| 3.0 * x - 2.0 * y);
        let (ix, iy) = scharr(&img);
        let i = 5 * 20 + 7;
        assert!((ix[i] - 3.0).abs() < 1e-4 && (iy[i] + 2.0).abs() < 1e-4);
    }

    #[test]
    fn levels_stop_at_the_window() {
        let p = Pyramid::new(GrayImage::from_fn(640, 480, |x, _| x), 3, 21);
        assert_eq!(p.levels.len(), 4);
        assert_eq!(p.levels[3].image.width, 80);
        let p = Pyramid::new(GrayImage::from_fn(100, 60, |x, _| x), 3, 21);
        assert_eq!(p.levels.len(), 2);
    }
}
