//! The fleet: each microscope's status and current job, and its focus quality scan by scan
//! (fraction centred, restarts, measured lag, focal drift), so a technician sees a microscope
//! degrading before its scans fail.

use std::collections::BTreeMap;

use axum::extract::State;
use bloodscan_focus::{DriftSample, FocalDrift};
use bloodscan_protocol::NOMINAL_Z_STEP_UM;
use bloodscan_protocol::api::JobState;
use maud::{Markup, html};

use super::layout::{ago, page, percent, progress, time};
use super::plot::{self, Chart, Mark, Series};
use super::review::centred;
use super::{WebError, WebUser};
use crate::AppState;
use crate::admin;

/// A microscope counts as online when it was heard from this recently (agents long-poll for
/// 30 s and heartbeat well inside a lease, and last-seen is written every 10 s at most).
const ONLINE_MS: i64 = 90_000;
/// Scans shown per microscope.
const RECENT_JOBS: usize = 30;
/// Nominal stage step in x and y, µm (88 nm half-steps).
const XY_STEP_UM: f64 = 0.088;

/// One scan's focus quality on one microscope.
#[derive(Debug, Clone)]
pub struct JobQuality {
    /// The job.
    pub job_id: String,
    /// Its sample.
    pub sample_id: String,
    /// When it began.
    pub at_ms: i64,
    /// Sites this microscope stored.
    pub sites: usize,
    /// Fraction with the sharpest image in the central three.
    pub centred: f64,
    /// Restarts per site.
    pub restarts_per_site: f64,
    /// Mean measured lag between sweep and second curve, µm (backlash plus frame latency).
    pub lag_um: f64,
    /// Focal drift from a plane-plus-drift fit, µm/min (NaN when the grid cannot separate them).
    pub drift_um_per_min: f64,
}

#[derive(sqlx::FromRow)]
struct Row {
    microscope: String,
    job_id: String,
    sample_id: String,
    at_ms: i64,
    x_steps: i64,
    y_steps: i64,
    sharpest_index: Option<i64>,
    fitted_peak_z_steps: Option<f64>,
    modelled_s: f64,
    restarts: Option<i64>,
    lag_steps: Option<f64>,
    images: Option<i64>,
}

