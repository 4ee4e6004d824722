//! Wall-clock time of the scenario suite (`sim/scenarios/`, `smart`, 100 sites each), with the
//! suite's table: the figures each scenario must meet are in the table, the time is here.
//!
//! `cargo bench -p bloodscan-sim --bench evaluate_suite` runs it; under `cargo test --benches`
//! it runs two sites of two scenarios, to show it still works.

// A benchmark may panic on its own fixed inputs: that is a broken benchmark, not bad input.
#![allow(clippy::expect_used)]

use std::path::Path;
use std::time::Instant;

use bloodscan_protocol::Method;
use bloodscan_sim::evaluate::EvalMethod;
use bloodscan_sim::suite;

fn main() {
    let bench = std::env::args().any(|a| a == "--bench");
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios");
    let out = std::env::temp_dir().join(format!("bloodscan-evaluate-suite-{}", std::process::id()));
    let (dir, sites) = if bench {
        (dir, 100)
    } else {
        // Two scenarios, two sites: a smoke run.
        let small = out.join("scenarios");
        std::fs::create_dir_all(&small).expect("a temporary directory");
        for name in ["default.toml", "empty.toml"] {
            std::fs::copy(dir.join(name), small.join(name)).expect("the scenario copies");
        }
        (small, 2)
    };
    let t0 = Instant::now();
    let rows = suite::run(
        &dir,
        EvalMethod::Scan(Method::Smart),
        sites,
        1,
        bloodscan_sim::evaluate::StackShape::default(),
        &out,
        |_, _, _| {},
    )
    .expect("the suite runs");
    let wall_s = t0.elapsed().as_secs_f64();
    println!("{}", suite::table(&rows));
    println!(
        "scenario suite, {} scenarios × {sites} sites: {wall_s:.0} s wall, {:.1} s per scenario",
        rows.len(),
        wall_s / rows.len().max(1) as f64
    );
    let _ = std::fs::remove_dir_all(&out);
}
