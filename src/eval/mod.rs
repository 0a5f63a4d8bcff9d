//! `changedet eval`: the paper's experiments through the real service path.
//!
//! Against a running server (gRPC): one site per domain of a simulator data
//! set, its reference runs registered (skipped when the site already holds
//! them all), then every live frame sent with its noisy SLAM pose and the
//! chosen options; the returned change mask is scored against the ground
//! truth, per frame and pooled per domain as in the paper. Writes
//! `<out>/<label>.json` (everything, per frame) and `<out>/<label>.md` (the
//! table). The model is the server's: evaluate another one by starting the
//! server with it; the report records the models' SHA-256 from the answers.
//!
//! Frames that the service refuses to pair (no reference within the pairing
//! limits) are counted as skipped, not scored: the service answers them with
//! an error, not with a mask.

mod metrics;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde::Serialize;
use tonic::transport::Channel;

pub use metrics::Counts;

use crate::grpc::pb::change_detection_client::ChangeDetectionClient;
use crate::grpc::pb::reference_map_client::ReferenceMapClient;
use crate::grpc::{convert, pb};
use crate::sim::{Dataset, Domain, DomainEntry, FrameEntry, RunKind};

/// References per registration stream (below the server's default `limits.max_batch_items`).
const REGISTRATION_CHUNK: usize = 200;

/// Arguments of `changedet eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Simulator data set (its sites must be ones no model was trained on).
    #[arg(long)]
    pub data: PathBuf,
    /// The server's gRPC address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub grpc: String,
    /// Domains to evaluate (default: all in the data set).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub domains: Vec<Domain>,
    /// Report folder.
    #[arg(long, default_value = "eval-reports")]
    pub out: PathBuf,
    /// Name of this configuration in the reports.
    #[arg(long, default_value = "proposed")]
    pub label: String,
    /// Sites are named `<prefix>-<domain>`.
    #[arg(long, default_value = "eval")]
    pub site_prefix: String,
    /// Switch off stage 1 (warping).
    #[arg(long)]
    pub no_warp: bool,
    /// Switch off stage 2 (attention).
    #[arg(long)]
    pub no_attention: bool,
    /// The product with the alignment certainty, `true` or `false` (default: the model's choice).
    #[arg(long)]
    pub uncertainty: Option<bool>,
    /// Attention polarity (default: the model's).
    #[arg(long)]
    pub polarity: Option<String>,
    /// T (default: the server's).
    #[arg(long)]
    pub sequence_half_length: Option<u32>,
    /// Threshold on the change confidence (default: the model's).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Evaluate at most this many live frames per domain (evenly spaced), for quick checks.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Create each site with the data set's camera, so that stage 1 uses the two-view geometry (a site
    /// that already exists must have been created the same way: use another `--site-prefix`).
    #[arg(long)]
    pub camera: bool,
}

#[derive(Debug, Serialize)]
struct FrameScore {
    domain: String,
    run: String,
    index: usize,
    counts: Counts,
    f1: Option<f64>,
    frame_confidence: f64,
    total_ms: f64,
}

#[derive(Debug, Default, Serialize)]
struct DomainScore {
    frames: usize,
    skipped: usize,
    counts: Counts,
    precision: f64,
    recall: f64,
    f1: f64,
    /// Mean of the per-frame F1 over frames with something to score.
    mean_frame_f1: f64,
    p50_ms: f64,
}

/// The options a report was measured with, as the reader needs them: every
/// stage switch spelled out, and `None` where the server's or model's default applied.
#[derive(Debug, Serialize)]
struct ReportOptions {
    warp: bool,
    attention: bool,
    camera: bool,
    uncertainty: Option<bool>,
    polarity: Option<String>,
    sequence_half_length: Option<u32>,
    threshold: Option<f32>,
    max_frames: Option<usize>,
}

