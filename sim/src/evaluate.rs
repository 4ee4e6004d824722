//! Evaluation of focus methods on the simulator against ground truth: the paper's comparison
//! (position of the sharpest image in the stack) and true focus errors, per method.

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use bloodscan_microscope::device::Rig;
use bloodscan_microscope::procedures::method::MethodFocus;
use bloodscan_protocol::{Method, StackDiagnostics, StackOutcome};
use serde::Serialize;
use thiserror::Error;

use crate::scenario::Scenario;
pub use crate::via::{self, Via};
use crate::{SimMicroscope, SimTruth};
use bloodscan_microscope::hardware::{
    Camera, Clock, HardwareError, PreviewFrame, Resolution, Steps3, Still,
};
use bloodscan_microscope::procedures::Hardware;
use bloodscan_microscope::procedures::autofocus::FastAutofocus;
use bloodscan_microscope::procedures::scan::{
    MAX_SITES, ScanPlan, SiteFocus, SiteResult, TakenStill, run_scan,
};
use bloodscan_microscope::procedures::sink::{self, Flow};
use bloodscan_microscope::procedures::stack::StackSettings;

/// A focus method the evaluation can run: a scan's [`Method`], or one autofocus routine alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EvalMethod {
    /// A method a scan runs at every site.
    Scan(Method),
    /// OpenFlexure's 7-point Laplacian autofocus alone (for its duration and accuracy).
    AutofocusLaplacian,
    /// OpenFlexure's JPEG-size fast autofocus alone.
    AutofocusFast,
}

impl EvalMethod {
    /// Every method, in the order comparisons draw them.
    pub const ALL: [EvalMethod; 5] = [
        EvalMethod::Scan(Method::Plain),
        EvalMethod::Scan(Method::SmartPaper),
        EvalMethod::Scan(Method::Smart),
        EvalMethod::AutofocusLaplacian,
        EvalMethod::AutofocusFast,
    ];

    /// The stable name (a scan method's is its wire name).
    pub fn name(self) -> &'static str {
        match self {
            EvalMethod::Scan(m) => m.name(),
            EvalMethod::AutofocusLaplacian => "autofocus-laplacian",
            EvalMethod::AutofocusFast => "autofocus-fast",
        }
    }

    /// True for the autofocus-only methods, which take no stack.
    pub fn is_autofocus_only(self) -> bool {
        !matches!(self, EvalMethod::Scan(_))
    }
}

impl fmt::Display for EvalMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl Serialize for EvalMethod {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

impl FromStr for EvalMethod {
    type Err = EvaluateError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        EvalMethod::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                let known = EvalMethod::ALL.map(EvalMethod::name).join(", ");
                EvaluateError::Invalid(format!("unknown method `{s}` (known: {known})"))
            })
    }
}