/// Focus quality per microscope, newest scan last, from the stacks of the last few hundred scans.
pub async fn quality(state: &AppState) -> Result<BTreeMap<String, Vec<JobQuality>>, sqlx::Error> {
    // Each stack counts for the microscope whose attempt stored it.
    let rows: Vec<Row> = sqlx::query_as(
        "SELECT m.name AS microscope, j.id AS job_id, j.sample_id,
                COALESCE(j.started_ms, j.created_ms) AS at_ms,
                s.x_steps, s.y_steps, s.sharpest_index, s.fitted_peak_z_steps, s.modelled_s,
                json_extract(s.diagnostics_json, '$.restarts') AS restarts,
                json_extract(s.diagnostics_json, '$.lag_steps') AS lag_steps,
                json_extract(j.spec_json, '$.stack.images') AS images
           FROM stacks s
           JOIN attempts a ON a.job_id = s.job_id AND a.attempt = s.attempt
           JOIN microscopes m ON m.id = a.microscope_id
           JOIN jobs j ON j.id = s.job_id
          WHERE s.job_id IN (SELECT id FROM jobs WHERE started_ms IS NOT NULL
                             ORDER BY started_ms DESC LIMIT 500)
          ORDER BY m.name, at_ms, j.id, s.site_index",
    )
    .fetch_all(state.db.reader())
    .await?;
    let mut out: BTreeMap<String, Vec<JobQuality>> = BTreeMap::new();
    let mut k = 0;
    while k < rows.len() {
        let end = rows[k..]
            .iter()
            .position(|r| r.microscope != rows[k].microscope || r.job_id != rows[k].job_id)
            .map_or(rows.len(), |n| k + n);
        let group = &rows[k..end];
        out.entry(rows[k].microscope.clone())
            .or_default()
            .push(job_quality(group));
        k = end;
    }
    for jobs in out.values_mut() {
        let skip = jobs.len().saturating_sub(RECENT_JOBS);
        jobs.drain(..skip);
    }
    Ok(out)
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

fn job_quality(rows: &[Row]) -> JobQuality {
    let first = &rows[0];
    let images = u32::try_from(first.images.unwrap_or(9)).unwrap_or(9);
    let centred_n = rows
        .iter()
        .filter(|r| centred(r.sharpest_index.and_then(|i| u32::try_from(i).ok()), images))
        .count();
    // Time is the scan's own (modelled) clock: site k ends after the first k sites' durations.
    let mut t_min = 0.0;
    let mut samples = Vec::new();
    for r in rows {
        t_min += r.modelled_s / 60.0;
        if let Some(z) = r.fitted_peak_z_steps {
            samples.push(DriftSample {
                x_um: r.x_steps as f64 * XY_STEP_UM,
                y_um: r.y_steps as f64 * XY_STEP_UM,
                t_min,
                z_um: z * NOMINAL_Z_STEP_UM,
            });
        }
    }
    JobQuality {
        job_id: first.job_id.clone(),
        sample_id: first.sample_id.clone(),
        at_ms: first.at_ms,
        sites: rows.len(),
        centred: centred_n as f64 / rows.len() as f64,
        restarts_per_site: mean(rows.iter().map(|r| r.restarts.unwrap_or(0) as f64)),
        lag_um: mean(
            rows.iter()
                .filter_map(|r| r.lag_steps)
                .map(|l| l * NOMINAL_Z_STEP_UM),
        ),
        drift_um_per_min: FocalDrift::fit(&samples).map_or(f64::NAN, |f| f.drift_um_per_min),
    }
}

fn num(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "—".into()
    }
}

fn trend(
    title: &str,
    y_label: &str,
    jobs: &[JobQuality],
    value: fn(&JobQuality) -> f64,
    colour: usize,
    y_range: Option<(f64, f64)>,
) -> Markup {
    plot::chart(&Chart {
        title: title.into(),
        description: format!(
            "{title} for each of the last {} scans, oldest first.",
            jobs.len()
        ),
        x_label: "scan (oldest → newest)".into(),
        y_label: y_label.into(),
        series: vec![Series {
            label: title.to_lowercase(),
            points: jobs
                .iter()
                .enumerate()
                .map(|(k, j)| (k as f64 + 1.0, value(j)))
                .filter(|p| p.1.is_finite())
                .collect(),
            mark: Mark::LineDots,
            colour,
        }],
        y_range,
        whole_x: true,
        ..Chart::default()
    })
}

