//! The auth matrix's clinic axis: every route of the OpenAPI document and every page, as a
//! coordinator and a reviewer of the scan's own clinic, a coordinator and a reviewer of another
//! clinic, the programme, an admin, and a microscope of the other clinic. Nobody outside the
//! clinic learns the scan exists: each refusal is byte for byte the reply an unknown id gets,
//! and no reply to them carries its sample id.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeMap;

use common::*;
use reqwest::Method;
use serde_json::{Value, json};

/// The sample id nobody outside its clinic may see.
const SECRET: &str = "PATIENT-4711";
/// An id no job has.
const UNKNOWN_JOB: &str = "00000000-0000-4000-8000-000000000000";
/// A SHA-256 no image has.
const UNKNOWN_SHA: &str = "0000000000000000000000000000000000000000000000000000000000000000";

/// Who asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Who {
    /// Coordinator of the scan's clinic.
    OwnCoordinator,
    /// Reviewer of the scan's clinic.
    OwnReviewer,
    /// Coordinator of another clinic.
    OtherCoordinator,
    /// Reviewer of another clinic.
    OtherReviewer,
    /// The national programme's read-only view.
    Programme,
    /// A global admin.
    Admin,
    /// A microscope of the other clinic.
    OtherMicroscope,
}

impl Who {
    const ALL: [Who; 7] = [
        Who::OwnCoordinator,
        Who::OwnReviewer,
        Who::OtherCoordinator,
        Who::OtherReviewer,
        Who::Programme,
        Who::Admin,
        Who::OtherMicroscope,
    ];

    /// Outside the scan's clinic: must learn nothing of it.
    fn outside(self) -> bool {
        matches!(
            self,
            Who::OtherCoordinator | Who::OtherReviewer | Who::Programme | Who::OtherMicroscope
        )
    }
}

/// One request: method, path (under the server's root) and body.
#[derive(Debug, Clone)]
struct Call {
    method: Method,
    path: String,
    body: Option<Value>,
    form: Option<Vec<(String, String)>>,
}

/// A reply as compared: status and body text.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Seen {
    status: u16,
    body: String,
}

struct World {
    t: TestServer,
    tokens: BTreeMap<Who, String>,
    job: String,
    image: String,
    plain: reqwest::Client,
}

impl World {
    async fn send(&self, who: Who, call: &Call) -> Seen {
        let token = &self.tokens[&who];
        let url = format!("{}{}", self.t.base, call.path);
        let mut request = self.plain.request(call.method.clone(), url);
        if call.path.starts_with("/api/") || call.path == "/metrics" {
            request = request.bearer_auth(token);
        } else {
            request = request.header("cookie", format!("bloodscan_session={token}"));
        }
        if let Some(body) = &call.body {
            request = request.json(body);
        }
        if let Some(form) = &call.form {
            let mut form = form.clone();
            form.push(("csrf".into(), csrf(token)));
            let encoded = url::form_urlencoded::Serializer::new(String::new())
                .extend_pairs(form)
                .finish();
            request = request
                .header("content-type", "application/x-www-form-urlencoded")
                .body(encoded);
        }
        let response = request.send().await.unwrap();
        let status = response.status().as_u16();
        let bytes = response.bytes().await.unwrap();
        Seen {
            status,
            body: String::from_utf8_lossy(&bytes).into_owned(),
        }
    }
}

/// The CSRF token of a session's forms (what its pages carry).
fn csrf(token: &str) -> String {
    sha256_hex(format!("bloodscan-csrf:{token}").as_bytes())
}

fn call(method: Method, path: String, body: Option<Value>) -> Call {
    Call {
        method,
        path,
        body,
        form: None,
    }
}

fn form(path: String, fields: &[(&str, &str)]) -> Call {
    Call {
        method: Method::POST,
        path,
        body: None,
        form: Some(
            fields
                .iter()
                .map(|(k, v)| ((*k).to_owned(), (*v).to_owned()))
                .collect(),
        ),
    }
}

