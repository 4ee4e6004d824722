//! The queue page, the submission form and cancelling.

use std::collections::BTreeMap;

use axum::Form;
use axum::extract::{Query, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Redirect, Response};
use bloodscan_protocol::NOMINAL_Z_STEP_UM;
use bloodscan_protocol::api::{Grid, JobSpec, JobState, JobView, StackSpec, SubmitJob, Target};
use bloodscan_protocol::{Method, ReviewStatus, SavePolicy};
use maud::{Markup, html};
use serde::Deserialize;

use super::layout::{page, progress, state_badge, time};
use super::{WebError, WebUser};
use crate::admin;
use crate::auth::ClinicRole;
use crate::http::{ApiError, ApiPath, detached, run_detached};
use crate::jobs::{JobError, JobFilter};
use crate::state::AppState;
use crate::validate::Invalid;

/// Filters of the queue page.
#[derive(Debug, Default, Deserialize)]
#[serde(default)]
pub struct ListQuery {
    state: String,
    review: String,
    clinic: String,
}

/// A job's time on the queue page: how long it took once finished, how long it has run (and,
/// from the pace of its sites so far, about how long it has left), or nothing yet when queued.
fn job_time(job: &JobView, now_ms: i64) -> Markup {
    let s = |ms: i64| super::layout::duration(ms.max(0) as f64 / 1000.0);
    html! {
        @match (job.started_ms, job.finished_ms) {
            (Some(start), Some(end)) => { "took " (s(end - start)) }
            (Some(start), None) => {
                "running " (s(now_ms - start))
                @if job.sites_done > 0 && job.sites_total > job.sites_done {
                    @let per_site = (now_ms - start) / i64::from(job.sites_done);
                    br; span.muted data-role="eta" { "about " (s(per_site * i64::from(job.sites_total - job.sites_done))) " left" }
                }
            }
            _ => span.muted { "—" },
        }
    }
}

/// A cancel button for a job that can still be cancelled, for a coordinator of its clinic.
pub fn cancel_form(user: &WebUser, job: &JobView) -> Markup {
    html! {
        @if user.coordinates(&job.clinic) && !job.state.is_final() {
            form method="post" action={ "/jobs/" (job.id) "/cancel" } data-role="cancel" data-once {
                input type="hidden" name="csrf" value=(user.csrf());
                button.danger type="submit" aria-label={ "Cancel scan " (job.spec.sample_id) } { "Cancel" }
            }
        }
    }
}

