//! Capture failures of the Pi camera, found from the image alone: a readout glitch leaves a
//! one-pixel dark line with white specks across part of a row, uncorrelated with the scene (the
//! paper's Fig. S-series). A still carrying one has a JPEG size that says nothing about focus.

use crate::image::GreyImage;

/// A readout line found in a still.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadoutLine {
    /// Its row.
    pub row: usize,
    /// First column.
    pub start: usize,
    /// Length, pixels.
    pub len: usize,
}

impl std::fmt::Display for ReadoutLine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "a readout line in row {}, columns {}–{}",
            self.row,
            self.start,
            self.start + self.len - 1
        )
    }
}

/// A line pixel is this much darker than both the pixels above and below it…
const DARK_RATIO: f32 = 0.5;
/// …or a white speck: this much brighter than both, and near saturation.
const SPECK_RISE: f32 = 60.0;
/// Specks are near white.
const SPECK_MIN: f32 = 200.0;
/// Gaps of up to this many ordinary pixels do not break a line (JPEG ringing).
const MAX_GAP: usize = 2;
/// Most of a line is dark; specks are the minority.
const MIN_DARK_FRACTION: f32 = 0.6;

/// The longest readout line in `img` at least `min_len` pixels long (a twentieth of the width
/// is a good bound: the glitch spans ~590 of 3280 pixels), if any. Natural structure is blurred
/// over several rows, so a feature one row tall and far darker than both its neighbours along
/// its whole length is not in the scene.
pub fn readout_line(img: &GreyImage, min_len: usize) -> Option<ReadoutLine> {
    let (w, h) = (img.width(), img.height());
    if h < 3 || w == 0 {
        return None;
    }
    let p = img.pixels();
    let min_len = min_len.max(3);
    let mut best: Option<ReadoutLine> = None;
    for y in 1..h - 1 {
        let (above, row, below) = (
            &p[(y - 1) * w..y * w],
            &p[y * w..(y + 1) * w],
            &p[(y + 1) * w..(y + 2) * w],
        );
        // (start, last line pixel, dark pixels, line pixels) of the run being built.
        let mut run: Option<(usize, usize, usize, usize)> = None;
        let mut close = |run: &mut Option<(usize, usize, usize, usize)>| {
            if let Some((start, last, dark, line)) = run.take() {
                let len = last + 1 - start;
                if len >= min_len
                    && dark as f32 >= MIN_DARK_FRACTION * line as f32
                    && best.is_none_or(|b| len > b.len)
                {
                    best = Some(ReadoutLine { row: y, start, len });
                }
            }
        };
        for x in 0..w {
            // Against both neighbours: the edge of a dark feature is dark on one side only.
            let dark = row[x] < DARK_RATIO * above[x].min(below[x]);
            let speck = row[x] > above[x].max(below[x]) + SPECK_RISE && row[x] >= SPECK_MIN;
            if dark || speck {
                match &mut run {
                    Some((_, last, d, l)) if x - *last <= MAX_GAP + 1 => {
                        *last = x;
                        *d += usize::from(dark);
                        *l += 1;
                    }
                    _ => {
                        close(&mut run);
                        run = Some((x, x, usize::from(dark), 1));
                    }
                }
            }
        }
        close(&mut run);
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth, textured field like a defocused smear: no row differs sharply from its
    /// neighbours.
    fn field(w: usize, h: usize) -> Vec<f32> {
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                170.0 + 30.0 * (x / 9.0).sin() * (y / 7.0).cos()
            })
            .collect()
    }

    #[test]
    fn a_dark_line_with_specks_is_found_where_it_is() {
        let (w, h) = (200, 60);
        let mut p = field(w, h);
        for x in 40..120 {
            p[31 * w + x] = if x % 7 == 0 { 255.0 } else { 10.0 };
        }
        let img = GreyImage::new(w, h, p).unwrap_or_else(|e| panic!("{e}"));
        let line = readout_line(&img, 10).unwrap_or_else(|| panic!("no line found"));
        assert_eq!(
            line,
            ReadoutLine {
                row: 31,
                start: 40,
                len: 80
            }
        );
        assert_eq!(line.to_string(), "a readout line in row 31, columns 40–119");
    }

    #[test]
    fn a_clean_field_and_a_thick_dark_band_are_not_lines() {
        let (w, h) = (200, 60);
        let clean = GreyImage::new(w, h, field(w, h)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(readout_line(&clean, 10), None);
        // A real dark feature spans several rows: no single row is far darker than both
        // neighbours.
        let mut p = field(w, h);
        for y in 20..26 {
            for x in 30..150 {
                p[y * w + x] = 20.0;
            }
        }
        let band = GreyImage::new(w, h, p).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(readout_line(&band, 10), None);
    }

    #[test]
    fn a_line_shorter_than_the_bound_is_ignored() {
        let (w, h) = (200, 60);
        let mut p = field(w, h);
        for x in 40..48 {
            p[10 * w + x] = 5.0;
        }
        let img = GreyImage::new(w, h, p).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(readout_line(&img, 10), None);
        assert!(readout_line(&img, 5).is_some());
    }
}
