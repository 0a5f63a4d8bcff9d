//! Robot runs: trajectories along the site's path, per-run illumination and sensor, SLAM pose noise.
//!
//! A reference run follows the whole reference path at a fixed frame spacing. A live run covers a stretch of
//! it along a nearby path: a smoothly varying lateral offset (up to `max_lateral_m`) and yaw offset (up to
//! `max_yaw_deg`), its own jittered frame spacing, its own lighting and a noisier sensor. Headings follow the
//! path direction smoothed over half a metre, so corners are turned rather than jumped.

use super::camera::Pose2;
use super::config::{PoseNoise, SimConfig};
use super::render::{Lighting, Sensor};
use super::rng::Rng;
use std::f64::consts::TAU;

/// A polyline with arc-length parametrisation.
#[derive(Debug, Clone)]
pub struct PathCurve {
    pts: Vec<(f64, f64)>,
    cum: Vec<f64>,
}

impl PathCurve {
    /// Builds the curve through `pts` (at least two points).
    pub fn new(pts: &[(f32, f32)]) -> Self {
        let pts: Vec<(f64, f64)> = pts.iter().map(|&(x, y)| (x as f64, y as f64)).collect();
        let mut cum = vec![0.0];
        for w in pts.windows(2) {
            let d = ((w[1].0 - w[0].0).powi(2) + (w[1].1 - w[0].1).powi(2)).sqrt();
            cum.push(cum.last().unwrap() + d);
        }
        Self { pts, cum }
    }

    /// Total length, metres.
    pub fn length(&self) -> f64 {
        *self.cum.last().unwrap()
    }

    /// Point at arc length `s` (clamped to the curve).
    pub fn point(&self, s: f64) -> (f64, f64) {
        let s = s.clamp(0.0, self.length());
        let i = self.cum.partition_point(|&c| c <= s).clamp(1, self.pts.len() - 1);
        let (a, b) = (self.pts[i - 1], self.pts[i]);
        let seg = (self.cum[i] - self.cum[i - 1]).max(1e-12);
        let t = (s - self.cum[i - 1]) / seg;
        (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t)
    }

    /// Pose at arc length `s`: on the curve, heading along the direction smoothed over ±0.5 m.
    pub fn pose(&self, s: f64) -> Pose2 {
        let (x, y) = self.point(s);
        let (a, b) = (self.point(s - 0.5), self.point(s + 0.5));
        Pose2 { x, y, yaw: (b.1 - a.1).atan2(b.0 - a.0) }
    }
}

/// A planned run: true poses, SLAM poses, lighting and sensor.
#[derive(Debug, Clone)]
pub struct RunPlan {
    /// True camera poses, in frame order.
    pub poses: Vec<Pose2>,
    /// Poses as SLAM reports them (true pose plus noise).
    pub slam_poses: Vec<Pose2>,
    /// Illumination.
    pub lighting: Lighting,
    /// Sensor.
    pub sensor: Sensor,
}

/// Plans a reference run along the whole path.
pub fn reference_run(path: &PathCurve, cfg: &SimConfig, lamp_power: f32, rng: &mut Rng) -> RunPlan {
    let n = ((path.length() / cfg.reference_spacing_m).floor() as usize).max(2);
    let step = path.length() / (n - 1) as f64;
    // Repeated reference runs differ by a small constant lateral offset.
    let lateral = rng.range(-0.1, 0.1) as f64;
    let poses = (0..n).map(|i| offset_pose(path.pose(i as f64 * step), lateral, 0.0)).collect();
    finish(poses, cfg, cfg.reference_noise_std, lamp_power, rng)
}

/// Plans a live run over a random stretch of the path.
pub fn live_run(path: &PathCurve, cfg: &SimConfig, lamp_power: f32, rng: &mut Rng) -> RunPlan {
    let seg = cfg.live_segment_m.min(path.length());
    let s0 = rng.range(0.0, (path.length() - seg) as f32) as f64;
    let n = cfg.live_frames.max(1);
    // Jittered spacing: cumulative positive steps rescaled to the segment.
    let steps: Vec<f64> = (0..n).map(|_| rng.range(0.7, 1.3) as f64).collect();
    let total: f64 = steps.iter().sum();
    let (lat_amp, lat_bias) = split_bound(cfg.max_lateral_m, rng);
    let (yaw_amp, yaw_bias) = split_bound(cfg.max_yaw_deg.to_radians(), rng);
    let (period, phase, yaw_phase) =
        (rng.range(3.0, 8.0) as f64, rng.range(0.0, TAU as f32) as f64, rng.range(0.0, TAU as f32) as f64);
    let mut s = s0;
    let mut poses = Vec::with_capacity(n);
    for step in &steps {
        let lateral = lat_bias + lat_amp * (TAU * s / period + phase).sin();
        let dyaw = yaw_bias + yaw_amp * (TAU * s / period + yaw_phase).sin();
        poses.push(offset_pose(path.pose(s), lateral, dyaw));
        s += step / total * seg;
    }
    finish(poses, cfg, cfg.live_noise_std, lamp_power, rng)
}

