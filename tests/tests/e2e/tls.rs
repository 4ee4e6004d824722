//! An agent over HTTPS: the real nginx (Debian's) running `deploy/nginx/bloodscan.conf` in front
//! of the server, with a test CA from the openssl command line. The agent pins that CA; an agent
//! pinning another CA, or trusting only the system's roots, never enrols.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::harness::{AgentProcess, Fleet, Verdict};
use crate::{IMAGES, LIMIT, succeeded};

fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl")
        .current_dir(dir)
        .args(args)
        .output()
        .expect("openssl (Debian's package) is installed by .ci/run");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A CA (`NAME.crt`, `NAME.key`) in `dir`.
pub(crate) fn make_ca(dir: &Path, name: &str) {
    openssl(
        dir,
        &[
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:P-256",
            "-nodes",
            "-days",
            "2",
            "-subj",
            &format!("/CN={name}"),
            "-addext",
            "basicConstraints=critical,CA:TRUE",
            "-addext",
            "keyUsage=critical,keyCertSign,cRLSign",
            "-keyout",
            &format!("{name}.key"),
            "-out",
            &format!("{name}.crt"),
        ],
    );
}

/// `server.crt`/`server.key` for localhost, signed by CA `ca`.
pub(crate) fn make_server_cert(dir: &Path, ca: &str) {
    std::fs::write(
        dir.join("server.ext"),
        "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n\
         extendedKeyUsage=serverAuth\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n",
    )
    .unwrap();
    openssl(
        dir,
        &[
            "req",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:P-256",
            "-nodes",
            "-subj",
            "/CN=localhost",
            "-keyout",
            "server.key",
            "-out",
            "server.csr",
        ],
    );
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            "server.csr",
            "-CA",
            &format!("{ca}.crt"),
            "-CAkey",
            &format!("{ca}.key"),
            "-CAcreateserial",
            "-days",
            "2",
            "-extfile",
            "server.ext",
            "-out",
            "server.crt",
        ],
    );
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// nginx running a deploy config, its addresses and certificates swapped for the test's.
pub(crate) struct Nginx {
    child: Child,
    pub(crate) port: u16,
}

impl Nginx {
    /// `deploy/nginx/bloodscan.conf` in front of the server at `upstream`.
    fn start(dir: &Path, tls: &Path, upstream: &str) -> Nginx {
        Self::start_conf(
            dir,
            tls,
            "bloodscan.conf",
            &[("http://127.0.0.1:8080", format!("http://{upstream}"))],
        )
    }

    /// `deploy/nginx/CONF` with its listening addresses and certificates made the test's, and
    /// the `upstreams` swaps (text in the file, its replacement) applied.
    pub(crate) fn start_conf(
        dir: &Path,
        tls: &Path,
        conf: &str,
        upstreams: &[(&str, String)],
    ) -> Nginx {
        let deploy = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../deploy/nginx")
            .join(conf);
        let site = std::fs::read_to_string(&deploy).unwrap();
        let port = free_port();
        let redirect_port = free_port();
        let swaps = [
            (
                "listen 443 ssl http2;",
                format!("listen 127.0.0.1:{port} ssl http2;"),
            ),
            ("listen [::]:443 ssl http2;", String::new()),
            ("listen 80;", format!("listen 127.0.0.1:{redirect_port};")),
            ("listen [::]:80;", String::new()),
            (
                "/etc/bloodscan/tls/server.crt",
                tls.join("server.crt").display().to_string(),
            ),
            (
                "/etc/bloodscan/tls/server.key",
                tls.join("server.key").display().to_string(),
            ),
        ];
        let mut site = site;
        let upstreams = upstreams.iter().map(|(from, to)| (*from, to.clone()));
        for (from, to) in swaps.into_iter().chain(upstreams) {
            assert!(
                site.contains(from),
                "the deploy config no longer says `{from}`"
            );
            site = site.replace(from, &to);
        }
        std::fs::create_dir_all(dir.join("logs")).unwrap();
        std::fs::write(dir.join("site.conf"), site).unwrap();
        // nginx started by root hands its workers to `nobody`, who cannot enter this directory.
        let root = Command::new("id").arg("-u").output().unwrap().stdout == b"0\n";
        let main = format!(
            "{user}worker_processes 1;\nerror_log {dir}/logs/error.log warn;\npid {dir}/nginx.pid;\n\
             events {{ worker_connections 256; }}\n\
             http {{\n  access_log {dir}/logs/access.log;\n  client_body_temp_path {dir}/body;\n\
             proxy_temp_path {dir}/proxy;\n  fastcgi_temp_path {dir}/fastcgi;\n\
             uwsgi_temp_path {dir}/uwsgi;\n  scgi_temp_path {dir}/scgi;\n  include {dir}/site.conf;\n}}\n",
            user = if root { "user root;\n" } else { "" },
            dir = dir.display(),
        );
        std::fs::write(dir.join("nginx.conf"), main).unwrap();
        let bin = if Path::new("/usr/sbin/nginx").exists() {
            "/usr/sbin/nginx"
        } else {
            "nginx"
        };
        let child = Command::new(bin)
            .arg("-p")
            .arg(dir)
            .arg("-c")
            .arg(dir.join("nginx.conf"))
            .args(["-g", "daemon off;"])
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("nginx (Debian's package) is installed by .ci/run");
        let deadline = Instant::now() + Duration::from_secs(10);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(Instant::now() < deadline, "nginx did not listen on {port}");
            std::thread::sleep(Duration::from_millis(20));
        }
        Nginx { child, port }
    }
}

