//! The live pose, corrected on DIS's confident matches.
//!
//! SLAM poses are a few centimetres and a fraction of a degree off (the simulator's `PoseNoise`: 3 cm,
//! 0.5° per pose), which at a metre's depth is several pixels; the matches see the error, since with the
//! right pose they lie on their epipolar lines. The lines alone cannot tell a baseline from its opposite,
//! and a baseline of a few centimetres lies within the SLAM error of its opposite (the sim-test store's
//! second run, `docs/results.md`, twenty-sixth session), so a match that a pose puts behind the live
//! camera (negative inverse depth) counts as wrong. The cost is truncated (a wrong match costs at most
//! `τ²`) and searched on grids rather than descended, because it has many local minima where DIS is wrong
//! on a repeated texture. A grid holds some 14 000 poses, so its cost is evaluated from each match's
//! residual as an affine function of the position ([`Geometry::residual_terms`]), eight matches at a time
//! in `f32`, rather than from a geometry per pose.

use rayon::prelude::*;

use nalgebra::Vector3;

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
/// (δx, δy, δyaw), each finer and around the last one's best, of `Σ min(d², τ²)` (`τ²` for a match behind
/// the live camera, [`Geometry::truncated_fit`]) plus `pose_prior · N · τ² · (|δxy|² / σxy² + δyaw² /
/// σyaw²)` for `N` matches (`δ` from `slam`). Without the prior, pairs whose matches are mostly wrong
/// slide to a motion that fits them. Without matches the SLAM pose is kept. Every pass searches afresh:
/// starting a later pass at the last one's pose was worse on two of three sites (`docs/results.md`).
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
        let steps = Geometry::baseline_steps(camera, reference, stage.step_m);
        let prior_weight = pose_prior * used.len() as f64 * tau2;
        // Per yaw, every position of the grid from the matches' residual terms, in the order of the
        // positions' (k, i, j): of equal costs, the first.
        best = (-n_yaw..=n_yaw)
            .into_par_iter()
            .flat_map_iter(|k| {
                let yaw = centre.yaw + (f64::from(k) * stage.step_deg).to_radians();
                let g = Geometry::new(camera, PlanarPose { yaw, ..centre }, reference);
                let blocks = TermBlocks::new(&g, &used, &steps);
                let used = &used;
                (-n_xy..=n_xy).flat_map(move |i| (-n_xy..=n_xy).map(move |j| (i, j))).map(move |(i, j)| {
                    let p = PlanarPose {
                        x: centre.x + f64::from(i) * stage.step_m,
                        y: centre.y + f64::from(j) * stage.step_m,
                        yaw,
                    };
                    // Without a baseline there are no lines: the exact distances' own fallback.
                    let fit = blocks
                        .truncated_fit(f64::from(i), f64::from(j), tau2)
                        .unwrap_or_else(|| Geometry::new(camera, p, reference).truncated_fit(used, tau2));
                    let deviation = ((p.x - slam.x).powi(2) + (p.y - slam.y).powi(2)) / POSE_SIGMA_M.powi(2)
                        + ((p.yaw - slam.yaw) / sigma_yaw).powi(2);
                    (fit + prior_weight * deviation, p)
                })
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map_or(slam, |(_, p)| p);
    }
    best
}

/// Matches evaluated together by [`TermBlocks::truncated_fit`]: the lanes of a block are independent, so
/// the compiler evaluates them in vector registers.
const LANES: usize = 8;

/// The matches' residual terms ([`Geometry::residual_terms`]) for one yaw, in blocks of [`LANES`]
/// matches, field by field, in `f32`: the grid's inner loop. `f32` is ample for ranking poses: the
/// affine values are formed from terms computed in `f64`, and a distance is off by about 1e-5 px.
pub(super) struct TermBlocks {
    /// Per block, the twelve terms of [`Geometry::residual_terms`], each lane by lane.
    blocks: Vec<[[f32; LANES]; 12]>,
    /// The baseline `K t` at the grid's centre and its steps, to find the position without one.
    baseline: [Vector3<f64>; 3],
}

impl TermBlocks {
    /// The terms of `matches` under `g`, the geometry at the grid's centre position and one yaw, with the
    /// grid's `steps` ([`Geometry::baseline_steps`]).
    pub(super) fn new(g: &Geometry, matches: &[Match], steps: &(Vector3<f64>, Vector3<f64>)) -> Self {
        let blocks = matches
            .chunks(LANES)
            .map(|chunk| {
                // Padding lanes: no residual (d = 0) on a defined line (lx = 1), in front (s = 1).
                let mut block = [[0.0f32; LANES]; 12];
                (block[3], block[9]) = ([1.0; LANES], [1.0; LANES]);
                for (lane, &(x, y)) in chunk.iter().enumerate() {
                    for (field, v) in g.residual_terms(x, y, steps).into_iter().enumerate() {
                        block[field][lane] = v as f32;
                    }
                }
                block
            })
            .collect();
        Self { blocks, baseline: [g.baseline(), steps.0, steps.1] }
    }

    /// `Σ min(d², τ²)` over the matches at grid position `(i, j)`, a match behind the live camera costing
    /// `τ²` ([`Geometry::truncated_fit`]), summed in `f64` block by block; `None` where the position has no
    /// baseline (the reference's own position), which has no epipolar lines. A match whose own line is
    /// undefined (a pixel at the epipole) counts as an outlier, `τ²`, where [`Geometry::epipolar_distance`]
    /// would measure it to the point at infinite depth.
    pub(super) fn truncated_fit(&self, i: f64, j: f64, tau2: f64) -> Option<f64> {
        let [kt, sx, sy] = &self.baseline;
        if (kt + sx * i + sy * j).norm_squared() < MIN_BASELINE2 {
            return None;
        }
        let (fi, fj, t2) = (i as f32, j as f32, tau2 as f32);
        let fit = self
            .blocks
            .iter()
            .map(|b| {
                let mut sum = [0.0f32; LANES];
                for (lane, s) in sum.iter_mut().enumerate() {
                    let at = |f: usize| b[f][lane] + fi * b[f + 1][lane] + fj * b[f + 2][lane];
                    let (d, lx, ly, sign) = (at(0), at(3), at(6), at(9));
                    // d² / n² against τ² without dividing the outliers (n² = 0 is an outlier too).
                    let (d2, n2) = (d * d, lx * lx + ly * ly);
                    *s = if sign >= 0.0 && d2 < t2 * n2 { d2 / n2 } else { t2 };
                }
                f64::from(sum.iter().sum::<f32>())
            })
            .sum();
        Some(fit)
    }
}

/// Below this squared norm of `K t` (pixels · metres) the live position is taken to be the reference's:
/// within about 1e-12 m of it.
const MIN_BASELINE2: f64 = 1e-18;
