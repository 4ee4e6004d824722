//! Thumbnails of stored images for the mosaic and stack views: decoded, box-filtered to at most
//! [`THUMB_WIDTH`] pixels wide, re-encoded, and cached on disk beside the blobs (a thumbnail
//! is a pure function of its image, so the cache never goes stale).

use std::path::{Path, PathBuf};

use super::{Review, ReviewError};
use crate::jpeg::ImageLimits;

/// Widest thumbnail, pixels.
pub const THUMB_WIDTH: usize = 256;
const QUALITY: u8 = 80;

/// Why a thumbnail could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ThumbError {
    /// The stored bytes are not a JPEG we can read.
    #[error("decoding: {0}")]
    Decode(String),
    /// Encoding the thumbnail.
    #[error("encoding: {0}")]
    Encode(String),
    /// Reading the image from the blob store.
    #[error("reading the image: {0}")]
    Read(String),
    /// The worker thread failed.
    #[error("thumbnail worker: {0}")]
    Worker(String),
    /// No room in the derived-work budget now.
    #[error(transparent)]
    Busy(super::derived::Busy),
}

/// A JPEG thumbnail of `jpeg`, at most [`THUMB_WIDTH`] wide (smaller images are only re-encoded);
/// a frame beyond `limits` is refused before any pixel is decoded.
pub fn thumbnail(jpeg: &[u8], limits: ImageLimits) -> Result<Vec<u8>, ThumbError> {
    // Images stored before arrival checks existed meet the same limit here, before decoding.
    let (w, h, rgb) = crate::jpeg::decode_rgb(jpeg, limits).map_err(ThumbError::Decode)?;
    // An integer box filter: every output pixel averages k × k inputs, so no aliasing.
    let k = w.div_ceil(THUMB_WIDTH).max(1);
    let (tw, th) = ((w / k).max(1), (h / k).max(1));
    let mut out = vec![0u8; tw * th * 3];
    let norm = (k * k) as u32;
    for ty in 0..th {
        for tx in 0..tw {
            let mut acc = [0u32; 3];
            for y in ty * k..(ty * k + k).min(h) {
                let row = &rgb[(y * w + tx * k) * 3..(y * w + (tx * k + k).min(w)) * 3];
                for px in row.chunks_exact(3) {
                    acc[0] += u32::from(px[0]);
                    acc[1] += u32::from(px[1]);
                    acc[2] += u32::from(px[2]);
                }
            }
            let o = (ty * tw + tx) * 3;
            for c in 0..3 {
                out[o + c] = ((acc[c] + norm / 2) / norm).min(255) as u8;
            }
        }
    }
    let mut encoded = Vec::new();
    let encoder = jpeg_encoder::Encoder::new(&mut encoded, QUALITY);
    let (tw16, th16) = (
        u16::try_from(tw).map_err(|e| ThumbError::Encode(e.to_string()))?,
        u16::try_from(th).map_err(|e| ThumbError::Encode(e.to_string()))?,
    );
    encoder
        .encode(&out, tw16, th16, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| ThumbError::Encode(e.to_string()))?;
    Ok(encoded)
}

fn cache_path(cache_dir: &Path, sha256: &str) -> PathBuf {
    cache_dir
        .join("thumbs")
        .join(&sha256[..2])
        .join(format!("{sha256}.jpg"))
}

/// A stored image's thumbnail, made now.
async fn make(review: &Review, sha256: &str) -> Result<Vec<u8>, ThumbError> {
    let jpeg = review
        .blobs
        .read(sha256)
        .await
        .map_err(|e| ThumbError::Read(format!("blob {sha256}: {e}")))?;
    let limits = review.image_limits;
    // The whole still is decoded: admitted for its pixels first, so a page of first-time
    // thumbnails of full-size stills queues instead of piling up memory.
    let (w, h) = crate::jpeg::dimensions(&jpeg).map_err(|e| ThumbError::Decode(e.to_string()))?;
    let estimate = jpeg.len() as u64 + super::derived::decode_bytes(w, h);
    let _admitted = review
        .derived
        .admit("thumbnails", estimate)
        .await
        .map_err(ThumbError::Busy)?;
    tokio::task::spawn_blocking(move || thumbnail(&jpeg, limits))
        .await
        .map_err(|e| ThumbError::Worker(e.to_string()))?
}

