//! Pairing on a site of 10^6 references: time per query (criterion, plus
//! p50/p99 of individually timed queries) and bytes per reference held by the
//! index (measured with a counting allocator).
//!
//! `cargo bench --bench pairing`

// A counting allocator needs `unsafe impl GlobalAlloc`; it only forwards to `System`.
#![allow(unsafe_code)]
// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::sync::atomic::{AtomicIsize, Ordering};
use std::time::Instant;

use changedet::domain::{Pose, ReferenceId, RunId};
use changedet::index::{PairingParams, SiteMap};
use criterion::{Criterion, criterion_group, criterion_main};

struct Counting;
static LIVE_BYTES: AtomicIsize = AtomicIsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LIVE_BYTES.fetch_add(layout.size() as isize, Ordering::Relaxed);
        // SAFETY: forwards the caller's contract to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE_BYTES.fetch_sub(layout.size() as isize, Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LIVE_BYTES.fetch_add(new_size as isize - layout.size() as isize, Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

const RUNS: u64 = 1000;
const FRAMES: u64 = 1000;
const SPACING_M: f64 = 0.1;

/// A deterministic xorshift generator (the bench needs no crate for it).
struct Rng(u64);
impl Rng {
    fn unit(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// 1000 straight runs of 1000 frames, 0.1 m apart, at random places and
/// headings in a 500 m × 500 m building.
fn site(rng: &mut Rng) -> Vec<(ReferenceId, RunId, u64, Pose)> {
    let mut refs = Vec::with_capacity((RUNS * FRAMES) as usize);
    for run in 0..RUNS {
        let name = RunId::parse(&format!("run-{run}")).unwrap();
        let (x0, y0) = (rng.unit() * 400.0 + 50.0, rng.unit() * 400.0 + 50.0);
        let heading = (rng.unit() * 2.0 - 1.0) * std::f64::consts::PI;
        for i in 0..FRAMES {
            let d = i as f64 * SPACING_M - 50.0;
            let pose = Pose::new(x0 + d * heading.cos(), y0 + d * heading.sin(), heading).unwrap();
            refs.push((ReferenceId::from_u128(u128::from(run * FRAMES + i)), name.clone(), i, pose));
        }
    }
    refs
}

/// Live poses next to random references: up to 0.3 m lateral, 3° of yaw.
fn queries(refs: &[(ReferenceId, RunId, u64, Pose)], rng: &mut Rng, n: usize) -> Vec<Pose> {
    (0..n)
        .map(|_| {
            let (_, _, _, p) = &refs[(rng.unit() * refs.len() as f64) as usize];
            let lateral = (rng.unit() * 2.0 - 1.0) * 0.3;
            let yaw = p.yaw + (rng.unit() * 2.0 - 1.0) * 3f64.to_radians();
            Pose::new(p.x - lateral * p.yaw.sin(), p.y + lateral * p.yaw.cos(), changedet::domain::normalize_yaw(yaw))
                .unwrap()
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let refs = site(&mut rng);
    let live = queries(&refs, &mut rng, 100_000);
    let before = LIVE_BYTES.load(Ordering::Relaxed);
    let map = SiteMap::bulk(refs.iter().cloned());
    let index_bytes = LIVE_BYTES.load(Ordering::Relaxed) - before;
    println!(
        "index of {} references: {} bytes, {:.1} bytes per reference",
        map.len(),
        index_bytes,
        index_bytes as f64 / map.len() as f64
    );
    drop(refs);

    let params = PairingParams::default();
    let mut timings: Vec<u128> = Vec::with_capacity(live.len());
    let mut paired = 0;
    for pose in &live {
        let started = Instant::now();
        let result = black_box(map.pair(black_box(pose), &params));
        timings.push(started.elapsed().as_nanos());
        paired += usize::from(result.is_ok());
    }
    timings.sort_unstable();
    let q = |p: f64| timings[((timings.len() - 1) as f64 * p) as usize] as f64 / 1000.0;
    println!(
        "pairing over {} queries ({} paired): p50 {:.2} µs, p90 {:.2} µs, p99 {:.2} µs",
        live.len(),
        paired,
        q(0.5),
        q(0.9),
        q(0.99)
    );

    let mut next = 0;
    c.bench_function("pair_1e6_references", |b| {
        b.iter(|| {
            next = (next + 1) % live.len();
            black_box(map.pair(&live[next], &params)).ok()
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