/// `GET /jobs`: every recent job with its live state and progress.
pub async fn list(
    State(state): State<AppState>,
    user: WebUser,
    Query(query): Query<ListQuery>,
) -> Result<Markup, WebError> {
    let filter = match query.state.as_str() {
        "" => None,
        s => Some(JobState::parse(s).ok_or_else(|| {
            ApiError::from(Invalid::new("state", format!("`{s}` is not a job state")))
        })?),
    };
    let review = match query.review.as_str() {
        "" => None,
        s => Some(ReviewStatus::parse(s).ok_or_else(|| {
            ApiError::from(Invalid::new(
                "review",
                format!("`{s}` is not a review status"),
            ))
        })?),
    };
    let who = user.user.access();
    let clinic = Some(query.clinic.trim()).filter(|c| !c.is_empty());
    let jobs = state
        .queue
        .jobs(
            &who,
            JobFilter {
                state: filter,
                clinic,
                review,
            },
            200,
        )
        .await?;
    let clinics = user.clinic_names(&state).await?;
    let several = clinics.len() > 1;
    let now_ms = state.clock.now_ms();
    let body = html! {
        div.actions {
            @if user.can_submit() { a href="/jobs/new" { button.primary type="button" tabindex="-1" { "New scan" } } }
            form.filters method="get" action="/jobs" {
                @if several {
                    label for="clinic-filter" { "Clinic " }
                    select #clinic-filter name="clinic" data-autosubmit {
                        option value="" selected[clinic.is_none()] { "all of mine" }
                        @for c in &clinics { option value=(c) selected[clinic == Some(c.as_str())] { (c) } }
                    }
                    " "
                }
                label for="state-filter" { "Show " }
                select #state-filter name="state" data-autosubmit {
                    option value="" selected[filter.is_none()] { "all states" }
                    @for s in JobState::ALL {
                        option value=(s.as_str()) selected[filter == Some(s)] { (super::layout::state_label(s)) }
                    }
                }
                label for="review-filter" { " review " }
                select #review-filter name="review" data-autosubmit {
                    option value="" selected[review.is_none()] { "any" }
                    @for r in ReviewStatus::ALL {
                        option value=(r.as_str()) selected[review == Some(r)] { (r.label()) }
                    }
                }
                noscript { button type="submit" { "Filter" } }
            }
        }
        @if jobs.is_empty() {
            @if clinics.is_empty() {
                p.muted data-role="no-clinic" { "Your role shows every clinic's figures, not their scans: see the " a href="/fleet" { "fleet" } "." }
            } @else {
                p.muted { "No scans yet." @if user.can_submit() { " " a href="/jobs/new" { "Submit one." } } }
            }
        } @else {
            div.table-wrap {
                table.cards data-live="/api/v1/jobs?limit=200" {
                    caption.muted { (jobs.len()) " most recent scans" }
                    thead { tr {
                        th scope="col" { "Sample" } th scope="col" { "State" } th scope="col" { "Progress" }
                        th scope="col" { "Time" } th scope="col" { "Review" }
                        th scope="col" { "Microscope" } @if several { th scope="col" { "Clinic" } }
                        th scope="col" { "Submitted" } th scope="col" { span.muted { "Actions" } }
                    } }
                    tbody {
                        @for job in &jobs {
                            tr data-job-id=(job.id) data-state=(job.state.as_str()) data-done=(job.sites_done) {
                                th scope="row" data-label="Sample" { a href={ "/jobs/" (job.id) } { (job.spec.sample_id) } }
                                td data-label="State" { (state_badge(job.state)) }
                                td data-label="Progress" {
                                    (progress(job.sites_done, job.sites_total, &format!("Sites done for {}", job.spec.sample_id)))
                                    @if job.sites_failed > 0 || job.sites_flagged > 0 {
                                        br; span.muted data-role="site-outcomes" { (job.sites_failed) " failed · " (job.sites_flagged) " flagged" }
                                    }
                                    @if let Some(why) = &job.unschedulable { br; span.warning data-role="unschedulable" { "Waiting: " (why) } }
                                }
                                td data-label="Time" data-role="time" { (job_time(job, now_ms)) }
                                td data-label="Review" { (super::reviewing::status_badge(job.review_status)) }
                                td data-role="microscope" data-label="Microscope" { (job.microscope.as_deref().unwrap_or("—")) }
                                @if several { td data-label="Clinic" { (job.clinic) } }
                                td data-label="Submitted" { (time(job.created_ms)) @if let Some(by) = &job.submitted_by { br; span.muted data-role="submitter" { "by " (by) } } }
                                td data-label="" { (cancel_form(&user, job)) }
                            }
                        }
                    }
                }
            }
        }
    };
    Ok(page("Scans", Some(&user), body))
}

/// What the submission form sends; every field is text, so a wrong value gets a message beside
/// its field rather than a rejection of the whole request.
#[derive(Debug, Clone, Deserialize)]
#[serde(default)]
pub struct SubmitForm {
    csrf: String,
    idempotency_key: String,
    sample_id: String,
    target: String,
    columns: String,
    rows: String,
    overlap_pct: String,
    images: String,
    dz_um: String,
    method: String,
    save_policy: String,
    priority: String,
    clinic: String,
}

