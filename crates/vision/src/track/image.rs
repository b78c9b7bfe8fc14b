//! Grey images and decoding.

/// A grey image, row-major, intensities in 8-bit units (0–255).
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `width × height` intensities, row by row from the top.
    pub data: Vec<f32>,
}

impl GrayImage {
    /// A `width × height` image from a function of the pixel centre `(x, y)`.
    pub fn from_fn(width: usize, height: usize, f: impl Fn(f64, f64) -> f64) -> GrayImage {
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x as f64, y as f64) as f32);
            }
        }
        GrayImage {
            width,
            height,
            data,
        }
    }

    /// Grey version of an 8-bit RGB image (BT.601: `0.299R + 0.587G + 0.114B`).
    pub fn from_rgb(img: &::image::RgbImage) -> GrayImage {
        GrayImage {
            width: img.width() as usize,
            height: img.height() as usize,
            data: img
                .pixels()
                .map(|p| {
                    0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2])
                })
                .collect(),
        }
    }

    /// Intensity at integer `(x, y)` with reflect-101 borders.
    #[inline]
    pub(crate) fn at_reflect(&self, x: isize, y: isize) -> f32 {
        let rx = reflect101(x, self.width);
        let ry = reflect101(y, self.height);
        self.data[ry * self.width + rx]
    }

    /// Bilinear sample at `(x, y)` with reflect-101 borders.
    #[inline]
    pub(crate) fn bilinear(&self, x: f64, y: f64) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (ax, ay) = ((x - x0) as f32, (y - y0) as f32);
        let (xi, yi) = (x0 as isize, y0 as isize);
        if xi >= 0 && yi >= 0 && (xi as usize) + 1 < self.width && (yi as usize) + 1 < self.height {
            let i = yi as usize * self.width + xi as usize;
            let d = &self.data;
            let top = d[i] * (1.0 - ax) + d[i + 1] * ax;
            let bot = d[i + self.width] * (1.0 - ax) + d[i + self.width + 1] * ax;
            return top * (1.0 - ay) + bot * ay;
        }
        let p = |dx, dy| self.at_reflect(xi + dx, yi + dy);
        (p(0, 0) * (1.0 - ax) + p(1, 0) * ax) * (1.0 - ay)
            + (p(0, 1) * (1.0 - ax) + p(1, 1) * ax) * ay
    }
}

/// Reflect-101 (`…2 1 | 0 1 2 … n−1 | n−2 …`), as OpenCV's `BORDER_REFLECT_101`.
#[inline]
pub(super) fn reflect101(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let period = 2 * (n - 1);
    let mut i = i.rem_euclid(period);
    if i >= n {
        i = period - i;
    }
    i as usize
}

/// Why an image could not be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// Corrupt, truncated or unsupported bytes.
    #[error("the image could not be decoded: {0}")]
    Corrupt(String),
    /// Larger than the caller allows.
    #[error("the image is {width}×{height} pixels, more than the limit of {limit} pixels")]
    TooLarge {
        /// width
        width: u32,
        /// height
        height: u32,
        /// pixel limit
        limit: u64,
    },
}

/// Reads the header, refuses an image over `max_pixels` before its pixels are allocated, then
/// decodes it (PNG or JPEG, any colour type).
fn decode_checked(bytes: &[u8], max_pixels: u64) -> Result<::image::DynamicImage, DecodeError> {
    use ::image::ImageReader;
    let reader = || {
        ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| DecodeError::Corrupt(e.to_string()))
    };
    if let Some(why) = jpeg_truncated(bytes) {
        return Err(DecodeError::Corrupt(why));
    }
    let (w, h) = reader()?
        .into_dimensions()
        .map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    if u64::from(w) * u64::from(h) > max_pixels {
        return Err(DecodeError::TooLarge {
            width: w,
            height: h,
            limit: max_pixels,
        });
    }
    reader()?
        .decode()
        .map_err(|e| DecodeError::Corrupt(e.to_string()))
}

