//! Measures stage 1 (DIS flow + uncertainty) on the project's simulator against exact ground-truth flow.
//!
//! For each evaluated live frame: pair it with a reference frame by the service's own rule on SLAM poses
//! (`SiteMap::pair` with the default limits, DESIGN §2 stage 0; a frame the service would refuse is counted
//! and skipped), align the reference onto the live frame, and compare the flow with the
//! simulator's ground truth (from depth and true poses) on *static valid* pixels: ground truth valid (not
//! occluded, inside the reference) and not marked changed. Reports end-point error statistics and the
//! sparsification AUC of the uncertainty (remove the most uncertain pixels progressively; area under the
//! mean-EPE curve, against the oracle that removes the largest errors first).
//!
//! ```text
//! cargo run --release --example flow_eval -- --generate /tmp/vd_sim [--frames 4] [--reference-spacing 0.05] [--seed 7]
//! cargo run --release --example flow_eval -- --data /tmp/vd_sim [--prior none|plane|floor|refit|descriptors|oracle] [--variational 5] [--max 3]
//! cargo run --release --example flow_eval -- --data /tmp/vd_sim --prior descriptors --calibrated slam|true [--passes 2] [--pose-prior 0.02] [--floor 0|1]
//! ```
//!
//! `--calibrated` evaluates the stage 1 of `vision::calibrated`, which knows the dataset's camera
//! (intrinsics and mounting): `slam` from the SLAM poses as the service would, `true` from the simulator's
//! true poses (a bound). Each pair then also reports how far the true flow lies from the epipolar lines of
//! the geometry used.
//!
//! `--generate` renders (`--seed`, 7 unless given) one live run of `--frames` frames per domain with the simulator's default (`paper`)
//! settings: its live-run offsets (≤ 0.3 m sideways, ≤ 5° of yaw) and its reference spacing (0.05 m, as the
//! service's training and test sets); `--reference-spacing 0.3` gives the sparser `small` preset's spacing
//! that the first measurements used.
//!
//! Other knobs: `--stride`, `--iterations`, `--blur`, `--finest`, `--min-gradient`, `--propagation`,
//! `--tau-texture`, `--global-radius`, `--png DIR` (live | warped reference | EPE×10 | uncertainty per frame).
//!
//! Priors come from SLAM poses and the camera mounting only (the service has no live depth): `plane` is
//! the homography of a fronto-parallel plane 3 m ahead, `floor` that of the floor, `refit` a RANSAC
//! homography on the confident correspondences of a first prior-less pass; `descriptors` is what the service
//! uses, the homography that RANSAC verifies on the patch-descriptor matches of the pair (stage 2's
//! `match_reference`); `oracle` is a bound for comparison, the homography fitted to the ground-truth flow.

use changedet::domain::Pose;
use changedet::index::{PairingParams, SiteMap};
use changedet::preprocess::{ReferenceFrames, index_references};
use changedet::sim::{self, Camera, Dataset, Domain, DomainEntry, FrameEntry, Pose2, Preset, RunKind};
use changedet::vision::calibrated::{self, CalibratedParams};
use changedet::vision::flow::{DisFrame, DisParams};
use changedet::vision::ransac::{Correspondence, Homography};
use changedet::vision::uncertainty::{UncertaintyParams, align_between};
use changedet::vision::{GrayImage, RgbImage};
use std::error::Error;
use std::path::PathBuf;
use std::time::Instant;

type Res<T> = Result<T, Box<dyn Error + Send + Sync>>;

/// Where `--calibrated` takes its poses from.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Poses {
    /// The SLAM poses, corrected on the matches: what the service has.
    Slam,
    /// The simulator's true poses, taken as exact: a bound, what a perfect pose estimate would give.
    True,
}

