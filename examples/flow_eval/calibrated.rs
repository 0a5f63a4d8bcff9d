//! Stage 1 with the camera known: a candidate for the service, measured here before it is wired in.
//!
//! The service is not told its robots' cameras, so its stage 1 models the scene as one homography plus DIS
//! (`vision::flow`), and on the simulator that stops at a median end-point error of 3.3 px. A robot knows
//! its camera: pinhole intrinsics and the mounting (height above the floor, downward pitch). With it and
//! the two SE(2) SLAM poses, the whole two-view geometry is known up to the SLAM error, and every live pixel
//! `x` maps to `x' ~ K R K⁻¹ x + ρ K t` with one unknown, its inverse depth `ρ` (plane plus parallax with a
//! metric epipole). This module:
//!
//! 1. corrects the live pose (δx, δy, δyaw) on DIS's confident matches by a coarse-to-fine grid search of the
//!    truncated epipolar distance, under a prior on the SLAM noise ([`refine_pose`]); then scales the
//!    translation so that the densest group of matches below the horizon lies on the floor
//!    ([`Geometry::floor_scale`]: the epipolar distance does not see the baseline's length, the floor does);
//! 2. turns each confident match into `ρ` ([`Geometry::inverse_depth`]), refusing those that lie off their
//!    epipolar line or under the floor, and fills the other pixels by an edge-aware harmonic fill
//!    ([`fill`]): inverse depth is affine in the image over a plane and harmonic fills reproduce affine
//!    data, so a textureless wall bounded by textured edges gets its own plane; nothing is allowed under
//!    the floor ([`geometric_flow`]);
//! 3. runs DIS again in both directions guided by that geometric flow (`vision::flow::dense_flow_guided`),
//!    re-estimates the uncertainty and the pose, and fills again ([`align`]).
//!
//! Measured in `docs/results.md` (nineteenth session). What it costs and what it does not solve are there.

use changedet::sim::math::Vec3;
use changedet::sim::{Camera, Pose2};
use changedet::vision::GrayImage;
use changedet::vision::flow::{DisParams, FlowField, dense_flow_guided};
use changedet::vision::uncertainty::{Alignment, UncertaintyParams, uncertainty};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// Tuning of [`align`].
#[derive(Debug, Clone, Copy)]
pub struct CalibratedParams {
    /// DIS passes in all (the first is the service's own); each later one is guided by the geometric flow.
    pub passes: usize,
    /// Weight of the SLAM-noise prior against the matches (0 = none); see [`refine_pose`].
    pub pose_prior: f64,
    /// Whether the floor bounds inverse depth from below and sets the baseline's length.
    pub floor: bool,
    /// A match is used where DIS's uncertainty is below this.
    pub max_uncertainty: f32,
    /// ... and where it lies within this distance of its epipolar line, pixels.
    pub max_epipolar_px: f64,
}

impl Default for CalibratedParams {
    fn default() -> Self {
        Self { passes: 3, pose_prior: 0.02, floor: true, max_uncertainty: 0.3, max_epipolar_px: 1.0 }
    }
}

/// Standard deviation assumed for the relative SLAM error of two poses: √2 times the simulator's per-pose
/// noise (`PoseNoise`: 3 cm, 0.5°), as if the two were independent.
const POSE_SIGMA_M: f64 = 0.042;
const POSE_SIGMA_YAW_DEG: f64 = 0.7;
/// The pose is fitted to DIS's confident matches on every `MATCH_STEP`-th pixel of every `MATCH_STEP`-th row.
const MATCH_STEP: usize = 8;
/// Side of the fill's cells, pixels.
const CELL_PX: usize = 4;
/// Intensity step (of [0, 1] intensities) at which the fill's coupling between cells falls by e.
const FILL_EDGE_SIGMA: f32 = 0.02;
const FILL_SWEEPS: usize = 400;
/// The nearest surface considered, metres: larger inverse depths are refused as matches.
const NEAREST_M: f64 = 0.2;

/// The two-view geometry of a live frame and its reference, in the simulator's pixel coordinates
/// (pixel centres at `i + 0.5`).
#[derive(Debug, Clone, Copy)]
pub struct Geometry {
    /// `K R K⁻¹`: where a live pixel at infinite depth lands in the reference.
    h_inf: Matrix3<f64>,
    /// `K t`: the direction a live pixel moves in the reference per unit of inverse depth.
    kt: Vector3<f64>,
    /// Inverse depth of the floor along a live pixel's ray is `max(0, floor · x̃)`.
    floor: Vector3<f64>,
}

