//! Helpers shared by the agent's integration tests.

use std::process::{Command, Output};

/// Runs the `bloodscan-agent` binary with `args` and waits for it.
pub fn agent(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bloodscan-agent"))
        .args(args)
        .output()
        .expect("bloodscan-agent runs")
}
