//! The page shell (head, navigation, log-out form) and small formatting helpers shared by pages.

use axum::http::StatusCode;
use bloodscan_protocol::api::JobState;
use maud::{DOCTYPE, Markup, html};

use super::WebUser;

/// A whole page: `title` in the tab and as the heading, `body` in `<main>`.
pub fn page(title: &str, user: Option<&WebUser>, body: Markup) -> Markup {
    html! {
        (DOCTYPE)
        html lang="en" {
            head {
                meta charset="utf-8";
                meta name="viewport" content="width=device-width, initial-scale=1";
                title { (title) " — bloodscan" }
                link rel="icon" href="/static/favicon.svg" type="image/svg+xml";
                link rel="stylesheet" href="/static/app.css";
                script src="/static/app.js" defer {}
            }
            body {
                a.skip href="#main" { "Skip to content" }
                header.top {
                    a.brand href="/jobs" { "bloodscan" }
                    @if let Some(u) = user {
                        nav aria-label="Main" {
                            a href="/jobs" { "Scans" }
                            @if u.can_submit() { a href="/jobs/new" { "New scan" } }
                            a href="/fleet" { "Fleet" }
                        }
                        form.logout method="post" action="/logout" {
                            input type="hidden" name="csrf" value=(u.csrf());
                            span.who { (u.user.username) " · " (u.user.role_name()) }
                            button type="submit" { "Log out" }
                        }
                    }
                }
                main #main {
                    h1 { (title) }
                    (body)
                }
            }
        }
    }
}

/// A page saying what went wrong, with the navigation of `user` (and "Log in" only for nobody).
pub fn error_page(
    status: StatusCode,
    title: &str,
    message: &str,
    user: Option<&WebUser>,
) -> Markup {
    page(
        title,
        user,
        html! {
            p.error-message role="alert" { (message) }
            p { a href="/jobs" { "Back to the scans" } @if user.is_none() { " · " a href="/login" { "Log in" } } }
            p.muted { "HTTP " (status.as_u16()) }
        },
    )
}

/// A job state as a coloured badge.
pub fn state_badge(state: JobState) -> Markup {
    html! { span class={ "badge state-" (state.as_str()) } data-role="state" { (state_label(state)) } }
}

/// A job state in words.
pub fn state_label(state: JobState) -> &'static str {
    match state {
        JobState::Queued => "queued",
        JobState::Running => "running",
        JobState::Succeeded => "succeeded",
        JobState::Failed => "failed",
        JobState::Cancelled => "cancelled",
        JobState::TimedOut => "timed out",
    }
}

/// A job's progress as a bar with its count beside it.
pub fn progress(done: u32, total: u32, label: &str) -> Markup {
    html! {
        span.progress {
            progress value=(done) max=(total.max(1)) aria-label=(label) data-role="progress" {}
            span.count data-role="count" { (done) " / " (total) }
        }
    }
}

/// A point in time: UTC text, turned into the reader's local time by the page script.
pub fn time(ms: i64) -> Markup {
    let text = u64::try_from(ms)
        .ok()
        .map(|ms| {
            httpdate::fmt_http_date(std::time::UNIX_EPOCH + std::time::Duration::from_millis(ms))
        })
        .unwrap_or_default();
    html! { time data-ms=(ms) { (text) } }
}

pub use crate::clock::ago;

/// Seconds as `1 h 20 min`, `4 min 10 s` or `12.3 s`.
pub fn duration(s: f64) -> String {
    if !s.is_finite() || s < 0.0 {
        return "—".into();
    }
    let whole = s.round() as u64;
    if whole >= 3600 {
        format!("{} h {} min", whole / 3600, whole % 3600 / 60)
    } else if whole >= 60 {
        format!("{} min {} s", whole / 60, whole % 60)
    } else {
        format!("{s:.1} s")
    }
}

/// A fraction as a whole percentage.
pub fn percent(f: f64) -> String {
    if f.is_finite() {
        format!("{:.0} %", f * 100.0)
    } else {
        "—".into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_read_naturally() {
        assert_eq!(duration(12.34), "12.3 s");
        assert_eq!(duration(250.0), "4 min 10 s");
        assert_eq!(duration(4800.0), "1 h 20 min");
        assert_eq!(duration(f64::NAN), "—");
        assert_eq!(ago(100_000, 40_000), "1 min ago");
        assert_eq!(ago(100_000, 99_000), "1 s ago");
    }

    #[test]
    fn markup_in_a_title_is_text() {
        let html = page("<b>x</b>", None, html! {}).into_string();
        assert!(html.contains("&lt;b&gt;x&lt;/b&gt;"));
        assert!(!html.contains("<b>x</b>"));
    }
}
