//! The paper's smart stack (Knapper et al.), and bloodscan's improvements behind switches.
//!
//! 1. An initial sweep of 150 µm centred on the previous stack's height, tested for a tall,
//!    narrow peak (a warning if absent or misshapen).
//! 2. Back below focus, a second, shorter curve on the rising flank; the lag between the two
//!    curves measures backlash and any unexpected shift.
//! 3. A deliberately undershooting move to the stack start, then the stack upward.
//! 4. The stack's JPEG sizes are compared with the sweep's peak and fitted with a 4th-order
//!    Chebyshev series: accept (focused = image closest to the fitted peak), restart when the
//!    peak is below the stack, extend upward (drop the lowest, add one above) when it is unclear
//!    or above the centre, and stop at a break height far above the predicted peak.
//!
//! Every stack size a job may ask for (3–31 images) is judged honestly: the fit's order leaves
//! two residual degrees of freedom (a 3- or 5-image job is judged over 7 images, of which it
//! keeps the central 3 or 5), a peak must stand clear of that residual noise, a stack
//! whose fit does not vary beyond it is featureless, and a measure (JPEG size or Laplacian)
//! whose sharpest image is an end image sends the stack that way. A featureless stack, or one
//! far less sharp than the last sites showed at focus when the sweep was weak, is never
//! accepted: it restarts where other evidence puts focus, or searches with the Laplacian.
//! A weak sweep (few frames, a misshapen peak, a lag assumed) does not overrule the last site's
//! fitted peak.
//!
//! bloodscan adds: a field with no sample decided from the first sweep; the Laplacian where a
//! sparse sample makes JPEG size faint or inverted; capture failures found in each still and
//! retaken; the stack placed by the last sites' fitted peaks as well as the sweep; and a peak
//! just low re-centred by extending downward (approached from below again) rather than by a
//! restart.
//!
//! Every loop is bounded: restarts, extensions, retakes and frames all have maxima. The
//! decisions are a pure state machine ([`decide`], judging each stack with [`judge`]); this
//! module is the driver that executes the machine's steps on the hardware, with the
//! [`settings`] and what sites teach each other ([`memory`]).

pub mod decide;
pub mod judge;
pub mod memory;
pub mod settings;

use bloodscan_focus::Metric;
use bloodscan_protocol::{CurveSample, StackDiagnostics, TimeSpent};

use self::decide::{Capture, Note, Observation, PaceRequest, SmartStack, Step};
pub use self::memory::SiteMemory;
pub use self::settings::{Improvements, SmartStackSettings};
use super::scan::TakenStill;
use super::{Hardware, Pace, ProcedureError, Recorder, capture, move_z, sweep_paced};

/// Binning before the stack's Laplacian: down-sampled frames match the optics (the paper).
const LAPLACIAN_BIN: usize = 2;
/// Wait after each Laplacian search step: longer than the preview latency, so the frame is
/// fresh, s.
const LAPLACIAN_SEARCH_SETTLE_S: f64 = 0.1;

/// Runs the smart stack around `centre_z_steps`; returns the record and the final stack's stills.
pub fn smart_stack(
    hw: &mut Hardware<'_>,
    method: &str,
    s: &SmartStackSettings,
    centre_z_steps: i64,
    memory: &mut SiteMemory,
) -> (StackDiagnostics, Vec<TakenStill>) {
    let mut rec = Recorder::new(method, hw.clock);
    let mut machine = match SmartStack::new(s.clone(), centre_z_steps, memory.clone()) {
        Ok(m) => m,
        Err(e) => return (rec.fail(hw.clock, &e), Vec::new()),
    };
    let mut stills: Vec<TakenStill> = Vec::new();
    let result = drive(hw, &mut rec, s, &mut machine, &mut stills, memory);
    write_findings(&machine, rec.diag());
    match result {
        Ok(ending) => {
            if let Some(learned) = &ending.learned {
                if let Some(seen) = learned.offset_seen_steps {
                    memory.offset_steps =
                        Some(memory.offset_steps.map_or(seen, |o| 0.5 * o + 0.5 * seen));
                }
                memory.focused.push(learned.focused);
                push_bounded(
                    &mut memory.prediction_errors_steps,
                    learned.prediction_error_steps,
                );
                if let Some(apart) = learned.stain_disagreement_um {
                    memory.stain_disagreement_um = Some(apart);
                }
                if let Some(strike) = learned.strike_above_focus_steps {
                    memory.strike_above_focus_steps = Some(
                        memory
                            .strike_above_focus_steps
                            .map_or(strike, |s| s.min(strike)),
                    );
                }
                if let Some(w) = rec
                    .diag()
                    .initial_sweep
                    .as_ref()
                    // Only a clear peak's width: a spike's is the frames' spacing.
                    .filter(|c| c.clear)
                    .and_then(|c| c.fwhm_um)
                    .filter(|w| w.is_finite() && *w > 0.0)
                {
                    memory.peak_fwhm_steps = Some(w / super::NOMINAL_Z_STEP_UM);
                }
                if let Some(bytes) = learned.focus_still_bytes {
                    memory.focus_still_bytes.push(bytes);
                }
                if let Some(stain) = learned.focus_stain.filter(|v| v.is_finite()) {
                    push_bounded(&mut memory.focus_stain, stain);
                }
            }
            if ending.learned.is_none() {
                // A site not accepted breaks the run of agreeing predictions.
                push_bounded(&mut memory.prediction_errors_steps, None);
            }
            // The final stack's stills, each with its record (a retaken or dropped still is
            // not among them).
            let finals = ending
                .final_records
                .iter()
                .filter_map(|&k| {
                    let i = stills.iter().position(|still| still.record.get() == k)?;
                    Some(stills.swap_remove(i))
                })
                .collect();
            check_z_step(s, memory, &mut rec);
            (rec.finish(hw.clock, ending.outcome), finals)
        }
        Err(e) => {
            // Never leave the stage moving after a fault.
            let _ = hw.stage.stop();
            check_z_step(s, memory, &mut rec);
            (rec.fail(hw.clock, &e), Vec::new())
        }
    }
}

