//! `changedet preprocess`: stages 0–2 of the detection pipeline over a
//! simulator data set, written to disk for `training/` (DESIGN §9).
//!
//! The detector must be trained on what serving computes, so this runs the
//! service's own code: the pairing rule on SLAM poses ([`crate::index`]), the
//! patch descriptors, matching, attention, alignment and warp
//! ([`crate::pipeline::prepare`]). For every paired live frame it writes, in
//! `<out>/<domain>/<run>/<index>/`:
//!
//! - `warped.png`: the matched reference warped onto the live view (8-bit RGB,
//!   the working size; black where it has no correspondence),
//! - `uncertainty.png`: the alignment uncertainty (8-bit, 255 = 1),
//! - `seen.png`: where the warped reference has content (255) and where its
//!   correspondence leaves the reference (0); the service claims no change
//!   there, so offline scoring must not either,
//! - `attention_inliers.png`, `attention_unexplained.png`,
//!   `attention_disagreement.png`: the attention grid in each polarity (8-bit,
//!   255 = attend, grid size),
//!
//! and `<out>/preprocess.json` lists the frames with their pairing. With
//! `--camera`, stage 1 is refined with the data set's camera, as the service
//! refines it for a site created with that camera (`changedet eval --camera`):
//! a detector meant for such sites is trained on that warp. The live
//! frame and its ground-truth mask stay in the data set. Frames that cannot be
//! paired (no reference within the pairing limits) are counted and skipped,
//! exactly as the service would refuse them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde::Serialize;
use uuid::Uuid;

use crate::config::Config;
use crate::domain::{Pose, RunId, StageSwitches};
use crate::index::SiteMap;
use crate::inference::{Models, PatchDescriptor, init_runtime};
use crate::pipeline::{Prepared, Settings, Timings, Views, prepare};
use crate::sim::{Dataset, Domain, DomainEntry, FrameEntry, RunKind};
use crate::vision::attention::Polarity;
use crate::vision::{DescriptorGrid, Mask, RgbImage};

/// Format of `preprocess.json`.
pub const FORMAT_VERSION: u32 = 3;

/// Arguments of `changedet preprocess`.
#[derive(Debug, Clone, clap::Args)]
pub struct PreprocessArgs {
    /// Simulator data set to read.
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Domains to process (default: all in the data set).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub domains: Vec<Domain>,
    /// T: half-length of the reference sequence (default: the configuration's).
    #[arg(long)]
    pub sequence_half_length: Option<u32>,
    /// TOML configuration (models, ONNX Runtime, pairing), as for `serve`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Replace an existing output.
    #[arg(long)]
    pub overwrite: bool,
    /// Refine stage 1 with the data set's camera and the two SLAM poses, as the service does on a site
    /// created with that camera.
    #[arg(long)]
    pub camera: bool,
}

#[derive(Debug, Serialize)]
struct FrameRecord {
    domain: String,
    run: String,
    index: usize,
    /// The matched reference (run, index).
    reference: (String, usize),
    /// Frames in the reference sequence.
    sequence_len: usize,
    warped: String,
    uncertainty: String,
    seen: String,
    attention_inliers: String,
    attention_unexplained: String,
    attention_disagreement: String,
}

#[derive(Debug, Serialize)]
struct Manifest {
    format_version: u32,
    dataset: PathBuf,
    dataset_seed: u64,
    working_size: (usize, usize),
    sequence_half_length: u32,
    /// Whether stage 1 used the data set's camera (`--camera`).
    camera: bool,
    descriptor_sha256: String,
    frames: Vec<FrameRecord>,
    /// Live frames without a reference within the pairing limits, per domain.
    unpaired: HashMap<String, usize>,
}

fn vision_rgb(image: &image::RgbImage) -> Result<RgbImage> {
    Ok(RgbImage::from_rgb8(image.width() as usize, image.height() as usize, image.as_raw())?)
}

/// The pose a robot would report with the frame: SLAM's, not the true one.
fn slam_pose(frame: &FrameEntry) -> Result<Pose> {
    let p = frame.slam_pose;
    Ok(Pose::new(p.x, p.y, p.yaw)?)
}

/// Stable reference ids for the index: run position and frame index.
fn reference_id(run: usize, index: usize) -> Uuid {
    Uuid::from_u128(((run as u128) << 64) | index as u128)
}