impl ReportOptions {
    fn of(args: &EvalArgs) -> Self {
        Self {
            warp: !args.no_warp,
            attention: !args.no_attention,
            camera: args.camera,
            uncertainty: args.uncertainty,
            polarity: args.polarity.clone(),
            sequence_half_length: args.sequence_half_length,
            threshold: args.threshold,
            max_frames: args.max_frames,
        }
    }
}

impl std::fmt::Display for ReportOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let on = |b: bool| if b { "on" } else { "off" };
        let or_default = |v: Option<String>, default: &str| v.unwrap_or_else(|| default.to_owned());
        let uncertainty = self.uncertainty.map(|u| on(u).to_owned());
        write!(
            f,
            "warp {}, attention {}, camera {}, uncertainty product {}, polarity {}, T {}, threshold {}, frames per domain {}",
            on(self.warp),
            on(self.attention),
            on(self.camera),
            or_default(uncertainty, "the model's"),
            or_default(self.polarity.clone(), "the model's"),
            or_default(self.sequence_half_length.map(|t| t.to_string()), "the server's"),
            or_default(self.threshold.map(|t| t.to_string()), "the model's"),
            or_default(self.max_frames.map(|n| format!("at most {n}")), "all"),
        )
    }
}

#[derive(Debug, Serialize)]
struct Report {
    label: String,
    data: PathBuf,
    data_seed: u64,
    options: ReportOptions,
    models: Vec<String>,
    domains: BTreeMap<String, DomainScore>,
    /// Pooled over every evaluated domain.
    all: DomainScore,
    frames: Vec<FrameScore>,
}

fn options(args: &EvalArgs) -> pb::DetectOptions {
    pb::DetectOptions {
        pairing: args
            .sequence_half_length
            .map(|t| pb::PairingOptions { sequence_half_length: Some(t), ..Default::default() }),
        warp: args.no_warp.then_some(false),
        attention: args.no_attention.then_some(false),
        uncertainty: args.uncertainty,
        polarity: args.polarity.clone(),
        threshold: args.threshold,
        // Said either way: a site created with a camera is then evaluated without it on request, and one
        // created without is refused rather than silently evaluated without.
        camera: Some(args.camera),
        ..Default::default()
    }
}

fn pose(f: &FrameEntry) -> Option<pb::Pose> {
    Some(pb::Pose { x: f.slam_pose.x, y: f.slam_pose.y, yaw: f.slam_pose.yaw })
}

async fn register(
    map: &mut ReferenceMapClient<Channel>,
    site: &str,
    entry: &DomainEntry,
    ds: &Dataset,
    with_camera: bool,
) -> Result<()> {
    let frames: Vec<(&str, &FrameEntry)> = entry
        .runs
        .iter()
        .filter(|r| r.kind == RunKind::Reference)
        .flat_map(|r| r.frames.iter().map(move |f| (r.id.as_str(), f)))
        .collect();
    let camera = with_camera.then(|| convert::camera_message(ds.manifest.camera.site_camera()));
    match map.create_site(pb::CreateSiteRequest { id: site.into(), name: site.into(), camera }).await {
        Ok(_) => {}
        Err(s) if s.code() == tonic::Code::AlreadyExists => {}
        Err(s) => bail!("creating site {site}: {s}"),
    }
    let stored = map.get_site(pb::GetSiteRequest { site_id: site.into() }).await?.into_inner();
    if with_camera && stored.camera != camera {
        bail!("site {site} exists without the data set's camera: evaluate with it under another --site-prefix");
    }
    let existing = stored.reference_count;
    if existing as usize >= frames.len() {
        eprintln!("eval: site {site} already holds {existing} references");
        return Ok(());
    }
    let started = Instant::now();
    for chunk in frames.chunks(REGISTRATION_CHUNK) {
        let mut requests = Vec::with_capacity(chunk.len());
        for (run, f) in chunk {
            requests.push(pb::RegisterReferenceRequest {
                site_id: site.into(),
                run_id: run.to_string(),
                index: f.index as u64,
                pose: pose(f),
                captured_at: "2026-01-01T00:00:00Z".into(),
                image: std::fs::read(ds.root.join(&f.rgb)).with_context(|| format!("reading {}", f.rgb))?,
            });
        }
        let reply = map.register_references(tokio_stream::iter(requests)).await?.into_inner();
        let refused: Vec<_> = reply
            .results
            .iter()
            .filter_map(|r| match &r.outcome {
                Some(pb::item_result::Outcome::Error(e)) if e.code != "already_exists" => Some(e.message.clone()),
                _ => None,
            })
            .collect();
        if !refused.is_empty() {
            bail!("site {site}: {} references refused, first: {}", refused.len(), refused[0]);
        }
    }
    eprintln!("eval: registered {} references in {site} ({:.0} s)", frames.len(), started.elapsed().as_secs_f64());
    Ok(())
}