impl Drop for Nginx {
    fn drop(&mut self) {
        // SIGTERM: the master stops its workers; a SIGKILL would leave them holding the port.
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let _ = self.child.wait();
    }
}

/// Points an agent config at `server`, pinning `ca_file` if given.
pub(crate) fn retarget(config: &Path, server: &str, ca_file: Option<PathBuf>) {
    let text = std::fs::read_to_string(config).unwrap();
    let mut lines: Vec<String> = text
        .lines()
        .map(|l| {
            if l.starts_with("server = ") {
                format!("server = \"{server}\"")
            } else {
                l.to_owned()
            }
        })
        .collect();
    if let Some(ca) = ca_file {
        lines.insert(1, format!("ca_file = \"{}\"", ca.display()));
    }
    std::fs::write(config, lines.join("\n") + "\n").unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_scans_over_https_through_the_deploy_proxy_and_pins_its_ca() {
    let fleet = Fleet::start("tls", |config| {
        config.trusted_proxies = vec!["127.0.0.1".parse().unwrap()];
    })
    .await;
    let tls = fleet.dir.join("tls");
    std::fs::create_dir_all(&tls).unwrap();
    make_ca(&tls, "clinic-ca");
    make_ca(&tls, "other-ca");
    make_server_cert(&tls, "clinic-ca");
    let upstream = fleet.base.trim_start_matches("http://").to_owned();
    let nginx = Nginx::start(&fleet.dir.join("nginx"), &tls, &upstream);
    let https = format!("https://localhost:{}", nginx.port);

    // Pinned to another CA, or trusting only the system's roots: the handshake fails, so the
    // enrolment code is never sent, and the agent says why.
    let mut refused = Vec::new();
    for (name, ca) in [
        ("wrong-ca", Some(tls.join("other-ca.crt"))),
        ("system-roots", None),
    ] {
        let config = fleet.microscope(name).await;
        retarget(&config, &https, ca);
        refused.push((AgentProcess::spawn(&config), config));
    }

    let job = fleet.submit(2, 2).await;
    let config = fleet.microscope("pinned").await;
    retarget(&config, &https, Some(tls.join("clinic-ca.crt")));
    let agent = AgentProcess::spawn(&config);
    let view = fleet.wait_for(&job, LIMIT, succeeded).await;
    assert_eq!(view["microscope"], "pinned", "{view}");
    assert_eq!(fleet.check(&job, 4, IMAGES).await, Verdict::all_once(4));
    // Every request of the scan went through the proxy.
    let access = std::fs::read_to_string(fleet.dir.join("nginx/logs/access.log")).unwrap();
    assert!(
        access.contains("PUT /api/v1/jobs/"),
        "no upload through nginx"
    );

    for (process, config) in &refused {
        let deadline = Instant::now() + Duration::from_secs(30);
        while !process.log().contains("certificate") {
            assert!(
                Instant::now() < deadline,
                "no certificate error in {}:\n{}",
                config.display(),
                process.log()
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let token = config.parent().unwrap().join("token");
        assert!(
            !token.exists(),
            "{} enrolled through an untrusted certificate",
            config.display()
        );
    }
    drop(agent);
    drop(refused);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ca_file_on_a_plain_http_server_is_a_config_error() {
    let fleet = Fleet::start("tls-config", |_| {}).await;
    let config = fleet.microscope("m").await;
    let ca = fleet.dir.join("ca.crt");
    std::fs::write(&ca, "not a certificate").unwrap();
    retarget(&config, &fleet.base, Some(ca));
    let mut agent = AgentProcess::spawn(&config);
    let status = agent.child.wait().unwrap();
    assert!(!status.success());
    assert!(agent.log().contains("not https://"), "{}", agent.log());
}
