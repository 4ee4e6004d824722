//! A real server in-process and real agent processes on the simulator, over loopback HTTP, and
//! the checker that classifies every expected stack as stored once, missing or duplicated. Shared by the end-to-end tests and the agent bench.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use bloodscan_protocol::api::{Grid, JobSpec, StackSpec, SubmitJob, Target};
use bloodscan_server::admin::NewRoles;
use bloodscan_server::auth::GlobalRole;
use bloodscan_server::clock::SystemClock;
use bloodscan_server::jobs::Access;
use bloodscan_server::{RunningServer, ServerConfig};
use serde_json::{Value, json};

pub fn fresh_dir(label: &str) -> PathBuf {
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("e2e")
        .join(format!(
            "{label}-{}-{}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::SeqCst)
        ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The agent binary cargo built beside this test (`cargo test --workspace` builds it).
pub fn agent_bin() -> PathBuf {
    workspace_bin("bloodscan-agent")
}

/// A workspace binary cargo built beside this test (`cargo test --workspace` builds them all).
pub fn workspace_bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let bin = exe.parent().unwrap().parent().unwrap().join(name);
    assert!(
        bin.exists(),
        "{} is missing: run the workspace's tests (cargo test --workspace) so cargo builds it",
        bin.display()
    );
    bin
}

/// A session token for the tests' admin, `ada`, from the server at `base`.
pub async fn log_in(http: &reqwest::Client, base: &str) -> String {
    let r: Value = http
        .post(format!("{base}/api/v1/sessions"))
        .json(&json!({"username": "ada", "password": "a long password"}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    r["token"].as_str().unwrap().to_owned()
}

pub struct Fleet {
    pub dir: PathBuf,
    pub config: ServerConfig,
    pub server: Option<RunningServer>,
    pub base: String,
    pub http: reqwest::Client,
    pub token: String,
}

impl Fleet {
    pub async fn start(label: &str, tweak: impl FnOnce(&mut ServerConfig)) -> Fleet {
        // The server's warnings and errors show in a failing test's output.
        let _ = tracing_subscriber::fmt()
            .with_env_filter("warn")
            .with_test_writer()
            .try_init();
        let dir = fresh_dir(label);
        let mut config = ServerConfig::new(dir.join("server"));
        config.listen = "127.0.0.1:0".parse().unwrap();
        config.reap_every = Duration::from_millis(200);
        tweak(&mut config);
        let server = bloodscan_server::start(config.clone()).await.unwrap();
        // Later restarts reuse the port the first start got.
        config.listen = server.addr;
        let base = format!("http://{}", server.addr);
        bloodscan_server::admin::add_user(
            server.state.accounts.as_ref(),
            &SystemClock,
            "ada",
            NewRoles::global(GlobalRole::Admin),
            "a long password",
        )
        .await
        .unwrap();
        let http = reqwest::Client::new();
        let token = log_in(&http, &base).await;
        Fleet {
            dir,
            config,
            server: Some(server),
            base,
            http,
            token,
        }
    }

    fn state(&self) -> &bloodscan_server::AppState {
        &self.server.as_ref().unwrap().state
    }

    pub async fn stop_server(&mut self) {
        self.server.take().unwrap().stop().await.unwrap();
    }

    pub async fn restart_server(&mut self) {
        self.server = Some(bloodscan_server::start(self.config.clone()).await.unwrap());
    }

    /// Registers a microscope and writes its agent config; returns the config path.
    pub async fn microscope(&self, name: &str) -> PathBuf {
        let enrolment = bloodscan_server::admin::add_microscope(
            self.state().accounts.as_ref(),
            &SystemClock,
            name,
            None,
        )
        .await
        .unwrap();
        let state_dir = self.dir.join("agents").join(name);
        std::fs::create_dir_all(&state_dir).unwrap();
        let config = format!(
            "server = \"{}\"\nstate_dir = \"{}\"\nenrolment_code = \"{}\"\nheartbeat_s = 0.5\npoll_s = 1\n[backend]\nkind = \"sim\"\n",
            self.base,
            state_dir.display(),
            enrolment.enrolment_code
        );
        let path = state_dir.join("agent.toml");
        std::fs::write(&path, config).unwrap();
        path
    }

    pub async fn submit(&self, columns: u32, rows: u32) -> String {
        self.submit_with(columns, rows, "focused:1").await
    }

    pub async fn submit_with(&self, columns: u32, rows: u32, save_policy: &str) -> String {
        let spec = spec(columns, rows, save_policy);
        let user = Access::admin(1, "ada");
        let (job, _) = self
            .state()
            .queue
            .submit(
                &user,
                SubmitJob {
                    spec,
                    idempotency_key: None,
                    clinic: None,
                },
            )
            .await
            .unwrap();
        job.id
    }

    pub async fn api(&self, path: &str) -> Value {
        self.http
            .get(format!("{}/api/v1{path}", self.base))
            .bearer_auth(&self.token)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    }

    pub async fn post(&self, path: &str, body: Value) -> reqwest::StatusCode {
        self.http
            .post(format!("{}/api/v1{path}", self.base))
            .bearer_auth(&self.token)
            .json(&body)
            .send()
            .await
            .unwrap()
            .status()
    }

    /// Waits (real time: agents are real processes) until `done(job)` holds, up to `limit`.
    pub async fn wait_for(
        &self,
        job: &str,
        limit: Duration,
        done: impl Fn(&Value) -> bool,
    ) -> Value {
        let started = Instant::now();
        loop {
            let view = self.api(&format!("/jobs/{job}")).await;
            if done(&view) {
                return view;
            }
            if started.elapsed() >= limit {
                // The job's event log says which attempt ended how, for whoever reads the failure.
                let events = self.api(&format!("/jobs/{job}/events")).await;
                panic!("gave up waiting: {view}\nevents: {events}");
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Every expected site of `job`: stored once, missing, or duplicated (by site and by image).
    pub async fn check(&self, job: &str, sites: u32, images_per_site: usize) -> Verdict {
        let stacks = self.api(&format!("/jobs/{job}/stacks")).await;
        let mut verdict = Verdict::of(&stacks, sites, images_per_site);
        verdict.duplicated = acknowledged_twice(&self.dir.join("agents"), job);
        verdict
    }
}

/// The end-to-end tests' scan: smart stacks of nine images 10 steps apart, 40 % overlap.
pub fn spec(columns: u32, rows: u32, save_policy: &str) -> JobSpec {
    JobSpec {
        sample_id: "E2E".into(),
        target: Target::Objective("100x-oil".into()),
        grid: Grid {
            columns,
            rows,
            overlap: 0.4,
        },
        stack: StackSpec {
            images: 9,
            dz_steps: 10,
        },
        method: bloodscan_protocol::Method::Smart,
        save_policy: save_policy.parse().unwrap(),
        priority: 0,
        max_failed_sites_in_a_row: bloodscan_protocol::DEFAULT_MAX_FAILED_SITES_IN_A_ROW,
        sites: None,
    }
}

/// The sites of `job` that the server acknowledged as newly stored more than once, from every
/// agent's log under `agents_dir` (`agents/NAME/agent.log`; each acknowledgement is a line).
/// `UNIQUE (job_id, site_index)` makes a second row impossible, so counting rows could never
/// find a duplicate; a second "new" acknowledgement is what a double store looks like.
pub fn acknowledged_twice(agents_dir: &std::path::Path, job: &str) -> Vec<u32> {
    let mut new: BTreeMap<u32, u32> = BTreeMap::new();
    let field = |line: &str, name: &str| -> Option<String> {
        let at = line.find(&format!(" {name}="))? + name.len() + 2;
        let value = line[at..].split(' ').next()?;
        Some(value.trim_matches('"').to_owned())
    };
    for entry in std::fs::read_dir(agents_dir)
        .into_iter()
        .flatten()
        .flatten()
    {
        let log = std::fs::read_to_string(entry.path().join("agent.log")).unwrap_or_default();
        for line in log.lines().filter(|l| l.contains("stack acknowledged")) {
            if field(line, "job_id").as_deref() == Some(job)
                && field(line, "duplicate").as_deref() == Some("false")
                && let Some(site) = field(line, "site_index").and_then(|s| s.parse().ok())
            {
                *new.entry(site).or_default() += 1;
            }
        }
    }
    new.into_iter()
        .filter(|&(_, n)| n > 1)
        .map(|(site, _)| site)
        .collect()
}

impl Verdict {
    /// Classifies every expected site in a job's stack list (`GET /jobs/{id}/stacks`); the
    /// duplicates come from the agents' acknowledgements ([`acknowledged_twice`]).
    pub fn of(stacks: &Value, sites: u32, images_per_site: usize) -> Verdict {
        let mut stored = std::collections::BTreeSet::new();
        let mut images_ok = true;
        for s in stacks.as_array().unwrap() {
            stored.insert(s["site_index"].as_u64().unwrap() as u32);
            images_ok &= s["images"].as_array().unwrap().len() == images_per_site;
        }
        let mut verdict = Verdict {
            once: 0,
            missing: vec![],
            duplicated: vec![],
            images_ok,
        };
        for site in 0..sites {
            if stored.contains(&site) {
                verdict.once += 1;
            } else {
                verdict.missing.push(site);
            }
        }
        verdict
    }
}

#[derive(Debug, PartialEq)]
pub struct Verdict {
    pub once: u32,
    pub missing: Vec<u32>,
    pub duplicated: Vec<u32>,
    pub images_ok: bool,
}

impl Verdict {
    pub fn all_once(sites: u32) -> Verdict {
        Verdict {
            once: sites,
            missing: vec![],
            duplicated: vec![],
            images_ok: true,
        }
    }
}

/// A running agent process.
pub struct AgentProcess {
    pub child: Child,
    pub config: PathBuf,
}

impl AgentProcess {
    pub fn spawn(config: &PathBuf) -> AgentProcess {
        let log = std::fs::File::create(config.with_extension("log")).unwrap();
        let child = Command::new(agent_bin())
            .args(["run", "--config"])
            .arg(config)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap();
        AgentProcess {
            child,
            config: config.clone(),
        }
    }

    pub fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .args([signal, &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
    }

    pub fn kill9(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.config.with_extension("log")).unwrap_or_default()
    }
}

impl Drop for AgentProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A device double started from the command line (`bloodscan-agent sim serve-…`), with the
/// lines it printed first (the pty path, the URL).
pub struct DoubleProcess {
    pub child: Child,
    pub lines: Vec<String>,
}

impl DoubleProcess {
    /// Runs `bloodscan-agent sim ARGS…` and reads its first `lines` lines of stdout.
    pub fn spawn(args: &[&str], lines: usize) -> DoubleProcess {
        use std::io::BufRead;
        let mut child = Command::new(agent_bin())
            .arg("sim")
            .args(args)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
        let lines = (0..lines)
            .map(|_| {
                let mut line = String::new();
                out.read_line(&mut line).unwrap();
                line.trim().to_string()
            })
            .collect();
        DoubleProcess { child, lines }
    }

    /// The `[backend]` table for a `serve-sangaboard --camera-listen` double: its pty and its
    /// camera.
    pub fn sangaboard_backend(&self) -> String {
        format!(
            "kind = \"sangaboard\"\nport = \"{}\"\ncamera_url = \"{}\"\n",
            self.lines[0], self.lines[1]
        )
    }
}

impl Drop for DoubleProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Puts a device's `[backend]` table in an agent config, in place of the simulator's.
pub fn set_backend(config: &PathBuf, backend: &str) {
    let text = std::fs::read_to_string(config).unwrap();
    let mut text = text.replace("[backend]\nkind = \"sim\"\n", "");
    text.push_str("\n[backend]\n");
    text.push_str(backend);
    std::fs::write(config, text).unwrap();
}
