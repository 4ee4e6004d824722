//! Where a job's grid puts each site. The server knows the grid's shape (columns, rows, snake
//! order) but not its origin or pitch in steps, which depend on the microscope: both are fitted
//! from the positions already stored, robustly (medians), so one site out of place cannot move
//! the lattice. Uploads far from it are refused; a slide draws a site out of place where the grid
//! says, so no stored position can make a slide larger than its grid.

use bloodscan_protocol::api::Grid;

use crate::validate::Invalid;

/// The largest stage position, steps, any microscope reports on x or y: OpenFlexure's 12 mm of
/// travel at 12 nm a step, counted from either end. Beyond it a position is not a stage's.
pub const MAX_XY_STEPS: i64 = 1_000_000;

/// Steps a site may stray beyond half a pitch from its grid place (rounding, a re-homed stage).
const SLACK_STEPS: f64 = 2.0;

/// A stored site's stage position.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placed {
    /// Site in snake order.
    pub site_index: u32,
    /// Stage x, steps.
    pub x_steps: i64,
    /// Stage y, steps.
    pub y_steps: i64,
}

/// A job's grid and the positions of its stored sites near one site.
#[derive(Debug, Clone, PartialEq)]
pub struct Neighbourhood {
    /// The job's grid.
    pub grid: Grid,
    /// Stored sites near it, in site order.
    pub placed: Vec<Placed>,
    /// The job's site list, when it scans only some of the grid (a rescan).
    pub sites: Option<Vec<u32>>,
}

/// Column and row of a site in the grid's snake order (odd rows run right to left).
pub fn cell(grid: &Grid, site_index: u32) -> (i64, i64) {
    let columns = grid.columns.max(1);
    let (row, k) = (site_index / columns, site_index % columns);
    let col = if row % 2 == 1 { columns - 1 - k } else { k };
    (i64::from(col), i64::from(row))
}

/// One axis of the fitted lattice: position = origin + index × pitch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisFit {
    /// Position of index 0, steps.
    pub origin_steps: f64,
    /// Steps per column (or row); None when the stored sites never differ in it.
    pub pitch_steps: Option<f64>,
    /// Without a pitch, the one column (or row) every stored site is in: only sites there can
    /// be judged on this axis (another row's offset is not known yet).
    pub only_index: Option<i64>,
}

/// The grid's lattice as the stored sites show it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lattice {
    /// Along x, by column.
    pub x: AxisFit,
    /// Along y, by row.
    pub y: AxisFit,
}

fn median(mut values: Vec<f64>) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_unstable_by(f64::total_cmp);
    let n = values.len();
    Some(if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    })
}

/// Fits one axis from (index, position) pairs: the pitch as the median slope over neighbouring
/// pairs (next in scan order, and one row on), the origin as the median intercept.
fn fit_axis(points: &[(i64, i64)], stride: usize) -> Option<AxisFit> {
    let mut slopes = Vec::new();
    for (k, a) in points.iter().enumerate() {
        for b in [points.get(k + 1), points.get(k + stride)]
            .into_iter()
            .flatten()
        {
            if a.0 != b.0 {
                slopes.push((b.1 - a.1) as f64 / (b.0 - a.0) as f64);
            }
        }
    }
    let pitch = median(slopes);
    let slope = pitch.unwrap_or(0.0);
    let origin = median(
        points
            .iter()
            .map(|&(i, p)| p as f64 - i as f64 * slope)
            .collect(),
    )?;
    Some(AxisFit {
        origin_steps: origin,
        pitch_steps: pitch,
        only_index: if pitch.is_none() {
            points.first().map(|p| p.0)
        } else {
            None
        },
    })
}

