//! Two `bloodscan-server` processes on one PostgreSQL and one S3 server serve one fleet; one is
//! killed mid-scan and its agents go on through the other, either by their own list of server
//! URLs or through nginx running `deploy/nginx/bloodscan-replicas.conf` in front of both. The
//! checker still finds every site stored once.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use bloodscan_protocol::api::SubmitJob;
use serde_json::Value;

use crate::harness::{AgentProcess, Verdict, fresh_dir, log_in, spec, workspace_bin};
use crate::tls::{Nginx, make_ca, make_server_cert};

const POSTGRES_URL: &str = "BLOODSCAN_TEST_POSTGRES_URL";
const S3_ENDPOINT: &str = "BLOODSCAN_TEST_S3_ENDPOINT";

/// The shared stores of one test: a fresh schema and a fresh prefix in the test bucket.
struct Stores {
    url: String,
    schema: String,
    endpoint: String,
    prefix: String,
}

impl Stores {
    /// None (with the skip said) where the test servers do not run; CI must run them.
    fn from_env(label: &str) -> Option<Stores> {
        let (Ok(url), Ok(endpoint)) = (std::env::var(POSTGRES_URL), std::env::var(S3_ENDPOINT))
        else {
            assert!(
                std::env::var_os("CI").is_none(),
                "CI runs the replica tests: set {POSTGRES_URL} and {S3_ENDPOINT} (scripts/test starts both)"
            );
            eprintln!("skipped: {POSTGRES_URL} or {S3_ENDPOINT} is not set");
            return None;
        };
        let unique = format!("{label}_{}_{}", std::process::id(), rand_suffix());
        Some(Stores {
            url,
            schema: unique.clone(),
            endpoint,
            prefix: unique,
        })
    }

    /// `bloodscan-server` with these stores and `dir` as its data directory.
    fn command(&self, dir: &Path) -> Command {
        let mut command = Command::new(workspace_bin("bloodscan-server"));
        command
            .arg("--data-dir")
            .arg(dir)
            .args([
                "--database-url",
                &self.url,
                "--database-schema",
                &self.schema,
            ])
            .env("AWS_ACCESS_KEY_ID", "bloodscan-test")
            .env("AWS_SECRET_ACCESS_KEY", "bloodscan-test-secret")
            .env("RUST_LOG", "info");
        command
    }

    /// Runs an admin subcommand, feeding `stdin`; its standard output.
    fn admin(&self, dir: &Path, args: &[&str], stdin: &str) -> String {
        let mut child = self
            .command(dir)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        child
            .stdin
            .take()
            .unwrap()
            .write_all(stdin.as_bytes())
            .unwrap();
        let out = child.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    }
}

fn rand_suffix() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos()
        % 1_000_000_007
}

/// A `bloodscan-server serve` process and the URL it listens on.
struct Replica {
    child: Child,
    base: String,
}

