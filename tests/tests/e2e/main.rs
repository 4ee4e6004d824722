//! End to end: the real server and real agent processes on the simulator over loopback HTTP.
//! Every test ends with the checker, and the only passing result is "every stack stored once".
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

mod harness;
mod replicas;
mod stitch;
mod tls;

use std::time::Duration;

use harness::{AgentProcess, DoubleProcess, Fleet, Verdict, set_backend};

#[path = "../../slide/check.rs"]
mod slide_check;
use serde_json::json;

/// focused:1 keeps the focused image and one either side.
const IMAGES: usize = 3;
const LIMIT: Duration = Duration::from_secs(180);

fn succeeded(v: &serde_json::Value) -> bool {
    v["state"] == "succeeded"
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn several_agents_finish_several_jobs_with_every_stack_stored_once() {
    let fleet = Fleet::start("several", |_| {}).await;
    let jobs = [
        fleet.submit(2, 2).await,
        fleet.submit(2, 2).await,
        fleet.submit(3, 1).await,
    ];
    let mut agents = Vec::new();
    for name in ["a", "b"] {
        agents.push(AgentProcess::spawn(&fleet.microscope(name).await));
    }
    for (job, sites) in jobs.iter().zip([4, 4, 3]) {
        fleet.wait_for(job, LIMIT, succeeded).await;
        assert_eq!(
            fleet.check(job, sites, IMAGES).await,
            Verdict::all_once(sites)
        );
    }
    for job in &jobs {
        let view = fleet.api(&format!("/jobs/{job}")).await;
        assert!(
            view["microscope"] == "a" || view["microscope"] == "b",
            "{view}"
        );
    }
    drop(agents);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_killed_mid_scan_resumes_without_duplicates_or_gaps() {
    let fleet = Fleet::start("kill9", |_| {}).await;
    let job = fleet.submit(4, 3).await;
    let config = fleet.microscope("m").await;
    let mut agent = AgentProcess::spawn(&config);
    fleet
        .wait_for(&job, LIMIT, |v| v["sites_done"].as_u64().unwrap() >= 3)
        .await;
    agent.kill9();
    let before = fleet.api(&format!("/jobs/{job}")).await["sites_done"]
        .as_u64()
        .unwrap();
    assert!(before < 12, "killed too late to test a resume");
    let agent = AgentProcess::spawn(&config);
    let view = fleet.wait_for(&job, LIMIT, succeeded).await;
    assert_eq!(fleet.check(&job, 12, IMAGES).await, Verdict::all_once(12));
    assert!(view["attempt"].as_u64().unwrap() >= 2, "{view}");
    assert!(
        agent.log().contains("resuming from the spool"),
        "{}",
        agent.log()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_agent_spools_through_a_server_outage_and_catches_up() {
    let mut fleet = Fleet::start("outage", |_| {}).await;
    let job = fleet.submit(3, 3).await;
    let agent = AgentProcess::spawn(&fleet.microscope("m").await);
    fleet
        .wait_for(&job, LIMIT, |v| v["sites_done"].as_u64().unwrap() >= 1)
        .await;
    let stored_before = fleet.api(&format!("/jobs/{job}")).await["sites_done"]
        .as_u64()
        .unwrap();
    fleet.stop_server().await;
    // The agent scans on with the server gone: sites it finishes wait in its spool (it removes
    // a site only once the server acknowledges it). Real seconds: the agent is a real process
    // with a real clock; the lease (60 s) outlives the outage.
    let spool = agent.config.parent().unwrap().join("spool").join(&job);
    let spooled = || {
        std::fs::read_dir(&spool)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with("site-"))
            .count()
    };
    let deadline = std::time::Instant::now() + Duration::from_secs(90);
    while spooled() < 2 {
        assert!(
            std::time::Instant::now() < deadline,
            "the agent spooled {} site(s) in 90 s with the server down ({stored_before} stored before)",
            spooled()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    fleet.restart_server().await;
    fleet.wait_for(&job, LIMIT, succeeded).await;
    assert_eq!(fleet.check(&job, 9, IMAGES).await, Verdict::all_once(9));
    assert_eq!(
        spooled(),
        0,
        "the spool is empty once every site is acknowledged"
    );
    drop(agent);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_job_stops_its_agent_which_takes_the_next() {
    let fleet = Fleet::start("cancel", |_| {}).await;
    let doomed = fleet.submit(5, 5).await;
    let agent = AgentProcess::spawn(&fleet.microscope("m").await);
    fleet
        .wait_for(&doomed, LIMIT, |v| v["sites_done"].as_u64().unwrap() >= 1)
        .await;
    assert_eq!(
        fleet
            .post(&format!("/jobs/{doomed}/cancel"), json!({"reason": "test"}))
            .await,
        200
    );
    let next = fleet.submit(1, 2).await;
    fleet.wait_for(&next, LIMIT, succeeded).await;
    let view = fleet.api(&format!("/jobs/{doomed}")).await;
    assert_eq!(view["state"], "cancelled");
    assert!(
        view["sites_done"].as_u64().unwrap() < 25,
        "it kept scanning: {view}"
    );
    assert_eq!(fleet.check(&next, 2, IMAGES).await, Verdict::all_once(2));
    assert!(
        agent.log().contains("cancelled by a coordinator"),
        "{}",
        agent.log()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lease_taken_over_fences_the_first_agent() {
    let fleet = Fleet::start("takeover", |c| c.queue.lease_ms = 2_000).await;
    let job = fleet.submit(3, 2).await;
    let first = AgentProcess::spawn(&fleet.microscope("first").await);
    fleet
        .wait_for(&job, LIMIT, |v| v["sites_done"].as_u64().unwrap() >= 1)
        .await;
    // Freeze the first agent past its lease; the second takes the job over.
    first.signal("-STOP");
    let second = AgentProcess::spawn(&fleet.microscope("second").await);
    fleet
        .wait_for(&job, LIMIT, |v| v["microscope"] == "second")
        .await;
    first.signal("-CONT");
    fleet.wait_for(&job, LIMIT, succeeded).await;
    assert_eq!(fleet.check(&job, 6, IMAGES).await, Verdict::all_once(6));
    let events = fleet.api(&format!("/jobs/{job}/events")).await;
    let kinds: Vec<&str> = events
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["kind"].as_str().unwrap())
        .collect();
    assert!(kinds.contains(&"lease_expired"), "{kinds:?}");
    drop(second);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revoked_microscope_stops_and_its_job_goes_elsewhere() {
    let fleet = Fleet::start("revoke", |_| {}).await;
    let job = fleet.submit(3, 2).await;
    let mut revoked = AgentProcess::spawn(&fleet.microscope("bad").await);
    fleet
        .wait_for(&job, LIMIT, |v| v["sites_done"].as_u64().unwrap() >= 1)
        .await;
    assert_eq!(fleet.post("/microscopes/bad/revoke", json!({})).await, 204);
    let status = tokio::task::spawn_blocking(move || revoked.child.wait().unwrap())
        .await
        .unwrap();
    assert!(!status.success(), "a revoked agent exits with an error");
    let _good = AgentProcess::spawn(&fleet.microscope("good").await);
    let view = fleet.wait_for(&job, LIMIT, succeeded).await;
    assert_eq!(view["microscope"], "good");
    assert_eq!(fleet.check(&job, 6, IMAGES).await, Verdict::all_once(6));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_stops_after_the_current_site_and_a_restart_finishes_the_job() {
    let fleet = Fleet::start("sigterm", |_| {}).await;
    let job = fleet.submit(4, 2).await;
    let config = fleet.microscope("m").await;
    let mut agent = AgentProcess::spawn(&config);
    fleet
        .wait_for(&job, LIMIT, |v| v["sites_done"].as_u64().unwrap() >= 1)
        .await;
    agent.signal("-TERM");
    let status = tokio::task::spawn_blocking(move || {
        let status = agent.child.wait().unwrap();
        (status, agent)
    })
    .await
    .unwrap();
    let (status, agent) = status;
    assert!(status.success(), "SIGTERM is a clean stop: {}", agent.log());
    assert!(agent.log().contains("stopping after the current site"));
    // Nothing half written: the saved state is whole and no site is mid-write.
    let spool = config.parent().unwrap().join("spool").join(&job);
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(spool.join("job.json")).unwrap()).unwrap();
    assert!(!state["spooled_sites"].as_array().unwrap().is_empty());
    for entry in std::fs::read_dir(&spool).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        assert!(!name.starts_with(".tmp-"), "{name} left half written");
    }
    assert_eq!(fleet.api(&format!("/jobs/{job}")).await["state"], "running");
    let _again = AgentProcess::spawn(&config);
    fleet.wait_for(&job, LIMIT, succeeded).await;
    assert_eq!(fleet.check(&job, 8, IMAGES).await, Verdict::all_once(8));
}

/// Every site of `job` stored exactly once (a stack without a centred image keeps fewer images).
async fn stored_once(fleet: &Fleet, job: &str, sites: u32) {
    let v = fleet.check(job, sites, IMAGES).await;
    assert_eq!(
        (v.once, v.missing, v.duplicated),
        (sites, vec![], vec![]),
        "{job}"
    );
}

/// Stacks of `job` whose sharpest image is in the central three of nine.
async fn centred(fleet: &Fleet, job: &str) -> usize {
    let stacks = fleet.api(&format!("/jobs/{job}/stacks")).await;
    stacks
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| {
            s["sharpest_index"]
                .as_u64()
                .is_some_and(|i| (3..=5).contains(&i))
        })
        .count()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_on_a_sangaboard_double_scans_through_the_tty() {
    let fleet = Fleet::start("sangaboard", |_| {}).await;
    let double = DoubleProcess::spawn(
        &[
            "serve-sangaboard",
            "--speed",
            "2",
            "--camera-listen",
            "127.0.0.1:0",
        ],
        2,
    );
    assert!(double.lines[0].starts_with("/dev/"), "{:?}", double.lines);
    let config = fleet.microscope("board").await;
    set_backend(&config, &double.sangaboard_backend());
    let job = fleet.submit(2, 2).await;
    let agent = AgentProcess::spawn(&config);
    fleet.wait_for(&job, LIMIT, succeeded).await;
    stored_once(&fleet, &job, 4).await;
    // Outcomes are compared with the direct simulator in sim/tests/devices.rs, where the
    // real-time tests take turns; here other tests share the CPU.
    assert!(centred(&fleet, &job).await >= 2, "{}", agent.log());
    assert!(
        agent.log().contains("Sangaboard connected"),
        "{}",
        agent.log()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_on_an_openflexure_v2_double_scans_over_http() {
    let fleet = Fleet::start("openflexure", |_| {}).await;
    let double = DoubleProcess::spawn(
        &[
            "serve-openflexure",
            "--api",
            "v2",
            "--listen",
            "127.0.0.1:0",
            "--speed",
            "2",
        ],
        1,
    );
    let config = fleet.microscope("of").await;
    set_backend(
        &config,
        &format!("kind = \"openflexure\"\nurl = \"{}\"\n", double.lines[0]),
    );
    let job = fleet.submit(2, 1).await;
    let agent = AgentProcess::spawn(&config);
    fleet.wait_for(&job, LIMIT, succeeded).await;
    stored_once(&fleet, &job, 2).await;
    assert!(centred(&fleet, &job).await >= 1, "{}", agent.log());
    assert!(agent.log().contains("api=v2"), "{}", agent.log());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_board_that_hangs_up_mid_move_fails_the_job_with_the_reason() {
    let fleet = Fleet::start("hangup", |_| {}).await;
    let double = DoubleProcess::spawn(
        &[
            "serve-sangaboard",
            "--speed",
            "2",
            "--fault",
            "hang-up-mid-move",
            "--camera-listen",
            "127.0.0.1:0",
        ],
        2,
    );
    let config = fleet.microscope("flaky").await;
    set_backend(&config, &double.sangaboard_backend());
    let job = fleet.submit(2, 1).await;
    let agent = AgentProcess::spawn(&config);
    let view = fleet
        .wait_for(&job, LIMIT, |v| v["state"] == "failed")
        .await;
    let reason = view.to_string();
    assert!(reason.contains("disconnected"), "{reason}\n{}", agent.log());
    // The site that was under way is stored as failed, with the error.
    let stacks = fleet.api(&format!("/jobs/{job}/stacks")).await;
    let stacks = stacks.as_array().unwrap();
    assert!(!stacks.is_empty(), "{view}");
    assert!(
        stacks.iter().all(|s| s["outcome"] == "failed"),
        "{stacks:?}"
    );
}

/// Blob uploads the server answered with a 4xx, from its own `/metrics`.
async fn refused_blob_puts(fleet: &Fleet) -> u64 {
    let text = fleet
        .http
        .get(format!("{}/metrics", fleet.base))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    text.lines()
        .filter(|l| {
            l.starts_with("bloodscan_http_request_duration_seconds_count")
                && l.contains("blobs")
                && l.contains("status=\"4xx\"")
        })
        .filter_map(|l| l.rsplit(' ').next()?.parse::<u64>().ok())
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_the_server_refuses_fails_the_attempt_instead_of_spinning() {
    // A camera larger than the server allows: every image is refused (422), for good.
    let fleet = Fleet::start("refused", |c| {
        c.image_limits = bloodscan_server::jpeg::ImageLimits {
            max_width: 64,
            max_height: 64,
        };
        c.queue.max_attempts = 2;
    })
    .await;
    let config = fleet.microscope("big-camera").await;
    let started = std::time::Instant::now();
    let job = fleet.submit(1, 1).await;
    let agent = AgentProcess::spawn(&config);
    let view = fleet
        .wait_for(&job, LIMIT, |v| v["state"] == "failed")
        .await;
    let elapsed_s = started.elapsed().as_secs_f64();
    let refused = refused_blob_puts(&fleet).await;
    eprintln!(
        "refused blob uploads: {refused} in {elapsed_s:.1} s ({:.2}/s)",
        refused as f64 / elapsed_s
    );
    let events = fleet.api(&format!("/jobs/{job}/events")).await.to_string();
    assert!(
        events.contains("the server refused site 0") && events.contains("422"),
        "{view}\n{events}\n{}",
        agent.log()
    );
    // One refusal per attempt, not one per retry: the site is set aside, not sent again.
    assert_eq!(refused, 2, "{}", agent.log());
    let kept = config
        .parent()
        .unwrap()
        .join("spool")
        .join(".refused")
        .join(&job)
        .join("site-000000");
    let why = std::fs::read_to_string(kept.join("refused.txt")).unwrap();
    assert!(why.contains("too large") || why.contains("422"), "{why}");
}

/// Waits up to `limit` for a process to exit; its status, or `None` if it is still running.
fn exited_within(agent: &mut AgentProcess, limit: Duration) -> Option<std::process::ExitStatus> {
    let started = std::time::Instant::now();
    while started.elapsed() < limit {
        if let Some(status) = agent.child.try_wait().unwrap() {
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_ends_every_wait_within_five_seconds() {
    // Enrolment against a server that is not there.
    let fleet = Fleet::start("sigterm-waits", |_| {}).await;
    let config = fleet.microscope("m").await;
    let nowhere = fleet.dir.join("nowhere.toml");
    std::fs::write(
        &nowhere,
        format!(
            "server = \"http://127.0.0.1:9\"\nstate_dir = \"{}\"\nenrolment_code = \"bse_x\"\n[backend]\nkind = \"sim\"\n",
            fleet.dir.join("nowhere").display()
        ),
    )
    .unwrap();
    let mut enrolling = AgentProcess::spawn(&nowhere);
    tokio::time::sleep(Duration::from_secs(2)).await;
    enrolling.signal("-TERM");
    let status =
        tokio::task::block_in_place(|| exited_within(&mut enrolling, Duration::from_secs(5)));
    assert!(
        status.is_some_and(|s| s.success()),
        "still enrolling 5 s after SIGTERM: {}",
        enrolling.log()
    );

    // Uploads pending while the server is down: the scan is over, the uploader waits.
    let mut fleet = fleet;
    let job = fleet.submit(2, 1).await;
    let mut agent = AgentProcess::spawn(&config);
    fleet
        .wait_for(&job, LIMIT, |v| v["sites_done"].as_u64().unwrap() >= 1)
        .await;
    fleet.stop_server().await;
    let started = std::time::Instant::now();
    while !agent.log().contains("scan ended") {
        assert!(started.elapsed() < LIMIT, "{}", agent.log());
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    agent.signal("-TERM");
    let status = tokio::task::block_in_place(|| exited_within(&mut agent, Duration::from_secs(5)));
    assert!(
        status.is_some_and(|s| s.success()),
        "still waiting on uploads 5 s after SIGTERM: {}",
        agent.log()
    );
    // What was not uploaded is still spooled, and a restart delivers it.
    fleet.restart_server().await;
    let _again = AgentProcess::spawn(&config);
    fleet.wait_for(&job, LIMIT, succeeded).await;
    assert_eq!(fleet.check(&job, 2, IMAGES).await, Verdict::all_once(2));
}

/// The review loop with a real agent: two fields marked, a rescan of exactly them, scanned by
/// the agent as a site list, and the slide of the original showing the newer fields.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rescan_of_marked_fields_is_scanned_as_a_site_list_and_replaces_them() {
    let fleet = Fleet::start("rescan", |_| {}).await;
    let job = fleet.submit(3, 1).await;
    let _agent = AgentProcess::spawn(&fleet.microscope("a").await);
    fleet.wait_for(&job, LIMIT, succeeded).await;
    let send = |method: reqwest::Method, path: String, body: serde_json::Value| {
        let request = fleet
            .http
            .request(method, format!("{}/api/v1{path}", fleet.base))
            .bearer_auth(&fleet.token)
            .json(&body);
        async move {
            let r = request.send().await.unwrap();
            (
                r.status().as_u16(),
                r.json::<serde_json::Value>().await.unwrap(),
            )
        }
    };
    for site in [0, 2] {
        let (status, body) = send(
            reqwest::Method::PUT,
            format!("/jobs/{job}/stacks/{site}/mark"),
            serde_json::json!({"mark": "out_of_focus", "note": "blurred"}),
        )
        .await;
        assert_eq!(status, 200, "{body}");
    }
    let (status, rescan) = send(
        reqwest::Method::POST,
        format!("/jobs/{job}/rescan"),
        serde_json::json!({}),
    )
    .await;
    assert_eq!(status, 201, "{rescan}");
    assert_eq!(
        rescan["spec"]["sites"],
        serde_json::json!([0, 2]),
        "{rescan}"
    );
    assert_eq!(rescan["spec"]["target"]["microscope"], "a", "{rescan}");
    let follow_up = rescan["id"].as_str().unwrap().to_owned();
    fleet.wait_for(&follow_up, LIMIT, succeeded).await;
    let stacks = fleet.api(&format!("/jobs/{follow_up}/stacks")).await;
    let sites: Vec<u64> = stacks
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["site_index"].as_u64().unwrap())
        .collect();
    assert_eq!(sites, vec![0, 2], "{stacks}");
    let review = fleet.api(&format!("/jobs/{job}/review")).await;
    assert_eq!(review["status"], "rescan_requested", "{review}");
    assert_eq!(
        review["rescans"],
        serde_json::json!([follow_up]),
        "{review}"
    );
    // The original's slide: the rescan's fields 0 and 2, its own field 1.
    let slide = fleet.api(&format!("/jobs/{job}/slide.json")).await;
    let mut from: Vec<(u64, Option<String>)> = slide["fields"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            (
                f["site_index"].as_u64().unwrap(),
                f["job"].as_str().map(str::to_owned),
            )
        })
        .collect();
    from.sort();
    assert_eq!(
        from,
        vec![
            (0, Some(follow_up.clone())),
            (1, None),
            (2, Some(follow_up.clone()))
        ],
        "{slide}"
    );
    let pixel_size_um = slide["pixel_size_um"].as_f64().unwrap_or(0.0);
    assert!(pixel_size_um > 0.0, "{slide}");
    // The same slide as an OME-TIFF, as tifffile and OpenSlide read it.
    let r = fleet
        .http
        .get(format!("{}/api/v1/jobs/{job}/slide.ome.tiff", fleet.base))
        .bearer_auth(&fleet.token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "image/tiff");
    let tiff = fleet.dir.join("slide.ome.tiff");
    std::fs::write(&tiff, r.bytes().await.unwrap()).unwrap();
    let seen = slide_check::run(&tiff);
    eprintln!("OME-TIFF as the tools read it: {seen}");
    let (w, h) = (
        slide["width_px"].as_u64().unwrap(),
        slide["height_px"].as_u64().unwrap(),
    );
    assert_eq!(seen["is_ome"], true, "{seen}");
    assert_eq!(seen["tiled"], true, "{seen}");
    assert_eq!(seen["ome_size"], serde_json::json!([w, h, 3]), "{seen}");
    assert_eq!(seen["levels"][0], serde_json::json!([h, w, 3]), "{seen}");
    let levels = seen["levels"].as_array().unwrap();
    for pair in levels.windows(2) {
        // Each level a halving (rounded up) of the one before.
        assert_eq!(
            pair[1][0],
            pair[0][0].as_u64().unwrap().div_ceil(2),
            "{seen}"
        );
        assert_eq!(
            pair[1][1],
            pair[0][1].as_u64().unwrap().div_ceil(2),
            "{seen}"
        );
    }
    let last = levels.last().unwrap();
    assert!(
        last[0].as_u64().unwrap() <= 512 && last[1].as_u64().unwrap() <= 512,
        "{seen}"
    );
    let physical = seen["physical_size_um"][0].as_f64().unwrap();
    assert!((physical - pixel_size_um).abs() < 1e-9, "{seen}");
    assert_eq!(seen["physical_unit"], "µm", "{seen}");
    assert_eq!(
        seen["openslide_dimensions"],
        serde_json::json!([w, h]),
        "{seen}"
    );
    let mpp: f64 = seen["openslide_mpp"][0].as_str().unwrap().parse().unwrap();
    assert!((mpp - pixel_size_um).abs() / pixel_size_um < 1e-3, "{seen}");
    // The image is there, and both tools read the same pixels.
    assert!(seen["full_nonzero"].as_f64().unwrap() > 0.5, "{seen}");
    let (a, b) = (
        seen["openslide_region_mean"].as_f64().unwrap(),
        seen["tifffile_region_mean"].as_f64().unwrap(),
    );
    assert!(a > 20.0 && (a - b).abs() < 0.5, "{seen}");
    // The newer fields reviewed, the original is accepted.
    let (status, body) = send(
        reqwest::Method::PUT,
        format!("/jobs/{job}/review"),
        serde_json::json!({"status": "accepted", "comment": "rescanned fields are sharp"}),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["status"], "accepted");
}
