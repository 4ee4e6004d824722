//! Every metric at the two OpenFlexure capture sizes, in pixels per second.
//!
//! `cargo bench -p bloodscan-focus` prints throughput as elements/s (= pixels/s). The group
//! `rgb8-in` includes the RGB8 → grey conversion, as the side-by-side comparison with
//! OpenFlexure's NumPy path does (`cargo run --release -p bloodscan-focus --example vs_openflexure`).

// A benchmark may panic on its own fixed inputs: that is a broken benchmark, not bad input.
#![allow(clippy::expect_used)]

use std::hint::black_box;

use bloodscan_focus::{GreyImage, Metric};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};

/// Deterministic textured RGB8: overlapping soft discs on a light background plus pixel noise.
fn textured_rgb(width: usize, height: usize) -> Vec<u8> {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut out = Vec::with_capacity(width * height * 3);
    for y in 0..height {
        for x in 0..width {
            let cell = ((x / 23 + y / 17) % 3) as u8 * 40;
            let noise = (next() % 16) as u8;
            out.extend_from_slice(&[
                200 - cell + noise,
                170 - cell / 2 + noise,
                190 - cell + noise,
            ]);
        }
    }
    out
}

fn metrics(c: &mut Criterion) {
    for (w, h) in [(832usize, 624usize), (3280, 2464)] {
        let rgb = textured_rgb(w, h);
        let grey = GreyImage::from_rgb8(w, h, &rgb).expect("valid size");
        let mut group = c.benchmark_group(format!("grey-{w}x{h}"));
        group.throughput(Throughput::Elements((w * h) as u64));
        if w > 1000 {
            group.sample_size(20);
        }
        for m in Metric::ALL.into_iter().filter(|m| !m.needs_encoded_frame()) {
            group.bench_with_input(BenchmarkId::from_parameter(m), &grey, |b, g| {
                b.iter(|| m.score(black_box(g)))
            });
        }
        group.finish();

        let mut group = c.benchmark_group(format!("rgb8-in-{w}x{h}"));
        group.throughput(Throughput::Elements((w * h) as u64));
        if w > 1000 {
            group.sample_size(20);
        }
        group.bench_function("grey-conversion", |b| {
            b.iter(|| GreyImage::from_rgb8(w, h, black_box(&rgb)))
        });
        for m in [Metric::Laplacian, Metric::LaplacianOfm] {
            group.bench_function(BenchmarkId::from_parameter(m), |b| {
                b.iter(|| m.score_rgb8(w, h, black_box(&rgb)))
            });
        }
        group.finish();

        let jpeg = encode(&rgb, w, h);
        let mut group = c.benchmark_group(format!("jpeg-in-{w}x{h}"));
        group.throughput(Throughput::Elements((w * h) as u64));
        group.sample_size(10);
        group.bench_function("jpeg-size", |b| {
            b.iter(|| Metric::JpegSize.score_jpeg(black_box(&jpeg), 1))
        });
        group.bench_function("decode+bin2+laplacian", |b| {
            b.iter(|| Metric::Laplacian.score_jpeg(black_box(&jpeg), 2))
        });
        group.finish();
    }
}

fn encode(rgb: &[u8], w: usize, h: usize) -> Vec<u8> {
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 75)
        .encode(rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
        .expect("encodes");
    out
}

criterion_group!(benches, metrics);
criterion_main!(benches);
