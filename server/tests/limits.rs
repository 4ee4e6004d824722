//! The server's limits by design: what an unauthenticated client can make it spend (memory,
//! CPU, descriptors, log) is bounded, each limit with a test that fails without it.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;

async fn metrics_text(t: &TestServer) -> String {
    let r = t
        .http
        .get(format!("{}/metrics", t.base))
        .send()
        .await
        .unwrap();
    r.text().await.unwrap()
}

#[tokio::test]
async fn invented_http_methods_do_not_grow_the_metrics() {
    let t = start("metrics-methods").await;
    // One invented method first, so every series that label can make exists before measuring.
    let send = |k: usize| {
        let method = reqwest::Method::from_bytes(format!("INVENTED{k}").as_bytes()).unwrap();
        t.http.request(method, format!("{}/healthz", t.base)).send()
    };
    send(0).await.unwrap();
    // And the series of /metrics itself.
    metrics_text(&t).await;
    let before = metrics_text(&t).await.len();
    for k in 1..200 {
        send(k).await.unwrap();
    }
    let text = metrics_text(&t).await;
    assert!(!text.contains("INVENTED"), "raw methods in the labels");
    assert!(text.contains("method=\"other\""), "{text}");
    // The counts grow by a few digits, not by a series per method.
    assert!(
        text.len() < before + 200,
        "{} → {} bytes",
        before,
        text.len()
    );
}

async fn try_login(t: &TestServer, user: &str, password: &str, forwarded: Option<&str>) -> u16 {
    let mut request = t.http.post(t.url("/sessions")).json(&serde_json::json!({
        "username": user,
        "password": password,
    }));
    if let Some(f) = forwarded {
        request = request.header("x-forwarded-for", f);
    }
    request.send().await.unwrap().status().as_u16()
}

#[tokio::test]
async fn parallel_wrong_logins_get_no_more_password_checks_than_the_limit() {
    let t = start("login-parallel").await;
    let replies = futures_util::future::join_all(
        (0..60).map(|_| try_login(&t, "ada", "a wrong password", None)),
    )
    .await;
    let checked = replies.iter().filter(|&&s| s == 401).count();
    let refused = replies.iter().filter(|&&s| s == 429).count();
    assert_eq!(
        checked,
        bloodscan_server::ratelimit::PER_USER,
        "{replies:?}"
    );
    assert_eq!(checked + refused, 60, "{replies:?}");
}

#[tokio::test]
async fn a_huge_user_name_costs_no_counter_and_no_check() {
    let t = start("login-huge-name").await;
    let name = "x".repeat(1 << 20);
    assert_eq!(try_login(&t, &name, "whatever", None).await, 401);
    let password = "p".repeat(64 * 1024);
    assert_eq!(try_login(&t, "ada", &password, None).await, 401);
    assert_eq!(t.server.state.logins.keys_tracked(), 0);
}

#[tokio::test]
async fn nobody_can_lock_a_user_out_from_their_own_address() {
    let t = start_with("login-lockout", |c| {
        c.trusted_proxies = vec!["127.0.0.1".parse().unwrap()];
    })
    .await;
    let attacker = Some("198.51.100.66");
    for _ in 0..bloodscan_server::ratelimit::PER_USER {
        assert_eq!(try_login(&t, "ada", "guess", attacker).await, 401);
    }
    assert_eq!(try_login(&t, "ada", PASSWORD, attacker).await, 429);
    // Ada, elsewhere behind the same proxy, still logs in.
    assert_eq!(
        try_login(&t, "ada", PASSWORD, Some("203.0.113.5")).await,
        200
    );
}

#[tokio::test]
async fn a_forged_forwarded_for_from_an_untrusted_peer_changes_nothing() {
    let t = start("login-forged-xff").await;
    for k in 0..bloodscan_server::ratelimit::PER_USER {
        let forged = format!("198.51.100.{k}");
        assert_eq!(try_login(&t, "ada", "guess", Some(&forged)).await, 401);
    }
    assert_eq!(
        try_login(&t, "ada", PASSWORD, Some("203.0.113.77")).await,
        429
    );
}

/// Reads until the server closes the connection (or `bound` passes: then `None`).
async fn closed_within(stream: &mut tokio::net::TcpStream, bound_s: u64) -> Option<Vec<u8>> {
    use tokio::io::AsyncReadExt;
    let mut got = Vec::new();
    let read = tokio::time::timeout(
        std::time::Duration::from_secs(bound_s),
        stream.read_to_end(&mut got),
    )
    .await;
    match read {
        Ok(_) => Some(got),
        Err(_) => None,
    }
}