/// Executes the machine's steps until it decides the site, recording every note as it is made.
fn drive(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &SmartStackSettings,
    machine: &mut SmartStack,
    stills: &mut Vec<TakenStill>,
    memory: &mut SiteMemory,
) -> Result<decide::Ending, ProcedureError> {
    let mut observation = Observation::Started {
        at: hw.stage.position()?,
    };
    // The rate the last sweep got, Hz: the stream as this site has found it.
    let mut swept_rate_hz: Option<f64> = None;
    loop {
        let t_decide = hw.clock.now_s();
        let step = machine.decide(observation);
        time_spent(rec).decisions_s += hw.clock.now_s() - t_decide;
        for note in machine.take_notes() {
            match note {
                Note::Decide(text) => rec.decide(hw.clock, text),
                Note::Inform(text) => rec.note(text),
                Note::Warn(text) => rec.warn(text),
            }
        }
        let step = step?;
        if let Step::Done(ending) = step {
            return Ok(ending);
        }
        let t_step = hw.clock.now_s();
        // Where the step's time is counted.
        let bucket: fn(&mut TimeSpent) -> &mut f64 = match step {
            Step::Sweep { .. } | Step::Sample { .. } => |t| &mut t.sweeps_s,
            Step::Capture { .. } | Step::Retake { .. } => |t| &mut t.stills_s,
            _ => |t| &mut t.z_moves_s,
        };
        let mut execute = || -> Result<Observation, ProcedureError> {
            Ok(match step {
                Step::MoveTo { z_steps, purpose } => {
                    let t0 = hw.clock.now_s();
                    let to = move_z(hw, rec, z_steps, purpose.as_str())?.z_steps;
                    // Where the move began, as `move_z` read and recorded it (no second request).
                    let from = rec.diag().moves.last().map_or(to, |m| m.from_z_steps);
                    let span = hw
                        .stage
                        .last_move_span_s()
                        .unwrap_or((t0, hw.clock.now_s()));
                    if let Some(v) = speed_steps_per_s(to - from, span) {
                        memory.stage_speed_steps_per_s = Some(v);
                    }
                    Observation::Moved { z_steps: to }
                }
                Step::Sweep {
                    from_z_steps,
                    to_z_steps,
                    purpose,
                    pace,
                } => {
                    let pace = match pace {
                        PaceRequest::Plan {
                            peak_width_steps,
                            frames,
                            rerun,
                        } => {
                            // The slower of the stream now and what the last sweep got: the rate
                            // falls with defocus and load.
                            let rate = [hw.camera.preview_rate_hz(), swept_rate_hz]
                                .into_iter()
                                .flatten()
                                .min_by(f64::total_cmp);
                            Pace::plan(
                                to_z_steps - from_z_steps,
                                peak_width_steps,
                                frames,
                                rate,
                                memory.stage_speed_steps_per_s,
                                rerun,
                            )
                        }
                        PaceRequest::Like { segment_steps } => Pace {
                            segments: segment_steps.map_or(1, |l| {
                                ((to_z_steps - from_z_steps).unsigned_abs() as f64 / l.max(1.0))
                                    .ceil()
                                    .clamp(1.0, f64::from(super::MAX_SWEEP_SEGMENTS))
                                    as u32
                            }),
                            ..Pace::CONTINUOUS
                        },
                    };
                    let swept =
                        sweep_paced(hw, rec, from_z_steps, to_z_steps, purpose.as_str(), pace)?;
                    if let Some(p) = swept.pace {
                        swept_rate_hz = Some(p.frame_rate_hz());
                        if let Some(v) = p.stage_speed_steps_per_s {
                            memory.stage_speed_steps_per_s = Some(v);
                        }
                        tracing::debug!(
                            purpose = purpose.as_str(),
                            segments = p.pace.segments,
                            frames = p.frames,
                            rate_hz = p.frame_rate_hz(),
                            "swept"
                        );
                    }
                    Observation::Swept(swept)
                }
                Step::Sample { z_steps } => {
                    let at = move_z(hw, rec, z_steps, "laplacian search: step")?;
                    hw.clock.sleep(LAPLACIAN_SEARCH_SETTLE_S);
                    let frame = hw.camera.next_preview_frame()?;
                    let value = Metric::Laplacian.score_jpeg(&frame.jpeg, 1)?;
                    Observation::Sampled {
                        sample: CurveSample {
                            z_steps: z_steps as f64,
                            value,
                            t_s: frame.t_s,
                        },
                        z_steps: at.z_steps,
                    }
                }
                Step::Capture {
                    z_steps,
                    moving,
                    laplacian,
                } => {
                    if moving {
                        move_z(hw, rec, z_steps, "stack: step up")?;
                    }
                    hw.clock.sleep(s.stack.settle_s);
                    Observation::Captured(shoot(hw, rec, s, laplacian, stills)?)
                }
                Step::Retake { laplacian } => {
                    Observation::Captured(shoot(hw, rec, s, laplacian, stills)?)
                }
                // Returned before `execute` runs.
                Step::Done(_) => {
                    return Err(ProcedureError::Measurement(
                        "a finished site has no step".into(),
                    ));
                }
            })
        };
        let executed = execute();
        *bucket(time_spent(rec)) += hw.clock.now_s() - t_step;
        observation = match executed {
            Ok(o) => o,
            // The objective met the slide and the stage stopped: the machine narrows its plan
            // (or, where it cannot, fails the site with this error).
            Err(ProcedureError::Hardware(crate::hardware::HardwareError::Collision {
                z_steps,
            })) => {
                tracing::warn!(z_steps, "the objective met the slide");
                Observation::Refused { z_steps }
            }
            Err(e) => return Err(e),
        };
    }
}