/// Where the homography prior comes from (SLAM poses and the camera mounting only; never from depth).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Prior {
    /// No prior: plain coarse-to-fine.
    None,
    /// The homography induced by a fronto-parallel plane 3 m ahead.
    Plane,
    /// The homography induced by the floor (camera height and pitch are known).
    Floor,
    /// Two passes: RANSAC homography on the confident correspondences of a first prior-less pass.
    Refit,
    /// The service's own prior: the RANSAC homography of the patch-descriptor matches (shipped descriptor
    /// model, `inference.descriptor_model`; needs `ORT_DYLIB_PATH`, as `make` sets it).
    Descriptors,
    /// A bound, not a prior the service could have: the RANSAC homography of the ground-truth flow itself
    /// (static valid pixels, 1 px threshold), what the best single homography prior would give.
    Oracle,
}

struct Args {
    data: PathBuf,
    generate: bool,
    frames: usize,
    reference_spacing_m: f64,
    max_per_domain: usize,
    prior: Prior,
    png: Option<PathBuf>,
    dis: DisParams,
    unc: UncertaintyParams,
    calibrated: Option<Poses>,
    calibrated_params: CalibratedParams,
    seed: u64,
}

fn parse() -> Res<Args> {
    let mut a = Args {
        data: PathBuf::from("/tmp/vd_sim"),
        generate: false,
        frames: 4,
        reference_spacing_m: Preset::Paper.config().reference_spacing_m,
        max_per_domain: usize::MAX,
        prior: Prior::None,
        png: None,
        dis: DisParams::default(),
        unc: UncertaintyParams::default(),
        calibrated: None,
        calibrated_params: CalibratedParams::default(),
        seed: 7,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut v = || it.next().ok_or_else(|| format!("{k} needs a value"));
        match k.as_str() {
            "--data" => a.data = v()?.into(),
            "--generate" => (a.data, a.generate) = (v()?.into(), true),
            "--frames" => a.frames = v()?.parse()?,
            "--seed" => a.seed = v()?.parse()?,
            "--reference-spacing" => a.reference_spacing_m = v()?.parse()?,
            "--max" => a.max_per_domain = v()?.parse()?,
            "--prior" => {
                a.prior = match v()?.as_str() {
                    "none" => Prior::None,
                    "plane" => Prior::Plane,
                    "floor" => Prior::Floor,
                    "refit" => Prior::Refit,
                    "descriptors" => Prior::Descriptors,
                    "oracle" => Prior::Oracle,
                    other => {
                        return Err(format!("--prior none|plane|floor|refit|descriptors|oracle, not {other}").into());
                    }
                }
            }
            "--calibrated" => {
                a.calibrated = Some(match v()?.as_str() {
                    "slam" => Poses::Slam,
                    "true" => Poses::True,
                    other => return Err(format!("--calibrated slam|true, not {other}").into()),
                })
            }
            "--passes" => {
                a.calibrated_params.passes = v()?.parse()?;
                if a.calibrated_params.passes == 0 {
                    return Err("--passes counts the service's own DIS pass too: at least 1".into());
                }
            }
            "--pose-prior" => a.calibrated_params.pose_prior = v()?.parse()?,
            "--floor" => {
                a.calibrated_params.floor = match v()?.as_str() {
                    "1" => true,
                    "0" => false,
                    other => return Err(format!("--floor 0|1, not {other}").into()),
                }
            }
            "--png" => a.png = Some(v()?.into()),
            "--variational" => a.dis.variational_iterations = v()?.parse()?,
            "--stride" => a.dis.patch_stride = v()?.parse()?,
            "--iterations" => a.dis.iterations = v()?.parse()?,
            "--min-gradient" => a.dis.min_gradient = v()?.parse()?,
            "--propagation" => a.dis.propagation_iterations = v()?.parse()?,
            "--tau-texture" => a.unc.tau_texture = v()?.parse()?,
            "--blur" => a.dis.blur_sigma = v()?.parse()?,
            "--finest" => a.dis.finest_level = v()?.parse()?,
            "--global-radius" => a.dis.global_search_radius = v()?.parse()?,
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    Ok(a)
}

/// One domain's reference frames indexed as the service indexes a site (`changedet preprocess`'s index), so
/// that each live frame is paired by the service's own rule (`SiteMap::pair`, default limits).
struct References<'a> {
    map: SiteMap,
    frames: ReferenceFrames<'a>,
}

impl<'a> References<'a> {
    fn new(domain: &'a DomainEntry) -> Res<Self> {
        let (map, frames) = index_references(domain)?;
        Ok(Self { map, frames })
    }

    /// The reference a detection at `live` would be aligned with; `None` where the service refuses it (no
    /// reference within its distance and yaw limits).
    fn pair(&self, live: &Pose2) -> Res<Option<&'a FrameEntry>> {
        let pose = Pose::new(live.x, live.y, live.yaw)?;
        let paired = self.map.pair(&pose, &PairingParams::default()).ok();
        Ok(paired.map(|p| self.frames[&p.matched].1))
    }
}