async fn with_header_timeout(label: &str, ms: u64, max_connections: usize) -> TestServer {
    start_with(label, |c| {
        c.connections.header_read_timeout = std::time::Duration::from_millis(ms);
        c.connections.max_connections = max_connections;
    })
    .await
}

#[tokio::test]
async fn a_client_that_never_finishes_its_headers_is_cut_off() {
    use tokio::io::AsyncWriteExt;
    let t = with_header_timeout("slow-headers", 300, 64).await;
    let mut s = tokio::net::TcpStream::connect(t.server.addr).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    assert!(
        closed_within(&mut s, 20).await.is_some(),
        "the half-sent request still holds its connection"
    );
}

#[tokio::test]
async fn an_idle_keep_alive_connection_is_closed() {
    use tokio::io::AsyncWriteExt;
    let t = with_header_timeout("idle", 300, 64).await;
    let mut s = tokio::net::TcpStream::connect(t.server.addr).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let got = closed_within(&mut s, 20).await.expect("closed when idle");
    assert!(
        got.starts_with(b"HTTP/1.1 200"),
        "{}",
        String::from_utf8_lossy(&got)
    );
}

#[tokio::test]
async fn connections_past_the_cap_wait_until_one_closes() {
    let t = with_header_timeout("cap", 60_000, 3).await;
    let idle: Vec<_> = futures_util::future::join_all(
        (0..3).map(|_| tokio::net::TcpStream::connect(t.server.addr)),
    )
    .await
    .into_iter()
    .map(Result::unwrap)
    .collect();
    let http = reqwest::Client::builder()
        .timeout(std::time::Duration::from_millis(500))
        .build()
        .unwrap();
    let url = format!("{}/healthz", t.base);
    assert!(http.get(&url).send().await.is_err(), "a fourth was served");
    drop(idle);
    let served = http.get(&url).send().await.unwrap();
    assert_eq!(served.status().as_u16(), 200);
}