/// Each index id's reference frame, with the name of its run.
pub type ReferenceFrames<'a> = HashMap<Uuid, (&'a str, &'a FrameEntry)>;

/// One domain's reference frames indexed as the service indexes a site, and each index id's frame (with its
/// run's name): what anything pairing simulator frames by the service's rule needs (`examples/flow_eval`
/// too).
pub fn index_references(entry: &DomainEntry) -> Result<(SiteMap, ReferenceFrames<'_>)> {
    let mut rows = Vec::new();
    let mut frames = HashMap::new();
    for (r, run) in entry.runs.iter().enumerate().filter(|(_, run)| run.kind == RunKind::Reference) {
        let run_id = RunId::parse(&run.id)?;
        for f in &run.frames {
            let id = reference_id(r, f.index);
            rows.push((id, run_id.clone(), f.index as u64, slam_pose(f)?));
            frames.insert(id, (run.id.as_str(), f));
        }
    }
    Ok((SiteMap::bulk(rows), frames))
}

/// One domain's reference frames, indexed as the service indexes a site, with their descriptors on demand.
struct ReferenceMap<'a> {
    map: SiteMap,
    frames: ReferenceFrames<'a>,
    descriptors: HashMap<Uuid, DescriptorGrid>,
}

impl<'a> ReferenceMap<'a> {
    fn new(entry: &'a DomainEntry) -> Result<Self> {
        let (map, frames) = index_references(entry)?;
        Ok(Self { map, frames, descriptors: HashMap::new() })
    }

    fn descriptors(&mut self, id: Uuid, dataset: &Dataset, model: &PatchDescriptor) -> Result<DescriptorGrid> {
        if let Some(grid) = self.descriptors.get(&id) {
            return Ok(grid.clone());
        }
        let (_, frame) = self.frames[&id];
        let grid = model.describe(&vision_rgb(&dataset.rgb(frame)?)?).map_err(anyhow::Error::msg)?;
        self.descriptors.insert(id, grid.clone());
        Ok(grid)
    }
}

fn write_gray(path: &Path, width: usize, height: usize, pixels: Vec<u8>) -> Result<()> {
    crate::sim::dataset::write_gray(path, width as u32, height as u32, pixels)
}

fn write_mask(path: &Path, mask: &Mask) -> Result<()> {
    write_gray(path, mask.width(), mask.height(), mask.to_gray8())
}

fn write_outputs(dir: &Path, prepared: &Prepared) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (w, h) = (prepared.warped.width(), prepared.warped.height());
    crate::sim::dataset::write_rgb(&dir.join("warped.png"), w as u32, h as u32, prepared.warped.to_rgb8())?;
    let uncertainty = prepared.uncertainty.as_ref().context("preprocess runs stage 1 with its uncertainty")?;
    write_gray(&dir.join("uncertainty.png"), w, h, uncertainty.to_unit8())?;
    write_mask(&dir.join("seen.png"), prepared.seen.as_ref().context("preprocess warps the reference")?)?;
    write_mask(&dir.join("attention_inliers.png"), &prepared.attention_with(Polarity::Inliers))?;
    write_mask(&dir.join("attention_unexplained.png"), &prepared.attention_with(Polarity::Unexplained))?;
    write_mask(&dir.join("attention_disagreement.png"), &prepared.attention_with(Polarity::Disagreement))
}

