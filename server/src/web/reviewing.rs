//! What a reviewer records from the pages: a scan's review status and comment, a mark on each
//! field, and (coordinators) the rescan of the marked fields; the forms and their handlers.

use axum::Form;
use axum::extract::State;
use axum::response::{IntoResponse, Redirect, Response};
use bloodscan_protocol::api::JobView;
use bloodscan_protocol::review::{
    FieldMark, FieldMarkView, MarkField, RequestRescan, RescanOn, ReviewStatus, ReviewView,
    SetReview,
};
use maud::{Markup, html};
use serde::Deserialize;

use super::layout::time;
use super::{WebError, WebUser};
use crate::http::{ApiError, ApiPath, detached};
use crate::state::AppState;
use crate::validate::Invalid;

/// A review status as a badge.
pub fn status_badge(status: ReviewStatus) -> Markup {
    html! { span class={ "badge review-" (status.as_str()) } data-review=(status.as_str()) { (status.label()) } }
}

/// The job page's review panel: where the review stands, the form to move it, the rescans.
/// `rescanned` are the sites whose newest version a rescan stored: marks on their older
/// version ask for nothing more.
pub fn panel(user: &WebUser, job: &JobView, review: &ReviewView, rescanned: &[u32]) -> Markup {
    let to_rescan: Vec<u32> = review
        .sites_to_rescan()
        .into_iter()
        .filter(|s| !rescanned.contains(s))
        .collect();
    html! {
        section #review aria-labelledby="review-heading" {
            h2 #review-heading { "Review" }
            p {
                (status_badge(review.status))
                @if let Some(by) = &review.reviewer { " by " strong { (by) } }
                @if let Some(at) = review.at_ms { " · " (time(at)) }
            }
            @if let Some(comment) = &review.comment { blockquote data-role="review-comment" { (comment) } }
            @if let Some(original) = &review.rescan_of {
                p { "A rescan of fields of " a href={ "/jobs/" (original) } { "scan " (short(original)) } "." }
            }
            @if !review.rescans.is_empty() {
                p { "Rescans: "
                    @for (k, r) in review.rescans.iter().enumerate() {
                        @if k > 0 { ", " }
                        a href={ "/jobs/" (r) } data-role="rescan-link" { (short(r)) }
                    }
                    ". Their fields replace these on the mosaic and the slide."
                }
            }
            p.muted { (review.marks.len()) " field(s) marked; " (to_rescan.len()) " to rescan (out of focus, artefact or other)." }
            form.review-form method="post" action={ "/jobs/" (job.id) "/review" } {
                input type="hidden" name="csrf" value=(user.csrf());
                label { "Status "
                    select #review-status name="status" {
                        @for s in ReviewStatus::ALL {
                            option value=(s.as_str()) selected[s == review.status] { (s.label()) }
                        }
                    }
                }
                label { "Comment " input type="text" name="comment" maxlength="1000" value=[review.comment.as_deref()]; }
                button type="submit" { "Save review" }
            }
            @if user.coordinates(&job.clinic) && !to_rescan.is_empty() {
                form method="post" action={ "/jobs/" (job.id) "/rescan" } data-role="rescan" data-once {
                    input type="hidden" name="csrf" value=(user.csrf());
                    label { "Run on "
                        select name="on" {
                            option value="same_microscope" { "the same microscope" }
                            option value="any_with_objective" { "any with the objective" }
                        }
                    }
                    button type="submit" { "Rescan " (to_rescan.len()) " marked field(s)" }
                }
            }
        }
    }
}

/// A job id shortened for people.
fn short(id: &str) -> &str {
    id.get(..8).unwrap_or(id)
}

/// A field's mark as a short label (nothing when unmarked).
pub fn mark_label(mark: Option<&FieldMarkView>) -> Markup {
    html! {
        @if let Some(m) = mark {
            span class={ "mark mark-" (m.mark.as_str()) } data-mark=(m.mark.as_str())
                title={ "by " (m.by) @if let Some(n) = &m.note { ": " (n) } } { (m.mark.label()) }
        } @else { span.muted { "—" } }
    }
}

