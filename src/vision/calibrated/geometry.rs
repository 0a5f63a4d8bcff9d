//! The two-view geometry of a live frame and its reference when the robot's camera is known.
//!
//! With pinhole intrinsics `K`, the camera's mounting (height above the floor, downward pitch) and the two
//! SE(2) poses, a live pixel `x` at inverse depth `ρ` lands in the reference at `x' ~ K R K⁻¹ x + ρ K t`
//! (plane plus parallax with a metric epipole). Everything is in the vision module's pixel coordinates,
//! pixel centres at integers, which is also the OpenCV / ROS convention for the principal point.

use nalgebra::{Matrix3, Vector3};

/// A robot's camera at the size of the frames it is applied to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (pixel centres at integers).
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Height of the optical centre above the floor, metres.
    pub height_m: f64,
    /// Downward pitch of the optical axis, radians (positive looks down); no roll.
    pub pitch_rad: f64,
}

impl Camera {
    /// The same camera for frames resized by `sx` across and `sy` down: the focal lengths scale, and the
    /// principal point scales about the image's corner (`-0.5`, since pixel centres are at integers).
    pub fn resized(&self, sx: f64, sy: f64) -> Self {
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            ..*self
        }
    }

    fn intrinsic_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// `K⁻¹`, in closed form (the focal lengths are positive: `domain::Camera::validate`).
    fn inverse_intrinsic_matrix(&self) -> Matrix3<f64> {
        let (a, b) = (1.0 / self.fx, 1.0 / self.fy);
        Matrix3::new(a, 0.0, -self.cx * a, 0.0, b, -self.cy * b, 0.0, 0.0, 1.0)
    }

    /// The camera's axes (rows: right, down, forward, the OpenCV axes) and its optical centre in the map
    /// frame (z up): yaw turns about z, the pitch tilts the optical axis down, the centre is `height_m`
    /// above the pose. The simulator renders with the same model (`sim::Camera::frame`; a test holds the
    /// two together).
    fn axes(&self, pose: PlanarPose) -> (Matrix3<f64>, Vector3<f64>) {
        let (sy, cy) = pose.yaw.sin_cos();
        let (sp, cp) = self.pitch_rad.sin_cos();
        let forward = Vector3::new(cy * cp, sy * cp, -sp);
        let right = Vector3::new(sy, -cy, 0.0);
        let down = forward.cross(&right);
        (
            Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]),
            Vector3::new(pose.x, pose.y, self.height_m),
        )
    }
}

/// A robot's pose in the map frame: metres, and yaw in radians counter-clockwise from +x.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlanarPose {
    /// Metres along the map's x axis.
    pub x: f64,
    /// Metres along the map's y axis.
    pub y: f64,
    /// Heading, radians.
    pub yaw: f64,
}

/// Matches nearer the horizon than this sine of their ray's angle below it do not take part in the floor
/// scale: there the floor is far, and its inverse depth poorly determined.
const FLOOR_MIN_SINE: f64 = 0.1;

/// Below this squared norm of its first two coordinates, an epipolar line is taken to be undefined (no
/// baseline, or a pixel at the epipole).
const MIN_LINE_NORM2: f64 = 1e-18;

/// A match: a live pixel and where it lies in the reference.
pub type Match = ([f64; 2], [f64; 2]);

/// The two-view geometry from a live frame to its reference.
#[derive(Debug, Clone, Copy)]
pub struct Geometry {
    /// `K R K⁻¹`: where a live pixel at infinite depth lands in the reference.
    h_inf: Matrix3<f64>,
    /// `K t`: the direction a live pixel moves in the reference per unit of inverse depth.
    kt: Vector3<f64>,
    /// `[K t]× K R K⁻¹`: a live pixel's epipolar line in the reference.
    fundamental: Matrix3<f64>,
    /// Inverse depth of the floor along a live pixel's ray is `max(0, floor · x̃)`.
    floor: Vector3<f64>,
    /// The camera's height above the floor, metres.
    height_m: f64,
}