/// Homography prior from SLAM poses alone, fitted to 25 live pixels mapped through a plane into the reference.
fn pose_prior(camera: &Camera, kind: Prior, live: Pose2, reference: Pose2) -> Option<Homography> {
    let (tf, sf) = (camera.frame(live), camera.frame(reference));
    let (w, h) = (camera.intrinsics.width as f32, camera.intrinsics.height as f32);
    let mut m = Vec::new();
    for j in 0..5 {
        for i in 0..5 {
            let u = w * (0.1 + 0.2 * i as f32);
            let (v, depth) = match kind {
                Prior::None | Prior::Refit | Prior::Descriptors | Prior::Oracle => return None,
                Prior::Plane => (h * (0.1 + 0.2 * j as f32), 3.0),
                Prior::Floor => {
                    // Rows below the horizon; the ray parameter of `ray_dir` is camera depth.
                    let v = h * (0.75 + 0.05 * j as f32);
                    let dz = tf.ray_dir(u, v).z;
                    (v, -tf.origin.z / dz.min(-1e-3))
                }
            };
            let (us, vs, _) = sf.project(tf.backproject(u, v, depth))?;
            m.push(Correspondence {
                from: [f64::from(u) - 0.5, f64::from(v) - 0.5],
                to: [f64::from(us) - 0.5, f64::from(vs) - 0.5],
            });
        }
    }
    Homography::fit_dlt(&m)
}

/// The service's prior: the homography RANSAC verifies on the descriptor matches of live and reference.
fn descriptor_prior(
    model: &changedet::inference::PatchDescriptor,
    ds: &Dataset,
    live: &FrameEntry,
    reference: &FrameEntry,
) -> Res<Option<Homography>> {
    let describe = |f: &FrameEntry| -> Res<changedet::vision::DescriptorGrid> {
        let img = ds.rgb(f)?;
        Ok(model.describe(&RgbImage::from_rgb8(img.width() as usize, img.height() as usize, img.as_raw())?)?)
    };
    let params = changedet::vision::attention::AttentionParams::default();
    Ok(changedet::vision::attention::match_reference(&describe(live)?, &describe(reference)?, &params).homography)
}

/// The RANSAC homography (1 px threshold) of the ground-truth flow on every 8th static valid pixel.
fn oracle_prior(gt: &sim::Flow, changed: Option<&image::GrayImage>, w: usize) -> Option<Homography> {
    let m: Vec<Correspondence> = (0..gt.flow.len())
        .step_by(8)
        .filter(|&i| gt.valid[i] && changed.is_none_or(|c| c.as_raw()[i] == 0))
        .map(|i| {
            let from = [(i % w) as f64, (i / w) as f64];
            let f = gt.flow[i];
            Correspondence { from, to: [from[0] + f64::from(f[0]), from[1] + f64::from(f[1])] }
        })
        .collect();
    ransac_homography(&m, 1.0)
}

/// Homography from the confident correspondences (uncertainty < 0.3, every 8th pixel) of a first pass.
fn refit_prior(al: &changedet::vision::uncertainty::Alignment) -> Option<Homography> {
    let m: Vec<Correspondence> = calibrated::confident_matches(&al.flow, &al.uncertainty, 8, 0.3)
        .into_iter()
        .map(|(from, to)| Correspondence { from, to })
        .collect();
    ransac_homography(&m, 3.0)
}

