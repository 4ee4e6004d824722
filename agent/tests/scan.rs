//! A scan on the simulator: grid, save policy, OpenFlexure names and metadata, bad plans.

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use bloodscan_agent::hardware::{Stage, Steps3};
use bloodscan_agent::procedures::scan::{SavePolicy, ScanPlan};
use bloodscan_agent::sim::SimMicroscope;
use bloodscan_agent::sim::scenario::Scenario;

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

#[test]
fn sim_scan_writes_openflexure_named_stills_with_their_positions() {
    let dir = std::env::temp_dir().join(format!("bloodscan-scan-{}", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_bloodscan-agent"))
        .args([
            "sim",
            "scan",
            "--nx",
            "2",
            "--ny",
            "1",
            "--save",
            "focused:1",
            "--out",
            dir.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let scan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("scan.json")).unwrap()).unwrap();
    assert_eq!(scan["sites"].as_array().unwrap().len(), 2);
    let mut images: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "jpeg"))
        .collect();
    images.sort();
    assert_eq!(images.len(), 6, "{images:?}");
    let mut focused = 0;
    for path in &images {
        let name = path.file_stem().unwrap().to_str().unwrap();
        let xyz: Vec<i64> = name.split('_').map(|v| v.parse().unwrap()).collect();
        let bytes = std::fs::read(path).unwrap();
        let exif = exif::Reader::new()
            .read_from_container(&mut std::io::Cursor::new(&bytes))
            .unwrap();
        let field = exif
            .get_field(exif::Tag::UserComment, exif::In::PRIMARY)
            .unwrap();
        let exif::Value::Undefined(raw, _) = &field.value else {
            panic!()
        };
        let meta: serde_json::Value = serde_json::from_slice(&raw[8..]).unwrap();
        let pos = &meta["instrument"]["state"]["stage"]["position"];
        assert_eq!(
            [
                pos["x"].as_i64().unwrap(),
                pos["y"].as_i64().unwrap(),
                pos["z"].as_i64().unwrap()
            ],
            [xyz[0], xyz[1], xyz[2]]
        );
        focused += usize::from(meta["bloodscan"]["focused"].as_bool().unwrap());
    }
    assert_eq!(focused, 2, "one focused image per site");
    std::fs::remove_dir_all(&dir).unwrap();
}
