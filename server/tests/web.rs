//! The web pages over real HTTP without a browser: sessions and redirects, CSRF, the login rate
//! limit, validation beside the fields, idempotent submission, roles, escaping, and the review
//! page's content and size. (The browser tests in `tests/` drive the same pages in Chromium.)
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::HashMap;

use common::{PASSWORD, TestServer, spec, start};
use reqwest::StatusCode;
use reqwest::header::{CONTENT_TYPE, COOKIE, LOCATION, SET_COOKIE};
use serde_json::json;

/// A cookie-keeping client that does not follow redirects, so each hop can be checked.
struct Browser {
    http: reqwest::Client,
    base: String,
    cookies: HashMap<String, String>,
}

struct Page {
    status: StatusCode,
    location: Option<String>,
    body: String,
}

impl Page {
    /// The value of the first hidden input called `name`.
    fn hidden(&self, name: &str) -> String {
        let needle = format!(r#"name="{name}" value=""#);
        let start = self
            .body
            .find(&needle)
            .unwrap_or_else(|| panic!("no {name} field in {}", self.body))
            + needle.len();
        self.body[start..].split('"').next().unwrap().to_owned()
    }
}

impl Browser {
    fn new(t: &TestServer) -> Browser {
        Browser {
            http: reqwest::Client::builder()
                .redirect(reqwest::redirect::Policy::none())
                .build()
                .unwrap(),
            base: t.base.clone(),
            cookies: HashMap::new(),
        }
    }

    fn cookie_header(&self) -> String {
        self.cookies
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect::<Vec<_>>()
            .join("; ")
    }

    async fn finish(&mut self, r: reqwest::RequestBuilder) -> Page {
        let r = r.header(COOKIE, self.cookie_header()).send().await.unwrap();
        for c in r.headers().get_all(SET_COOKIE) {
            let c = c.to_str().unwrap();
            let pair = c.split(';').next().unwrap();
            let (k, v) = pair.split_once('=').unwrap();
            if v.is_empty() || c.contains("Max-Age=0") {
                self.cookies.remove(k);
            } else {
                assert!(
                    c.contains("HttpOnly") && c.contains("SameSite=Strict"),
                    "{c}"
                );
                self.cookies.insert(k.to_owned(), v.to_owned());
            }
        }
        Page {
            status: r.status(),
            location: r
                .headers()
                .get(LOCATION)
                .map(|l| l.to_str().unwrap().to_owned()),
            body: r.text().await.unwrap(),
        }
    }

    async fn get(&mut self, path: &str) -> Page {
        let r = self.http.get(format!("{}{path}", self.base));
        self.finish(r).await
    }

    async fn post(&mut self, path: &str, form: &[(&str, &str)]) -> Page {
        let r = self
            .http
            .post(format!("{}{path}", self.base))
            .header(CONTENT_TYPE, "application/x-www-form-urlencoded")
            .body(serde_urlencoded::to_string(form).unwrap());
        self.finish(r).await
    }

    async fn log_in(&mut self, user: &str, password: &str) -> Page {
        let form = self.get("/login?next=%2Fjobs").await;
        let csrf = form.hidden("csrf");
        self.post(
            "/login",
            &[
                ("username", user),
                ("password", password),
                ("csrf", &csrf),
                ("next", "/jobs"),
            ],
        )
        .await
    }

    /// The session's CSRF token, read off a page's log-out form.
    async fn csrf(&mut self) -> String {
        self.get("/jobs").await.hidden("csrf")
    }
}

fn submission<'a>(csrf: &'a str, key: &'a str, sample: &'a str) -> Vec<(&'a str, &'a str)> {
    vec![
        ("csrf", csrf),
        ("idempotency_key", key),
        ("sample_id", sample),
        ("target", "objective:100x-oil"),
        ("columns", "3"),
        ("rows", "2"),
        ("overlap_pct", "10"),
        ("images", "9"),
        ("dz_um", "0.5"),
        ("method", "smart"),
        ("save_policy", "focused"),
        ("priority", "0"),
    ]
}

#[tokio::test]
async fn every_page_names_its_icon_and_strangers_get_it() {
    let t = start("web-icon").await;
    let mut b = Browser::new(&t);
    let login = b.get("/login").await;
    assert!(
        login
            .body
            .contains(r#"<link rel="icon" href="/static/favicon.svg" type="image/svg+xml">"#),
        "{}",
        login.body
    );
    let r = b
        .http
        .get(format!("{}/static/favicon.svg", t.base))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.headers()[CONTENT_TYPE], "image/svg+xml");
    assert!(r.text().await.unwrap().starts_with("<svg"));
    // The address browsers try whatever the page says leads to it too.
    let ico = b.get("/favicon.ico").await;
    assert_eq!(ico.status, StatusCode::PERMANENT_REDIRECT);
    assert_eq!(ico.location.as_deref(), Some("/static/favicon.svg"));
}

