//! Starting the `bloodscan-server` binary for tests and benches: `serve` on a free loopback port,
//! waiting for the one line it prints when it listens, and its admin commands.
// Each test or bench that includes this file uses part of it.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};

/// Runs `bin --data-dir data serve --listen 127.0.0.1:0` (warnings only) with `stderr` as given,
/// and returns the process once it listens, with its base URL (`http://127.0.0.1:PORT`).
pub fn serve(bin: &str, data: &Path, stderr: Stdio) -> (Child, String) {
    serve_with(bin, data, &[], &[], stderr)
}

/// [`serve`] with more `serve` arguments and environment variables.
pub fn serve_with(
    bin: &str,
    data: &Path,
    args: &[&str],
    envs: &[(&str, &str)],
    stderr: Stdio,
) -> (Child, String) {
    let mut child = Command::new(bin)
        .arg("--data-dir")
        .arg(data)
        .args(["serve", "--listen", "127.0.0.1:0"])
        // Every client of a test or bench connects from loopback: the per-address cap would
        // count a fleet of simulated agents as one client (`limits.rs` tests the cap itself).
        .args(["--max-connections-per-address", "100000"])
        .args(args)
        .envs(envs.iter().copied())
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

/// Runs `bin --data-dir data ARGS…` with `stdin` as its input; its output and status.
pub fn run(bin: &str, data: &Path, args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new(bin)
        .arg("--data-dir")
        .arg(data)
        .args(args)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the server binary starts");
    child
        .stdin
        .take()
        .expect("stdin is piped")
        .write_all(stdin.as_bytes())
        .expect("the command reads its input");
    child.wait_with_output().expect("the command ends")
}
