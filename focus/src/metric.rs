//! Sharpness metrics: a score per image that peaks at focus.
//!
//! Every pixel metric is a mean over the image (not a sum), so values compare across image
//! sizes. Borders follow `scipy.ndimage`'s default `reflect` mode (`d c b a | a b c d | d c b a`),
//! which is what OpenFlexure's NumPy code does; `tests/data/reference.py` computes each metric
//! independently with NumPy/SciPy and the tests compare against it.

use std::fmt;
use std::str::FromStr;

use crate::error::{FocusError, Result};
use crate::image::GreyImage;

/// A focus measure, named by a stable kebab-case string used in configs and command lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Metric {
    /// The paper's Laplacian energy: mean of the squared 5-point Laplacian.
    Laplacian,
    /// OpenFlexure's `sharpness_sum_lap2` as coded: mean of the Laplacian to the 4th power.
    LaplacianOfm,
    /// Variance of the 5-point Laplacian over the interior (no border samples): with `reflect`
    /// borders the Laplacian sums to zero, so the whole-image variance would equal `laplacian`.
    LaplacianVariance,
    /// Σ(g−μ)² / (N·μ): the best general measure in Sun et al. 2004; 0 for a black image.
    NormalizedVariance,
    /// Mean of (g(x+2,y) − g(x,y))² over the horizontally valid region.
    Brenner,
    /// Mean of Sx² + Sy² with 3×3 Sobel gradients.
    Tenengrad,
    /// Vollath F4, R(1) − R(2) along rows, in its symmetric form: the mean over triples of
    /// ½(g₀g₁ + g₁g₂) − g₀g₂ (the classic sums with the two end pairs half-weighted), which
    /// removes the one-sided form's boundary term ½Δ(g²) under a brightness gradient.
    VollathF4,
    /// Mean over complete 8×8 blocks of (ΣC² − C₀₀²)/C₀₀² for the orthonormal DCT; black blocks give 0.
    DctEnergy,
    /// Byte length of the encoded JPEG frame: the measure the camera's encoder gives for free.
    JpegSize,
}

impl Metric {
    /// Every metric, in a stable order.
    pub const ALL: [Metric; 9] = [
        Metric::Laplacian,
        Metric::LaplacianOfm,
        Metric::LaplacianVariance,
        Metric::NormalizedVariance,
        Metric::Brenner,
        Metric::Tenengrad,
        Metric::VollathF4,
        Metric::DctEnergy,
        Metric::JpegSize,
    ];