/// The site record's time breakdown, started at zero by the first step.
fn time_spent(rec: &mut Recorder) -> &mut TimeSpent {
    rec.diag().time_spent.get_or_insert_with(TimeSpent::default)
}

/// The speed of a move of `dz_steps` over `span` (start, end) s, if it moved far enough to say
/// (short moves are all acceleration and request overhead).
fn speed_steps_per_s(dz_steps: i64, (a, b): (f64, f64)) -> Option<f64> {
    let dt = b - a;
    (dz_steps.abs() >= 200 && dt.is_finite() && dt > 0.0).then(|| dz_steps.abs() as f64 / dt)
}

/// Captures a still and the preview frame after it, and measures the still: its capture
/// failure (a readout line a twentieth of the width long) and, if asked, its binned Laplacian.
fn shoot(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &SmartStackSettings,
    laplacian: bool,
    stills: &mut Vec<TakenStill>,
) -> Result<Capture, ProcedureError> {
    let still = capture(hw, rec, s.stack.resolution)?;
    let (record, z_steps, still_size) = (still.record.get(), still.z_steps, still.size_bytes);
    let decoded = bloodscan_focus::DecodedStill::from_jpeg(&still.jpeg)?;
    let grey = &decoded.grey;
    let capture_failure = bloodscan_focus::readout_line(grey, grey.width() / 20);
    if capture_failure.is_some() {
        // Taken again at once: neither the preview frame nor the Laplacian of a failed still.
        return Ok(Capture {
            z_steps,
            record,
            still_size_bytes: still_size as f64,
            preview_size_bytes: 0.0,
            laplacian: None,
            stain: None,
            capture_failure,
        });
    }
    let preview_size_bytes = hw.camera.next_preview_frame()?.size_bytes() as f64;
    let (laplacian, stain) = if laplacian {
        // The still is decoded once, for the failure check and both measures alike.
        (
            Some(Metric::Laplacian.score(&grey.binned(LAPLACIAN_BIN)?)?),
            Some(bloodscan_focus::stain_sharpness(
                &decoded.stain,
                LAPLACIAN_BIN,
            )?),
        )
    } else {
        (None, None)
    };
    stills.push(TakenStill {
        record: still.record,
        jpeg: still.jpeg,
    });
    Ok(Capture {
        z_steps,
        record,
        still_size_bytes: still_size as f64,
        preview_size_bytes,
        laplacian,
        stain,
        capture_failure,
    })
}

