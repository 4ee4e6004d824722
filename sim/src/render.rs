//! Images of a field at a given defocus: rasterised stain and phase maps, defocus blur,
//! Beer–Lambert colour, IMX219 shot and read noise, capture failures, and real JPEG encoding.
//!
//! Defocus model (see `../shared/reference/focus-science.md`): brightfield with a small
//! illumination NA blurs absorbing features by σ_ill = √(σ₀² + (NA_ill·Δz)²), which sets the
//! ~25 µm-wide JPEG-size peak; a fraction `fine_fraction` of the contrast is imaged at the
//! objective's full NA and blurs by σ_fine = √(σ₀² + (k·Δz)²), which sets the sharp tip that
//! tells a 0.5 µm stack apart. Red cells also shift phase: a weak-phase term Δz·∇²φ adds
//! defocus contrast (and, if strong, a dip at focus, as for unstained cells).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use crate::sample::Feature;
use crate::scenario::{CameraConfig, OpticsConfig, SampleConfig};

/// Optical image grids finer than this fraction of the resolution add nothing: full-resolution
/// frames are rendered on a coarser grid and interpolated (the optics oversample the sensor).
const GRID_PER_RESOLUTION: f64 = 0.4;
/// Number of pre-drawn unit-normal samples used for sensor noise.
const NOISE_TABLE: usize = 1 << 16;
/// Output levels between black and the white-balanced clear slide.
const LEVELS: usize = 4096;
/// A frame's rows are rendered in this many bands, each with its own noise stream, so a frame
/// is the same whatever number of threads renders it.
const BANDS: usize = 8;