    /// The stable kebab-case name.
    pub fn name(self) -> &'static str {
        match self {
            Metric::Laplacian => "laplacian",
            Metric::LaplacianOfm => "laplacian-ofm",
            Metric::LaplacianVariance => "laplacian-variance",
            Metric::NormalizedVariance => "normalized-variance",
            Metric::Brenner => "brenner",
            Metric::Tenengrad => "tenengrad",
            Metric::VollathF4 => "vollath-f4",
            Metric::DctEnergy => "dct-energy",
            Metric::JpegSize => "jpeg-size",
        }
    }

    /// What a score is counted in: bytes for `jpeg-size`, arbitrary units for the others.
    pub fn unit(self) -> &'static str {
        match self {
            Metric::JpegSize => "bytes",
            _ => "arbitrary units",
        }
    }

    /// True for `jpeg-size`, which scores encoded bytes rather than pixels.
    pub fn needs_encoded_frame(self) -> bool {
        self == Metric::JpegSize
    }

    /// The smallest image (width, height) this metric accepts.
    pub fn min_size(self) -> (usize, usize) {
        match self {
            Metric::DctEnergy => (8, 8),
            Metric::JpegSize => (1, 1),
            _ => (3, 3),
        }
    }

    /// Scores decoded pixels; `jpeg-size` returns [`FocusError::NeedsEncodedFrame`].
    pub fn score(self, img: &GreyImage) -> Result<f64> {
        let (min_width, min_height) = self.min_size();
        if img.width() < min_width || img.height() < min_height {
            return Err(FocusError::ImageTooSmall {
                what: self.name(),
                min_width,
                min_height,
                width: img.width(),
                height: img.height(),
            });
        }
        Ok(match self {
            Metric::Laplacian => laplacian_energy(img),
            Metric::LaplacianOfm => laplacian_fourth(img),
            Metric::LaplacianVariance => laplacian_variance(img),
            Metric::NormalizedVariance => normalized_variance(img),
            Metric::Brenner => brenner(img),
            Metric::Tenengrad => tenengrad(img),
            Metric::VollathF4 => vollath_f4(img),
            Metric::DctEnergy => dct_energy(img),
            Metric::JpegSize => return Err(FocusError::NeedsEncodedFrame),
        })
    }

    /// Scores interleaved RGB8 pixels, with grey = mean of R, G and B.
    ///
    /// The Laplacian metrics stream: each row is converted once into a three-row ring buffer
    /// of channel sums, so no full grey image is allocated and no per-pixel division is done
    /// (the Laplacian is linear, so the 1/3 scale is applied to the result). Other metrics
    /// convert to a [`GreyImage`] first.
    pub fn score_rgb8(self, width: usize, height: usize, rgb: &[u8]) -> Result<f64> {
        match self {
            Metric::Laplacian | Metric::LaplacianOfm => {
                // Validates the buffer and the minimum size exactly as the grey path does.
                let (min_width, min_height) = self.min_size();
                if width < min_width || height < min_height || width * height * 3 != rgb.len() {
                    return GreyImage::from_rgb8(width, height, rgb).and_then(|g| self.score(&g));
                }
                Ok(streaming_rgb_laplacian(self, width, height, rgb))
            }
            _ => self.score(&GreyImage::from_rgb8(width, height, rgb)?),
        }
    }

    /// Scores an encoded JPEG frame: its length for `jpeg-size`, else decode, bin `k×k`, score.
    pub fn score_jpeg(self, jpeg: &[u8], bin: usize) -> Result<f64> {
        if self == Metric::JpegSize {
            if jpeg.is_empty() {
                return Err(FocusError::JpegDecode("empty frame".into()));
            }
            return Ok(jpeg.len() as f64);
        }
        let img = GreyImage::from_jpeg(jpeg)?.binned(bin)?;
        self.score(&img)
    }
}

impl fmt::Display for Metric {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Metric {
    type Err = FocusError;

    fn from_str(s: &str) -> Result<Self> {
        Metric::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| FocusError::UnknownMetric {
                name: s.to_string(),
                known: Metric::ALL.map(Metric::name).join(", "),
            })
    }
}

/// Lanes for f32 partial sums: wide enough for LLVM to use full SIMD registers.
const LANES: usize = 16;
/// Samples summed in f32 before flushing to f64: bounds rounding error to ~16 adds per lane.
const FLUSH: usize = 256;

/// Σ f(v) over a slice, f32 lanes flushed to f64 every [`FLUSH`] samples.
#[inline(always)]
fn lane_sum(values: &[f32], f: impl Fn(f32) -> f32 + Copy) -> f64 {
    let mut total = 0.0f64;
    for block in values.chunks(FLUSH) {
        let mut acc = [0.0f32; LANES];
        let chunks = block.chunks_exact(LANES);
        let rest = chunks.remainder();
        for c in chunks {
            for i in 0..LANES {
                acc[i] += f(c[i]);
            }
        }
        total += acc.iter().map(|&a| f64::from(a)).sum::<f64>();
        total += rest.iter().map(|&v| f64::from(f(v))).sum::<f64>();
    }
    total
}

/// The three rows around `y`, with `reflect` borders (the edge row is its own neighbour).
#[inline(always)]
fn rows3(img: &GreyImage, y: usize) -> (&[f32], &[f32], &[f32]) {
    let last = img.height() - 1;
    (
        img.row(y.saturating_sub(1)),
        img.row(y),
        img.row(if y == last { y } else { y + 1 }),
    )
}