/// The camera's axes (rows: right, down, forward) and optical centre in the map frame, from the simulator's
/// own camera model (`Camera::frame`), so that the two cannot drift apart.
fn camera_axes(camera: &Camera, pose: Pose2) -> (Matrix3<f64>, Vector3<f64>) {
    let frame = camera.frame(pose);
    let v = |a: Vec3| Vector3::new(f64::from(a.x), f64::from(a.y), f64::from(a.z));
    (
        Matrix3::from_rows(&[v(frame.right).transpose(), v(frame.down).transpose(), v(frame.forward).transpose()]),
        v(frame.origin),
    )
}

fn intrinsic_matrix(camera: &Camera) -> Matrix3<f64> {
    let i = camera.intrinsics;
    Matrix3::new(i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0)
}

fn homogeneous(x: [f64; 2]) -> Vector3<f64> {
    Vector3::new(x[0], x[1], 1.0)
}

impl Geometry {
    /// Live pose → reference pose.
    pub fn new(camera: &Camera, live: Pose2, reference: Pose2) -> Self {
        let (r_live, o_live) = camera_axes(camera, live);
        let (r_ref, o_ref) = camera_axes(camera, reference);
        let k = intrinsic_matrix(camera);
        let k_inv = k.try_inverse().expect("focal lengths are positive");
        // The map's up axis in live camera coordinates; a ray `K⁻¹ x̃` meets the floor at depth
        // `height / -(up · K⁻¹ x̃)`.
        let up = r_live.column(2).into_owned();
        Self {
            h_inf: k * r_ref * r_live.transpose() * k_inv,
            kt: k * (r_ref * (o_live - o_ref)),
            floor: -(k_inv.transpose() * up) / camera.height_m,
        }
    }

    /// The same rotation with the baseline `factor` times as long.
    fn scaled(mut self, factor: f64) -> Self {
        self.kt *= factor;
        self
    }

    /// Distance of reference point `y` from live pixel `x`'s epipolar line, pixels.
    pub fn epipolar_distance(&self, x: [f64; 2], y: [f64; 2]) -> f64 {
        let line = (self.h_inf * homogeneous(x)).cross(&self.kt);
        line.dot(&homogeneous(y)).abs() / line[0].hypot(line[1]).max(1e-12)
    }

    /// The inverse depth that best explains the match `x → y` (least squares on the two projection
    /// equations, cross-multiplied).
    pub fn inverse_depth(&self, x: [f64; 2], y: [f64; 2]) -> f64 {
        let a = self.h_inf * homogeneous(x);
        let (mut num, mut den) = (0.0, 0.0);
        for i in 0..2 {
            let m = self.kt[i] - y[i] * self.kt[2];
            num += m * (y[i] * a[2] - a[i]);
            den += m * m;
        }
        if den < 1e-12 { 0.0 } else { num / den }
    }

    /// Where live pixel `x` at inverse depth `rho` lands in the reference; `None` behind it.
    pub fn project(&self, x: [f64; 2], rho: f64) -> Option<[f64; 2]> {
        let p = self.h_inf * homogeneous(x) + self.kt * rho;
        (p[2] > 1e-9).then(|| [p[0] / p[2], p[1] / p[2]])
    }

    /// Inverse depth of the floor along live pixel `x`'s ray; 0 above the horizon. Nothing visible is
    /// farther than the floor, so this bounds every pixel's inverse depth from below.
    pub fn floor_inverse_depth(&self, x: [f64; 2]) -> f64 {
        self.floor.dot(&homogeneous(x)).max(0.0)
    }