/// The RANSAC homography of `matches` at `threshold_px`, `None` without consensus.
fn ransac_homography(matches: &[Correspondence], threshold_px: f64) -> Option<Homography> {
    let cfg = changedet::vision::RansacConfig { inlier_threshold_px: threshold_px, ..Default::default() };
    changedet::vision::ransac::estimate_homography(matches, &cfg).ok().map(|r| r.model)
}

/// Mean EPE after removing the first `k/20` of `order` (k = 0..20), trapezoid-integrated over [0, 0.95].
fn sparsification_auc(epe: &[f32], order: &[u32]) -> f64 {
    let n = order.len();
    let total: f64 = epe.iter().map(|&e| f64::from(e)).sum();
    let mut removed = 0.0;
    let mut curve = Vec::new();
    let mut next = 0;
    for k in 0..20 {
        let cut = n * k / 20;
        while next < cut {
            removed += f64::from(epe[order[next] as usize]);
            next += 1;
        }
        curve.push((total - removed) / (n - cut) as f64);
    }
    curve.windows(2).map(|w| 0.5 * (w[0] + w[1]) * 0.05).sum()
}

fn median(v: &mut [f32]) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

/// Writes live | warped reference | EPE×10 | uncertainty as one grey PNG, for eyeballing failures.
fn write_debug(
    dir: &std::path::Path,
    name: &str,
    live: &GrayImage,
    reference: &GrayImage,
    al: &changedet::vision::uncertainty::Alignment,
    gt: &sim::Flow,
) -> Res<()> {
    std::fs::create_dir_all(dir)?;
    let (w, h) = (live.width(), live.height());
    let warped = changedet::vision::warp::warp(reference, &al.flow)?;
    let mut out = vec![0u8; 4 * w * h];
    let to8 = |v: f32| (v * 255.0).round().clamp(0.0, 255.0) as u8;
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let f = al.flow.data()[i];
            let e = if gt.valid[i] { (f[0] - gt.flow[i][0]).hypot(f[1] - gt.flow[i][1]) / 25.5 } else { 0.0 };
            let row = &mut out[y * 4 * w..(y + 1) * 4 * w];
            row[x] = to8(live.data()[i]);
            row[w + x] = to8(warped.image.data()[i]);
            row[2 * w + x] = to8(e);
            row[3 * w + x] = to8(al.uncertainty.data()[i]);
        }
    }
    image::save_buffer(dir.join(format!("{name}.png")), &out, (4 * w) as u32, h as u32, image::ColorType::L8)?;
    Ok(())
}

fn generate(a: &Args) -> Res<()> {
    let cfg = sim::SimConfig {
        live_runs: 1,
        live_frames: a.frames,
        reference_spacing_m: a.reference_spacing_m,
        live_segment_m: 3.0,
        ..Preset::Paper.config()
    };
    let t = Instant::now();
    sim::generate(&a.data, &cfg, "flow-eval", a.seed, &Domain::ALL)?;
    println!("generated {} in {:.1} s", a.data.display(), t.elapsed().as_secs_f64());
    Ok(())
}

