//! Helpers shared by the agent's integration tests.

use std::process::{Command, Output};

/// Runs the `bloodscan-agent` binary with `args` and waits for it.
#[allow(dead_code)] // Not every test file runs the binary.
pub fn agent(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bloodscan-agent"))
        .args(args)
        .output()
        .expect("bloodscan-agent runs")
}

/// Asserts a refusal as the conventions require: exit `code`, one stderr line naming `needle`,
/// no panic. Returns the line.
#[allow(dead_code)] // Not every test file checks refusals.
pub fn assert_refused(out: &Output, code: i32, needle: &str) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(code), "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(stderr.contains(needle), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    stderr
}

/// The value of the single `PATH<TAB>VALUE` line a `sharpness` run printed.
#[allow(dead_code)] // Only the sharpness tests score files.
pub fn single_value(out: &Output) -> f64 {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.trim();
    let (_, value) = line.split_once('\t').expect("PATH<TAB>VALUE");
    value.parse().expect("a number")
}
