//! The HTTP API v1, one module per resource, each with its own routes; their OpenAPI document;
//! and the operational routes `/healthz` and `/metrics`.

pub mod blobs;
pub mod claims;
pub mod clinics;
pub mod jobs;
pub mod microscopes;
pub mod recordings;
pub mod reviews;
pub mod scans;
pub mod sessions;
pub mod slides;
pub mod stacks;

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use bloodscan_protocol::API_PREFIX;
use bloodscan_protocol::api::ErrorBody;
use utoipa::OpenApi;

use crate::http::ApiError;
use crate::state::AppState;

pub use claims::MAX_WAIT_S;

/// The content type of `/metrics`: OpenMetrics text, which Prometheus negotiates and parses.
pub const METRICS_CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Largest JSON body (a stack's diagnostics are tens of kB).
pub const JSON_LIMIT_BYTES: usize = 4 * 1024 * 1024;

/// The API under its prefix, with `/healthz` and `/metrics` beside it.
pub fn router() -> Router<AppState> {
    let v1 = Router::new()
        .merge(microscopes::router())
        .merge(clinics::router())
        .merge(claims::router())
        .merge(jobs::router())
        .merge(blobs::router())
        .merge(stacks::router())
        .merge(reviews::router())
        .merge(recordings::router())
        .merge(scans::router())
        .merge(slides::router())
        .merge(sessions::router())
        .route("/openapi.json", get(openapi));
    Router::new()
        .nest(API_PREFIX, v1)
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
}

/// Liveness, answered with the server's identity header whatever the verdict (an agent checks
/// it at start to tell a bloodscan server from anything else at its configured address).
async fn healthz(State(state): State<AppState>) -> Response {
    let mut response = health(&state).await.into_response();
    response.headers_mut().insert(
        bloodscan_protocol::SERVER_HEADER,
        header::HeaderValue::from_static(concat!("bloodscan-server/", env!("CARGO_PKG_VERSION"))),
    );
    response
}

/// The database answers and the data directory has room; the free space follows.
async fn health(state: &AppState) -> Result<String, ApiError> {
    state.accounts.ping().await?;
    let dir = &state.config.data_dir;
    let disk = crate::disk::space(dir).map_err(|e| {
        ApiError::Internal(format!("reading the free space of {}: {e}", dir.display()))
    })?;
    if disk.free_bytes < crate::disk::MIN_FREE_BYTES {
        return Err(ApiError::InsufficientStorage(format!(
            "out of disk space: {} bytes free on {}",
            disk.free_bytes,
            dir.display()
        )));
    }
    Ok(format!("ok\ndisk_free_bytes {}\n", disk.free_bytes))
}

async fn metrics(
    State(state): State<AppState>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    if let Some(expected) = &state.config.metrics_token {
        // Compared as digests, so the time taken says nothing about the token.
        let sent = crate::auth::bearer_token(&headers).unwrap_or("");
        if crate::hash::sha256_hex(sent.as_bytes()) != crate::hash::sha256_hex(expected.as_bytes())
        {
            return Err(ApiError::Unauthorized(
                "/metrics needs `Authorization: Bearer` with the configured metrics token".into(),
            ));
        }
    }
    let now_ms = state.clock.now_ms();
    let clinics = state.queue.clinics().await?;
    let label = crate::metrics::ClinicLabels::new(&clinics, state.config.metrics_clinics);
    let microscopes = crate::admin::microscopes(state.accounts.as_ref()).await?;
    let mut counts: std::collections::BTreeMap<String, crate::metrics::MicroscopeCounts> = clinics
        .iter()
        .map(|(_, name)| (label.of(name), Default::default()))
        .collect();
    for m in &microscopes {
        let counts = counts.entry(label.of(&m.clinic)).or_default();
        if crate::admin::is_online(m, now_ms) {
            counts.online += 1;
        } else if m.status != "active" {
            counts.revoked += 1;
        } else {
            counts.offline += 1;
        }
    }
    let marked = state
        .queue
        .marked_stacks(crate::jobs::Scope::ALL, None)
        .await?;
    let review_marks = review_marks(&clinics, &label, &marked);
    let depth = state
        .queue
        .depth()
        .await?
        .into_iter()
        .map(|(clinic, job_state, n)| (label.of(&clinic), job_state, n))
        .collect();
    let snapshot = crate::metrics::Snapshot {
        review_marks,
        depth,
        waiting: state.queue.waiting(),
        oldest_queued_s: state.queue.oldest_queued_age_s().await?,
        microscopes: counts.into_iter().collect(),
        disk: crate::disk::space(&state.config.data_dir).ok(),
    };
    let text = state
        .metrics
        .render(&snapshot)
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    Ok((
        [(
            header::CONTENT_TYPE,
            // What the encoder writes is OpenMetrics 1.0 (`# EOF`, `x_total` under `# TYPE x
            // counter`); labelled as the older text format, Prometheus read the counters as
            // untyped.
            METRICS_CONTENT_TYPE,
        )],
        text,
    )
        .into_response())
}

/// Reviewers' marks counted by clinic label and verdict, every clinic's every verdict present
/// (at zero), so the first disagreement is an increase.
fn review_marks(
    clinics: &[(i64, String)],
    label: &crate::metrics::ClinicLabels,
    marked: &[crate::jobs::store::MarkedStack],
) -> Vec<(String, &'static str, i64)> {
    use crate::jobs::review::{Agreement, agreement};
    let mut counts: std::collections::BTreeMap<(String, &'static str), i64> = clinics
        .iter()
        .flat_map(|(_, name)| Agreement::ALL.map(|a| ((label.of(name), a.as_str()), 0)))
        .collect();
    for m in marked {
        *counts
            .entry((label.of(&m.clinic), agreement(m).as_str()))
            .or_default() += 1;
    }
    counts
        .into_iter()
        .map(|((clinic, verdict), n)| (clinic, verdict, n))
        .collect()
}

/// The OpenAPI document, generated from the handlers and wire types.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "bloodscan API",
        version = "1",
        description = "Agents authenticate with `Authorization: Bearer bsm_…` (from /enrol); people with `Bearer bsu_…` (from /sessions). Errors are `{\"error\": CODE, \"message\": TEXT}`, with `field` naming the value at fault in a 422."
    ),
    paths(
        microscopes::enrol,
        claims::claim,
        jobs::heartbeat,
        jobs::complete,
        blobs::put_blob,
        stacks::post_stack,
        jobs::submit,
        jobs::list_jobs,
        jobs::get_job,
        jobs::job_events,
        jobs::cancel,
        stacks::list_stacks,
        stacks::get_stack,
        reviews::get_review,
        reviews::set_review,
        reviews::mark_field,
        reviews::clear_mark,
        reviews::request_rescan,
        blobs::get_blob,
        recordings::job_recording,
        recordings::fleet_recording,
        scans::scan_zip,
        slides::slide_dzi,
        slides::slide_json,
        slides::slide_tile,
        slides::slide_ome_tiff,
        sessions::login,
        sessions::logout,
        sessions::revoke,
        microscopes::list_microscopes,
        microscopes::add_microscope,
        microscopes::revoke_microscope,
        clinics::list_clinics,
        clinics::add_clinic,
        clinics::rename_clinic,
        clinics::add_user,
        clinics::grant_role,
        clinics::revoke_role,
        clinics::grant_global_role,
        clinics::revoke_global_role,
        clinics::move_microscope
    ),
    components(schemas(ErrorBody)),
    modifiers(&Conventions)
)]
pub struct ApiDoc;

