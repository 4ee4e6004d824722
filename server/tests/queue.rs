//! Queue conformance over real HTTP: one claim per job, leases, fencing, cancellation,
//! targeting, retries, the hard cap, and idempotent uploads and submissions.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::HashMap;

use bloodscan_protocol::api::{JobState, Target};
use common::*;
use futures_util::StreamExt;
use serde_json::json;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn every_job_is_claimed_exactly_once_by_many_concurrent_claimers() {
    let t = start("claimers").await;
    let mut jobs = Vec::new();
    for _ in 0..30 {
        jobs.push(t.submit(&spec(1, 1)).await);
    }
    let mut tokens = Vec::new();
    for i in 0..12 {
        tokens.push(t.microscope(&format!("m{i}"), "100x-oil").await);
    }
    let t = std::sync::Arc::new(t);
    let mut tasks = Vec::new();
    for token in tokens {
        let t = t.clone();
        tasks.push(tokio::spawn(async move {
            let mut mine = Vec::new();
            // Each claimer finishes what it claims so it can claim again.
            while let Some(lease) = t.claim(&token).await {
                let r = t.upload_site(&token, &lease, 0).await;
                assert_eq!(r.status, 201, "{}", r.body);
                let r = t
                    .complete(&token, &lease.job_id, lease.attempt, "succeeded")
                    .await;
                assert_eq!(r.status, 200, "{}", r.body);
                mine.push(lease.job_id);
            }
            mine
        }));
    }
    let mut claimed: HashMap<String, u32> = HashMap::new();
    for task in tasks {
        for job in task.await.unwrap() {
            *claimed.entry(job).or_default() += 1;
        }
    }
    assert_eq!(claimed.len(), jobs.len(), "every job claimed");
    assert!(claimed.values().all(|&n| n == 1), "{claimed:?}");
    for job in &jobs {
        let view = t.get(Some(&t.reviewer), &format!("/jobs/{job}")).await;
        assert_eq!(view.body["state"], "succeeded");
        assert_eq!(view.body["attempt"], 1);
    }
}

#[tokio::test]
async fn an_expired_lease_requeues_the_job_and_the_next_attempt_resumes() {
    let t = start("expiry").await;
    let job = t.submit(&spec(2, 2)).await;
    let first = t.microscope("first", "100x-oil").await;
    let second = t.microscope("second", "100x-oil").await;
    let lease = t.claim(&first).await.unwrap();
    assert_eq!((lease.attempt, lease.completed_sites.clone()), (1, vec![]));
    for site in [0, 1] {
        assert_eq!(t.upload_site(&first, &lease, site).await.status, 201);
    }
    // Within the lease nothing happens; past it the reaper re-queues.
    t.clock.advance_ms(59_000);
    assert_eq!(t.reap().await.requeued, 0);
    t.clock.advance_ms(2_000);
    assert_eq!(t.reap().await.requeued, 1);
    let view = t.get(Some(&t.reviewer), &format!("/jobs/{job}")).await;
    assert_eq!(view.body["state"], "queued");
    assert_eq!(view.body["sites_done"], 2);

    let resumed = t.claim(&second).await.unwrap();
    assert_eq!(resumed.job_id, job);
    assert_eq!(resumed.attempt, 2);
    assert_eq!(resumed.completed_sites, vec![0, 1]);

    // The first attempt is fenced everywhere.
    let msg = t
        .heartbeat(&first, &job, 1)
        .await
        .error(409, "stale_attempt");
    assert!(msg.contains("superseded by attempt 2"), "{msg}");
    t.upload_site(&first, &lease, 2)
        .await
        .error(409, "stale_attempt");
    t.complete(&first, &job, 1, "succeeded")
        .await
        .error(409, "stale_attempt");

    for site in [2, 3] {
        assert_eq!(t.upload_site(&second, &resumed, site).await.status, 201);
    }
    let done = t.complete(&second, &job, 2, "succeeded").await;
    assert_eq!(done.status, 200, "{}", done.body);
    assert_eq!(done.body["state"], "succeeded");
    assert_eq!(done.body["sites_done"], 4);

    let events = t
        .get(Some(&t.reviewer), &format!("/jobs/{job}/events"))
        .await;
    let kinds: Vec<&str> = events
        .body
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["kind"].as_str().unwrap())
        .collect();
    assert_eq!(
        kinds,
        ["queued", "claimed", "lease_expired", "claimed", "succeeded"]
    );
}