    /// The factor on the baseline that puts the densest group of matches well below the horizon (and
    /// within `max_epipolar_px` of their lines) on the floor: the mode of `ρ / ρ_floor` over [0.5, 2], in
    /// logarithmic bins 1.4 % wide counted five at a time (about ±3 %); `None` where that peak holds fewer
    /// than 20 matches. The floor is taken to be the largest surface below the horizon; where objects
    /// there outnumber it, the baseline is scaled onto them.
    fn floor_scale(&self, matches: &[([f64; 2], [f64; 2])], max_epipolar_px: f64) -> Option<f64> {
        const BINS: usize = 101;
        let mut hist = [0.0f64; BINS];
        for &(x, y) in matches {
            let floor = self.floor_inverse_depth(x);
            if floor < 0.1 || self.epipolar_distance(x, y) > max_epipolar_px {
                continue;
            }
            let ratio = self.inverse_depth(x, y) / floor;
            if (0.5..2.0).contains(&ratio) {
                let bin = ((ratio.log2() + 1.0) * 50.0).round() as usize;
                hist[bin.min(BINS - 1)] += 1.0;
            }
        }
        let smoothed = |i: usize| (i.saturating_sub(2)..=(i + 2).min(BINS - 1)).map(|j| hist[j]).sum::<f64>();
        let (bin, count) = (0..BINS).map(|i| (i, smoothed(i))).max_by(|a, b| a.1.total_cmp(&b.1))?;
        // A match at ratio q has inverse depth q·ρ_floor under this baseline, so the floor's baseline is q
        // times longer.
        (count >= 20.0).then(|| 2f64.powf(bin as f64 / 50.0 - 1.0))
    }
}

/// DIS's matches `(live, reference)`, in the simulator's pixel coordinates, where its uncertainty is below
/// `max_uncertainty`, every `step`-th pixel in both directions (starting at `step / 2`).
pub fn confident_matches(
    flow: &FlowField,
    unc: &GrayImage,
    step: usize,
    max_uncertainty: f32,
) -> Vec<([f64; 2], [f64; 2])> {
    let mut matches = Vec::new();
    for y in (step / 2..flow.height()).step_by(step) {
        for x in (step / 2..flow.width()).step_by(step) {
            if unc.get(x, y) < max_uncertainty {
                let f = flow.get(x, y);
                let from = [x as f64 + 0.5, y as f64 + 0.5];
                matches.push((from, [from[0] + f64::from(f[0]), from[1] + f64::from(f[1])]));
            }
        }
    }
    matches
}

/// The live pose, corrected from `slam` so that `matches` lie on their epipolar lines: three grid searches
/// of (δx, δy, δyaw), each finer and around the last one's best, of `Σ min(d², τ²)` plus
/// `pose_prior · N · τ² · (|δxy|² / σxy² + δyaw² / σyaw²)` for `N` matches. Without the prior, pairs whose
/// matches are mostly wrong slide to a motion that fits them.
pub fn refine_pose(
    camera: &Camera,
    slam: Pose2,
    reference: Pose2,
    matches: &[([f64; 2], [f64; 2])],
    pose_prior: f64,
) -> Pose2 {
    // (half-range m, step m, half-range °, step °, truncation px)
    const STAGES: [(f64, f64, f64, f64, f64); 3] =
        [(0.10, 0.01, 1.5, 0.1, 3.0), (0.012, 0.003, 0.12, 0.02, 1.5), (0.004, 0.001, 0.025, 0.005, 1.0)];
    if matches.is_empty() {
        // Nothing to fit: every pose would cost the same.
        return slam;
    }
    let sigma_yaw = POSE_SIGMA_YAW_DEG.to_radians();
    let mut best = slam;
    for (range_m, step_m, range_deg, step_deg, tau) in STAGES {
        let centre = best;
        let n_xy = (range_m / step_m).round() as i32;
        let n_yaw = (range_deg / step_deg).round() as i32;
        let cost = |p: Pose2| {
            let g = Geometry::new(camera, p, reference);
            let fit: f64 = matches.iter().map(|&(x, y)| g.epipolar_distance(x, y).powi(2).min(tau * tau)).sum();
            let deviation = ((p.x - slam.x).powi(2) + (p.y - slam.y).powi(2)) / POSE_SIGMA_M.powi(2)
                + ((p.yaw - slam.yaw) / sigma_yaw).powi(2);
            fit + pose_prior * matches.len() as f64 * tau * tau * deviation
        };
        best = (-n_yaw..=n_yaw)
            .into_par_iter()
            .flat_map_iter(|k| (-n_xy..=n_xy).flat_map(move |i| (-n_xy..=n_xy).map(move |j| (k, i, j))))
            .map(|(k, i, j)| Pose2 {
                x: centre.x + f64::from(i) * step_m,
                y: centre.y + f64::from(j) * step_m,
                yaw: centre.yaw + (f64::from(k) * step_deg).to_radians(),
            })
            .map(|p| (cost(p), p))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map_or(slam, |(_, p)| p);
    }
    best
}

