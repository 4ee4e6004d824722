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
const SCALE: usize = 2;

/// 3×5 glyphs for the characters the figure needs; rows top to bottom, bits left to right.
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 3, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '%' => [5, 1, 2, 4, 5],
        '-' => [0, 0, 7, 0, 0],
        'a' => [0, 7, 1, 7, 7],
        'e' => [7, 5, 7, 4, 7],
        'f' => [3, 4, 7, 4, 4],
        'i' => [2, 0, 2, 2, 2],
        'l' => [4, 4, 4, 4, 6],
        'm' => [0, 7, 7, 5, 5],
        'n' => [0, 6, 5, 5, 5],
        'o' => [0, 7, 5, 5, 7],
        'p' => [7, 5, 7, 4, 4],
        'r' => [0, 7, 4, 4, 4],
        's' => [7, 4, 7, 1, 7],
        't' => [4, 7, 4, 4, 3],
        'u' => [0, 5, 5, 5, 7],
        'c' => [0, 7, 4, 4, 7],
        'g' => [7, 5, 7, 1, 7],
        'h' => [4, 4, 7, 5, 5],
        'k' => [4, 5, 6, 5, 5],
        'x' => [0, 5, 2, 2, 5],
        ' ' => [0; 5],
        _ => [7, 7, 7, 7, 7],
    }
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
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        self.rect(
                            x + (k * 4 + col) * SCALE,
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
        c.text(MARGIN_L - 36, y - 4, &format!("{}%", q * 25));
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
        c.text(
            MARGIN_L + p * slot + slot / 2 - 3,
            base + 10,
            &(p + 1).to_string(),
        );
    }
    c.text(
        MARGIN_L + plot_w / 2 - 80,
        base + 30,
        "sharpest image position",
    );
    // Legend, top right.
    for (k, (name, _)) in series.iter().enumerate() {
        let y = MARGIN_T + 4 + k * 16;
        let x = WIDTH - 220;
        c.rect(x, y, 12, 10, COLOURS[k]);
        c.text(x + 18, y, &name.to_lowercase());
    }
    let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), WIDTH as u32, HEIGHT as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(|e| e.to_string())?;
    w.write_image_data(&c.px).map_err(|e| e.to_string())?;
    w.finish().map_err(|e| e.to_string())
}