fn homogeneous(x: [f64; 2]) -> Vector3<f64> {
    Vector3::new(x[0], x[1], 1.0)
}

/// The numerator of [`Geometry::inverse_depth`] for the point at infinite depth `a` (`K R K⁻¹ x̃`), the
/// baseline `kt` and the reference point `y`: linear in `kt`.
fn depth_numerator(a: &Vector3<f64>, kt: &Vector3<f64>, y: [f64; 2]) -> f64 {
    (0..2).map(|i| (kt[i] - y[i] * kt[2]) * (y[i] * a[2] - a[i])).sum()
}

impl Geometry {
    /// Live pose → reference pose.
    pub fn new(camera: &Camera, live: PlanarPose, reference: PlanarPose) -> Self {
        let (r_live, o_live) = camera.axes(live);
        let (r_ref, o_ref) = camera.axes(reference);
        let k = camera.intrinsic_matrix();
        let k_inv = camera.inverse_intrinsic_matrix();
        // The map's up axis in live camera coordinates; a ray `K⁻¹ x̃` meets the floor at depth
        // `height / -(up · K⁻¹ x̃)`.
        let up = r_live.column(2).into_owned();
        let h_inf = k * r_ref * r_live.transpose() * k_inv;
        let kt = k * (r_ref * (o_live - o_ref));
        let floor = -(k_inv.transpose() * up) / camera.height_m;
        Self { h_inf, kt, fundamental: kt.cross_matrix() * h_inf, floor, height_m: camera.height_m }
    }

    /// The same rotation with the baseline `factor` times as long (the epipolar lines do not change).
    pub fn scaled(mut self, factor: f64) -> Self {
        self.kt *= factor;
        self
    }

    /// Distance of reference point `y` from live pixel `x`'s epipolar line, pixels. Without a baseline
    /// there are no epipolar lines (every point would be on them): the distance is then from where `x`
    /// lands at any depth, so that a pose search cannot slide onto the reference's own position for free.
    pub fn epipolar_distance(&self, x: [f64; 2], y: [f64; 2]) -> f64 {
        let line = self.fundamental * homogeneous(x);
        let norm2 = line[0] * line[0] + line[1] * line[1];
        if norm2 > MIN_LINE_NORM2 {
            return line.dot(&homogeneous(y)).abs() / norm2.sqrt();
        }
        self.project(x, 0.0).map_or(f64::INFINITY, |p| (p[0] - y[0]).hypot(p[1] - y[1]))
    }

    /// `Σ min(d², τ²)` of the matches' epipolar distances `d`, a match behind the live camera (negative
    /// inverse depth) costing `τ²`: the pose search's cost of a pose. The lines alone cannot tell the
    /// baseline from its opposite, which puts every match behind the live camera.
    pub fn truncated_fit(&self, matches: &[Match], tau2: f64) -> f64 {
        let cost = |&(x, y): &Match| {
            if self.inverse_depth_numerator(x, y) < 0.0 { tau2 } else { self.epipolar_distance(x, y).powi(2).min(tau2) }
        };
        matches.iter().map(cost).sum()
    }

    /// The match `x → y`'s epipolar residual and depth sign as the live pose's position moves by
    /// `(i·step_x, j·step_y)`, the yaw kept: the baseline `K t` is affine in the position, and the line
    /// `K t × K R K⁻¹ x̃` and the numerator of [`Geometry::inverse_depth`] are then affine too, so a pose
    /// search evaluates a whole grid of positions from these twelve numbers. They are `d`, `lx`, `ly` and
    /// `s`, each as its value here and its steps along x and y; at `(i, j)` the squared distance is
    /// `d² / (lx² + ly²)` of the affine values `v₀ + i·v_x + j·v_y`, and the match lies behind the live
    /// camera where `s < 0`. `steps` are [`Geometry::baseline_steps`].
    pub fn residual_terms(&self, x: [f64; 2], y: [f64; 2], steps: &(Vector3<f64>, Vector3<f64>)) -> [f64; 12] {
        let a = self.h_inf * homogeneous(x);
        let baselines = [self.kt, steps.0, steps.1];
        let lines = baselines.map(|b| b.cross(&a));
        let sign = baselines.map(|b| depth_numerator(&a, &b, y));
        let y = homogeneous(y);
        let [d, lx, ly] = [lines.map(|l| l.dot(&y)), lines.map(|l| l[0]), lines.map(|l| l[1])];
        [d[0], d[1], d[2], lx[0], lx[1], lx[2], ly[0], ly[1], ly[2], sign[0], sign[1], sign[2]]
    }

