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
    pub fn around_box(bbox: [f32; 4], rotation: f32, scale: f32) -> Roi {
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
    pub fn rotation_between(start: [f32; 2], end: [f32; 2]) -> f32 {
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
    pub fn is_valid(&self) -> bool {
        [self.cx, self.cy, self.width, self.height, self.rotation]
            .iter()
            .all(|v| v.is_finite())
            && self.width > 0.0
            && self.height > 0.0
    }
}

/// `angle` wrapped to (−π, π].
pub fn normalize_radians(angle: f32) -> f32 {
    use std::f32::consts::PI;
    angle - 2.0 * PI * ((angle + PI) / (2.0 * PI)).floor()
}

/// Crops `roi` out of `image` into a `size × size` RGB tensor (NHWC, row-major), each channel mapped
/// from 0–255 onto `range`. Tensor pixel `(u, v)` samples the image at
/// `roi.to_image(u / size, v / size)` bilinearly; the sample is rounded to 8 bits before the range
/// is applied, as MediaPipe's OpenCV crop does.
pub fn crop(
    image: &RgbImage,
    roi: &Roi,
    size: usize,
    range: (f32, f32),
    border: Border,
) -> Vec<f32> {
    let mut out = Vec::with_capacity(size * size * 3);
    let scale = (range.1 - range.0) / 255.0;
    let (s, c) = roi.rotation.sin_cos();
    let n = size as f32;
    for v in 0..size {
        for u in 0..size {
            let a = (u as f32 / n - 0.5) * roi.width;
            let b = (v as f32 / n - 0.5) * roi.height;
            let x = roi.cx + c * a - s * b;
            let y = roi.cy + s * a + c * b;
            let px = bilinear(image, x, y, border);
            for ch in px {
                out.push(ch.round().clamp(0.0, 255.0) * scale + range.0);
            }
        }
    }
    out
}

/// Bilinear RGB sample at `(x, y)`, pixels, with the given border.
fn bilinear(image: &RgbImage, x: f32, y: f32, border: Border) -> [f32; 3] {
    let (w, h) = (image.width() as i64, image.height() as i64);
    let (x0, y0) = (x.floor(), y.floor());
    let (ax, ay) = (x - x0, y - y0);
    let (xi, yi) = (x0 as i64, y0 as i64);
    let pixel = |i: i64, j: i64| -> [f32; 3] {
        let inside = (0..w).contains(&i) && (0..h).contains(&j);
        if !inside && border == Border::Zero {
            return [0.0; 3];
        }
        let (i, j) = (i.clamp(0, w - 1) as u32, j.clamp(0, h - 1) as u32);
        let p = image.get_pixel(i, j).0;
        [f32::from(p[0]), f32::from(p[1]), f32::from(p[2])]
    };
    let (p00, p10, p01, p11) = (
        pixel(xi, yi),
        pixel(xi + 1, yi),
        pixel(xi, yi + 1),
        pixel(xi + 1, yi + 1),
    );
    let mut out = [0.0; 3];
    for k in 0..3 {
        let top = p00[k] * (1.0 - ax) + p10[k] * ax;
        let bottom = p01[k] * (1.0 - ax) + p11[k] * ax;
        out[k] = top * (1.0 - ay) + bottom * ay;
    }
    out
}

/// Sigmoid, `1 / (1 + e^−x)`.
pub fn sigmoid(x: f32) -> f32 {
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
    fn angles_wrap_to_one_turn() {
        use std::f32::consts::PI;
        assert!((normalize_radians(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-5);
        assert!((normalize_radians(-PI / 4.0) + PI / 4.0).abs() < 1e-6);
    }
}