/// Splits a bound `b` into a random amplitude and bias whose sum stays within `b`.
fn split_bound(b: f64, rng: &mut Rng) -> (f64, f64) {
    let amp = b * rng.range(0.2, 0.6) as f64;
    let bias = (b - amp) * rng.range(-1.0, 1.0) as f64;
    (amp, bias)
}

fn offset_pose(p: Pose2, lateral: f64, dyaw: f64) -> Pose2 {
    // Lateral is to the left of the direction of travel.
    Pose2 { x: p.x - lateral * p.yaw.sin(), y: p.y + lateral * p.yaw.cos(), yaw: p.yaw + dyaw }
}

fn finish(poses: Vec<Pose2>, cfg: &SimConfig, noise_std: f32, lamp_power: f32, rng: &mut Rng) -> RunPlan {
    let slam_poses = slam_poses(&poses, &cfg.pose_noise, rng);
    let lighting = sample_lighting(rng, lamp_power);
    let g = 0.05;
    let sensor = Sensor {
        noise_std,
        gain: [1.0 + rng.range(-g, g), 1.0 + rng.range(-g, g), 1.0 + rng.range(-g, g)],
        seed: rng.next_u64(),
    };
    RunPlan { poses, slam_poses, lighting, sensor }
}

/// True poses plus AR(1) noise with the configured marginal statistics.
pub fn slam_poses(poses: &[Pose2], noise: &PoseNoise, rng: &mut Rng) -> Vec<Pose2> {
    let rho = noise.correlation.clamp(0.0, 0.999);
    let innov = (1.0 - rho * rho).sqrt();
    let sd = [noise.xy_std_m, noise.xy_std_m, noise.yaw_std_deg.to_radians()];
    let mut e = [0.0f64; 3];
    poses
        .iter()
        .enumerate()
        .map(|(i, p)| {
            for k in 0..3 {
                let n = rng.normal() * sd[k];
                e[k] = if i == 0 { n } else { rho * e[k] + innov * n };
            }
            Pose2 { x: p.x + e[0], y: p.y + e[1], yaw: p.yaw + e[2] }
        })
        .collect()
}

/// Random indoor illumination: tinted ambient, a directional light (window or skylight) from a random
/// direction, and ceiling lamps of varying power.
pub fn sample_lighting(rng: &mut Rng, lamp_power: f32) -> Lighting {
    let warm = rng.range(-0.08, 0.08);
    let amb = rng.range(0.2, 0.4);
    let elev = rng.range(0.5, 1.3);
    let azim = rng.range(0.0, std::f32::consts::TAU);
    let sun = rng.range(0.2, 0.6);
    let lamp = lamp_power * rng.range(0.6, 1.4);
    Lighting {
        ambient: [amb * (1.0 + warm), amb, amb * (1.0 - warm)],
        sun_dir: [elev.cos() * azim.cos(), elev.cos() * azim.sin(), elev.sin()],
        sun: [sun * (1.0 + 0.5 * warm), sun, sun * (1.0 - 0.5 * warm)],
        lamp: [lamp * 1.02, lamp, lamp * 0.95],
        exposure: rng.range(0.85, 1.15),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::config::Preset;

    fn stats(v: &[f64]) -> (f64, f64) {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64;
        (m, var.sqrt())
    }

    #[test]
    fn pose_noise_matches_configuration() {
        let poses = vec![Pose2::default(); 40_000];
        for correlation in [0.0, 0.9] {
            let noise = PoseNoise { xy_std_m: 0.04, yaw_std_deg: 0.7, correlation };
            let noisy = slam_poses(&poses, &noise, &mut Rng::new(11));
            let ex: Vec<f64> = noisy.iter().map(|p| p.x).collect();
            let ey: Vec<f64> = noisy.iter().map(|p| p.y).collect();
            let eyaw: Vec<f64> = noisy.iter().map(|p| p.yaw.to_degrees()).collect();
            for (v, sd) in [(&ex, 0.04), (&ey, 0.04), (&eyaw, 0.7)] {
                let (m, s) = stats(v);
                assert!(m.abs() < 0.1 * sd, "mean {m} (rho {correlation})");
                assert!((s / sd - 1.0).abs() < 0.06, "std {s} vs {sd} (rho {correlation})");
            }
        }
    }

    #[test]
    fn live_runs_stay_within_offsets() {
        let path = PathCurve::new(&[(0.0, 0.0), (20.0, 0.0)]);
        let cfg = Preset::Paper.config();
        let mut rng = Rng::new(5);
        for _ in 0..20 {
            let run = live_run(&path, &cfg, 1.0, &mut rng);
            assert_eq!(run.poses.len(), cfg.live_frames);
            for p in &run.poses {
                assert!(p.y.abs() <= cfg.max_lateral_m + 1e-9);
                assert!(p.yaw.abs() <= cfg.max_yaw_deg.to_radians() + 1e-9);
            }
        }
    }
}