/// A real JPEG whose frame header is rewritten to claim `w` × `h` (a few hundred bytes).
fn claiming(w: u16, h: u16) -> Vec<u8> {
    let mut bytes = jpeg_like("bomb", 0);
    let sof = bytes.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
    bytes[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    bytes[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    bytes
}

#[tokio::test]
async fn only_jpegs_within_the_cameras_frame_are_stored() {
    let t = start("image-check").await;
    let job = t.submit(&spec(1, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    t.claim(&m).await.unwrap();
    let bomb = claiming(16384, 16384);
    assert!(bomb.len() < 1000);
    let message = t.put_blob(&m, &job, 1, bomb).await.error(422, "invalid");
    assert!(message.contains("16384 × 16384"), "{message}");
    let message = t
        .put_blob(&m, &job, 1, b"<html>not an image</html>".to_vec())
        .await
        .error(422, "invalid");
    assert!(message.contains("not a JPEG"), "{message}");
    // The camera's own full frame is fine.
    assert_eq!(
        t.put_blob(&m, &job, 1, claiming(3280, 2464)).await.status,
        201
    );
    // Nothing refused was kept.
    let staged = std::fs::read_dir(t.server.state.staging_dir.clone())
        .unwrap()
        .count();
    assert_eq!(staged, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn recordings_downloaded_during_a_live_scan_never_fail() {
    let t = start("recordings-live").await;
    let agent = t.microscope("m", "100x-oil").await;
    let job = t.submit(&spec(4, 2)).await;
    let lease = t.claim(&agent).await.unwrap();
    let download = || async {
        t.http
            .get(t.url(&format!("/jobs/{job}/recording.rrd")))
            .bearer_auth(&t.reviewer)
            .send()
            .await
            .unwrap()
            .status()
            .as_u16()
    };
    let mut statuses = Vec::new();
    for site in 0..8 {
        // Downloads in flight while the site that makes them stale arrives.
        let (stored, replies) = tokio::join!(
            t.upload_site(&agent, &lease, site),
            futures_util::future::join_all((0..6).map(|_| download()))
        );
        assert!(stored.status.is_success(), "{}", stored.body);
        statuses.extend(replies);
    }
    let failed: Vec<_> = statuses.iter().filter(|&&s| s != 200).collect();
    assert!(
        failed.is_empty(),
        "{} of {}: {failed:?}",
        failed.len(),
        statuses.len()
    );
    // Each version was built once: what is cached is the newest only.
    let cached: Vec<_> = std::fs::read_dir(t.server.state.config.data_dir.join("recordings"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert!(
        cached.iter().all(|n| n.ends_with(".rrd")),
        "temporary files left: {cached:?}"
    );
}

#[tokio::test]
async fn a_refusal_before_the_body_is_read_says_connection_close() {
    let t = start("connection-close").await;
    let connection = |r: &reqwest::Response| {
        r.headers()
            .get("connection")
            .map(|v| v.to_str().unwrap().to_owned())
    };
    // An upload without a token: refused before a byte of its body is read.
    let r = t
        .http
        .put(t.url(&format!("/jobs/j/blobs/{}?attempt=1", "0".repeat(64))))
        .body(vec![0u8; 1 << 20])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(connection(&r).as_deref(), Some("close"));
    // A JSON body over the limit.
    let r = t
        .http
        .post(t.url("/sessions"))
        .header("content-type", "application/json")
        .body(vec![b' '; 8 << 20])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 413);
    assert_eq!(connection(&r).as_deref(), Some("close"));
    // A refusal of a request without a body keeps the connection.
    let r = t.http.get(t.url("/jobs")).send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(connection(&r), None);
}

#[tokio::test]
async fn pages_and_api_replies_carry_the_security_headers() {
    let t = start("security-headers").await;
    for path in ["/login", "/api/v1/jobs", "/healthz"] {
        let r = t
            .http
            .get(format!("{}{path}", t.base))
            .send()
            .await
            .unwrap();
        let h = r.headers();
        assert_eq!(
            h.get("content-security-policy")
                .map(|v| v.to_str().unwrap()),
            Some(bloodscan_server::app::CONTENT_SECURITY_POLICY),
            "{path}"
        );
        assert_eq!(h.get("x-frame-options").unwrap(), "DENY", "{path}");
        assert_eq!(
            h.get("x-content-type-options").unwrap(),
            "nosniff",
            "{path}"
        );
        assert_eq!(h.get("referrer-policy").unwrap(), "same-origin", "{path}");
    }
}

/// Opens a connection to `to` from the loopback address `from` (all of 127/8 is this host).
async fn connect_from(from: [u8; 4], to: std::net::SocketAddr) -> tokio::net::TcpStream {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind(std::net::SocketAddr::from((from, 0))).unwrap();
    socket.connect(to).await.unwrap()
}

#[tokio::test]
async fn slow_bodies_are_cut_off_and_one_address_cannot_hold_every_connection() {
    use tokio::io::AsyncWriteExt;
    let t = start_with("slow-bodies", |c| {
        c.connections.max_connections = 64;
        c.connections.max_per_address = 16;
        c.connections.body.grace = std::time::Duration::from_millis(500);
    })
    .await;
    // The finding: bodies of 100 kB announced, a byte every few hundred ms, no token.
    let sha = "ab".repeat(32);
    let head = format!(
        "PUT /api/v1/jobs/x/blobs/{sha}?attempt=1 HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n\r\n"
    );
    let mut slow = Vec::new();
    for _ in 0..40 {
        let mut s = connect_from([127, 0, 0, 2], t.server.addr).await;
        let _ = s.write_all(head.as_bytes()).await;
        slow.push(s);
    }
    let started = std::time::Instant::now();
    let drip = tokio::spawn(async move {
        let mut open = slow;
        let mut closed_at = Vec::new();
        while !open.is_empty() && started.elapsed() < std::time::Duration::from_secs(20) {
            let mut still = Vec::new();
            for mut s in open {
                // A write to a connection the server closed fails (or a read sees its end).
                let mut probe = [0u8; 512];
                let ended = match tokio::time::timeout(
                    std::time::Duration::from_millis(5),
                    tokio::io::AsyncReadExt::read(&mut s, &mut probe),
                )
                .await
                {
                    Ok(Ok(0)) | Ok(Err(_)) => true,
                    Ok(Ok(_)) => false,
                    Err(_) => s.write_all(b"x").await.is_err(),
                };
                if ended {
                    closed_at.push(started.elapsed());
                } else {
                    still.push(s);
                }
            }
            open = still;
            tokio::time::sleep(std::time::Duration::from_millis(300)).await;
        }
        (closed_at, open.len())
    });
    // Other clients are served meanwhile.
    let http = reqwest::Client::builder()
        .timeout(std::time::Duration::from_secs(5))
        .build()
        .unwrap();
    for _ in 0..10 {
        let r = http
            .get(format!("{}/healthz", t.base))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 200);
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    let (closed_at, still_open) = drip.await.unwrap();
    assert_eq!(
        still_open, 0,
        "slow bodies still held their connections after 20 s"
    );
    // Past the per-address cap they are closed at once; the rest once they fall behind.
    let latest = closed_at.iter().max().unwrap();
    assert!(
        *latest < std::time::Duration::from_secs(15),
        "the last slow body held on for {latest:?}"
    );
}

#[tokio::test]
async fn one_account_is_locked_after_a_hundred_failures_from_many_addresses() {
    use bloodscan_server::auth::ACCOUNT_FAILURES;
    let t = start_with("account-lock", |c| {
        c.trusted_proxies = vec!["127.0.0.1".parse().unwrap()];
    })
    .await;
    // The finding: guesses spread over 40 addresses, 5 each, pass every per-address limit.
    let mut refused_at = None;
    for k in 0..(ACCOUNT_FAILURES as usize + 20) {
        let address = format!("10.1.{}.{}", k / 5 / 250, (k / 5) % 250 + 1);
        match try_login(&t, "ada", "not the password", Some(&address)).await {
            401 => {}
            429 => {
                refused_at = Some(k);
                break;
            }
            other => panic!("attempt {k}: {other}"),
        }
    }
    assert_eq!(
        refused_at,
        Some(ACCOUNT_FAILURES as usize),
        "locked after the hundredth"
    );
    // Locked: even the right password, from a fresh address, waits.
    assert_eq!(try_login(&t, "ada", PASSWORD, Some("10.9.9.9")).await, 429);
    // Others are not.
    assert_eq!(try_login(&t, "cora", PASSWORD, Some("10.9.9.9")).await, 200);
    // An admin lifts the lock (the CLI's `user unlock`), and the right password works again.
    assert!(t.server.state.accounts.unlock_user("ada").await.unwrap());
    assert_eq!(try_login(&t, "ada", PASSWORD, Some("10.9.9.8")).await, 200);
}

/// Stores `site` of the lease's job at stage position (`x`, `y`); the reply.
async fn store_at(
    t: &TestServer,
    m: &str,
    lease: &bloodscan_protocol::api::Lease,
    site: u32,
    x: i64,
    y: i64,
) -> Reply {
    let images = site_images(&lease.job_id, site);
    for bytes in &images {
        let r = t
            .put_blob(m, &lease.job_id, lease.attempt, bytes.clone())
            .await;
        assert!(r.status.is_success(), "{}", r.body);
    }
    let mut upload = stack_upload(lease.attempt, site, &images);
    upload.x_steps = x;
    upload.y_steps = y;
    t.post(
        Some(m),
        &format!("/jobs/{}/stacks", lease.job_id),
        &serde_json::to_value(&upload).unwrap(),
    )
    .await
}

#[tokio::test]
async fn a_stage_position_far_from_the_grid_is_refused_and_the_slide_stays_within_the_grid() {
    let t = start("positions").await;
    let job = t.submit(&spec(2, 2)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    // The finding: (0, 0), (10, 10), then (200000, 200000) on a 2 × 2 job.
    assert_eq!(store_at(&t, &m, &lease, 0, 0, 0).await.status, 201);
    assert_eq!(store_at(&t, &m, &lease, 1, 10, 10).await.status, 201);
    let r = store_at(&t, &m, &lease, 2, 200_000, 200_000).await;
    r.error(422, "invalid");
    assert_eq!(r.body["field"], "x_steps", "{}", r.body);
    // Beyond any stage's travel, whatever else is stored.
    let r = store_at(&t, &m, &lease, 2, 10, i64::MAX).await;
    assert_eq!(r.body["field"], "y_steps", "{}", r.body);
    // Where the grid puts it is fine.
    assert_eq!(store_at(&t, &m, &lease, 2, 10, 16).await.status, 201);
    // The slide of what is stored spans the grid (16 × 16 px stills, 40 % overlap), not the
    // stage's numbers.
    let slide = t
        .get(Some(&t.reviewer), &format!("/jobs/{job}/slide.json"))
        .await;
    assert_eq!(slide.status, 200, "{}", slide.body);
    let (w, h) = (
        slide.body["width_px"].as_u64().unwrap(),
        slide.body["height_px"].as_u64().unwrap(),
    );
    assert!(
        w <= 16 * 5 && h <= 16 * 5,
        "{w} × {h} px for a 2 × 2 grid of 16 px fields"
    );
}