impl Replica {
    fn start(stores: &Stores, dir: &Path) -> Replica {
        std::fs::create_dir_all(dir).unwrap();
        let log = dir.join("server.log");
        let mut child = stores
            .command(dir)
            .args(["serve", "--listen", "127.0.0.1:0", "--lease-s", "10"])
            .args(["--blobs", &format!("s3://bloodscan-test/{}", stores.prefix)])
            .args([
                "--s3-endpoint",
                &stores.endpoint,
                "--s3-region",
                "us-east-1",
            ])
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let base = line
            .trim()
            .strip_prefix("listening on ")
            .unwrap_or_else(|| {
                panic!(
                    "the replica did not start: {line:?}\n{}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                )
            })
            .to_owned();
        Replica { child, base }
    }

    fn kill9(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// An API client logged in on one replica.
struct Api {
    http: reqwest::Client,
    base: String,
    token: String,
}

impl Api {
    async fn login(base: &str) -> Api {
        let http = reqwest::Client::new();
        let token = log_in(&http, base).await;
        Api {
            http,
            base: base.to_owned(),
            token,
        }
    }

    /// The same session, on another replica.
    fn on(&self, base: &str) -> Api {
        Api {
            http: self.http.clone(),
            base: base.to_owned(),
            token: self.token.clone(),
        }
    }

    async fn get(&self, path: &str) -> Value {
        let r = self
            .http
            .get(format!("{}/api/v1{path}", self.base))
            .bearer_auth(&self.token)
            .send()
            .await
            .unwrap();
        assert!(r.status().is_success(), "GET {path}: {}", r.status());
        r.json().await.unwrap()
    }

    async fn submit(&self, columns: u32, rows: u32) -> String {
        let body = SubmitJob {
            spec: spec(columns, rows, "focused:1"),
            idempotency_key: None,
            clinic: None,
        };
        let r = self
            .http
            .post(format!("{}/api/v1/jobs", self.base))
            .bearer_auth(&self.token)
            .json(&body)
            .send()
            .await
            .unwrap();
        assert!(r.status().is_success(), "submit: {}", r.status());
        let v: Value = r.json().await.unwrap();
        v["id"].as_str().unwrap().to_owned()
    }

    /// Polls (real time: the agents are real processes) until `done` holds for every job.
    async fn wait_all(&self, jobs: &[String], limit: Duration, done: impl Fn(&Value) -> bool) {
        let started = Instant::now();
        'poll: loop {
            for job in jobs {
                let view = self.get(&format!("/jobs/{job}")).await;
                if !done(&view) {
                    if started.elapsed() >= limit {
                        let events = self.get(&format!("/jobs/{job}/events")).await;
                        panic!("gave up waiting: {view}\nevents: {events}");
                    }
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    continue 'poll;
                }
            }
            return;
        }
    }

    async fn sites_done(&self, jobs: &[String]) -> u64 {
        let mut done = 0;
        for job in jobs {
            done += self.get(&format!("/jobs/{job}")).await["sites_done"]
                .as_u64()
                .unwrap_or(0);
        }
        done
    }
}

/// An agent config naming `servers` in that order, pinning `ca_file` if given.
fn agent_config(
    dir: &Path,
    name: &str,
    code: &str,
    servers: &[&str],
    ca_file: Option<&Path>,
) -> PathBuf {
    let state_dir = dir.join("agents").join(name);
    std::fs::create_dir_all(&state_dir).unwrap();
    let list = servers
        .iter()
        .map(|s| format!("\"{s}\""))
        .collect::<Vec<_>>()
        .join(", ");
    let mut config = format!(
        "server = [{list}]\nstate_dir = \"{}\"\nenrolment_code = \"{code}\"\nheartbeat_s = 0.5\npoll_s = 1\n",
        state_dir.display()
    );
    if let Some(ca) = ca_file {
        config.push_str(&format!("ca_file = \"{}\"\n", ca.display()));
    }
    config.push_str("[backend]\nkind = \"sim\"\n");
    let path = state_dir.join("agent.toml");
    std::fs::write(&path, config).unwrap();
    path
}

/// How the agents reach the replicas.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Reach {
    /// Each agent lists both replicas' URLs, some A first, some B first.
    Lists,
    /// One HTTPS URL: nginx, with both replicas upstream.
    Proxy,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_killed_mid_scan_loses_no_site_as_its_agents_fail_over() {
    killed_replica(Reach::Lists).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_killed_behind_the_deploy_proxy_loses_no_site() {
    killed_replica(Reach::Proxy).await;
}

/// Three scans on three agents over two replicas; A dies once they are under way.
async fn killed_replica(reach: Reach) {
    let label = match reach {
        Reach::Lists => "replicas",
        Reach::Proxy => "replicas_proxy",
    };
    let Some(stores) = Stores::from_env(label) else {
        return;
    };
    let dir = fresh_dir(label);
    // Users and microscopes go straight into the shared database, as an operator would add them.
    stores.admin(
        &dir.join("admin"),
        &["user", "add", "ada", "--role", "admin"],
        "a long password\n",
    );
    let mut a = Replica::start(&stores, &dir.join("a"));
    let b = Replica::start(&stores, &dir.join("b"));
    let on_a = Api::login(&a.base).await;
    let on_b = on_a.on(&b.base);

    const SITES: u32 = 12;
    let jobs = vec![
        on_a.submit(4, 3).await,
        on_b.submit(4, 3).await,
        on_a.submit(4, 3).await,
    ];
    // With a proxy, nginx spreads the agents' requests over both replicas.
    let tls = dir.join("tls");
    let proxy = (reach == Reach::Proxy).then(|| {
        std::fs::create_dir_all(&tls).unwrap();
        make_ca(&tls, "ca");
        make_server_cert(&tls, "ca");
        let upstream = |base: &str| format!("server {}", base.trim_start_matches("http://"));
        Nginx::start_conf(
            &dir.join("nginx"),
            &tls,
            "bloodscan-replicas.conf",
            &[
                ("server 10.0.0.11:8080", upstream(&a.base)),
                ("server 10.0.0.12:8080", upstream(&b.base)),
            ],
        )
    });
    let via_proxy = proxy
        .as_ref()
        .map(|nginx| format!("https://localhost:{}", nginx.port));
    // Without one, agents split between the replicas: two talk to A first, one to B.
    let mut agents = Vec::new();
    for (name, servers) in [
        ("m1", [a.base.as_str(), b.base.as_str()]),
        ("m2", [a.base.as_str(), b.base.as_str()]),
        ("m3", [b.base.as_str(), a.base.as_str()]),
    ] {
        let code = stores.admin(&dir.join("admin"), &["microscope", "add", name], "");
        let config = match &via_proxy {
            Some(url) => agent_config(
                &dir,
                name,
                code.trim(),
                &[url.as_str()],
                Some(&tls.join("ca.crt")),
            ),
            None => agent_config(&dir, name, code.trim(), &servers, None),
        };
        agents.push(AgentProcess::spawn(&config));
    }

    // Kill A once every job is under way and none is done.
    let started = Instant::now();
    while on_b.sites_done(&jobs).await < 3 {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "no scan got going"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    a.kill9();
    let before = on_b.sites_done(&jobs).await;
    assert!(
        before < u64::from(SITES) * 2,
        "killed too late to test a failover"
    );

    on_b.wait_all(&jobs, Duration::from_secs(300), |v| {
        v["state"] == "succeeded"
    })
    .await;
    for job in &jobs {
        let stacks = on_b.get(&format!("/jobs/{job}/stacks")).await;
        let mut v = Verdict::of(&stacks, SITES, 3);
        v.duplicated = crate::harness::acknowledged_twice(&dir.join("agents"), job);
        assert_eq!(
            (v.once, v.missing, v.duplicated),
            (SITES, vec![], vec![]),
            "{job}"
        );
        // Every image is in the shared bucket: B serves those A received.
        let first = &stacks[0]["images"][0];
        let image = on_b
            .http
            .get(format!(
                "{}/api/v1/blobs/{}",
                on_b.base,
                first.as_str().unwrap()
            ))
            .bearer_auth(&on_b.token)
            .send()
            .await
            .unwrap();
        assert!(image.status().is_success(), "{job}: {}", image.status());
    }
    match reach {
        // The agents that talked to A went on through B.
        Reach::Lists => {
            for agent in &agents[..2] {
                assert!(
                    agent.log().contains("now talking to this server"),
                    "{}",
                    agent.log()
                );
            }
        }
        // nginx found A gone and sent its share to B.
        Reach::Proxy => {
            let errors =
                std::fs::read_to_string(dir.join("nginx/logs/error.log")).unwrap_or_default();
            assert!(
                errors.contains("Connection refused") || errors.contains("upstream"),
                "nginx never noticed A was gone:\n{errors}"
            );
        }
    }
    drop(proxy);
    assert!(
        !dir.join("b").join("blobs").exists(),
        "images went to the bucket, not B's data directory"
    );
}
