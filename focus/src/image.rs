//! The grey image that every pixel metric consumes.

use crate::error::{FocusError, Result};

/// A single-channel image of `f32` intensities, row-major, in the 0–255 scale of its 8-bit source.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    width: usize,
    height: usize,
    pixels: Vec<f32>,
}

impl GreyImage {
    /// Wraps a row-major buffer of `width × height` finite intensities.
    pub fn new(width: usize, height: usize, pixels: Vec<f32>) -> Result<Self> {
        check_dims(width, height, 1, pixels.len())?;
        if let Some(index) = pixels.iter().position(|p| !p.is_finite()) {
            return Err(FocusError::NonFinitePixel { index });
        }
        Ok(Self {
            width,
            height,
            pixels,
        })
    }

    /// Converts interleaved RGB8 to grey as the mean of the three channels, as OpenFlexure does.
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Result<Self> {
        check_dims(width, height, 3, rgb.len())?;
        // Fixed-size pixels (not `chunks_exact`) let LLVM de-interleave with vector shuffles.
        let (rgb_pixels, _) = rgb.as_chunks::<3>();
        let pixels = rgb_pixels
            .iter()
            .map(|&[r, g, b]| f32::from(u16::from(r) + u16::from(g) + u16::from(b)) / 3.0)
            .collect();
        Ok(Self {
            width,
            height,
            pixels,
        })
    }

    /// Wraps 8-bit luminance values.
    pub fn from_grey8(width: usize, height: usize, grey: &[u8]) -> Result<Self> {
        check_dims(width, height, 1, grey.len())?;
        Ok(Self {
            width,
            height,
            pixels: grey.iter().map(|&g| f32::from(g)).collect(),
        })
    }

    /// Decodes JPEG bytes (colour or greyscale) and converts colour to the mean of R, G and B.
    pub fn from_jpeg(bytes: &[u8]) -> Result<Self> {
        let (width, height, rgb) = decode_rgb8(bytes)?;
        Self::from_rgb8(width, height, &rgb)
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Number of pixels.
    pub fn len(&self) -> usize {
        self.pixels.len()
    }

    /// Always false: a `GreyImage` holds at least one pixel.
    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    /// All pixels, row-major.
    pub fn pixels(&self) -> &[f32] {
        &self.pixels
    }

    /// Row `y` (panics if `y >= height`, an internal invariant of callers that iterate rows).
    pub fn row(&self, y: usize) -> &[f32] {
        &self.pixels[y * self.width..(y + 1) * self.width]
    }

    /// Means over `k × k` blocks; a partial block at the right or bottom edge is dropped.
    pub fn binned(&self, k: usize) -> Result<Self> {
        if k == 0 {
            return Err(FocusError::BadBinning(k));
        }
        if k == 1 {
            return Ok(self.clone());
        }
        let (w, h) = (self.width / k, self.height / k);
        if w == 0 || h == 0 {
            return Err(FocusError::ImageTooSmall {
                what: "binning",
                min_width: k,
                min_height: k,
                width: self.width,
                height: self.height,
            });
        }
        let mut pixels = vec![0.0f32; w * h];
        let scale = 1.0 / (k * k) as f32;
        for (by, out_row) in pixels.chunks_exact_mut(w).enumerate() {
            // Sum k source rows column-wise first so the inner loop is contiguous.
            let mut col_sums = vec![0.0f32; w * k];
            for y in by * k..(by + 1) * k {
                let src = &self.row(y)[..w * k];
                for (acc, &v) in col_sums.iter_mut().zip(src) {
                    *acc += v;
                }
            }
            for (out, block) in out_row.iter_mut().zip(col_sums.chunks_exact(k)) {
                *out = block.iter().sum::<f32>() * scale;
            }
        }
        Ok(Self {
            width: w,
            height: h,
            pixels,
        })
    }
}

/// Decodes JPEG bytes (colour or greyscale) to interleaved RGB8: (width, height, pixels).
pub fn decode_rgb8(bytes: &[u8]) -> Result<(usize, usize, Vec<u8>)> {
    use zune_jpeg::zune_core::{
        bytestream::ZCursor, colorspace::ColorSpace, options::DecoderOptions,
    };
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    let rgb = decoder
        .decode()
        // The decoder's messages may span lines; ours are one line.
        .map_err(|e| {
            FocusError::JpegDecode(
                e.to_string()
                    .split_whitespace()
                    .collect::<Vec<_>>()
                    .join(" "),
            )
        })?;
    let (width, height) = decoder
        .dimensions()
        .ok_or_else(|| FocusError::JpegDecode("no frame header".into()))?;
    Ok((width, height, rgb))
}

pub(crate) fn check_dims(
    width: usize,
    height: usize,
    channels: usize,
    actual: usize,
) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(FocusError::EmptyImage { width, height });
    }
    let expected = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels))
        .ok_or(FocusError::BufferLength {
            width,
            height,
            channels,
            expected: usize::MAX,
            actual,
        })?;
    if expected != actual {
        return Err(FocusError::BufferLength {
            width,
            height,
            channels,
            expected,
            actual,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb_is_mean_of_channels() {
        let img = GreyImage::from_rgb8(2, 1, &[30, 60, 90, 255, 0, 0]).unwrap();
        assert_eq!(img.pixels(), &[60.0, 85.0]);
    }

    #[test]
    fn bad_buffers_are_typed_errors() {
        assert!(matches!(
            GreyImage::from_rgb8(2, 2, &[0; 11]),
            Err(FocusError::BufferLength {
                expected: 12,
                actual: 11,
                ..
            })
        ));
        assert!(matches!(
            GreyImage::from_grey8(0, 5, &[]),
            Err(FocusError::EmptyImage { .. })
        ));
        assert!(matches!(
            GreyImage::new(1, 2, vec![1.0, f32::NAN]),
            Err(FocusError::NonFinitePixel { index: 1 })
        ));
        assert!(matches!(
            GreyImage::from_jpeg(b"not a jpeg"),
            Err(FocusError::JpegDecode(_))
        ));
    }

    #[test]
    fn binning_averages_blocks_and_drops_partial_edges() {
        let img = GreyImage::new(5, 3, (0..15).map(|v| v as f32).collect()).unwrap();
        let b = img.binned(2).unwrap();
        assert_eq!((b.width(), b.height()), (2, 1));
        assert_eq!(
            b.pixels(),
            &[(0.0 + 1.0 + 5.0 + 6.0) / 4.0, (2.0 + 3.0 + 7.0 + 8.0) / 4.0]
        );
        assert!(matches!(img.binned(0), Err(FocusError::BadBinning(0))));
        assert!(matches!(
            img.binned(4),
            Err(FocusError::ImageTooSmall { .. })
        ));
    }
}
