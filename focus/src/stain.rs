//! The stain image: what the absorbing stains show, with everything colourless cancelled.
//!
//! A transmitted-light image is, per channel, `I_c = I0_c · exp(−Σ_s k_{s,c}·A_s) · P`, where
//! `A_s` is stain s's absorbance, `k_{s,c}` its colour, and `P` every factor common to the
//! channels: the weak-phase defocus contrast of unstained or lightly stained cells (nearly
//! colourless, and antisymmetric about focus, so it shifts every achromatic sharpness peak), a
//! neutral density, the illumination's unevenness. In log space `P` adds the same term to every
//! channel, so a combination of log channels whose weights sum to zero removes it exactly, and a
//! power-law gamma only scales it. [`stain_image`] keeps the *green deficit*
//! `(ln R + ln B)/2 − ln G` (×100): eosin and the azure dyes of Giemsa both absorb green more
//! than the mean of red and blue, so it shows the red cells' stain and the parasites' chromatin,
//! and nothing of the phase term. Its sharpness peaks where the stained structures are in
//! focus, which is what a reader of a malaria smear looks at.

use crate::error::Result;
use crate::image::{GreyImage, check_dims, decode_rgb8};
use crate::metric::Metric;

/// Scale of the stain image: hundredths of a natural-log unit (so its values, like grey
/// levels, are tens to hundreds where stained).
const STAIN_SCALE: f32 = 100.0;

/// A still decoded once into the two images its measures need.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedStill {
    /// Mean of R, G and B (every achromatic measure's input).
    pub grey: GreyImage,
    /// The green deficit: stain only ([`stain_image`]).
    pub stain: GreyImage,
}

impl DecodedStill {
    /// Decodes JPEG bytes once into the grey and stain images.
    pub fn from_jpeg(bytes: &[u8]) -> Result<Self> {
        let (width, height, rgb) = decode_rgb8(bytes)?;
        Ok(Self {
            grey: GreyImage::from_rgb8(width, height, &rgb)?,
            stain: stain_image(width, height, &rgb)?,
        })
    }
}

/// The green-deficit stain image of interleaved RGB8: `100 · ((ln R + ln B)/2 − ln G)`, each
/// channel offset by half a level so black stays finite.
pub fn stain_image(width: usize, height: usize, rgb: &[u8]) -> Result<GreyImage> {
    check_dims(width, height, 3, rgb.len())?;
    // 256 logarithms, once: the per-pixel work is three look-ups.
    let ln: [f32; 256] = std::array::from_fn(|v| (v as f32 + 0.5).ln() * STAIN_SCALE);
    let (pixels, _) = rgb.as_chunks::<3>();
    let stain = pixels
        .iter()
        .map(|&[r, g, b]| 0.5 * (ln[usize::from(r)] + ln[usize::from(b)]) - ln[usize::from(g)])
        .collect();
    GreyImage::new(width, height, stain)
}

/// Sharpness of the stain: the Laplacian energy of the stain image after `bin × bin` binning
/// (binning matches the optics' resolution and averages the log channels' noise).
pub fn stain_sharpness(stain: &GreyImage, bin: usize) -> Result<f64> {
    Metric::Laplacian.score(&stain.binned(bin)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A field of stained discs on a clear background, every channel multiplied by `common`
    /// per pixel (a colourless factor: phase contrast, neutral density).
    fn field(common: impl Fn(usize, usize) -> f32) -> Vec<u8> {
        let (w, h) = (32, 32);
        let mut rgb = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let inside = ((x as f32 - 16.0).powi(2) + (y as f32 - 16.0).powi(2)) < 64.0;
                let a = if inside { 0.4 } else { 0.0 };
                let k = [0.22f32, 1.0, 0.62];
                let c = common(x, y);
                for kc in k {
                    rgb.push((220.0 * (-kc * a).exp() * c).round().clamp(0.0, 255.0) as u8);
                }
            }
        }
        rgb
    }

    #[test]
    fn a_colourless_factor_leaves_the_stain_image_unchanged_and_the_grey_one_not() {
        let plain = field(|_, _| 1.0);
        // A ripple common to the channels, like a weak-phase defocus term.
        let rippled = field(|x, y| 1.0 + 0.08 * (((x + 2 * y) % 5) as f32 - 2.0) / 2.0);
        let s0 = stain_image(32, 32, &plain).unwrap();
        let s1 = stain_image(32, 32, &rippled).unwrap();
        let (a, b) = (
            stain_sharpness(&s0, 1).unwrap(),
            stain_sharpness(&s1, 1).unwrap(),
        );
        // Rounding to 8 bits leaves a little of the ripple.
        assert!((a - b).abs() < 0.1 * a, "stain sharpness {a} vs {b}");
        let g0 = Metric::Laplacian
            .score(&GreyImage::from_rgb8(32, 32, &plain).unwrap())
            .unwrap();
        let g1 = Metric::Laplacian
            .score(&GreyImage::from_rgb8(32, 32, &rippled).unwrap())
            .unwrap();
        assert!(
            g1 > 2.0 * g0,
            "the ripple dominates the grey Laplacian: {g0} vs {g1}"
        );
    }

    #[test]
    fn stain_shows_where_green_is_absorbed_and_grey_input_shows_none() {
        let s = stain_image(32, 32, &field(|_, _| 1.0)).unwrap();
        let (centre, corner) = (s.pixels()[16 * 32 + 16], s.pixels()[0]);
        assert!(centre > corner + 10.0, "stained {centre} vs clear {corner}");
        let grey = stain_image(2, 1, &[90, 90, 90, 200, 200, 200]).unwrap();
        assert!(
            grey.pixels().iter().all(|v| v.abs() < 1e-3),
            "{:?}",
            grey.pixels()
        );
        assert!(stain_image(2, 2, &[0; 5]).is_err());
    }
}
