//! Where a scan's tiles go when its stored sites are laid out as a mosaic (the review page and
//! the Rerun recording draw the same layout).

/// One tile's size in stage steps: the grid pitch on each axis divided by the part of the field
/// neighbours do not share, `1 − overlap`. A single row or column takes the other axis from the
/// Pi camera's 4:3 frame; a single site is 4 × 3.
pub fn tile_steps(sites: &[(i64, i64)], overlap: f64) -> (f64, f64) {
    let keep = (1.0 - overlap).max(0.05);
    let px = pitch(sites.iter().map(|s| s.0).collect()).map(|p| p / keep);
    let py = pitch(sites.iter().map(|s| s.1).collect()).map(|p| p / keep);
    match (px, py) {
        (Some(w), Some(h)) => (w, h),
        (Some(w), None) => (w, w * 0.75),
        (None, Some(h)) => (h / 0.75, h),
        (None, None) => (4.0, 3.0),
    }
}

/// The smallest non-zero spacing between distinct values.
fn pitch(mut values: Vec<i64>) -> Option<f64> {
    values.sort_unstable();
    values.dedup();
    values
        .windows(2)
        .map(|w| (w[1] - w[0]) as f64)
        .filter(|d| *d > 0.0)
        .reduce(f64::min)
}

#[cfg(test)]
mod tests {
    use super::tile_steps;

    #[test]
    fn a_tile_is_the_pitch_over_the_unshared_part_of_the_field() {
        let grid: Vec<(i64, i64)> = [(0, 0), (600, 0), (1200, 0), (0, 450), (600, 450)].into();
        assert_eq!(tile_steps(&grid, 0.4), (1000.0, 750.0));
        // One row: the height follows the 4:3 frame; one column: the width does.
        assert_eq!(tile_steps(&[(0, 0), (600, 0)], 0.4), (1000.0, 750.0));
        assert_eq!(tile_steps(&[(0, 0), (0, 450)], 0.4), (1000.0, 750.0));
        assert_eq!(tile_steps(&[(5, 5)], 0.4), (4.0, 3.0));
    }
}
