//! What one site teaches the next: the learned offset of the sweep's prediction, the focal
//! plane through the focused sites, and the last sites' fitted peaks.

/// What one site leaves for the next (the `smart` improvements' memory); persisted by the agent
/// so a resumed scan keeps what it learned.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SiteMemory {
    /// Learned (stack-fitted peak − sweep prediction), steps.
    pub offset_steps: Option<f64>,
    /// Focused sites so far: (x, y, z) steps.
    pub focused: Vec<(i64, i64, f64)>,
    /// The sharpest still's JPEG size of each JPEG-judged accepted stack, bytes: what focus
    /// looks like on this slide, for judging a stack the sweep placed on weak evidence.
    #[serde(default)]
    pub focus_still_bytes: Vec<f64>,
    /// The stage's z speed as the last moves measured it, steps/s: what sweeps are paced by.
    #[serde(default)]
    pub stage_speed_steps_per_s: Option<f64>,
    /// The JPEG-size peak's width as the last accepted site's sweep measured it, steps: what
    /// the next sites' sweeps are paced for.
    #[serde(default)]
    pub peak_fwhm_steps: Option<f64>,
    /// How far the stack's achromatic peak lay from the stain's where a site found them
    /// disagreeing, µm (achromatic − stain): from then on stacks are judged by the stain.
    #[serde(default)]
    pub stain_disagreement_um: Option<f64>,
    /// The least height above a site's focus at which the objective met the slide, steps:
    /// no later command goes within a margin of it.
    #[serde(default)]
    pub strike_above_focus_steps: Option<f64>,
    /// The z step the last full sweep's peak width implied, µm, and that peak's width, steps.
    #[serde(default)]
    pub z_step_implied: Option<(f64, f64)>,
    /// How far each site's fitted peak lay from the neighbour prediction made before its sweep,
    /// steps (none where there was no prediction, or the site was not accepted): what lets a
    /// site skip its sweep.
    #[serde(default)]
    pub prediction_errors_steps: Vec<Option<f64>>,
    /// The sharpest still's stain sharpness of each stain-judged accepted stack: what the
    /// stained structures look like at focus on this slide.
    #[serde(default)]
    pub focus_stain: Vec<f64>,
}

impl SiteMemory {
    /// The focal plane z = a + b·x + c·y through the focused sites (least squares), if ≥ 3.
    pub fn predict_z(&self, x_steps: i64, y_steps: i64) -> Option<f64> {
        let plane = self.plane()?;
        Some(plane(x_steps, y_steps))
    }

    /// Focus at (x, y) from the neighbour in time: the last focused site's fitted peak, carried
    /// to (x, y) along the focal plane's slope; before the plane is known, the trend of the last
    /// sites ([`Self::predict_recent`]). The slide's unevenness between neighbours is what is
    /// left, and a stack's fitted peak is good to a step or two, so this beats both a plane
    /// through the last few sites (whose extrapolation multiplies their noise) and the whole
    /// plane (which misses the unevenness).
    pub fn predict_next(&self, x_steps: i64, y_steps: i64) -> Option<f64> {
        let &(x0, y0, z0) = self.focused.last()?;
        match self.plane() {
            Some(plane) => Some(z0 + plane(x_steps, y_steps) - plane(x0, y0)),
            None => self.predict_recent(x_steps, y_steps),
        }
    }

    /// The median sharpest-still size of the last [`RECENT_SITES`] JPEG-judged stacks, bytes.
    pub fn focus_still_reference(&self) -> Option<f64> {
        median_of_recent(&self.focus_still_bytes)
    }

    /// The median sharpest stain sharpness of the last [`RECENT_SITES`] stain-judged stacks.
    pub fn focus_stain_reference(&self) -> Option<f64> {
        median_of_recent(&self.focus_stain)
    }