/// The 5-point Laplacian of one row, `reflect` borders; `mid.len() >= 2`.
#[inline(always)]
fn laplacian_row(up: &[f32], mid: &[f32], down: &[f32], out: &mut [f32]) {
    let w = mid.len();
    let n = w - 2;
    // Re-slice everything to one length so bounds checks vanish and the loop vectorises.
    let (u, d, l, c, r) = (
        &up[1..w - 1],
        &down[1..w - 1],
        &mid[..n],
        &mid[1..w - 1],
        &mid[2..],
    );
    let o = &mut out[1..w - 1];
    for i in 0..n {
        o[i] = (u[i] + d[i]) + (l[i] + r[i]) - 4.0 * c[i];
    }
    out[0] = up[0] + down[0] + mid[1] - 3.0 * mid[0];
    out[w - 1] = up[w - 1] + down[w - 1] + mid[w - 2] - 3.0 * mid[w - 1];
}

/// Calls `f` with the Laplacian of each row in turn.
#[inline(always)]
fn for_each_laplacian_row(img: &GreyImage, mut f: impl FnMut(&[f32])) {
    let mut out = vec![0.0f32; img.width()];
    for y in 0..img.height() {
        let (up, mid, down) = rows3(img, y);
        laplacian_row(up, mid, down, &mut out);
        f(&out);
    }
}

/// Channel sums r+g+b of one RGB8 row (exact in f32: at most 765).
#[inline(always)]
fn rgb_row_sums(rgb_row: &[u8], out: &mut [f32]) {
    // Fixed-size pixels (not `chunks_exact`) let LLVM de-interleave with vector shuffles.
    let (pixels, _) = rgb_row.as_chunks::<3>();
    for (o, &[r, g, b]) in out.iter_mut().zip(pixels) {
        *o = f32::from(u16::from(r) + u16::from(g) + u16::from(b));
    }
}

/// Reads one byte per 64-byte cache line of `bytes`, a portable software prefetch.
#[inline(always)]
fn touch_ahead(bytes: &[u8]) {
    let mut acc = 0u8;
    for b in bytes.iter().step_by(64) {
        acc ^= *b;
    }
    std::hint::black_box(acc);
}

/// `laplacian` or `laplacian-ofm` straight from RGB8, one row converted at a time.
fn streaming_rgb_laplacian(metric: Metric, width: usize, height: usize, rgb: &[u8]) -> f64 {
    let stride = width * 3;
    let row = |y: usize| &rgb[y * stride..(y + 1) * stride];
    let (mut up, mut mid, mut down) = (
        vec![0.0f32; width],
        vec![0.0f32; width],
        vec![0.0f32; width],
    );
    let mut lap = vec![0.0f32; width];
    rgb_row_sums(row(0), &mut mid);
    up.copy_from_slice(&mid);
    let mut sum = 0.0f64;
    for y in 0..height {
        if y + 2 < height {
            // Touch the row after next, one byte per cache line, so its loads are in flight
            // while this row computes (frames arrive cold from memory).
            touch_ahead(row(y + 2));
        }
        if y + 1 < height {
            rgb_row_sums(row(y + 1), &mut down);
        } else {
            down.copy_from_slice(&mid);
        }
        laplacian_row(&up, &mid, &down, &mut lap);
        sum += match metric {
            // Integer sums make the Laplacian exact; squares stay below 2^26, so f32 lanes
            // flushed to f64 keep ~7 digits.
            Metric::LaplacianOfm => lane_sum(&lap, |v| {
                let s = v * v;
                s * s
            }),
            _ => lane_sum(&lap, |v| v * v),
        };
        std::mem::swap(&mut up, &mut mid);
        std::mem::swap(&mut mid, &mut down);
    }
    let scale = match metric {
        Metric::LaplacianOfm => 81.0,
        _ => 9.0,
    };
    sum / scale / (width * height) as f64
}

fn laplacian_energy(img: &GreyImage) -> f64 {
    let mut sum = 0.0;
    for_each_laplacian_row(img, |row| sum += lane_sum(row, |v| v * v));
    sum / img.len() as f64
}