/// Runs the subcommand.
pub fn run(args: &PreprocessArgs) -> Result<()> {
    let config = Config::load(args.config.as_deref())?;
    let mut pairing = config.pairing;
    if let Some(t) = args.sequence_half_length {
        pairing.sequence_half_length = t;
    }
    pairing.validate("--").map_err(|e| anyhow::anyhow!("{}: {}", e.field, e.message))?;
    if args.out.join("preprocess.json").exists() && !args.overwrite {
        bail!("{} already holds a preprocess output; pass --overwrite to replace it", args.out.display());
    }
    init_runtime(&config.inference).map_err(anyhow::Error::msg)?;
    let models = Models::load(&config.inference).map_err(anyhow::Error::msg)?;
    let descriptor = models.descriptor.as_ref().context("preprocess needs inference.descriptor_model")?;
    if args.camera && models.aligner.is_some() {
        bail!("--camera: stage 1 is the configured learned aligner (inference.aligner_model), which takes no camera");
    }
    let dataset = Dataset::load(&args.data)?;
    let domains: Vec<Domain> = if args.domains.is_empty() {
        dataset.manifest.domains.iter().map(|d| d.domain).collect()
    } else {
        args.domains.clone()
    };
    let settings = Settings {
        stages: StageSwitches { warp: true, attention: true, uncertainty: true },
        // The one polarity whose matching serves all three masks (it computes the agreement too).
        polarity: Polarity::Disagreement,
        threshold: 0.5,
        min_region_area: 1,
        matched: 0,
        attention: config.attention.params(),
        views: None,
    };
    // The data set's camera, checked as a site's camera is when a site is created with it.
    let camera = args
        .camera
        .then(|| dataset.manifest.camera.site_camera().validate())
        .transpose()
        .map_err(|e| anyhow::anyhow!("--camera: the data set's {e}"))?;
    let mut frames = Vec::new();
    let mut unpaired = HashMap::new();
    let started = Instant::now();
    for domain in domains {
        let entry = dataset.domain(domain).with_context(|| format!("the data set has no domain {}", domain.name()))?;
        let mut references = ReferenceMap::new(entry)?;
        let live_frames: Vec<(&str, &FrameEntry)> = entry
            .runs
            .iter()
            .filter(|r| r.kind == RunKind::Live)
            .flat_map(|r| r.frames.iter().map(move |f| (r.id.as_str(), f)))
            .collect();
        for (n, (run, frame)) in live_frames.iter().enumerate() {
            let pose = slam_pose(frame)?;
            let Ok(paired) = references.map.pair(&pose, &pairing) else {
                *unpaired.entry(domain.name().to_owned()).or_insert(0) += 1;
                continue;
            };
            let sequence = paired
                .sequence
                .iter()
                .map(|id| references.descriptors(*id, &dataset, descriptor))
                .collect::<Result<Vec<_>>>()?;
            let (ref_run, ref_frame) = references.frames[&paired.matched];
            let matched = paired.sequence.iter().position(|id| *id == paired.matched).unwrap_or(0);
            let live = vision_rgb(&dataset.rgb(frame)?)?;
            let reference = vision_rgb(&dataset.rgb(ref_frame)?)?;
            let views = camera
                .map(|camera| slam_pose(ref_frame).map(|reference| Views { camera, live: pose, reference }))
                .transpose()?;
            let settings = Settings { matched, views, ..settings };
            let prepared = prepare(
                descriptor,
                models.aligner.as_ref(),
                live,
                reference,
                &sequence,
                &settings,
                &mut Timings::default(),
            )
            .map_err(anyhow::Error::msg)?;
            let rel = format!("{}/{run}/{:06}", domain.name(), frame.index);
            write_outputs(&args.out.join(&rel), &prepared)?;
            frames.push(FrameRecord {
                domain: domain.name().to_owned(),
                run: run.to_string(),
                index: frame.index,
                reference: (ref_run.to_owned(), ref_frame.index),
                sequence_len: sequence.len(),
                warped: format!("{rel}/warped.png"),
                uncertainty: format!("{rel}/uncertainty.png"),
                seen: format!("{rel}/seen.png"),
                attention_inliers: format!("{rel}/attention_inliers.png"),
                attention_unexplained: format!("{rel}/attention_unexplained.png"),
                attention_disagreement: format!("{rel}/attention_disagreement.png"),
            });
            if (n + 1) % 20 == 0 || n + 1 == live_frames.len() {
                eprintln!(
                    "preprocess {}: {}/{} live frames ({:.0} s)",
                    domain.name(),
                    n + 1,
                    live_frames.len(),
                    started.elapsed().as_secs_f64()
                );
            }
        }
    }
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        dataset: std::fs::canonicalize(&args.data)?,
        dataset_seed: dataset.manifest.seed,
        working_size: descriptor.input_size(),
        sequence_half_length: pairing.sequence_half_length,
        camera: args.camera,
        descriptor_sha256: descriptor.info().sha256.clone(),
        frames,
        unpaired,
    };
    std::fs::create_dir_all(&args.out)?;
    let path = args.out.join("preprocess.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&manifest)?)
        .with_context(|| format!("writing {}", path.display()))?;
    eprintln!(
        "preprocessed {} live frames into {} in {:.0} s ({} unpaired)",
        manifest.frames.len(),
        args.out.display(),
        started.elapsed().as_secs_f64(),
        manifest.unpaired.values().sum::<usize>()
    );
    Ok(())
}
