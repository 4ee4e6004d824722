//! A scan on the simulator: grid, save policy, OpenFlexure names and metadata, bad plans.

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use bloodscan_microscope::hardware::{Stage, Steps3};
use bloodscan_microscope::procedures::scan::{SavePolicy, ScanPlan};
use bloodscan_sim::SimMicroscope;
use bloodscan_sim::scenario::Scenario;

fn plan(nx: u32, ny: u32) -> ScanPlan {
    ScanPlan {
        nx,
        ny,
        overlap: 0.4,
        fov_um: (140.0, 105.0),
        xy_step_um: 0.088,
        centre: Steps3::default(),
    }
}

#[test]
fn the_grid_is_a_snake_stepped_by_the_field_less_the_overlap() {
    let travel = SimMicroscope::new(Scenario::default_blood())
        .stage()
        .travel();
    let sites = plan(3, 2).sites(&travel).unwrap();
    let xs: Vec<i64> = sites.iter().map(|p| p.x_steps).collect();
    let step = (140.0f64 * 0.6 / 0.088).round() as i64;
    assert_eq!(xs, vec![-step, 0, step, step, 0, -step]);
    assert_eq!(
        sites[3].y_steps - sites[0].y_steps,
        (105.0f64 * 0.6 / 0.088).round() as i64
    );
    // Larger than the 12 mm travel, or absurd: refused before any motion.
    // Not `expect_err`: on failure it would print every site of the grid.
    let refusal = |p: ScanPlan| match p.sites(&travel) {
        Ok(sites) => panic!("a plan of {} sites was accepted", sites.len()),
        Err(e) => e.to_string(),
    };
    assert!(refusal(plan(200, 200)).contains("sites"));
    // 150 sites of 84 µm span 12.5 mm: more than the 12 mm travel.
    assert!(refusal(plan(150, 60)).contains("travel"));
    assert!(plan(95, 95).sites(&travel).is_ok());
    assert!(
        ScanPlan {
            overlap: 1.0,
            ..plan(2, 2)
        }
        .sites(&travel)
        .is_err()
    );
    assert_eq!(
        "focused:2".parse::<SavePolicy>().unwrap(),
        SavePolicy::Focused { plus_minus: 2 }
    );
    assert!("some".parse::<SavePolicy>().is_err());
}
