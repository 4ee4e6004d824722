//! The web interface in headless Chromium (Debian's chromium and chromium-driver, driven over
//! WebDriver): log in, submit a scan, watch a simulated agent finish it, review its mosaic,
//! histogram and a stack's curves, cancel a scan; and what a reviewer and bad input get.
//! Every page is photographed at 1280 and at 768 px wide (`NN-page-1280.png`, `NN-page-768.png`),
//! and at 768 px nothing on it may scroll sideways. Screenshots land in
//! `$CARGO_TARGET_TMPDIR/screenshots/` (or `$BLOODSCAN_SCREENSHOTS`).
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../e2e/harness.rs"]
mod harness;

use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use bloodscan_server::admin::NewRoles;
use bloodscan_server::auth::ClinicRole;
use bloodscan_server::clock::SystemClock;
use fantoccini::{Client, ClientBuilder, Locator};
use harness::{AgentProcess, Fleet};
use serde_json::{Value, json};

const PASSWORD: &str = "a long password";
const LIMIT: Duration = Duration::from_secs(180);

fn program(env: &str, default: &str) -> PathBuf {
    let path = std::env::var_os(env).map_or_else(|| PathBuf::from(default), PathBuf::from);
    assert!(
        path.exists(),
        "{} is missing: install Debian's chromium and chromium-driver (.ci/run does), or set {env}",
        path.display()
    );
    path
}

