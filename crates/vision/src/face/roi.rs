//! Regions of interest and the crops that feed the models.
//!
//! Conventions: image pixels, x right and y down, the centre of pixel `(i, j)` at `(i, j)` (OpenCV's
//! convention, which MediaPipe's CPU crops use). A rotation is in radians and turns the region
//! clockwise on screen (positive angles with y down).

use image::RgbImage;
use serde::{Deserialize, Serialize};

/// A rotated rectangle in image pixels: where a model looks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Roi {
    /// Centre x, pixels.
    pub cx: f32,
    /// Centre y, pixels (y down).
    pub cy: f32,
    /// Width along the region's own x axis, pixels.
    pub width: f32,
    /// Height along the region's own y axis, pixels.
    pub height: f32,
    /// Rotation, radians, clockwise on screen.
    pub rotation: f32,
}

/// How a crop samples outside the image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Border {
    /// Black (the detector's letterbox).
    Zero,
    /// The nearest edge pixel (the landmark model's crops).
    Replicate,
}

impl Roi {
    /// The whole image, padded to a square on its short side (MediaPipe's `keep_aspect_ratio`
    /// letterbox for a square tensor).
    pub fn letterbox(width: u32, height: u32) -> Roi {
        let side = width.max(height) as f32;
        Roi {
            cx: width as f32 / 2.0,
            cy: height as f32 / 2.0,
            width: side,
            height: side,
            rotation: 0.0,
        }
    }

    /// A square region around an axis-aligned box `[x0, y0, x1, y1]` (pixels): centred on it, turned
    /// by `rotation`, its side the box's longer side times `scale` (MediaPipe's
    /// `RectTransformationCalculator` with `square_long` and `scale_x = scale_y`).
    pub(crate) fn around_box(bbox: [f32; 4], rotation: f32, scale: f32) -> Roi {
        let (w, h) = (bbox[2] - bbox[0], bbox[3] - bbox[1]);
        let side = w.max(h) * scale;
        Roi {
            cx: (bbox[0] + bbox[2]) / 2.0,
            cy: (bbox[1] + bbox[3]) / 2.0,
            width: side,
            height: side,
            rotation,
        }
    }

    /// The rotation that makes the line from `start` to `end` (pixels) horizontal, normalised to
    /// (−π, π] (MediaPipe's `DetectionsToRectsCalculator` with a target angle of 0).
    pub(crate) fn rotation_between(start: [f32; 2], end: [f32; 2]) -> f32 {
        normalize_radians(-(-(end[1] - start[1])).atan2(end[0] - start[0]))
    }

    /// The image point (pixels) of a point given in the region's unit square, `(0, 0)` its top-left
    /// corner and `(1, 1)` its bottom-right.
    pub fn to_image(&self, u: f32, v: f32) -> [f32; 2] {
        let (a, b) = ((u - 0.5) * self.width, (v - 0.5) * self.height);
        let (s, c) = self.rotation.sin_cos();
        [self.cx + c * a - s * b, self.cy + s * a + c * b]
    }

    /// Whether every number is finite and the sides positive.
    pub(crate) fn is_valid(&self) -> bool {
        [self.cx, self.cy, self.width, self.height, self.rotation]
            .iter()
            .all(|v| v.is_finite())
            && self.width > 0.0
            && self.height > 0.0
    }
}

/// `angle` wrapped to (−π, π].
pub(crate) fn normalize_radians(angle: f32) -> f32 {
    use std::f32::consts::PI;
    angle - 2.0 * PI * ((angle + PI) / (2.0 * PI)).floor()
}

/// Crops `roi` out of `image` into a `size × size` RGB tensor (NHWC, row-major), each channel mapped
/// from 0–255 onto `range`. Tensor pixel `(u, v)` samples the image at
/// `roi.to_image(u / size, v / size)`, bilinearly, the way MediaPipe's OpenCV crop does
/// (`warpPerspective` with `INTER_LINEAR` on 8-bit pixels): the sample point rounded to 1/32 pixel,
/// integer weights, the value rounded to 8 bits before the range is applied. Matching it to the
/// bit matters: the landmarks of one frame set the next frame's region, so a crop that differs in
/// the last bit drifts from MediaPipe's answers over a clip.
pub fn crop(
    image: &RgbImage,
    roi: &Roi,
    size: usize,
    range: (f32, f32),
    border: Border,
) -> Vec<f32> {
    let mut out = Vec::with_capacity(size * size * 3);
    let scale = (range.1 - range.0) / 255.0;
    let (s, c) = (f64::from(roi.rotation).sin(), f64::from(roi.rotation).cos());
    let (w, h, n) = (f64::from(roi.width), f64::from(roi.height), size as f64);
    // the sample point is affine in (u, v): a start and a step along each tensor axis
    let (du_x, du_y) = (c * w / n, s * w / n);
    let (dv_x, dv_y) = (-s * h / n, c * h / n);
    let (a0, b0) = (-0.5 * w, -0.5 * h);
    let x0 = f64::from(roi.cx) + c * a0 - s * b0;
    let y0 = f64::from(roi.cy) + s * a0 + c * b0;
    let sampler = Sampler::new(image, border);
    for v in 0..size {
        let (vx, vy) = (x0 + v as f64 * dv_x, y0 + v as f64 * dv_y);
        for u in 0..size {
            let px = sampler.bilinear(vx + u as f64 * du_x, vy + u as f64 * du_y);
            for ch in px {
                out.push(f32::from(ch) * scale + range.0);
            }
        }
    }
    out
}