fn truth_mask(ds: &Dataset, f: &FrameEntry) -> Result<Vec<bool>> {
    let mask = ds.mask(f)?.with_context(|| format!("live frame {} has no mask", f.rgb))?;
    Ok(mask.pixels().map(|p| p[0] > 127).collect())
}

fn predicted_mask(png: &[u8], (w, h): (usize, usize)) -> Result<Vec<bool>> {
    let mask = image::load_from_memory(png).context("decoding the returned mask")?.into_luma8();
    if (mask.width() as usize, mask.height() as usize) != (w, h) {
        bail!("the returned mask is {}x{}, the frame {w}x{h}", mask.width(), mask.height());
    }
    Ok(mask.pixels().map(|p| p[0] > 127).collect())
}

fn summarise(scores: &[&FrameScore], skipped: usize) -> DomainScore {
    let counts = scores.iter().fold(Counts::default(), |c, s| c + s.counts);
    let f1s: Vec<f64> = scores.iter().filter_map(|s| s.f1).collect();
    let mut ms: Vec<f64> = scores.iter().map(|s| s.total_ms).collect();
    ms.sort_by(f64::total_cmp);
    DomainScore {
        frames: scores.len(),
        skipped,
        counts,
        precision: counts.precision(),
        recall: counts.recall(),
        f1: counts.f1().unwrap_or(0.0),
        mean_frame_f1: if f1s.is_empty() { 0.0 } else { f1s.iter().sum::<f64>() / f1s.len() as f64 },
        p50_ms: ms.get(ms.len() / 2).copied().unwrap_or(0.0),
    }
}

fn markdown(report: &Report) -> String {
    let mut md = format!(
        "# {}\n\nData: `{}` (seed {}); options: {}; models: {}\n\n| domain | frames | skipped | precision | recall | F1 | mean frame F1 | p50 ms |\n|---|---|---|---|---|---|---|---|\n",
        report.label,
        report.data.display(),
        report.data_seed,
        report.options,
        report.models.join(", ")
    );
    for (name, d) in report.domains.iter().chain(std::iter::once((&"all".to_owned(), &report.all))) {
        md += &format!(
            "| {name} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.0} |\n",
            d.frames, d.skipped, d.precision, d.recall, d.f1, d.mean_frame_f1, d.p50_ms
        );
    }
    md
}

/// Runs the subcommand.
pub fn run(args: &EvalArgs) -> Result<()> {
    tokio::runtime::Runtime::new()?.block_on(evaluate(args))
}