impl Default for SubmitForm {
    fn default() -> Self {
        SubmitForm {
            csrf: String::new(),
            idempotency_key: uuid::Uuid::new_v4().to_string(),
            sample_id: String::new(),
            target: format!("objective:{DEFAULT_OBJECTIVE}"),
            columns: "10".into(),
            rows: "10".into(),
            overlap_pct: "40".into(),
            images: "9".into(),
            dz_um: "0.5".into(),
            method: "smart".into(),
            save_policy: "focused".into(),
            priority: "0".into(),
            clinic: String::new(),
        }
    }
}

/// The agent's default objective, offered when no microscope has said what it has.
const DEFAULT_OBJECTIVE: &str = "100x-oil";

type FieldErrors = BTreeMap<&'static str, String>;

/// The objectives active microscopes report, most common first.
fn objectives(fleet: &[bloodscan_protocol::api::MicroscopeView]) -> Vec<String> {
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for m in fleet.iter().filter(|m| m.status == "active") {
        if let Some(c) = &m.capabilities {
            *counts.entry(c.objective.clone()).or_default() += 1;
        }
    }
    let mut list: Vec<(String, usize)> = counts.into_iter().collect();
    list.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let mut out: Vec<String> = list.into_iter().map(|(o, _)| o).collect();
    if out.is_empty() {
        out.push(DEFAULT_OBJECTIVE.into());
    }
    out
}

fn parse_number<T: std::str::FromStr>(
    errors: &mut FieldErrors,
    field: &'static str,
    value: &str,
    what: &str,
) -> Option<T> {
    match value.trim().parse::<T>() {
        Ok(v) => Some(v),
        Err(_) => {
            errors.insert(
                field,
                if value.trim().is_empty() {
                    format!("Enter {what}.")
                } else {
                    format!("`{}` is not {what}.", value.trim())
                },
            );
            None
        }
    }
}

impl SubmitForm {
    /// The submission, or a message per bad field.
    fn parse(&self) -> Result<SubmitJob, FieldErrors> {
        let mut errors = FieldErrors::new();
        let target = match self.target.split_once(':') {
            Some(("objective", o)) if !o.is_empty() => Some(Target::Objective(o.to_owned())),
            Some(("microscope", m)) if !m.is_empty() => Some(Target::Microscope(m.to_owned())),
            _ => {
                errors.insert("target", "Choose a microscope.".into());
                None
            }
        };
        let columns = parse_number::<u32>(&mut errors, "columns", &self.columns, "a whole number");
        let rows = parse_number::<u32>(&mut errors, "rows", &self.rows, "a whole number");
        let overlap_pct = parse_number::<f64>(
            &mut errors,
            "overlap_pct",
            &self.overlap_pct,
            "a percentage",
        );
        if overlap_pct.is_some_and(|p| !(0.0..95.0).contains(&p)) {
            errors.insert("overlap_pct", "Use 0 to 94 %.".into());
        }
        let images = parse_number::<u32>(&mut errors, "images", &self.images, "a whole number");
        let dz_um = parse_number::<f64>(&mut errors, "dz_um", &self.dz_um, "a distance in µm");
        let dz_steps = dz_um.and_then(|um| {
            let steps = um / NOMINAL_Z_STEP_UM;
            if um.is_finite() && um > 0.0 && (steps - steps.round()).abs() < 1e-6 {
                u32::try_from(steps.round() as i64).ok()
            } else {
                errors.insert(
                    "dz_um",
                    format!("Use a positive multiple of the {NOMINAL_Z_STEP_UM} µm motor step."),
                );
                None
            }
        });
        let priority =
            parse_number::<i32>(&mut errors, "priority", &self.priority, "a whole number");
        let method = self
            .method
            .parse::<Method>()
            .map_err(|e| errors.insert("method", format!("{e}.")))
            .ok();
        let save_policy = self
            .save_policy
            .parse::<SavePolicy>()
            .map_err(|e| errors.insert("save_policy", format!("{e}.")))
            .ok();
        if self.idempotency_key.is_empty() {
            errors.insert("form", "The form is incomplete; reload the page.".into());
        }
        // The shared checks run on what parsed, a valid stand-in where a field did not, so the
        // form shows every field's problem at once; a stand-in's field already has its message.
        let spec = JobSpec {
            sample_id: self.sample_id.trim().to_owned(),
            target: target.unwrap_or_else(|| Target::Objective(DEFAULT_OBJECTIVE.into())),
            grid: Grid {
                columns: columns.unwrap_or(1),
                rows: rows.unwrap_or(1),
                overlap: overlap_pct.unwrap_or(40.0) / 100.0,
            },
            stack: StackSpec {
                images: images.unwrap_or(9),
                dz_steps: dz_steps.unwrap_or(10),
            },
            method: method.unwrap_or(Method::Smart),
            save_policy: save_policy.unwrap_or(SavePolicy::Focused { plus_minus: 0 }),
            priority: priority.unwrap_or(0),
            max_failed_sites_in_a_row: bloodscan_protocol::DEFAULT_MAX_FAILED_SITES_IN_A_ROW,
            sites: None,
        };
        for invalid in crate::validate::spec_problems(&spec) {
            errors
                .entry(form_field(&invalid.field))
                .or_insert(invalid.message);
        }
        if errors.is_empty() {
            Ok(SubmitJob {
                spec,
                idempotency_key: Some(self.idempotency_key.clone()),
                clinic: Some(self.clinic.trim().to_owned()).filter(|c| !c.is_empty()),
            })
        } else {
            Err(errors)
        }
    }
}