    /// The least-squares focal plane through the focused sites, as a function of (x, y).
    fn plane(&self) -> Option<impl Fn(i64, i64) -> f64 + use<>> {
        if self.focused.len() < 3 {
            return None;
        }
        // Normal equations of a 3-parameter plane: well conditioned after centring.
        let n = self.focused.len() as f64;
        let (mx, my) = (
            self.focused.iter().map(|p| p.0 as f64).sum::<f64>() / n,
            self.focused.iter().map(|p| p.1 as f64).sum::<f64>() / n,
        );
        let mut m = nalgebra::Matrix3::<f64>::zeros();
        let mut r = nalgebra::Vector3::<f64>::zeros();
        for &(x, y, z) in &self.focused {
            let b = nalgebra::Vector3::new(1.0, x as f64 - mx, y as f64 - my);
            m += b * b.transpose();
            r += z * b;
        }
        // Collinear sites (one row of the snake) leave the plane undetermined: no prediction,
        // and the sweep stays centred on the previous height.
        let c = m
            .lu()
            .solve(&r)
            .filter(|c| c.iter().all(|v| v.is_finite()))?;
        Some(move |x: i64, y: i64| c[0] + c[1] * (x as f64 - mx) + c[2] * (y as f64 - my))
    }

    /// Focus at (x, y) from the most recent focused sites alone (the nearest in a snake, and
    /// the nearest in time, so drift is in the trend): a least-squares plane through the last
    /// [`RECENT_SITES`], reduced to a line when they lie in a row and to the last height when
    /// there is one. A stack's fitted peak is good to a step or two, a sweep's prediction to
    /// ten, so this is the better guess whenever the surface is smooth between neighbours.
    pub fn predict_recent(&self, x_steps: i64, y_steps: i64) -> Option<f64> {
        let recent = &self.focused[self.focused.len().saturating_sub(RECENT_SITES)..];
        let n = recent.len();
        if n == 0 {
            return None;
        }
        let (mx, my, mz) = recent.iter().fold((0.0, 0.0, 0.0), |(a, b, c), p| {
            (
                a + p.0 as f64 / n as f64,
                b + p.1 as f64 / n as f64,
                c + p.2 / n as f64,
            )
        });
        let design = nalgebra::DMatrix::from_fn(n, 2, |i, j| {
            if j == 0 {
                recent[i].0 as f64 - mx
            } else {
                recent[i].1 as f64 - my
            }
        });
        let z = nalgebra::DVector::from_fn(n, |i, _| recent[i].2 - mz);
        // The minimum-norm solution: a direction the sites do not span gets no slope.
        let slope = design.svd(true, true).solve(&z, 1e-9).ok()?;
        let guess = mz + slope[0] * (x_steps as f64 - mx) + slope[1] * (y_steps as f64 - my);
        guess.is_finite().then_some(guess)
    }
}

/// The median of the last [`RECENT_SITES`] finite values.
fn median_of_recent(values: &[f64]) -> Option<f64> {
    let recent = &values[values.len().saturating_sub(RECENT_SITES)..];
    let mut v: Vec<f64> = recent.iter().copied().filter(|b| b.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => None,
        n if n % 2 == 1 => Some(v[n / 2]),
        n => Some(0.5 * (v[n / 2 - 1] + v[n / 2])),
    }
}

/// Focused sites the local prediction draws on.
pub const RECENT_SITES: usize = 4;

#[cfg(test)]
mod tests {
    use super::*;

    fn memory(focused: &[(i64, i64, f64)]) -> SiteMemory {
        SiteMemory {
            offset_steps: None,
            focused: focused.to_vec(),
            focus_still_bytes: Vec::new(),
            stage_speed_steps_per_s: None,
            peak_fwhm_steps: None,
            stain_disagreement_um: None,
            strike_above_focus_steps: None,
            z_step_implied: None,
            prediction_errors_steps: Vec::new(),
            focus_stain: Vec::new(),
        }
    }