/// The lattice of `placed` (in any order), or None when nothing is stored.
pub fn fit(grid: &Grid, placed: &[Placed]) -> Option<Lattice> {
    let mut sorted = placed.to_vec();
    sorted.sort_unstable_by_key(|p| p.site_index);
    let cells: Vec<(i64, i64)> = sorted.iter().map(|p| cell(grid, p.site_index)).collect();
    let stride = grid.columns.max(1) as usize;
    let xs: Vec<(i64, i64)> = cells
        .iter()
        .zip(&sorted)
        .map(|(c, p)| (c.0, p.x_steps))
        .collect();
    let ys: Vec<(i64, i64)> = cells
        .iter()
        .zip(&sorted)
        .map(|(c, p)| (c.1, p.y_steps))
        .collect();
    Some(Lattice {
        x: fit_axis(&xs, stride)?,
        y: fit_axis(&ys, stride)?,
    })
}

impl Lattice {
    /// Where the grid puts `site_index`, steps.
    pub fn expected(&self, grid: &Grid, site_index: u32) -> (f64, f64) {
        let (col, row) = cell(grid, site_index);
        let at = |a: &AxisFit, i: i64| a.origin_steps + i as f64 * a.pitch_steps.unwrap_or(0.0);
        (at(&self.x, col), at(&self.y, row))
    }

    /// How far from its grid place `site_index` may lie on each axis, steps: half a pitch
    /// (that axis's, else the other's); None on an axis it cannot be judged on yet (no pitch is
    /// known, or the axis has no pitch and the site is in another row or column than every
    /// stored one).
    pub fn tolerance(&self, grid: &Grid, site_index: u32) -> (Option<f64>, Option<f64>) {
        let half = |a: &AxisFit| a.pitch_steps.map(|p| p.abs() / 2.0 + SLACK_STEPS);
        let (x, y) = (half(&self.x), half(&self.y));
        let (col, row) = cell(grid, site_index);
        let judged =
            |a: &AxisFit, index: i64| a.pitch_steps.is_some() || a.only_index == Some(index);
        (
            x.or(y).filter(|_| judged(&self.x, col)),
            y.or(x).filter(|_| judged(&self.y, row)),
        )
    }

    /// True when `(x, y)` lies within the tolerance of `site_index`'s grid place.
    pub fn holds(&self, grid: &Grid, site_index: u32, x_steps: i64, y_steps: i64) -> bool {
        let (ex, ey) = self.expected(grid, site_index);
        let (tx, ty) = self.tolerance(grid, site_index);
        tx.is_none_or(|t| (x_steps as f64 - ex).abs() <= t)
            && ty.is_none_or(|t| (y_steps as f64 - ey).abs() <= t)
    }
}

/// Checks a new site's stage position: within any stage's travel, and near where the grid puts
/// it given the job's other stored sites (`neighbours`; a stored copy of the same site is left
/// out, since a redo replaces it).
pub fn check(
    grid: &Grid,
    neighbours: &[Placed],
    site_index: u32,
    x_steps: i64,
    y_steps: i64,
) -> Result<(), Invalid> {
    for (field, value) in [("x_steps", x_steps), ("y_steps", y_steps)] {
        if value.unsigned_abs() > MAX_XY_STEPS.unsigned_abs() {
            return Err(Invalid::new(
                field,
                format!("{value} lies outside any stage's travel (±{MAX_XY_STEPS} steps)"),
            ));
        }
    }
    let others: Vec<Placed> = neighbours
        .iter()
        .copied()
        .filter(|p| p.site_index != site_index)
        .collect();
    let Some(lattice) = fit(grid, &others) else {
        return Ok(());
    };
    let (ex, ey) = lattice.expected(grid, site_index);
    let (tx, ty) = lattice.tolerance(grid, site_index);
    for (field, value, expected, tolerance) in
        [("x_steps", x_steps, ex, tx), ("y_steps", y_steps, ey, ty)]
    {
        if let Some(t) = tolerance
            && (value as f64 - expected).abs() > t
        {
            return Err(Invalid::new(
                field,
                format!(
                    "{value} is far from where the job's grid puts site {site_index} \
                     ({expected:.0} ± {t:.0} steps, from the sites stored so far)"
                ),
            ));
        }
    }
    Ok(())
}

