//! The placed fields blended into one image and cut into a Deep Zoom pyramid: level `L` (the
//! full image, `L = ⌈log₂ max(w, h)⌉`) down to level 0 (one pixel), each halved from the one
//! above, in tiles of [`TILE_PX`] with [`OVERLAP_PX`] of overlap, as JPEG.

use rayon::prelude::*;

use super::stitch::Field;

/// Deep Zoom tile size, pixels (254 + 2 × 1 overlap = 256 on the wire).
pub const TILE_PX: usize = 254;
/// Deep Zoom tile overlap, pixels.
pub const OVERLAP_PX: usize = 1;
/// JPEG quality of the tiles.
const QUALITY: u8 = 85;
/// Rows blended at a time (the running sums cost 16 bytes a pixel).
const BAND_ROWS: usize = 256;

/// An RGB image, row-major.
#[derive(Debug, Clone)]
pub struct Rgb {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// 3 bytes a pixel.
    pub data: Vec<u8>,
}

impl Rgb {
    /// Half the size (rounded up), each pixel the mean of the 2 × 2 it covers.
    pub fn halved(&self) -> Rgb {
        let (w, h) = (
            self.width.div_ceil(2).max(1),
            self.height.div_ceil(2).max(1),
        );
        let mut data = vec![0u8; w * h * 3];
        data.par_chunks_mut(w * 3).enumerate().for_each(|(y, row)| {
            for x in 0..w {
                for c in 0..3 {
                    let mut sum = 0u32;
                    let mut n = 0u32;
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let (sx, sy) = (2 * x + dx, 2 * y + dy);
                        if sx < self.width && sy < self.height {
                            sum += u32::from(self.data[(sy * self.width + sx) * 3 + c]);
                            n += 1;
                        }
                    }
                    row[x * 3 + c] = ((sum + n / 2) / n.max(1)) as u8;
                }
            }
        });
        Rgb {
            width: w,
            height: h,
            data,
        }
    }
}

/// Blends `fields` at `corners` (slide pixels; the smallest becomes 0) into one image. Each
/// field's weight falls linearly to its edges, so seams fade instead of stepping. Returns the
/// image and the corners moved to its origin.
pub fn compose(fields: &[Field], corners: &[[f64; 2]]) -> (Rgb, Vec<[f64; 2]>) {
    let x0 = corners.iter().map(|c| c[0]).fold(f64::INFINITY, f64::min);
    let y0 = corners.iter().map(|c| c[1]).fold(f64::INFINITY, f64::min);
    let at: Vec<[f64; 2]> = corners.iter().map(|c| [c[0] - x0, c[1] - y0]).collect();
    let origin: Vec<[i64; 2]> = at
        .iter()
        .map(|c| [c[0].round() as i64, c[1].round() as i64])
        .collect();
    let width = fields
        .iter()
        .zip(&origin)
        .map(|(f, o)| o[0] as usize + f.width)
        .max()
        .unwrap_or(1);
    let height = fields
        .iter()
        .zip(&origin)
        .map(|(f, o)| o[1] as usize + f.height)
        .max()
        .unwrap_or(1);
    let mut data = vec![0u8; width * height * 3];
    data.par_chunks_mut(BAND_ROWS * width * 3)
        .enumerate()
        .for_each(|(band, out)| {
            let top = band * BAND_ROWS;
            let rows = out.len() / (width * 3);
            let mut sum = vec![0f32; rows * width * 3];
            let mut weight = vec![0f32; rows * width];
            for (f, o) in fields.iter().zip(&origin) {
                let (fx, fy) = (o[0] as usize, o[1] as usize);
                let (from, to) = (top.max(fy), (top + rows).min(fy + f.height));
                for y in from..to {
                    let v = y - fy;
                    let wy = (v.min(f.height - 1 - v) + 1) as f32;
                    let src = &f.rgb[v * f.width * 3..(v + 1) * f.width * 3];
                    let row = (y - top) * width;
                    for u in 0..f.width {
                        let wgt = wy.min((u.min(f.width - 1 - u) + 1) as f32);
                        let i = row + fx + u;
                        weight[i] += wgt;
                        for c in 0..3 {
                            sum[i * 3 + c] += wgt * f32::from(src[u * 3 + c]);
                        }
                    }
                }
            }
            for (i, w) in weight.iter().enumerate() {
                if *w > 0.0 {
                    for c in 0..3 {
                        out[i * 3 + c] = (sum[i * 3 + c] / w).round().clamp(0.0, 255.0) as u8;
                    }
                }
            }
        });
    (
        Rgb {
            width,
            height,
            data,
        },
        at,
    )
}

/// The deepest level of an image `width` × `height`.
pub fn max_level(width: usize, height: usize) -> u32 {
    let side = width.max(height).max(1);
    usize::BITS - (side - 1).leading_zeros()
}

