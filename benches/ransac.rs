//! RANSAC homography in the attention stage's regime: the mutual nearest neighbours of a 30×40 descriptor
//! grid (here 500 matched cell centres, noise ±2 px on the inliers) against a reference that overlaps the
//! live view well (70 % inliers: the adaptive budget stops early) and one that barely does (10 %: the
//! budget of `AttentionParams::default()` runs out). Stage 2 runs this once per reference of the sequence.
//!
//! `cargo bench --bench ransac`

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use std::hint::black_box;

use changedet::vision::attention::AttentionParams;
use changedet::vision::ransac::{Correspondence, Homography, estimate_homography};
use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn matches(inlier_share: f64, seed: u64) -> Vec<Correspondence> {
    let h = Homography(Matrix3::new(0.97, -0.03, 21.0, 0.02, 1.01, -9.0, -4e-5, 2e-5, 1.0));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..500)
        .map(|_| {
            let from = [rng.random_range(8.0..632.0), rng.random_range(8.0..472.0)];
            let to = if rng.random_bool(inlier_share) {
                let p = h.apply(from).unwrap();
                [p[0] + rng.random_range(-2.0..2.0), p[1] + rng.random_range(-2.0..2.0)]
            } else {
                [rng.random_range(8.0..632.0), rng.random_range(8.0..472.0)]
            };
            Correspondence { from, to }
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let config = AttentionParams::default().ransac;
    let mut group = c.benchmark_group("ransac_homography_500_matches");
    for (name, share) in [("70pct_inliers", 0.7), ("10pct_inliers", 0.1)] {
        let m = matches(share, 7);
        group.bench_function(name, |b| b.iter(|| estimate_homography(black_box(&m), &config)));
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