/// The stored sites a new site is judged against: up to two rows either side of it.
pub fn neighbourhood(grid: &Grid, site_index: u32) -> std::ops::RangeInclusive<u32> {
    let reach = grid.columns.max(1).saturating_mul(2).saturating_add(1);
    site_index.saturating_sub(reach)..=site_index.saturating_add(reach)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(columns: u32, rows: u32) -> Grid {
        Grid {
            columns,
            rows,
            overlap: 0.4,
        }
    }

    /// Sites of a `columns` × `rows` grid at pitch (600, 450) from (1000, -2000).
    fn honest(g: &Grid) -> Vec<Placed> {
        (0..g.sites())
            .map(|i| {
                let (c, r) = cell(g, i);
                Placed {
                    site_index: i,
                    x_steps: 1000 + 600 * c,
                    y_steps: -2000 + 450 * r,
                }
            })
            .collect()
    }

    #[test]
    fn snake_order_reverses_odd_rows() {
        let g = grid(3, 2);
        let cells: Vec<_> = (0..6).map(|i| cell(&g, i)).collect();
        assert_eq!(cells, [(0, 0), (1, 0), (2, 0), (2, 1), (1, 1), (0, 1)]);
    }

    #[test]
    fn the_lattice_is_fitted_through_one_site_out_of_place() {
        let g = grid(4, 4);
        let mut sites = honest(&g);
        sites[5].x_steps = 200_000;
        let lattice = fit(&g, &sites).unwrap();
        assert_eq!(lattice.x.pitch_steps, Some(600.0));
        assert_eq!(lattice.y.pitch_steps, Some(450.0));
        assert_eq!(
            lattice.expected(&g, 5),
            (1000.0 + 600.0 * 2.0, -2000.0 + 450.0)
        );
        assert!(!lattice.holds(&g, 5, 200_000, -1550));
        assert!(lattice.holds(&g, 6, 1600, -1550));
    }

    #[test]
    fn a_site_far_from_its_grid_place_is_refused_naming_the_field() {
        // The reproduction: a 2 × 2 job, sites at (0, 0) and (10, 10), then (200000, 200000).
        let g = grid(2, 2);
        let stored = [
            Placed {
                site_index: 0,
                x_steps: 0,
                y_steps: 0,
            },
            Placed {
                site_index: 1,
                x_steps: 10,
                y_steps: 10,
            },
        ];
        let e = check(&g, &stored, 2, 200_000, 200_000).unwrap_err();
        assert_eq!(e.field, "x_steps", "{e:?}");
        // Where the grid puts it is fine (a new row's offset is not known yet); so is any
        // position while too little is stored.
        check(&g, &stored, 2, 10, 400).unwrap();
        // On the stored row, y is judged too.
        let wide = grid(3, 2);
        assert_eq!(
            check(&wide, &stored, 2, 20, 400).unwrap_err().field,
            "y_steps"
        );
        check(&g, &stored[..1], 1, 200_000, 200_000).unwrap();
        // A redo of a stored site is judged without its old copy.
        check(&g, &stored, 1, 12, 0).unwrap();
    }

    #[test]
    fn positions_beyond_any_travel_are_refused() {
        let g = grid(2, 2);
        for (x, y, field) in [(i64::MAX, 0, "x_steps"), (0, i64::MIN, "y_steps")] {
            assert_eq!(check(&g, &[], 0, x, y).unwrap_err().field, field);
        }
        check(&g, &[], 0, MAX_XY_STEPS, -MAX_XY_STEPS).unwrap();
    }

    #[test]
    fn every_honest_site_of_a_grid_passes_against_its_neighbours() {
        let g = grid(7, 5);
        let sites = honest(&g);
        for s in &sites {
            let range = neighbourhood(&g, s.site_index);
            let near: Vec<Placed> = sites
                .iter()
                .copied()
                .filter(|p| range.contains(&p.site_index) && p.site_index < s.site_index)
                .collect();
            check(&g, &near, s.site_index, s.x_steps, s.y_steps).unwrap();
        }
    }
}