fn laplacian_fourth(img: &GreyImage) -> f64 {
    // 4th powers span many decades: accumulate in f64 throughout.
    let mut sum = 0.0;
    for_each_laplacian_row(img, |row| {
        sum += row
            .iter()
            .map(|&v| {
                let s = f64::from(v) * f64::from(v);
                s * s
            })
            .sum::<f64>();
    });
    sum / img.len() as f64
}

fn laplacian_variance(img: &GreyImage) -> f64 {
    let (w, h) = (img.width(), img.height());
    let mut interior = Vec::with_capacity((w - 2) * (h - 2));
    let mut out = vec![0.0f32; w];
    for y in 1..h - 1 {
        laplacian_row(img.row(y - 1), img.row(y), img.row(y + 1), &mut out);
        interior.extend_from_slice(&out[1..w - 1]);
    }
    let n = interior.len() as f64;
    let mean = lane_sum(&interior, |v| v) / n;
    let m = mean as f32;
    lane_sum(&interior, |v| (v - m) * (v - m)) / n
}

fn normalized_variance(img: &GreyImage) -> f64 {
    let n = img.len() as f64;
    let mean = lane_sum(img.pixels(), |v| v) / n;
    if mean <= 0.0 {
        return 0.0;
    }
    let m = mean as f32;
    // Two passes: Σ(g−μ)² directly, no cancellation from E[g²]−μ².
    let ss = lane_sum(img.pixels(), |v| (v - m) * (v - m));
    ss / n / mean
}

fn brenner(img: &GreyImage) -> f64 {
    let w = img.width();
    let mut diff = vec![0.0f32; w - 2];
    let mut sum = 0.0;
    for y in 0..img.height() {
        let row = img.row(y);
        let (a, b) = (&row[..w - 2], &row[2..]);
        for i in 0..w - 2 {
            diff[i] = b[i] - a[i];
        }
        sum += lane_sum(&diff, |v| v * v);
    }
    sum / ((w - 2) * img.height()) as f64
}

fn vollath_f4(img: &GreyImage) -> f64 {
    let w = img.width();
    let mut sum = 0.0f64;
    for y in 0..img.height() {
        let row = img.row(y);
        let (g0, g1, g2) = (&row[..w - 2], &row[1..w - 1], &row[2..]);
        // Products reach 65 025 and their difference cancels: accumulate in f64.
        sum += (0..w - 2)
            .map(|i| {
                let (a, b, c) = (f64::from(g0[i]), f64::from(g1[i]), f64::from(g2[i]));
                0.5 * b * (a + c) - a * c
            })
            .sum::<f64>();
    }
    sum / ((w - 2) * img.height()) as f64
}

fn tenengrad(img: &GreyImage) -> f64 {
    let w = img.width();
    let (mut smooth, mut diff) = (vec![0.0f32; w], vec![0.0f32; w]);
    let (mut sx, mut sy) = (vec![0.0f32; w], vec![0.0f32; w]);
    let mut sum = 0.0;
    for y in 0..img.height() {
        let (up, mid, down) = rows3(img, y);
        for i in 0..w {
            smooth[i] = up[i] + 2.0 * mid[i] + down[i];
            diff[i] = down[i] - up[i];
        }
        // Horizontal pass; `reflect` makes the outside neighbour equal to the edge sample.
        let n = w - 2;
        let (sl, sr) = (&smooth[..n], &smooth[2..]);
        let (dl, dc, dr) = (&diff[..n], &diff[1..w - 1], &diff[2..]);
        let (ox, oy) = (&mut sx[1..w - 1], &mut sy[1..w - 1]);
        for i in 0..n {
            ox[i] = sr[i] - sl[i];
            oy[i] = dl[i] + 2.0 * dc[i] + dr[i];
        }
        sx[0] = smooth[1] - smooth[0];
        sy[0] = 3.0 * diff[0] + diff[1];
        sx[w - 1] = smooth[w - 1] - smooth[w - 2];
        sy[w - 1] = diff[w - 2] + 3.0 * diff[w - 1];
        sum += lane_sum(&sx, |v| v * v) + lane_sum(&sy, |v| v * v);
    }
    sum / img.len() as f64
}