/// What holds for every operation, written once: the bearer scheme on every route but the two
/// that hand out tokens, and the error replies the shared layers can give (a malformed request,
/// a missing or wrong token, a body too large or of the wrong type, an overloaded server).
struct Conventions;

/// Operations anyone may call: they hand out the tokens the others need.
const OPEN: [&str; 2] = ["/api/v1/enrol", "/api/v1/sessions"];

impl utoipa::Modify for Conventions {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{
            HttpAuthScheme, HttpBuilder, SecurityRequirement, SecurityScheme,
        };
        use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
        let components = doc.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "`bsm_…` for a microscope (from /enrol), `bsu_…` for a person (from /sessions)",
                    ))
                    .build(),
            ),
        );
        let error = |why: &str| {
            ResponseBuilder::new()
                .description(why)
                .content(
                    "application/json",
                    ContentBuilder::new()
                        .schema(Some(Ref::from_schema_name("ErrorBody")))
                        .build(),
                )
                .build()
        };
        for (path, item) in doc.paths.paths.iter_mut() {
            let open = OPEN.contains(&path.as_str());
            let methods = [
                (&mut item.get, false),
                (&mut item.put, true),
                (&mut item.post, true),
                (&mut item.delete, false),
            ];
            for (operation, has_body) in methods {
                let Some(op) = operation.as_mut() else {
                    continue;
                };
                let params = op.parameters.as_deref().unwrap_or_default();
                let has_params = !params.is_empty();
                let names_a_resource = params
                    .iter()
                    .any(|p| p.parameter_in == utoipa::openapi::path::ParameterIn::Path);
                let mut add = |status: &str, why: &str| {
                    op.responses
                        .responses
                        .entry(status.to_owned())
                        .or_insert_with(|| error(why).into());
                };
                if !open {
                    add("401", "No token, or one that is wrong, expired or revoked");
                    add("403", "The token's role may not do this");
                }
                if names_a_resource {
                    add("404", "No such job, site, blob, microscope or user");
                }
                if has_body || has_params {
                    add("400", "A malformed path, query or body");
                    add("422", "A value that fails its check; `field` names it");
                }
                if has_body {
                    add("413", "The body is larger than the route accepts");
                    add("415", "The body is not of the type the route accepts");
                }
                add("500", "The server failed; nothing was half-stored");
                add(
                    "503",
                    "The server is shutting down or overloaded; try again",
                );
                if !open {
                    op.security = Some(vec![SecurityRequirement::new(
                        "bearer",
                        Vec::<String>::new(),
                    )]);
                }
            }
        }
    }
}

async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}
