//! The live pose, corrected on DIS's confident matches.
//!
//! SLAM poses are a few centimetres and a fraction of a degree off (the simulator's `PoseNoise`: 3 cm,
//! 0.5° per pose), which at a metre's depth is several pixels; the matches see the error, since with the
//! right pose they lie on their epipolar lines. The cost is truncated (a wrong match costs at most `τ²`)
//! and searched on grids rather than descended, because it has many local minima where DIS is wrong on a
//! repeated texture.

use rayon::prelude::*;

use super::geometry::{Camera, Geometry, Match, PlanarPose};
use crate::vision::GrayImage;
use crate::vision::flow::FlowField;

/// Standard deviation assumed for the relative SLAM error of two poses: √2 times the simulator's per-pose
/// noise (3 cm, 0.5°), as if the two were independent.
const POSE_SIGMA_M: f64 = 0.042;
const POSE_SIGMA_YAW_DEG: f64 = 0.7;

/// DIS's matches `(live, reference)` where its uncertainty is below `max_uncertainty`, every `step`-th
/// pixel in both directions (starting at `step / 2`).
pub fn confident_matches(flow: &FlowField, unc: &GrayImage, step: usize, max_uncertainty: f32) -> Vec<Match> {
    let mut matches = Vec::new();
    for y in (step / 2..flow.height()).step_by(step) {
        for x in (step / 2..flow.width()).step_by(step) {
            if unc.get(x, y) < max_uncertainty {
                let f = flow.get(x, y);
                let from = [x as f64, y as f64];
                matches.push((from, [from[0] + f64::from(f[0]), from[1] + f64::from(f[1])]));
            }
        }
    }
    matches
}

/// One grid search: half-ranges and steps in metres and degrees, the truncation in pixels, and every how
/// many matches it uses (the coarse search has the most poses and needs the fewest matches).
struct Stage {
    range_m: f64,
    step_m: f64,
    range_deg: f64,
    step_deg: f64,
    tau_px: f64,
    match_stride: usize,
}

const STAGES: [Stage; 3] = [
    Stage { range_m: 0.10, step_m: 0.01, range_deg: 1.5, step_deg: 0.1, tau_px: 3.0, match_stride: 8 },
    Stage { range_m: 0.012, step_m: 0.003, range_deg: 0.12, step_deg: 0.02, tau_px: 1.5, match_stride: 2 },
    Stage { range_m: 0.004, step_m: 0.001, range_deg: 0.025, step_deg: 0.005, tau_px: 1.0, match_stride: 2 },
];

/// The live pose, corrected from `slam` so that `matches` lie on their epipolar lines: grid searches of
/// (δx, δy, δyaw), each finer and around the last one's best, of `Σ min(d², τ²)` plus
/// `pose_prior · N · τ² · (|δxy|² / σxy² + δyaw² / σyaw²)` for `N` matches (`δ` from `slam`). Without the
/// prior, pairs whose matches are mostly wrong slide to a motion that fits them. Without matches the SLAM
/// pose is kept. Every pass searches afresh: starting a later pass at the last one's pose was worse on
/// two of three sites (`docs/results.md`).
pub fn refine_pose(
    camera: &Camera,
    slam: PlanarPose,
    reference: PlanarPose,
    matches: &[Match],
    pose_prior: f64,
) -> PlanarPose {
    if matches.is_empty() {
        return slam;
    }
    let sigma_yaw = POSE_SIGMA_YAW_DEG.to_radians();
    let mut best = slam;
    for stage in &STAGES {
        let centre = best;
        let tau2 = stage.tau_px * stage.tau_px;
        let n_xy = (stage.range_m / stage.step_m).round() as i32;
        let n_yaw = (stage.range_deg / stage.step_deg).round() as i32;
        let used: Vec<Match> = matches.iter().step_by(stage.match_stride).copied().collect();
        let cost = |p: PlanarPose| {
            let g = Geometry::new(camera, p, reference);
            let fit: f64 = used.iter().map(|&(x, y)| g.epipolar_distance(x, y).powi(2).min(tau2)).sum();
            let deviation = ((p.x - slam.x).powi(2) + (p.y - slam.y).powi(2)) / POSE_SIGMA_M.powi(2)
                + ((p.yaw - slam.yaw) / sigma_yaw).powi(2);
            fit + pose_prior * used.len() as f64 * tau2 * deviation
        };
        best = (-n_yaw..=n_yaw)
            .into_par_iter()
            .flat_map_iter(|k| (-n_xy..=n_xy).flat_map(move |i| (-n_xy..=n_xy).map(move |j| (k, i, j))))
            .map(|(k, i, j)| PlanarPose {
                x: centre.x + f64::from(i) * stage.step_m,
                y: centre.y + f64::from(j) * stage.step_m,
                yaw: centre.yaw + (f64::from(k) * stage.step_deg).to_radians(),
            })
            .map(|p| (cost(p), p))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map_or(slam, |(_, p)| p);
    }
    best
}