    #[test]
    fn a_memory_saved_before_it_kept_still_sizes_still_loads() {
        // An agent's state file from the release before: no `focus_still_bytes`.
        let old = r#"{"offset_steps":12.5,"focused":[[0,0,300.0]]}"#;
        let m: SiteMemory = serde_json::from_str(old).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(m.focused, vec![(0, 0, 300.0)]);
        assert_eq!(m.focus_still_reference(), None);
    }

    #[test]
    fn the_focus_still_reference_is_the_median_of_the_recent_sites() {
        let mut m = memory(&[]);
        assert_eq!(m.focus_still_reference(), None);
        m.focus_still_bytes = vec![1.0e6, 100.0, 300.0, 200.0, 250.0];
        // The oldest is forgotten; the median of the last four is between 200 and 250.
        assert_eq!(m.focus_still_reference(), Some(225.0));
        m.focus_still_bytes = vec![100.0, f64::NAN, 300.0];
        assert_eq!(m.focus_still_reference(), Some(200.0));
    }

    #[test]
    fn the_recent_prediction_follows_a_row_and_a_plane() {
        assert_eq!(memory(&[]).predict_recent(0, 0), None);
        assert_eq!(
            memory(&[(5, 5, 300.0)]).predict_recent(100, -40),
            Some(300.0)
        );
        // A row of a snake: a line in x, no slope invented along y.
        let row = memory(&[(0, 0, 100.0), (10, 0, 110.0), (20, 0, 120.0)]);
        let z = row.predict_recent(30, 50).unwrap_or(f64::NAN);
        assert!((z - 130.0).abs() < 1e-9, "{z}");
        // A tilted plane through the last four; older sites are forgotten.
        let plane = memory(&[
            (1000, 1000, -9999.0),
            (0, 0, 0.0),
            (10, 0, 20.0),
            (0, 10, -10.0),
            (10, 10, 10.0),
        ]);
        let z = plane.predict_recent(20, 20).unwrap_or(f64::NAN);
        assert!((z - 20.0).abs() < 1e-9, "{z}");
    }

    #[test]
    fn the_next_prediction_carries_the_last_peak_along_the_plane() {
        assert_eq!(memory(&[]).predict_next(0, 0), None);
        // In the first row the plane is undetermined: the row's trend.
        let row = memory(&[(0, 0, 100.0), (10, 0, 110.0), (20, 0, 120.0)]);
        let z = row.predict_next(30, 0).unwrap_or(f64::NAN);
        assert!((z - 130.0).abs() < 1e-9, "{z}");
        // A plane of slope 1 in x with one site 6 steps above it: the next site keeps the
        // last site's unevenness and follows the slope.
        let plane = memory(&[(0, 0, 0.0), (10, 0, 10.0), (0, 10, 0.0), (10, 10, 16.0)]);
        let slope_x =
            plane.predict_z(1, 0).unwrap_or(f64::NAN) - plane.predict_z(0, 0).unwrap_or(0.0);
        let z = plane.predict_next(20, 10).unwrap_or(f64::NAN);
        assert!((z - (16.0 + 10.0 * slope_x)).abs() < 1e-9, "{z}");
        assert!(slope_x > 1.0, "the plane's slope is {slope_x}");
    }

    #[test]
    fn the_focal_plane_needs_three_sites_off_one_line() {
        assert_eq!(memory(&[(0, 0, 1.0), (1, 0, 2.0)]).predict_z(2, 0), None);
        let row = memory(&[(0, 0, 1.0), (1, 0, 2.0), (2, 0, 3.0)]);
        assert_eq!(
            row.predict_z(3, 5),
            None,
            "collinear sites leave y undetermined"
        );
        let plane = memory(&[(0, 0, 0.0), (10, 0, 10.0), (0, 10, 5.0)]);
        let z = plane.predict_z(10, 10).unwrap_or(f64::NAN);
        assert!((z - 15.0).abs() < 1e-9, "{z}");
    }
}