fn screenshot_dir() -> PathBuf {
    let dir = std::env::var_os("BLOODSCAN_SCREENSHOTS").map_or_else(
        || PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("screenshots"),
        PathBuf::from,
    );
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A chromedriver process and a headless Chromium session through it.
struct Browser {
    client: Client,
    driver: Child,
    base: String,
}

impl Browser {
    async fn start(base: &str, profile: PathBuf) -> Browser {
        let chromium = program("BLOODSCAN_CHROMIUM", "/usr/bin/chromium");
        let chromedriver = program("BLOODSCAN_CHROMEDRIVER", "/usr/bin/chromedriver");
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let driver = Command::new(chromedriver)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // The flags keep Chromium off the (closed) network and out of any desktop session.
        let caps = json!({
            "goog:chromeOptions": {
                "binary": chromium,
                "args": [
                    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
                    "--window-size=1280,1000",
                    format!("--user-data-dir={}", profile.display()),
                ]
            }
        });
        let Value::Object(caps) = caps else {
            unreachable!()
        };
        let started = Instant::now();
        let client = loop {
            let attempt =
                ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
                    .capabilities(caps.clone())
                    .connect(&format!("http://127.0.0.1:{port}"))
                    .await;
            match attempt {
                Ok(c) => break c,
                Err(e) if started.elapsed() < Duration::from_secs(20) => {
                    let _ = e;
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
                Err(e) => panic!("starting Chromium through chromedriver: {e}"),
            }
        };
        Browser {
            client,
            driver,
            base: base.to_owned(),
        }
    }

    async fn goto(&self, path: &str) {
        self.client
            .goto(&format!("{}{path}", self.base))
            .await
            .unwrap();
    }

    async fn path(&self) -> String {
        self.client.current_url().await.unwrap().path().to_owned()
    }

    async fn text(&self, css: &str) -> String {
        self.client
            .find(Locator::Css(css))
            .await
            .unwrap_or_else(|e| panic!("{css}: {e}"))
            .text()
            .await
            .unwrap()
    }

    async fn count(&self, css: &str) -> usize {
        self.client.find_all(Locator::Css(css)).await.unwrap().len()
    }

    async fn fill(&self, css: &str, value: &str) {
        let e = self.client.find(Locator::Css(css)).await.unwrap();
        e.clear().await.unwrap();
        e.send_keys(value).await.unwrap();
    }

    async fn click(&self, css: &str) {
        self.client
            .find(Locator::Css(css))
            .await
            .unwrap_or_else(|e| panic!("{css}: {e}"))
            .click()
            .await
            .unwrap();
    }

    async fn js(&self, script: &str) -> Value {
        self.client.execute(script, vec![]).await.unwrap()
    }

    /// Waits until `script` returns true.
    async fn until(&self, what: &str, script: &str) {
        let started = Instant::now();
        loop {
            if self.client.execute(script, vec![]).await.ok() == Some(Value::Bool(true)) {
                return;
            }
            assert!(
                started.elapsed() < LIMIT,
                "gave up waiting for {what}; page: {}",
                self.client.source().await.unwrap_or_default()
            );
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    async fn screenshot(&self, name: &str) {
        let png = self.client.screenshot().await.unwrap();
        let path = screenshot_dir().join(name);
        std::fs::write(&path, png).unwrap();
        eprintln!("screenshot: {}", path.display());
    }

    /// Screenshots at 1280 and 768 px wide; at 768 px neither the page nor any table, chart or
    /// panel in it may be wider than the window (a tablet held upright scrolls only down).
    async fn shots(&self, name: &str) {
        self.screenshot(&format!("{name}-1280.png")).await;
        self.client.set_window_size(768, 1000).await.unwrap();
        self.until("the narrow window", "return window.innerWidth <= 800;")
            .await;
        let overflow = self
            .js(r#"
                const doc = document.documentElement;
                const out = [];
                if (doc.scrollWidth > doc.clientWidth + 1) out.push(`page ${doc.scrollWidth} > ${doc.clientWidth}`);
                for (const el of document.querySelectorAll('.table-wrap, figure, .facts, .mosaic, .actions, form')) {
                    if (el.scrollWidth > el.clientWidth + 1) out.push(`${el.tagName} ${el.id || el.className}: ${el.scrollWidth} > ${el.clientWidth}`);
                }
                return out;"#)
            .await;
        assert_eq!(overflow, json!([]), "{name} at 768 px scrolls sideways");
        self.screenshot(&format!("{name}-768.png")).await;
        self.client.set_window_size(1280, 1000).await.unwrap();
        self.until("the wide window", "return window.innerWidth > 1000;")
            .await;
    }

    async fn log_in(&self, user: &str) {
        self.goto("/jobs").await;
        assert_eq!(
            self.path().await,
            "/login",
            "a stranger is sent to the login"
        );
        self.fill("#username", user).await;
        self.fill("#password", PASSWORD).await;
        self.click("form.login button[type=submit]").await;
        self.until("the queue page", "return location.pathname === '/jobs'")
            .await;
    }

    async fn close(mut self) {
        let _ = self.client.close().await;
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

async fn add_user(fleet: &Fleet, name: &str, role: NewRoles<'static>) {
    let accounts = fleet.server.as_ref().unwrap().state.accounts.clone();
    bloodscan_server::admin::add_user(accounts.as_ref(), &SystemClock, name, role, PASSWORD)
        .await
        .unwrap();
}

/// Sets a `<select>` by value (WebDriver's own select needs the option to be clicked).
async fn select(b: &Browser, id: &str, value: &str) {
    let ok = b
        .js(&format!(
            "const s = document.getElementById({id:?}); s.value = {value:?}; return s.value === {value:?};"
        ))
        .await;
    assert_eq!(ok, Value::Bool(true), "{id} has no option {value}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_coordinator_submits_watches_reviews_and_cancels() {
    let fleet = Fleet::start("browser-scan", |_| {}).await;
    add_user(&fleet, "cora", NewRoles::clinic(ClinicRole::Coordinator)).await;
    let _agent = AgentProcess::spawn(&fleet.microscope("scope-1").await);
    // The form offers the objectives the fleet has: wait for the agent to enrol with its own.
    let started = Instant::now();
    while fleet.api("/microscopes").await[0]["capabilities"].is_null() {
        assert!(started.elapsed() < LIMIT, "the agent never enrolled");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let b = Browser::start(&fleet.base, fleet.dir.join("chromium-1")).await;

    b.goto("/jobs").await;
    b.shots("01-login").await;
    b.log_in("cora").await;

    // Submit a 2 × 2 scan whose sample id is markup; keep every image so the site page has them.
    b.goto("/jobs/new").await;
    b.fill("#sample_id", "<b>smear-7</b>").await;
    select(&b, "target", "microscope:scope-1").await;
    b.fill("#columns", "2").await;
    b.fill("#rows", "2").await;
    select(&b, "save_policy", "all").await;
    b.shots("02-submit-form").await;
    b.click("form[action='/jobs/new'] button[type=submit]")
        .await;
    b.until(
        "the job page",
        "return /^\\/jobs\\/[0-9a-f-]{36}$/.test(location.pathname)",
    )
    .await;
    let job_id = b.path().await.trim_start_matches("/jobs/").to_owned();
    // The markup shows as text: no <b> element was made from it.
    assert_eq!(b.text("h1").await, "Scan <b>smear-7</b>");
    assert_eq!(b.count("h1 b").await, 0);

    // Progress arrives live; the page redraws itself when the scan ends.
    b.until(
        "the scan to succeed",
        "const s = document.querySelector('section[data-job-id] [data-role=state]'); return !!s && s.textContent === 'succeeded' && document.querySelectorAll('.mosaic img').length === 4;",
    )
    .await;
    assert_eq!(
        b.text("section[data-job-id] [data-role=count]").await,
        "4 / 4"
    );
    b.until(
        "the mosaic's thumbnails to load",
        "return [...document.querySelectorAll('.mosaic img')].every(i => i.complete && i.naturalWidth > 100);",
    )
    .await;
    // The histogram: a bar per stack position, one count per site.
    assert_eq!(
        b.count("svg[data-chart='sharpest-image-position'] rect.bar")
            .await,
        9
    );
    let total = b
        .js("return [...document.querySelectorAll('rect.bar')].reduce((a, r) => a + Number(r.dataset.value), 0);")
        .await;
    assert_eq!(total, json!(4));
    assert_eq!(b.count("table#sites tbody tr").await, 4);
    assert_eq!(
        b.count(&format!("a[href='/api/v1/jobs/{job_id}/recording.rrd']"))
            .await,
        1
    );
    b.shots("03-review").await;

    // The whole slide: stitched on request, read by OpenSeadragon from the Deep Zoom pyramid,
    // each field outlined and linked to its stack.
    b.click(&format!("a[href='/jobs/{job_id}/slide']")).await;
    b.until(
        "the slide's fields",
        "const s = document.getElementById('slide'); return !!s && s.dataset.ready === 'true' && document.querySelectorAll('#slide a.field').length === 4;",
    )
    .await;
    b.until(
        "the slide's tiles",
        "return performance.getEntriesByType('resource').filter(e => e.name.includes('/slide_files/') && e.responseStatus === 200).length >= 2;",
    )
    .await;
    assert_eq!(
        b.js("return [...document.querySelectorAll('#slide a.field')].map(a => a.getAttribute('href')).sort()[0];")
            .await,
        json!(format!("/jobs/{job_id}/sites/0"))
    );
    // Let the viewer's zoom animation settle before the picture.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    b.shots("03b-slide").await;
    b.goto(&format!("/jobs/{job_id}")).await;

    // One stack's page: the sweep, the second curve, the stack and its fit, and its images.
    b.click(".mosaic a").await;
    b.until(
        "the site page",
        "return !!document.querySelector('svg[data-chart=stack-and-fit]');",
    )
    .await;
    let points = |series: &str| {
        format!("return Number(document.querySelector('g[data-series={series}]').dataset.points);")
    };
    // Every axis of the site's charts names its unit.
    let axes = b
        .js("return [...document.querySelectorAll('svg.chart text.axis')].map(t => t.textContent);")
        .await;
    let axes: Vec<&str> = axes
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a.as_str().unwrap())
        .collect();
    assert!(
        axes.len() >= 4 && axes.iter().all(|a| a.contains('(')),
        "{axes:?}"
    );
    assert!(axes.contains(&"preview JPEG size (bytes)"), "{axes:?}");
    let sweep = b.js(&points("initial-sweep")).await.as_u64().unwrap();
    assert!(sweep >= 10, "{sweep} sweep samples");
    assert!(b.js(&points("second-curve")).await.as_u64().unwrap() >= 5);
    assert_eq!(b.js(&points("final-stack")).await, json!(9));
    assert_eq!(
        b.js("return document.querySelector('g[data-series^=chebyshev-fit] polyline') !== null;")
            .await,
        json!(true)
    );
    b.until(
        "the stack's thumbnails to load",
        "const i = [...document.querySelectorAll('.thumbs img')]; return i.length >= 9 && i.every(x => x.complete && x.naturalWidth > 100);",
    )
    .await;
    assert_eq!(b.count(".thumbs li.focused").await, 1);
    b.shots("04-site").await;
    // A thumbnail opens the full image.
    let href = b
        .js("return document.querySelector('.thumbs li.focused a').getAttribute('href');")
        .await;
    let href = href.as_str().unwrap().to_owned();
    assert!(href.starts_with("/api/v1/blobs/"), "{href}");
    b.goto(&href).await;
    let width = b
        .js("const i = document.querySelector('img'); return i ? i.naturalWidth : 0;")
        .await;
    assert!(width.as_u64().unwrap() >= 800, "full image width {width}");

    // Cancel a second, larger scan from its page.
    b.goto("/jobs/new").await;
    b.fill("#sample_id", "to-cancel").await;
    select(&b, "target", "microscope:scope-1").await;
    b.fill("#columns", "8").await;
    b.fill("#rows", "8").await;
    b.click("form[action='/jobs/new'] button[type=submit]")
        .await;
    b.until(
        "the second job page",
        "return /^\\/jobs\\/[0-9a-f-]{36}$/.test(location.pathname)",
    )
    .await;
    let second = b.path().await.trim_start_matches("/jobs/").to_owned();
    assert_ne!(second, job_id);
    b.click("form[data-role=cancel] button").await;
    b.until(
        "the cancellation",
        "const s = document.querySelector('section[data-job-id] [data-role=state]'); return !!s && s.textContent === 'cancelled';",
    )
    .await;
    assert_eq!(b.count("form[data-role=cancel]").await, 0);
    b.shots("05-cancelled").await;
    let view = fleet.api(&format!("/jobs/{second}")).await;
    assert_eq!(view["state"], "cancelled");

    // The fleet: the microscope online with its focus quality.
    b.goto("/fleet").await;
    assert_eq!(b.text("#fleet tbody tr .badge").await, "online");
    assert_eq!(b.count("#fleet tbody tr svg.spark").await, 4);
    b.shots("06-fleet").await;
    // Its own page holds its charts.
    b.click("#fleet a[href='/fleet/scope-1']").await;
    b.until(
        "the microscope's page",
        "return document.querySelectorAll('svg.chart').length === 4;",
    )
    .await;
    assert_eq!(b.text("h1").await, "Microscope scope-1");
    b.shots("06b-microscope").await;

    // The queue lists both scans.
    b.goto("/jobs").await;
    assert_eq!(b.count("tr[data-job-id]").await, 2);
    b.shots("07-queue").await;
    b.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_explained_double_clicks_submit_once_and_reviewers_only_read() {
    let fleet = Fleet::start("browser-input", |_| {}).await;
    add_user(&fleet, "cora", NewRoles::clinic(ClinicRole::Coordinator)).await;
    add_user(&fleet, "rene", NewRoles::clinic(ClinicRole::Reviewer)).await;
    let b = Browser::start(&fleet.base, fleet.dir.join("chromium-2")).await;

    // A wrong password says so on the page.
    b.goto("/login").await;
    b.fill("#username", "cora").await;
    b.fill("#password", "not the password").await;
    b.click("form.login button[type=submit]").await;
    b.until(
        "the login error",
        "return !!document.getElementById('login-error');",
    )
    .await;
    assert!(
        b.text("#login-error")
            .await
            .contains("wrong user name or password")
    );

    b.log_in("cora").await;
    b.goto("/jobs/new").await;
    b.fill("#sample_id", "S-9").await;
    b.fill("#columns", "0").await;
    b.fill("#dz_um", "0.33").await;
    b.fill("#priority", "high").await;
    b.click("form[action='/jobs/new'] button[type=submit]")
        .await;
    b.until(
        "the messages",
        "return !!document.getElementById('dz_um-error');",
    )
    .await;
    assert!(b.text("#dz_um-error").await.contains("0.05 µm"));
    assert!(b.text("#priority-error").await.contains("`high`"));
    // Every field's error at once, the grid's too.
    assert!(b.text("#columns-error").await.contains("1–100"));
    // The bad field is marked and its message is tied to it for screen readers.
    let by = b
        .js("return document.getElementById('dz_um').getAttribute('aria-describedby');")
        .await;
    assert!(by.as_str().unwrap().contains("dz_um-error"));
    b.shots("08-validation").await;
    // Fixing two leaves the grid's message alone (waiting for the new page: the old one has it).
    b.fill("#dz_um", "0.5").await;
    b.fill("#priority", "0").await;
    b.click("form[action='/jobs/new'] button[type=submit]")
        .await;
    b.until(
        "the grid message alone",
        "return !document.getElementById('dz_um-error') && !!document.getElementById('columns-error');",
    )
    .await;
    assert!(b.text("#columns-error").await.contains("1–100"));

    // A double click queues one scan.
    b.fill("#columns", "2").await;
    b.js("const btn = document.querySelector(\"form[action='/jobs/new'] button[type=submit]\"); btn.click(); btn.click(); return true;")
        .await;
    b.until(
        "the job page",
        "return /^\\/jobs\\/[0-9a-f-]{36}$/.test(location.pathname)",
    )
    .await;
    let jobs = fleet.api("/jobs").await;
    let made: Vec<&Value> = jobs
        .as_array()
        .unwrap()
        .iter()
        .filter(|j| j["spec"]["sample_id"] == "S-9")
        .collect();
    assert_eq!(made.len(), 1, "{jobs}");
    let job = made[0]["id"].as_str().unwrap().to_owned();

    // Log out; a reviewer sees the queue but cannot submit or cancel.
    b.click("form.logout button").await;
    b.until("the login page", "return location.pathname === '/login';")
        .await;
    b.log_in("rene").await;
    assert_eq!(b.count("a[href='/jobs/new']").await, 0);
    assert_eq!(b.count("form[data-role=cancel]").await, 0);
    b.goto(&format!("/jobs/{job}")).await;
    assert_eq!(b.count("form[data-role=cancel]").await, 0);
    b.goto("/jobs/new").await;
    assert!(b.text("main").await.contains("this needs a coordinator"));
    b.shots("09-reviewer-forbidden").await;
    assert_eq!(fleet.api(&format!("/jobs/{job}")).await["state"], "queued");
    b.close().await;
}

/// The whole review loop in Chromium: a reviewer opens fields from the slide and marks two, a
/// coordinator asks for their rescan, the follow-up runs on the simulated agent, the slide shows
/// the new fields, and the scan is accepted; screenshots at 1280 and 768 px.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reviewer_marks_fields_a_rescan_replaces_them_and_the_scan_is_accepted() {
    let fleet = Fleet::start("browser-review", |_| {}).await;
    add_user(&fleet, "rita", NewRoles::clinic(ClinicRole::Reviewer)).await;
    add_user(&fleet, "cora", NewRoles::clinic(ClinicRole::Coordinator)).await;
    let _agent = AgentProcess::spawn(&fleet.microscope("scope-1").await);
    let job = fleet.submit(3, 1).await;
    fleet
        .wait_for(&job, LIMIT, |v| v["state"] == "succeeded")
        .await;
    let b = Browser::start(&fleet.base, fleet.dir.join("chromium-review")).await;
    b.log_in("rita").await;

    // The slide: outlines, site numbers, a µm scale bar, the overview beside the image.
    b.goto(&format!("/jobs/{job}/slide")).await;
    b.until(
        "the slide's fields",
        "const s = document.getElementById('slide'); return !!s && s.dataset.ready === 'true' && document.querySelectorAll('#slide a.field').length === 3;",
    )
    .await;
    b.until(
        "the scale bar",
        "const bar = document.querySelector('[data-role=scale-bar]'); return !!bar && !bar.hidden && / (µm|mm)$/.test(bar.textContent);",
    )
    .await;
    assert_eq!(
        b.js("return [...document.querySelectorAll('#slide .site-number')].map(s => s.textContent).sort().join(',');")
            .await,
        json!("0,1,2")
    );
    // The overview never covers the image.
    let covers = b
        .js("const o = document.getElementById('slide-overview').getBoundingClientRect(), s = document.getElementById('slide').getBoundingClientRect(); return !(o.right <= s.left || o.left >= s.right || o.bottom <= s.top || o.top >= s.bottom);")
        .await;
    assert_eq!(covers, json!(false), "the overview covers the slide");
    // Zoom in, toggle the outlines, come home, step between fields with the keyboard.
    let zoom =
        "return window.__zoom = document.querySelector('[data-role=scale-bar]').style.width;";
    let before = b.js(zoom).await;
    b.click("button[data-zoom=in]").await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert_ne!(b.js(zoom).await, before, "zooming in changes the scale bar");
    b.click("input[data-toggle=outlines]").await;
    assert_eq!(
        b.js("return document.getElementById('slide').classList.contains('hide-outlines');")
            .await,
        json!(true)
    );
    b.click("input[data-toggle=outlines]").await;
    b.click("button[data-zoom=home]").await;
    b.js("document.getElementById('slide').focus(); document.getElementById('slide').dispatchEvent(new KeyboardEvent('keydown', {key: 'ArrowRight', bubbles: true}));")
        .await;
    b.until(
        "a field chosen by key",
        "return document.querySelectorAll('#slide a.field.current').length === 1;",
    )
    .await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    b.shots("10-slide-controls").await;

    // Field 0's link on the slide opens its stack, where the reviewer marks it out of focus.
    let href = b
        .js("return document.querySelector('#slide a.field[data-site=\"0\"]').getAttribute('href');")
        .await;
    assert_eq!(href, json!(format!("/jobs/{job}/sites/0")));
    b.goto(href.as_str().unwrap()).await;
    b.click("input[name=mark][value=out_of_focus]").await;
    b.fill("form.mark-form input[name=note]", "blurred rim")
        .await;
    b.shots("11-mark-form").await;
    b.click("form.mark-form button[type=submit]").await;
    b.until(
        "the mark saved",
        "return location.pathname.endsWith('/sites/0') && !!document.querySelector('#mark [data-mark=out_of_focus]');",
    )
    .await;
    // The arrow key goes on to the next sites; field 2 gets an artefact.
    for site in [1, 2] {
        b.js("document.body.dispatchEvent(new KeyboardEvent('keydown', {key: 'ArrowRight', bubbles: true}));")
            .await;
        b.until(
            "the next site",
            &format!("return location.pathname.endsWith('/sites/{site}');"),
        )
        .await;
    }
    b.click("input[name=mark][value=artefact]").await;
    b.click("form.mark-form button[type=submit]").await;
    b.until(
        "the second mark",
        "return !!document.querySelector('#mark [data-mark=artefact]');",
    )
    .await;
    // The scan's page shows the marks and that it is in review; a reviewer has no rescan button.
    b.goto(&format!("/jobs/{job}")).await;
    assert_eq!(b.count("table#sites [data-mark]").await, 2);
    assert_eq!(b.text("#review [data-review]").await, "in review");
    assert_eq!(b.count("form[data-role=rescan]").await, 0);
    b.shots("12-review-marked").await;

    // The coordinator asks for the rescan of the two marked fields.
    b.click("form.logout button").await;
    b.until("the log-out", "return location.pathname === '/login'")
        .await;
    b.log_in("cora").await;
    b.goto(&format!("/jobs/{job}")).await;
    assert_eq!(
        b.text("form[data-role=rescan] button").await,
        "Rescan 2 marked field(s)"
    );
    b.click("form[data-role=rescan] button").await;
    b.until(
        "the follow-up's page",
        &format!("return /^\\/jobs\\/[0-9a-f-]{{36}}$/.test(location.pathname) && !location.pathname.endsWith('{job}');"),
    )
    .await;
    let follow_up = b.path().await.trim_start_matches("/jobs/").to_owned();
    b.until(
        "the rescan to run on the agent",
        "const s = document.querySelector('section[data-job-id] [data-role=state]'); return !!s && s.textContent === 'succeeded';",
    )
    .await;
    assert_eq!(b.count("table#sites tbody tr").await, 2);
    b.shots("13-rescan").await;

    // The original's slide: fields 0 and 2 are the rescan's now.
    b.goto(&format!("/jobs/{job}/slide")).await;
    b.until(
        "the slide with the new fields",
        &format!("const a = [...document.querySelectorAll('#slide a.field')].map(x => x.getAttribute('href')); return a.length === 3 && a.filter(h => h.startsWith('/jobs/{follow_up}/')).length === 2;"),
    )
    .await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    b.shots("14-slide-rescanned").await;

    // Accepted, with a comment. The scan's mosaic is the registered slide now, each field
    // linked to its newest version.
    b.goto(&format!("/jobs/{job}")).await;
    b.until(
        "the registered mosaic",
        "const i = document.querySelector('.mosaic.registered img.slide-preview'); return !!i && i.complete && i.naturalWidth > 100;",
    )
    .await;
    assert_eq!(
        b.js(&format!("return [...document.querySelectorAll('.mosaic.registered a')].filter(a => a.getAttribute('href').startsWith('/jobs/{follow_up}/')).length;"))
            .await,
        json!(2)
    );
    assert_eq!(b.count("table#sites .muted[title^='This field']").await, 2);
    // Both marked fields have their newer version: nothing is left to rescan.
    assert_eq!(b.count("form[data-role=rescan]").await, 0);
    select(&b, "review-status", "accepted").await;
    b.fill(
        "form.review-form input[name=comment]",
        "rescanned fields sharp",
    )
    .await;
    b.click("form.review-form button[type=submit]").await;
    b.until(
        "the accepted review",
        "const r = document.querySelector('#review [data-review]'); return !!r && r.dataset.review === 'accepted';",
    )
    .await;
    assert_eq!(
        b.text("[data-role=review-comment]").await,
        "rescanned fields sharp"
    );
    b.shots("15-accepted").await;
    let review = fleet.api(&format!("/jobs/{job}/review")).await;
    assert_eq!(review["status"], "accepted", "{review}");
    // The queue filters by review status.
    b.goto("/jobs?review=accepted").await;
    assert_eq!(b.count("tr[data-job-id]").await, 1);
    b.shots("16-queue-accepted").await;
    b.close().await;
}

/// Two clinics in Chromium: the programme's fleet groups every clinic's microscopes with their
/// figures and shows no sample; a central reviewer of both switches the queue between them and
/// finds each clinic's scans alone; screenshots at 1280 and 768 px.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_programme_sees_every_clinic_and_a_central_reviewer_switches_between_them() {
    let fleet = Fleet::start("browser-clinics", |_| {}).await;
    let _agent = AgentProcess::spawn(&fleet.microscope("scope-1").await);
    let job = fleet.submit(1, 1).await;
    fleet
        .wait_for(&job, LIMIT, |v| v["state"] == "succeeded")
        .await;
    // A second clinic with a microscope of its own, the programme, and a reviewer of both.
    let accounts = fleet.server.as_ref().unwrap().state.accounts.clone();
    let accounts = accounts.as_ref();
    bloodscan_server::admin::add_clinic(accounts, &SystemClock, "north")
        .await
        .unwrap();
    bloodscan_server::admin::add_microscope(accounts, &SystemClock, "north-1", Some("north"))
        .await
        .unwrap();
    add_user(
        &fleet,
        "pat",
        NewRoles::global(bloodscan_server::auth::GlobalRole::Programme),
    )
    .await;
    let both = NewRoles {
        clinic: Some("default"),
        role: Some(ClinicRole::Reviewer),
        global: None,
    };
    bloodscan_server::admin::add_user(accounts, &SystemClock, "wanjiru", both, PASSWORD)
        .await
        .unwrap();
    bloodscan_server::admin::set_clinic_role(
        accounts,
        "wanjiru",
        "north",
        Some(ClinicRole::Reviewer),
    )
    .await
    .unwrap();

    let b = Browser::start(&fleet.base, fleet.dir.join("chromium-clinics")).await;
    b.log_in("pat").await;
    // The queue has nothing for the programme, and says where to look.
    assert_eq!(b.count("[data-role=no-clinic]").await, 1);
    assert_eq!(b.count("table.cards tbody tr").await, 0);
    b.goto("/fleet").await;
    assert_eq!(b.count("#clinics tbody tr[data-clinic]").await, 2);
    assert_eq!(
        b.text("#clinics tr[data-clinic=default] td[data-label=Microscopes]")
            .await,
        "1"
    );
    assert_eq!(b.count("#fleet tbody tr[data-microscope]").await, 2);
    let main = b.text("main").await;
    assert!(
        !main.contains("E2E"),
        "the programme sees a sample id: {main}"
    );
    b.shots("clinics-01-programme-fleet").await;
    // Its clinic's link filters the table to it.
    b.click("#clinics tr[data-clinic=north] a").await;
    b.until(
        "north's microscopes alone",
        "return document.querySelectorAll('#fleet tbody tr[data-microscope]').length === 1 && !!document.querySelector('tr[data-microscope=\"north-1\"]');",
    )
    .await;
    b.click("form.logout button").await;
    b.until("the login page", "return location.pathname === '/login';")
        .await;

    // The central reviewer: both clinics' scans, a switcher, a clinic column.
    b.log_in("wanjiru").await;
    assert_eq!(b.count("#clinic-filter").await, 1);
    assert_eq!(b.count(&format!("tr[data-job-id='{job}']")).await, 1);
    select(&b, "clinic-filter", "north").await;
    b.js("document.getElementById('clinic-filter').form.submit(); return true;")
        .await;
    b.until(
        "north's queue",
        "return location.search === '?state=&review=&clinic=north' || location.search.includes('clinic=north');",
    )
    .await;
    assert_eq!(b.count(&format!("tr[data-job-id='{job}']")).await, 0);
    b.shots("clinics-02-reviewer-north").await;
    b.goto(&format!("/jobs/{job}")).await;
    assert_eq!(b.text("[data-role=clinic]").await, "default");
    b.close().await;
}