/// The Deep Zoom descriptor of an image `width` × `height`.
pub fn dzi_xml(width: usize, height: usize) -> String {
    format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<Image xmlns=\"http://schemas.microsoft.com/deepzoom/2008\" TileSize=\"{TILE_PX}\" Overlap=\"{OVERLAP_PX}\" Format=\"jpg\"><Size Width=\"{width}\" Height=\"{height}\"/></Image>\n"
    )
}

/// Why a tile could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PyramidError {
    /// Encoding a tile.
    #[error("encoding tile {level}/{col}_{row}: {message}")]
    Encode {
        /// Level.
        level: u32,
        /// Column.
        col: usize,
        /// Row.
        row: usize,
        /// Why.
        message: String,
    },
    /// Storing a tile.
    #[error("storing tile {level}/{col}_{row}: {source}")]
    Store {
        /// Level.
        level: u32,
        /// Column.
        col: usize,
        /// Row.
        row: usize,
        /// Why.
        source: std::io::Error,
    },
}

fn tile_jpeg(img: &Rgb, col: usize, row: usize, level: u32) -> Result<Vec<u8>, PyramidError> {
    let x0 = (col * TILE_PX).saturating_sub(OVERLAP_PX);
    let y0 = (row * TILE_PX).saturating_sub(OVERLAP_PX);
    let x1 = ((col + 1) * TILE_PX + OVERLAP_PX).min(img.width);
    let y1 = ((row + 1) * TILE_PX + OVERLAP_PX).min(img.height);
    let (w, h) = (x1 - x0, y1 - y0);
    let mut pixels = Vec::with_capacity(w * h * 3);
    for y in y0..y1 {
        pixels.extend_from_slice(&img.data[(y * img.width + x0) * 3..(y * img.width + x1) * 3]);
    }
    let err = |message: String| PyramidError::Encode {
        level,
        col,
        row,
        message,
    };
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, QUALITY)
        .encode(
            &pixels,
            u16::try_from(w).map_err(|e| err(e.to_string()))?,
            u16::try_from(h).map_err(|e| err(e.to_string()))?,
            jpeg_encoder::ColorType::Rgb,
        )
        .map_err(|e| err(e.to_string()))?;
    Ok(out)
}

/// Cuts `image` into every level's tiles, handing each to `store(level, col, row, jpeg)`;
/// returns how many were written.
pub fn write_tiles(
    image: Rgb,
    store: &(dyn Fn(u32, usize, usize, Vec<u8>) -> std::io::Result<()> + Sync),
) -> Result<usize, PyramidError> {
    let mut level = max_level(image.width, image.height);
    let mut img = image;
    let mut written = 0;
    loop {
        let (cols, rows) = (img.width.div_ceil(TILE_PX), img.height.div_ceil(TILE_PX));
        let tiles: Vec<(usize, usize)> = (0..rows)
            .flat_map(|r| (0..cols).map(move |c| (c, r)))
            .collect();
        tiles.par_iter().try_for_each(|&(col, row)| {
            let jpeg = tile_jpeg(&img, col, row, level)?;
            store(level, col, row, jpeg).map_err(|source| PyramidError::Store {
                level,
                col,
                row,
                source,
            })
        })?;
        written += tiles.len();
        if level == 0 {
            return Ok(written);
        }
        img = img.halved();
        level -= 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_run_from_one_pixel_to_the_full_image() {
        assert_eq!(max_level(1, 1), 0);
        assert_eq!(max_level(2, 1), 1);
        assert_eq!(max_level(1000, 700), 10);
        assert_eq!(max_level(1024, 10), 10);
        assert_eq!(max_level(1025, 10), 11);
    }

    #[test]
    fn every_level_is_cut_into_overlapping_tiles() {
        let image = Rgb {
            width: 600,
            height: 300,
            data: vec![128; 600 * 300 * 3],
        };
        let seen = std::sync::Mutex::new(Vec::new());
        let n = write_tiles(image, &|level, col, row, jpeg| {
            seen.lock()
                .map_err(|_| std::io::Error::other("poisoned"))?
                .push((level, col, row, jpeg.len()));
            Ok(())
        })
        .unwrap();
        let seen = seen.into_inner().unwrap();
        assert_eq!(n, seen.len());
        // Level 10 (600 × 300): 3 × 2 tiles; level 9 (300 × 150): 2 × 1; down to level 0: 1.
        assert_eq!(seen.iter().filter(|t| t.0 == 10).count(), 6);
        assert_eq!(seen.iter().filter(|t| t.0 == 9).count(), 2);
        assert_eq!(seen.iter().filter(|t| t.0 == 0).count(), 1);
        assert!(seen.iter().all(|t| t.3 > 0));
    }
}
