//! Who may do what, and what bad input gets back: always a status and a JSON error naming the
//! problem, never a panic, and nothing stored is lost.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::json;

#[tokio::test]
async fn agent_routes_refuse_missing_wrong_and_revoked_tokens() {
    let t = start("agent-auth").await;
    let job = t.submit(&spec(1, 1)).await;
    let r = t.post(None, "/claims", &json!({"wait_s": 0})).await;
    assert!(r.error(401, "unauthorized").contains("Authorization"));
    let forged = format!("bsm_{}", "0".repeat(64));
    t.post(Some(&forged), "/claims", &json!({}))
        .await
        .error(401, "unauthorized");
    // A user session is not a microscope.
    t.post(Some(&t.admin), "/claims", &json!({}))
        .await
        .error(401, "unauthorized");

    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    let r = t
        .post(Some(&t.admin), "/microscopes/m/revoke", &json!({}))
        .await;
    assert_eq!(r.status, 204, "{}", r.body);
    assert!(
        t.heartbeat(&m, &job, lease.attempt)
            .await
            .error(403, "forbidden")
            .contains("revoked")
    );
    t.post(Some(&m), "/claims", &json!({}))
        .await
        .error(403, "forbidden");
    // Its job went back in the queue for another microscope.
    let other = t.microscope("other", "100x-oil").await;
    let again = t.claim(&other).await.unwrap();
    assert_eq!((again.job_id.as_str(), again.attempt), (job.as_str(), 2));
}

#[tokio::test]
async fn a_microscope_cannot_touch_another_microscopes_job() {
    let t = start("cross").await;
    let job = t.submit(&spec(1, 1)).await;
    let owner = t.microscope("owner", "100x-oil").await;
    let intruder = t.microscope("intruder", "100x-oil").await;
    let lease = t.claim(&owner).await.unwrap();
    t.heartbeat(&intruder, &job, lease.attempt)
        .await
        .error(403, "forbidden");
    t.upload_site(&intruder, &lease, 0)
        .await
        .error(403, "forbidden");
    t.complete(&intruder, &job, lease.attempt, "succeeded")
        .await
        .error(403, "forbidden");
    t.heartbeat(&intruder, "no-such-job", 1)
        .await
        .error(404, "not_found");
    // The owner is unaffected.
    assert_eq!(t.heartbeat(&owner, &job, lease.attempt).await.status, 200);
}

#[tokio::test]
async fn enrolment_codes_work_once() {
    let t = start("enrol").await;
    let r = t
        .post(Some(&t.admin), "/microscopes", &json!({"name": "m"}))
        .await;
    let code = r.body["enrolment_code"].as_str().unwrap().to_owned();
    let enrol = json!({"code": code.to_lowercase(), "agent_version": "1", "capabilities": {"objective": "100x-oil"}});
    assert_eq!(
        t.post(None, "/enrol", &enrol).await.status,
        200,
        "case and dashes do not matter"
    );
    t.post(None, "/enrol", &enrol)
        .await
        .error(401, "unauthorized");
    let r = t.get(Some(&t.reviewer), "/microscopes").await;
    assert_eq!(r.body[0]["status"], "active");
    assert_eq!(r.body[0]["capabilities"]["objective"], "100x-oil");
    t.post(Some(&t.admin), "/microscopes", &json!({"name": "m"}))
        .await
        .error(409, "exists");
}

#[tokio::test]
async fn each_role_has_its_limits() {
    let t = start("roles").await;
    let submit = json!({"spec": spec(1, 1), "idempotency_key": null});
    t.post(None, "/jobs", &submit)
        .await
        .error(401, "unauthorized");
    t.post(Some(&t.reviewer), "/jobs", &submit)
        .await
        .error(403, "forbidden");
    let job = t.submit(&spec(1, 1)).await;
    t.post(
        Some(&t.reviewer),
        &format!("/jobs/{job}/cancel"),
        &json!({}),
    )
    .await
    .error(403, "forbidden");
    t.post(Some(&t.coordinator), "/microscopes", &json!({"name": "x"}))
        .await
        .error(403, "forbidden");
    t.post(Some(&t.coordinator), "/microscopes/x/revoke", &json!({}))
        .await
        .error(403, "forbidden");
    // Reviewers read.
    assert_eq!(
        t.get(Some(&t.reviewer), &format!("/jobs/{job}"))
            .await
            .status,
        200
    );
    // Admins may do what coordinators do.
    let r = t
        .post(Some(&t.admin), &format!("/jobs/{job}/cancel"), &json!({}))
        .await;
    assert_eq!(r.body["state"], "cancelled");
    let r = t
        .post(
            None,
            "/sessions",
            &json!({"username": "cora", "password": "wrong"}),
        )
        .await;
    r.error(401, "unauthorized");
    let r = t
        .post(
            None,
            "/sessions",
            &json!({"username": "nobody", "password": "wrong"}),
        )
        .await;
    r.error(401, "unauthorized");
    // Sessions expire.
    t.clock.advance_ms(13 * 3600 * 1000);
    t.get(Some(&t.reviewer), "/jobs")
        .await
        .error(401, "unauthorized");
}

