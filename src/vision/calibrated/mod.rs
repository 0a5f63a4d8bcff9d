//! Stage 1 with the robot's camera known.
//!
//! Without the camera, stage 1 models the scene as one homography plus DIS ([`crate::vision::flow`]), and
//! on the simulator that stops at a median end-point error of about 3.3 px: the scene is not a plane. With
//! the camera (pinhole intrinsics and mounting) and the two SE(2) SLAM poses the whole two-view geometry
//! is known up to the SLAM error, and every live pixel has one unknown left, its inverse depth
//! ([`geometry`]). [`align`] takes the service's own first pass and:
//!
//! 1. corrects the live pose on DIS's confident matches ([`pose::refine_pose`]) and sets the baseline's
//!    length from the floor ([`Geometry::floor_scale`]);
//! 2. turns the confident matches into inverse depth and fills the rest of the frame
//!    ([`fill::geometric_flow`]);
//! 3. runs DIS again in both directions, guided by that geometric flow
//!    ([`crate::vision::flow::dense_flow_guided`]), and repeats 1–2 on the new matches.
//!
//! The last geometric flow is the result. Measured in `docs/results.md` (nineteenth, twentieth and
//! twenty-second sessions) with `examples/flow_eval --calibrated`.

mod fill;
pub mod geometry;
mod pose;

pub use geometry::{Camera, Geometry, Match, PlanarPose};
pub use pose::{confident_matches, refine_pose};

use crate::vision::GrayImage;
use crate::vision::flow::{DisFrame, DisParams, FlowField, dense_flow_guided};
use crate::vision::uncertainty::{Alignment, UncertaintyParams, uncertainty};
use fill::geometric_flow;

/// Tuning of [`align`].
#[derive(Debug, Clone, Copy)]
pub struct CalibratedParams {
    /// DIS passes in all (the first is the caller's); each later one is guided by the geometric flow.
    /// Two by default: on five flow sets a third lowered the median error on three (by 0.03–0.29 px) and
    /// raised it on one (by 1.1 px), both met 1.5 px on the same four, the detector's F1 was the same to
    /// 0.004, and the third took stage 1 from 0.18 to 0.26 s per frame (`docs/results.md`, twenty-second
    /// session).
    pub passes: usize,
    /// Weight of the SLAM-noise prior against the matches (0 = none); see [`refine_pose`].
    pub pose_prior: f64,
    /// Whether the floor bounds inverse depth from below and sets the baseline's length.
    pub floor: bool,
    /// Whether the poses are taken as exact (neither corrected nor scaled): for measuring the bound that
    /// perfect poses give, as `flow_eval --calibrated true` does.
    pub exact_poses: bool,
    /// A match is used where DIS's uncertainty is below this.
    pub max_uncertainty: f32,
    /// ... and where it lies within this distance of its epipolar line, pixels.
    pub max_epipolar_px: f64,
}

impl Default for CalibratedParams {
    fn default() -> Self {
        Self {
            passes: 2,
            pose_prior: 0.02,
            floor: true,
            exact_poses: false,
            max_uncertainty: 0.3,
            max_epipolar_px: 1.0,
        }
    }
}

/// The pose is fitted to DIS's confident matches on every `MATCH_STEP`-th pixel of every `MATCH_STEP`-th row.
const MATCH_STEP: usize = 8;

/// The geometry in both directions.
struct Geometries {
    forward: Geometry,
    backward: Geometry,
}