/// SplitMix64: independent, well-mixed seeds for each band from one frame seed.
fn split_mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// exp(−a) for a ≥ 0 to ~2e-6, from float bits and a polynomial, so loops over it vectorise
/// (a libm call per sample does not).
#[inline(always)]
fn exp_neg(a: f32) -> f32 {
    // 2^x with x = −a·log2(e) ≤ 0: split into the nearest integer i and f ∈ [−½, ½]. Adding
    // 1.5·2²³ rounds x into the low mantissa bits (a float→int cast would not vectorise as
    // well: Rust's saturating cast adds range checks).
    const ROUND: f32 = 12_582_912.0;
    let x = (-a * std::f32::consts::LOG2_E).max(-126.0);
    let r = x + ROUND;
    let i = (r.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let f = x - (r - ROUND);
    // Taylor polynomial of 2^f about 0 (Horner), relative error ≲ 2e-6 on [−½, ½].
    let p = 1.0
        + f * (std::f32::consts::LN_2
            + f * (0.240_226_5
                + f * (0.055_504_11
                    + f * (0.009_618_129
                        + f * (0.001_333_355 + f * (0.000_154_035 + f * 0.000_015_252_73))))));
    p * f32::from_bits(((i + 127) as u32) << 23)
}

/// Unblurred maps of one field on one pixel grid.
#[derive(Debug, Clone)]
pub struct FieldMaps {
    /// Grid width.
    pub width: usize,
    /// Grid height.
    pub height: usize,
    /// µm per grid pixel.
    pub pixel_um: f64,
    /// Eosin-like (pink-orange) absorbance.
    pub eosin: Vec<f32>,
    /// Azure-like (purple) absorbance: nuclei, chromatin, platelets.
    pub azure: Vec<f32>,
    /// Neutral absorbance (beads, edges).
    pub neutral: Vec<f32>,
    /// Optical thickness of red cells, for the phase term.
    pub phase: Vec<f32>,
}

/// Spectral absorbance per unit stain in R, G, B.
const EOSIN_RGB: [f32; 3] = [0.22, 1.0, 0.62];
const AZURE_RGB: [f32; 3] = [0.8, 1.0, 0.3];

/// The grid a frame of `width × height` over a `fov_w × fov_h` µm field is rendered on.
pub fn grid_for(
    width: usize,
    height: usize,
    fov_w_um: f64,
    optics: &OpticsConfig,
) -> (usize, usize, f64) {
    let pixel_um = fov_w_um / width as f64;
    let finest = GRID_PER_RESOLUTION * optics.resolution_um();
    if pixel_um >= finest {
        (width, height, pixel_um)
    } else {
        let scale = finest / pixel_um;
        let (gw, gh) = (
            (width as f64 / scale).ceil() as usize,
            (height as f64 / scale).ceil() as usize,
        );
        (gw.max(2), gh.max(2), fov_w_um / gw.max(2) as f64)
    }
}

/// Coverage of a pixel at distance `d` from an edge at radius `r` (1 inside, 0 outside, linear
/// across one pixel): cheap anti-aliasing.
#[inline]
fn cover(r: f64, d: f64, px: f64) -> f32 {
    ((r - d) / px + 0.5).clamp(0.0, 1.0) as f32
}

/// Rasterises the features around field centre (`cx`, `cy`) µm.
pub fn rasterize(
    features: &[Feature],
    cx: f64,
    cy: f64,
    width: usize,
    height: usize,
    pixel_um: f64,
    sample: &SampleConfig,
) -> FieldMaps {
    let n = width * height;
    let mut m = FieldMaps {
        width,
        height,
        pixel_um,
        eosin: vec![0.0; n],
        azure: vec![0.0; n],
        neutral: vec![0.0; n],
        phase: vec![0.0; n],
    };
    let (x0, y0) = (
        cx - width as f64 * pixel_um / 2.0,
        cy - height as f64 * pixel_um / 2.0,
    );
    // Calls `f(index, dx_um, dy_um)` for every pixel within `r` of (fx, fy).
    let for_disc = |fx: f64, fy: f64, r: f64, f: &mut dyn FnMut(usize, f64, f64)| {
        let i0 = (((fx - r - x0) / pixel_um).floor().max(0.0)) as usize;
        let i1 = (((fx + r - x0) / pixel_um).ceil() as isize).clamp(0, width as isize) as usize;
        let j0 = (((fy - r - y0) / pixel_um).floor().max(0.0)) as usize;
        let j1 = (((fy + r - y0) / pixel_um).ceil() as isize).clamp(0, height as isize) as usize;
        for j in j0..j1 {
            let py = y0 + (j as f64 + 0.5) * pixel_um;
            for i in i0..i1 {
                let px = x0 + (i as f64 + 0.5) * pixel_um;
                f(j * width + i, px - fx, py - fy);
            }
        }
    };
    let a_rbc = sample.rbc_absorbance as f32;
    for feature in features {
        match feature {
            Feature::RedCell {
                x_um,
                y_um,
                r_um,
                ring,
            } => {
                let r = *r_um;
                for_disc(*x_um, *y_um, r + pixel_um, &mut |k, dx, dy| {
                    let d = (dx * dx + dy * dy).sqrt();
                    let c = cover(r, d, pixel_um);
                    if c > 0.0 {
                        // Biconcave disc: thick rim, pale centre about a third of the diameter.
                        let pallor = (-(d / (0.36 * r)).powi(4)).exp() as f32;
                        m.eosin[k] += c * a_rbc * (1.0 - 0.6 * pallor);
                        m.phase[k] += c * (1.0 - 0.45 * pallor);
                    }
                });
                if let Some((rx, ry, rr)) = ring {
                    let (ccx, ccy) = (x_um + rx, y_um + ry);
                    for_disc(ccx, ccy, rr + 0.2 + pixel_um, &mut |k, dx, dy| {
                        let d = (dx * dx + dy * dy).sqrt();
                        let band = cover(0.13, (d - rr).abs(), pixel_um);
                        m.azure[k] += 0.7 * band;
                    });
                    // The chromatin dot sits on the ring.
                    for_disc(ccx + rr, ccy, 0.25 + pixel_um, &mut |k, dx, dy| {
                        m.azure[k] += 1.6 * cover(0.22, (dx * dx + dy * dy).sqrt(), pixel_um);
                    });
                }
            }
            Feature::WhiteCell {
                x_um,
                y_um,
                r_um,
                lobes,
            } => {
                for_disc(*x_um, *y_um, r_um + pixel_um, &mut |k, dx, dy| {
                    let c = cover(*r_um, (dx * dx + dy * dy).sqrt(), pixel_um);
                    m.eosin[k] += 0.08 * c;
                    m.azure[k] += 0.12 * c;
                });
                for (lx, ly, lr) in lobes {
                    for_disc(x_um + lx, y_um + ly, lr + pixel_um, &mut |k, dx, dy| {
                        m.azure[k] += 1.1 * cover(*lr, (dx * dx + dy * dy).sqrt(), pixel_um);
                    });
                }
            }
            Feature::Platelet { x_um, y_um, r_um } => {
                for_disc(*x_um, *y_um, r_um + pixel_um, &mut |k, dx, dy| {
                    m.azure[k] += 0.55 * cover(*r_um, (dx * dx + dy * dy).sqrt(), pixel_um);
                });
            }
            Feature::Bead { x_um, y_um, r_um } => {
                for_disc(*x_um, *y_um, r_um + pixel_um, &mut |k, dx, dy| {
                    let d = (dx * dx + dy * dy).sqrt();
                    let rim = cover(0.35, (d - r_um + 0.35).abs(), pixel_um);
                    m.neutral[k] += 0.9 * rim + 0.05 * cover(*r_um, d, pixel_um);
                });
            }
            Feature::Edge { x_um, angle_rad } => {
                let (s, c) = angle_rad.sin_cos();
                for j in 0..height {
                    let py = y0 + (j as f64 + 0.5) * pixel_um;
                    for i in 0..width {
                        let px = x0 + (i as f64 + 0.5) * pixel_um;
                        let d = (px - x_um) * c - py * s;
                        m.neutral[j * width + i] += 2.5 * cover(0.0, -d, pixel_um);
                    }
                }
            }
        }
    }
    m
}

/// A sampled Gaussian kernel reaches this many σ (the 1 % beyond it is below 8-bit output).
const KERNEL_SIGMAS: f64 = 2.5;

/// Gaussian blur of a row-major map with clamped edges; σ in grid pixels.
///
/// Small σ uses a sampled kernel; large σ three box passes (running sums), O(1) per pixel. The
/// vertical pass works on whole rows so memory is read contiguously and the loops vectorise.
pub fn blur(src: &[f32], w: usize, h: usize, sigma_px: f64) -> Vec<f32> {
    blur_in(&Pool::default(), src, w, h, sigma_px)
}

/// Planes kept from frame to frame. A fresh multi-megabyte buffer costs page faults and kernel
/// zeroing each time it is touched (about a seventh of an 832 × 624 still, measured with glibc
/// told to keep freed memory).
#[derive(Default)]
struct Pool {
    free: std::sync::Mutex<Vec<Vec<f32>>>,
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pool").finish_non_exhaustive()
    }
}

