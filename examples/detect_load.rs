//! Load generator for detection: registers the references of a simulator data set near its live
//! frames over HTTP, then sends the live frames as detections from 1, 2, 4 … concurrent clients
//! and reports, per concurrency, latency p50/p99, frames/s and the server's own stage timings (the
//! share outside the two CNNs is what DESIGN §6's budget is about).
//!
//! `cargo run --release --example detect_load -- --url http://127.0.0.1:8080 --data DIR --requests 40 [--camera]`
//! (`benches/detection_load.sh` renders the data set and starts the server.)

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use changedet::sim::{Dataset, RunKind};
use clap::Parser;
use serde_json::{Value, json};

#[derive(Parser)]
struct Args {
    /// Base URL of the server's HTTP listener.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    url: String,
    /// Simulator data set (`changedet sim`); its first domain is used.
    #[arg(long)]
    data: std::path::PathBuf,
    /// Site to register into (created if missing).
    #[arg(long, default_value = "load")]
    site: String,
    /// Concurrency levels, each run in turn.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    concurrency: Vec<usize>,
    /// Detections per concurrency level (live frames are cycled).
    #[arg(long, default_value_t = 40)]
    requests: usize,
    /// References within this distance of a live frame are registered, metres.
    #[arg(long, default_value_t = 2.0)]
    near_m: f64,
    /// Create the site with the data set's camera, so that stage 1 uses the two-view geometry.
    #[arg(long)]
    camera: bool,
}

/// Stages that run a CNN (the patch descriptor on the live frame, the change detector).
const CNN_STAGES: [&str; 2] = ["descriptors", "detector"];