/// Why an evaluation could not run.
#[derive(Debug, Error)]
pub enum EvaluateError {
    /// Bad arguments, caught before any motion.
    #[error("{0}")]
    Invalid(String),
    /// The simulated hardware refused something outside a site's procedure.
    #[error("simulated hardware: {0}")]
    Hardware(#[from] HardwareError),
    /// The scan itself could not proceed (between sites).
    #[error("scan: {0}")]
    Procedure(#[from] bloodscan_microscope::procedures::ProcedureError),
    /// Writing results failed.
    #[error("cannot write {path}: {message}")]
    Write {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
}

/// A camera that notes the true defocus at each still's exposure (for the evaluation only).
///
/// Scans keep full-resolution stills; rendering those would make an evaluation slow, so stills
/// are rendered at 832×624 (same field, same defocus) and the difference in capture time is
/// charged to the clock, so modelled durations are those of a full-resolution scan.
struct TruthTap {
    inner: Box<dyn Camera + Send>,
    truth: SimTruth,
    /// The virtual clock to charge `extra_still_s` to (none through a device double).
    clock: Option<crate::SimClock>,
    extra_still_s: f64,
    /// (capture time, true defocus) of every still, shared with the scan's callback.
    log: std::rc::Rc<std::cell::RefCell<Vec<(f64, f64)>>>,
}

impl Camera for TruthTap {
    fn capture_still(&mut self, resolution: Resolution) -> Result<Still, HardwareError> {
        let defocus = self.truth.defocus_um();
        let still = self.inner.capture_still(resolution)?;
        if let Some(clock) = &self.clock {
            clock.sleep(self.extra_still_s);
        }
        self.log.borrow_mut().push((still.t_s, defocus));
        Ok(still)
    }
    fn next_preview_frame(&mut self) -> Result<PreviewFrame, HardwareError> {
        self.inner.next_preview_frame()
    }
    fn preview_frame_since(&mut self, since_s: f64) -> Result<PreviewFrame, HardwareError> {
        self.inner.preview_frame_since(since_s)
    }
    fn preview_rate_hz(&self) -> Option<f64> {
        self.inner.preview_rate_hz()
    }
    fn preview_resolution(&self) -> Resolution {
        self.inner.preview_resolution()
    }
}

/// One evaluated stack (a row of `stacks.csv`).
#[derive(Debug, Clone, Serialize)]
pub struct StackRow {
    /// Site number in scan order.
    pub site: usize,
    /// Site x, steps.
    pub x_steps: i64,
    /// Site y, steps.
    pub y_steps: i64,
    /// How the procedure ended.
    pub outcome: StackOutcome,
    /// Position of the largest JPEG size in the final stack.
    pub sharpest_index: Option<u32>,
    /// Position of the image marked focused.
    pub focused_index: Option<u32>,
    /// True |defocus| of the focused image, µm.
    pub focus_error_um: Option<f64>,
    /// True defocus (signed) of the focused image, µm.
    pub focus_defocus_um: Option<f64>,
    /// True |defocus| of the final stack's image nearest focus, µm (none without a stack).
    pub nearest_image_um: Option<f64>,
    /// Restarts.
    pub restarts: u32,
    /// Extensions.
    pub extensions: u32,
    /// Warnings raised.
    pub warnings: usize,
    /// Modelled duration of the site including the x/y move, s.
    pub modelled_s: f64,
    /// Modelled duration of the focus procedure alone, s.
    pub procedure_s: f64,
    /// Where the procedure's time went (procedures that say).
    pub time_spent: Option<bloodscan_protocol::TimeSpent>,
}

/// Mean modelled time per site by what it was spent on, s.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SiteTime {
    /// Moving x/y to the site (and whatever the scan does between sites).
    pub xy_move_s: f64,
    /// Sweeps and the Laplacian search.
    pub sweeps_s: f64,
    /// Stack stills: step up, settle, capture, preview frame.
    pub stills_s: f64,
    /// Other z moves.
    pub z_moves_s: f64,
    /// Decisions.
    pub decisions_s: f64,
    /// The rest of the procedure (procedures that give no breakdown).
    pub other_s: f64,
}

/// Median, 95th percentile and maximum.
#[derive(Debug, Clone, Serialize)]
pub struct Spread {
    /// 50th percentile.
    pub median: f64,
    /// 95th percentile.
    pub p95: f64,
    /// Largest.
    pub max: f64,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// Method name.
    pub method: EvalMethod,
    /// Stacks evaluated.
    pub stacks: usize,
    /// Counts of the sharpest image's position (the paper's comparison figure).
    pub sharpest_index_histogram: Vec<u64>,
    /// Fraction with the sharpest image in the central three.
    pub central_three_fraction: f64,
    /// Fraction with the sharpest image exactly central.
    pub exact_centre_fraction: f64,
    /// True error of the chosen image.
    pub focus_error_um: Spread,
    /// Fraction of chosen images within half the depth of field of true focus.
    pub within_half_dof_fraction: f64,
    /// Stacks accepted without a warning whose chosen image missed focus (beyond one depth of
    /// field): the failures nobody is told about.
    pub unflagged_misses: usize,
    /// Stacks flagged for review: accepted with a warning, or not accepted.
    pub flagged: usize,
    /// Stacks accepted though every image of them lies beyond the depth of field: a stack of
    /// nothing called focused.
    pub accepted_out_of_focus: usize,
    /// Sites reported as holding no sample.
    pub no_sample: usize,
    /// Restarts in all.
    pub restarts: u64,
    /// Extensions in all.
    pub extensions: u64,
    /// Failsafe trips in all.
    pub failsafe_trips: usize,
    /// Warnings in all.
    pub warnings: usize,
    /// Sites whose procedure failed.
    pub failed: usize,
    /// Mean modelled time per site (procedure and x/y move), s.
    pub modelled_s_per_site: f64,
    /// Mean modelled time of the focus procedure alone, s.
    pub procedure_s_mean: f64,
    /// Its standard deviation, s.
    pub procedure_s_sd: f64,
    /// A 10 × 10 scan of these stacks at that rate, minutes.
    pub modelled_min_per_10x10_scan: f64,
    /// Where a site's time goes, mean per site.
    pub time_per_site: SiteTime,
    /// Images per stack.
    pub images: usize,
    /// Their spacing, steps.
    pub dz_steps: i64,
    /// Depth of field used for the thresholds, µm.
    pub depth_of_field_um: f64,
    /// The seed.
    pub seed: u64,
    /// Wall-clock time of the evaluation, s.
    pub wall_s: f64,
}

/// The simulated microscope as the procedures will drive it, and what keeps its doubles alive.
struct UnderTest {
    rig: Rig,
    truth: SimTruth,
    sim_clock: Option<crate::SimClock>,
    _doubles: Option<via::Served>,
}

fn under_test(microscope: SimMicroscope, via: Via) -> Result<UnderTest, EvaluateError> {
    let truth = microscope.truth();
    if via == Via::Direct {
        let clock = microscope.clock();
        let rig = microscope.rig();
        return Ok(UnderTest {
            rig,
            truth,
            sim_clock: Some(clock),
            _doubles: None,
        });
    }
    let opening = |e: HardwareError| EvaluateError::Invalid(format!("{via:?}: {e}"));
    let served = via::serve(microscope, via).map_err(opening)?;
    let rig = served.device.open().map_err(opening)?;
    Ok(UnderTest {
        rig,
        truth,
        sim_clock: None,
        _doubles: Some(served),
    })
}

/// The stack each site takes, as a job asks for it: images and their spacing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct StackShape {
    /// Images per stack: odd, 3–31 (what the API accepts).
    pub images: usize,
    /// Spacing, steps: 1–200 (what the API accepts).
    pub dz_steps: i64,
}

impl Default for StackShape {
    fn default() -> Self {
        let s = StackSettings::default();
        Self {
            images: s.images,
            dz_steps: s.dz_steps,
        }
    }
}

impl StackShape {
    /// Refuses a shape no job could ask for, before anything moves.
    pub fn validate(&self) -> Result<(), EvaluateError> {
        if !(3..=31).contains(&self.images) || self.images.is_multiple_of(2) {
            return Err(EvaluateError::Invalid(format!(
                "--images must be odd, 3–31, got {}",
                self.images
            )));
        }
        if !(1..=200).contains(&self.dz_steps) {
            return Err(EvaluateError::Invalid(format!(
                "--dz-steps must be 1–200, got {}",
                self.dz_steps
            )));
        }
        Ok(())
    }
}

/// Runs `method` over `sites` sites of `scenario` with the default stack, reproducibly from
/// `seed`; `progress(done, total)` after each site.
pub fn evaluate(
    scenario: &Scenario,
    method: EvalMethod,
    sites: usize,
    seed: u64,
    progress: impl FnMut(usize, usize),
) -> Result<(Vec<StackRow>, Vec<StackDiagnostics>, Summary), EvaluateError> {
    evaluate_via(
        scenario,
        method,
        sites,
        seed,
        StackShape::default(),
        Via::Direct,
        progress,
    )
}

/// [`evaluate`] with stacks of `shape` and the procedures reaching the simulator `via` a
/// backend and its double.
/// Through a double, durations are real seconds at the double's speed and frames are
/// rendered as the clock demands, so outcomes match the direct run within noise, not exactly.
pub fn evaluate_via(
    scenario: &Scenario,
    method: EvalMethod,
    sites: usize,
    seed: u64,
    shape: StackShape,
    via: Via,
    mut progress: impl FnMut(usize, usize),
) -> Result<(Vec<StackRow>, Vec<StackDiagnostics>, Summary), EvaluateError> {
    shape.validate()?;
    if sites == 0 || sites > MAX_SITES as usize {
        return Err(EvaluateError::Invalid(format!(
            "--sites must be 1–{MAX_SITES}, got {sites}"
        )));
    }
    let wall = std::time::Instant::now();
    let mut scenario = scenario.clone();
    scenario.seed = seed;
    let dof = scenario.optics.depth_of_field_um();
    let UnderTest {
        rig,
        truth,
        sim_clock,
        _doubles,
    } = under_test(SimMicroscope::new(scenario.clone()), via)?;
    let Rig {
        mut stage,
        camera,
        clock,
        fov_um,
        xy_step_um,
        z_step_um,
        clearance_um,
    } = rig;
    let log = std::rc::Rc::new(std::cell::RefCell::new(Vec::new()));
    let mut camera = TruthTap {
        inner: camera,
        truth: truth.clone(),
        clock: sim_clock,
        // Stack stills are kept at full resolution; an autofocus scores 832×624 frames.
        extra_still_s: if method.is_autofocus_only() {
            0.0
        } else {
            (scenario.timing.still_full_s - scenario.timing.still_small_s).max(0.0)
        },
        log: log.clone(),
    };
    let side = (sites as f64).sqrt().ceil() as u32;
    let plan = ScanPlan {
        nx: side,
        ny: side,
        overlap: 0.4,
        fov_um,
        xy_step_um,
        centre: Steps3::default(),
    };
    let grid = plan
        .sites(&stage.travel())
        .map_err(|e| EvaluateError::Invalid(e.to_string()))?;
    let mut focus = match method {
        EvalMethod::Scan(m) => EvalFocus::Scan(Box::new(
            MethodFocus::configured(m, Resolution::DOWNSAMPLED, shape.images, shape.dz_steps)
                .with_z_stage(z_step_um, clearance_um),
        )),
        other => EvalFocus::AutofocusOnly(other),
    };
    let (mut rows, mut diags) = (Vec::with_capacity(sites), Vec::with_capacity(sites));
    let (mut seen, mut t_prev) = (0usize, clock.now_s());
    let z0_steps = stage.position()?.z_steps;
    let mut hw = Hardware {
        stage: stage.as_mut(),
        camera: &mut camera,
        clock: clock.as_ref(),
    };
    let mut sink = sink::from_fn(|site: &SiteResult| {
        let d = &site.diagnostics;
        let log = log.borrow();
        let mine = &log[seen.min(log.len())..];
        seen = log.len();
        let defocus = if method.is_autofocus_only() {
            // An autofocus leaves the stage where it judged focus to be.
            Some(truth.defocus_um())
        } else {
            // The chosen image's true defocus, from this site's share of the truth log.
            d.focused_record()
                .and_then(|k| mine.get(k.get()))
                .map(|&(_, dz)| dz)
        };
        let nearest_image_um = (0..d.stack.len())
            .filter(|&k| d.stack[k].in_final_stack)
            .filter_map(|k| mine.get(k).map(|&(_, dz)| dz.abs()))
            .min_by(f64::total_cmp);
        let now = clock.now_s();
        rows.push(StackRow {
            site: site.index,
            x_steps: site.position.x_steps,
            y_steps: site.position.y_steps,
            outcome: d.outcome,
            sharpest_index: d.sharpest_index,
            focused_index: d.focused_index,
            focus_error_um: defocus.map(f64::abs),
            focus_defocus_um: defocus,
            nearest_image_um,
            restarts: d.restarts,
            extensions: d.extensions,
            warnings: d.warnings.len(),
            modelled_s: now - t_prev,
            procedure_s: d.modelled_s,
            time_spent: d.time_spent.clone(),
        });
        t_prev = now;
        diags.push(d.clone());
        progress(site.index + 1, sites);
        Ok::<_, EvaluateError>(Flow::Continue)
    });
    run_scan(&mut hw, &grid[..sites], 0, z0_steps, &mut focus, &mut sink)?;
    let summary = summarise(
        method,
        &rows,
        &diags,
        dof,
        seed,
        StackShape {
            images: focus.images(),
            dz_steps: shape.dz_steps,
        },
        wall.elapsed().as_secs_f64(),
    );
    Ok((rows, diags, summary))
}

/// What an evaluation runs at each site: a scan method, or one autofocus routine alone.
enum EvalFocus {
    Scan(Box<MethodFocus>),
    AutofocusOnly(EvalMethod),
}

impl EvalFocus {
    /// Images in the stack it takes (the default stack's for an autofocus alone).
    fn images(&self) -> usize {
        match self {
            EvalFocus::Scan(f) => f.images(),
            EvalFocus::AutofocusOnly(_) => StackSettings::default().images,
        }
    }
}

impl SiteFocus for EvalFocus {
    fn method(&self) -> &str {
        match self {
            EvalFocus::Scan(f) => f.method(),
            EvalFocus::AutofocusOnly(m) => m.name(),
        }
    }