async fn evaluate(args: &EvalArgs) -> Result<()> {
    let ds = Dataset::load(&args.data)?;
    let domains: Vec<Domain> = if args.domains.is_empty() {
        ds.manifest.domains.iter().map(|d| d.domain).collect()
    } else {
        args.domains.clone()
    };
    let channel = Channel::from_shared(args.grpc.clone())?
        .connect()
        .await
        .with_context(|| format!("connecting to the server at {}", args.grpc))?;
    let limit = 64 << 20;
    let mut map = ReferenceMapClient::new(channel.clone()).max_encoding_message_size(limit);
    let mut detection =
        ChangeDetectionClient::new(channel).max_encoding_message_size(limit).max_decoding_message_size(limit);
    let opts = options(args);
    let mut frames = Vec::new();
    let mut skipped = BTreeMap::new();
    let mut models = Vec::new();
    for domain in &domains {
        let entry = ds.domain(*domain).with_context(|| format!("the data set has no domain {}", domain.name()))?;
        let site = format!("{}-{}", args.site_prefix, domain.name());
        register(&mut map, &site, entry, &ds, args.camera).await?;
        let mut live: Vec<(&str, &FrameEntry)> = entry
            .runs
            .iter()
            .filter(|r| r.kind == RunKind::Live)
            .flat_map(|r| r.frames.iter().map(move |f| (r.id.as_str(), f)))
            .collect();
        if let Some(n) = args.max_frames.filter(|&n| n > 0 && n < live.len()) {
            let step = live.len() as f64 / n as f64;
            live = (0..n).map(|i| live[(i as f64 * step) as usize]).collect();
        }
        let started = Instant::now();
        for (i, (run, f)) in live.iter().enumerate() {
            let request = pb::DetectRequest {
                site_id: site.clone(),
                pose: pose(f),
                captured_at: "2026-06-01T00:00:00Z".into(),
                image: std::fs::read(ds.root.join(&f.rgb)).with_context(|| format!("reading {}", f.rgb))?,
                options: Some(opts.clone()),
            };
            match detection.detect(request).await {
                Ok(reply) => {
                    let reply = reply.into_inner();
                    let change = reply.change.context("a detection answer without its change")?;
                    if models.is_empty() {
                        models = change.models.iter().map(|m| format!("{} {}", m.kind, &m.sha256[..12])).collect();
                    }
                    let truth = truth_mask(&ds, f)?;
                    let predicted = predicted_mask(&reply.mask_png, (change.width as usize, change.height as usize))?;
                    let counts = Counts::compare(predicted, truth);
                    let total_ms = change.timings.iter().find(|t| t.stage == "total").map_or(0.0, |t| t.ms);
                    frames.push(FrameScore {
                        domain: domain.name().into(),
                        run: run.to_string(),
                        index: f.index,
                        counts,
                        f1: counts.f1(),
                        frame_confidence: change.frame_confidence,
                        total_ms,
                    });
                }
                Err(s) if s.code() == tonic::Code::FailedPrecondition => {
                    *skipped.entry(domain.name().to_owned()).or_insert(0) += 1;
                }
                Err(s) => bail!("detection of {} failed: {s}", f.rgb),
            }
            eprint!(
                "\reval {} {}: {}/{} frames ({:.0} s)   ",
                args.label,
                domain.name(),
                i + 1,
                live.len(),
                started.elapsed().as_secs_f64()
            );
        }
        eprintln!();
    }
    let mut per_domain = BTreeMap::new();
    for domain in &domains {
        let scores: Vec<&FrameScore> = frames.iter().filter(|s| s.domain == domain.name()).collect();
        per_domain
            .insert(domain.name().to_owned(), summarise(&scores, skipped.get(domain.name()).copied().unwrap_or(0)));
    }
    let report = Report {
        label: args.label.clone(),
        data: std::fs::canonicalize(&args.data)?,
        data_seed: ds.manifest.seed,
        options: ReportOptions::of(args),
        models,
        all: summarise(&frames.iter().collect::<Vec<_>>(), skipped.values().sum()),
        domains: per_domain,
        frames,
    };
    std::fs::create_dir_all(&args.out)?;
    let md = markdown(&report);
    std::fs::write(args.out.join(format!("{}.json", args.label)), serde_json::to_vec_pretty(&report)?)?;
    std::fs::write(args.out.join(format!("{}.md", args.label)), &md)?;
    print!("{md}");
    Ok(())
}
