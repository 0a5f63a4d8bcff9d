//! Frames per second of the simulator's renderer at 640×480 with edge anti-aliasing, on one thread.
//!
//! Run with `cargo bench --bench sim_render`; criterion reports time per frame (and frames/s as
//! throughput) for each domain. Iterations cycle through eight viewpoints spread along the domain's
//! reference path, so the figure is an average over typical views rather than one lucky or unlucky one.

use changedet::sim::Domain;
use changedet::sim::config::Preset;
use changedet::sim::domains::Site;
use changedet::sim::render::{Lighting, render};
use changedet::sim::runs::PathCurve;
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

fn bench(c: &mut Criterion) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let cam = Preset::Paper.config().camera();
    let light = Lighting { ambient: [0.3; 3], sun_dir: [0.3, 0.2, 0.93], sun: [0.4; 3], lamp: [0.5; 3], exposure: 1.0 };
    let mut group = c.benchmark_group("render_640x480_aa_1thread");
    group.throughput(Throughput::Elements(1)).sample_size(10);
    for domain in Domain::ALL {
        let site = Site::generate(domain, 0);
        let scene = site.scene_with(&site.clutter);
        let path = PathCurve::new(&site.path);
        let poses: Vec<_> = (0..8).map(|i| path.pose(path.length() * (i as f64 + 0.5) / 8.0)).collect();
        let mut next = 0;
        group.bench_function(domain.name(), |b| {
            b.iter(|| {
                next = (next + 1) % poses.len();
                pool.install(|| render(&scene, &cam, poses[next], &light, true, None))
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