/// The form field beside which a failure of the shared checks on `field` (a path into the
/// submission) is shown.
fn form_field(field: &str) -> &'static str {
    match field {
        "spec.sample_id" => "sample_id",
        p if p.starts_with("spec.target") => "target",
        "spec.grid.overlap" => "overlap_pct",
        "spec.grid" => "columns",
        "spec.stack.images" => "images",
        "spec.stack.dz_steps" => "dz_um",
        "spec.method" => "method",
        "spec.save_policy" => "save_policy",
        "spec.priority" => "priority",
        "clinic" => "clinic",
        _ => "form",
    }
}

/// The field's message, if it has one.
fn error_of<'a>(errors: &'a FieldErrors, field: &str) -> Option<&'a str> {
    errors.get(field).map(String::as_str)
}

fn field(
    label: &str,
    name: &str,
    hint: Option<&str>,
    errors: &FieldErrors,
    control: Markup,
) -> Markup {
    html! {
        div.field {
            label for=(name) { (label) }
            (control)
            @if let Some(h) = hint { small #{ (name) "-hint" } { (h) } }
            @if let Some(e) = error_of(errors, name) { p.error #{ (name) "-error" } role="alert" { (e) } }
        }
    }
}

fn described_by(name: &str, hint: bool, errors: &FieldErrors) -> String {
    let mut ids = Vec::new();
    if hint {
        ids.push(format!("{name}-hint"));
    }
    if errors.contains_key(name) {
        ids.push(format!("{name}-error"));
    }
    ids.join(" ")
}

/// A text input; `numeric` brings up a number keypad on a tablet without a spinner's quirks.
fn input(name: &str, value: &str, numeric: bool, hint: bool, errors: &FieldErrors) -> Markup {
    let by = described_by(name, hint, errors);
    html! {
        input #(name) name=(name) type="text" value=(value) inputmode=[numeric.then_some("decimal")]
            aria-invalid=[errors.contains_key(name).then_some("true")]
            aria-describedby=[(!by.is_empty()).then_some(by.as_str())];
    }
}

async fn submit_page(
    state: &AppState,
    user: &WebUser,
    form: &SubmitForm,
    errors: &FieldErrors,
) -> Result<Markup, WebError> {
    let fleet = admin::microscopes_for(state.accounts.as_ref(), &user.user.access()).await?;
    let objectives = objectives(&fleet);
    let clinics = user.coordinated_clinics(state).await?;
    let option = |value: String, label: String| {
        html! { option value=(value) selected[form.target == value] { (label) } }
    };
    let save_policies = [
        ("focused", "the focused image only"),
        ("focused:1", "the focused image ± 1"),
        ("focused:2", "the focused image ± 2"),
        ("all", "every image of the stack"),
    ];
    let body = html! {
        form.card method="post" action="/jobs/new" data-once novalidate {
            input type="hidden" name="csrf" value=(user.csrf());
            input type="hidden" name="idempotency_key" value=(form.idempotency_key);
            @if let Some(e) = error_of(errors, "form") { p.error-message role="alert" #form-error { (e) } }
            @if clinics.len() > 1 {
                (field("Clinic", "clinic", Some("The scan and its images belong to this clinic."), errors, html! {
                    select #clinic name="clinic" aria-invalid=[errors.contains_key("clinic").then_some("true")] {
                        option value="" selected[form.clinic.is_empty()] { "choose the clinic" }
                        @for c in &clinics { option value=(c) selected[form.clinic == *c] { (c) } }
                    }
                }))
            }
            (field("Sample id", "sample_id", Some("As written on the slide, up to 64 characters."), errors,
                input("sample_id", &form.sample_id, false, true, errors)))
            (field("Microscope", "target", None, errors, html! {
                select #target name="target" aria-invalid=[errors.contains_key("target").then_some("true")] {
                    optgroup label="Any suitable microscope" {
                        @for o in &objectives { (option(format!("objective:{o}"), format!("any with a {o} objective"))) }
                    }
                    optgroup label="A named microscope" {
                        @for m in fleet.iter().filter(|m| m.status == "active" && (clinics.len() < 2 || clinics.contains(&m.clinic))) {
                            (option(format!("microscope:{}", m.name), if clinics.len() > 1 { format!("{} ({})", m.name, m.clinic) } else { m.name.clone() }))
                        }
                    }
                }
            }))
            div.row {
                (field("Columns", "columns", None, errors, input("columns", &form.columns, true, false, errors)))
                (field("Rows", "rows", None, errors, input("rows", &form.rows, true, false, errors)))
                (field("Overlap (%)", "overlap_pct", Some("Between neighbouring fields of view."), errors,
                    input("overlap_pct", &form.overlap_pct, true, true, errors)))
            }
            div.row {
                (field("Images per stack", "images", Some("Odd, 3–31; the paper uses 9."), errors,
                    input("images", &form.images, true, true, errors)))
                (field("Step between images (µm)", "dz_um", Some("A multiple of 0.05 µm; the paper uses 0.5."), errors,
                    input("dz_um", &form.dz_um, true, true, errors)))
            }
            div.row {
                (field("Focus method", "method", None, errors, html! {
                    select #method name="method" aria-invalid=[errors.contains_key("method").then_some("true")] {
                        @for m in Method::ALL { option value=(m.name()) selected[form.method == m.name()] { (m.name()) } }
                    }
                }))
                (field("Images to keep", "save_policy", None, errors, html! {
                    select #save_policy name="save_policy" aria-invalid=[errors.contains_key("save_policy").then_some("true")] {
                        @for (value, label) in save_policies { option value=(value) selected[form.save_policy == value] { (label) } }
                    }
                }))
                (field("Priority", "priority", Some("−100 to 100; higher runs first."), errors,
                    input("priority", &form.priority, true, true, errors)))
            }
            (estimate(state, user, form).await?)
            button.primary type="submit" { "Queue the scan" }
        }
    };
    Ok(page("New scan", Some(user), body))
}

