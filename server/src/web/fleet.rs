//! The fleet: one sortable, paginated table of every microscope, the ones that need attention
//! first with the reason, and a page per microscope with its focus quality scan by scan
//! (fraction centred, restarts, measured lag, focal drift), so a technician sees a microscope
//! degrading before its scans fail.

use std::cmp::Ordering;

use axum::extract::{Query, State};
use bloodscan_protocol::api::{JobState, JobView, MicroscopeView};
use maud::{Markup, html};
use serde::Deserialize;

use super::layout::{ago, page, percent, progress, time};
use super::plot::{self, Chart, Mark, Series};
use super::{WebError, WebUser};
use crate::admin;
use crate::http::{ApiError, ApiPath};
use crate::jobs::{Access, JobFilter};
use crate::review::quality::{
    CENTRED_MIN, Concern, JobQuality, RECENT_FOR_CONCERN, Recent, ReviewerAgreement, concerns,
};
use crate::state::AppState;
use crate::validate::Invalid;

/// Microscopes on one page of the table.
pub const PAGE_SIZE: usize = 50;

/// What the table is ordered by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SortKey {
    Attention,
    Name,
    Status,
    LastSeen,
    Centred,
    Restarts,
    Lag,
    Drift,
}

impl SortKey {
    const ALL: [SortKey; 8] = [
        SortKey::Attention,
        SortKey::Name,
        SortKey::Status,
        SortKey::LastSeen,
        SortKey::Centred,
        SortKey::Restarts,
        SortKey::Lag,
        SortKey::Drift,
    ];

    fn as_str(self) -> &'static str {
        match self {
            SortKey::Attention => "attention",
            SortKey::Name => "name",
            SortKey::Status => "status",
            SortKey::LastSeen => "last_seen",
            SortKey::Centred => "centred",
            SortKey::Restarts => "restarts",
            SortKey::Lag => "lag",
            SortKey::Drift => "drift",
        }
    }

    fn parse(s: &str) -> Option<SortKey> {
        SortKey::ALL.into_iter().find(|k| k.as_str() == s)
    }

    /// The order a first click gives: the worst or newest first where that is what one looks for.
    fn natural_descending(self) -> bool {
        matches!(
            self,
            SortKey::LastSeen | SortKey::Restarts | SortKey::Lag | SortKey::Drift
        )
    }
}

/// The table's query string: `sort`, `order` (`asc`/`desc`), `page` (from 1), `q` (part of
/// a name) and `clinic` (only its microscopes).
#[derive(Debug, Default, Deserialize)]
#[serde(default)]
pub struct FleetQuery {
    sort: String,
    order: String,
    page: String,
    q: String,
    clinic: String,
}

/// A checked [`FleetQuery`].
#[derive(Debug, Clone, PartialEq, Eq)]
struct View {
    sort: SortKey,
    descending: bool,
    page: usize,
    q: String,
    clinic: String,
}

impl View {
    fn parse(query: &FleetQuery) -> Result<View, Invalid> {
        let sort = match query.sort.as_str() {
            "" => SortKey::Attention,
            s => SortKey::parse(s).ok_or_else(|| {
                let known: Vec<&str> = SortKey::ALL.iter().map(|k| k.as_str()).collect();
                Invalid::new(
                    "sort",
                    format!("`{s}` is not a column; one of {}", known.join(", ")),
                )
            })?,
        };
        let descending = match query.order.as_str() {
            "" => sort.natural_descending(),
            "asc" => false,
            "desc" => true,
            o => {
                return Err(Invalid::new(
                    "order",
                    format!("`{o}` is not `asc` or `desc`"),
                ));
            }
        };
        let page = match query.page.as_str() {
            "" => 1,
            p => p
                .parse::<usize>()
                .ok()
                .filter(|&p| (1..=100_000).contains(&p))
                .ok_or_else(|| Invalid::new("page", format!("`{p}` is not a page number")))?,
        };
        Ok(View {
            sort,
            descending,
            page,
            q: query.q.trim().to_owned(),
            clinic: query.clinic.trim().to_owned(),
        })
    }

