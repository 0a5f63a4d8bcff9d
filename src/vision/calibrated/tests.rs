use super::*;
use crate::sim::{self, Intrinsics, Pose2};
use crate::vision::flow::FlowField;
use rand::{Rng, SeedableRng};

const LIVE: PlanarPose = PlanarPose { x: 1.0, y: 2.0, yaw: 0.3 };
const REFERENCE: PlanarPose = PlanarPose { x: 1.12, y: 1.95, yaw: 0.38 };

fn sim_camera() -> sim::Camera {
    sim::Camera { intrinsics: Intrinsics::for_size(640, 480), height_m: 0.9, pitch_rad: 0.25 }
}

/// The simulator's camera in this module's pixel convention (centres at integers, the simulator's at
/// `i + 0.5`).
fn camera() -> Camera {
    sim_camera().site_camera().for_frames(640, 480)
}

fn pose2(p: PlanarPose) -> Pose2 {
    Pose2 { x: p.x, y: p.y, yaw: p.yaw }
}

/// Live pixel `x` at camera depth `depth`, seen from the reference by the simulator's own camera model.
fn simulated_match(x: [f64; 2], depth: f32, reference: PlanarPose) -> Option<[f64; 2]> {
    let c = sim_camera();
    let point = c.frame(pose2(LIVE)).backproject(x[0] as f32 + 0.5, x[1] as f32 + 0.5, depth);
    let (u, v, _) = c.frame(pose2(reference)).project(point)?;
    Some([f64::from(u) - 0.5, f64::from(v) - 0.5])
}

/// The geometry agrees with the simulator's renderer: a live pixel at inverse depth 1/z lands where the
/// simulator projects its surface point, it lies on its epipolar line, and the floor's inverse depth is
/// that of the point where the pixel's ray meets the floor.
#[test]
fn the_geometry_is_the_simulators_camera() {
    let g = Geometry::new(&camera(), LIVE, REFERENCE);
    for (x, depth) in [([100.0, 50.0], 4.0f32), ([320.0, 240.0], 2.0), ([600.0, 400.0], 1.2), ([13.0, 470.0], 0.7)] {
        let want = simulated_match(x, depth, REFERENCE).unwrap();
        let got = g.project(x, 1.0 / f64::from(depth)).unwrap();
        assert!((got[0] - want[0]).hypot(got[1] - want[1]) < 0.01, "{x:?} at {depth} m: {got:?} vs {want:?}");
        assert!(g.epipolar_distance(x, want) < 0.01, "{x:?}");
        assert!((g.inverse_depth(x, want) - 1.0 / f64::from(depth)).abs() < 1e-3, "{x:?}");
    }
    let frame = sim_camera().frame(pose2(LIVE));
    let ray = frame.ray_dir(400.5, 430.5);
    let floor_depth = -frame.origin.z / ray.z;
    assert!((g.floor_inverse_depth([400.0, 430.0]) - 1.0 / f64::from(floor_depth)).abs() < 1e-4);
    assert_eq!(g.floor_inverse_depth([320.0, 0.0]), 0.0, "above the horizon the floor is at infinity");
}

/// The pose search's grid evaluation gives the truncated fit of the live pose moved across the grid: the
/// same as building each moved pose's geometry, and no fit where that geometry has no baseline.
#[test]
fn the_pose_grid_fits_the_moved_poses_epipolar_distances() {
    let step = 0.01;
    let g = Geometry::new(&camera(), LIVE, REFERENCE);
    let steps = Geometry::baseline_steps(&camera(), REFERENCE, step);
    // Eleven matches (a block and a part), some far off their lines so that the truncation counts.
    let matches: Vec<Match> = (0..11)
        .map(|n| {
            let x = [40.0 + 50.0 * f64::from(n), 60.0 + 37.0 * f64::from(n)];
            (x, [x[0] + 9.0 + f64::from(n % 3), x[1] - 4.0 + 2.5 * f64::from(n % 4)])
        })
        .collect();
    let blocks = pose::TermBlocks::new(&g, &matches, &steps);
    for tau in [2.0, 1e6] {
        for (i, j) in [(0, 0), (3, -7), (-10, 10), (12, 5)] {
            let moved = PlanarPose { x: LIVE.x + f64::from(i) * step, y: LIVE.y + f64::from(j) * step, ..LIVE };
            let exact = Geometry::new(&camera(), moved, REFERENCE);
            let want = exact.truncated_fit(&matches, tau * tau);
            let got = blocks.truncated_fit(f64::from(i), f64::from(j), tau * tau).unwrap();
            assert!((got - want).abs() < 1e-4 * want.max(1.0), "τ {tau}, ({i}, {j}): {got} against {want}");
        }
    }
    // Moved onto the reference's position: no baseline, no lines, no fit.
    let (i, j) = ((REFERENCE.x - LIVE.x) / step, (REFERENCE.y - LIVE.y) / step);
    assert_eq!(blocks.truncated_fit(i, j, 4.0), None);
}

