//! What a stored image must be: a JPEG whose frame fits the largest camera, judged from its
//! headers alone. A 633-byte file can claim 16384 × 16384 pixels; decoding it would take 800 MB,
//! so nothing is decoded before its dimensions are known to fit (on arrival and again before a
//! thumbnail is made).

use zune_jpeg::JpegDecoder;
use zune_jpeg::zune_core::bytestream::ZCursor;

/// How much of a file its headers (EXIF included, at most 64 KiB a segment) may take.
pub const HEADER_BYTES: usize = 256 * 1024;

/// The largest frame accepted, pixels: the Raspberry Pi camera v2's full resolution by default.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageLimits {
    /// Widest, pixels.
    pub max_width: usize,
    /// Tallest, pixels.
    pub max_height: usize,
}

impl Default for ImageLimits {
    fn default() -> Self {
        Self {
            max_width: 3280,
            max_height: 2464,
        }
    }
}

impl ImageLimits {
    fn fits(&self, (w, h): (usize, usize)) -> bool {
        (w <= self.max_width && h <= self.max_height)
            || (h <= self.max_width && w <= self.max_height)
    }
}

/// Why an image was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum JpegError {
    /// Not a JPEG we can read the frame header of.
    #[error("not a JPEG: {0}")]
    NotJpeg(String),
    /// A frame larger than any camera's.
    #[error("a {width} × {height} frame; at most {max_width} × {max_height} is accepted")]
    TooLarge {
        /// Claimed width.
        width: usize,
        /// Claimed height.
        height: usize,
        /// The limit's width.
        max_width: usize,
        /// The limit's height.
        max_height: usize,
    },
}

/// The frame's width and height from the first [`HEADER_BYTES`] of a file, whatever its size.
pub fn dimensions(head: &[u8]) -> Result<(usize, usize), JpegError> {
    let head = &head[..head.len().min(HEADER_BYTES)];
    if !head.starts_with(&[0xFF, 0xD8]) {
        return Err(JpegError::NotJpeg("no start-of-image marker".into()));
    }
    let mut decoder = JpegDecoder::new(ZCursor::new(head));
    decoder
        .decode_headers()
        .map_err(|e| JpegError::NotJpeg(e.to_string()))?;
    let (width, height) = decoder
        .dimensions()
        .ok_or_else(|| JpegError::NotJpeg("no frame header".into()))?;
    if width == 0 || height == 0 {
        return Err(JpegError::NotJpeg(format!("a {width} × {height} frame")));
    }
    Ok((width, height))
}

/// The frame's width and height from the first [`HEADER_BYTES`] of a file, if it fits `limits`.
pub fn check(head: &[u8], limits: ImageLimits) -> Result<(usize, usize), JpegError> {
    // Read without the limit, so a frame too large is named as such.
    let (width, height) = dimensions(head)?;
    if !limits.fits((width, height)) {
        return Err(JpegError::TooLarge {
            width,
            height,
            max_width: limits.max_width,
            max_height: limits.max_height,
        });
    }
    Ok((width, height))
}

/// Decodes a stored JPEG to RGB (3 bytes a pixel, row-major) as (width, height, pixels), once
/// its frame is known to fit `limits`; a frame beyond them is refused before any pixel is decoded.
pub fn decode_rgb(jpeg: &[u8], limits: ImageLimits) -> Result<(usize, usize, Vec<u8>), String> {
    use zune_jpeg::zune_core::{colorspace::ColorSpace, options::DecoderOptions};
    check(jpeg, limits).map_err(|e| e.to_string())?;
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = JpegDecoder::new_with_options(ZCursor::new(jpeg), options);
    let rgb = decoder.decode().map_err(|e| e.to_string())?;
    let (w, h) = decoder.dimensions().ok_or("no frame header")?;
    if w == 0 || h == 0 || rgb.len() < w * h * 3 {
        return Err(format!("{w}x{h} with {} bytes", rgb.len()));
    }
    Ok((w, h, rgb))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg(w: u16, h: u16) -> Vec<u8> {
        let mut out = Vec::new();
        let pixels = vec![128u8; usize::from(w) * usize::from(h)];
        jpeg_encoder::Encoder::new(&mut out, 80)
            .encode(&pixels, w, h, jpeg_encoder::ColorType::Luma)
            .unwrap();
        out
    }

    /// A valid JPEG whose frame header is rewritten to claim `w` × `h`.
    fn claiming(w: u16, h: u16) -> Vec<u8> {
        let mut bytes = jpeg(8, 8);
        let sof = bytes.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
        bytes[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
        bytes[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
        bytes
    }

    #[test]
    fn a_camera_frame_passes_and_a_claimed_bomb_does_not() {
        let limits = ImageLimits::default();
        assert_eq!(check(&jpeg(64, 48), limits), Ok((64, 48)));
        assert_eq!(check(&claiming(3280, 2464), limits), Ok((3280, 2464)));
        assert_eq!(check(&claiming(2464, 3280), limits), Ok((2464, 3280)));
        let bomb = claiming(16384, 16384);
        assert!(bomb.len() < 1000);
        assert!(matches!(
            check(&bomb, limits),
            Err(JpegError::TooLarge { width: 16384, .. })
        ));
    }

    #[test]
    fn what_is_no_jpeg_is_named_so() {
        let limits = ImageLimits::default();
        assert!(matches!(
            check(b"GIF89a", limits),
            Err(JpegError::NotJpeg(_))
        ));
        assert!(matches!(
            check(&[0xFF, 0xD8, 0xFF, 0xD9], limits),
            Err(JpegError::NotJpeg(_))
        ));
    }
}
