//! Reviewing a scan: the job page (mosaic by stage position, the sharpest-image-position
//! histogram, a per-site diagnostics table, the event log) and the site page (one stack's
//! curves, fit, images and decisions).

use axum::extract::State;
use bloodscan_focus::ChebyshevFit;
use bloodscan_protocol::api::JobView;
use bloodscan_protocol::{
    CurveRecord, NOMINAL_Z_STEP_UM, RecordIx, StackDiagnostics, StackOutcome,
};
use maud::{Markup, html};

use super::jobs::cancel_form;
use super::layout::{duration, page, percent, progress, state_badge, time};
use super::plot::{self, Bar, Chart, Mark, Marker, Series};
use super::reviewing;
use super::{WebError, WebUser};
use crate::http::ApiError;
use crate::http::ApiPath;
use crate::jobs::SiteRecord;
use crate::review::quality::centred;
use crate::review::slide::SlideInfo;
use crate::state::AppState;
use bloodscan_protocol::review::FieldMarkView;

fn um(z_steps: f64) -> f64 {
    z_steps * NOMINAL_Z_STEP_UM
}

fn outcome_label(o: StackOutcome) -> &'static str {
    match o {
        StackOutcome::Accepted => "accepted",
        StackOutcome::Unverified => "unverified",
        StackOutcome::FailsafeTripped => "failsafe tripped",
        StackOutcome::Failed => "failed",
        StackOutcome::NoSample => "no sample",
    }
}

/// A site's CSS class: `bad`, `warned`, or none when fine.
fn site_class(d: &StackDiagnostics) -> &'static str {
    match crate::review::quality::site_class(d) {
        "ok" => "",
        class => class,
    }
}

/// Each shown field: the job its newest version came from, that version and its mark.
struct Shown<'a> {
    from: &'a str,
    site: &'a SiteRecord,
    mark: Option<&'a FieldMarkView>,
}

/// The fields of a scan as the page shows them: each in its newest version (a rescan's, where
/// one stored it) with the mark set on that version.
fn shown<'a>(newest: &'a [(String, SiteRecord)], marks: &'a Marks) -> Vec<Shown<'a>> {
    newest
        .iter()
        .map(|(from, site)| Shown {
            from,
            site,
            mark: marks.get(&(from.clone(), site.site_index)),
        })
        .collect()
}

/// Marks by job and site.
type Marks = std::collections::HashMap<(String, u32), FieldMarkView>;

