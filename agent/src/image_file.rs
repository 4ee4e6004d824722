//! Image files on disk (JPEG or PNG, told apart by their magic bytes) as focus-metric input.

use std::path::{Path, PathBuf};

use bloodscan_focus::{FocusError, GreyImage, Metric};
use thiserror::Error;

/// JPEG quality of OpenFlexure's preview stream, used to give PNG files a `jpeg-size`.
pub const STREAM_JPEG_QUALITY: u8 = 75;

/// Why an image file could not be scored.
#[derive(Debug, Error)]
pub enum ImageFileError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Neither JPEG nor PNG.
    #[error("{path}: not a JPEG or PNG file")]
    UnknownFormat {
        /// The file.
        path: PathBuf,
    },
    /// A PNG that does not decode.
    #[error("{path}: cannot decode PNG: {message}")]
    Png {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// Re-encoding a PNG as JPEG (for `jpeg-size`) failed.
    #[error("{path}: cannot encode JPEG: {message}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// The metric rejected the image.
    #[error("{path}: {source}")]
    Focus {
        /// The file.
        path: PathBuf,
        /// The focus error.
        source: FocusError,
    },
}

/// Decoded pixels of a PNG: grey or RGB, 8 bits per channel.
#[derive(Debug, Clone)]
pub struct Pixels8 {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// 1 (grey) or 3 (RGB).
    pub channels: usize,
    /// Row-major interleaved samples.
    pub data: Vec<u8>,
}

/// An image file's content, kept in the form each metric needs.
#[derive(Debug, Clone)]
pub enum ImageFile {
    /// JPEG bytes exactly as stored: their length is the `jpeg-size` metric.
    Jpeg(Vec<u8>),
    /// A decoded PNG.
    Png(Pixels8),
}

impl ImageFile {
    /// Reads and identifies a file.
    pub fn open(path: &Path) -> Result<Self, ImageFileError> {
        let bytes = std::fs::read(path).map_err(|source| ImageFileError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            Ok(ImageFile::Jpeg(bytes))
        } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            decode_png(&bytes)
                .map(ImageFile::Png)
                .map_err(|message| ImageFileError::Png {
                    path: path.to_path_buf(),
                    message,
                })
        } else {
            Err(ImageFileError::UnknownFormat {
                path: path.to_path_buf(),
            })
        }
    }

    /// Scores the image with `metric` after `bin × bin` binning (ignored by `jpeg-size`).
    ///
    /// A PNG's `jpeg-size` is the length of its encoding at the stream's quality (75, 4:2:0).
    pub fn score(&self, metric: Metric, bin: usize, path: &Path) -> Result<f64, ImageFileError> {
        let focus = |source| ImageFileError::Focus {
            path: path.to_path_buf(),
            source,
        };
        match self {
            ImageFile::Jpeg(bytes) => metric.score_jpeg(bytes, bin).map_err(focus),
            ImageFile::Png(px) if metric == Metric::JpegSize => encode_jpeg(px)
                .map(|jpeg| jpeg.len() as f64)
                .map_err(|message| ImageFileError::Encode {
                    path: path.to_path_buf(),
                    message,
                }),
            ImageFile::Png(px) => {
                let grey = if px.channels == 3 {
                    GreyImage::from_rgb8(px.width, px.height, &px.data)
                } else {
                    GreyImage::from_grey8(px.width, px.height, &px.data)
                };
                grey.and_then(|g| g.binned(bin))
                    .and_then(|g| metric.score(&g))
                    .map_err(focus)
            }
        }
    }
}

fn decode_png(bytes: &[u8]) -> Result<Pixels8, String> {
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder.read_info().map_err(|e| e.to_string())?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| "image too large".to_string())?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    buf.truncate(info.buffer_size());
    let (width, height) = (info.width as usize, info.height as usize);
    let (channels, data) = match info.color_type {
        png::ColorType::Grayscale => (1, buf),
        png::ColorType::GrayscaleAlpha => (1, buf.chunks_exact(2).map(|p| p[0]).collect()),
        png::ColorType::Rgb => (3, buf),
        png::ColorType::Rgba => (
            3,
            buf.chunks_exact(4)
                .flat_map(|p| [p[0], p[1], p[2]])
                .collect(),
        ),
        png::ColorType::Indexed => return Err("indexed colour was not expanded".into()),
    };
    Ok(Pixels8 {
        width,
        height,
        channels,
        data,
    })
}

fn encode_jpeg(px: &Pixels8) -> Result<Vec<u8>, String> {
    let (w, h) = (
        u16::try_from(px.width).map_err(|_| "wider than 65535 pixels".to_string())?,
        u16::try_from(px.height).map_err(|_| "taller than 65535 pixels".to_string())?,
    );
    let mut out = Vec::new();
    let mut encoder = jpeg_encoder::Encoder::new(&mut out, STREAM_JPEG_QUALITY);
    encoder.set_sampling_factor(jpeg_encoder::SamplingFactor::R_4_2_0);
    let colour = if px.channels == 3 {
        jpeg_encoder::ColorType::Rgb
    } else {
        jpeg_encoder::ColorType::Luma
    };
    encoder
        .encode(&px.data, w, h, colour)
        .map_err(|e| e.to_string())?;
    Ok(out)
}
