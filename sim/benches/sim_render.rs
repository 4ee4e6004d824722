//! Simulated camera speed: a preview frame, an 832×624 still and a full-resolution still, each
//! rendered at a defocus and JPEG-encoded (targets: 5 ms, 20 ms, 300 ms).

// A benchmark may panic on its own fixed inputs: that is a broken benchmark, not bad input.
#![allow(clippy::expect_used)]

use bloodscan_microscope::hardware::{Camera, Resolution, Stage, Steps3};
use bloodscan_sim::{SimMicroscope, scenario::Scenario};
use criterion::{Criterion, criterion_group, criterion_main};

fn render(c: &mut Criterion) {
    let microscope = SimMicroscope::new(Scenario::default_blood());
    let (mut stage, mut camera) = (microscope.stage(), microscope.camera());
    // 3 µm above focus: a typical stack image, with both blur terms active.
    let z = (microscope.truth().focus_motor_z_steps() + 60.0) as i64;
    stage.move_to(Steps3::new(0, 0, z), 60.0).expect("moves");
    let mut group = c.benchmark_group("sim-camera");
    group.bench_function("preview-320x240", |b| {
        b.iter(|| camera.next_preview_frame().expect("frame"))
    });
    group.bench_function("still-832x624", |b| {
        b.iter(|| {
            camera
                .capture_still(Resolution::DOWNSAMPLED)
                .expect("still")
        })
    });
    group.sample_size(10);
    group.bench_function("still-3280x2464", |b| {
        b.iter(|| camera.capture_still(Resolution::FULL).expect("still"))
    });
    group.finish();
}

criterion_group!(benches, render);
criterion_main!(benches);
