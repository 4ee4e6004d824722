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