impl Pool {
    /// A zeroed buffer of `len`, reusing a returned one when there is one.
    fn take(&self, len: usize) -> Vec<f32> {
        let reused = self
            .free
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .pop();
        let mut v = reused.unwrap_or_default();
        v.clear();
        v.resize(len, 0.0);
        v
    }

    /// Returns a buffer for a later [`Pool::take`] (beyond what one frame holds at once, and
    /// empty ones, are dropped).
    fn give(&self, v: Vec<f32>) {
        let mut free = self
            .free
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if v.capacity() > 0 && free.len() < POOL_BUFFERS {
            free.push(v);
        }
    }
}

/// Most buffers a pool keeps: more than a frame has in use at once (four blurs side by side).
const POOL_BUFFERS: usize = 32;

/// [`blur`], its buffers from `pool`.
fn blur_in(pool: &Pool, src: &[f32], w: usize, h: usize, sigma_px: f64) -> Vec<f32> {
    // A wide blur leaves nothing finer than σ: do it on a decimated grid and interpolate back.
    let factor = if sigma_px >= 16.0 {
        4
    } else if sigma_px >= 6.0 {
        2
    } else {
        1
    };
    if factor > 1 && w >= 4 * factor && h >= 4 * factor {
        let (small, sw, sh) = decimate(pool, src, w, h, factor);
        // Box-averaging already blurred by σ² = (f² − 1)/12 grid pixels; blur the rest.
        let rest = (sigma_px * sigma_px - (factor * factor - 1) as f64 / 12.0)
            .max(0.0)
            .sqrt();
        let blurred = blur_in(pool, &small, sw, sh, rest / factor as f64);
        pool.give(small);
        let out = upsample(pool, &blurred, sw, sh, w, h);
        pool.give(blurred);
        return out;
    }
    let mut out = pool.take(src.len());
    out.copy_from_slice(src);
    if sigma_px < 0.2 {
        return out;
    }
    let mut tmp = Vec::new();
    for row in out.chunks_exact_mut(w) {
        blur_line(row, &mut tmp, sigma_px);
    }
    blur_rows(pool, &mut out, w, h, sigma_px);
    out
}

/// Means over `f × f` blocks (edge blocks partial).
fn decimate(pool: &Pool, src: &[f32], w: usize, h: usize, f: usize) -> (Vec<f32>, usize, usize) {
    let (sw, sh) = (w.div_ceil(f), h.div_ceil(f));
    let mut sum = pool.take(sw * sh);
    for (y, row) in src.chunks_exact(w).enumerate() {
        let out = &mut sum[(y / f) * sw..][..sw];
        for (o, block) in out.iter_mut().zip(row.chunks(f)) {
            *o += block.iter().sum::<f32>();
        }
    }
    // Edge blocks hold fewer pixels.
    let span = |i: usize, n: usize| (n - i * f).min(f) as f32;
    for (by, out) in sum.chunks_exact_mut(sw).enumerate() {
        let rows = span(by, h);
        for (bx, o) in out.iter_mut().enumerate() {
            *o /= rows * span(bx, w);
        }
    }
    (sum, sw, sh)
}

/// Bilinear interpolation of a `sw × sh` grid of block means back onto `w × h`.
fn upsample(pool: &Pool, src: &[f32], sw: usize, sh: usize, w: usize, h: usize) -> Vec<f32> {
    let (fx, fy) = (w as f64 / sw as f64, h as f64 / sh as f64);
    let coord = |i: usize, f: f64, n: usize| {
        let g = ((i as f64 + 0.5) / f - 0.5).clamp(0.0, (n - 1) as f64);
        let g0 = g.floor() as usize;
        (g0, (g0 + 1).min(n - 1), (g - g0 as f64) as f32)
    };
    let xs: Vec<(usize, usize, f32)> = (0..w).map(|x| coord(x, fx, sw)).collect();
    let mut out = pool.take(w * h);
    let mut v = vec![0.0f32; sw];
    for (y, out_row) in out.chunks_exact_mut(w).enumerate() {
        let (y0, y1, ty) = coord(y, fy, sh);
        // Interpolating the small row first halves the gathers (bilinear is separable).
        let (r0, r1) = (&src[y0 * sw..(y0 + 1) * sw], &src[y1 * sw..(y1 + 1) * sw]);
        for ((vi, a), b) in v.iter_mut().zip(r0).zip(r1) {
            *vi = a + (b - a) * ty;
        }
        for (o, &(x0, x1, tx)) in out_row.iter_mut().zip(&xs) {
            *o = v[x0] + (v[x1] - v[x0]) * tx;
        }
    }
    out
}