/// The site page's mark form, with the mark as it stands.
pub fn mark_form(
    user: &WebUser,
    job_id: &str,
    site_index: u32,
    mark: Option<&FieldMarkView>,
) -> Markup {
    html! {
        section #mark aria-labelledby="mark-heading" {
            h2 #mark-heading { "Your verdict on this field" }
            @if let Some(m) = mark {
                p { "Marked " (mark_label(Some(m))) " by " (m.by) " · " (time(m.at_ms))
                    @if let Some(n) = &m.note { ": " (n) } }
            }
            form.mark-form method="post" action={ "/jobs/" (job_id) "/sites/" (site_index) "/mark" } {
                input type="hidden" name="csrf" value=(user.csrf());
                fieldset {
                    legend { "Mark" }
                    @for m in FieldMark::ALL {
                        label { input type="radio" name="mark" value=(m.as_str()) checked[mark.map(|x| x.mark) == Some(m)]; " " (m.label()) }
                    }
                    label { input type="radio" name="mark" value="" checked[mark.is_none()]; " no mark" }
                }
                label { "Note " input type="text" name="note" maxlength="1000" value=[mark.and_then(|m| m.note.as_deref())]; }
                button type="submit" { "Save mark" }
            }
        }
    }
}

/// The review form.
#[derive(Debug, Deserialize)]
pub struct ReviewForm {
    csrf: String,
    status: String,
    #[serde(default)]
    comment: String,
}

/// `POST /jobs/{id}/review`.
pub async fn set_review(
    State(state): State<AppState>,
    user: WebUser,
    ApiPath(job_id): ApiPath<String>,
    Form(form): Form<ReviewForm>,
) -> Result<Response, WebError> {
    user.check_csrf(&form.csrf)?;
    let status = ReviewStatus::parse(&form.status).ok_or_else(|| {
        ApiError::from(Invalid::new(
            "status",
            format!("`{}` is not a review status", form.status),
        ))
    })?;
    let comment = form.comment.trim();
    let request = SetReview {
        status,
        comment: (!comment.is_empty()).then(|| comment.to_owned()),
    };
    let (id, who) = (job_id.clone(), user.user.access());
    detached(async move { state.queue.set_review(&who, &id, &request).await }).await?;
    Ok(Redirect::to(&format!("/jobs/{job_id}#review")).into_response())
}

/// The mark form.
#[derive(Debug, Deserialize)]
pub struct MarkForm {
    csrf: String,
    #[serde(default)]
    mark: String,
    #[serde(default)]
    note: String,
}

/// `POST /jobs/{id}/sites/{site}/mark`: sets the mark (an empty one clears it).
pub async fn mark(
    State(state): State<AppState>,
    user: WebUser,
    ApiPath((job_id, site_index)): ApiPath<(String, u32)>,
    Form(form): Form<MarkForm>,
) -> Result<Response, WebError> {
    user.check_csrf(&form.csrf)?;
    let request = match form.mark.as_str() {
        "" => None,
        m => Some(MarkField {
            mark: FieldMark::parse(m).ok_or_else(|| {
                ApiError::from(Invalid::new("mark", format!("`{m}` is not a field mark")))
            })?,
            note: Some(form.note.trim().to_owned()).filter(|n| !n.is_empty()),
        }),
    };
    let (id, who) = (job_id.clone(), user.user.access());
    detached(async move {
        state
            .queue
            .mark_field(&who, &id, site_index, request.as_ref())
            .await
    })
    .await?;
    Ok(Redirect::to(&format!("/jobs/{job_id}/sites/{site_index}#mark")).into_response())
}

/// The rescan form.
#[derive(Debug, Deserialize)]
pub struct RescanForm {
    csrf: String,
    #[serde(default)]
    on: String,
}

/// `POST /jobs/{id}/rescan`: queues the follow-up and opens it.
pub async fn rescan(
    State(state): State<AppState>,
    user: WebUser,
    ApiPath(job_id): ApiPath<String>,
    Form(form): Form<RescanForm>,
) -> Result<Response, WebError> {
    user.check_csrf(&form.csrf)?;
    let on = match form.on.as_str() {
        "" | "same_microscope" => RescanOn::SameMicroscope,
        "any_with_objective" => RescanOn::AnyWithObjective,
        other => {
            return Err(
                ApiError::from(Invalid::new("on", format!("`{other}` is not a choice"))).into(),
            );
        }
    };
    let account = user.user.clone();
    let (job, _) = detached(async move {
        state
            .queue
            .request_rescan(&account.access(), &job_id, &RequestRescan { on })
            .await
    })
    .await?;
    Ok(Redirect::to(&format!("/jobs/{}", job.id)).into_response())
}