/// What the form's scan will take, from what the fleet measured: the time at its recent pace
/// (modelled seconds a site over the last scans' stacks), the area from the last scan's field of
/// view, and the scans queued ahead of it; each said only when it is known, kept current by the
/// page's script as the grid changes.
async fn estimate(state: &AppState, user: &WebUser, form: &SubmitForm) -> Result<Markup, WebError> {
    let who = user.user.access();
    let recent = state.queue.recent_stacks(who.jobs(), 10, None).await?;
    let s_per_site = (!recent.is_empty())
        .then(|| recent.iter().map(|s| s.modelled_s).sum::<f64>() / recent.len() as f64)
        .filter(|s| s.is_finite() && *s > 0.0);
    let field_um = match state
        .queue
        .jobs(
            &who,
            JobFilter {
                state: Some(JobState::Succeeded),
                ..JobFilter::default()
            },
            1,
        )
        .await?
        .first()
    {
        Some(last) => state
            .queue
            .site_records(&who, &last.id, None)
            .await?
            .iter()
            .find_map(|s| s.diagnostics.field_of_view_um),
        None => None,
    };
    let priority: i32 = form.priority.trim().parse().unwrap_or(0);
    // Queued scans of every clinic share the fleet's microscopes only within a clinic: count
    // the ones this person's clinics queued.
    let ahead = state
        .queue
        .jobs(
            &who,
            JobFilter {
                state: Some(JobState::Queued),
                ..JobFilter::default()
            },
            1000,
        )
        .await?
        .iter()
        .filter(|j| j.spec.priority >= priority)
        .count();
    let columns: f64 = form.columns.trim().parse().unwrap_or(0.0);
    let rows: f64 = form.rows.trim().parse().unwrap_or(0.0);
    let overlap = form.overlap_pct.trim().parse::<f64>().unwrap_or(0.0) / 100.0;
    let sites = columns * rows;
    let span = |n: f64, fov: f64| fov * (1.0 + (n - 1.0).max(0.0) * (1.0 - overlap));
    Ok(html! {
        p.estimate #estimate aria-live="polite"
            data-s-per-site=[s_per_site.map(|s| format!("{s:.1}"))]
            data-field-um=[field_um.map(|f| format!("{:.1} {:.1}", f[0], f[1]))] {
            span data-role="estimate-sites" { (sites) " sites" }
            @if let Some(s) = s_per_site {
                " · about " span data-role="estimate-time" { (super::layout::duration(s * sites)) }
                " at the fleet's recent pace (" (format!("{s:.0}")) " s a site)"
            } @else { " · time: known once the fleet has scanned" }
            @if let Some(f) = field_um {
                " · " span data-role="estimate-area" { (format!("{:.2} × {:.2} mm", span(columns, f[0]) / 1000.0, span(rows, f[1]) / 1000.0)) }
            }
            " · " span data-role="queue-position" { (ahead) } " scan(s) queued ahead of it"
        }
    })
}