    /// The link to this view with some parts changed.
    fn href(&self, sort: SortKey, descending: bool, page: usize) -> String {
        let mut query = url::form_urlencoded::Serializer::new(String::new());
        query.append_pair("sort", sort.as_str());
        query.append_pair("order", if descending { "desc" } else { "asc" });
        if page > 1 {
            query.append_pair("page", &page.to_string());
        }
        if !self.q.is_empty() {
            query.append_pair("q", &self.q);
        }
        if !self.clinic.is_empty() {
            query.append_pair("clinic", &self.clinic);
        }
        format!("/fleet?{}", query.finish())
    }
}

/// One microscope's row: what it is doing, how its focus has been, and what is wrong.
struct Row<'a> {
    m: &'a MicroscopeView,
    online: bool,
    running: Vec<&'a JobView>,
    jobs: &'a [JobQuality],
    recent: Recent,
    reviewers: ReviewerAgreement,
    concerns: Vec<Concern>,
}

impl<'a> Row<'a> {
    fn new(
        m: &'a MicroscopeView,
        now_ms: i64,
        running: &'a [JobView],
        jobs: &'a [JobQuality],
        reviewers: ReviewerAgreement,
    ) -> Row<'a> {
        let online = admin::is_online(m, now_ms);
        let running: Vec<&JobView> = running
            .iter()
            .filter(|j| j.microscope.as_deref() == Some(m.name.as_str()))
            .collect();
        let concerns = concerns(
            &m.status,
            m.last_seen_ms,
            online,
            !running.is_empty(),
            jobs,
            &reviewers,
        );
        Row {
            m,
            online,
            running,
            jobs,
            recent: Recent::of(jobs),
            reviewers,
            concerns,
        }
    }

    fn status(&self) -> &'static str {
        match self.m.status.as_str() {
            "active" if self.online => "online",
            "active" => "offline",
            "pending" => "not enrolled",
            _ => "revoked",
        }
    }

    /// The value a numeric column sorts by (absent values sort last either way).
    fn figure(&self, key: SortKey) -> Option<f64> {
        let v = match key {
            SortKey::LastSeen => self.m.last_seen_ms.map(|t| t as f64),
            SortKey::Centred => Some(self.recent.centred),
            SortKey::Restarts => Some(self.recent.restarts_per_site),
            SortKey::Lag => Some(self.recent.lag_um),
            SortKey::Drift => Some(self.recent.drift_um_per_min.abs()),
            SortKey::Attention | SortKey::Name | SortKey::Status => None,
        };
        v.filter(|v| v.is_finite())
    }
}

/// Attention order: the most urgent concern first, then the number of concerns, revoked
/// microscopes last, then by name.
fn urgency(r: &Row<'_>) -> (u8, std::cmp::Reverse<usize>, bool) {
    (
        r.concerns.first().map_or(u8::MAX, Concern::rank),
        std::cmp::Reverse(r.concerns.len()),
        r.m.status == "revoked",
    )
}

fn order(rows: &mut [Row<'_>], key: SortKey, descending: bool) {
    rows.sort_by(|a, b| {
        let by = match key {
            SortKey::Attention => urgency(a).cmp(&urgency(b)),
            SortKey::Name => Ordering::Equal,
            SortKey::Status => a.status().cmp(b.status()),
            _ => match (a.figure(key), b.figure(key)) {
                (Some(x), Some(y)) => x.total_cmp(&y),
                // No figure yet goes last whichever way the column is ordered.
                (Some(_), None) => return Ordering::Less,
                (None, Some(_)) => return Ordering::Greater,
                (None, None) => Ordering::Equal,
            },
        };
        let by = if descending { by.reverse() } else { by };
        by.then_with(|| a.m.name.cmp(&b.m.name))
    });
    if key == SortKey::Name && descending {
        rows.reverse();
    }
}

fn num(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "—".into()
    }
}

/// A column heading that orders the table by it (and the other way on a second click).
fn heading(view: &View, key: SortKey, label: &str, numeric: bool) -> Markup {
    let current = view.sort == key;
    let descending = if current {
        !view.descending
    } else {
        key.natural_descending()
    };
    let aria = match (current, view.descending) {
        (false, _) => "none",
        (true, false) => "ascending",
        (true, true) => "descending",
    };
    html! {
        th scope="col" class=[numeric.then_some("num")] aria-sort=(aria) {
            a href=(view.href(key, descending, 1)) data-sort=(key.as_str()) {
                (label)
                @if current { span aria-hidden="true" { @if view.descending { " ↓" } @else { " ↑" } } }
            }
        }
    }
}