    fn focus(
        &mut self,
        hw: &mut Hardware<'_>,
        centre_z_steps: i64,
    ) -> (StackDiagnostics, Vec<TakenStill>) {
        match self {
            EvalFocus::Scan(f) => f.focus(hw, centre_z_steps),
            EvalFocus::AutofocusOnly(m) => autofocus_only(hw, *m),
        }
    }
}

/// One autofocus routine as a site's whole procedure.
fn autofocus_only(
    hw: &mut Hardware<'_>,
    method: EvalMethod,
) -> (StackDiagnostics, Vec<TakenStill>) {
    use bloodscan_microscope::procedures::{Recorder, autofocus};
    let mut rec = Recorder::new(method.name(), hw.clock);
    let result = match method {
        EvalMethod::AutofocusLaplacian => {
            autofocus::laplacian_autofocus(hw, &mut rec, &autofocus::LaplacianAutofocus::default())
        }
        _ => autofocus::fast_autofocus(hw, &mut rec, &FastAutofocus::default()),
    };
    match result {
        Ok(_) => (rec.finish(hw.clock, StackOutcome::Unverified), Vec::new()),
        Err(e) => (rec.fail(hw.clock, &e), Vec::new()),
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Whether a reviewer is told to look at this stack: any outcome but a clean acceptance.
fn flagged(d: &StackDiagnostics) -> bool {
    d.outcome != StackOutcome::Accepted || !d.warnings.is_empty()
}

/// The mean time per site by what it went on.
fn site_time(rows: &[StackRow]) -> SiteTime {
    let n = rows.len().max(1) as f64;
    let mut t = SiteTime::default();
    for r in rows {
        t.xy_move_s += (r.modelled_s - r.procedure_s).max(0.0);
        match &r.time_spent {
            Some(s) => {
                t.sweeps_s += s.sweeps_s;
                t.stills_s += s.stills_s;
                t.z_moves_s += s.z_moves_s;
                t.decisions_s += s.decisions_s;
                let known = s.sweeps_s + s.stills_s + s.z_moves_s + s.decisions_s;
                t.other_s += (r.procedure_s - known).max(0.0);
            }
            None => t.other_s += r.procedure_s,
        }
    }
    for v in [
        &mut t.xy_move_s,
        &mut t.sweeps_s,
        &mut t.stills_s,
        &mut t.z_moves_s,
        &mut t.decisions_s,
        &mut t.other_s,
    ] {
        *v /= n;
    }
    t
}

fn summarise(
    method: EvalMethod,
    rows: &[StackRow],
    diags: &[StackDiagnostics],
    dof: f64,
    seed: u64,
    shape: StackShape,
    wall_s: f64,
) -> Summary {
    let images = shape.images;
    let mut hist = vec![0u64; images];
    for r in rows {
        if let Some(i) = r.sharpest_index.filter(|&i| (i as usize) < images) {
            hist[i as usize] += 1;
        }
    }
    let counted: u64 = hist.iter().sum();
    let mid = images / 2;
    let central: u64 = hist[mid - 1..=mid + 1].iter().sum();
    let exact = hist[mid];
    let mut errors: Vec<f64> = rows.iter().filter_map(|r| r.focus_error_um).collect();
    errors.sort_by(f64::total_cmp);
    let n = rows.len().max(1) as f64;
    let modelled_s_per_site = rows.iter().map(|r| r.modelled_s).sum::<f64>() / n;
    let procedure_s_mean = rows.iter().map(|r| r.procedure_s).sum::<f64>() / n;
    let procedure_s_sd = (rows
        .iter()
        .map(|r| (r.procedure_s - procedure_s_mean).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    Summary {
        method,
        stacks: rows.len(),
        sharpest_index_histogram: hist,
        central_three_fraction: if counted > 0 {
            central as f64 / counted as f64
        } else {
            0.0
        },
        exact_centre_fraction: if counted > 0 {
            exact as f64 / counted as f64
        } else {
            0.0
        },
        focus_error_um: Spread {
            median: percentile(&errors, 0.5),
            p95: percentile(&errors, 0.95),
            max: errors.last().copied().unwrap_or(f64::NAN),
        },
        within_half_dof_fraction: errors.iter().filter(|&&e| e <= dof / 2.0).count() as f64 / n,
        unflagged_misses: rows
            .iter()
            .zip(diags)
            .filter(|(r, d)| !flagged(d) && r.focus_error_um.is_none_or(|e| e > dof))
            .count(),
        flagged: diags.iter().filter(|d| flagged(d)).count(),
        accepted_out_of_focus: rows
            .iter()
            .filter(|r| {
                r.outcome == StackOutcome::Accepted && r.nearest_image_um.is_none_or(|e| e > dof)
            })
            .count(),
        no_sample: rows
            .iter()
            .filter(|r| r.outcome == StackOutcome::NoSample)
            .count(),
        restarts: rows.iter().map(|r| u64::from(r.restarts)).sum(),
        extensions: rows.iter().map(|r| u64::from(r.extensions)).sum(),
        failsafe_trips: rows
            .iter()
            .filter(|r| r.outcome == StackOutcome::FailsafeTripped)
            .count(),
        warnings: rows.iter().map(|r| r.warnings).sum(),
        failed: rows
            .iter()
            .filter(|r| r.outcome == StackOutcome::Failed)
            .count(),
        modelled_s_per_site,
        procedure_s_mean,
        procedure_s_sd,
        modelled_min_per_10x10_scan: modelled_s_per_site * 100.0 / 60.0,
        time_per_site: site_time(rows),
        images,
        dz_steps: shape.dz_steps,
        depth_of_field_um: dof,
        seed,
        wall_s,
    }
}

/// Writes `stacks.csv`, `summary.json` and `diagnostics.jsonl` (each site's whole record, one
/// JSON object per line, for review) into `dir`.
pub fn write(
    dir: &Path,
    rows: &[StackRow],
    diags: &[StackDiagnostics],
    summary: &Summary,
) -> Result<(), EvaluateError> {
    let err = |p: &Path| {
        let path = p.display().to_string();
        move |e: std::io::Error| EvaluateError::Write {
            path,
            message: e.to_string(),
        }
    };
    std::fs::create_dir_all(dir).map_err(err(dir))?;
    let mut csv = String::from(
        "site,x_steps,y_steps,outcome,sharpest_index,focused_index,focus_error_um,focus_defocus_um,nearest_image_um,restarts,extensions,warnings,modelled_s,procedure_s\n",
    );
    let opt = |v: Option<String>| v.unwrap_or_default();
    for r in rows {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{:.3},{:.3}\n",
            r.site,
            r.x_steps,
            r.y_steps,
            serde_json::to_value(r.outcome)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default(),
            opt(r.sharpest_index.map(|v| v.to_string())),
            opt(r.focused_index.map(|v| v.to_string())),
            opt(r.focus_error_um.map(|v| format!("{v:.4}"))),
            opt(r.focus_defocus_um.map(|v| format!("{v:.4}"))),
            opt(r.nearest_image_um.map(|v| format!("{v:.4}"))),
            r.restarts,
            r.extensions,
            r.warnings,
            r.modelled_s,
            r.procedure_s
        ));
    }
    let path = dir.join("stacks.csv");
    std::fs::write(&path, csv).map_err(err(&path))?;
    let path = dir.join("summary.json");
    let json = serde_json::to_string_pretty(summary).map_err(|e| EvaluateError::Write {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    std::fs::write(&path, json + "\n").map_err(err(&path))?;
    let path = dir.join("diagnostics.jsonl");
    let mut lines = String::new();
    for d in diags {
        let line = serde_json::to_string(d).map_err(|e| EvaluateError::Write {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        lines.push_str(&line);
        lines.push('\n');
    }
    std::fs::write(&path, lines).map_err(err(&path))?;
    Ok(())
}

/// The methods side by side, one row per figure, as the README's table: what a person reads at
/// the end of `evaluate` (the files and `--json` hold the rest).
pub fn summary_table(summaries: &[Summary]) -> String {
    fn pct(f: f64) -> String {
        if f.is_finite() {
            format!("{:.0} %", f * 100.0)
        } else {
            "—".into()
        }
    }
    type Row = (&'static str, fn(&Summary) -> String);
    let rows: [Row; 10] = [
        ("stacks", |s| s.stacks.to_string()),
        ("sharpest image in the central three", |s| {
            pct(s.central_three_fraction)
        }),
        ("chosen image within ½ depth of field", |s| {
            pct(s.within_half_dof_fraction)
        }),
        ("true error of the chosen image, median / p95", |s| {
            format!(
                "{:.2} / {:.2} µm",
                s.focus_error_um.median, s.focus_error_um.p95
            )
        }),
        ("unflagged misses", |s| s.unflagged_misses.to_string()),
        ("accepted with every image out of focus", |s| {
            s.accepted_out_of_focus.to_string()
        }),
        ("flagged for review", |s| s.flagged.to_string()),
        ("restarts / extensions", |s| {
            format!("{} / {}", s.restarts, s.extensions)
        }),
        ("10 × 10 scan of these stacks, modelled", |s| {
            format!("{:.0} min", s.modelled_min_per_10x10_scan)
        }),
        (
            "per site: xy move · sweeps · stills · z moves · other",
            |s| {
                let t = &s.time_per_site;
                format!(
                    "{:.1} · {:.1} · {:.1} · {:.1} · {:.1} s",
                    t.xy_move_s,
                    t.sweeps_s,
                    t.stills_s,
                    t.z_moves_s,
                    t.other_s + t.decisions_s
                )
            },
        ),
    ];
    // The corner names the stack: images × spacing.
    let mut table = summaries.first().map_or_else(
        || "|".to_string(),
        |s| format!("| {} × {} steps", s.images, s.dz_steps),
    );
    for s in summaries {
        table.push_str(&format!(" | {}", s.method.name()));
    }
    table.push_str(" |\n|---|");
    table.push_str(&"---|".repeat(summaries.len()));
    table.push('\n');
    for (label, value) in &rows {
        table.push_str(&format!("| {label}"));
        for s in summaries {
            table.push_str(&format!(" | {}", value(s)));
        }
        table.push_str(" |\n");
    }
    table
}