/// Halving a frame halves the focal lengths and keeps the principal point on the same scene point.
#[test]
fn a_resized_camera_sees_the_same_scene() {
    let full = camera();
    let half = full.resized(0.5, 0.5);
    assert_eq!((half.fx, half.fy), (full.fx / 2.0, full.fy / 2.0));
    // Pixel centres at integers: the centre of a 640 px row is 319.5 at full size and 159.5 at half size.
    assert_eq!((half.cx, half.cy), (159.5, 119.5));
    let (g_full, g_half) = (Geometry::new(&full, LIVE, REFERENCE), Geometry::new(&half, LIVE, REFERENCE));
    let at_half = g_half.project([100.0, 80.0], 0.5).unwrap();
    let at_full = g_full.project([200.5, 160.5], 0.5).unwrap();
    assert!(
        (at_full[0] - (2.0 * at_half[0] + 0.5)).abs() < 1e-9 && (at_full[1] - (2.0 * at_half[1] + 0.5)).abs() < 1e-9
    );
}

/// Matches rendered from the true poses on the floor and a wall 2.5 m ahead, a third of them wrong, and a
/// SLAM pose 3 cm, 2 cm and 0.4° off. The epipolar lines do not see the baseline's length, so the
/// corrected pose is right across the baseline and in yaw, and the floor then sets the length: the
/// corrected, scaled geometry puts the floor where it is seen. Without matches the SLAM pose is kept.
#[test]
fn the_live_pose_is_corrected_on_the_matches_and_the_floor() {
    let truth = Geometry::new(&camera(), LIVE, REFERENCE);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let matches: Vec<Match> = (0..800)
        .filter_map(|k| {
            let x = [rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)];
            let y = truth.project(x, truth.floor_inverse_depth(x).max(1.0 / 2.5))?;
            let wrong = [y[0] + rng.random_range(-30.0..30.0), y[1] + rng.random_range(-30.0..30.0)];
            Some((x, if k % 3 == 0 { wrong } else { y }))
        })
        .collect();
    let slam = PlanarPose { x: LIVE.x + 0.03, y: LIVE.y - 0.02, yaw: LIVE.yaw + 0.4f64.to_radians() };
    let corrected = refine_pose(&camera(), slam, REFERENCE, &matches, 0.02);
    let baseline = [LIVE.x - REFERENCE.x, LIVE.y - REFERENCE.y];
    let across = [-baseline[1], baseline[0]];
    let across_m =
        ((corrected.x - LIVE.x) * across[0] + (corrected.y - LIVE.y) * across[1]) / across[0].hypot(across[1]);
    let yaw_deg = (corrected.yaw - LIVE.yaw).to_degrees().abs();
    assert!(across_m.abs() < 0.004 && yaw_deg < 0.02, "{across_m} m across the baseline, {yaw_deg}° off");
    let unscaled = Geometry::new(&camera(), corrected, REFERENCE);
    let scale = unscaled.floor_scale(&matches, 1.0).expect("the floor is seen");
    let scaled = unscaled.scaled(scale);
    for x in [[100.0, 400.0], [320.0, 300.0], [600.0, 470.0]] {
        let (want, got) = (
            truth.project(x, truth.floor_inverse_depth(x)).unwrap(),
            scaled.project(x, scaled.floor_inverse_depth(x)).unwrap(),
        );
        assert!((want[0] - got[0]).hypot(want[1] - got[1]) < 0.5, "floor at {x:?}: {got:?} vs {want:?}");
    }
    assert_eq!(refine_pose(&camera(), slam, REFERENCE, &[], 0.02), slam);
}