/// Edge-aware harmonic fill of inverse depth on cells of [`CELL_PX`]: seeds `(pixel index, ρ, weight)` are
/// averaged per cell and held with a weight of 4 Σw; every cell relaxes towards its four neighbours, each
/// coupled by `exp(−|ΔI| / σ)` of the cells' mean intensity (SOR, ω = 1.9). Returns the cells, row-major.
fn fill(target: &GrayImage, seeds: &[(usize, f64, f64)]) -> (usize, usize, Vec<f64>) {
    let w = target.width();
    let (gw, gh) = (w.div_ceil(CELL_PX), target.height().div_ceil(CELL_PX));
    let cell = |i: usize| (i / w / CELL_PX) * gw + (i % w) / CELL_PX;
    let (mut sum, mut held) = (vec![0.0; gw * gh], vec![0.0; gw * gh]);
    for &(i, rho, weight) in seeds {
        sum[cell(i)] += rho * weight;
        held[cell(i)] += weight;
    }
    let (mut intensity, mut count) = (vec![0.0f32; gw * gh], vec![0.0f32; gw * gh]);
    for (i, &v) in target.data().iter().enumerate() {
        intensity[cell(i)] += v;
        count[cell(i)] += 1.0;
    }
    intensity.iter_mut().zip(&count).for_each(|(v, n)| *v /= n);
    let data: Vec<f64> = sum.iter().zip(&held).map(|(s, w)| if *w > 0.0 { s / w } else { 0.0 }).collect();
    let seeded = held.iter().filter(|&&w| w > 0.0).count().max(1) as f64;
    let mean = data.iter().sum::<f64>() / seeded;
    let mut rho: Vec<f64> = data.iter().zip(&held).map(|(d, w)| if *w > 0.0 { *d } else { mean }).collect();
    let coupling =
        |a: usize, b: usize| f64::from((-(intensity[a] - intensity[b]).abs() / FILL_EDGE_SIGMA).exp()) + 1e-4;
    // Each cell's neighbours (left, right, up, down) and their couplings, computed once for all sweeps.
    let neighbours: Vec<[(usize, f64); 4]> = (0..gw * gh)
        .map(|c| {
            let (x, y) = (c % gw, c / gw);
            let link = |ok: bool, n: usize| if ok { (n, coupling(c, n)) } else { (c, 0.0) };
            [
                link(x > 0, c.wrapping_sub(1)),
                link(x + 1 < gw, c + 1),
                link(y > 0, c.wrapping_sub(gw)),
                link(y + 1 < gh, c + gw),
            ]
        })
        .collect();
    for _ in 0..FILL_SWEEPS {
        for c in 0..gw * gh {
            let (mut num, mut den) = (4.0 * held[c] * data[c], 4.0 * held[c]);
            for &(n, k) in &neighbours[c] {
                num += k * rho[n];
                den += k;
            }
            if den > 0.0 {
                rho[c] += 1.9 * (num / den - rho[c]);
            }
        }
    }
    (gw, gh, rho)
}

/// The flow that `geometry` gives every pixel of `target` once its inverse depth is known: confident
/// matches of `flow` keep their own, the rest are filled ([`fill`], bilinear between cell centres); with
/// the floor on, no pixel lies under the floor.
fn geometric_flow(
    target: &GrayImage,
    flow: &FlowField,
    unc: &GrayImage,
    geometry: &Geometry,
    params: &CalibratedParams,
) -> FlowField {
    let (w, h) = (target.width(), target.height());
    let pixel = |i: usize| [(i % w) as f64 + 0.5, (i / w) as f64 + 0.5];
    let floor = |x: [f64; 2]| if params.floor { geometry.floor_inverse_depth(x) } else { 0.0 };
    let own: Vec<Option<f64>> = (0..w * h)
        .into_par_iter()
        .map(|i| {
            let x = pixel(i);
            let f = flow.data()[i];
            let y = [x[0] + f64::from(f[0]), x[1] + f64::from(f[1])];
            let rho = geometry.inverse_depth(x, y);
            let lowest = 0.95 * floor(x) - 0.01;
            (unc.data()[i] < params.max_uncertainty
                && geometry.epipolar_distance(x, y) < params.max_epipolar_px
                && rho > lowest
                && rho < 1.0 / NEAREST_M)
                .then_some(rho)
        })
        .collect();
    let seeds: Vec<(usize, f64, f64)> =
        own.iter().enumerate().filter_map(|(i, r)| r.map(|rho| (i, rho, f64::from(1.0 - unc.data()[i])))).collect();
    let (gw, gh, cells) = fill(target, &seeds);
    let filled = |x: [f64; 2]| {
        // Cell c covers pixels [c·CELL_PX, (c + 1)·CELL_PX) of the simulator's continuous coordinates, so
        // its centre is at (c + 0.5)·CELL_PX.
        let gx = (x[0] / CELL_PX as f64 - 0.5).clamp(0.0, (gw - 1) as f64);
        let gy = (x[1] / CELL_PX as f64 - 0.5).clamp(0.0, (gh - 1) as f64);
        let (x0, y0) = (gx.floor() as usize, gy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(gw - 1), (y0 + 1).min(gh - 1));
        let (fx, fy) = (gx - x0 as f64, gy - y0 as f64);
        let at = |x: usize, y: usize| cells[y * gw + x];
        (at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx) * (1.0 - fy) + (at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx) * fy
    };
    FlowField::from_fn_par(w, h, |px, py| {
        let i = py * w + px;
        let x = pixel(i);
        let rho = own[i].unwrap_or_else(|| filled(x)).max(floor(x));
        geometry.project(x, rho).map_or(flow.data()[i], |q| [(q[0] - x[0]) as f32, (q[1] - x[1]) as f32])
    })
}