/// Appends `v`, keeping the last few (a scan's memory is persisted after every site).
fn push_bounded<T>(values: &mut Vec<T>, v: T) {
    const KEEP: usize = 8;
    values.push(v);
    let excess = values.len().saturating_sub(KEEP);
    values.drain(..excess);
}

/// A full sweep (at least [`Z_STEP_CHECK_RANGE_FWHMS`] expected peak widths) with a clear peak
/// measures the peak's width in steps; the expected width in µm over it is the step the stage
/// really makes. Every later record carries the check; the site that first finds it suspect warns.
/// Not on a slide whose achromatic measures the stain contradicted (a phase term narrows the
/// peak as a larger step would). The width of one sweep is good to about 20 %.
fn check_z_step(s: &SmartStackSettings, memory: &mut SiteMemory, rec: &mut Recorder) {
    // A phase term (weakly stained cells) reshapes the JPEG-size curve: its width is then the
    // sample's, not the optics', and says nothing of the step.
    if memory.stain_disagreement_um.is_some() {
        // Widths measured before the stain spoke were the phase term's too.
        memory.z_step_implied = None;
        return;
    }
    let measured = rec.diag().initial_sweep.as_ref().and_then(|c| {
        let range_steps = (c.to_z_steps - c.from_z_steps).unsigned_abs() as f64;
        let expected_steps = s.expected_peak_fwhm_um / s.z_step_um;
        let width_steps = c.fwhm_um? / super::NOMINAL_Z_STEP_UM;
        (c.clear
            && range_steps >= Z_STEP_CHECK_RANGE_FWHMS * expected_steps
            && width_steps.is_finite()
            && width_steps > 0.0)
            .then_some((s.expected_peak_fwhm_um / width_steps, width_steps))
    });
    let was_suspect = memory
        .z_step_implied
        .is_some_and(|(implied, _)| z_step_suspect(implied, s.z_step_um));
    if let Some(m) = measured {
        memory.z_step_implied = Some(m);
    }
    let Some((implied_um, peak_fwhm_steps)) = memory.z_step_implied else {
        return;
    };
    let suspect = z_step_suspect(implied_um, s.z_step_um);
    if suspect && !was_suspect {
        rec.warn(format!(
            "the z step looks like {implied_um:.3} µm, not the configured {} µm: the JPEG-size \
             peak is {peak_fwhm_steps:.0} steps wide where {} µm is expected; check the stage's \
             z_step_um (clearances and sweep ranges in µm are off by as much)",
            s.z_step_um, s.expected_peak_fwhm_um
        ));
    }
    rec.diag().z_step = Some(bloodscan_protocol::ZStepCheck {
        configured_um: s.z_step_um,
        implied_um,
        peak_fwhm_steps,
        suspect,
    });
}

/// A sweep covers at least this many expected peak widths before its width is trusted (a
/// shorter one reads its background on the peak's skirt, and the peak narrower).
const Z_STEP_CHECK_RANGE_FWHMS: f64 = 5.0;

/// Whether an implied z step is beyond what slides and objectives explain: steps half as large
/// again as configured (commands reach further than the agent believes: the dangerous way), or
/// under 0.4 of it (a 40× dry objective's peak is 1.6 times as wide as the 100× oil's).
fn z_step_suspect(implied_um: f64, configured_um: f64) -> bool {
    let ratio = implied_um / configured_um;
    !(0.4..=1.5).contains(&ratio)
}

/// Copies what the machine found into the site's record, whatever the ending: only the
/// machine's current stack stays in the final stack.
fn write_findings(machine: &SmartStack, d: &mut StackDiagnostics) {
    let f = machine.findings();
    d.initial_sweep = f.initial_sweep.clone();
    d.second_curve = f.second_curve.clone();
    d.lag_steps = f.lag_steps;
    d.fit = f.fit.clone();
    d.fitted_peak_z_steps = f.fitted_peak_z_steps;
    d.sharpest_index = f.sharpest_index;
    d.focused_index = f.focused_index;
    d.restarts = f.restarts;
    d.extensions = f.extensions;
    d.retakes = f.retakes;
    let current = machine.current_records();
    for (k, image) in d.stack.iter_mut().enumerate() {
        image.in_final_stack = current.contains(&k);
    }
    for (k, why) in &f.rejected {
        if let Some(image) = d.stack.get_mut(*k) {
            image.rejected = Some(why.clone());
        }
    }
}