/// A body each JSON route accepts (the matrix is about who, not what).
fn body_for(method: &Method, template: &str) -> Option<Value> {
    let body = match (method.as_str(), template) {
        ("PUT", "/api/v1/jobs/{job_id}/review") => json!({"status": "in_review"}),
        ("PUT", "/api/v1/jobs/{job_id}/stacks/{site_index}/mark") => json!({"mark": "in_focus"}),
        ("POST", "/api/v1/jobs/{job_id}/rescan") => json!({}),
        ("POST", "/api/v1/jobs/{job_id}/cancel") => json!({}),
        ("POST", "/api/v1/jobs/{job_id}/heartbeat") => {
            json!({"attempt": 1, "progress": {"sites_done": 0}})
        }
        ("POST", "/api/v1/jobs/{job_id}/complete") => {
            json!({"attempt": 1, "outcome": "succeeded"})
        }
        ("POST", "/api/v1/jobs/{job_id}/stacks") => {
            serde_json::to_value(stack_upload(1, 0, &site_images("x", 0))).unwrap()
        }
        ("POST", "/api/v1/jobs") => json!({"spec": spec(1, 1)}),
        ("POST", "/api/v1/claims") => json!({"wait_s": 0}),
        ("POST", "/api/v1/sessions") => json!({"username": "nobody", "password": "x"}),
        ("POST", "/api/v1/enrol") => {
            json!({"code": "XXXXX", "agent_version": "t", "capabilities": {"objective": "x"}})
        }
        ("POST", "/api/v1/clinics") => json!({"name": "matrix-clinic"}),
        ("PUT", "/api/v1/clinics/{name}") => json!({"name": "matrix-renamed"}),
        ("POST", "/api/v1/users") => json!({"username": "matrix-user", "password": "x"}),
        ("PUT", "/api/v1/users/{username}/roles/{clinic}") => json!({"role": "reviewer"}),
        ("PUT", "/api/v1/users/{username}/global-role") => json!({"role": "programme"}),
        ("POST", "/api/v1/microscopes/{name}/move") => json!({"clinic": "nowhere"}),
        ("POST", "/api/v1/microscopes") => json!({"name": "matrix-scope", "clinic": "nowhere"}),
        ("PUT", "/api/v1/jobs/{job_id}/blobs/{sha256}") => return None,
        ("GET" | "DELETE", _) => return None,
        _ => json!({}),
    };
    Some(body)
}

/// Routes that end the caller's own session or change nothing but the caller: not about who
/// sees what.
fn skipped(method: &Method, template: &str) -> bool {
    matches!(
        (method.as_str(), template),
        ("DELETE", "/api/v1/sessions/current")
    )
}

/// `template` with its parameters filled: the scan's or an unknown one's, and names that
/// exist for nobody (so an admin's management routes change nothing the matrix reads).
fn fill(template: &str, job: &str, sha: &str) -> String {
    template
        .replace("{job_id}", job)
        .replace("{site_index}", "0")
        .replace("{sha256}", sha)
        .replace("{level}", "0")
        .replace("{tile}", "0_0.jpg")
        .replace("{name}", "matrix-nothing")
        .replace("{username}", "matrix-nobody")
        .replace("{clinic}", "matrix-nowhere")
}