/// A figure with its sparkline over the microscope's recent scans.
fn figure_cell(label: &str, text: String, name: &str, values: &[f64], range: (f64, f64)) -> Markup {
    html! {
        td.num.figure data-label=(label) {
            span { (text) }
            (plot::sparkline(&format!("{label} over the last {} scans of {name}", values.len()), values, range.0, range.1))
        }
    }
}

/// The scans running now: each one's sample and link only to someone with a role in its
/// clinic (a programme's view counts sites, not patients).
fn current_scans(running: &[&JobView], who: &Access) -> Markup {
    html! {
        @for j in running {
            @if who.role_in(&j.clinic).is_some() {
                div data-job-id=(j.id) {
                    a href={ "/jobs/" (j.id) } { (j.spec.sample_id) } " "
                    (progress(j.sites_done, j.sites_total, &format!("Sites done for {}", j.spec.sample_id)))
                }
            } @else {
                div { "a scan of clinic " (j.clinic) " " (progress(j.sites_done, j.sites_total, "Sites done")) }
            }
        }
    }
}

/// Each clinic's fleet in one line: microscopes, online, centred over their recent scans and
/// reviewers' disagreement (the programme's and admins' overview).
fn by_clinic(rows: &[Row<'_>], view: &View) -> Markup {
    let mut clinics: std::collections::BTreeMap<&str, Vec<&Row<'_>>> = Default::default();
    for r in rows {
        clinics.entry(r.m.clinic.as_str()).or_default().push(r);
    }
    html! {
        div.table-wrap {
            table #clinics .cards {
                caption.muted { "Each clinic's microscopes; centred is over their last " (RECENT_FOR_CONCERN) " scans." }
                thead { tr {
                    th scope="col" { "Clinic" } th scope="col" class="num" { "Microscopes" }
                    th scope="col" class="num" { "Online" } th scope="col" class="num" { "Need attention" }
                    th scope="col" class="num" { "Centred" } th scope="col" class="num" { "Reviewers disagree" }
                } }
                tbody {
                    @for (clinic, rs) in &clinics {
                        @let judged = rs.iter().fold(ReviewerAgreement::default(), |a, r| a.plus(&r.reviewers));
                        @let centred: Vec<f64> = rs.iter().map(|r| r.recent.centred).filter(|c| c.is_finite()).collect();
                        tr data-clinic=(clinic) {
                            th scope="row" data-label="Clinic" {
                                a href=(View { clinic: (*clinic).to_owned(), page: 1, ..view.clone() }.href(view.sort, view.descending, 1)) { (clinic) }
                            }
                            td.num data-label="Microscopes" { (rs.len()) }
                            td.num data-label="Online" { (rs.iter().filter(|r| r.online).count()) }
                            td.num data-label="Need attention" { (rs.iter().filter(|r| !r.concerns.is_empty()).count()) }
                            td.num data-label="Centred" {
                                @if centred.is_empty() { span.muted { "—" } }
                                @else { (percent(centred.iter().sum::<f64>() / centred.len() as f64)) }
                            }
                            td.num data-label="Reviewers disagree" { (disagreement(&judged)) }
                        }
                    }
                }
            }
        }
    }
}

fn status_badge(r: &Row<'_>) -> Markup {
    let class = if r.status() == "online" {
        "online"
    } else {
        "offline"
    };
    html! { span class={ "badge " (class) } { (r.status()) } }
}