impl Review {
    /// The thumbnail of a stored image, from the cache or made (and cached) now.
    pub async fn thumbnail(&self, sha256: &str) -> Result<Vec<u8>, ReviewError> {
        cached(self, sha256).await.map_err(|e| match e {
            ThumbError::Busy(busy) => ReviewError::Busy(busy),
            e => super::internal(format_args!("thumbnail of {sha256}"), e),
        })
    }
}

/// The thumbnail of a stored image, from the cache or made (and cached) now: the bucket's shared
/// cache when the images are in one, else the local cache directory.
async fn cached(review: &Review, sha256: &str) -> Result<Vec<u8>, ThumbError> {
    if let Some(cache) = &review.shared {
        let name = format!("thumbs/{}/{sha256}.jpg", &sha256[..2]);
        // A failing cache costs a decode, not the page.
        if let Some(bytes) = cache.lookup(&name).await {
            return Ok(bytes);
        }
        let thumb = make(review, sha256).await?;
        if let Err(e) = cache.put(&name, thumb.clone()).await {
            tracing::warn!(error = %e, sha256, "caching a thumbnail");
        }
        return Ok(thumb);
    }
    let path = cache_path(&review.cache_dir, sha256);
    if let Ok(bytes) = tokio::fs::read(&path).await {
        return Ok(bytes);
    }
    let thumb = make(review, sha256).await?;
    let written = thumb.clone();
    tokio::task::spawn_blocking(move || {
        // Temp file then rename: two requests racing both write whole files.
        if let Some(dir) = path.parent() {
            let tmp = dir.join(format!(".{}.tmp", Review::temp_suffix()));
            let done = std::fs::create_dir_all(dir)
                .and_then(|()| std::fs::write(&tmp, &written))
                .and_then(|()| std::fs::rename(&tmp, &path));
            if let Err(e) = done {
                let _ = std::fs::remove_file(&tmp);
                tracing::warn!(error = %e, path = %path.display(), "caching a thumbnail");
            }
        }
    })
    .await
    .map_err(|e| ThumbError::Worker(e.to_string()))?;
    Ok(thumb)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg(w: u16, h: u16) -> Vec<u8> {
        let mut rgb = Vec::new();
        for y in 0..h {
            for x in 0..w {
                rgb.extend_from_slice(&[(x % 256) as u8, (y % 256) as u8, 128]);
            }
        }
        let mut out = Vec::new();
        jpeg_encoder::Encoder::new(&mut out, 90)
            .encode(&rgb, w, h, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        out
    }

    fn size_of(jpeg: &[u8]) -> (usize, usize) {
        use zune_jpeg::zune_core::bytestream::ZCursor;
        let mut d = zune_jpeg::JpegDecoder::new(ZCursor::new(jpeg));
        d.decode_headers().unwrap();
        d.dimensions().unwrap()
    }

    #[test]
    fn thumbnails_are_at_most_256_wide_and_keep_the_aspect() {
        let t = thumbnail(&jpeg(832, 624), ImageLimits::default()).unwrap();
        assert_eq!(size_of(&t), (208, 156));
        let small = thumbnail(&jpeg(100, 60), ImageLimits::default()).unwrap();
        assert_eq!(size_of(&small), (100, 60));
    }

    #[test]
    fn garbage_is_a_typed_error() {
        assert!(matches!(
            thumbnail(b"not a jpeg", ImageLimits::default()),
            Err(ThumbError::Decode(_))
        ));
    }
}
