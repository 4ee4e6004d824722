//! Starting the framework servers for a Rust test: `tests/openflexure/server.py` (v3, on
//! LabThings-FastAPI) and `server_v2.py` (v2, on LabThings 1.x, in a venv of its own); included
//! by path by the tests that need them, so each crate's tests start them the same way.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// The interpreter with `tests/openflexure/requirements.txt`: `BLOODSCAN_PYTHON` or `python3`.
pub fn python() -> String {
    std::env::var("BLOODSCAN_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// The interpreter with `tests/openflexure/requirements-v2.txt` (LabThings 1.x cannot share a
/// venv with LabThings-FastAPI): `BLOODSCAN_PYTHON_V2` or `python3`.
pub fn python_v2() -> String {
    std::env::var("BLOODSCAN_PYTHON_V2").unwrap_or_else(|_| "python3".into())
}

/// `tests/openflexure/` from a crate directory of the workspace.
pub fn scripts(manifest_dir: &str) -> PathBuf {
    Path::new(manifest_dir).join("../tests/openflexure")
}

/// The framework server, killed (and its settings removed) when dropped.
pub struct Framework {
    child: Child,
    /// Its base URL.
    pub url: String,
    settings: PathBuf,
}

impl Drop for Framework {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.settings);
    }
}

/// Starts the server with `args` on a free loopback port and waits until it listens; fails with
/// the install command if the interpreter lacks the framework.
#[allow(dead_code)] // Not every test that includes this starts both.
pub fn start(manifest_dir: &str, args: &[&str]) -> Framework {
    start_script(
        manifest_dir,
        &python(),
        "server.py",
        "import labthings_fastapi, PIL, numpy, uvicorn",
        "requirements.txt",
        args,
    )
}

/// Starts the v2 server (`server_v2.py`, LabThings 1.x) with `args` as [`start`] does.
#[allow(dead_code)] // Not every test that includes this starts both.
pub fn start_v2(manifest_dir: &str, args: &[&str]) -> Framework {
    start_script(
        manifest_dir,
        &python_v2(),
        "server_v2.py",
        "import labthings, flask, PIL, numpy",
        "requirements-v2.txt",
        args,
    )
}

fn start_script(
    manifest_dir: &str,
    py: &str,
    script: &str,
    imports: &str,
    requirements: &str,
    args: &[&str],
) -> Framework {
    let check = Command::new(py)
        .args(["-c", imports])
        .output()
        .expect("a Python interpreter runs");
    assert!(
        check.status.success(),
        "{py} lacks the framework; install it as .ci/run does: \
         {py} -m pip install -r tests/openflexure/{requirements}\n{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let settings = std::env::temp_dir().join(format!("bloodscan-labthings-{port}"));
    let mut child = Command::new(py)
        .arg(scripts(manifest_dir).join(script))
        .args(["--port", &port.to_string()])
        .args(args)
        .arg("--settings")
        .arg(&settings)
        .stdout(Stdio::piped())
        .spawn()
        .expect("the framework server starts");
    let mut line = String::new();
    let stdout = child.stdout.take().expect("stdout is piped");
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("the framework server says where it listens");
    let url = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("the framework server said {line:?}"))
        .to_string();
    Framework {
        child,
        url,
        settings,
    }
}