async fn world() -> World {
    let t = start("clinic-matrix").await;
    // The scan's clinic is the first one; its microscope is registered before the second.
    let own_scope = t.microscope("m-default", "100x-oil").await;
    let r = t
        .post(Some(&t.admin), "/clinics", &json!({"name": "north"}))
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    for (name, role) in [("nora", "coordinator"), ("nils", "reviewer")] {
        let r = t
            .post(
                Some(&t.admin),
                "/users",
                &json!({"username": name, "password": PASSWORD, "clinic": "north", "role": role}),
            )
            .await;
        assert_eq!(r.status, 201, "{}", r.body);
    }
    let r = t
        .post(
            Some(&t.admin),
            "/users",
            &json!({"username": "pat", "password": PASSWORD, "global_role": "programme"}),
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    assert_eq!(r.body["global_role"], "programme");
    let r = t
        .post(
            Some(&t.admin),
            "/microscopes",
            &json!({"name": "m-north", "clinic": "north"}),
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    let enrol = json!({"code": r.body["enrolment_code"], "agent_version": "test",
                       "capabilities": {"objective": "100x-oil"}});
    let other_scope = t.post(None, "/enrol", &enrol).await.body["token"]
        .as_str()
        .unwrap()
        .to_owned();
    // The scan: submitted by the default clinic's coordinator, stored, finished and marked.
    let secret = bloodscan_protocol::api::JobSpec {
        sample_id: SECRET.into(),
        ..spec(1, 1)
    };
    let job = t.submit(&secret).await;
    let lease = t.claim(&own_scope).await.unwrap();
    assert_eq!(lease.job_id, job);
    assert_eq!(t.upload_site(&own_scope, &lease, 0).await.status, 201);
    assert_eq!(
        t.complete(&own_scope, &job, lease.attempt, "succeeded")
            .await
            .status,
        200
    );
    let r = t
        .put(
            Some(&t.reviewer),
            &format!("/jobs/{job}/stacks/0/mark"),
            &json!({"mark": "out_of_focus"}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    // North's scan, held by north's microscope: it has a lease of its own to try with.
    let nora = t.login("nora").await;
    let north_job = t
        .post(Some(&nora), "/jobs", &json!({"spec": spec(1, 1)}))
        .await;
    assert_eq!(north_job.status, 201, "{}", north_job.body);
    assert_eq!(north_job.body["clinic"], "north");
    let north_lease = t.claim(&other_scope).await.unwrap();
    assert_ne!(north_lease.job_id, job);
    let image = t
        .get(Some(&t.admin), &format!("/jobs/{job}/stacks"))
        .await
        .body[0]["images"][0]
        .as_str()
        .unwrap()
        .to_owned();
    // The slide exists before the matrix asks for its tiles.
    let built = t
        .get(Some(&t.admin), &format!("/jobs/{job}/slide.json"))
        .await;
    assert_eq!(built.status, 200, "{}", built.body);
    let tokens = BTreeMap::from([
        (Who::OwnCoordinator, t.coordinator.clone()),
        (Who::OwnReviewer, t.reviewer.clone()),
        (Who::OtherCoordinator, nora),
        (Who::OtherReviewer, t.login("nils").await),
        (Who::Programme, t.login("pat").await),
        (Who::Admin, t.admin.clone()),
        (Who::OtherMicroscope, other_scope),
    ]);
    World {
        t,
        tokens,
        job,
        image,
        plain: reqwest::Client::builder()
            .redirect(reqwest::redirect::Policy::none())
            .build()
            .unwrap(),
    }
}

/// Every page that names a scan, its image or its microscope, as (about the scan, unknown).
fn pages(job: &str, sha: &str) -> Vec<(Call, Call)> {
    let get = |p: &str| call(Method::GET, p.to_owned(), None);
    let both =
        |about: &dyn Fn(&str, &str) -> Call| (about(job, sha), about(UNKNOWN_JOB, UNKNOWN_SHA));
    vec![
        both(&|j, _| get(&format!("/jobs/{j}"))),
        both(&|j, _| get(&format!("/jobs/{j}/sites/0"))),
        both(&|j, _| get(&format!("/jobs/{j}/slide"))),
        both(&|j, _| get(&format!("/jobs/{j}/slide-preview.jpg"))),
        both(&|_, s| get(&format!("/thumbs/{s}"))),
        (get("/fleet/m-default"), get("/fleet/matrix-nothing")),
        both(&|j, _| form(format!("/jobs/{j}/cancel"), &[])),
        both(&|j, _| form(format!("/jobs/{j}/review"), &[("status", "accepted")])),
        both(&|j, _| form(format!("/jobs/{j}/rescan"), &[("on", "same_microscope")])),
        both(&|j, _| form(format!("/jobs/{j}/sites/0/mark"), &[("mark", "in_focus")])),
    ]
}

/// Pages and lists that name no scan in their path: for those outside the clinic, none of the
/// scan's facts.
fn lists() -> Vec<Call> {
    let get = |p: &str| call(Method::GET, p.to_owned(), None);
    vec![
        get("/api/v1/jobs"),
        get("/api/v1/jobs?state=succeeded"),
        get("/api/v1/jobs?clinic=default"),
        get("/api/v1/microscopes"),
        get("/api/v1/fleet/recording.rrd"),
        get("/jobs"),
        get("/jobs?clinic=default"),
        get("/jobs/new"),
        get("/fleet"),
        get("/fleet?clinic=default"),
    ]
}

#[tokio::test]
async fn nobody_outside_a_scans_clinic_learns_it_exists() {
    let w = world().await;
    let doc = w.t.get(None, "/openapi.json").await.body;
    let mut checked = BTreeMap::<&str, u32>::new();
    let mut routes = 0;
    let mut leaks = Vec::new();
    // Every route of the API, about the scan and about nothing, in the document's order.
    let mut about_scan = Vec::new();
    for (template, operations) in doc["paths"].as_object().unwrap() {
        for method in operations.as_object().unwrap().keys() {
            let method = Method::from_bytes(method.to_uppercase().as_bytes()).unwrap();
            if skipped(&method, template) {
                continue;
            }
            routes += 1;
            let body = body_for(&method, template);
            // An upload names its attempt in the query.
            let query = if method == Method::PUT && template.ends_with("/blobs/{sha256}") {
                "?attempt=1"
            } else {
                ""
            };
            let ours = call(
                method.clone(),
                fill(template, &w.job, &w.image) + query,
                body.clone(),
            );
            let unknown = call(
                method,
                fill(template, UNKNOWN_JOB, UNKNOWN_SHA) + query,
                body,
            );
            about_scan.push((template.clone(), ours, unknown));
        }
    }
    for (i, (ours, unknown)) in pages(&w.job, &w.image).into_iter().enumerate() {
        routes += 1;
        about_scan.push((format!("page {i}: {}", ours.path), ours, unknown));
    }
    // Outsiders first: nothing they send may change the scan, which is checked before the
    // insiders' writes change it.
    let mut order = Who::ALL.to_vec();
    order.sort_by_key(|w| !w.outside());
    let mut unchanged_checked = false;
    for who in order {
        if !who.outside() && !unchanged_checked {
            let view =
                w.t.get(Some(&w.t.admin), &format!("/jobs/{}", w.job))
                    .await
                    .body;
            assert_eq!(view["state"], "succeeded");
            assert_eq!(view["review_status"], "in_review");
            let review =
                w.t.get(Some(&w.t.admin), &format!("/jobs/{}/review", w.job))
                    .await;
            assert_eq!(
                review.body["marks"][0]["mark"], "out_of_focus",
                "{}",
                review.body
            );
            assert_eq!(review.body["rescans"], json!([]));
            unchanged_checked = true;
        }
        for (template, ours, unknown) in &about_scan {
            let names_scan = template.contains("{job_id}")
                || template.contains("{sha256}")
                || template.starts_with("page");
            // A microscope's page shows figures, which the programme sees, but no scan.
            let figures = ours.path.starts_with("/fleet/");
            let outside = who.outside() && !(figures && who == Who::Programme);
            let seen = w.send(who, ours).await;
            if seen.body.contains(SECRET) && who.outside() {
                leaks.push(format!("{who:?} {} {}", ours.method, ours.path));
            }
            if !names_scan {
                *checked.entry("route with no scan in it").or_default() += 1;
                continue;
            }
            if outside {
                // The same reply as for a scan that does not exist, once the ids are swapped.
                let refused = Seen {
                    status: seen.status,
                    body: seen
                        .body
                        .replace(&w.job, UNKNOWN_JOB)
                        .replace(&w.image, UNKNOWN_SHA)
                        .replace("m-default", "matrix-nothing"),
                };
                let absent = w.send(who, unknown).await;
                assert_eq!(
                    refused, absent,
                    "{who:?} {} {}: an existence oracle",
                    ours.method, ours.path
                );
                assert!(
                    // 303: a microscope's token is no session, so a page sends it to log in.
                    matches!(refused.status, 303 | 401 | 403 | 404 | 409 | 422),
                    "{who:?} {} {} answered {}",
                    ours.method,
                    ours.path,
                    refused.status
                );
                *checked.entry("refused as unknown").or_default() += 1;
            } else {
                // Inside: never told the scan does not exist (its role may still say no).
                let agent_route = matches!(
                    (ours.method.as_str(), template.as_str()),
                    (
                        "POST",
                        "/api/v1/jobs/{job_id}/heartbeat"
                            | "/api/v1/jobs/{job_id}/complete"
                            | "/api/v1/jobs/{job_id}/stacks"
                    ) | ("PUT", "/api/v1/jobs/{job_id}/blobs/{sha256}")
                );
                if agent_route {
                    assert_eq!(
                        seen.status, 401,
                        "{who:?} {}: a person on an agent route",
                        ours.path
                    );
                } else {
                    assert!(
                        seen.status != 404 && seen.status != 401,
                        "{who:?} {} {} answered {}: {}",
                        ours.method,
                        ours.path,
                        seen.status,
                        seen.body
                    );
                }
                *checked.entry("reached inside").or_default() += 1;
            }
        }
        for list in lists() {
            let seen = w.send(who, &list).await;
            if who.outside() && (seen.body.contains(SECRET) || seen.body.contains(&w.job)) {
                leaks.push(format!("{who:?} {} {}", list.method, list.path));
            }
            *checked.entry("list").or_default() += 1;
        }
    }
    assert!(leaks.is_empty(), "leaks: {leaks:#?}");
    // What the other clinic's people see of the fleet: their own microscope only.
    let fleet = w
        .send(
            Who::OtherReviewer,
            &call(Method::GET, "/api/v1/microscopes".into(), None),
        )
        .await;
    assert!(
        fleet.body.contains("m-north") && !fleet.body.contains("m-default"),
        "{}",
        fleet.body
    );
    // The programme sees every clinic's microscopes and figures, grouped, and no scan.
    let programme = w
        .send(Who::Programme, &call(Method::GET, "/fleet".into(), None))
        .await;
    assert_eq!(programme.status, 200);
    assert!(
        programme.body.contains(r#"data-clinic="north""#),
        "{}",
        programme.body
    );
    assert!(programme.body.contains(r#"data-clinic="default""#));
    assert!(programme.body.contains("m-default") && !programme.body.contains(SECRET));
    let pairs: u32 = checked.values().sum();
    eprintln!(
        "clinic matrix: {routes} routes and pages about the scan × {} callers, plus {} lists: {pairs} pairs {checked:?}, 0 leaks",
        Who::ALL.len(),
        lists().len()
    );
}
