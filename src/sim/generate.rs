//! Renders a whole data set: sites, runs, images, ground truth and the manifest.
//!
//! Everything random is drawn up front, on one thread, from generators forked per domain and per run, so
//! the plan depends only on the seed; frames then render in parallel and are pure functions of the plan.
//! The same seed therefore gives identical files for any thread count.

use super::camera::Camera;
use super::changes::sample_changes;
use super::config::SimConfig;
use super::dataset::{
    DomainEntry, FORMAT_VERSION, FrameEntry, Manifest, RunEntry, RunKind, write_depth, write_gray, write_rgb,
};
use super::domains::{Domain, Site};
use super::ground_truth::live_change_mask;
use super::render::render;
use super::rng::{Rng, hash2};
use super::runs::{PathCurve, RunPlan, live_run, reference_run};
use super::scene::{Object, Scene};
use anyhow::{Context, Result};
use rayon::prelude::*;
use std::path::Path;

/// Renders `domains` into `out` and writes `out/manifest.json`; returns the manifest.
pub fn generate(out: &Path, cfg: &SimConfig, preset: &str, seed: u64, domains: &[Domain]) -> Result<Manifest> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let camera = cfg.camera();
    let mut entries = Vec::new();
    for &domain in domains {
        entries.push(generate_domain(out, cfg, &camera, seed, domain)?);
    }
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        generator: format!("changedet-sim {}", env!("CARGO_PKG_VERSION")),
        seed,
        preset: preset.to_string(),
        config: cfg.clone(),
        camera,
        domains: entries,
    };
    let path = out.join("manifest.json");
    let text = serde_json::to_string_pretty(&manifest)?;
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    Ok(manifest)
}

fn generate_domain(out: &Path, cfg: &SimConfig, camera: &Camera, seed: u64, domain: Domain) -> Result<DomainEntry> {
    let site_seed = hash2(seed, domain as u64 + 1);
    let mut site = Site::generate(domain, site_seed);
    let path = PathCurve::new(&site.path);
    let mut rng = Rng::new(hash2(site_seed, 0x7275_6e73));
    let reference = site.scene_with(&site.clutter);
    let mut runs = Vec::new();
    for r in 0..cfg.reference_runs {
        let plan = reference_run(&path, cfg, site.lamp_power, &mut rng.fork(r as u64));
        let id = format!("ref{r:02}");
        let rel = format!("{}/{id}", domain.name());
        let frames = render_run(out, &rel, cfg, camera, &plan, &reference, None)?;
        let frames = frames.into_iter().map(|(f, _)| f).collect();
        runs.push(run_entry(id, RunKind::Reference, &plan, frames));
    }
    for r in 0..cfg.live_runs {
        let mut run_rng = rng.fork(0x1000 + r as u64);
        let plan = live_run(&path, cfg, site.lamp_power, &mut run_rng);
        let limits = (cfg.min_changes, cfg.max_changes);
        let mut state = sample_changes(&mut site, &reference, camera, &plan.poses, limits, &mut run_rng);
        let live = site.scene_with(&state.clutter);
        let keys: Vec<u32> = state.changes.iter().map(|c| c.key).collect();
        let id = format!("live{r:02}");
        let ref_changed: Vec<Object> = site.clutter.iter().filter(|o| keys.contains(&o.key)).copied().collect();
        let gt = Some((ref_changed.as_slice(), keys.as_slice()));
        let rel = format!("{}/{id}", domain.name());
        let frames = render_run(out, &rel, cfg, camera, &plan, &live, gt)?;
        for (change, visible) in state.changes.iter_mut().zip(count_visible(&keys, &frames)) {
            change.visible_frames = visible;
        }
        let frames = frames.into_iter().map(|(f, _)| f).collect();
        runs.push(RunEntry { changes: state.changes, ..run_entry(id, RunKind::Live, &plan, frames) });
    }
    Ok(DomainEntry { domain, site_seed, runs })
}

fn run_entry(id: String, kind: RunKind, plan: &RunPlan, frames: Vec<FrameEntry>) -> RunEntry {
    RunEntry { id, kind, lighting: plan.lighting, sensor: plan.sensor, changes: Vec::new(), frames }
}

fn count_visible(keys: &[u32], frames: &[(FrameEntry, Vec<u32>)]) -> Vec<usize> {
    keys.iter().map(|k| frames.iter().filter(|(_, seen)| seen.contains(k)).count()).collect()
}