/// The vertical pass of [`blur`]: every operation combines whole rows.
fn blur_rows(pool: &Pool, img: &mut [f32], w: usize, h: usize, sigma: f64) {
    let clamp = |i: isize| i.clamp(0, h as isize - 1) as usize;
    let mut result = pool.take(w * h);
    if sigma < 1.5 {
        let r = (KERNEL_SIGMAS * sigma).ceil() as isize;
        let k: Vec<f32> = (-r..=r)
            .map(|i| (-((i * i) as f64) / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let norm: f32 = k.iter().sum();
        for (y, out) in result.chunks_exact_mut(w).enumerate() {
            for (j, kv) in k.iter().enumerate() {
                let src = &img[clamp(y as isize + j as isize - r) * w..][..w];
                let kv = kv / norm;
                for (o, s) in out.iter_mut().zip(src) {
                    *o += kv * s;
                }
            }
        }
        img.copy_from_slice(&result);
        pool.give(result);
        return;
    }
    let width = ((4.0 * sigma * sigma + 1.0).sqrt().round() as usize) | 1;
    let half = (width / 2) as isize;
    let inv = 1.0 / width as f32;
    let mut acc = vec![0.0f32; w];
    for pass in 0..3 {
        let (from, to): (&[f32], &mut [f32]) = if pass % 2 == 0 {
            (&*img, &mut result[..])
        } else {
            (&result[..], &mut *img)
        };
        acc.fill(0.0);
        for i in -half..=half {
            for (a, s) in acc.iter_mut().zip(&from[clamp(i) * w..][..w]) {
                *a += s;
            }
        }
        for y in 0..h as isize {
            let out = &mut to[y as usize * w..][..w];
            for (o, a) in out.iter_mut().zip(&acc) {
                *o = a * inv;
            }
            let (add, sub) = (clamp(y + half + 1) * w, clamp(y - half) * w);
            // Zipped slices, not indices: no bounds checks, so the row update vectorises.
            for ((a, p), m) in acc.iter_mut().zip(&from[add..][..w]).zip(&from[sub..][..w]) {
                *a += p - m;
            }
        }
    }
    // Three passes end in `result`.
    img.copy_from_slice(&result);
    pool.give(result);
}

fn blur_line(line: &mut [f32], tmp: &mut Vec<f32>, sigma: f64) {
    let n = line.len();
    if sigma < 1.5 {
        let r = (KERNEL_SIGMAS * sigma).ceil() as usize;
        let k: Vec<f32> = (0..=2 * r)
            .map(|i| (-((i as f64 - r as f64).powi(2)) / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let norm: f32 = k.iter().sum();
        let k: Vec<f32> = k.iter().map(|v| v / norm).collect();
        // Pad by clamping once, then add each tap as a shifted row: no bounds logic, vectorises.
        tmp.clear();
        tmp.extend(std::iter::repeat_n(line[0], r));
        tmp.extend_from_slice(line);
        tmp.extend(std::iter::repeat_n(line[n - 1], r));
        line.fill(0.0);
        for (j, kv) in k.iter().enumerate() {
            for (o, v) in line.iter_mut().zip(&tmp[j..j + n]) {
                *o += kv * v;
            }
        }
        return;
    }
    // Three boxes of width ≈ √(4σ² + 1) approximate a Gaussian (Kovesi 2010).
    let width = ((4.0 * sigma * sigma + 1.0).sqrt().round() as usize) | 1;
    let half = width / 2;
    let inv = 1.0 / width as f32;
    for _ in 0..3 {
        tmp.clear();
        tmp.extend(std::iter::repeat_n(line[0], half + 1));
        tmp.extend_from_slice(line);
        tmp.extend(std::iter::repeat_n(line[n - 1], half + 1));
        // tmp[j] = line[j − half − 1] clamped; the window of output i is tmp[i+1 ..= i+width].
        let mut acc: f32 = tmp[1..=width].iter().sum();
        for (o, (p, m)) in line.iter_mut().zip(tmp[width + 1..].iter().zip(&tmp[1..])) {
            *o = acc * inv;
            acc += p - m;
        }
    }
}

/// The sensor and encoder, with their own seeded noise.
#[derive(Debug)]
pub struct Sensor {
    noise: Box<[f32; NOISE_TABLE]>,
    rng: ChaCha8Rng,
    pool: Pool,
}

/// Per-frame rendering inputs.
#[derive(Debug, Clone, Copy)]
pub struct Exposure {
    /// Defocus, µm (stage z − focal z).
    pub dz_um: f64,
    /// Output width.
    pub width: usize,
    /// Output height.
    pub height: usize,
    /// Sensor pixels averaged into one output pixel (binning and ISP scaling).
    pub pixels_averaged: f64,
    /// Draw a capture failure into this frame.
    pub capture_failure: bool,
}

impl Sensor {
    /// A sensor whose noise is drawn from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_0F5E_750E);
        let mut noise = Box::new([0.0f32; NOISE_TABLE]);
        for v in noise.iter_mut() {
            *v = StandardNormal.sample(&mut rng);
        }
        Self {
            noise,
            rng,
            pool: Pool::default(),
        }
    }

    /// Renders RGB8 pixels of `maps` at `exp`.
    pub fn expose(
        &mut self,
        maps: &FieldMaps,
        optics: &OpticsConfig,
        camera: &CameraConfig,
        sample: &SampleConfig,
        exp: Exposure,
    ) -> Vec<u8> {
        let (gw, gh, px) = (maps.width, maps.height, maps.pixel_um);
        let dz = exp.dz_um;
        let s0 = optics.sigma0_um();
        let sigma_ill = (s0 * s0 + (optics.illumination_na * dz).powi(2)).sqrt() / px;
        let sigma_fine = (s0 * s0 + (optics.sigma_per_um_full_na() * dz).powi(2)).sqrt() / px;
        let f = optics.fine_fraction as f32;
        let pool = &self.pool;
        let mix = |map: &[f32]| -> Vec<f32> {
            if map.iter().all(|&v| v == 0.0) {
                return pool.take(map.len());
            }
            if f == 0.0 {
                return blur_in(pool, map, gw, gh, sigma_ill);
            }
            let mut coarse = blur_in(pool, map, gw, gh, sigma_ill);
            let fine = blur_in(pool, map, gw, gh, sigma_fine);
            for (c, fi) in coarse.iter_mut().zip(&fine) {
                *c = (1.0 - f) * *c + f * fi;
            }
            pool.give(fine);
            coarse
        };
        // Weak-phase defocus contrast ∝ Δz·∇²φ (∇² in µm⁻² on the illumination-blurred phase).
        let phase_gain = (sample.phase_strength * dz) as f32 / (px * px) as f32;
        let phase_of = || {
            (phase_gain != 0.0 && maps.phase.iter().any(|&v| v != 0.0)).then(|| {
                let p = blur_in(pool, &maps.phase, gw, gh, sigma_ill);
                let mut lap = pool.take(p.len());
                // Row by row with clamped neighbours: the interior loop vectorises.
                for (j, out) in lap.chunks_exact_mut(gw).enumerate() {
                    let row = |jj: usize| &p[jj * gw..(jj + 1) * gw];
                    let (c, u, d) = (row(j), row(j.saturating_sub(1)), row((j + 1).min(gh - 1)));
                    for i in 0..gw {
                        let (l, r) = (c[i.saturating_sub(1)], c[(i + 1).min(gw - 1)]);
                        out[i] = (l + r + u[i] + d[i] - 4.0 * c[i]) * phase_gain;
                    }
                }
                pool.give(p);
                lap
            })
        };
        // The blurs are independent: run them side by side on rayon's pool (the results are the
        // same whichever thread computes them).
        let ((eosin, azure), (neutral, phase)) = rayon::join(
            || rayon::join(|| mix(&maps.eosin), || mix(&maps.azure)),
            || rayon::join(|| mix(&maps.neutral), phase_of),
        );

        // Transmission of channel `c` over grid pixels `range`, into `out`.
        let transmission = |c: usize, range: std::ops::Range<usize>, out: &mut [f32]| {
            let (ke, ka) = (EOSIN_RGB[c], AZURE_RGB[c]);
            let (e, a, nt) = (
                &eosin[range.clone()],
                &azure[range.clone()],
                &neutral[range.clone()],
            );
            for (((t, e), a), nt) in out.iter_mut().zip(e).zip(a).zip(nt) {
                *t = 0.97 * exp_neg(e * ke + a * ka + nt);
            }
            if let Some(p) = &phase {
                for (t, ph) in out.iter_mut().zip(&p[range]) {
                    *t *= (1.0 + ph).clamp(0.2, 2.0);
                }
            }
        };
        let (w, h) = (exp.width, exp.height);
        let same_grid = gw == w && gh == h;
        // On a coarser grid than the output, each grid row feeds several output rows: keep the
        // transmission as three planes. On the output grid it is computed row by row where the
        // row is rendered, spread over the bands.
        let plane_of = |c: usize| {
            let mut plane = pool.take(gw * gh);
            transmission(c, 0..gw * gh, &mut plane);
            plane
        };
        let planes: [Vec<f32>; 3] = if same_grid {
            Default::default()
        } else {
            let (r, (g, b)) = rayon::join(
                || plane_of(0),
                || rayon::join(|| plane_of(1), || plane_of(2)),
            );
            [r, g, b]
        };
        // Resample to the output grid (bilinear), then sensor noise, white balance and gamma,
        // all in "levels": 0..LEVELS spans black to the white-balanced clear slide.
        let mut out = vec![0u8; w * h * 3];
        let electrons =
            (camera.full_well_e * camera.exposure_fraction * exp.pixels_averaged.max(1.0)) as f32;
        let read2 =
            (camera.read_noise_e * camera.read_noise_e * exp.pixels_averaged.max(1.0)) as f32;
        let mask = NOISE_TABLE - 1;
        // White balance puts the clear slide (transmission 0.97) near 235 after the gamma.
        let to_level = 0.86 / 0.97 * LEVELS as f32;
        // Fixed-size tables: clamped indices need no bounds checks in the hot loop.
        let mut gamma = [0u8; LEVELS + 1];
        for (i, g) in gamma.iter_mut().enumerate() {
            *g = (255.0 * (i as f64 / LEVELS as f64).powf(1.0 / 2.2)).round() as u8;
        }
        // Shot + read noise σ in levels at mean level l: √(l·e_per_level + read²) / e_per_level.
        let e_per_level = electrons / to_level;
        let taps = |n_out: usize, n_grid: usize| -> Vec<(usize, usize, f32)> {
            let scale = n_grid as f64 / n_out as f64;
            (0..n_out)
                .map(|i| {
                    let g = ((i as f64 + 0.5) * scale - 0.5).clamp(0.0, (n_grid - 1) as f64);
                    let g0 = g.floor() as usize;
                    (g0, (g0 + 1).min(n_grid - 1), (g - g0 as f64) as f32)
                })
                .collect()
        };
        let (xs, ys) = (taps(w, gw), taps(h, gh));
        let frame_seed = self.rng.random::<u64>();
        let noise = &self.noise;
        let gamma = &gamma;
        // One band of output rows, with its own xorshift64 noise stream.
        let render_band = |band: usize, first_row: usize, rows: &mut [u8]| {
            let mut row_t = [vec![0.0f32; w], vec![0.0f32; w], vec![0.0f32; w]];
            let mut z = [vec![0.0f32; w], vec![0.0f32; w], vec![0.0f32; w]];
            let mut levels = [vec![0u16; w], vec![0u16; w], vec![0u16; w]];
            let mut state = split_mix(frame_seed ^ band as u64) | 1;
            for (k, row) in rows.chunks_exact_mut(w * 3).enumerate() {
                let (y0, y1, fy) = ys[first_row + k];
                if same_grid {
                    for (c, t) in row_t.iter_mut().enumerate() {
                        transmission(c, y0 * gw..(y0 + 1) * gw, t);
                    }
                } else {
                    for (c, plane) in planes.iter().enumerate() {
                        let (r0, r1) = (
                            &plane[y0 * gw..(y0 + 1) * gw],
                            &plane[y1 * gw..(y1 + 1) * gw],
                        );
                        for (o, &(x0, x1, fx)) in row_t[c].iter_mut().zip(&xs) {
                            let a = r0[x0] + (r0[x1] - r0[x0]) * fx;
                            let b = r1[x0] + (r1[x1] - r1[x0]) * fx;
                            *o = a + (b - a) * fy;
                        }
                    }
                }
                // The noise draws are a serial recurrence; the arithmetic on them is done a
                // channel at a time over the row, where it vectorises; the gamma is a lookup.
                for i in 0..w {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    for (ch, zc) in z.iter_mut().enumerate() {
                        zc[i] = noise[((state >> (ch * 16)) as usize) & mask];
                    }
                }
                for ch in 0..3 {
                    for ((l, &tv), &zv) in levels[ch].iter_mut().zip(&row_t[ch]).zip(&z[ch]) {
                        let mean = (tv * to_level).clamp(0.0, 2.0 * LEVELS as f32);
                        let sd = (mean * e_per_level + read2).sqrt() / e_per_level;
                        *l = (mean + zv * sd).clamp(0.0, LEVELS as f32) as u16;
                    }
                }
                for (i, px) in row.chunks_exact_mut(3).enumerate() {
                    for (ch, v) in px.iter_mut().enumerate() {
                        *v = gamma[usize::from(levels[ch][i]).min(LEVELS)];
                    }
                }
            }
        };
        let rows_per_band = h.div_ceil(BANDS).max(1);
        out.par_chunks_mut(rows_per_band * w * 3)
            .enumerate()
            .for_each(|(band, rows)| render_band(band, band * rows_per_band, rows));
        for plane in [eosin, azure, neutral]
            .into_iter()
            .chain(phase)
            .chain(planes)
        {
            pool.give(plane);
        }
        if exp.capture_failure {
            self.capture_failure(&mut out, w, h);
        }
        out
    }

    /// A readout glitch like the paper's: a ~590 × 1 pixel (at full resolution) black line
    /// with white specks, uncorrelated with the image.
    fn capture_failure(&mut self, rgb: &mut [u8], w: usize, h: usize) {
        let full = f64::from(bloodscan_microscope::hardware::Resolution::FULL.width);
        let len = ((590.0 * w as f64 / full).round() as usize).clamp(8, w);
        let y = self.rng.random_range(0..h);
        let x0 = self.rng.random_range(0..=w - len);
        for x in x0..x0 + len {
            let v = if self.rng.random::<f64>() < 0.15 {
                255
            } else {
                0
            };
            rgb[(y * w + x) * 3..(y * w + x) * 3 + 3].fill(v);
        }
    }
}

/// JPEG encodes of a frame are split into this many horizontal parts, encoded side by side and
/// joined at restart markers. A constant, not the thread count, so the bytes (and so the JPEG
/// size metric) are the same on every machine.
const JPEG_PARTS: usize = 4;

/// JPEG-encodes RGB8 pixels (4:2:0 for the stream, 4:4:4 for stills, as the Pi's encoder).
///
/// A baseline JPEG whose restart interval is one part's MCUs decodes exactly like the unsplit
/// encode (each part starts from zeroed DC predictors, as a decoder does after a restart), so
/// the parts are encoded in parallel and spliced: the first part's header with the full height,
/// then each part's entropy-coded data behind an `RSTn` marker.
pub fn encode_jpeg(
    rgb: &[u8],
    width: usize,
    height: usize,
    quality: u8,
    subsample: bool,
) -> Result<Vec<u8>, String> {
    let (w, h) = (
        u16::try_from(width).map_err(|_| "frame too wide".to_string())?,
        u16::try_from(height).map_err(|_| "frame too tall".to_string())?,
    );
    if rgb.len() != width * height * 3 {
        return Err(format!(
            "{} bytes are not {width} × {height} RGB pixels",
            rgb.len()
        ));
    }
    let Some((part_px, parts, interval)) = jpeg_parts(width, height, subsample) else {
        return encode_part(rgb, w, h, quality, subsample, 0);
    };
    let encoded: Vec<Result<Vec<u8>, String>> = (0..parts)
        .into_par_iter()
        .map(|k| {
            let (y0, y1) = (k * part_px, ((k + 1) * part_px).min(height));
            let part_h = u16::try_from(y1 - y0).map_err(|_| "frame too tall".to_string())?;
            // Only the first part's header is kept: it alone declares the interval.
            let restart = if k == 0 { interval } else { 0 };
            encode_part(
                &rgb[y0 * width * 3..y1 * width * 3],
                w,
                part_h,
                quality,
                subsample,
                restart,
            )
        })
        .collect();
    let mut out = Vec::with_capacity(width * height / 2);
    for (k, part) in encoded.into_iter().enumerate() {
        let part = part?;
        let (header, entropy) = jpeg_scan(&part)?;
        if k == 0 {
            out.extend_from_slice(header);
            set_jpeg_height(&mut out, h)?;
        } else {
            out.extend_from_slice(&[0xFF, 0xD0 + ((k - 1) % 8) as u8]);
        }
        out.extend_from_slice(entropy);
    }
    out.extend_from_slice(&[0xFF, 0xD9]);
    Ok(out)
}

/// How a `width × height` frame is split for [`encode_jpeg`]: rows per part (a whole number of
/// MCU rows), the number of parts and the restart interval in MCUs; `None` for one part.
fn jpeg_parts(width: usize, height: usize, subsample: bool) -> Option<(usize, usize, u16)> {
    let mcu_px = if subsample { 16 } else { 8 };
    let (mcus_per_row, mcu_rows) = (width.div_ceil(mcu_px).max(1), height.div_ceil(mcu_px));
    // A restart interval is a u16 count of MCUs (a u16 width has at most 8,192 per row).
    let max_rows_per_part = usize::from(u16::MAX) / mcus_per_row;
    let rows_per_part = mcu_rows.div_ceil(JPEG_PARTS).min(max_rows_per_part).max(1);
    let parts = mcu_rows.div_ceil(rows_per_part);
    let interval = u16::try_from(rows_per_part * mcus_per_row).ok()?;
    (parts > 1).then_some((rows_per_part * mcu_px, parts, interval))
}

/// One JPEG of `rgb`, with a restart interval of `restart` MCUs (0: none).
fn encode_part(
    rgb: &[u8],
    w: u16,
    h: u16,
    quality: u8,
    subsample: bool,
    restart: u16,
) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(rgb.len() / 6);
    let mut enc = jpeg_encoder::Encoder::new(&mut out, quality);
    enc.set_sampling_factor(if subsample {
        jpeg_encoder::SamplingFactor::R_4_2_0
    } else {
        jpeg_encoder::SamplingFactor::R_4_4_4
    });
    enc.set_restart_interval(restart);
    enc.encode(rgb, w, h, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// A one-scan JPEG's header (SOI through the scan header) and its entropy-coded data (up to,
/// not including, the final EOI).
fn jpeg_scan(jpeg: &[u8]) -> Result<(&[u8], &[u8]), String> {
    let bad = |why: &str| Err(format!("encoder output is not a one-scan JPEG: {why}"));
    if !jpeg.starts_with(&[0xFF, 0xD8]) || !jpeg.ends_with(&[0xFF, 0xD9]) {
        return bad("no SOI or EOI");
    }
    let mut at = 2;
    while let Some(&[0xFF, marker, hi, lo, ..]) = jpeg.get(at..) {
        let end = at + 2 + usize::from(u16::from_be_bytes([hi, lo]));
        if end > jpeg.len() - 2 {
            return bad("a segment runs past the end");
        }
        if marker == 0xDA {
            return Ok((&jpeg[..end], &jpeg[end..jpeg.len() - 2]));
        }
        at = end;
    }
    bad("no scan header")
}

/// Rewrites the frame height in a baseline JPEG header (its SOF0 segment).
fn set_jpeg_height(header: &mut [u8], h: u16) -> Result<(), String> {
    let mut at = 2;
    while let Some(&[0xFF, marker, hi, lo, ..]) = header.get(at..) {
        if marker == 0xC0 && header.len() >= at + 7 {
            header[at + 5..at + 7].copy_from_slice(&h.to_be_bytes());
            return Ok(());
        }
        at += 2 + usize::from(u16::from_be_bytes([hi, lo]));
    }
    Err("encoder output has no baseline frame header".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Decodes a JPEG to RGB8.
    fn decode(jpeg: &[u8]) -> Vec<u8> {
        use zune_jpeg::zune_core::{bytestream::ZCursor, colorspace::ColorSpace, options};
        let options = options::DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
        zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(jpeg), options)
            .decode()
            .unwrap()
    }

    #[test]
    fn a_jpeg_encoded_in_parts_decodes_exactly_like_one_encoded_whole() {
        // Stills (4:4:4) and stream frames (4:2:0), with partial MCU rows and columns at the
        // edges, one MCU row, and a frame too small to split.
        for (w, h, subsample) in [
            (832, 624, false),
            (320, 240, true),
            (203, 141, false),
            (203, 141, true),
            (64, 8, false),
            (16, 16, true),
        ] {
            let mut state = 0x9E37_79B9_7F4A_7C15u64 ^ (w * h) as u64;
            let rgb: Vec<u8> = (0..w * h * 3)
                .map(|i| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    // Texture plus noise, so the entropy data holds stuffed 0xFF bytes.
                    ((i / 3 % w * 7 + i / (3 * w) * 3) as u64 + (state & 63)) as u8
                })
                .collect();
            let split = encode_jpeg(&rgb, w, h, 95, subsample).unwrap();
            let whole = encode_part(&rgb, w as u16, h as u16, 95, subsample, 0).unwrap();
            let parts = jpeg_parts(w, h, subsample).map_or(1, |(_, n, _)| n);
            assert_eq!(parts > 1, split != whole, "{w}×{h}: split only when parted");
            // Entropy data stuffs every 0xFF with 0x00, so these are markers: RST0, RST1, … in turn.
            let restarts: Vec<u8> = split
                .windows(2)
                .filter(|m| m[0] == 0xFF && (0xD0..=0xD7).contains(&m[1]))
                .map(|m| m[1])
                .collect();
            let expected: Vec<u8> = (0..parts - 1).map(|k| 0xD0 + (k % 8) as u8).collect();
            assert_eq!(restarts, expected, "{w}×{h} 4:2:0 {subsample}");
            assert_eq!(decode(&split), decode(&whole), "{w}×{h} 4:2:0 {subsample}");
        }
    }

    #[test]
    fn jpeg_parts_keep_the_restart_interval_within_a_u16() {
        assert_eq!(jpeg_parts(832, 624, false), Some((160, 4, 2080)));
        // The full still: 410 MCUs a row, 308 rows, 77 rows a part.
        assert_eq!(jpeg_parts(3280, 2464, false), Some((616, 4, 31_570)));
        // 8,192 MCUs a row: at most 7 rows a part.
        let (rows_px, parts, interval) = jpeg_parts(65_535, 4_000, false).unwrap();
        assert_eq!((rows_px, parts, interval), (56, 72, 57_344));
        assert_eq!(jpeg_parts(832, 8, false), None);
    }

    #[test]
    fn exp_neg_matches_exp() {
        for i in 0..10_000 {
            let a = i as f32 * 0.003;
            let (got, want) = (exp_neg(a), (-a).exp());
            assert!(
                ((got - want) / want).abs() < 5e-6,
                "exp(-{a}): {got} vs {want}"
            );
        }
        assert!(exp_neg(500.0) >= 0.0 && exp_neg(500.0) < 1e-30);
    }

    #[test]
    fn a_pooled_buffer_comes_back_zeroed_and_blurs_match_unpooled_ones() {
        let pool = Pool::default();
        pool.give(vec![7.0; 64]);
        let v = pool.take(100);
        assert_eq!(v, vec![0.0; 100]);
        assert!(v.capacity() >= 100);
        pool.give(v);
        // Dirty buffers in the pool change nothing: the same map blurs the same either way.
        let (w, h) = (48, 40);
        let map: Vec<f32> = (0..w * h)
            .map(|i| ((i * 37) % 101) as f32 / 100.0)
            .collect();
        for _ in 0..8 {
            pool.give(vec![f32::NAN; w * h]);
        }
        for sigma in [0.1, 1.0, 3.0, 8.0, 20.0] {
            assert_eq!(
                blur_in(&pool, &map, w, h, sigma),
                blur(&map, w, h, sigma),
                "σ {sigma}"
            );
        }
    }

    #[test]
    fn box_and_kernel_blurs_preserve_the_mean_and_spread_like_a_gaussian() {
        for sigma in [1.0, 6.0] {
            let mut line = vec![0.0f32; 201];
            line[100] = 1.0;
            let mut tmp = Vec::new();
            blur_line(&mut line, &mut tmp, sigma);
            let total: f32 = line.iter().sum();
            let var: f32 = line
                .iter()
                .enumerate()
                .map(|(i, v)| v * (i as f32 - 100.0).powi(2))
                .sum();
            assert!((total - 1.0).abs() < 1e-4, "{total}");
            assert!(
                (var.sqrt() - sigma as f32).abs() < 0.1 * sigma as f32,
                "σ {} for {sigma}",
                var.sqrt()
            );
        }
    }
}
