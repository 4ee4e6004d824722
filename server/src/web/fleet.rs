//! The fleet: each microscope's status and current job, and its focus quality scan by scan
//! (fraction centred, restarts, measured lag, focal drift), so a technician sees a microscope
//! degrading before its scans fail.

use axum::extract::State;
use bloodscan_protocol::api::JobState;
use maud::{Markup, html};

use super::layout::{ago, page, percent, progress, time};
use super::plot::{self, Chart, Mark, Series};
use super::{WebError, WebUser};
use crate::admin;
use crate::quality::{JobQuality, quality};
use crate::state::AppState;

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
    let microscopes = admin::microscopes(state.accounts.as_ref()).await?;
    let running = state.queue.jobs(Some(JobState::Running), 1000).await?;
    let quality = quality(state).await?;
    let now_ms = state.clock.now_ms();
    let body = html! {
        div.actions { a href="/api/v1/fleet/recording.rrd" download { "Focus quality as a Rerun recording (.rrd)" } }
        div.table-wrap {
            table #fleet data-live="/api/v1/jobs?state=running&limit=200" {
                thead { tr {
                    th scope="col" { "Microscope" } th scope="col" { "Status" } th scope="col" { "Last seen" }
                    th scope="col" { "Objective · agent" } th scope="col" { "Current scan" }
                    th scope="col" class="num" { "Centred, last 5 scans" } th scope="col" { "Trend" }
                } }
                tbody {
                    @for m in &microscopes {
                        @let online = admin::is_online(m, now_ms);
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