fn row(r: &Row<'_>, now_ms: i64, who: &Access, several: bool) -> Markup {
    let name = &r.m.name;
    let series = |f: fn(&JobQuality) -> f64| r.jobs.iter().map(f).collect::<Vec<f64>>();
    let restarts = series(|j| j.restarts_per_site);
    let lags = series(|j| j.lag_um);
    let drifts = series(|j| j.drift_um_per_min);
    let restarts_top = restarts
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(1.0, f64::max);
    html! {
        tr data-microscope=(name) class=[r.concerns.first().map(|c| if c.rank() <= 1 { "bad" } else { "warned" })] {
            th scope="row" data-label="Microscope" { a href={ "/fleet/" (name) } { (name) } }
            @if several { td data-label="Clinic" { (r.m.clinic) } }
            td data-label="Status" { (status_badge(r)) }
            td.attention data-label="Needs attention" {
                @if r.concerns.is_empty() { span.muted { "—" } }
                @for c in &r.concerns { div.reason data-concern=(c.rank()) { (c.reason(now_ms)) } }
            }
            td data-label="Last seen" { @match r.m.last_seen_ms { Some(t) => { (ago(now_ms, t)) }, None => "never" } }
            td data-label="Current scan" {
                @if r.running.is_empty() { span.muted { "—" } }
                (current_scans(&r.running, who))
            }
            (figure_cell(&format!("Centred, last {RECENT_FOR_CONCERN} scans"), percent(r.recent.centred), name, &series(|j| j.centred), (0.0, 1.0)))
            (figure_cell("Restarts per site", num(r.recent.restarts_per_site, 2), name, &restarts, (0.0, restarts_top)))
            (figure_cell("Lag (µm)", num(r.recent.lag_um, 1), name, &lags, plot::range_of(&lags, LAG_MIN_SPAN_UM)))
            (figure_cell("Drift (µm/min)", num(r.recent.drift_um_per_min, 2), name, &drifts, plot::range_of(&drifts, DRIFT_MIN_SPAN_UM_PER_MIN)))
            td.num data-label="Reviewers disagree" data-role="disagreement" { (disagreement(&r.reviewers)) }
        }
    }
}

/// The least span a lag plot shows, µm: a stack step is 0.5 µm, so less is noise.
const LAG_MIN_SPAN_UM: f64 = 2.0;
/// The least span a drift plot shows, µm/min.
const DRIFT_MIN_SPAN_UM_PER_MIN: f64 = 0.5;

fn pager(view: &View, shown: std::ops::Range<usize>, total: usize) -> Markup {
    let pages = total.div_ceil(PAGE_SIZE).max(1);
    html! {
        nav.pager aria-label="Pages" {
            span.count { "Microscopes " (shown.start + usize::from(total > 0)) "–" (shown.end) " of " (total) }
            @if view.page > 1 { a href=(view.href(view.sort, view.descending, view.page - 1)) rel="prev" { "← Previous" } }
            span.muted { "page " (view.page.min(pages)) " of " (pages) }
            @if view.page < pages { a href=(view.href(view.sort, view.descending, view.page + 1)) rel="next" { "Next →" } }
        }
    }
}

/// The scans running now on microscopes whose figures `who` reads (each one's sample shown only
/// to a role in its clinic, by [`current_scans`]).
async fn running_scans(state: &AppState, who: &Access) -> Result<Vec<JobView>, WebError> {
    let running = JobFilter {
        state: Some(JobState::Running),
        ..JobFilter::default()
    };
    Ok(state
        .queue
        .jobs_in(who.figures(), running, 1000)
        .await
        .map_err(ApiError::from)?)
}