#[tokio::test]
async fn a_heartbeat_renews_the_lease() {
    let t = start("renew").await;
    t.submit(&spec(1, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    for _ in 0..5 {
        t.clock.advance_ms(40_000);
        let r = t.heartbeat(&m, &lease.job_id, lease.attempt).await;
        assert_eq!(r.status, 200, "{}", r.body);
        assert_eq!(r.body["cancel"], false);
        assert_eq!(t.reap().await.requeued, 0);
    }
    t.clock.advance_ms(61_000);
    assert_eq!(t.reap().await.requeued, 1);
}

#[tokio::test]
async fn a_restarted_agent_resumes_its_own_job_under_a_new_attempt() {
    let t = start("restart").await;
    let job = t.submit(&spec(2, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let before = t.claim(&m).await.unwrap();
    assert_eq!(t.upload_site(&m, &before, 0).await.status, 201);
    // The agent crashed and came back before its lease ran out.
    let after = t.claim(&m).await.unwrap();
    assert_eq!((after.job_id.as_str(), after.attempt), (job.as_str(), 2));
    assert_eq!(after.completed_sites, vec![0]);
    t.heartbeat(&m, &job, 1).await.error(409, "stale_attempt");
    assert_eq!(t.heartbeat(&m, &job, 2).await.status, 200);
}

#[tokio::test]
async fn cancellation_reaches_the_agent_in_the_heartbeat_reply() {
    let t = start("cancel").await;
    let job = t.submit(&spec(2, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    let r = t
        .post(
            Some(&t.coordinator),
            &format!("/jobs/{job}/cancel"),
            &json!({"reason": "wrong slide"}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(r.body["state"], "cancelled");
    assert!(r.body["reason"].as_str().unwrap().contains("wrong slide"));

    let beat = t.heartbeat(&m, &job, lease.attempt).await;
    assert_eq!(beat.status, 200, "{}", beat.body);
    assert_eq!(beat.body["cancel"], true);
    t.upload_site(&m, &lease, 0)
        .await
        .error(409, "job_finished");
    t.complete(&m, &job, lease.attempt, "succeeded")
        .await
        .error(409, "job_finished");
    // Cancelling twice is a conflict, not a second event.
    t.post(
        Some(&t.coordinator),
        &format!("/jobs/{job}/cancel"),
        &json!({}),
    )
    .await
    .error(409, "job_finished");
    // A queued job cancels without any agent.
    let queued = t.submit(&spec(1, 1)).await;
    let r = t
        .post(
            Some(&t.coordinator),
            &format!("/jobs/{queued}/cancel"),
            &json!({}),
        )
        .await;
    assert_eq!(r.body["state"], "cancelled");
    assert!(t.claim(&m).await.is_none());
}

#[tokio::test]
async fn jobs_go_only_where_targeted_and_by_priority() {
    let t = start("targeting").await;
    let oil = t.microscope("oil", "100x-oil").await;
    let dry = t.microscope("dry", "40x").await;
    let mut for_dry = spec(1, 1);
    for_dry.target = Target::Objective("40x".into());
    let dry_job = t.submit(&for_dry).await;
    let mut named = spec(1, 1);
    named.target = Target::Microscope("oil".into());
    let named_job = t.submit(&named).await;
    let mut urgent = spec(1, 1);
    urgent.priority = 10;
    let urgent_job = t.submit(&urgent).await;
    let plain_job = t.submit(&spec(1, 1)).await;

    // The urgent job comes first; the oil microscope never sees the 40x job.
    let lease = t.claim(&oil).await.unwrap();
    assert_eq!(lease.job_id, urgent_job);
    assert_eq!(t.upload_site(&oil, &lease, 0).await.status, 201);
    t.complete(&oil, &urgent_job, 1, "succeeded").await;
    let mut rest = Vec::new();
    while let Some(lease) = t.claim(&oil).await {
        assert_eq!(t.upload_site(&oil, &lease, 0).await.status, 201);
        t.complete(&oil, &lease.job_id, lease.attempt, "succeeded")
            .await;
        rest.push(lease.job_id);
    }
    assert_eq!(rest, [named_job, plain_job]);
    assert_eq!(t.claim(&dry).await.unwrap().job_id, dry_job);
}

#[tokio::test]
async fn a_named_microscope_gets_its_job_and_others_do_not() {
    let t = start("named").await;
    let a = t.microscope("a", "100x-oil").await;
    let b = t.microscope("b", "100x-oil").await;
    let mut named = spec(1, 1);
    named.target = Target::Microscope("b".into());
    let job = t.submit(&named).await;
    assert!(t.claim(&a).await.is_none());
    assert_eq!(t.claim(&b).await.unwrap().job_id, job);
    // A job naming a microscope its clinic has not registered is refused, naming the field.
    named.target = Target::Microscope("nobody".into());
    let r = t
        .post(
            Some(&t.coordinator),
            "/jobs",
            &json!({"spec": named, "idempotency_key": null}),
        )
        .await;
    r.error(422, "invalid");
    assert_eq!(r.body["field"], "spec.target.microscope", "{}", r.body);
}

#[tokio::test]
async fn priority_then_age_orders_claims() {
    let t = start("priority").await;
    let low = t.submit(&spec(1, 1)).await;
    let mut high = spec(1, 1);
    high.priority = 5;
    let high = t.submit(&high).await;
    let later = t.submit(&spec(1, 1)).await;
    let mut seen = Vec::new();
    for i in 0..3 {
        let m = t.microscope(&format!("m{i}"), "100x-oil").await;
        seen.push(t.claim(&m).await.unwrap().job_id);
    }
    assert_eq!(seen, [high, low, later]);
}

#[tokio::test]
async fn leases_that_keep_expiring_fail_the_job_at_the_retry_limit() {
    let t = start_with("retries", |c| c.queue.max_attempts = 2).await;
    let job = t.submit(&spec(1, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    for attempt in 1..=2 {
        let lease = t.claim(&m).await.unwrap();
        assert_eq!(lease.attempt, attempt);
        t.clock.advance_ms(61_000);
        t.reap().await;
    }
    let view = t.get(Some(&t.reviewer), &format!("/jobs/{job}")).await;
    assert_eq!(view.body["state"], "failed");
    assert!(
        view.body["reason"]
            .as_str()
            .unwrap()
            .contains("retry limit 2"),
        "{}",
        view.body
    );
    assert!(t.claim(&m).await.is_none());
}

#[tokio::test]
async fn an_agent_failure_retries_elsewhere_then_fails() {
    let t = start_with("agent-fail", |c| c.queue.max_attempts = 2).await;
    let job = t.submit(&spec(1, 1)).await;
    let a = t.microscope("a", "100x-oil").await;
    let b = t.microscope("b", "100x-oil").await;
    let lease = t.claim(&a).await.unwrap();
    let r = t.complete(&a, &job, lease.attempt, "failed").await;
    assert_eq!(r.body["state"], "queued", "{}", r.body);
    let lease = t.claim(&b).await.unwrap();
    assert_eq!(lease.attempt, 2);
    let r = t.complete(&b, &job, lease.attempt, "failed").await;
    assert_eq!(r.body["state"], "failed", "{}", r.body);
}

#[tokio::test]
async fn a_job_past_the_hard_cap_times_out_and_the_agent_is_told_to_stop() {
    let t = start("cap").await;
    let job = t.submit(&spec(1, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    // Heartbeats keep the lease alive, but not past four hours.
    for _ in 0..(4 * 60 + 1) {
        t.clock.advance_ms(60_000 - 1);
        t.heartbeat(&m, &job, lease.attempt).await;
    }
    assert_eq!(t.reap().await.timed_out, 1);
    let beat = t.heartbeat(&m, &job, lease.attempt).await;
    assert_eq!(beat.body["cancel"], true);
    let view = t.get(Some(&t.reviewer), &format!("/jobs/{job}")).await;
    assert_eq!(view.body["state"], JobState::TimedOut.as_str());
}

#[tokio::test]
async fn success_needs_every_site() {
    let t = start("complete").await;
    let job = t.submit(&spec(2, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    assert_eq!(t.upload_site(&m, &lease, 0).await.status, 201);
    let msg = t
        .complete(&m, &job, 1, "succeeded")
        .await
        .error(409, "sites_missing");
    assert!(msg.contains("1 of 2"), "{msg}");
    assert_eq!(t.upload_site(&m, &lease, 1).await.status, 201);
    assert_eq!(
        t.complete(&m, &job, 1, "succeeded").await.body["state"],
        "succeeded"
    );
}

#[tokio::test]
async fn uploads_are_idempotent_and_verified() {
    let t = start("uploads").await;
    let job = t.submit(&spec(2, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    let images = site_images(&job, 0);

    let first = t.put_blob(&m, &job, 1, images[0].clone()).await;
    assert_eq!(first.status, 201, "{}", first.body);
    assert_eq!(first.body["duplicate"], false);
    let again = t.put_blob(&m, &job, 1, images[0].clone()).await;
    assert_eq!(again.status, 200);
    assert_eq!(again.body["duplicate"], true);

    // A body that does not hash to its name is refused and leaves nothing behind.
    let wrong = sha256_hex(b"something else");
    let r = t
        .http
        .put(t.url(&format!("/jobs/{job}/blobs/{wrong}?attempt=1")))
        .bearer_auth(&m)
        .body(images[1].clone())
        .send()
        .await
        .unwrap();
    reply(r).await.error(422, "invalid");

    // A stack naming a blob never sent is refused.
    let upload = stack_upload(1, 0, &images);
    let r = t
        .post(
            Some(&m),
            &format!("/jobs/{job}/stacks"),
            &serde_json::to_value(&upload).unwrap(),
        )
        .await;
    assert!(r.error(422, "invalid").contains("has not been uploaded"));

    let stored = t.upload_site(&m, &lease, 0).await;
    assert_eq!(stored.status, 201, "{}", stored.body);
    let retried = t.upload_site(&m, &lease, 0).await;
    assert_eq!(retried.status, 200);
    assert_eq!(retried.body["duplicate"], true);
    assert_eq!(retried.body["stack_id"], stored.body["stack_id"]);

    // Different content for a stored site is a conflict.
    let mut other = stack_upload(1, 0, &images);
    other.diagnostics.sharpest_index = Some(2);
    let r = t
        .post(
            Some(&m),
            &format!("/jobs/{job}/stacks"),
            &serde_json::to_value(&other).unwrap(),
        )
        .await;
    r.error(409, "stack_conflict");

    let stacks = t
        .get(Some(&t.reviewer), &format!("/jobs/{job}/stacks"))
        .await;
    let stacks = stacks.body.as_array().unwrap();
    assert_eq!(stacks.len(), 1);
    assert_eq!(stacks[0]["images"].as_array().unwrap().len(), 3);
    let sha = stacks[0]["images"][0].as_str().unwrap();
    let image = t
        .http
        .get(t.url(&format!("/blobs/{sha}")))
        .bearer_auth(&t.reviewer)
        .send()
        .await
        .unwrap();
    assert_eq!(image.status(), 200);
    assert_eq!(image.bytes().await.unwrap().as_ref(), images[0].as_slice());
    let diagnostics = t
        .get(Some(&t.reviewer), &format!("/jobs/{job}/stacks/0"))
        .await;
    assert_eq!(diagnostics.body["fitted_peak_z_steps"], 110.5);
}

#[tokio::test]
async fn a_resent_stack_from_a_new_attempt_is_a_duplicate_not_a_conflict() {
    let t = start("resend").await;
    t.submit(&spec(2, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let first = t.claim(&m).await.unwrap();
    assert_eq!(t.upload_site(&m, &first, 0).await.status, 201);
    // The reply was lost and the agent restarted: its spool resends under the new attempt.
    let second = t.claim(&m).await.unwrap();
    let r = t.upload_site(&m, &second, 0).await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(r.body["duplicate"], true);
}

#[tokio::test]
async fn submission_is_idempotent() {
    let t = start("submit").await;
    let body = json!({"spec": spec(3, 3), "idempotency_key": "form-42"});
    let first = t.post(Some(&t.coordinator), "/jobs", &body).await;
    assert_eq!(first.status, 201, "{}", first.body);
    let second = t.post(Some(&t.coordinator), "/jobs", &body).await;
    assert_eq!(second.status, 200);
    assert_eq!(first.body["id"], second.body["id"]);
    let list = t.get(Some(&t.reviewer), "/jobs").await;
    assert_eq!(list.body.as_array().unwrap().len(), 1);
    let other = json!({"spec": spec(4, 4), "idempotency_key": "form-42"});
    t.post(Some(&t.coordinator), "/jobs", &other)
        .await
        .error(409, "idempotency_key_reused");
}

/// Microscopes `a` and `b`, each holding a one-site job (attempt 1): their tokens and job ids.
async fn two_microscopes_with_a_job_each(t: &TestServer) -> [(String, String); 2] {
    let jobs = [t.submit(&spec(1, 1)).await, t.submit(&spec(1, 1)).await];
    let mut held = Vec::new();
    for (name, job) in ["a", "b"].into_iter().zip(jobs) {
        let token = t.microscope(name, "100x-oil").await;
        assert_eq!(t.claim(&token).await.unwrap().job_id, job);
        held.push((token, job));
    }
    held.try_into().unwrap()
}

#[tokio::test]
async fn a_duplicate_blob_is_acknowledged_and_the_connection_stays_usable() {
    // An agent resends an image its job already holds (its receipt was lost); the upload must
    // get its receipt even though its body is no longer needed.
    let t = start("dup-large").await;
    let [(a, job_a), (b, job_b)] = two_microscopes_with_a_job_each(&t).await;
    let body = jpeg_like("dup-large", 60_000);
    assert_eq!(t.put_blob(&a, &job_a, 1, body.clone()).await.status, 201);
    // Identical bytes from another job are that job's to send once: only then is it a duplicate.
    assert_eq!(t.put_blob(&b, &job_b, 1, body.clone()).await.status, 201);
    // Streamed in small chunks, so the body is still arriving when the server knows its answer;
    // many times over one keep-alive client, as an agent's uploader does.
    let sha = sha256_hex(&body);
    for _ in 0..20 {
        let chunks: Vec<Result<Vec<u8>, std::io::Error>> =
            body.chunks(500).map(|c| Ok(c.to_vec())).collect();
        let stream = futures_util::stream::iter(chunks).then(|c| async move {
            tokio::task::yield_now().await;
            c
        });
        let r = t
            .http
            .put(t.url(&format!("/jobs/{job_b}/blobs/{sha}?attempt=1")))
            .bearer_auth(&b)
            .body(reqwest::Body::wrap_stream(stream))
            .send()
            .await
            .expect("the reply to a duplicate arrives intact");
        let r = reply(r).await;
        assert_eq!(r.status, 200, "{}", r.body);
        assert_eq!(r.body["duplicate"], true);
        let beat = t.heartbeat(&b, &job_b, 1).await;
        assert_eq!(beat.status, 200, "the connection is still usable");
    }
}

#[tokio::test]
async fn another_jobs_image_is_neither_confirmed_nor_attachable() {
    let t = start("blob-owners").await;
    let [(a, job_a), (b, job_b)] = two_microscopes_with_a_job_each(&t).await;
    let images = site_images(&job_a, 0);
    assert_eq!(
        t.put_blob(&a, &job_a, 1, images[0].clone()).await.status,
        201
    );
    // Garbage under A's image's name is read and checked like any upload (it was "duplicate").
    let sha = sha256_hex(&images[0]);
    let r = t
        .http
        .put(t.url(&format!("/jobs/{job_b}/blobs/{sha}?attempt=1")))
        .bearer_auth(&b)
        .body(b"not the image".to_vec())
        .send()
        .await
        .unwrap();
    reply(r).await.error(422, "invalid");
    // Nor can B name A's image in its own stack without sending it.
    let borrowed = stack_upload(1, 0, &images[..1]);
    let r = t
        .post(
            Some(&b),
            &format!("/jobs/{job_b}/stacks"),
            &serde_json::to_value(&borrowed).unwrap(),
        )
        .await;
    assert!(r.error(422, "invalid").contains("has not been uploaded"));
}

#[tokio::test]
async fn stopping_the_server_ends_long_polls_instead_of_waiting_them_out() {
    let t = start("shutdown").await;
    let m = t.microscope("m", "100x-oil").await;
    let (http, url) = (t.http.clone(), t.url("/claims"));
    let poll = tokio::spawn(async move {
        http.post(url)
            .bearer_auth(m)
            .json(&json!({"wait_s": 30}))
            .send()
            .await
    });
    // Let the poll reach its wait (yield until the server has registered it).
    for _ in 0..100 {
        tokio::task::yield_now().await;
    }
    // A 30 s poll would hold graceful shutdown for 30 s; closing the queue ends it.
    tokio::time::timeout(std::time::Duration::from_secs(20), t.server.stop())
        .await
        .expect("stop waits for no long-poll")
        .unwrap();
    let reply = poll.await.unwrap().unwrap();
    assert_eq!(reply.status(), 204);
}

/// Starts a long-poll for `token` in the background.
fn long_poll(t: &TestServer, token: &str) -> tokio::task::JoinHandle<Reply> {
    let (http, url, token) = (t.http.clone(), t.url("/claims"), token.to_owned());
    tokio::spawn(async move {
        // Long enough to tell a wake from a timeout, short enough that a missed wake fails soon.
        let r = http
            .post(url)
            .bearer_auth(token)
            .json(&json!({"wait_s": 10}))
            .send()
            .await
            .unwrap();
        reply(r).await
    })
}

async fn until_waiting(t: &TestServer, n: usize) {
    tokio::time::timeout(std::time::Duration::from_secs(10), async {
        while t.server.state.queue.waiting() != n {
            tokio::task::yield_now().await;
        }
    })
    .await
    .expect("claimers reach their wait");
}

fn leased_job(r: &Reply) -> String {
    assert_eq!(r.status, 200, "{}", r.body);
    r.body["job_id"].as_str().unwrap().to_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_queued_job_wakes_a_waiting_claimer_that_can_take_it() {
    let t = start("wakeups").await;
    let oil = [
        t.microscope("oil-1", "100x-oil").await,
        t.microscope("oil-2", "100x-oil").await,
    ];
    let dry = t.microscope("dry", "40x").await;
    let named = t.microscope("named", "100x-oil").await;
    let mut oil_polls = vec![long_poll(&t, &oil[0]), long_poll(&t, &oil[1])];
    let dry_poll = long_poll(&t, &dry);
    let named_poll = long_poll(&t, &named);
    until_waiting(&t, 4).await;

    // A job for an objective wakes the claimer with that objective, not the others.
    let mut for_dry = spec(1, 1);
    for_dry.target = Target::Objective("40x".into());
    let job = t.submit(&for_dry).await;
    assert_eq!(leased_job(&dry_poll.await.unwrap()), job);
    // A job for a named microscope wakes that microscope among others of its objective.
    let mut for_named = spec(1, 1);
    for_named.target = Target::Microscope("named".into());
    let job = t.submit(&for_named).await;
    assert_eq!(leased_job(&named_poll.await.unwrap()), job);
    until_waiting(&t, 2).await;

    // One job, two able claimers: one takes it, the other keeps waiting.
    let job = t.submit(&spec(1, 1)).await;
    let (first, _, rest) = futures_util::future::select_all(oil_polls.drain(..)).await;
    assert_eq!(leased_job(&first.unwrap()), job);
    until_waiting(&t, 1).await;
    // Jobs coming back to the queue (their leases expired) wake the one still waiting, which
    // takes the one it can: the others are for the dry and the named microscope.
    t.clock.advance_ms(61_000);
    assert_eq!(t.reap().await.requeued, 3);
    let again = rest.into_iter().next().unwrap().await.unwrap();
    assert_eq!(leased_job(&again), job);
    assert_eq!(again.body["attempt"], 2);
}
