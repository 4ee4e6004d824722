//! Starting `tests/openflexure/server.py` (LabThings-FastAPI) for a Rust test: included by path
//! by the tests that need it, so each crate's tests start it the same way.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// The interpreter with `tests/openflexure/requirements.txt`: `BLOODSCAN_PYTHON` or `python3`.
pub fn python() -> String {
    std::env::var("BLOODSCAN_PYTHON").unwrap_or_else(|_| "python3".into())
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
pub fn start(manifest_dir: &str, args: &[&str]) -> Framework {
    let py = python();
    let check = Command::new(&py)
        .args(["-c", "import labthings_fastapi, PIL, numpy, uvicorn"])
        .output()
        .expect("a Python interpreter runs");
    assert!(
        check.status.success(),
        "{py} lacks the framework; install it as .ci/run does: \
         {py} -m pip install -r tests/openflexure/requirements.txt\n{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let settings = std::env::temp_dir().join(format!("bloodscan-labthings-{port}"));
    let mut child = Command::new(&py)
        .arg(scripts(manifest_dir).join("server.py"))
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