async fn render(state: &AppState, user: &WebUser, view: &View) -> Result<Markup, WebError> {
    let who = user.user.access();
    let mut microscopes = admin::microscopes_for(state.accounts.as_ref(), &who).await?;
    let clinics: std::collections::BTreeSet<String> =
        microscopes.iter().map(|m| m.clinic.clone()).collect();
    if !view.clinic.is_empty() {
        microscopes.retain(|m| m.clinic == view.clinic);
    }
    let running = running_scans(state, &who).await?;
    let quality = state.review.quality(who.figures()).await?;
    let reviewers =
        ReviewerAgreement::by_microscope(&state.queue.marked_stacks(who.figures(), None).await?);
    let now_ms = state.clock.now_ms();
    let none: Vec<JobQuality> = Vec::new();
    let all: Vec<Row<'_>> = microscopes
        .iter()
        .map(|m| {
            let judged = reviewers.get(&m.name).copied().unwrap_or_default();
            Row::new(
                m,
                now_ms,
                &running,
                quality.get(&m.name).unwrap_or(&none),
                judged,
            )
        })
        .collect();
    let counts = summary(&all, &running);
    let several = clinics.len() > 1;
    let overview = (several && view.clinic.is_empty()).then(|| by_clinic(&all, view));
    let needle = view.q.to_lowercase();
    let mut rows: Vec<Row<'_>> = all
        .into_iter()
        .filter(|r| needle.is_empty() || r.m.name.to_lowercase().contains(&needle))
        .collect();
    order(&mut rows, view.sort, view.descending);
    let total = rows.len();
    let start = ((view.page - 1) * PAGE_SIZE).min(total);
    let end = (start + PAGE_SIZE).min(total);
    let body = html! {
        p.summary data-role="fleet-summary" { (counts) }
        @if let Some(overview) = overview { (overview) }
        div.actions {
            form.search method="get" action="/fleet" role="search" {
                input type="hidden" name="sort" value=(view.sort.as_str());
                input type="hidden" name="order" value=(if view.descending { "desc" } else { "asc" });
                @if several {
                    label for="fleet-clinic" { "Clinic " }
                    select #fleet-clinic name="clinic" {
                        option value="" selected[view.clinic.is_empty()] { "every clinic" }
                        @for c in &clinics { option value=(c) selected[*c == view.clinic] { (c) } }
                    }
                }
                label for="fleet-q" { "Find a microscope " }
                input #fleet-q type="search" name="q" value=(view.q) placeholder="part of its name";
                button type="submit" { "Find" }
            }
            a href="/api/v1/fleet/recording.rrd" download { "Focus quality as a Rerun recording (.rrd)" }
        }
        @if microscopes.is_empty() {
            p.muted { "No microscopes yet: an admin adds one with " code { "bloodscan-server microscope add NAME" } "." }
        } @else if rows.is_empty() {
            p.muted { "No microscope's name contains “" (view.q) "”." }
        } @else {
            (pager(view, start..end, total))
            div.table-wrap {
                table #fleet .cards data-live="/api/v1/jobs?state=running&limit=200" {
                    caption.muted { "Centred, restarts and lag over each microscope's last " (RECENT_FOR_CONCERN) " scans; each line is its last scans, newest at the right." }
                    thead { tr {
                        (heading(view, SortKey::Name, "Microscope", false))
                        @if several { th scope="col" { "Clinic" } }
                        (heading(view, SortKey::Status, "Status", false))
                        (heading(view, SortKey::Attention, "Needs attention", false))
                        (heading(view, SortKey::LastSeen, "Last seen", false))
                        th scope="col" { "Current scan" }
                        (heading(view, SortKey::Centred, "Centred", true))
                        (heading(view, SortKey::Restarts, "Restarts / site", true))
                        (heading(view, SortKey::Lag, "Lag (µm)", true))
                        (heading(view, SortKey::Drift, "Drift (µm/min)", true))
                        th scope="col" class="num" title="Fields reviewers marked against the smart stack's verdict" { "Reviewers disagree" }
                    } }
                    tbody { @for r in &rows[start..end] { (row(r, now_ms, &who, several)) } }
                }
            }
            @if total > PAGE_SIZE { (pager(view, start..end, total)) }
        }
    };
    Ok(page("Fleet", Some(user), body))
}

/// Reviewers' disagreement with the machine: `2 of 9 (22 %)`, or a dash with nothing judged.
fn disagreement(r: &ReviewerAgreement) -> Markup {
    html! {
        @if r.judged == 0 { span.muted { "—" } }
        @else {
            span title={ (r.missed) " accepted but marked out of focus, " (r.false_alarms) " flagged but marked in focus" } {
                (r.missed + r.false_alarms) " of " (r.judged) " (" (percent(r.rate())) ")"
            }
        }
    }
}

