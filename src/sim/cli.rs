//! The `changedet sim` subcommand: render a data set, print its statistics, export example images.

use super::config::Preset;
use super::dataset::{Dataset, FrameEntry, RunKind};
use super::domains::Domain;
use super::generate::generate;
use super::stats;
use anyhow::{Context, Result, bail};
use image::imageops::{FilterType, resize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `changedet sim`.
#[derive(Debug, Clone, clap::Args)]
pub struct SimArgs {
    /// Render a data set with this preset into `--out` (without it, work on the existing data set there).
    #[arg(long, value_enum)]
    pub preset: Option<Preset>,
    /// Data set folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Master seed: the same seed and options give identical files.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Domains to render (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = Domain::ALL)]
    pub domains: Vec<Domain>,
    /// Worker threads (default: all cores). Does not change the output.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print per-domain frame counts, changed-pixel fraction and changed-object sizes.
    #[arg(long)]
    pub stats: bool,
    /// Override the preset's image width.
    #[arg(long)]
    pub width: Option<u32>,
    /// Override the preset's image height.
    #[arg(long)]
    pub height: Option<u32>,
    /// Override the camera height above the floor, metres.
    #[arg(long)]
    pub camera_height: Option<f64>,
    /// Override the downward camera pitch, degrees.
    #[arg(long)]
    pub camera_pitch_deg: Option<f64>,
    /// Override the SLAM position noise (standard deviation, metres).
    #[arg(long)]
    pub pose_noise_xy: Option<f64>,
    /// Override the SLAM yaw noise (standard deviation, degrees).
    #[arg(long)]
    pub pose_noise_yaw_deg: Option<f64>,
    /// Override the number of live runs per domain.
    #[arg(long)]
    pub live_runs: Option<usize>,
    /// Override the number of frames per live run.
    #[arg(long)]
    pub live_frames: Option<usize>,
    /// Disable edge supersampling.
    #[arg(long)]
    pub no_aa: bool,
    /// Replace an existing data set in `--out`.
    #[arg(long)]
    pub overwrite: bool,
    /// Write half-size example images (reference, live, mask) per domain into this folder.
    #[arg(long)]
    pub examples: Option<PathBuf>,
}

/// Runs the subcommand.
pub fn run(args: &SimArgs) -> Result<()> {
    if args.preset.is_none() && !args.stats && args.examples.is_none() {
        bail!("nothing to do: give --preset to render, or --stats / --examples for an existing data set");
    }
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(n) = args.threads {
        pool = pool.num_threads(n);
    }
    pool.build()?.install(|| {
        if let Some(preset) = args.preset {
            render(args, preset)?;
        }
        if args.stats {
            let ds = Dataset::load(&args.out)?;
            print!("{}", stats::report(&stats::compute(&ds)?));
        }
        if let Some(dir) = &args.examples {
            write_examples(&Dataset::load(&args.out)?, dir)?;
        }
        Ok(())
    })
}

fn render(args: &SimArgs, preset: Preset) -> Result<()> {
    if args.out.join("manifest.json").exists() && !args.overwrite {
        bail!("{} already holds a data set (use --overwrite)", args.out.display());
    }
    let mut cfg = preset.config();
    cfg.width = args.width.unwrap_or(cfg.width);
    cfg.height = args.height.unwrap_or(cfg.height);
    cfg.camera_height_m = args.camera_height.unwrap_or(cfg.camera_height_m);
    cfg.camera_pitch_deg = args.camera_pitch_deg.unwrap_or(cfg.camera_pitch_deg);
    cfg.pose_noise.xy_std_m = args.pose_noise_xy.unwrap_or(cfg.pose_noise.xy_std_m);
    cfg.pose_noise.yaw_std_deg = args.pose_noise_yaw_deg.unwrap_or(cfg.pose_noise.yaw_std_deg);
    cfg.live_runs = args.live_runs.unwrap_or(cfg.live_runs);
    cfg.live_frames = args.live_frames.unwrap_or(cfg.live_frames);
    cfg.anti_alias = !args.no_aa;
    let start = Instant::now();
    let manifest = generate(&args.out, &cfg, preset.name(), args.seed, &args.domains)?;
    let frames: usize = manifest.domains.iter().flat_map(|d| &d.runs).map(|r| r.frames.len()).sum();
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "rendered {frames} frames at {}x{} into {} in {secs:.1} s ({:.1} frames/s on {} threads)",
        cfg.width,
        cfg.height,
        args.out.display(),
        frames as f64 / secs,
        rayon::current_num_threads()
    );
    Ok(())
}

/// Per domain: a live frame showing a change, the reference frame nearest to it, and its mask, at half size.
fn write_examples(ds: &Dataset, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    for d in &ds.manifest.domains {
        let of_kind = |k| d.runs.iter().filter(move |r| r.kind == k).flat_map(|r| &r.frames);
        // A typical view of a change: the upper quartile of changed area among frames showing one.
        let mut showing: Vec<&FrameEntry> = of_kind(RunKind::Live).filter(|f| f.changed_pixels > Some(0)).collect();
        showing.sort_by_key(|f| f.changed_pixels);
        let live = *showing.get(showing.len() * 3 / 4).context("no live frame shows a change")?;
        let dist = |f: &&FrameEntry| {
            let dyaw = (f.pose.yaw - live.pose.yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            (f.pose.x - live.pose.x).hypot(f.pose.y - live.pose.y) + dyaw.abs()
        };
        let reference =
            of_kind(RunKind::Reference).min_by(|a, b| dist(a).total_cmp(&dist(b))).context("no reference frame")?;
        let half = |img: &image::RgbImage| resize(img, img.width() / 2, img.height() / 2, FilterType::Triangle);
        let name = d.domain.name();
        half(&ds.rgb(reference)?).save(dir.join(format!("{name}_reference.png")))?;
        half(&ds.rgb(live)?).save(dir.join(format!("{name}_live.png")))?;
        if let Some(m) = ds.mask(live)? {
            let m = resize(&m, m.width() / 2, m.height() / 2, FilterType::Nearest);
            m.save(dir.join(format!("{name}_mask.png")))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Wrapper {
        #[command(flatten)]
        sim: SimArgs,
    }

    #[test]
    fn parses_domain_lists_and_defaults() {
        let w = Wrapper::parse_from(["x", "--preset", "tiny", "--out", "d", "--domains", "store,office"]);
        assert_eq!(w.sim.domains, vec![Domain::Store, Domain::Office]);
        assert_eq!(w.sim.preset, Some(Preset::Tiny));
        let w = Wrapper::parse_from(["x", "--out", "d", "--stats"]);
        assert_eq!(w.sim.domains, Domain::ALL.to_vec());
        assert!(run(&Wrapper::parse_from(["x", "--out", "d"]).sim).is_err());
    }
}