#[tokio::test]
async fn pages_send_strangers_to_the_login_and_back() {
    let t = start("web-redirect").await;
    let mut b = Browser::new(&t);
    let p = b.get("/jobs/new?x=1").await;
    assert_eq!(p.status, StatusCode::SEE_OTHER);
    assert_eq!(
        p.location.as_deref(),
        Some("/login?next=%2Fjobs%2Fnew%3Fx%3D1")
    );
    for path in ["/jobs", "/fleet", "/jobs/abc", "/thumbs/00"] {
        let p = b.get(path).await;
        assert_eq!(p.status, StatusCode::SEE_OTHER, "{path}");
        assert!(p.location.unwrap().starts_with("/login?next="), "{path}");
    }
    // Logging in goes on to `next`, and a hostile `next` is ignored.
    let form = b.get("/login?next=%2Fjobs%2Fnew").await;
    let csrf = form.hidden("csrf");
    assert_eq!(form.hidden("next"), "/jobs/new");
    let p = b
        .post(
            "/login",
            &[
                ("username", "cora"),
                ("password", PASSWORD),
                ("csrf", &csrf),
                ("next", "//evil.example/"),
            ],
        )
        .await;
    assert_eq!(p.status, StatusCode::SEE_OTHER);
    // Anything not a local ASCII path goes to `/` (which shows the queue).
    assert_eq!(p.location.as_deref(), Some("/"));
    let p = b.get("/jobs").await;
    assert_eq!(p.status, StatusCode::OK);
    assert!(p.body.contains("cora"), "{}", p.body);
    // Logging out ends the session on the server, not only in this browser.
    let token = b.cookies["bloodscan_session"].clone();
    let csrf = b.csrf().await;
    let p = b.post("/logout", &[("csrf", &csrf)]).await;
    assert_eq!(p.status, StatusCode::SEE_OTHER);
    assert!(!b.cookies.contains_key("bloodscan_session"));
    b.cookies.insert("bloodscan_session".into(), token);
    assert_eq!(b.get("/jobs").await.status, StatusCode::SEE_OTHER);
    // Unknown pages are pages; unknown API routes stay JSON.
    let p = b.get("/no/such/page").await;
    assert_eq!(p.status, StatusCode::NOT_FOUND);
    assert!(p.body.contains("<html"));
    let p = b.get("/api/v1/no/such/route").await;
    assert!(p.body.starts_with('{'), "{}", p.body);
}