impl Geometries {
    /// From the SLAM poses `(live, reference)` and the alignment `al`: the live pose corrected and the
    /// baseline scaled on its confident matches, unless the poses are exact.
    fn new(camera: &Camera, poses: (PlanarPose, PlanarPose), al: &Alignment, params: &CalibratedParams) -> Self {
        // Exact poses are fitted to no matches: the pose search then keeps them, and the floor scale finds
        // no peak.
        let matches = match params.exact_poses {
            true => Vec::new(),
            false => confident_matches(&al.flow, &al.uncertainty, MATCH_STEP, params.max_uncertainty),
        };
        let (slam, reference) = poses;
        let live = refine_pose(camera, slam, reference, &matches, params.pose_prior);
        let (forward, backward) = (Geometry::new(camera, live, reference), Geometry::new(camera, reference, live));
        let scale = if params.floor { forward.floor_scale(&matches, params.max_epipolar_px) } else { None };
        match scale {
            Some(q) => Self { forward: forward.scaled(q), backward: backward.scaled(q) },
            None => Self { forward, backward },
        }
    }
}

/// What [`align`] gives.
pub struct Refined {
    /// The geometric flow, live → reference.
    pub flow: FlowField,
    /// Its uncertainty, when asked for: per pixel the larger of the geometric flows' own (forward–backward
    /// consistency and photometric residual) and the last DIS pass's.
    pub uncertainty: Option<GrayImage>,
    /// The live → reference geometry used.
    pub geometry: Geometry,
}

/// Stage 1 with the camera known, from the caller's first pass `first` (DIS with its prior, both
/// directions) on the same `frames` `(live, reference)`, whose pyramids the guided passes reuse (built for
/// `dis`). `poses` are the SLAM poses `(live, reference)`. With `with_uncertainty` the uncertainty is
/// computed for the flow returned: the geometric flows' own consistency alone misses their errors
/// (forward and backward come from one geometry, so they agree even where it is wrong), DIS's alone
/// misses where the fill departs from DIS; the larger of the two ranks errors best (sparsification,
/// `docs/results.md`).
#[allow(clippy::too_many_arguments)]
pub fn align(
    camera: &Camera,
    frames: (&DisFrame, &DisFrame),
    first: Alignment,
    poses: (PlanarPose, PlanarPose),
    dis: &DisParams,
    unc_params: &UncertaintyParams,
    params: &CalibratedParams,
    with_uncertainty: bool,
) -> Refined {
    let (live, reference) = (frames.0.image(), frames.1.image());
    let mut al = first;
    let mut pass = 1;
    loop {
        let more = pass < params.passes;
        // The pose search and the backward uncertainty (which the backward fill weights its seeds by) both
        // need only this pass's DIS, and the two directions' geometric flows (each with a sequential fill)
        // are independent: each pair side by side.
        let (geo, backward_unc) = rayon::join(
            || Geometries::new(camera, poses, &al, params),
            || {
                (more || with_uncertainty)
                    .then(|| uncertainty(reference, live, &al.backward, &al.flow, unc_params).ok())
            },
        );
        let (guide, backward) = rayon::join(
            || geometric_flow(live, &al.flow, &al.uncertainty, &geo.forward, params),
            || backward_unc.flatten().map(|unc| geometric_flow(reference, &al.backward, &unc, &geo.backward, params)),
        );
        let next = backward.as_ref().filter(|_| more).and_then(|backward_guide| {
            let (flow, backward) = rayon::join(
                || dense_flow_guided(frames.0, frames.1, &[&guide], dis),
                || dense_flow_guided(frames.1, frames.0, &[backward_guide], dis),
            );
            let forward_unc = uncertainty(live, reference, &flow, &backward, unc_params).ok()?;
            Some(Alignment { flow, backward, uncertainty: forward_unc })
        });
        let Some(next) = next else {
            let uncertainty = backward
                .filter(|_| with_uncertainty)
                .and_then(|backward| uncertainty(live, reference, &guide, &backward, unc_params).ok())
                .map(|u| {
                    GrayImage::from_fn_par(u.width(), u.height(), |x, y| u.get(x, y).max(al.uncertainty.get(x, y)))
                });
            return Refined { flow: guide, uncertainty, geometry: geo.forward };
        };
        al = next;
        pass += 1;
    }
}

#[cfg(test)]
mod tests;