    /// `K t`: how a live pixel moves in the reference per unit of inverse depth.
    pub fn baseline(&self) -> Vector3<f64> {
        self.kt
    }

    /// How the baseline `K t` moves when the live pose moves by `step_m` along the map's x and y axes (the
    /// live camera's centre moves with it; the reference's does not).
    pub fn baseline_steps(camera: &Camera, reference: PlanarPose, step_m: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (r_ref, _) = camera.axes(reference);
        let k = camera.intrinsic_matrix();
        let along = |axis: Vector3<f64>| k * (r_ref * axis) * step_m;
        (along(Vector3::x()), along(Vector3::y()))
    }

    /// The inverse depth that best explains the match `x → y` (least squares on the two projection
    /// equations, cross-multiplied).
    pub fn inverse_depth(&self, x: [f64; 2], y: [f64; 2]) -> f64 {
        let den: f64 = (0..2).map(|i| (self.kt[i] - y[i] * self.kt[2]).powi(2)).sum();
        if den < 1e-12 { 0.0 } else { self.inverse_depth_numerator(x, y) / den }
    }

    /// The numerator of the match `x → y`'s inverse depth, which [`Geometry::inverse_depth`] divides by a
    /// sum of squares: negative behind the live camera.
    fn inverse_depth_numerator(&self, x: [f64; 2], y: [f64; 2]) -> f64 {
        depth_numerator(&(self.h_inf * homogeneous(x)), &self.kt, y)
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
    /// logarithmic bins 1.4 % wide counted five at a time with weights 1, 2, 3, 2, 1 (about ±3 %, and a
    /// lone full bin is its own peak); `None` where that peak holds fewer than 20 matches. The floor is taken to be the largest surface below the horizon; where objects
    /// there outnumber it, the baseline is scaled onto them. The epipolar distance does not see the
    /// baseline's length; the floor does.
    pub fn floor_scale(&self, matches: &[Match], max_epipolar_px: f64) -> Option<f64> {
        const BINS: usize = 101;
        let mut hist = [0.0f64; BINS];
        for &(x, y) in matches {
            let floor = self.floor_inverse_depth(x);
            // `height · ρ_floor` is about the sine of the ray's angle below the horizon: well below is
            // more than about 6°, whatever the camera's height.
            if self.height_m * floor < FLOOR_MIN_SINE || self.epipolar_distance(x, y) > max_epipolar_px {
                continue;
            }
            let ratio = self.inverse_depth(x, y) / floor;
            if (0.5..2.0).contains(&ratio) {
                let bin = ((ratio.log2() + 1.0) * 50.0).round() as usize;
                hist[bin.min(BINS - 1)] += 1.0;
            }
        }
        let smoothed = |i: usize| {
            (i.saturating_sub(2)..=(i + 2).min(BINS - 1)).map(|j| hist[j] * (3.0 - i.abs_diff(j) as f64)).sum::<f64>()
        };
        // The first of equal peaks.
        let (bin, _) =
            (0..BINS).map(|i| (i, smoothed(i))).fold((0, f64::MIN), |best, c| if c.1 > best.1 { c } else { best });
        let count: f64 = (bin.saturating_sub(2)..=(bin + 2).min(BINS - 1)).map(|j| hist[j]).sum();
        // A match at ratio q has inverse depth q·ρ_floor under this baseline, so the floor's baseline is q
        // times longer.
        (count >= 20.0).then(|| 2f64.powf(bin as f64 / 50.0 - 1.0))
    }
}