fn main() -> Res<()> {
    let a = parse()?;
    if a.generate {
        return generate(&a);
    }
    let ds = Dataset::load(&a.data)?;
    let descriptor = match a.prior {
        Prior::Descriptors => {
            let config = changedet::config::Config::defaults().inference;
            changedet::inference::init_runtime(&config)?;
            changedet::inference::Models::load(&config)?.descriptor
        }
        _ => None,
    };
    let camera = ds.manifest.camera;
    let (w, h) = (camera.intrinsics.width as usize, camera.intrinsics.height as usize);
    let vision_camera = camera.site_camera().for_frames(w, h);
    let (mut all_epe, mut all_unc, mut all_textured) = (Vec::new(), Vec::new(), Vec::new());
    let mut secs = Vec::new();
    println!("params: {:?}, prior: {:?}\n{:?}", a.dis, a.prior, a.unc);
    for d in &ds.manifest.domains {
        let refs = References::new(d)?;
        let lives: Vec<&FrameEntry> =
            d.runs.iter().filter(|r| r.kind == RunKind::Live).flat_map(|r| &r.frames).take(a.max_per_domain).collect();
        let (mut dom_epe, mut refused) = (Vec::new(), 0usize);
        for live in lives {
            let Some(reference) = refs.pair(&live.slam_pose)? else {
                refused += 1;
                continue;
            };
            let to_gray = |f: &FrameEntry| -> Res<GrayImage> {
                let img = ds.rgb(f)?;
                Ok(RgbImage::from_rgb8(w, h, img.as_raw())?.to_gray())
            };
            let (lg, rg) = (to_gray(live)?, to_gray(reference)?);
            let gt =
                sim::ground_truth_flow(&camera, &ds.depth_m(live)?, live.pose, &ds.depth_m(reference)?, reference.pose);
            let mask = ds.mask(live)?;
            let prior = match (&descriptor, a.prior) {
                (Some(model), _) => descriptor_prior(model, &ds, live, reference)?,
                (None, Prior::Oracle) => oracle_prior(&gt, mask.as_ref(), w),
                (None, kind) => pose_prior(&camera, kind, live.slam_pose, reference.slam_pose),
            };
            let t = Instant::now();
            let frames = DisFrame::pair(&lg, &rg, &a.dis);
            let mut al = align_between(&frames.0, &frames.1, prior.as_ref(), &a.dis, &a.unc)?;
            let prior = if a.prior == Prior::Refit {
                let h = refit_prior(&al);
                al = align_between(&frames.0, &frames.1, h.as_ref(), &a.dis, &a.unc)?;
                h
            } else {
                prior
            };
            let mut geometry = None;
            if let Some(poses) = a.calibrated {
                let (pair, exact_poses) = match poses {
                    Poses::Slam => ((live.slam_pose.into(), reference.slam_pose.into()), false),
                    Poses::True => ((live.pose.into(), reference.pose.into()), true),
                };
                let params = CalibratedParams { exact_poses, ..a.calibrated_params };
                let refined = calibrated::align(
                    &vision_camera,
                    (&frames.0, &frames.1),
                    al.clone(),
                    pair,
                    &a.dis,
                    &a.unc,
                    &params,
                    true,
                );
                // The flow and uncertainty evaluated are the geometric ones (`al.backward` stays DIS's).
                al.flow = refined.flow;
                al.uncertainty = refined.uncertainty.ok_or("the geometric flows have no uncertainty")?;
                geometry = Some(refined.geometry);
            }
            secs.push(t.elapsed().as_secs_f64());
            let epipolar = geometry.map_or(String::new(), |g| {
                let mut off: Vec<f32> = (0..w * h)
                    .step_by(7)
                    .filter(|&i| gt.valid[i])
                    .map(|i| {
                        let (x, f) = ([(i % w) as f64, (i / w) as f64], gt.flow[i]);
                        g.epipolar_distance(x, [x[0] + f64::from(f[0]), x[1] + f64::from(f[1])]) as f32
                    })
                    .collect();
                if off.is_empty() {
                    String::new()
                } else {
                    format!("; true flow {:.2} px off the epipolar lines", median(&mut off))
                }
            });
            if let Some(dir) = &a.png {
                write_debug(dir, &format!("{}_{}", d.domain.name(), live.index), &lg, &rg, &al, &gt)?;
            }
            let (gx, gy) = changedet::vision::filter::sobel(&changedet::vision::filter::gaussian_blur(&lg, 1.0));
            let (mut textured, mut prior_epe) = (Vec::new(), Vec::new());
            let mut frame_epe = Vec::new();
            for i in 0..w * h {
                let changed = mask.as_ref().is_some_and(|m| m.as_raw()[i] > 0);
                if !gt.valid[i] || changed {
                    continue;
                }
                let (f, g) = (al.flow.data()[i], gt.flow[i]);
                let e = (f[0] - g[0]).hypot(f[1] - g[1]);
                frame_epe.push(e);
                if gx.data()[i].hypot(gy.data()[i]) > 0.01 {
                    textured.push(e);
                }
                if let Some(q) = prior.as_ref().and_then(|hm| hm.apply([(i % w) as f64, (i / w) as f64])) {
                    let pf = [q[0] as f32 - (i % w) as f32, q[1] as f32 - (i / w) as f32];
                    prior_epe.push((pf[0] - g[0]).hypot(pf[1] - g[1]));
                }
                all_unc.push(al.uncertainty.data()[i]);
            }
            let gt_mag: Vec<f32> =
                gt.flow.iter().zip(&gt.valid).filter(|(_, v)| **v).map(|(f, _)| f[0].hypot(f[1])).collect();
            let mut gm = gt_mag.clone();
            let mut fe = frame_epe.clone();
            println!(
                "{:9} live {:3} ↔ ref {:3}: median |gt flow| {:6.2} px, median EPE {:6.3} px, {:5.1}% valid static; textured {:5.1}% EPE {:6.3}; prior EPE {:6.3}{epipolar}",
                d.domain.name(),
                live.index,
                reference.index,
                if gm.is_empty() { f32::NAN } else { median(&mut gm) },
                if fe.is_empty() { f32::NAN } else { median(&mut fe) },
                100.0 * frame_epe.len() as f64 / (w * h) as f64,
                100.0 * textured.len() as f64 / (w * h) as f64,
                if textured.is_empty() { f32::NAN } else { median(&mut textured) },
                if prior_epe.is_empty() { f32::NAN } else { median(&mut prior_epe) },
            );
            all_textured.extend_from_slice(&textured);
            dom_epe.extend_from_slice(&frame_epe);
            all_epe.extend(frame_epe);
        }
        if !dom_epe.is_empty() {
            println!(
                "{:9} median EPE {:.3} px over {} px ({refused} live frames refused by the pairing limits)",
                d.domain.name(),
                median(&mut dom_epe),
                dom_epe.len()
            );
        }
    }
    if all_epe.is_empty() {
        return Err("no evaluable pixels".into());
    }
    let n = all_epe.len();
    let mean = all_epe.iter().map(|&e| f64::from(e)).sum::<f64>() / n as f64;
    let outliers = all_epe.iter().filter(|&&e| e > 3.0).count() as f64 / n as f64;
    let mut by_unc: Vec<u32> = (0..n as u32).collect();
    by_unc.sort_by(|&i, &j| all_unc[j as usize].total_cmp(&all_unc[i as usize]));
    let mut by_err: Vec<u32> = (0..n as u32).collect();
    by_err.sort_by(|&i, &j| all_epe[j as usize].total_cmp(&all_epe[i as usize]));
    let (auc_u, auc_o) = (sparsification_auc(&all_epe, &by_unc), sparsification_auc(&all_epe, &by_err));
    let auc_rand = mean * 0.95;
    let mut e = all_epe.clone();
    secs.sort_by(f64::total_cmp);
    println!("ALL: {} frames, {n} static valid px", secs.len());
    let nt = all_textured.len();
    if nt > 0 {
        println!("  textured (|grad| > 0.01/px) static valid: {nt} px, median EPE {:.3} px", median(&mut all_textured));
    }
    println!("  median EPE {:.3} px, mean EPE {mean:.3} px, EPE > 3 px: {:.1}%", median(&mut e), 100.0 * outliers);
    println!(
        "  sparsification AUC: uncertainty {auc_u:.4}, oracle {auc_o:.4}, random {auc_rand:.4} (AUSE {:.4})",
        auc_u - auc_o
    );
    println!("  align (fwd+bwd+uncertainty) median {:.3} s per frame", secs[secs.len() / 2]);
    Ok(())
}