/// Renders and writes one run into `out/rel`. With `gt = Some((reference_changed_objects, changed_keys))`
/// the frames are live frames and get a change mask; each frame comes back with the changed keys visible
/// in it.
fn render_run(
    out: &Path,
    rel: &str,
    cfg: &SimConfig,
    camera: &Camera,
    plan: &RunPlan,
    scene: &Scene,
    gt: Option<(&[Object], &[u32])>,
) -> Result<Vec<(FrameEntry, Vec<u32>)>> {
    for sub in ["rgb", "depth", "mask"] {
        if sub != "mask" || gt.is_some() {
            std::fs::create_dir_all(out.join(rel).join(sub))?;
        }
    }
    let (w, h) = (cfg.width, cfg.height);
    plan.poses
        .par_iter()
        .zip(&plan.slam_poses)
        .enumerate()
        .map(|(index, (&pose, &slam_pose))| {
            let sensor = Some((&plan.sensor, index as u64));
            let frame = render(scene, camera, pose, &plan.lighting, cfg.anti_alias, sensor);
            let name = |sub: &str| format!("{rel}/{sub}/{index:06}.png");
            let mut entry = FrameEntry {
                index,
                pose,
                slam_pose,
                rgb: name("rgb"),
                depth: name("depth"),
                mask: None,
                changed_pixels: None,
            };
            let mut seen = Vec::new();
            if let Some((ref_changed, keys)) = gt {
                let (mask, visible) = live_change_mask(&frame, camera, pose, ref_changed, keys);
                seen = visible;
                entry.changed_pixels = Some(mask.iter().filter(|&&m| m != 0).count() as u64);
                entry.mask = Some(name("mask"));
                write_gray(&out.join(name("mask")), w, h, mask)?;
            }
            write_depth(&out.join(&entry.depth), w, h, &frame.depth)?;
            write_rgb(&out.join(&entry.rgb), w, h, frame.rgb)?;
            Ok((entry, seen))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::config::Preset;
    use crate::sim::dataset::Dataset;

    fn temp_dir(tag: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("changedet-sim-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    fn files(root: &Path) -> Vec<(String, Vec<u8>)> {
        let mut out = Vec::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(dir) = stack.pop() {
            for e in std::fs::read_dir(dir).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                    out.push((rel, std::fs::read(&p).unwrap()));
                }
            }
        }
        out.sort();
        out
    }

    #[test]
    fn same_seed_gives_same_bytes_for_any_thread_count() {
        let cfg = Preset::Tiny.config();
        let domains = [Domain::Store, Domain::Hallway];
        let render_with = |threads: usize, tag: &str| {
            let dir = temp_dir(tag);
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| generate(&dir, &cfg, "tiny", 42, &domains)).unwrap();
            let f = files(&dir);
            std::fs::remove_dir_all(&dir).unwrap();
            f
        };
        let (a, b) = (render_with(1, "det1"), render_with(3, "det3"));
        assert!(a.len() > 10);
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!(x == y, "{} differs", x.0);
        }
        let c = render_with(2, "det-other-seed-dir");
        assert_eq!(a, c);
    }

    #[test]
    fn dataset_round_trips_through_disk() {
        let dir = temp_dir("load");
        let cfg = Preset::Tiny.config();
        let written = generate(&dir, &cfg, "tiny", 7, &[Domain::Office]).unwrap();
        let ds = Dataset::load(&dir).unwrap();
        assert_eq!(ds.manifest, written);
        let entry = ds.domain(Domain::Office).unwrap();
        let live = entry.runs.iter().find(|r| r.kind == RunKind::Live).unwrap();
        assert!(!live.changes.is_empty());
        let frame = &live.frames[0];
        let rgb = ds.rgb(frame).unwrap();
        assert_eq!((rgb.width(), rgb.height()), (cfg.width, cfg.height));
        let depth = ds.depth_m(frame).unwrap();
        let scene = Site::generate(Domain::Office, entry.site_seed).scene_with(&[]);
        let rendered = render(&scene, &cfg.camera(), frame.pose, &live.lighting, false, None);
        // Walls, floor and fixed furniture agree with a fresh render to the millimetre quantisation.
        let close = depth.iter().zip(&rendered.depth).filter(|(a, b)| (*a - *b).abs() <= 0.0006).count();
        assert!(close * 10 >= depth.len() * 8, "{close} of {}", depth.len());
        let mask = ds.mask(frame).unwrap().unwrap();
        let ones = mask.as_raw().iter().filter(|&&m| m == 255).count() as u64;
        assert_eq!(Some(ones), frame.changed_pixels);
        assert!(mask.as_raw().iter().all(|&m| m == 0 || m == 255));
        std::fs::write(dir.join("manifest.json"), r#"{"format_version": 999}"#).unwrap();
        assert!(Dataset::load(&dir).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
