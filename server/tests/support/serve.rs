//! Starting the `bloodscan-server` binary for tests and benches: `serve` on a free loopback port,
//! waiting for the one line it prints when it listens.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

/// Runs `bin --data-dir data serve --listen 127.0.0.1:0` (warnings only) with `stderr` as given,
/// and returns the process once it listens, with its base URL (`http://127.0.0.1:PORT`).
pub fn serve(bin: &str, data: &Path, stderr: Stdio) -> (Child, String) {
    let mut child = Command::new(bin)
        .arg("--data-dir")
        .arg(data)
        .args(["serve", "--listen", "127.0.0.1:0"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .expect("the server binary starts");
    let mut line = String::new();
    let stdout = child.stdout.take().expect("stdout is piped");
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("the server prints where it listens");
    let base = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("the server's first line was {line:?}"))
        .to_owned();
    (child, base)
}