#[tokio::test]
async fn forms_without_this_sessions_csrf_token_are_refused() {
    let t = start("web-csrf").await;
    let mut b = Browser::new(&t);
    assert_eq!(
        b.log_in("cora", PASSWORD).await.status,
        StatusCode::SEE_OTHER
    );
    for csrf in ["", "0000", &"a".repeat(64)] {
        let p = b.post("/jobs/new", &submission(csrf, "k-1", "S-1")).await;
        assert_eq!(p.status, StatusCode::FORBIDDEN, "{csrf}");
        assert!(p.body.contains("reload the page"));
        assert_eq!(
            b.post("/logout", &[("csrf", csrf)]).await.status,
            StatusCode::FORBIDDEN
        );
    }
    // Another session's token does not work either.
    let mut other = Browser::new(&t);
    other.log_in("ada", PASSWORD).await;
    let theirs = other.csrf().await;
    let p = b
        .post("/jobs/new", &submission(&theirs, "k-1", "S-1"))
        .await;
    assert_eq!(p.status, StatusCode::FORBIDDEN);
    assert!(
        t.server
            .state
            .queue
            .jobs_in(bloodscan_server::jobs::Scope::ALL, Default::default(), 10)
            .await
            .unwrap()
            .is_empty()
    );
    // The login form needs its own cookie-bound token.
    let mut fresh = Browser::new(&t);
    let p = fresh
        .post(
            "/login",
            &[
                ("username", "cora"),
                ("password", PASSWORD),
                ("csrf", "x"),
                ("next", "/jobs"),
            ],
        )
        .await;
    assert_eq!(p.status, StatusCode::FORBIDDEN);
    assert!(!fresh.cookies.contains_key("bloodscan_session"));
    // A browser session reads the API but cannot write through it (no CSRF token there).
    let r = t
        .http
        .post(t.url("/jobs"))
        .header(COOKIE, b.cookie_header())
        .json(&json!({"spec": spec(1, 1), "idempotency_key": null}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    let r = t
        .http
        .get(t.url("/jobs"))
        .header(COOKIE, b.cookie_header())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
}

#[tokio::test]
async fn repeated_failed_logins_are_rate_limited() {
    let t = start("web-ratelimit").await;
    let mut b = Browser::new(&t);
    for _ in 0..bloodscan_server::ratelimit::PER_USER {
        let p = b.log_in("cora", "wrong").await;
        assert_eq!(p.status, StatusCode::UNAUTHORIZED);
        assert!(p.body.contains("wrong user name or password"));
    }
    // Now even the right password is refused, on the page and through the API.
    let p = b.log_in("cora", PASSWORD).await;
    assert_eq!(p.status, StatusCode::TOO_MANY_REQUESTS);
    assert!(p.body.contains("too many failed logins"), "{}", p.body);
    let r = t
        .post(
            None,
            "/sessions",
            &json!({"username": "cora", "password": PASSWORD}),
        )
        .await;
    assert!(r.error(429, "rate_limited").contains("try again"));
    // Other people are unaffected; and after the window the user is let back in.
    assert_eq!(
        Browser::new(&t).log_in("ada", PASSWORD).await.status,
        StatusCode::SEE_OTHER
    );
    t.clock.advance_ms(bloodscan_server::ratelimit::WINDOW_MS);
    assert_eq!(
        b.log_in("cora", PASSWORD).await.status,
        StatusCode::SEE_OTHER
    );
}

#[tokio::test]
async fn submission_validates_beside_each_field_and_happens_once() {
    let t = start("web-submit").await;
    let mut b = Browser::new(&t);
    b.log_in("cora", PASSWORD).await;
    let form = b.get("/jobs/new").await;
    assert_eq!(form.status, StatusCode::OK);
    let csrf = form.hidden("csrf");
    let key = form.hidden("idempotency_key");
    // Every control has a label.
    for id in [
        "sample_id",
        "target",
        "columns",
        "rows",
        "overlap_pct",
        "images",
        "dz_um",
        "method",
        "save_policy",
        "priority",
    ] {
        assert!(
            form.body.contains(&format!(r#"<label for="{id}">"#)),
            "{id}"
        );
    }
    let mut bad = submission(&csrf, &key, "");
    bad[4] = ("columns", "0");
    bad[8] = ("dz_um", "0.33");
    let p = b.post("/jobs/new", &bad).await;
    assert_eq!(p.status, StatusCode::UNPROCESSABLE_ENTITY);
    // Every field's problem in one answer: one that does not parse and two that fail the
    // shared checks.
    for id in ["dz_um-error", "sample_id-error", "columns-error"] {
        assert!(
            p.body.contains(&format!(r#"id="{id}""#)),
            "{id}: {}",
            p.body
        );
    }
    assert!(p.body.contains("multiple of the 0.05 µm motor step"));
    // What was typed is kept.
    assert!(p.body.contains(r#"value="0.33""#));
    let mut bad = submission(&csrf, &key, "");
    bad[4] = ("columns", "0");
    let p = b.post("/jobs/new", &bad).await;
    assert!(p.body.contains(r#"id="sample_id-error""#), "{}", p.body);
    let mut bad = submission(&csrf, &key, "S-1");
    bad[4] = ("columns", "0");
    let p = b.post("/jobs/new", &bad).await;
    assert!(p.body.contains(r#"id="columns-error""#), "{}", p.body);
    assert!(p.body.contains(r#"aria-invalid="true""#));
    let mut bad = submission(&csrf, &key, "S-1");
    bad[3] = ("target", "microscope:");
    let p = b.post("/jobs/new", &bad).await;
    assert!(p.body.contains(r#"id="target-error""#), "{}", p.body);
    assert!(
        t.server
            .state
            .queue
            .jobs_in(bloodscan_server::jobs::Scope::ALL, Default::default(), 10)
            .await
            .unwrap()
            .is_empty()
    );
    // A double submission makes one job.
    let good = submission(&csrf, &key, "S-1");
    let first = b.post("/jobs/new", &good).await;
    let second = b.post("/jobs/new", &good).await;
    assert_eq!(first.status, StatusCode::SEE_OTHER);
    assert_eq!(first.location, second.location);
    let jobs = t
        .server
        .state
        .queue
        .jobs_in(bloodscan_server::jobs::Scope::ALL, Default::default(), 10)
        .await
        .unwrap();
    assert_eq!(jobs.len(), 1);
    assert_eq!(first.location.unwrap(), format!("/jobs/{}", jobs[0].id));
    assert_eq!(jobs[0].spec.stack.dz_steps, 10);
    assert_eq!(jobs[0].spec.grid.sites(), 6);
}

#[tokio::test]
async fn reviewers_read_but_neither_submit_nor_cancel() {
    let t = start("web-roles").await;
    let job = t.submit(&spec(2, 2)).await;
    let mut b = Browser::new(&t);
    b.log_in("rene", PASSWORD).await;
    let csrf = b.csrf().await;
    let list = b.get("/jobs").await;
    assert!(list.body.contains(&job));
    assert!(
        !list.body.contains("/cancel"),
        "no cancel button for a reviewer"
    );
    assert!(!list.body.contains(r#"href="/jobs/new""#));
    assert_eq!(b.get("/jobs/new").await.status, StatusCode::FORBIDDEN);
    let p = b.post("/jobs/new", &submission(&csrf, "k", "S")).await;
    assert_eq!(p.status, StatusCode::FORBIDDEN);
    let p = b
        .post(&format!("/jobs/{job}/cancel"), &[("csrf", &csrf)])
        .await;
    assert_eq!(p.status, StatusCode::FORBIDDEN);
    assert_eq!(
        t.server
            .state
            .queue
            .job(&bloodscan_server::jobs::Access::admin(1, "ada"), &job)
            .await
            .unwrap()
            .state
            .as_str(),
        "queued"
    );
    // A coordinator cancels from the page.
    let mut c = Browser::new(&t);
    c.log_in("cora", PASSWORD).await;
    let csrf = c.csrf().await;
    let page = c.get(&format!("/jobs/{job}")).await;
    assert!(
        page.body
            .contains(&format!(r#"action="/jobs/{job}/cancel""#))
    );
    let p = c
        .post(&format!("/jobs/{job}/cancel"), &[("csrf", &csrf)])
        .await;
    assert_eq!(p.status, StatusCode::SEE_OTHER);
    let view = t
        .server
        .state
        .queue
        .job(&bloodscan_server::jobs::Access::admin(1, "ada"), &job)
        .await
        .unwrap();
    assert_eq!(view.state.as_str(), "cancelled");
    assert!(view.reason.unwrap().contains("cora"));
    // Cancelling twice says why instead of failing silently.
    let p = c
        .post(&format!("/jobs/{job}/cancel"), &[("csrf", &csrf)])
        .await;
    assert_eq!(p.status, StatusCode::CONFLICT);
}

#[tokio::test]
async fn markup_in_user_text_shows_as_text() {
    let t = start("web-escape").await;
    let mut s = spec(1, 1);
    s.sample_id = r#"<script>alert("x")</script><b>S</b>"#.into();
    let job = t.submit(&s).await;
    let mut b = Browser::new(&t);
    b.log_in("cora", PASSWORD).await;
    for path in ["/jobs".to_owned(), format!("/jobs/{job}")] {
        let p = b.get(&path).await;
        assert!(
            p.body
                .contains("&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;&lt;b&gt;S&lt;/b&gt;"),
            "{path}"
        );
        assert!(!p.body.contains("<script>alert"), "{path}");
        assert!(!p.body.contains("<b>S</b>"), "{path}");
    }
}

#[tokio::test]
async fn the_review_page_shows_every_site_and_stays_small() {
    let t = start("web-review").await;
    let scope = t.microscope("scope-1", "100x-oil").await;
    let job = t.submit(&spec(10, 10)).await;
    let lease = t.claim(&scope).await.unwrap();
    let mut b = Browser::new(&t);
    b.log_in("rene", PASSWORD).await;
    // Before any site the time left is unknown; after 40, it is 60 sites at their pace.
    let p = b.get(&format!("/jobs/{job}")).await;
    assert!(p.body.contains("known after the first site"), "{}", p.body);
    for site in 0..40 {
        let r = t.upload_site(&scope, &lease, site).await;
        assert!(r.status.is_success(), "{}", r.body);
    }
    let eta = |body: &str| -> (f64, String) {
        let at = body
            .find(r#"data-role="eta" data-s-per-site=""#)
            .expect("an ETA");
        let rest = &body[at + r#"data-role="eta" data-s-per-site=""#.len()..];
        let (per_site, rest) = rest.split_once('"').unwrap();
        let text = rest[1..].split('<').next().unwrap().to_owned();
        (per_site.parse().unwrap(), text)
    };
    let (per_site_s, text) = eta(&b.get(&format!("/jobs/{job}")).await.body);
    assert!(per_site_s > 0.0, "{per_site_s}");
    assert!(
        text.starts_with("about ") && text != "about 0.0 s",
        "{text}"
    );
    for site in 40..100 {
        let r = t.upload_site(&scope, &lease, site).await;
        assert!(r.status.is_success(), "{}", r.body);
    }
    let p = b.get(&format!("/jobs/{job}")).await;
    assert_eq!(eta(&p.body).1, "about 0.0 s");
    assert_eq!(p.status, StatusCode::OK);
    assert!(p.body.len() < 1_000_000, "{} bytes", p.body.len());
    // One mosaic tile per site, each showing the focused (second of three) image's thumbnail.
    assert!(p.body.contains(r#"data-tiles="100""#));
    assert_eq!(p.body.matches(r#"src="/thumbs/"#).count(), 100);
    let focused = common::sha256_hex(&common::site_images(&job, 7)[1]);
    assert!(p.body.contains(&format!("/thumbs/{focused}")));
    // The histogram has a bar per stack position, all 100 at position 2 of 3.
    assert_eq!(p.body.matches(r#"class="bar""#).count(), 3);
    assert!(p.body.contains(r#"data-value="100""#));
    assert!(
        p.body
            .contains("of 100 stacks have their sharpest image in the central three")
    );
    // The table has a row per site, linking to its page.
    assert_eq!(
        p.body
            .matches(&format!(r#"href="/jobs/{job}/sites/"#))
            .count(),
        200
    );
    let site = b.get(&format!("/jobs/{job}/sites/7")).await;
    assert_eq!(site.status, StatusCode::OK);
    assert!(site.body.contains(r#"data-chart="stack-and-fit""#));
    assert!(
        site.body
            .contains(r#"data-series="final-stack" data-points="3""#)
    );
    assert!(site.body.contains(&format!("/api/v1/blobs/{focused}")));
    assert_eq!(
        b.get(&format!("/jobs/{job}/sites/100")).await.status,
        StatusCode::NOT_FOUND
    );
    // The fleet table credits the microscope with the scan, and its page holds the charts.
    let fleet = b.get("/fleet").await;
    assert!(
        fleet.body.contains(r#"href="/fleet/scope-1""#),
        "{}",
        fleet.body
    );
    assert!(fleet.body.contains("100 %"));
    let own = b.get("/fleet/scope-1").await;
    assert_eq!(own.status, StatusCode::OK);
    assert!(own.body.contains("Microscope scope-1"), "{}", own.body);
    assert_eq!(own.body.matches(r#"<svg class="chart""#).count(), 4);
    assert!(own.body.contains("Nothing: its last scans are centred"));
    assert_eq!(b.get("/fleet/nobody").await.status, StatusCode::NOT_FOUND);
}

/// The `data-microscope` names of a fleet page's rows, in order.
fn fleet_rows(body: &str) -> Vec<String> {
    body.split(r#"<tr data-microscope=""#)
        .skip(1)
        .map(|r| r.split('"').next().unwrap().to_owned())
        .collect()
}

#[tokio::test]
async fn the_fleet_table_pages_hundreds_of_microscopes_attention_first() {
    let t = start("web-fleet").await;
    // One enrolled microscope that scanned well, one that scanned badly, and 130 registered
    // whose agents never enrolled.
    let good = t.microscope("scope-good", "100x-oil").await;
    let blurry = t.microscope("scope-blurry", "100x-oil").await;
    for k in 0..130 {
        let r = t
            .post(
                Some(&t.admin),
                "/microscopes",
                &json!({"name": format!("new-{k:03}")}),
            )
            .await;
        assert_eq!(r.status, 201, "{}", r.body);
    }
    t.submit(&spec(4, 1)).await;
    let lease = t.claim(&good).await.unwrap();
    for site in 0..4 {
        assert!(t.upload_site(&good, &lease, site).await.status.is_success());
    }
    let bad = t.submit(&spec(4, 1)).await;
    let lease = t.claim(&blurry).await.unwrap();
    for site in 0..4 {
        let images = common::site_images(&bad, site);
        for bytes in &images {
            let r = t
                .put_blob(&blurry, &bad, lease.attempt, bytes.clone())
                .await;
            assert!(r.status.is_success(), "{}", r.body);
        }
        let mut upload = common::stack_upload(lease.attempt, site, &images);
        // No sharpest image found: the stack is not centred.
        upload.diagnostics.sharpest_index = None;
        let r = t
            .post(
                Some(&blurry),
                &format!("/jobs/{bad}/stacks"),
                &serde_json::to_value(&upload).unwrap(),
            )
            .await;
        assert!(r.status.is_success(), "{}", r.body);
    }
    let mut b = Browser::new(&t);
    b.log_in("rene", PASSWORD).await;
    let p = b.get("/fleet").await;
    assert_eq!(p.status, StatusCode::OK);
    assert!(
        p.body
            .contains("132 microscopes · 2 online · 2 scanning · 131 need attention"),
        "{}",
        p.body
    );
    let rows = fleet_rows(&p.body);
    assert_eq!(rows.len(), 50, "one page");
    // The microscope whose stacks miss focus first, with the reason; then the never enrolled.
    assert_eq!(rows[0], "scope-blurry");
    assert!(
        p.body.contains("0 % of stacks centred (want ≥ 95 %)"),
        "{}",
        p.body
    );
    assert_eq!(rows[1], "new-000");
    assert!(p.body.contains("Microscopes 1–50 of 132"));
    assert!(
        p.body
            .contains(r#"href="/fleet?sort=attention&amp;order=asc&amp;page=2" rel="next""#),
        "{}",
        p.body
    );
    // The healthy one is last, on the third page.
    let last = b.get("/fleet?page=3").await;
    assert_eq!(
        fleet_rows(&last.body).last().map(String::as_str),
        Some("scope-good")
    );
    assert!(last.body.contains("Microscopes 101–132 of 132"));
    // Ordered by name, or found by part of it.
    let by_name = fleet_rows(&b.get("/fleet?sort=name&order=desc").await.body);
    assert_eq!(&by_name[..2], ["scope-good", "scope-blurry"]);
    assert_eq!(
        fleet_rows(&b.get("/fleet?q=GOOD").await.body),
        ["scope-good"]
    );
    // A column that does not exist is named as the problem.
    let wrong = b.get("/fleet?sort=colour").await;
    assert_eq!(wrong.status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        wrong.body.contains("`colour` is not a column"),
        "{}",
        wrong.body
    );
}

#[tokio::test]
async fn the_queue_says_why_a_job_waits_and_counts_failed_sites() {
    let t = start("web-waiting").await;
    let mut lens = spec(1, 1);
    lens.target = bloodscan_protocol::api::Target::Objective("40x".into());
    let waiting = t.submit(&lens).await;
    let mut b = Browser::new(&t);
    b.log_in("cora", PASSWORD).await;
    let why = "no enrolled microscope of clinic default has the objective `40x`";
    let queue = b.get("/jobs").await;
    assert!(queue.body.contains(why), "{}", queue.body);
    let review = b.get(&format!("/jobs/{waiting}")).await;
    assert!(review.body.contains(why), "{}", review.body);
    // The API says the same.
    let view = t.get(Some(&t.reviewer), &format!("/jobs/{waiting}")).await;
    assert_eq!(view.body["unschedulable"], why);
    assert_eq!(view.body["sites_failed"], 0);
}

#[tokio::test]
async fn error_pages_keep_the_navigation_and_offer_no_login_to_the_logged_in() {
    let t = start("web-errors").await;
    let mut b = Browser::new(&t);
    // A stranger's 404: "Log in" offered, no navigation.
    let p = b.get("/no/such/page").await;
    assert_eq!(p.status, StatusCode::NOT_FOUND);
    assert!(p.body.contains(">Log in<"), "{}", p.body);
    assert!(!p.body.contains(r#"nav aria-label="Main""#), "{}", p.body);
    b.log_in("rene", PASSWORD).await;
    for path in [
        "/no/such/page",
        "/jobs/no-such-job",
        "/jobs/no-such-job/sites/3",
    ] {
        let p = b.get(path).await;
        assert_eq!(p.status, StatusCode::NOT_FOUND, "{path}");
        assert!(
            p.body.contains(r#"nav aria-label="Main""#),
            "{path}: {}",
            p.body
        );
        assert!(p.body.contains("Log out"), "{path}");
        assert!(!p.body.contains(">Log in<"), "{path}: {}", p.body);
    }
}

#[tokio::test]
async fn a_reviewer_marks_fields_and_sets_the_status_from_the_pages() {
    let t = start("web-review").await;
    let m = t.microscope("m1", "100x-oil").await;
    let job = t.submit(&spec(2, 1)).await;
    let lease = t.claim(&m).await.unwrap();
    for site in 0..2 {
        assert!(t.upload_site(&m, &lease, site).await.status.is_success());
    }
    let mut rene = Browser::new(&t);
    rene.log_in("rene", PASSWORD).await;
    let csrf = rene.csrf().await;
    // The site page offers the mark form; a mark set there shows on the scan's page.
    let site = rene.get(&format!("/jobs/{job}/sites/1")).await;
    assert!(
        site.body.contains(r#"name="mark" value="out_of_focus""#),
        "{}",
        site.body
    );
    assert!(site.body.contains(r#"rel="prev""#), "{}", site.body);
    let p = rene
        .post(
            &format!("/jobs/{job}/sites/1/mark"),
            &[
                ("csrf", &csrf),
                ("mark", "out_of_focus"),
                ("note", "blurred top left"),
            ],
        )
        .await;
    assert_eq!(p.status, StatusCode::SEE_OTHER, "{}", p.body);
    let page = rene.get(&format!("/jobs/{job}")).await;
    assert!(
        page.body.contains(r#"data-mark="out_of_focus""#),
        "{}",
        page.body
    );
    assert!(
        page.body.contains(r#"data-review="in_review""#),
        "{}",
        page.body
    );
    // A reviewer cannot ask for the rescan (a coordinator's act) and is not offered it.
    assert!(
        !page.body.contains(r#"data-role="rescan""#),
        "{}",
        page.body
    );
    let p = rene
        .post(
            &format!("/jobs/{job}/rescan"),
            &[("csrf", &csrf), ("on", "same_microscope")],
        )
        .await;
    assert_eq!(p.status, StatusCode::FORBIDDEN);
    // Accepting a running scan is refused with the reason, on a page that keeps the navigation.
    let p = rene
        .post(
            &format!("/jobs/{job}/review"),
            &[("csrf", &csrf), ("status", "accepted"), ("comment", "")],
        )
        .await;
    assert_eq!(p.status, StatusCode::CONFLICT, "{}", p.body);
    assert!(
        p.body
            .contains("only a scan that succeeded can be accepted"),
        "{}",
        p.body
    );
    assert!(p.body.contains("Log out"), "{}", p.body);
    // A form from elsewhere is refused.
    let p = rene
        .post(
            &format!("/jobs/{job}/sites/0/mark"),
            &[("csrf", "forged"), ("mark", "in_focus")],
        )
        .await;
    assert_eq!(p.status, StatusCode::FORBIDDEN);
    // The coordinator sees the rescan button once the scan is done, and it makes the follow-up.
    assert_eq!(
        t.complete(&m, &job, lease.attempt, "succeeded")
            .await
            .status,
        200
    );
    let mut cora = Browser::new(&t);
    cora.log_in("cora", PASSWORD).await;
    let csrf = cora.csrf().await;
    let page = cora.get(&format!("/jobs/{job}")).await;
    assert!(
        page.body.contains("Rescan 1 marked field(s)"),
        "{}",
        page.body
    );
    let p = cora
        .post(
            &format!("/jobs/{job}/rescan"),
            &[("csrf", &csrf), ("on", "same_microscope")],
        )
        .await;
    assert_eq!(p.status, StatusCode::SEE_OTHER, "{}", p.body);
    let follow_up = p.location.unwrap();
    let rescan = cora.get(&follow_up).await;
    assert!(
        rescan.body.contains("A rescan of fields of"),
        "{}",
        rescan.body
    );
    let page = cora.get(&format!("/jobs/{job}")).await;
    assert!(
        page.body.contains(r#"data-role="rescan-link""#),
        "{}",
        page.body
    );
    assert!(
        page.body.contains(r#"data-review="rescan_requested""#),
        "{}",
        page.body
    );
}

#[tokio::test]
async fn the_coordinator_sees_time_review_and_submitter_and_no_invented_figures() {
    let t = start("web-coordinator").await;
    let m = t.microscope("m1", "100x-oil").await;
    let done = t.submit(&spec(2, 1)).await;
    let lease = t.claim(&m).await.unwrap();
    for site in 0..2 {
        assert!(t.upload_site(&m, &lease, site).await.status.is_success());
    }
    assert_eq!(
        t.complete(&m, &done, lease.attempt, "succeeded")
            .await
            .status,
        200
    );
    let queued = t.submit(&spec(3, 3)).await;
    let mut cora = Browser::new(&t);
    cora.log_in("cora", PASSWORD).await;
    let list = cora.get("/jobs").await;
    assert!(
        list.body.contains(r#"data-role="submitter""#),
        "{}",
        list.body
    );
    assert!(list.body.contains("took "), "{}", list.body);
    assert!(
        list.body.contains(r#"data-review="unreviewed""#),
        "{}",
        list.body
    );
    // The review filter: nothing is accepted yet.
    let accepted = cora.get("/jobs?review=accepted").await;
    assert!(
        !accepted.body.contains(&done) && !accepted.body.contains(&queued),
        "{}",
        accepted.body
    );
    let unreviewed = cora.get("/jobs?review=unreviewed").await;
    assert!(unreviewed.body.contains(&done) && unreviewed.body.contains(&queued));
    assert_eq!(
        cora.get("/jobs?review=maybe").await.status,
        StatusCode::UNPROCESSABLE_ENTITY
    );
    // A queued job's page invents no scan time and no stack count.
    let page = cora.get(&format!("/jobs/{queued}")).await;
    assert!(!page.body.contains("0.0 s"), "{}", page.body);
    assert!(!page.body.contains(" of 0 stacks"), "{}", page.body);
    assert!(page.body.contains("No stacks yet"), "{}", page.body);
    // The form: the pace of the fleet's stored stacks, the area from their field of view (the
    // test's stacks carry none), the queue ahead.
    let form = cora.get("/jobs/new").await;
    assert!(
        form.body.contains("at the fleet's recent pace"),
        "{}",
        form.body
    );
    assert!(
        form.body.contains(r#"data-role="queue-position">1<"#),
        "{}",
        form.body
    );
}

/// A coordinator of two clinics chooses where a scan goes, sees each scan's clinic and switches
/// between them; a coordinator of one sees none of this, and never the other clinic's scan.
#[tokio::test]
async fn a_coordinator_of_two_clinics_picks_one_and_switches_between_them() {
    let t = start("web-two-clinics").await;
    let r = t
        .post(
            Some(&t.admin),
            "/clinics",
            &serde_json::json!({"name": "north"}),
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    let r = t
        .put(
            Some(&t.admin),
            "/users/cora/roles/north",
            &serde_json::json!({"role": "coordinator"}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(r.body["clinics"].as_array().unwrap().len(), 2, "{}", r.body);
    let mut b = Browser::new(&t);
    b.log_in("cora", PASSWORD).await;
    let form = b.get("/jobs/new").await;
    assert!(
        form.body.contains(r#"<select id="clinic" name="clinic""#),
        "{}",
        form.body
    );
    // Not choosing is refused beside the field, with the choice named.
    let csrf = b.csrf().await;
    let mut fields = submission(&csrf, "two-clinics-1", "NORTH-1");
    let refused = b.post("/jobs/new", &fields).await;
    assert_eq!(refused.status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        refused
            .body
            .contains("name the clinic this scan is for: one of default, north"),
        "{}",
        refused.body
    );
    fields.push(("clinic", "north"));
    let queued = b.post("/jobs/new", &fields).await;
    assert_eq!(queued.status, StatusCode::SEE_OTHER, "{}", queued.body);
    let job = queued
        .location
        .unwrap()
        .trim_start_matches("/jobs/")
        .to_owned();
    assert_eq!(
        t.get(Some(&t.admin), &format!("/jobs/{job}")).await.body["clinic"],
        "north"
    );
    let page = b.get(&format!("/jobs/{job}")).await;
    assert!(
        page.body
            .contains(r#"<span data-role="clinic">north</span>"#),
        "{}",
        page.body
    );
    // Through the API too, a coordinator of two clinics names one.
    let r = t
        .post(
            Some(&t.coordinator),
            "/jobs",
            &serde_json::json!({"spec": spec(1, 1)}),
        )
        .await;
    assert_eq!(r.body["field"], "clinic", "{}", r.body);
    let r = t
        .post(
            Some(&t.coordinator),
            "/jobs",
            &serde_json::json!({"spec": spec(1, 1), "clinic": "default"}),
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    // The queue: a switcher and a clinic column; each clinic's scans alone when switched.
    let queue = b.get("/jobs").await;
    assert!(
        queue.body.contains(r#"id="clinic-filter""#),
        "{}",
        queue.body
    );
    assert!(queue.body.contains("NORTH-1") && queue.body.contains("S-001"));
    let north = b.get("/jobs?clinic=north").await;
    assert!(
        north.body.contains("NORTH-1") && !north.body.contains("S-001"),
        "{}",
        north.body
    );
    // A coordinator of the default clinic only: no switcher, no clinic field, no north scan.
    let mut other = Browser::new(&t);
    let r = t
        .post(
            Some(&t.admin),
            "/users",
            &serde_json::json!({"username": "dora", "password": PASSWORD, "role": "coordinator", "clinic": "default"}),
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    other.log_in("dora", PASSWORD).await;
    let queue = other.get("/jobs").await;
    assert!(!queue.body.contains("clinic-filter") && !queue.body.contains("NORTH-1"));
    assert!(queue.body.contains("S-001"));
    assert!(
        !other
            .get("/jobs/new")
            .await
            .body
            .contains(r#"name="clinic""#)
    );
    assert_eq!(
        other.get(&format!("/jobs/{job}")).await.status,
        StatusCode::NOT_FOUND
    );
}