struct Live {
    pose: Value,
    image: Vec<u8>,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

async fn register(client: &reqwest::Client, args: &Args, ds: &Dataset) -> anyhow::Result<Vec<Live>> {
    let domain = ds.manifest.domains.first().ok_or_else(|| anyhow::anyhow!("{}: no domain", args.data.display()))?;
    let frames = |kind: RunKind| {
        domain.runs.iter().filter(move |r| r.kind == kind).flat_map(|r| r.frames.iter().map(move |f| (r, f)))
    };
    let site = match args.camera {
        true => json!({"id": args.site, "camera": ds.manifest.camera.site_camera()}),
        false => json!({"id": args.site}),
    };
    let created = client.post(format!("{}/v1/sites", args.url)).json(&site).send().await?.status();
    anyhow::ensure!(created == 201 || created == 409, "creating the site: {created}");
    let live: Vec<_> = frames(RunKind::Live).collect();
    let mut registered = 0;
    let started = Instant::now();
    for (run, f) in frames(RunKind::Reference) {
        let p = f.slam_pose;
        if !live.iter().any(|(_, l)| (l.slam_pose.x - p.x).hypot(l.slam_pose.y - p.y) < args.near_m) {
            continue;
        }
        let metadata = json!({"run_id": run.id, "index": f.index, "captured_at": "2026-12-01T10:00:00Z",
            "pose": {"x": p.x, "y": p.y, "yaw": p.yaw}});
        let form = reqwest::multipart::Form::new()
            .text("metadata", metadata.to_string())
            .part("image", reqwest::multipart::Part::bytes(std::fs::read(ds.root.join(&f.rgb))?));
        let r = client.post(format!("{}/v1/sites/{}/references", args.url, args.site)).multipart(form).send().await?;
        anyhow::ensure!(r.status() == 201 || r.status() == 409, "registering {}: {}", f.rgb, r.text().await?);
        registered += 1;
    }
    eprintln!("registered {registered} references in {:.1} s", started.elapsed().as_secs_f64());
    live.iter()
        .map(|(_, f)| {
            let p = f.slam_pose;
            Ok(Live { pose: json!({"x": p.x, "y": p.y, "yaw": p.yaw}), image: std::fs::read(ds.root.join(&f.rgb))? })
        })
        .collect()
}

/// One answered detection: client latency and the server's stage timings.
struct Answer {
    latency: Duration,
    stages: BTreeMap<String, f64>,
}

async fn level(client: &reqwest::Client, args: &Args, live: Arc<Vec<Live>>, concurrency: usize) -> anyhow::Result<()> {
    let next = Arc::new(AtomicUsize::new(0));
    let url = format!("{}/v1/sites/{}/detect", args.url, args.site);
    let started = Instant::now();
    let mut workers = Vec::new();
    for _ in 0..concurrency {
        let (client, live, next, url, total) = (client.clone(), live.clone(), next.clone(), url.clone(), args.requests);
        workers.push(tokio::spawn(async move {
            let mut answers = Vec::new();
            let mut failures = Vec::new();
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= total {
                    return (answers, failures);
                }
                let frame = &live[i % live.len()];
                let metadata = json!({"pose": frame.pose, "captured_at": "2026-12-12T10:00:00Z"});
                let form = reqwest::multipart::Form::new()
                    .text("metadata", metadata.to_string())
                    .part("image", reqwest::multipart::Part::bytes(frame.image.clone()));
                let sent = Instant::now();
                match client.post(&url).multipart(form).send().await {
                    Ok(r) if r.status() == 201 => {
                        let latency = sent.elapsed();
                        let body: Value = r.json().await.unwrap_or_default();
                        let stages = body["timings"]
                            .as_array()
                            .into_iter()
                            .flatten()
                            .filter_map(|t| Some((t["stage"].as_str()?.to_owned(), t["ms"].as_f64()?)))
                            .collect();
                        answers.push(Answer { latency, stages });
                    }
                    Ok(r) => failures.push(format!("{}: {}", r.status(), r.text().await.unwrap_or_default())),
                    Err(e) => failures.push(e.to_string()),
                }
            }
        }));
    }
    let (mut answers, mut failures) = (Vec::new(), Vec::new());
    for worker in workers {
        let (a, f) = worker.await?;
        answers.extend(a);
        failures.extend(f);
    }
    let elapsed = started.elapsed().as_secs_f64();
    anyhow::ensure!(!answers.is_empty(), "no detection succeeded: {failures:?}");
    let mut latencies: Vec<f64> = answers.iter().map(|a| a.latency.as_secs_f64() * 1000.0).collect();
    latencies.sort_by(f64::total_cmp);
    let median_of = |stage: &str| {
        let mut v: Vec<f64> = answers.iter().filter_map(|a| a.stages.get(stage).copied()).collect();
        v.sort_by(f64::total_cmp);
        if v.is_empty() { 0.0 } else { percentile(&v, 0.5) }
    };
    let total = median_of("total");
    let cnn: f64 = CNN_STAGES.iter().map(|s| median_of(s)).sum();
    let stages: Vec<String> = answers[0]
        .stages
        .keys()
        .filter(|s| s.as_str() != "total")
        .map(|s| format!("{s} {:.0}", median_of(s)))
        .collect();
    println!(
        "concurrency {concurrency}: {} ok, {} failed; {:.2} frames/s; latency p50 {:.0} ms, p99 {:.0} ms; \
         server total p50 {total:.0} ms, outside the CNNs {:.0} % (stage medians, ms: {})",
        answers.len(),
        failures.len(),
        answers.len() as f64 / elapsed,
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.99),
        100.0 * (total - cnn).max(0.0) / total.max(1e-9),
        stages.join(", ")
    );
    if let Some(first) = failures.first() {
        eprintln!("first failure: {first}");
    }
    Ok(())
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let ds = Dataset::load(&args.data)?;
    let client = reqwest::Client::builder().timeout(Duration::from_secs(120)).build()?;
    let live = Arc::new(register(&client, &args, &ds).await?);
    anyhow::ensure!(!live.is_empty(), "{}: no live frames", args.data.display());
    for &concurrency in &args.concurrency {
        level(&client, &args, live.clone(), concurrency.max(1)).await?;
    }
    Ok(())
}