/// The registered slide (when one is built for these fields) with each field outlined and
/// linking to its site; else the focused images placed by stage position.
fn mosaic(job: &JobView, shown: &[Shown<'_>], slide: Option<&SlideInfo>) -> Markup {
    if shown.is_empty() {
        return html! { p.muted { "No sites stored yet." } };
    }
    let with_image = shown
        .iter()
        .filter(|f| f.site.focused_image().is_some())
        .count();
    if let Some(info) =
        slide.filter(|i| i.fields.len() == with_image && i.width_px > 0 && i.height_px > 0)
    {
        let (w, h) = (info.width_px as f64, info.height_px as f64);
        let overlap = job.spec.grid.overlap.clamp(0.0, 0.95);
        return html! {
            div.mosaic.registered role="group" aria-label="The registered slide, each field linked to its stack"
                data-tiles=(info.fields.len()) style={ "aspect-ratio:" (format!("{w:.0} / {h:.0}")) } {
                img.slide-preview src={ "/jobs/" (job.id) "/slide-preview.jpg" } alt={ "The stitched slide of scan " (job.spec.sample_id) };
                @for f in &info.fields {
                    @let from = f.job.as_deref().unwrap_or(&job.id);
                    // Each field's own share of the slide (its centre, less half the overlap
                    // on each side), so neighbours' links do not cover each other.
                    @let (fw, fh) = (f.width_px as f64, f.height_px as f64);
                    @let (mx, my) = (fw * overlap / 2.0, fh * overlap / 2.0);
                    a class=(match f.class.as_str() { "ok" => "", c => c }) href={ "/jobs/" (from) "/sites/" (f.site_index) }
                        style=(format!("left:{:.3}%;top:{:.3}%;width:{:.3}%;height:{:.3}%", (f.x_px + mx) / w * 100.0, (f.y_px + my) / h * 100.0, (fw - 2.0 * mx) / w * 100.0, (fh - 2.0 * my) / h * 100.0))
                        title={ "Site " (f.site_index) ": " (f.outcome) } aria-label={ "Site " (f.site_index) ", " (f.outcome) } {}
                }
            }
        };
    }
    let sites: Vec<&SiteRecord> = shown.iter().map(|s| s.site).collect();
    let positions: Vec<(i64, i64)> = sites.iter().map(|s| (s.x_steps, s.y_steps)).collect();
    let (tile_w, tile_h) =
        bloodscan_protocol::mosaic::tile_steps(&positions, job.spec.grid.overlap);
    let x0 = sites.iter().map(|s| s.x_steps).min().unwrap_or(0) as f64;
    let y0 = sites.iter().map(|s| s.y_steps).min().unwrap_or(0) as f64;
    let width = sites.iter().map(|s| s.x_steps).max().unwrap_or(0) as f64 - x0 + tile_w;
    let height = sites.iter().map(|s| s.y_steps).max().unwrap_or(0) as f64 - y0 + tile_h;
    let style = |s: &SiteRecord| {
        format!(
            "left:{:.3}%;top:{:.3}%;width:{:.3}%;height:{:.3}%",
            (s.x_steps as f64 - x0) / width * 100.0,
            (s.y_steps as f64 - y0) / height * 100.0,
            tile_w / width * 100.0,
            tile_h / height * 100.0
        )
    };
    html! {
        div.mosaic role="group" aria-label="Focused images placed by stage position" data-tiles=(sites.len())
            style={ "aspect-ratio:" (format!("{width:.0} / {height:.0}")) } {
            @for f in shown {
                @let s = f.site;
                @let href = format!("/jobs/{}/sites/{}", f.from, s.site_index);
                @if let Some(img) = s.focused_image() {
                    a class=(site_class(&s.diagnostics)) href=(href) style=(style(s))
                        title={ "Site " (s.site_index) ": " (outcome_label(s.diagnostics.outcome)) } {
                        img src={ "/thumbs/" (img.sha256) } loading="lazy"
                            alt={ "Site " (s.site_index) ", focused image, " (outcome_label(s.diagnostics.outcome)) };
                    }
                } @else {
                    a.missing href=(href) style=(style(s)) { "site " (s.site_index) }
                }
            }
        }
    }
}

/// The paper's comparison figure for one job: where in the stack the sharpest image fell.
fn histogram(job: &JobView, sites: &[SiteRecord]) -> Markup {
    let images = job.spec.stack.images;
    let mut counts = vec![0u32; images as usize];
    let mut counted = 0u32;
    for s in sites {
        if let Some(i) = s.diagnostics.sharpest_index.filter(|&i| i < images) {
            counts[i as usize] += 1;
            counted += 1;
        }
    }
    let central = sites
        .iter()
        .filter(|s| centred(s.diagnostics.sharpest_index, images))
        .count();
    let bars: Vec<Bar> = counts
        .iter()
        .enumerate()
        .map(|(k, &n)| Bar {
            label: (k + 1).to_string(),
            value: f64::from(n),
            highlight: centred(Some(k as u32), images),
        })
        .collect();
    let fraction = if counted > 0 {
        central as f64 / f64::from(counted)
    } else {
        f64::NAN
    };
    if counted == 0 {
        return html! { p #centred-summary .muted { "No stacks yet: the figure appears with the first stored site." } };
    }
    html! {
        p #centred-summary {
            strong { (percent(fraction)) } " of " (counted) " stacks have their sharpest image in the central three (positions "
            (images / 2) "–" (images / 2 + 2) " of " (images) "). The paper's smart stack: > 95 %."
        }
        (plot::bars(
            "Sharpest image position",
            &format!("Count of stacks by the position of their sharpest image, 1 to {images}; {central} of {counted} in the central three."),
            "position in the stack (1 = lowest)",
            "stacks",
            &bars,
        ))
    }
}

fn site_table(job: &JobView, shown: &[Shown<'_>]) -> Markup {
    let images = job.spec.stack.images;
    html! {
        div.table-wrap {
            table #sites .cards {
                thead { tr {
                    th scope="col" { "Site" } th scope="col" class="num" { "x, y (steps)" } th scope="col" { "Outcome" }
                    th scope="col" class="num" { "Sharpest" } th scope="col" class="num" { "Focused" }
                    th scope="col" class="num" { "Fitted peak (µm)" } th scope="col" class="num" { "Restarts" }
                    th scope="col" class="num" { "Extensions" } th scope="col" { "Warnings" }
                    th scope="col" class="num" { "Modelled" } th scope="col" class="num" { "Wall" }
                    th scope="col" { "Reviewer's mark" }
                } }
                tbody {
                    @for f in shown {
                        @let s = f.site;
                        @let d = &s.diagnostics;
                        tr class=(site_class(d)) data-site=(s.site_index) {
                            th scope="row" data-label="Site" { a href={ "/jobs/" (f.from) "/sites/" (s.site_index) } { (s.site_index) }
                                @if f.from != job.id { " " span.muted title="This field's newest version, from a rescan" { "(rescan)" } } }
                            td.num data-label="x, y (steps)" { (s.x_steps) ", " (s.y_steps) }
                            td data-label="Outcome" { (outcome_label(d.outcome)) }
                            td.num data-label="Sharpest" { @match d.sharpest_index { Some(i) => { (i + 1) " of " (images) @if !centred(Some(i), images) { " " span.warning { "off-centre" } } }, None => "—" } }
                            td.num data-label="Focused" { @match d.focused_index { Some(i) => { (i + 1) }, None => "—" } }
                            td.num data-label="Fitted peak (µm)" { @match d.fitted_peak_z_steps { Some(z) => { (format!("{:.2}", um(z))) }, None => "—" } }
                            td.num data-label="Restarts" { (d.restarts) }
                            td.num data-label="Extensions" { (d.extensions) }
                            td data-label="Warnings" { @if d.warnings.is_empty() { span.muted { "—" } } @for w in &d.warnings { div.warning { (w) } } }
                            td.num data-label="Modelled" { (duration(d.modelled_s)) }
                            td.num data-label="Wall" { (duration(d.wall_s)) }
                            td data-label="Mark" { (reviewing::mark_label(f.mark)) }
                        }
                    }
                }
            }
        }
    }
}

fn facts(items: Vec<(&str, Markup)>) -> Markup {
    html! { dl.facts { @for (k, v) in items { div { dt { (k) } dd { (v) } } } } }
}

/// `GET /jobs/{id}`: a scan's review.
pub async fn job(
    State(state): State<AppState>,
    user: WebUser,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Markup, WebError> {
    let who = user.user.access();
    let job = state.queue.job(&who, &job_id).await?;
    let review = state.queue.review(&who, &job_id).await?;
    let newest = state.queue.newest_sites(&who, &job_id).await?;
    let mut marks: Marks = review
        .marks
        .iter()
        .map(|m| ((job.id.clone(), m.site_index), m.clone()))
        .collect();
    for rescan in &review.rescans {
        for m in state.queue.review(&who, rescan).await?.marks {
            marks.insert((rescan.clone(), m.site_index), m);
        }
    }
    let shown = shown(&newest, &marks);
    let rescanned: Vec<u32> = newest
        .iter()
        .filter(|(from, _)| *from != job.id)
        .map(|(_, s)| s.site_index)
        .collect();
    let sites: Vec<SiteRecord> = newest.iter().map(|(_, s)| s.clone()).collect();
    let events = state.queue.events(&who, &job_id).await?;
    let slide = state.review.slide_info(&who, &job_id).await?;
    let spec = &job.spec;
    let modelled_s: f64 = sites.iter().map(|s| s.diagnostics.modelled_s).sum();
    let restarts: u32 = sites.iter().map(|s| s.diagnostics.restarts).sum();
    let warned = sites
        .iter()
        .filter(|s| !s.diagnostics.warnings.is_empty())
        .count();
    let target = match &spec.target {
        bloodscan_protocol::api::Target::Microscope(m) => format!("microscope {m}"),
        bloodscan_protocol::api::Target::Objective(o) => format!("any with a {o} objective"),
    };
    // The clinic is said to whoever reads more than one.
    let mut clinic = vec![];
    if user.clinic_names(&state).await?.len() > 1 {
        clinic.push(("Clinic", html! { span data-role="clinic" { (job.clinic) } }));
    }
    let body = html! {
        div data-live={ "/api/v1/jobs/" (job.id) } data-reload {
            section data-job-id=(job.id) data-state=(job.state.as_str()) data-done=(job.sites_done) {
                (facts(clinic.into_iter().chain([
                    ("State", state_badge(job.state)),
                    ("Progress", progress(job.sites_done, job.sites_total, "Sites done")),
                    ("Microscope", html! { span data-role="microscope" { (job.microscope.as_deref().unwrap_or("—")) } }),
                    ("Runs on", html! { (target) }),
                    ("Grid", html! { (spec.grid.columns) " × " (spec.grid.rows) ", " (percent(spec.grid.overlap)) " overlap" }),
                    ("Stack", html! { (spec.stack.images) " × " (format!("{:.2}", f64::from(spec.stack.dz_steps) * NOMINAL_Z_STEP_UM)) " µm" }),
                    ("Method · kept", html! { (spec.method) " · " (spec.save_policy) }),
                    ("Submitted", time(job.created_ms)),
                    ("Finished", html! { @match job.finished_ms { Some(t) => (time(t)), None => "—" } }),
                    ("Attempts", html! { (job.attempt) }),
                    ("Scan time (modelled)", html! { @if sites.is_empty() { span.muted { "—" } } @else { (duration(modelled_s)) } }),
                    ("Time left", eta(&job, modelled_s, sites.len())),
                    ("Restarts · sites warned", html! { (restarts) " · " (warned) }),
                    ("Sites failed · flagged", html! { span data-role="failed" { (job.sites_failed) } " · " (job.sites_flagged) }),
                ]).collect()))
                @if let Some(why) = &job.unschedulable { p.warning role="status" { "Waiting: " (why) "." } }
                @if let Some(reason) = &job.reason { p.muted { "Reason: " (reason) } }
                div.actions { (cancel_form(&user, &job)) a href={ "/api/v1/jobs/" (job.id) "/recording.rrd" } download { "Rerun recording (.rrd)" } a href={ "/jobs/" (job.id) "/slide" } { "Whole slide (pan and zoom)" } a href={ "/api/v1/jobs/" (job.id) "/scan.zip" } download { "Images for openflexure-stitch (.zip)" } a href={ "/api/v1/jobs/" (job.id) "/stacks" } { "Diagnostics as JSON" } }
            }
        }
        div.grid2 {
            section { h2 { "Mosaic" } (mosaic(&job, &shown, slide.as_ref()))
                @if slide.is_none() { p.muted { "Placed by stage position until the slide is stitched (open the whole slide)." } }
                p.muted { "Outlined: orange, a warning; red, a failed stack. Select a field to see its stack." } }
            section { h2 { "Where the sharpest image fell" } (histogram(&job, &sites)) }
        }
        (reviewing::panel(&user, &job, &review, &rescanned))
        h2 { "Sites" }
        (site_table(&job, &shown))
        h2 { "Events" }
        ol.log {
            @for e in &events {
                li { (time(e.at_ms)) " " strong { (e.kind) } @if let Some(a) = e.attempt { " (attempt " (a) ")" } " " (e.detail) }
            }
        }
    };
    Ok(page(&format!("Scan {}", spec.sample_id), Some(&user), body))
}

fn curve_points(c: &CurveRecord) -> Vec<(f64, f64)> {
    c.samples.iter().map(|s| (um(s.z_steps), s.value)).collect()
}

/// The initial sweep and second curve against z, with their peaks and the final stack's range.
fn curves_chart(d: &StackDiagnostics) -> Markup {
    let mut markers = Vec::new();
    let mut series = Vec::new();
    for (k, c) in [&d.initial_sweep, &d.second_curve].into_iter().enumerate() {
        let label = if k == 0 {
            "initial sweep"
        } else {
            "second curve"
        };
        let points = c.as_ref().map(curve_points).unwrap_or_default();
        if let Some(p) = c.as_ref().and_then(|c| c.peak_z_steps) {
            markers.push(Marker {
                x: um(p),
                label: format!("{label} peak"),
            });
        }
        series.push(Series {
            label: label.into(),
            points,
            mark: if k == 0 { Mark::Line } else { Mark::Dashed },
            colour: k,
        });
    }
    let finals: Vec<f64> = d
        .final_indices()
        .iter()
        .filter_map(|&k| d.record(k))
        .map(|image| um(image.z_steps as f64))
        .collect();
    let band = match (finals.first(), finals.last()) {
        (Some(&a), Some(&b)) => Some((a.min(b), a.max(b), "final stack".to_owned())),
        _ => None,
    };
    let metric = d
        .initial_sweep
        .as_ref()
        .or(d.second_curve.as_ref())
        .map_or("sharpness", |c| c.metric.as_str());
    plot::chart(&Chart {
        title: "Initial sweep and second curve".into(),
        description: format!(
            "{metric} of preview frames against z during the initial sweep and the second curve, with their peaks and the final stack's range."
        ),
        x_label: "z (µm)".into(),
        y_label: match metric.parse::<bloodscan_focus::Metric>().ok() {
            Some(bloodscan_focus::Metric::JpegSize) => "preview JPEG size (bytes)".to_owned(),
            Some(m) => format!("{metric} ({})", m.unit()),
            None => metric.to_owned(),
        },
        series,
        markers,
        band,
        ..Chart::default()
    })
}

/// The stack's sizes against z with the Chebyshev fit drawn over them.
fn stack_chart(d: &StackDiagnostics) -> Markup {
    let finals: Vec<(f64, f64)> = d
        .stack
        .iter()
        .filter(|s| s.in_final_stack)
        .map(|s| (um(s.z_steps as f64), s.jpeg_size_bytes as f64))
        .collect();
    let earlier: Vec<(f64, f64)> = d
        .stack
        .iter()
        .filter(|s| !s.in_final_stack)
        .map(|s| (um(s.z_steps as f64), s.jpeg_size_bytes as f64))
        .collect();
    let mut series = vec![
        Series {
            label: "final stack".into(),
            points: finals.clone(),
            mark: Mark::Dots,
            colour: 2,
        },
        Series {
            label: "earlier stack images".into(),
            points: earlier,
            mark: Mark::Rings,
            colour: 3,
        },
    ];
    let mut markers = Vec::new();
    if let Some(fit) = &d.fit
        && let Ok(f) = ChebyshevFit::from_coefficients(
            fit.coefficients.clone(),
            fit.z_min_steps,
            fit.z_max_steps,
        )
    {
        let mut curve: Vec<(f64, f64)> = (0..=80)
            .map(|k| {
                let z = fit.z_min_steps + (fit.z_max_steps - fit.z_min_steps) * f64::from(k) / 80.0;
                (um(z), f.eval(z))
            })
            .collect();
        // The fit is of the judging metric; when that is not the JPEG size (the sparse-sample
        // fallback judges by the Laplacian) it is scaled onto the sizes to share the axis.
        let (lo, hi) = finals
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p.1), b.max(p.1))
            });
        let (flo, fhi) = curve
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p.1), b.max(p.1))
            });
        let mut label = format!("Chebyshev fit (order {})", fit.order);
        if hi > lo && fhi > flo && (flo > hi || fhi < lo || (fhi - flo) > 10.0 * (hi - lo)) {
            for p in &mut curve {
                p.1 = lo + (p.1 - flo) / (fhi - flo) * (hi - lo);
            }
            label.push_str(", scaled");
        }
        series.push(Series {
            label,
            points: curve,
            mark: Mark::Line,
            colour: 4,
        });
        markers.push(Marker {
            x: um(fit.peak_z_steps),
            label: "fitted peak".into(),
        });
    }
    if let Some(z) = d.focused_z_steps() {
        markers.push(Marker {
            x: um(z as f64),
            label: "focused image".into(),
        });
    }
    plot::chart(&Chart {
        title: "Stack and fit".into(),
        description: format!(
            "JPEG size of each stack image against z ({} in the final stack), with the Chebyshev fit and the focused image.",
            finals.len()
        ),
        x_label: "z (µm)".into(),
        y_label: "JPEG size (bytes)".into(),
        series,
        markers,
        ..Chart::default()
    })
}