/// `GET /jobs/new`: the submission form.
pub async fn new_form(State(state): State<AppState>, user: WebUser) -> Result<Markup, WebError> {
    user.require(ClinicRole::Coordinator)?;
    let fleet = admin::microscopes_for(state.accounts.as_ref(), &user.user.access()).await?;
    let form = SubmitForm {
        target: format!("objective:{}", objectives(&fleet)[0]),
        ..SubmitForm::default()
    };
    submit_page(&state, &user, &form, &FieldErrors::new()).await
}

/// `POST /jobs/new`: validates, queues (once per form), and goes to the job's page.
pub async fn submit(
    State(state): State<AppState>,
    user: WebUser,
    Form(form): Form<SubmitForm>,
) -> Result<Response, WebError> {
    user.require(ClinicRole::Coordinator)?;
    user.check_csrf(&form.csrf)?;
    let errors = match form.parse() {
        Ok(request) => {
            let queued = {
                let (state, account) = (state.clone(), user.user.clone());
                run_detached(async move { state.queue.submit(&account.access(), request).await })
                    .await?
            };
            match queued {
                Ok((job, _created)) => {
                    return Ok(Redirect::to(&format!("/jobs/{}", job.id)).into_response());
                }
                Err(JobError::Invalid(invalid)) => {
                    FieldErrors::from([(form_field(&invalid.field), invalid.message)])
                }
                Err(JobError::Conflict { message, .. }) => FieldErrors::from([("form", message)]),
                Err(e) => return Err(ApiError::from(e).into()),
            }
        }
        Err(errors) => errors,
    };
    let markup = submit_page(&state, &user, &form, &errors).await?;
    Ok((StatusCode::UNPROCESSABLE_ENTITY, markup).into_response())
}