/// A baseline shorter than the SLAM error: the live frame 3 cm beside the reference, the SLAM pose 1.5 cm
/// on the other side of it. The epipolar lines of the baseline and of its opposite are the same, and the
/// SLAM pose lies on the opposite's side, where the lines fit with no correction at all; only the depths'
/// sign tells the two apart, since the opposite puts every match behind the live camera. The corrected
/// baseline points the true way (its length is the floor's to set), and a match behind the live camera
/// costs the truncation whatever its line says.
#[test]
fn a_short_baseline_is_not_taken_for_its_opposite() {
    let (sin, cos) = REFERENCE.yaw.sin_cos();
    let live = PlanarPose { x: REFERENCE.x + 0.03 * sin, y: REFERENCE.y - 0.03 * cos, ..REFERENCE };
    let truth = Geometry::new(&camera(), live, REFERENCE);
    let matches: Vec<Match> = (0..40)
        .flat_map(|i| (0..30).map(move |j| [8.0 + 16.0 * f64::from(i), 8.0 + 16.0 * f64::from(j)]))
        .filter_map(|x| Some((x, truth.project(x, truth.floor_inverse_depth(x).max(1.0 / 2.0))?)))
        .collect();
    let slam = PlanarPose { x: REFERENCE.x - 0.015 * sin, y: REFERENCE.y + 0.015 * cos, ..REFERENCE };
    let corrected = refine_pose(&camera(), slam, REFERENCE, &matches, 0.02);
    let (want, got) =
        ([live.x - REFERENCE.x, live.y - REFERENCE.y], [corrected.x - REFERENCE.x, corrected.y - REFERENCE.y]);
    let cosine = (want[0] * got[0] + want[1] * got[1]) / (want[0].hypot(want[1]) * got[0].hypot(got[1]));
    assert!(cosine > 0.95, "corrected {corrected:?}: baseline {got:?} against the true {want:?}");
    let behind = Geometry::new(&camera(), slam, REFERENCE);
    assert!(matches.iter().all(|&(x, y)| behind.epipolar_distance(x, y) < 1e-6), "the opposite has the same lines");
    assert_eq!(behind.truncated_fit(&matches, 4.0), 4.0 * matches.len() as f64);
}

/// A live frame of the floor alone, seen with a baseline 1.5 times too short: the floor scale says so.
#[test]
fn the_floor_sets_the_baselines_length() {
    let truth = Geometry::new(&camera(), LIVE, REFERENCE);
    let matches: Vec<Match> = (0..40)
        .flat_map(|i| (0..10).map(move |j| [16.0 * f64::from(i), 300.0 + 16.0 * f64::from(j)]))
        .filter_map(|x| Some((x, truth.project(x, truth.floor_inverse_depth(x))?)))
        .collect();
    let short = truth.scaled(1.0 / 1.5);
    let scale = short.floor_scale(&matches, 1.0).expect("the floor is seen");
    assert!((scale - 1.5).abs() < 0.03, "{scale}");
    assert_eq!(short.floor_scale(&matches[..10], 1.0), None, "too few matches to say");
}

/// A scene of the floor and a wall: with the exact poses and a first flow that is right only on a sparse
/// grid of confident pixels, the geometric flow is right everywhere between them, wall and floor alike.
#[test]
fn the_fill_carries_confident_inverse_depth_across_the_frame() {
    let (w, h) = (640usize, 480usize);
    let g = Geometry::new(&camera(), LIVE, REFERENCE);
    // The wall is 3 m ahead; below it the floor is nearer.
    let rho = |x: [f64; 2]| g.floor_inverse_depth(x).max(1.0 / 3.0);
    let true_flow = |x: usize, y: usize| {
        let p = [x as f64, y as f64];
        let q = g.project(p, rho(p)).unwrap();
        [(q[0] - p[0]) as f32, (q[1] - p[1]) as f32]
    };
    let flow = FlowField::from_fn_par(w, h, |x, y| if x % 16 == 0 && y % 16 == 0 { true_flow(x, y) } else { [0.0; 2] });
    let unc = GrayImage::from_fn_par(w, h, |x, y| if x % 16 == 0 && y % 16 == 0 { 0.0 } else { 1.0 });
    let image = GrayImage::from_fn_par(w, h, |_, _| 0.5);
    let params = CalibratedParams::default();
    let filled = fill::geometric_flow(&image, &flow, &unc, &g, &params);
    let mut errors: Vec<f32> = (0..h)
        .step_by(5)
        .flat_map(|y| (0..w).step_by(5).map(move |x| (x, y)))
        .map(|(x, y)| {
            let (a, b) = (filled.get(x, y), true_flow(x, y));
            (a[0] - b[0]).hypot(a[1] - b[1])
        })
        .collect();
    errors.sort_by(f32::total_cmp);
    let (median, p95) = (errors[errors.len() / 2], errors[errors.len() * 95 / 100]);
    assert!(median < 0.1 && p95 < 1.0, "median {median} px, 95th percentile {p95} px");
}