/// The time a scan still needs at the pace of its stored sites (their modelled time each), kept
/// current by the page's script as sites arrive.
fn eta(job: &JobView, modelled_s: f64, stored: usize) -> Markup {
    if job.state.is_final() {
        return html! { "—" };
    }
    if stored == 0 {
        return html! { span data-role="eta" { "known after the first site" } };
    }
    let per_site_s = modelled_s / stored as f64;
    let left = job.sites_total.saturating_sub(job.sites_done);
    html! {
        span data-role="eta" data-s-per-site=(format!("{per_site_s:.1}")) {
            "about " (duration(per_site_s * f64::from(left)))
        }
    }
}

/// `GET /jobs/{id}/slide-preview.jpg`: the built slide as one JPEG, the registered mosaic.
pub async fn slide_preview(
    State(state): State<AppState>,
    user: WebUser,
    ApiPath(job_id): ApiPath<String>,
) -> Result<axum::response::Response, WebError> {
    state.queue.job(&user.user.access(), &job_id).await?;
    match state
        .review
        .slide_preview(&user.user.access(), &job_id)
        .await?
    {
        Some(jpeg) => Ok(crate::http::respond::jpeg(jpeg)),
        None => Err(ApiError::NotFound(format!("job {job_id}'s slide is not stitched yet")).into()),
    }
}