/// "230 microscopes · 180 online · 12 scanning · 9 need attention".
fn summary(rows: &[Row<'_>], running: &[JobView]) -> String {
    let online = rows.iter().filter(|r| r.online).count();
    let scanning = running.iter().filter(|j| j.microscope.is_some()).count();
    let attention = rows.iter().filter(|r| !r.concerns.is_empty()).count();
    format!(
        "{} microscopes · {online} online · {scanning} scanning · {attention} need attention",
        rows.len()
    )
}

/// `GET /fleet`.
pub async fn show(
    State(state): State<AppState>,
    user: WebUser,
    Query(query): Query<FleetQuery>,
) -> Result<Markup, WebError> {
    let view = View::parse(&query).map_err(ApiError::from)?;
    render(&state, &user, &view).await
}

fn trend(
    title: &str,
    y_label: &str,
    jobs: &[JobQuality],
    value: fn(&JobQuality) -> f64,
    colour: usize,
    y: YAxis,
) -> Markup {
    let (y_range, min_y_span) = match y {
        YAxis::Fixed(lo, hi) => (Some((lo, hi)), 0.0),
        YAxis::AtLeast(span) => (None, span),
    };
    plot::chart(&Chart {
        title: title.into(),
        description: format!(
            "{title} for each of the last {} scans, oldest first.",
            jobs.len()
        ),
        x_label: "scan, oldest first".into(),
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
        min_y_span,
        x_range: Some((0.5, jobs.len() as f64 + 0.5)),
        whole_x: true,
        ..Chart::default()
    })
}

/// How a trend's y axis is scaled.
#[derive(Debug, Clone, Copy)]
enum YAxis {
    /// Always this range (a fraction's 0–1).
    Fixed(f64, f64),
    /// Fitted to the data, at least this span.
    AtLeast(f64),
}

/// `GET /fleet/{name}`: one microscope, its concerns and its focus quality scan by scan.
pub async fn microscope(
    State(state): State<AppState>,
    user: WebUser,
    ApiPath(name): ApiPath<String>,
) -> Result<Markup, WebError> {
    let who = user.user.access();
    // Another clinic's microscope is as unknown as one never registered.
    let microscopes = admin::microscopes_for(state.accounts.as_ref(), &who).await?;
    let m = microscopes
        .iter()
        .find(|m| m.name == name)
        .ok_or_else(|| ApiError::NotFound(format!("no microscope is named `{name}`")))?;
    let running = running_scans(&state, &who).await?;
    let jobs = state
        .review
        .microscope_quality(who.figures(), &name)
        .await?;
    let now_ms = state.clock.now_ms();
    let reviewers = ReviewerAgreement::of(
        &state
            .queue
            .marked_stacks(who.figures(), Some(&name))
            .await?,
    );
    let r = Row::new(m, now_ms, &running, &jobs, reviewers);
    let body = html! {
        nav.actions aria-label="Fleet" { a href="/fleet" { "← Fleet" } }
        dl.facts {
            div { dt { "Status" } dd { (status_badge(&r)) } }
            div { dt { "Last seen" } dd { @match m.last_seen_ms { Some(t) => { (ago(now_ms, t)) " · " (time(t)) }, None => "never" } } }
            div { dt { "Objective" } dd { (m.capabilities.as_ref().map_or("—", |c| c.objective.as_str())) } }
            div { dt { "Agent" } dd { (m.agent_version.as_deref().unwrap_or("—")) } }
            div { dt { "Centred, last " (RECENT_FOR_CONCERN) " scans" } dd { (percent(r.recent.centred)) } }
            div { dt { "Scans shown" } dd { (jobs.len()) } }
        }
        h2 { "Needs attention" }
        @if r.concerns.is_empty() {
            p #concerns.muted { "Nothing: its last scans are centred, steady and it is heard from." }
        } @else {
            ul #concerns { @for c in &r.concerns { li.warning { (c.reason(now_ms)) } } }
        }
        @if !r.running.is_empty() {
            h2 { "Scanning now" }
            div #current data-live="/api/v1/jobs?state=running&limit=200" { (current_scans(&r.running, &who)) }
        }
        h2 { "Focus quality" }
        @if jobs.is_empty() {
            p.muted { "No scans stored yet." }
        } @else {
            div.grid2 {
                (trend("Fraction centred", "fraction of stacks centred", &jobs, |j| j.centred, 0, YAxis::Fixed(0.0, 1.0)))
                (trend("Restarts per site", "autofocus restarts per site", &jobs, |j| j.restarts_per_site, 1, YAxis::Fixed(0.0, 1.0)))
                (trend("Measured lag (backlash + frame latency)", "lag (µm)", &jobs, |j| j.lag_um, 2, YAxis::AtLeast(LAG_MIN_SPAN_UM)))
                (trend("Focal drift", "drift (µm/min)", &jobs, |j| j.drift_um_per_min, 4, YAxis::AtLeast(DRIFT_MIN_SPAN_UM_PER_MIN)))
            }
            p.muted { "A scan is flagged below " (percent(CENTRED_MIN)) " centred. Drift is fitted with the slide's tilt (a plane plus a steady drift over the scan's own time); it needs at least two rows of sites." }
            div.table-wrap {
                table #scans .cards {
                    thead { tr {
                        th scope="col" { "Scan" } th scope="col" { "Started" } th scope="col" class="num" { "Sites" }
                        th scope="col" class="num" { "Centred" } th scope="col" class="num" { "Restarts / site" }
                        th scope="col" class="num" { "Lag (µm)" } th scope="col" class="num" { "Drift (µm/min)" }
                    } }
                    tbody {
                        @for j in jobs.iter().rev() {
                            tr class=[(j.centred < CENTRED_MIN).then_some("warned")] {
                                th scope="row" data-label="Scan" {
                                    @if who.role_in(&j.clinic).is_some() { a href={ "/jobs/" (j.job_id) } { (j.sample_id) } }
                                    @else { "a scan of clinic " (j.clinic) }
                                }
                                td data-label="Started" { (time(j.at_ms)) }
                                td.num data-label="Sites" { (j.sites) }
                                td.num data-label="Centred" { (percent(j.centred)) }
                                td.num data-label="Restarts / site" { (num(j.restarts_per_site, 2)) }
                                td.num data-label="Lag (µm)" { (num(j.lag_um, 2)) }
                                td.num data-label="Drift (µm/min)" { (num(j.drift_um_per_min, 3)) }
                            }
                        }
                    }
                }
            }
        }
    };
    Ok(page(&format!("Microscope {name}"), Some(&user), body))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn microscope(name: &str, status: &str, last_seen_ms: Option<i64>) -> MicroscopeView {
        MicroscopeView {
            name: name.into(),
            status: status.into(),
            capabilities: None,
            agent_version: None,
            clinic: "default".into(),
            last_seen_ms,
        }
    }

    fn scan(centred: f64) -> JobQuality {
        JobQuality {
            job_id: "j".into(),
            sample_id: "s".into(),
            clinic: "default".into(),
            at_ms: 0,
            sites: 10,
            centred,
            restarts_per_site: 0.1,
            lag_um: 6.9,
            drift_um_per_min: 0.0,
            z_step_suspect_um: None,
        }
    }

    #[test]
    fn attention_comes_first_then_names() {
        let now = 10_000_000;
        let ms = [
            microscope("a-healthy", "active", Some(now)),
            microscope("b-retired", "revoked", None),
            microscope("c-new", "pending", None),
            microscope("d-silent", "active", Some(now - 3_600_000)),
            microscope("e-blurry", "active", Some(now)),
        ];
        let good = vec![scan(1.0); 3];
        let blurry = vec![scan(0.5); 3];
        let none = Vec::new();
        let jobs = |m: &MicroscopeView| match m.name.as_str() {
            "a-healthy" | "d-silent" => &good,
            "e-blurry" => &blurry,
            _ => &none,
        };
        let mut rows: Vec<Row<'_>> = ms
            .iter()
            .map(|m| Row::new(m, now, &[], jobs(m), ReviewerAgreement::default()))
            .collect();
        order(&mut rows, SortKey::Attention, false);
        let names: Vec<&str> = rows.iter().map(|r| r.m.name.as_str()).collect();
        assert_eq!(
            names,
            ["d-silent", "e-blurry", "c-new", "a-healthy", "b-retired"]
        );
        assert!(rows[0].concerns[0].reason(now).contains("offline for 1 h"));
        // A figure column puts microscopes without one last, whichever the order.
        for descending in [false, true] {
            order(&mut rows, SortKey::Centred, descending);
            let last: Vec<&str> = rows[3..].iter().map(|r| r.m.name.as_str()).collect();
            assert_eq!(last, ["b-retired", "c-new"], "descending {descending}");
        }
        order(&mut rows, SortKey::Centred, false);
        assert_eq!(rows[0].m.name, "e-blurry");
        order(&mut rows, SortKey::Name, true);
        assert_eq!(rows[0].m.name, "e-blurry");
        assert_eq!(rows[4].m.name, "a-healthy");
    }

    #[test]
    fn a_bad_query_names_its_field() {
        let q = |sort: &str, order: &str, page: &str| FleetQuery {
            sort: sort.into(),
            order: order.into(),
            page: page.into(),
            q: String::new(),
            clinic: String::new(),
        };
        assert_eq!(View::parse(&q("colour", "", "")).unwrap_err().field, "sort");
        assert_eq!(View::parse(&q("", "up", "")).unwrap_err().field, "order");
        assert_eq!(View::parse(&q("", "", "0")).unwrap_err().field, "page");
        let v = View::parse(&q("lag", "", "3")).unwrap();
        assert_eq!((v.sort, v.descending, v.page), (SortKey::Lag, true, 3));
        assert_eq!(
            v.href(SortKey::Name, false, 1),
            "/fleet?sort=name&order=asc"
        );
    }
}