fn dct_energy(img: &GreyImage) -> f64 {
    const B: usize = 8;
    let (bw, bh) = (img.width() / B, img.height() / B);
    let mut total = 0.0f64;
    let mut sums = vec![0.0f64; bw];
    let mut sq = vec![0.0f64; bw];
    for by in 0..bh {
        sums.fill(0.0);
        for y in by * B..(by + 1) * B {
            let row = &img.row(y)[..bw * B];
            for (s, block) in sums.iter_mut().zip(row.chunks_exact(B)) {
                *s += block.iter().map(|&v| f64::from(v)).sum::<f64>();
            }
        }
        // By Parseval ΣC² = Σg² and C₀₀ = Σg/8, so the ratio is 64·Σ(g−m)²/(Σg)²: no DCT needed.
        sq.fill(0.0);
        for y in by * B..(by + 1) * B {
            let row = &img.row(y)[..bw * B];
            for ((q, block), &s) in sq.iter_mut().zip(row.chunks_exact(B)).zip(&sums) {
                let m = s / (B * B) as f64;
                *q += block
                    .iter()
                    .map(|&v| (f64::from(v) - m) * (f64::from(v) - m))
                    .sum::<f64>();
            }
        }
        total += sums
            .iter()
            .zip(&sq)
            .filter(|(s, _)| **s > 0.0)
            .map(|(s, q)| (B * B) as f64 * q / (s * s))
            .sum::<f64>();
    }
    total / (bw * bh) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(w: usize, h: usize, f: impl Fn(usize, usize) -> f32) -> GreyImage {
        GreyImage::new(w, h, (0..w * h).map(|i| f(i % w, i / w)).collect()).unwrap()
    }

    #[test]
    fn names_round_trip() {
        for m in Metric::ALL {
            assert_eq!(m.name().parse::<Metric>().unwrap(), m);
            assert_eq!(m.to_string(), m.name());
        }
        let err = "sharpest".parse::<Metric>().unwrap_err();
        assert!(
            err.to_string().contains("laplacian, laplacian-ofm"),
            "{err}"
        );
    }

    #[test]
    fn flat_image_scores_zero_everywhere() {
        let flat = img(16, 16, |_, _| 100.0);
        for m in Metric::ALL.into_iter().filter(|m| !m.needs_encoded_frame()) {
            assert_eq!(m.score(&flat).unwrap(), 0.0, "{m}");
        }
    }

    #[test]
    fn single_bright_pixel_laplacian_by_hand() {
        // Centre 1 in a 3×3 of zeros: Laplacian −4 at centre, +1 at the four neighbours.
        let one = img(3, 3, |x, y| if (x, y) == (1, 1) { 1.0 } else { 0.0 });
        assert_eq!(Metric::Laplacian.score(&one).unwrap(), (16.0 + 4.0) / 9.0);
        assert_eq!(
            Metric::LaplacianOfm.score(&one).unwrap(),
            (256.0 + 4.0) / 9.0
        );
    }

    #[test]
    fn too_small_and_jpeg_size_are_typed_errors() {
        let tiny = img(1, 1, |_, _| 5.0);
        for m in Metric::ALL.into_iter().filter(|m| !m.needs_encoded_frame()) {
            assert!(
                matches!(m.score(&tiny), Err(FocusError::ImageTooSmall { .. })),
                "{m}"
            );
        }
        assert_eq!(
            Metric::JpegSize.score(&tiny),
            Err(FocusError::NeedsEncodedFrame)
        );
        assert!(Metric::JpegSize.score_jpeg(&[], 1).is_err());
        assert_eq!(Metric::JpegSize.score_jpeg(&[1, 2, 3], 1).unwrap(), 3.0);
    }

    #[test]
    fn lane_sum_matches_f64_sum() {
        let v: Vec<f32> = (0..10_007)
            .map(|i| ((i * 7919) % 1000) as f32 * 0.37)
            .collect();
        let exact: f64 = v.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
        let got = lane_sum(&v, |x| x * x);
        assert!(((got - exact) / exact).abs() < 1e-6, "{got} vs {exact}");
    }
}