async fn render(state: &AppState, user: &WebUser) -> Result<Markup, WebError> {
    let microscopes = admin::microscopes(&state.db).await?;
    let running = state.queue.jobs(Some(JobState::Running), 1000).await?;
    let quality = quality(state).await?;
    let now_ms = state.clock.now_ms();
    let body = html! {
        div.table-wrap {
            table #fleet data-live="/api/v1/jobs?state=running&limit=200" {
                thead { tr {
                    th scope="col" { "Microscope" } th scope="col" { "Status" } th scope="col" { "Last seen" }
                    th scope="col" { "Objective · agent" } th scope="col" { "Current scan" }
                    th scope="col" class="num" { "Centred, last 5 scans" } th scope="col" { "Trend" }
                } }
                tbody {
                    @for m in &microscopes {
                        @let online = m.status == "active" && m.last_seen_ms.is_some_and(|t| now_ms - t < ONLINE_MS);
                        @let jobs = quality.get(&m.name).map(Vec::as_slice).unwrap_or(&[]);
                        @let recent = &jobs[jobs.len().saturating_sub(5)..];
                        @let recent_centred = {
                            let (c, n) = recent.iter().fold((0.0, 0usize), |(c, n), j| (c + j.centred * j.sites as f64, n + j.sites));
                            if n > 0 { c / n as f64 } else { f64::NAN }
                        };
                        tr {
                            th scope="row" { a href={ "#m-" (m.name) } { (m.name) } }
                            td {
                                @if m.status != "active" { span.badge.offline { (m.status) } }
                                @else if online { span.badge.online { "online" } }
                                @else { span.badge.offline { "offline" } }
                            }
                            td { @match m.last_seen_ms { Some(t) => { (ago(now_ms, t)) }, None => "never" } }
                            td {
                                (m.capabilities.as_ref().map_or("—", |c| c.objective.as_str())) " · "
                                (m.agent_version.as_deref().unwrap_or("—"))
                            }
                            td {
                                @for j in running.iter().filter(|j| j.microscope.as_deref() == Some(m.name.as_str())) {
                                    div data-job-id=(j.id) {
                                        a href={ "/jobs/" (j.id) } { (j.spec.sample_id) } " "
                                        (progress(j.sites_done, j.sites_total, &format!("Sites done for {}", j.spec.sample_id)))
                                    }
                                }
                            }
                            td.num { (percent(recent_centred)) }
                            td { (plot::sparkline(&format!("Fraction centred over the last {} scans of {}", jobs.len(), m.name),
                                &jobs.iter().map(|j| j.centred).collect::<Vec<_>>(), 0.0, 1.0)) }
                        }
                    }
                }
            }
        }
        @if microscopes.is_empty() {
            p.muted { "No microscopes yet: an admin adds one with " code { "bloodscan-server microscope add NAME" } "." }
        }
        @for m in &microscopes {
            @let jobs = quality.get(&m.name).map(Vec::as_slice).unwrap_or(&[]);
            section #{ "m-" (m.name) } {
                h2 { "Focus quality of " (m.name) }
                @if jobs.is_empty() {
                    p.muted { "No scans stored yet." }
                } @else {
                    div.grid2 {
                        (trend("Fraction centred", "fraction of stacks", jobs, |j| j.centred, 0, Some((0.0, 1.0))))
                        (trend("Restarts per site", "restarts", jobs, |j| j.restarts_per_site, 1, Some((0.0, 1.0))))
                        (trend("Measured lag", "µm (backlash + frame latency)", jobs, |j| j.lag_um, 2, None))
                        (trend("Focal drift", "µm per minute", jobs, |j| j.drift_um_per_min, 4, None))
                    }
                    div.table-wrap {
                        table {
                            thead { tr {
                                th scope="col" { "Scan" } th scope="col" { "Started" } th scope="col" class="num" { "Sites" }
                                th scope="col" class="num" { "Centred" } th scope="col" class="num" { "Restarts / site" }
                                th scope="col" class="num" { "Lag (µm)" } th scope="col" class="num" { "Drift (µm/min)" }
                            } }
                            tbody {
                                @for j in jobs.iter().rev() {
                                    tr class=[(j.centred < 0.95).then_some("warned")] {
                                        td { a href={ "/jobs/" (j.job_id) } { (j.sample_id) } }
                                        td { (time(j.at_ms)) }
                                        td.num { (j.sites) }
                                        td.num { (percent(j.centred)) }
                                        td.num { (num(j.restarts_per_site, 2)) }
                                        td.num { (num(j.lag_um, 2)) }
                                        td.num { (num(j.drift_um_per_min, 3)) }
                                    }
                                }
                            }
                        }
                    }
                    p.muted { "Drift is fitted with the slide's tilt (a plane plus a steady drift over the scan's own time); it needs at least two rows of sites." }
                }
            }
        }
    };
    Ok(page("Fleet", Some(user), body))
}

/// `GET /fleet`.
pub async fn show(State(state): State<AppState>, user: WebUser) -> Result<Markup, WebError> {
    render(&state, &user).await
}
