//! Load generator: registers 640×480 JPEG references over HTTP against a
//! running server, from several concurrent clients, and reports throughput
//! and latency percentiles.
//!
//! `cargo run --release --example register_load -- --url http://127.0.0.1:8080 --count 2000 --concurrency 8`

use std::io::Cursor;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use clap::Parser;

#[derive(Parser)]
struct Args {
    /// Base URL of the server's HTTP listener.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    url: String,
    /// Site to register into (created if missing).
    #[arg(long, default_value = "load")]
    site: String,
    /// Registrations to send.
    #[arg(long, default_value_t = 2000)]
    count: u64,
    /// Concurrent clients.
    #[arg(long, default_value_t = 8)]
    concurrency: u64,
    /// Distinct images to cycle through.
    #[arg(long, default_value_t = 100)]
    images: u32,
    /// Image width and height.
    #[arg(long, default_value_t = 640)]
    width: u32,
    #[arg(long, default_value_t = 480)]
    height: u32,
}

/// A textured JPEG (blocks of pseudo-random colour), comparable in size to a
/// camera frame of an indoor scene.
fn frame(width: u32, height: u32, seed: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        let mut h = (x / 8).wrapping_mul(73_856_093) ^ (y / 8).wrapping_mul(19_349_663) ^ seed.wrapping_mul(83_492_791);
        h ^= h >> 13;
        h = h.wrapping_mul(0x5bd1_e995);
        let shade = (x + y + seed) as u8;
        image::Rgb([(h as u8) / 2 + shade / 2, ((h >> 8) as u8) / 2 + shade / 3, ((h >> 16) as u8) / 2])
    });
    let mut out = Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img).write_to(&mut out, image::ImageFormat::Jpeg).expect("JPEG encoding");
    out.into_inner()
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let images: Arc<Vec<Vec<u8>>> = Arc::new((0..args.images).map(|i| frame(args.width, args.height, i)).collect());
    let mean_size = images.iter().map(Vec::len).sum::<usize>() / images.len();
    let client = reqwest::Client::new();
    let created =
        client.post(format!("{}/v1/sites", args.url)).json(&serde_json::json!({"id": args.site})).send().await?;
    anyhow::ensure!(created.status() == 201 || created.status() == 409, "creating the site: {}", created.status());
    let run = format!("load-{}", std::process::id());
    let next = Arc::new(AtomicU64::new(0));
    let started = Instant::now();
    let mut workers = Vec::new();
    for _ in 0..args.concurrency {
        let (client, images, next, run) = (client.clone(), images.clone(), next.clone(), run.clone());
        let url = format!("{}/v1/sites/{}/references", args.url, args.site);
        let count = args.count;
        workers.push(tokio::spawn(async move {
            let mut latencies = Vec::new();
            let mut failures = 0u64;
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= count {
                    return (latencies, failures);
                }
                let metadata = serde_json::json!({
                    "run_id": run, "index": i, "captured_at": "2026-12-01T10:00:00Z",
                    "pose": {"x": i as f64 * 0.1, "y": 0.0, "yaw": 0.0},
                });
                let image = images[(i % images.len() as u64) as usize].clone();
                let form = reqwest::multipart::Form::new()
                    .text("metadata", metadata.to_string())
                    .part("image", reqwest::multipart::Part::bytes(image));
                let sent = Instant::now();
                match client.post(&url).multipart(form).send().await {
                    Ok(r) if r.status() == 201 => latencies.push(sent.elapsed()),
                    _ => failures += 1,
                }
            }
        }));
    }
    let mut latencies: Vec<Duration> = Vec::new();
    let mut failures = 0;
    for worker in workers {
        let (l, f) = worker.await?;
        latencies.extend(l);
        failures += f;
    }
    let elapsed = started.elapsed();
    latencies.sort();
    let q = |p: f64| latencies[((latencies.len() - 1) as f64 * p) as usize].as_secs_f64() * 1000.0;
    println!(
        "registrations: {} ok, {} failed, {}x{} JPEG of {} bytes on average, concurrency {}",
        latencies.len(),
        failures,
        args.width,
        args.height,
        mean_size,
        args.concurrency
    );
    println!(
        "throughput: {:.1} registrations/s over {:.2} s; latency p50 {:.1} ms, p99 {:.1} ms",
        latencies.len() as f64 / elapsed.as_secs_f64(),
        elapsed.as_secs_f64(),
        q(0.5),
        q(0.99)
    );
    anyhow::ensure!(failures == 0, "{failures} registrations failed");
    Ok(())
}