/// Subpixel steps of a sample point (OpenCV's `INTER_TAB_SIZE`).
const SUBPIXEL: f64 = 32.0;

/// Bilinear sampling of an RGB image with a border rule, in OpenCV's fixed point.
struct Sampler<'a> {
    data: &'a [u8],
    width: i64,
    height: i64,
    border: Border,
}

impl<'a> Sampler<'a> {
    fn new(image: &'a RgbImage, border: Border) -> Sampler<'a> {
        Sampler {
            data: image.as_raw(),
            width: i64::from(image.width()),
            height: i64::from(image.height()),
            border,
        }
    }

    /// The pixel `(i, j)` under the border rule.
    #[inline]
    fn pixel(&self, i: i64, j: i64) -> [u32; 3] {
        let inside = (0..self.width).contains(&i) && (0..self.height).contains(&j);
        if (!inside && self.border == Border::Zero) || self.width == 0 || self.height == 0 {
            return [0; 3];
        }
        let (i, j) = (i.clamp(0, self.width - 1), j.clamp(0, self.height - 1));
        let k = 3 * (j * self.width + i) as usize;
        let p = &self.data[k..k + 3];
        [u32::from(p[0]), u32::from(p[1]), u32::from(p[2])]
    }

    /// The RGB sample at `(x, y)`, pixels: the point rounded (ties to even) to 1/32 pixel, weights
    /// `(32 − tx)(32 − ty)` … summing to 1024, the value rounded to 8 bits.
    #[inline]
    fn bilinear(&self, x: f64, y: f64) -> [u8; 3] {
        let (qx, qy) = (
            (x * SUBPIXEL).round_ties_even() as i64,
            (y * SUBPIXEL).round_ties_even() as i64,
        );
        let (xi, yi) = (qx.div_euclid(32), qy.div_euclid(32));
        let (tx, ty) = (qx.rem_euclid(32) as u32, qy.rem_euclid(32) as u32);
        let weights = [
            (32 - tx) * (32 - ty),
            tx * (32 - ty),
            (32 - tx) * ty,
            tx * ty,
        ];
        let taps = if xi >= 0 && yi >= 0 && xi + 1 < self.width && yi + 1 < self.height {
            // inside: the four pixels straight from the buffer
            let k = 3 * (yi * self.width + xi) as usize;
            let row = 3 * self.width as usize;
            let d = self.data;
            let at = |k: usize| [u32::from(d[k]), u32::from(d[k + 1]), u32::from(d[k + 2])];
            [at(k), at(k + 3), at(k + row), at(k + row + 3)]
        } else {
            [
                self.pixel(xi, yi),
                self.pixel(xi + 1, yi),
                self.pixel(xi, yi + 1),
                self.pixel(xi + 1, yi + 1),
            ]
        };
        let mut out = [0u8; 3];
        for (k, o) in out.iter_mut().enumerate() {
            let sum: u32 = taps.iter().zip(&weights).map(|(p, w)| p[k] * w).sum();
            // at most 255 × 1024: the shift leaves 0–255
            *o = ((sum + 512) >> 10) as u8;
        }
        out
    }
}

/// Sigmoid, `1 / (1 + e^−x)`.
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unrotated_crop_of_the_whole_image_is_the_image() {
        let img = RgbImage::from_fn(4, 4, |x, y| image::Rgb([(x * 10) as u8, (y * 10) as u8, 5]));
        let roi = Roi {
            cx: 2.0,
            cy: 2.0,
            width: 4.0,
            height: 4.0,
            rotation: 0.0,
        };
        let t = crop(&img, &roi, 4, (0.0, 255.0), Border::Replicate);
        // tensor pixel (u, v) samples the image at (u, v)
        assert_eq!(&t[..3], &[0.0, 0.0, 5.0]);
        assert_eq!(&t[3 * 5..3 * 5 + 3], &[10.0, 10.0, 5.0]);
    }

    #[test]
    fn rotation_levels_the_eye_line() {
        // the right eye is lower on screen than the left: the region turns clockwise
        let r = Roi::rotation_between([0.0, 0.0], [10.0, 10.0]);
        assert!((r - std::f32::consts::FRAC_PI_4).abs() < 1e-6);
        let roi = Roi {
            cx: 0.0,
            cy: 0.0,
            width: 2.0,
            height: 2.0,
            rotation: r,
        };
        // the region's own x axis runs along the eye line
        let [x, y] = roi.to_image(1.0, 0.5);
        assert!((x - y).abs() < 1e-6 && x > 0.0);
    }

    #[test]
    fn the_letterbox_pads_the_short_side_with_black() {
        let img = RgbImage::from_pixel(8, 4, image::Rgb([255, 255, 255]));
        let t = crop(&img, &Roi::letterbox(8, 4), 8, (-1.0, 1.0), Border::Zero);
        assert_eq!(t[0], -1.0); // the top rows are padding
        assert_eq!(t[(4 * 8 + 4) * 3], 1.0); // the middle is the image
    }

    #[test]
    fn an_empty_image_crops_to_black() {
        let t = crop(
            &RgbImage::new(0, 0),
            &Roi::letterbox(4, 4),
            4,
            (0.0, 1.0),
            Border::Replicate,
        );
        assert!(t.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn angles_wrap_to_one_turn() {
        use std::f32::consts::PI;
        assert!((normalize_radians(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-5);
        assert!((normalize_radians(-PI / 4.0) + PI / 4.0).abs() < 1e-6);
    }
}
