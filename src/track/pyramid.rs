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
pub fn pyr_down(src: &GrayImage) -> GrayImage {
    const K: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
    let (w, h) = (src.width, src.height);
    let (dw, dh) = (w.div_ceil(2), h.div_ceil(2));
    // horizontal pass at even columns
    let mut tmp = vec![0.0f32; dw * h];
    for y in 0..h {
        for x in 0..dw {
            let cx = 2 * x as isize;
            let mut acc = 0.0;
            for (a, k) in K.iter().enumerate() {
                acc += k * src.at_reflect(cx + a as isize - 2, y as isize);
            }
            tmp[y * dw + x] = acc;
        }
    }
    let mut data = vec![0.0f32; dw * dh];
    for y in 0..dh {
        let cy = 2 * y as isize;
        for x in 0..dw {
            let mut acc = 0.0;
            for (a, k) in K.iter().enumerate() {
                let ry = super::image::reflect101(cy + a as isize - 2, h);
                acc += k * tmp[ry * dw + x];
            }
            data[y * dw + x] = acc;
        }
    }
    GrayImage {
        width: dw,
        height: dh,
        data,
    }
}

/// Scharr derivatives `(∂x, ∂y)` divided by 32, reflect-101 inside the image.
pub fn scharr(img: &GrayImage) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (img.width, img.height);
    let mut ix = vec![0.0f32; w * h];
    let mut iy = vec![0.0f32; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let p = |dx: isize, dy: isize| img.at_reflect(x + dx, y + dy);
            let gx = 3.0 * (p(1, -1) - p(-1, -1))
                + 10.0 * (p(1, 0) - p(-1, 0))
                + 3.0 * (p(1, 1) - p(-1, 1));
            let gy = 3.0 * (p(-1, 1) - p(-1, -1))
                + 10.0 * (p(0, 1) - p(0, -1))
                + 3.0 * (p(1, 1) - p(1, -1));
            let i = y as usize * w + x as usize;
            ix[i] = gx / 32.0;
            iy[i] = gy / 32.0;
        }
    }
    (ix, iy)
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

    /// Width and height of the base level.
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
