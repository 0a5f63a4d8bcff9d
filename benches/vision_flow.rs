//! Criterion benchmarks of stage 1 and of RANSAC at the service's frame size (640×480).
//!
//! Run briefly: `cargo bench --bench vision_flow` (10 samples each). Inputs are synthetic so the bench
//! needs no data set: a smooth multi-scale texture and a copy warped by a small homography.

use changedet::vision::flow::{DisFrame, DisParams, FlowField, dense_flow};
use changedet::vision::ransac::{Correspondence, Homography, RansacConfig, estimate_homography};
use changedet::vision::uncertainty::{UncertaintyParams, align};
use changedet::vision::warp::warp;
use changedet::vision::{GrayImage, RgbImage};
use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use std::time::Duration;

const W: usize = 640;
const H: usize = 480;

fn texture(x: f32, y: f32) -> f32 {
    (0..24)
        .map(|k| {
            let kf = k as f32;
            let (freq, ang) = (0.02 + 0.02 * kf, kf * 2.399_963);
            0.3 / (kf + 3.0).sqrt() * (freq * (ang.cos() * x + ang.sin() * y) + kf * kf * 0.37).sin()
        })
        .sum::<f32>()
        + 0.5
}

fn homography() -> Homography {
    Homography(nalgebra::Matrix3::new(1.01, 0.01, 6.0, -0.01, 0.99, -3.0, 2e-5, -1e-5, 1.0))
}

fn pair() -> (GrayImage, GrayImage) {
    let h = homography();
    let source = GrayImage::from_fn(W, H, |x, y| texture(x as f32, y as f32));
    let target = GrayImage::from_fn(W, H, |x, y| {
        let q = h.apply([x as f64, y as f64]).expect("finite");
        texture(q[0] as f32, q[1] as f32)
    });
    (target, source)
}

fn matches(n: usize) -> Vec<Correspondence> {
    let h = homography();
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|i| {
            let from = [next() * W as f64, next() * H as f64];
            let to = if i % 10 < 3 { [next() * W as f64, next() * H as f64] } else { h.apply(from).expect("finite") };
            Correspondence { from, to: [to[0] + next() - 0.5, to[1] + next() - 0.5] }
        })
        .collect()
}

fn benches(c: &mut Criterion) {
    let (target, source) = pair();
    let params = DisParams::default();
    c.bench_function("dense_flow 640x480 one direction", |b| {
        b.iter(|| dense_flow(black_box(&target), black_box(&source), None, &params))
    });
    c.bench_function("dis_frames 640x480 both pyramids", |b| {
        b.iter(|| DisFrame::pair(black_box(&target), black_box(&source), &params))
    });
    let unc = UncertaintyParams::default();
    c.bench_function("align 640x480 fwd+bwd+uncertainty", |b| {
        b.iter(|| align(black_box(&target), black_box(&source), None, &params, &unc).expect("same size"))
    });
    let rgb = RgbImage::from_fn(W, H, |x, y| {
        let v = texture(x as f32, y as f32);
        [v, 0.5 * v, 1.0 - v]
    });
    let flow = FlowField::from_fn(W, H, |x, y| [1.5 + 0.01 * x as f32, -0.7 + 0.005 * y as f32]);
    c.bench_function("warp rgb 640x480", |b| b.iter(|| warp(black_box(&rgb), black_box(&flow)).expect("non-empty")));
    let m = matches(1200);
    let cfg = RansacConfig::default();
    c.bench_function("ransac homography 1200 matches 30% outliers", |b| {
        b.iter(|| estimate_homography(black_box(&m), &cfg).expect("consensus"))
    });
}

criterion_group! {
    name = vision;
    config = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    targets = benches
}
criterion_main!(vision);
