//! Wall-clock time of a 100-site `smart` evaluation on this machine (budget: 3 minutes).
//!
//! `cargo bench -p bloodscan-sim --bench evaluate_100` prints the time, its ratio to the
//! budget, and the evaluation's own figures.

// A benchmark may panic on its own fixed inputs: that is a broken benchmark, not bad input.
#![allow(clippy::expect_used)]

use std::time::Instant;

use bloodscan_protocol::Method;
use bloodscan_sim::evaluate::{EvalMethod, evaluate};
use bloodscan_sim::scenario::Scenario;

const BUDGET_S: f64 = 180.0;

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` passes nothing to run quickly.
    let sites = if std::env::args().any(|a| a == "--bench") {
        100
    } else {
        2
    };
    let t0 = Instant::now();
    let (_, _, s) = evaluate(
        &Scenario::default_blood(),
        EvalMethod::Scan(Method::Smart),
        sites,
        1,
        |_, _| {},
    )
    .expect("evaluation runs");
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "smart evaluation, {sites} sites: {wall:.1} s wall ({:.2} of the {BUDGET_S:.0} s budget)",
        wall / BUDGET_S
    );
    println!(
        "  central three {:.3}, p95 focus error {:.3} µm, {:.1} min per 10x10x9 scan",
        s.central_three_fraction, s.focus_error_um.p95, s.modelled_min_per_10x10_scan
    );
}