/// What the cancel button sends.
#[derive(Debug, Default, Deserialize)]
#[serde(default)]
pub struct CancelForm {
    csrf: String,
}

/// `POST /jobs/{id}/cancel`.
pub async fn cancel(
    State(state): State<AppState>,
    user: WebUser,
    ApiPath(job_id): ApiPath<String>,
    Form(form): Form<CancelForm>,
) -> Result<Response, WebError> {
    user.check_csrf(&form.csrf)?;
    let reason = format!("cancelled by {} from the web page", user.user.username);
    let id = job_id.clone();
    let account = user.user.clone();
    detached(async move {
        state
            .queue
            .cancel(&account.access(), &id, Some(&reason))
            .await
    })
    .await?;
    Ok(Redirect::to(&format!("/jobs/{job_id}")).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_good_form_becomes_a_submission() {
        let form = SubmitForm {
            sample_id: " smear-1 ".into(),
            dz_um: "0.5".into(),
            ..SubmitForm::default()
        };
        let s = form.parse().unwrap();
        assert_eq!(s.spec.sample_id, "smear-1");
        assert_eq!(s.spec.stack.dz_steps, 10);
        // Overlap the stitcher uses (it ignores pairs under 20 %), as the demo and CLI do.
        assert_eq!(s.spec.grid.overlap, 0.4);
        assert_eq!(s.spec.target, Target::Objective("100x-oil".into()));
    }

    #[test]
    fn each_bad_field_gets_its_own_message() {
        let form = SubmitForm {
            columns: "ten".into(),
            rows: "".into(),
            overlap_pct: "120".into(),
            dz_um: "0.33".into(),
            target: "nonsense".into(),
            priority: "1.5".into(),
            images: "8".into(),
            ..SubmitForm::default()
        };
        let errors = form.parse().unwrap_err();
        // Fields that parse but fail the shared checks are named too, in the same answer.
        for f in [
            "sample_id",
            "images",
            "columns",
            "rows",
            "overlap_pct",
            "dz_um",
            "target",
            "priority",
        ] {
            assert!(errors.contains_key(f), "{f}: {errors:?}");
        }
        assert!(errors["columns"].contains("`ten`"));
    }

    #[test]
    fn shared_validation_failures_land_beside_their_fields() {
        let spec = |grid: bloodscan_protocol::api::Grid| SubmitJob {
            idempotency_key: None,
            clinic: None,
            spec: JobSpec {
                grid,
                sample_id: "S-1".into(),
                ..SubmitForm {
                    sample_id: "S-1".into(),
                    ..SubmitForm::default()
                }
                .parse()
                .unwrap()
                .spec
            },
        };
        let field_of = |submit: SubmitJob| {
            form_field(&crate::validate::submission(&submit).unwrap_err().field)
        };
        let mut grid = spec(Grid {
            columns: 2,
            rows: 2,
            overlap: 0.4,
        })
        .spec
        .grid;
        grid.overlap = 0.99;
        assert_eq!(field_of(spec(grid)), "overlap_pct");
        grid.overlap = 0.1;
        grid.columns = 1000;
        grid.rows = 1000;
        assert_eq!(field_of(spec(grid)), "columns");
        assert_eq!(form_field("spec.target.microscope"), "target");
        assert_eq!(form_field("spec.stack.dz_steps"), "dz_um");
        assert_eq!(form_field("idempotency_key"), "form");
    }
}