/// The poses actually used, and the geometry they give in both directions.
struct Geometries {
    forward: Geometry,
    backward: Geometry,
}

impl Geometries {
    /// From `live` (corrected, or the true pose) and `reference`; with the floor on and `matches` given,
    /// the baseline is scaled by [`Geometry::floor_scale`].
    fn new(
        camera: &Camera,
        live: Pose2,
        reference: Pose2,
        matches: Option<&[([f64; 2], [f64; 2])]>,
        params: &CalibratedParams,
    ) -> Self {
        let (forward, backward) = (Geometry::new(camera, live, reference), Geometry::new(camera, reference, live));
        let scale = matches.filter(|_| params.floor).and_then(|m| forward.floor_scale(m, params.max_epipolar_px));
        match scale {
            Some(q) => Self { forward: forward.scaled(q), backward: backward.scaled(q) },
            None => Self { forward, backward },
        }
    }
}

/// Where the poses come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Poses {
    /// The SLAM poses, the live one corrected on the matches ([`refine_pose`]) and the baseline on the
    /// floor: what the service would have.
    Slam,
    /// The simulator's true poses: a bound, what a perfect pose estimate would give.
    True,
}

/// Stage 1 with the camera known, from the service's own first pass `first` (DIS with its prior).
/// `slam` and `truth` are `(live, reference)` pose pairs. Returns the alignment (flow, backward flow,
/// uncertainty of the last DIS pass, the flow replaced by the geometric one) and the geometry used.
#[allow(clippy::too_many_arguments)]
pub fn align(
    camera: &Camera,
    live: &GrayImage,
    reference: &GrayImage,
    first: Alignment,
    slam: (Pose2, Pose2),
    truth: (Pose2, Pose2),
    poses: Poses,
    dis: &DisParams,
    unc_params: &UncertaintyParams,
    params: &CalibratedParams,
) -> (Alignment, Geometry) {
    let geometries = |al: &Alignment| match poses {
        Poses::True => Geometries::new(camera, truth.0, truth.1, None, params),
        Poses::Slam => {
            let matches = confident_matches(&al.flow, &al.uncertainty, MATCH_STEP, params.max_uncertainty);
            let corrected = refine_pose(camera, slam.0, slam.1, &matches, params.pose_prior);
            Geometries::new(camera, corrected, slam.1, Some(&matches), params)
        }
    };
    let mut al = first;
    let mut geo = geometries(&al);
    let mut guide = geometric_flow(live, &al.flow, &al.uncertainty, &geo.forward, params);
    for _ in 1..params.passes {
        let Ok(backward_unc) = uncertainty(reference, live, &al.backward, &al.flow, unc_params) else {
            break;
        };
        let backward_guide = geometric_flow(reference, &al.backward, &backward_unc, &geo.backward, params);
        let (flow, backward) = rayon::join(
            || dense_flow_guided(live, reference, &[&guide], dis),
            || dense_flow_guided(reference, live, &[&backward_guide], dis),
        );
        let Ok(forward_unc) = uncertainty(live, reference, &flow, &backward, unc_params) else {
            break;
        };
        al = Alignment { flow, backward, uncertainty: forward_unc };
        geo = geometries(&al);
        guide = geometric_flow(live, &al.flow, &al.uncertainty, &geo.forward, params);
    }
    al.flow = guide;
    (al, geo.forward)
}
