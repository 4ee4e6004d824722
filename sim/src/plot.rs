//! The sharpest-image-position histogram as a PNG, drawn like the paper's comparison figure:
//! for each position in the stack, one bar per method, as a fraction of its stacks.

use std::path::Path;

/// Colours per series, in order (colour-blind-safe: orange, blue, green, purple).
const COLOURS: [[u8; 3]; 4] = [[230, 159, 0], [0, 114, 178], [0, 158, 115], [204, 121, 167]];
const WIDTH: usize = 720;
const HEIGHT: usize = 420;
const MARGIN_L: usize = 60;
const MARGIN_B: usize = 50;
const MARGIN_T: usize = 30;
const SCALE: usize = 1;

/// Pixels a glyph of the font takes, before [`SCALE`].
const GLYPH_PX: usize = 8;

/// The 8 × 8 bitmap of `c` from the public-domain font8x8 set (every printable ASCII
/// character, upper and lower case); a box for anything else. Rows top to bottom, the lowest bit
/// leftmost.
fn glyph(c: char) -> [u8; 8] {
    match u32::from(c) {
        code @ 0x20..=0x7e => font8x8::legacy::BASIC_LEGACY[code as usize],
        _ => [0xff, 0x81, 0x81, 0x81, 0x81, 0x81, 0x81, 0xff],
    }
}

/// Width of `s` as drawn, px.
fn text_width(s: &str) -> usize {
    s.chars().count() * GLYPH_PX * SCALE
}

struct Canvas {
    px: Vec<u8>,
}

impl Canvas {
    fn new() -> Self {
        Self {
            px: vec![255; WIDTH * HEIGHT * 3],
        }
    }
    fn rect(&mut self, x0: usize, y0: usize, w: usize, h: usize, c: [u8; 3]) {
        for y in y0.min(HEIGHT)..(y0 + h).min(HEIGHT) {
            for x in x0.min(WIDTH)..(x0 + w).min(WIDTH) {
                self.px[(y * WIDTH + x) * 3..][..3].copy_from_slice(&c);
            }
        }
    }
    fn text(&mut self, x: usize, y: usize, s: &str) {
        for (k, ch) in s.chars().enumerate() {
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..GLYPH_PX {
                    if bits & (1 << col) != 0 {
                        self.rect(
                            x + (k * GLYPH_PX + col) * SCALE,
                            y + row * SCALE,
                            SCALE,
                            SCALE,
                            [0, 0, 0],
                        );
                    }
                }
            }
        }
    }
}

/// Draws `series` (name, counts per stack position) to `path`.
pub fn histogram_png(series: &[(String, Vec<u64>)], path: &Path) -> Result<(), String> {
    let positions = series.iter().map(|(_, c)| c.len()).max().unwrap_or(0);
    if positions == 0 || series.is_empty() || series.len() > COLOURS.len() {
        return Err(format!(
            "cannot draw {} series of {positions} positions",
            series.len()
        ));
    }
    let mut c = Canvas::new();
    let (plot_w, plot_h) = (WIDTH - MARGIN_L - 20, HEIGHT - MARGIN_T - MARGIN_B);
    let base = MARGIN_T + plot_h;
    // Axes and 25 % gridlines with labels.
    for q in 0..=4 {
        let y = base - plot_h * q / 4;
        c.rect(MARGIN_L, y, plot_w, 1, [210, 210, 210]);
        let label = format!("{} %", q * 25);
        c.text(MARGIN_L - 6 - text_width(&label), y - 4, &label);
    }
    c.rect(MARGIN_L, MARGIN_T, 2, plot_h, [0, 0, 0]);
    c.rect(MARGIN_L, base, plot_w, 2, [0, 0, 0]);
    let slot = plot_w / positions;
    let bar = (slot * 4 / 5) / series.len();
    for p in 0..positions {
        for (k, (_, counts)) in series.iter().enumerate() {
            let total: u64 = counts.iter().sum();
            let frac = if total > 0 {
                counts.get(p).copied().unwrap_or(0) as f64 / total as f64
            } else {
                0.0
            };
            let h = (frac * plot_h as f64).round() as usize;
            let x = MARGIN_L + p * slot + slot / 10 + k * bar;
            c.rect(x, base - h, bar.max(1), h, COLOURS[k]);
        }
        let label = (p + 1).to_string();
        c.text(
            MARGIN_L + p * slot + slot / 2 - text_width(&label) / 2,
            base + 10,
            &label,
        );
    }
    let title = "Sharpest image position in the stack";
    c.text(
        MARGIN_L + plot_w / 2 - text_width(title) / 2,
        base + 28,
        title,
    );
    // Legend, top right.
    for (k, (name, _)) in series.iter().enumerate() {
        let y = MARGIN_T + 4 + k * 16;
        let x = WIDTH - 220;
        c.rect(x, y, 12, 10, COLOURS[k]);
        c.text(x + 18, y + 1, name);
    }
    let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), WIDTH as u32, HEIGHT as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(|e| e.to_string())?;
    w.write_image_data(&c.px).map_err(|e| e.to_string())?;
    w.finish().map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_character_of_the_labels_has_its_own_glyph_in_both_cases() {
        let fallback = glyph('\u{2603}');
        for c in "Sharpest image position in the stack 0123456789 % smart-paper plain".chars() {
            assert_ne!(glyph(c), fallback, "{c:?}");
        }
        assert_ne!(glyph('S'), glyph('s'));
        assert_eq!(glyph(' '), [0; 8]);
    }
}