/// `GET /jobs/{id}/slide`: the scan stitched into one image, panned and zoomed to full
/// resolution in OpenSeadragon, each field outlined in its focus outcome's colour and opening
/// its stack when clicked.
pub async fn slide(
    State(state): State<AppState>,
    user: WebUser,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Markup, WebError> {
    let who = user.user.access();
    let job = state.queue.job(&who, &job_id).await?;
    let body = html! {
        p { a href={ "/jobs/" (job.id) } { "← Scan " (job.spec.sample_id) } }
        p.muted {
            "The focused still of every site, registered to its neighbours and blended. "
            "Scroll or pinch to zoom to full resolution, drag to pan; click a field to open its stack (and mark it). "
            "Outlines: " span.legend-ok { "accepted" } ", " span.legend-warned { "warned or unverified" } ", "
            span.legend-bad { "failed" } "."
        }
        div.viewer {
            div.viewer-main {
                div.slide-tools role="toolbar" aria-label="Slide view" aria-controls="slide" {
                    button type="button" data-zoom="in" aria-label="Zoom in" aria-keyshortcuts="+" { "+" }
                    button type="button" data-zoom="out" aria-label="Zoom out" aria-keyshortcuts="-" { "−" }
                    button type="button" data-zoom="home" aria-label="Whole slide" aria-keyshortcuts="0" { "Home" }
                    label { input type="checkbox" data-toggle="outlines" checked; " outlines" }
                    label { input type="checkbox" data-toggle="numbers" checked; " site numbers" }
                    span.muted data-role="field-nav" { "← → move between fields" }
                }
                div #slide .slide role="img" aria-label={ "Whole-slide image of scan " (job.spec.sample_id) }
                    tabindex="0" aria-keyshortcuts="ArrowLeft ArrowRight + - 0"
                    data-dzi={ "/api/v1/jobs/" (job.id) "/slide.dzi" }
                    data-fields={ "/api/v1/jobs/" (job.id) "/slide.json" }
                    data-sites={ "/jobs/" (job.id) "/sites/" } {
                    p.muted data-role="slide-status" { "Stitching the scan…" }
                    div.scale-bar data-role="scale-bar" hidden { span {} }
                }
            }
            aside.viewer-side aria-label="Overview" {
                div #slide-overview .overview {}
                p.muted data-role="field-name" aria-live="polite" {}
            }
        }
        script src="/static/openseadragon.min.js" defer {}
    };
    Ok(page(
        &format!("Whole slide: {}", job.spec.sample_id),
        Some(&user),
        body,
    ))
}

/// `GET /jobs/{id}/sites/{k}`: one stack in full.
pub async fn site(
    State(state): State<AppState>,
    user: WebUser,
    ApiPath((job_id, site_index)): ApiPath<(String, u32)>,
) -> Result<Markup, WebError> {
    let who = user.user.access();
    let job = state.queue.job(&who, &job_id).await?;
    let site = state
        .queue
        .site_records(&who, &job_id, Some(site_index))
        .await?
        .pop()
        .ok_or_else(|| {
            ApiError::NotFound(format!(
                "site {site_index} of this scan is not stored (yet)"
            ))
        })?;
    let review = state.queue.review(&who, &job_id).await?;
    let mark = review.marks.iter().find(|m| m.site_index == site_index);
    let visited = job.spec.visited();
    let here = visited.iter().position(|&s| s == site_index);
    let previous = here
        .and_then(|k| k.checked_sub(1))
        .and_then(|k| visited.get(k));
    let next = here.and_then(|k| visited.get(k + 1));
    let d = &site.diagnostics;
    let images = job.spec.stack.images;
    let focused = d.focused_record();
    let mut log: Vec<(f64, String)> = d
        .decisions
        .iter()
        .map(|x| (x.t_s, x.text.clone()))
        .collect();
    log.extend(d.moves.iter().map(|m| {
        (
            m.t_s,
            format!(
                "move {:.2} → {:.2} µm ({})",
                um(m.from_z_steps as f64),
                um(m.to_z_steps as f64),
                m.purpose
            ),
        )
    }));
    log.sort_by(|a, b| a.0.total_cmp(&b.0));
    let body = html! {
        nav.actions aria-label="Sites" {
            a href={ "/jobs/" (job.id) } { "← Scan " (job.spec.sample_id) }
            @if let Some(p) = previous { a rel="prev" href={ "/jobs/" (job.id) "/sites/" (p) } aria-keyshortcuts="ArrowLeft" { "← Previous site" } }
            @if let Some(n) = next { a rel="next" href={ "/jobs/" (job.id) "/sites/" (n) } aria-keyshortcuts="ArrowRight" { "Next site →" } }
        }
        (reviewing::mark_form(&user, &job.id, site_index, mark))
        (facts(vec![
            ("Outcome", html! { span class={ "badge " (site_class(d)) } { (outcome_label(d.outcome)) } }),
            ("Position (steps)", html! { (site.x_steps) ", " (site.y_steps) }),
            ("Sharpest", html! { @match d.sharpest_index { Some(i) => { (i + 1) " of " (images) @if !centred(Some(i), images) { " " span.warning { "off-centre" } } }, None => "—" } }),
            ("Focused", html! { @match d.focused_index { Some(i) => { (i + 1) }, None => "—" } }),
            ("Fitted peak", html! { @match d.fitted_peak_z_steps { Some(z) => { (format!("{:.2} µm", um(z))) }, None => "—" } }),
            ("Measured lag", html! { @match d.lag_steps { Some(l) => { (format!("{:.2} µm", um(l))) }, None => "—" } }),
            ("Restarts · extensions", html! { (d.restarts) " · " (d.extensions) }),
            ("z step configured · implied", html! { @match &d.z_step {
                Some(c) => { (format!("{} · {:.3} µm", c.configured_um, c.implied_um)) @if c.suspect { " " span.warning { "check z_step_um" } } },
                None => "—",
            } }),
            ("Time: sweeps · stills · z moves", html! { @match &d.time_spent {
                Some(t) => { (duration(t.sweeps_s)) " · " (duration(t.stills_s)) " · " (duration(t.z_moves_s)) },
                None => "—",
            } }),
            ("Time modelled · wall", html! { (duration(d.modelled_s)) " · " (duration(d.wall_s)) }),
            ("Method", html! { (d.method) }),
            ("Attempt", html! { (site.attempt) }),
        ]))
        @if let Some(e) = &d.error { p.error-message { "Error: " (e) } }
        @if !d.warnings.is_empty() {
            h2 { "Warnings" }
            ul #warnings { @for w in &d.warnings { li.warning { (w) } } }
        }
        @if !d.notes.is_empty() {
            h2 { "Notes" }
            p.muted { "What the procedure chose; notes do not flag a stack." }
            ul #notes { @for n in &d.notes { li { (n) } } }
        }
        h2 { "Curves" }
        div.grid2 { (curves_chart(d)) (stack_chart(d)) }
        h2 { "Images" }
        @if site.images.is_empty() {
            p.muted { "No images of this stack were kept (save policy " (job.spec.save_policy) ")." }
        } @else {
            ul.thumbs {
                @for img in &site.images {
                    @let is_focused = focused == Some(img.record_index);
                    li class=[is_focused.then_some("focused")] {
                        a href={ "/api/v1/blobs/" (img.sha256) } {
                            img src={ "/thumbs/" (img.sha256) } loading="lazy"
                                alt={ "Stack image at z " (format!("{:.2}", um(img.z_steps as f64))) " µm" @if is_focused { ", the focused image" } };
                        }
                        (format!("{:.2} µm", um(img.z_steps as f64))) @if is_focused { " · focused" }
                    }
                }
            }
            p.muted { "Select an image for the full resolution." }
        }
        h2 { "Stack" }
        div.table-wrap {
            table #stack {
                thead { tr { th scope="col" { "#" } th scope="col" class="num" { "z (µm)" } th scope="col" class="num" { "JPEG size (bytes)" } th scope="col" { "In final stack" } th scope="col" class="num" { "t (s)" } } }
                tbody {
                    @for (k, s) in d.stack.iter().enumerate() {
                        tr class=[(focused.map(RecordIx::get) == Some(k)).then_some("focused")] {
                            td { (k) } td.num { (format!("{:.2}", um(s.z_steps as f64))) } td.num { (s.jpeg_size_bytes) }
                            td { @if s.in_final_stack { "yes" } @else { span.muted { "no" } } } td.num { (format!("{:.1}", s.t_s)) }
                        }
                    }
                }
            }
        }
        h2 { "Moves and decisions" }
        ol.log { @for (t, text) in &log { li { (format!("{t:8.2} s  ")) (text) } } }
    };
    Ok(page(
        &format!("Site {site_index} of {}", job.spec.sample_id),
        Some(&user),
        body,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centred_means_the_central_three() {
        assert!(centred(Some(3), 9) && centred(Some(4), 9) && centred(Some(5), 9));
        assert!(!centred(Some(2), 9) && !centred(Some(6), 9) && !centred(None, 9));
    }
}