#[tokio::test]
async fn malformed_and_invalid_bodies_get_json_errors_naming_the_problem() {
    let t = start_with("input", |c| c.blob_limit_bytes = 10_000).await;
    let post_raw = |body: &'static str| {
        t.http
            .post(t.url("/jobs"))
            .bearer_auth(&t.coordinator)
            .header("content-type", "application/json")
            .body(body)
            .send()
    };
    reply(post_raw("{not json").await.unwrap())
        .await
        .error(400, "bad_request");
    let msg = reply(post_raw(r#"{"spec": {"sample_id": 7}}"#).await.unwrap())
        .await
        .error(422, "invalid");
    assert!(msg.contains("sample_id"), "{msg}");

    let mut body = serde_json::to_value(spec(1, 1)).unwrap();
    body["colour"] = json!("red");
    let msg = t
        .post(
            Some(&t.coordinator),
            "/jobs",
            &json!({"spec": body, "idempotency_key": null}),
        )
        .await
        .error(422, "invalid");
    assert!(msg.contains("colour"), "{msg}");

    let cases = [
        (spec(1000, 1000), "spec.grid"),
        (spec(0, 3), "spec.grid"),
        (
            {
                let mut s = spec(1, 1);
                s.sample_id = "a\u{0}b".into();
                s
            },
            "spec.sample_id",
        ),
        (
            {
                let mut s = spec(1, 1);
                s.target = bloodscan_protocol::api::Target::Microscope("../../etc".into());
                s
            },
            "spec.target.microscope",
        ),
        (
            {
                let mut s = spec(1, 1);
                s.stack.images = 4;
                s
            },
            "spec.stack.images",
        ),
        (
            {
                let mut s = spec(1, 1);
                s.grid.overlap = 2.0;
                s
            },
            "spec.grid.overlap",
        ),
        (
            {
                let mut s = spec(1, 1);
                s.max_failed_sites_in_a_row = 0;
                s
            },
            "spec.max_failed_sites_in_a_row",
        ),
    ];
    let mut cases: Vec<(serde_json::Value, &str)> = cases
        .into_iter()
        .map(|(bad, field)| (serde_json::to_value(bad).unwrap(), field))
        .collect();
    // Names no type can hold: refused while the body is read, the message led by the field.
    for (key, value, field) in [
        ("method", "guess", "spec.method"),
        ("save_policy", "some", "spec.save_policy"),
        ("save_policy", "focused:16", "spec.save_policy"),
    ] {
        let mut bad = serde_json::to_value(spec(1, 1)).unwrap();
        bad[key] = json!(value);
        cases.push((bad, field));
    }
    for (bad, field) in cases {
        let r = t
            .post(
                Some(&t.coordinator),
                "/jobs",
                &json!({"spec": bad, "idempotency_key": null}),
            )
            .await;
        let msg = r.error(422, "invalid");
        assert!(msg.starts_with(field), "{field}: {msg}");
        // The body names the field on its own, for clients that place the message.
        assert_eq!(r.body["field"], field, "{}", r.body);
    }
    // A sample id with markup is just text.
    let mut markup = spec(1, 1);
    markup.sample_id = "<script>alert(1)</script>".into();
    let id = t.submit(&markup).await;
    let view = t.get(Some(&t.reviewer), &format!("/jobs/{id}")).await;
    assert_eq!(view.body["spec"]["sample_id"], "<script>alert(1)</script>");

    // Oversized bodies: JSON past 4 MiB, a blob past its limit (refused while streaming).
    let huge = format!(r#"{{"spec": "{}"}}"#, "x".repeat(5 * 1024 * 1024));
    let r = t
        .http
        .post(t.url("/jobs"))
        .bearer_auth(&t.coordinator)
        .header("content-type", "application/json")
        .body(huge)
        .send()
        .await
        .unwrap();
    reply(r).await.error(413, "too_large");
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    let big = vec![7u8; 20_000];
    t.put_blob(&m, &lease.job_id, 1, big.clone())
        .await
        .error(413, "too_large");
    // Chunked, so no Content-Length tells in advance: the limit trips mid-stream.
    let sha = sha256_hex(&big);
    let chunks: Vec<Result<Vec<u8>, std::io::Error>> =
        big.chunks(1000).map(|c| Ok(c.to_vec())).collect();
    let r = t
        .http
        .put(t.url(&format!("/jobs/{}/blobs/{sha}?attempt=1", lease.job_id)))
        .bearer_auth(&m)
        .body(reqwest::Body::wrap_stream(futures_util::stream::iter(
            chunks,
        )))
        .send()
        .await
        .unwrap();
    reply(r).await.error(413, "too_large");
    let staging = t.server.state.staging_dir.clone();
    assert_eq!(
        std::fs::read_dir(staging).unwrap().count(),
        0,
        "no staged leftovers"
    );

    t.put_blob(&m, "../../etc", 1, vec![1])
        .await
        .error(404, "not_found");
    let r = t
        .http
        .put(t.url(&format!(
            "/jobs/{}/blobs/..%2F..%2Fpasswd?attempt=1",
            lease.job_id
        )))
        .bearer_auth(&m)
        .body("x")
        .send()
        .await
        .unwrap();
    reply(r).await.error(400, "bad_request");
    let r = t
        .http
        .put(t.url(&format!("/jobs/{}/blobs/{sha}?attempt=abc", lease.job_id)))
        .bearer_auth(&m)
        .body("x")
        .send()
        .await
        .unwrap();
    reply(r).await.error(400, "bad_request");
    t.post(Some(&m), "/claims", &json!({"wait_s": 3600}))
        .await
        .error(422, "invalid");
    t.get(Some(&t.reviewer), "/nowhere")
        .await
        .error(404, "not_found");
    t.get(Some(&t.reviewer), "/jobs?state=sleeping")
        .await
        .error(422, "invalid");
    // Nothing stored was disturbed.
    let jobs = t.get(Some(&t.reviewer), "/jobs").await;
    assert_eq!(
        jobs.body.as_array().unwrap().len(),
        1,
        "only the markup job was accepted"
    );
    assert_eq!(jobs.body[0]["state"], "running");
}

#[tokio::test]
async fn openapi_describes_every_route_and_metrics_speak_prometheus() {
    let t = start("docs").await;
    let doc = t.get(None, "/openapi.json").await;
    assert_eq!(doc.status, 200);
    let paths = doc.body["paths"].as_object().unwrap();
    for path in [
        "/api/v1/enrol",
        "/api/v1/claims",
        "/api/v1/jobs",
        "/api/v1/jobs/{job_id}",
        "/api/v1/jobs/{job_id}/events",
        "/api/v1/jobs/{job_id}/heartbeat",
        "/api/v1/jobs/{job_id}/complete",
        "/api/v1/jobs/{job_id}/cancel",
        "/api/v1/jobs/{job_id}/blobs/{sha256}",
        "/api/v1/jobs/{job_id}/stacks",
        "/api/v1/jobs/{job_id}/stacks/{site_index}",
        "/api/v1/blobs/{sha256}",
        "/api/v1/jobs/{job_id}/recording.rrd",
        "/api/v1/fleet/recording.rrd",
        "/api/v1/jobs/{job_id}/scan.zip",
        "/api/v1/jobs/{job_id}/slide.dzi",
        "/api/v1/jobs/{job_id}/slide.json",
        "/api/v1/jobs/{job_id}/slide_files/{level}/{tile}",
        "/api/v1/jobs/{job_id}/slide.ome.tiff",
        "/api/v1/jobs/{job_id}/review",
        "/api/v1/jobs/{job_id}/stacks/{site_index}/mark",
        "/api/v1/jobs/{job_id}/rescan",
        "/api/v1/sessions",
        "/api/v1/sessions/current",
        "/api/v1/users/{username}/sessions",
        "/api/v1/microscopes",
        "/api/v1/microscopes/{name}/revoke",
        "/api/v1/microscopes/{name}/move",
        "/api/v1/clinics",
        "/api/v1/clinics/{name}",
        "/api/v1/users",
        "/api/v1/users/{username}/roles/{clinic}",
        "/api/v1/users/{username}/global-role",
    ] {
        assert!(
            paths.contains_key(path),
            "{path} missing from the OpenAPI document"
        );
    }
    assert_eq!(
        paths.len(),
        33,
        "a route was added without documenting it, or vice versa"
    );
    let schemas = doc.body["components"]["schemas"].as_object().unwrap();
    for schema in [
        "JobSpec",
        "Lease",
        "StackUpload",
        "StackDiagnostics",
        "ErrorBody",
    ] {
        assert!(schemas.contains_key(schema), "{schema}");
    }

    t.submit(&spec(1, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    t.upload_site(&m, &lease, 0).await;
    t.submit(&spec(1, 1)).await;
    let text = t
        .http
        .get(format!("{}/metrics", t.base))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    for line in [
        "bloodscan_jobs{state=\"queued\",clinic=\"default\"} 1",
        "bloodscan_jobs{state=\"running\",clinic=\"default\"} 1",
        "bloodscan_active_leases 1",
        "bloodscan_stacks_stored_total{outcome=\"accepted\"} 1",
        "bloodscan_blobs_stored_total 3",
    ] {
        assert!(text.contains(line), "{line} not in\n{text}");
    }
    let bytes: usize = site_images(&lease.job_id, 0).iter().map(Vec::len).sum();
    assert!(
        text.contains(&format!("bloodscan_stored_bytes_total {bytes}\n")),
        "{text}"
    );
    assert!(
        text.contains("bloodscan_http_request_duration_seconds_bucket{"),
        "{text}"
    );
    assert!(text.contains("route=\"/api/v1/claims\""), "{text}");
    let health = t
        .http
        .get(format!("{}/healthz", t.base))
        .send()
        .await
        .unwrap();
    assert_eq!(health.status(), 200);
}

async fn delete(t: &TestServer, token: Option<&str>, path: &str) -> Reply {
    let mut request = t.http.delete(t.url(path));
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    reply(request.send().await.unwrap()).await
}

#[tokio::test]
async fn a_session_ends_by_logout_or_by_an_admins_revocation() {
    let t = start("sessions").await;
    // Logging out ends this session only.
    let second = t.login("cora").await;
    assert_eq!(
        delete(&t, Some(&second), "/sessions/current").await.status,
        204
    );
    t.get(Some(&second), "/jobs")
        .await
        .error(401, "unauthorized");
    assert_eq!(t.get(Some(&t.coordinator), "/jobs").await.status, 200);
    delete(&t, None, "/sessions/current")
        .await
        .error(401, "unauthorized");

    // Only an admin revokes, and every session of the user ends.
    let other = t.login("cora").await;
    delete(&t, Some(&t.reviewer), "/users/cora/sessions")
        .await
        .error(403, "forbidden");
    let r = delete(&t, Some(&t.admin), "/users/cora/sessions").await;
    assert_eq!(
        (r.status.as_u16(), &r.body["revoked"]),
        (200, &json!(2)),
        "{}",
        r.body
    );
    for token in [&t.coordinator, &other] {
        t.get(Some(token), "/jobs").await.error(401, "unauthorized");
    }
    assert_eq!(t.get(Some(&t.reviewer), "/jobs").await.status, 200);
    delete(&t, Some(&t.admin), "/users/nobody/sessions")
        .await
        .error(404, "not_found");
    // Logging in again works.
    assert_eq!(
        t.get(Some(&t.login("cora").await), "/jobs").await.status,
        200
    );
}

#[tokio::test]
async fn weak_passwords_are_refused_when_a_user_is_added() {
    let t = start("password-policy").await;
    let state = &t.server.state;
    for weak in [
        "12345678",
        "        ",
        "123456789012",
        "passwordpassword",
        "eve-is-my-name-eve",
    ] {
        let e = bloodscan_server::admin::add_user(
            state.accounts.as_ref(),
            t.clock.as_ref(),
            "eve",
            bloodscan_server::admin::NewRoles::clinic(bloodscan_server::auth::ClinicRole::Reviewer),
            weak,
        )
        .await
        .unwrap_err();
        assert!(e.to_string().contains("password"), "{weak:?}: {e}");
    }
    bloodscan_server::admin::add_user(
        state.accounts.as_ref(),
        t.clock.as_ref(),
        "eve",
        bloodscan_server::admin::NewRoles::clinic(bloodscan_server::auth::ClinicRole::Reviewer),
        "lanterns over the river delta",
    )
    .await
    .unwrap();
}

#[tokio::test]
async fn text_is_normalised_and_bounded() {
    let t = start("text").await;
    // A sample id that reorders or splits what is shown after it is refused, naming why.
    for (bad, why) in [
        ("S-1\u{202E}cod.exe", "U+202E"),
        ("S-1\u{2066}x\u{2069}", "U+2066"),
        ("S-1\u{2028}forged line", "U+2028"),
        (" S-1", "spaces"),
    ] {
        let mut s = spec(1, 1);
        s.sample_id = bad.into();
        let r = t
            .post(Some(&t.coordinator), "/jobs", &json!({"spec": s}))
            .await;
        assert_eq!(r.status, 422, "{bad:?}: {}", r.body);
        assert_eq!(r.body["field"], "spec.sample_id", "{bad:?}");
        assert!(
            r.body["message"].as_str().unwrap().contains(why),
            "{bad:?}: {}",
            r.body
        );
    }
    // One name, one spelling: a decomposed "é" is stored composed.
    let mut s = spec(1, 1);
    s.sample_id = "Ade\u{301}-7".into();
    let r = t
        .post(Some(&t.coordinator), "/jobs", &json!({"spec": s}))
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    assert_eq!(r.body["spec"]["sample_id"], "Ad\u{e9}-7");
    // A heartbeat's message is kept, cleaned and bounded; the heartbeat never fails over it.
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    let message = format!("site 1\u{202E}\n{}", "x".repeat(1 << 20));
    let r = t
        .post(
            Some(&m),
            &format!("/jobs/{}/heartbeat", lease.job_id),
            &json!({"attempt": lease.attempt, "progress": {"sites_done": 1, "message": message}}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let (stored,): (String,) = sqlx::query_as("SELECT progress_json FROM jobs WHERE id = ?")
        .bind(&lease.job_id)
        .fetch_one(t.server.state.db.as_ref().unwrap().reader())
        .await
        .unwrap();
    let stored: serde_json::Value = serde_json::from_str(&stored).unwrap();
    let kept = stored["message"].as_str().unwrap();
    assert_eq!(
        kept.chars().count(),
        bloodscan_protocol::api::MAX_PROGRESS_MESSAGE_CHARS
    );
    assert!(kept.starts_with("site 1\u{FFFD}\u{FFFD}x"), "{kept:?}");
}

#[tokio::test]
async fn idempotency_keys_are_each_users_own() {
    let t = start("idempotency-per-user").await;
    bloodscan_server::admin::add_user(
        t.server.state.accounts.as_ref(),
        t.clock.as_ref(),
        "cleo",
        bloodscan_server::admin::NewRoles::clinic(bloodscan_server::auth::ClinicRole::Coordinator),
        PASSWORD,
    )
    .await
    .unwrap();
    let cleo = t.login("cleo").await;
    let body = json!({"spec": spec(2, 2), "idempotency_key": "form-1"});
    let first = t.post(Some(&t.coordinator), "/jobs", &body).await;
    assert_eq!(first.status, 201, "{}", first.body);
    // Another user's identical key is another submission, not a replay of cora's.
    let theirs = t.post(Some(&cleo), "/jobs", &body).await;
    assert_eq!(theirs.status, 201, "{}", theirs.body);
    assert_ne!(theirs.body["id"], first.body["id"]);
    let other = json!({"spec": spec(3, 3), "idempotency_key": "form-1"});
    let r = t.post(Some(&cleo), "/jobs", &other).await;
    r.error(409, "idempotency_key_reused");
    let again = t.post(Some(&t.coordinator), "/jobs", &body).await;
    assert_eq!(again.status, 200);
    assert_eq!(again.body["id"], first.body["id"]);
}