/// Why a JPEG is cut short, if it is: its last scan (the last `FF DA` marker) has no end-of-image
/// marker (`FF D9`) after it. The decoder would fill the missing rows with grey and answer a
/// picture that was never sent. (A thumbnail's markers sit in an APP segment before the image's
/// own scan, so they do not count.)
fn jpeg_truncated(bytes: &[u8]) -> Option<String> {
    if !bytes.starts_with(&[0xFF, 0xD8]) {
        return None;
    }
    let last = |m: u8| bytes.windows(2).rposition(|w| w == [0xFF, m]);
    match (last(0xDA), last(0xD9)) {
        (Some(scan), Some(end)) if end > scan => None,
        (None, _) => Some(format!(
            "the JPEG is truncated or holds no image: no start-of-scan marker in its {} bytes",
            bytes.len()
        )),
        _ => Some(format!(
            "the JPEG is truncated: its {} bytes end before the end-of-image marker (FF D9)",
            bytes.len()
        )),
    }
}

/// Decodes PNG or JPEG (any colour type) to grey with the BT.601 weights
/// `Y = 0.299R + 0.587G + 0.114B`. The header is read first, so an image
/// over `max_pixels` is refused before its pixels are allocated.
///
/// # Errors
/// [`DecodeError`].
pub fn decode(bytes: &[u8], max_pixels: u64) -> Result<GrayImage, DecodeError> {
    let img = decode_checked(bytes, max_pixels)?;
    let rgb = img.to_rgb32f();
    let data = rgb
        .pixels()
        .map(|p| 255.0 * (0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]))
        .collect();
    Ok(GrayImage {
        width: rgb.width() as usize,
        height: rgb.height() as usize,
        data,
    })
}

/// Decodes PNG or JPEG to 8-bit RGB, as the face models take it: grey images are spread to three
/// channels, 16-bit ones rounded to 8 bits, alpha dropped, CMYK JPEGs converted by the decoder. The
/// header is read first, as in [`decode`].
///
/// # Errors
/// [`DecodeError`].
pub fn decode_rgb(bytes: &[u8], max_pixels: u64) -> Result<::image::RgbImage, DecodeError> {
    Ok(decode_checked(bytes, max_pixels)?.to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflect_101_matches_opencv() {
        let got: Vec<usize> = (-3..8).map(|i| reflect101(i, 5)).collect();
        assert_eq!(got, vec![3, 2, 1, 0, 1, 2, 3, 4, 3, 2, 1]);
    }

    #[test]
    fn corrupt_and_truncated_images_are_refused() {
        assert!(matches!(
            decode(b"not an image", 1 << 24),
            Err(DecodeError::Corrupt(_))
        ));
        let img = ::image::RgbImage::from_fn(8, 8, |x, y| {
            ::image::Rgb([(x * 30) as u8, (y * 30) as u8, 7])
        });
        let mut png = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut png),
            ::image::ImageFormat::Png,
        )
        .unwrap();
        let g = decode(&png, 1 << 24).unwrap();
        assert_eq!((g.width, g.height), (8, 8));
        assert!((g.data[9] - (0.299 * 30.0 + 0.587 * 30.0 + 0.114 * 7.0)).abs() < 0.01);
        assert!(matches!(
            decode(&png[..png.len() / 2], 1 << 24),
            Err(DecodeError::Corrupt(_))
        ));
        assert!(matches!(
            decode(&png, 10),
            Err(DecodeError::TooLarge { .. })
        ));
        let mut jpeg = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut jpeg),
            ::image::ImageFormat::Jpeg,
        )
        .unwrap();
        assert!(decode(&jpeg, 1 << 24).is_ok());
        for cut in [jpeg.len() - 2, jpeg.len() * 2 / 3] {
            match decode(&jpeg[..cut], 1 << 24) {
                Err(DecodeError::Corrupt(why)) => assert!(why.contains("truncated"), "{why}"),
                other => panic!("{cut} of {} bytes: {other:?}", jpeg.len()),
            }
        }
    }
}
