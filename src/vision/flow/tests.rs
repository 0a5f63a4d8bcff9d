//! Synthetic checks of the flow and of the stage-1 pipeline built on it.
//!
//! Images are rendered from a continuous texture (a sum of sinusoids of many orientations and scales), so a
//! target can be generated exactly for any known warp: `target(x) = texture(G(x))`, `source = texture`,
//! true flow `G(x) − x`.

use super::*;
use crate::vision::uncertainty::{UncertaintyParams, align, forward_backward_error};
use nalgebra::Matrix3;

fn texture(x: f32, y: f32) -> f32 {
    let mut v = 0.5;
    for k in 0..24 {
        let kf = k as f32;
        let freq = 0.03 + 0.02 * kf;
        let ang = kf * 2.399_963; // golden angle spreads orientations
        let phase = kf * kf * 0.37;
        v += 0.3 / (k as f32 + 3.0).sqrt() * (freq * (ang.cos() * x + ang.sin() * y) + phase).sin();
    }
    v
}

fn render(w: usize, h: usize, g: impl Fn(f32, f32) -> [f32; 2]) -> GrayImage {
    GrayImage::from_fn(w, h, |x, y| {
        let p = g(x as f32, y as f32);
        texture(p[0], p[1])
    })
}

/// Mean end-point error over pixels at least `margin` from the border.
fn interior_epe(flow: &FlowField, truth: impl Fn(f32, f32) -> [f32; 2], margin: usize) -> f32 {
    band_epe(flow, truth, margin..flow.width() - margin, margin)
}

/// Mean end-point error over the columns `xs`, in rows at least `margin` from the border.
fn band_epe(flow: &FlowField, truth: impl Fn(f32, f32) -> [f32; 2], xs: std::ops::Range<usize>, margin: usize) -> f32 {
    let (mut s, mut n) = (0.0, 0);
    for y in margin..flow.height() - margin {
        for x in xs.clone() {
            let (f, t) = (flow.get(x, y), truth(x as f32, y as f32));
            s += (f[0] - t[0]).hypot(f[1] - t[1]);
            n += 1;
        }
    }
    s / n as f32
}

#[test]
fn recovers_a_subpixel_translation() {
    let (dx, dy) = (3.3f32, -2.7f32);
    let source = render(160, 128, |x, y| [x, y]);
    let target = render(160, 128, |x, y| [x + dx, y + dy]);
    let flow = dense_flow(&target, &source, None, &DisParams::default());
    let epe = interior_epe(&flow, |_, _| [dx, dy], 12);
    assert!(epe < 0.3, "EPE {epe}");
}

#[test]
fn recovers_a_homography_with_and_without_variational_refinement() {
    let h = Homography(Matrix3::new(1.02, 0.01, 2.0, -0.015, 0.99, 1.5, 5e-5, -3e-5, 1.0));
    let g = |x: f32, y: f32| {
        let q = h.apply([f64::from(x), f64::from(y)]).unwrap();
        [q[0] as f32, q[1] as f32]
    };
    let source = render(160, 128, |x, y| [x, y]);
    let target = render(160, 128, g);
    let truth = |x: f32, y: f32| {
        let q = g(x, y);
        [q[0] - x, q[1] - y]
    };
    for variational_iterations in [0, 10] {
        let params = DisParams { variational_iterations, ..DisParams::default() };
        let flow = dense_flow(&target, &source, None, &params);
        let epe = interior_epe(&flow, truth, 12);
        assert!(epe < 0.3, "EPE {epe} with {variational_iterations} variational sweeps");
    }
}

#[test]
fn a_homography_prior_recovers_a_large_shift() {
    let (dx, dy) = (41.0f32, -17.5f32);
    let source = render(192, 144, |x, y| [x, y]);
    let target = render(192, 144, |x, y| [x + dx, y + dy]);
    let prior = Homography::translation(39.0, -16.0);
    let params = DisParams { max_levels: 2, ..DisParams::default() };
    let flow = dense_flow(&target, &source, Some(&prior), &params);
    let truth = |_: f32, _: f32| [dx, dy];
    // Pixels whose correspondence stays inside the source.
    let (mut s, mut n) = (0.0, 0);
    for y in 30..120 {
        for x in 8..140 {
            let f = flow.get(x, y);
            s += ((f[0] - truth(0.0, 0.0)[0]).powi(2) + (f[1] - truth(0.0, 0.0)[1]).powi(2)).sqrt();
            n += 1;
        }
    }
    assert!(s / (n as f32) < 0.3, "EPE {}", s / n as f32);
}

#[test]
fn pure_shift_is_forward_backward_consistent_and_certain() {
    let (dx, dy) = (2.4f32, 1.6f32);
    let source = render(160, 128, |x, y| [x, y]);
    let target = render(160, 128, |x, y| [x + dx, y + dy]);
    let a = align(&target, &source, None, &DisParams::default(), &UncertaintyParams::default()).unwrap();
    let fb = forward_backward_error(&a.flow, &a.backward);
    let mut interior: Vec<f32> = Vec::new();
    let mut unc: Vec<f32> = Vec::new();
    for y in 12..110 {
        for x in 12..140 {
            interior.push(fb.get(x, y));
            unc.push(a.uncertainty.get(x, y));
        }
    }
    interior.sort_by(f32::total_cmp);
    unc.sort_by(f32::total_cmp);
    assert!(interior[interior.len() / 2] < 0.05, "median FB {}", interior[interior.len() / 2]);
    assert!(unc[unc.len() * 9 / 10] < 0.2, "90th percentile uncertainty {}", unc[unc.len() * 9 / 10]);
    // The right-most columns map outside the source.
    assert_eq!(a.uncertainty.get(159, 60), 1.0);
    assert!(a.uncertainty.data().iter().all(|u| (0.0..=1.0).contains(u)));
}

/// Mean EPE of a 192×144 flow against the constant shift `d` = (30, −12) px, over the pixels whose
/// correspondence stays inside the source.
fn shifted_view_epe(flow: &FlowField, d: [f32; 2]) -> f32 {
    let (mut s, mut n) = (0.0, 0);
    for y in 20..130 {
        for x in 8..150 {
            let f = flow.get(x, y);
            s += (f[0] - d[0]).hypot(f[1] - d[1]);
            n += 1;
        }
    }
    s / n as f32
}

#[test]
fn the_global_search_recovers_a_large_shift_without_a_prior() {
    let (dx, dy) = (30.0f32, -12.0f32);
    let source = render(192, 144, |x, y| [x, y]);
    let target = render(192, 144, |x, y| [x + dx, y + dy]);
    let flow = dense_flow(&target, &source, None, &DisParams::default());
    let epe = shifted_view_epe(&flow, [dx, dy]);
    assert!(epe < 0.3, "EPE {epe}");
}

#[test]
fn rescaling_a_flow_maps_the_same_correspondences_at_the_new_size() {
    // An affine flow at 32×24 (f(x) = a·x + b) rescaled to 64×48 must move each pixel centre to where the
    // half-size flow sends the corresponding centre: x' = 2x + 0.5 ↔ x, so f'(x') = 2 f(x).
    let small = FlowField::from_fn(32, 24, |x, y| [0.1 * x as f32 + 1.0, -0.05 * y as f32 - 2.0]);
    let big = rescale(&small, 64, 48);
    assert_eq!((big.width(), big.height()), (64, 48));
    for (x, y) in [(10usize, 8usize), (40, 30), (63, 47)] {
        let (sx, sy) =
            (((x as f32 + 0.5) / 2.0 - 0.5).clamp(0.0, 31.0), ((y as f32 + 0.5) / 2.0 - 0.5).clamp(0.0, 23.0));
        let want = [2.0 * (0.1 * sx + 1.0), 2.0 * (-0.05 * sy - 2.0)];
        let got = big.get(x, y);
        assert!((got[0] - want[0]).abs() < 1e-4 && (got[1] - want[1]).abs() < 1e-4, "{got:?} vs {want:?} at {x},{y}");
    }
    assert_eq!(rescale(&small, 32, 24), small);
}

#[test]
fn a_prior_that_explains_the_edges_worse_than_the_global_search_is_replaced() {
    // A descriptor prior locked onto the wrong repetition of a texture: the translation search wins.
    let (dx, dy) = (30.0f32, -12.0f32);
    let source = render(192, 144, |x, y| [x, y]);
    let target = render(192, 144, |x, y| [x + dx, y + dy]);
    let wrong = Homography::translation(-50.0, 20.0);
    let flow = dense_flow(&target, &source, Some(&wrong), &DisParams::default());
    let epe = shifted_view_epe(&flow, [dx, dy]);
    assert!(epe < 0.3, "EPE {epe}");
}

#[test]
fn every_guide_is_offered_to_every_patch() {
    // The halves move 80 px apart. The first guide, which seeds the coarsest level, is zero: only the
    // second guide's displacement, a pixel or two off and offered to each patch, can lead both halves to
    // their motion.
    let truth = |x: f32, _: f32| if x < 80.0 { [40.0, 0.0] } else { [-40.0, 3.0] };
    let source = render(160, 128, |x, y| [x, y]);
    let target = render(160, 128, |x, y| {
        let t = truth(x, y);
        [x + t[0], y + t[1]]
    });
    let near = FlowField::from_fn(160, 128, |x, y| {
        let t = truth(x as f32, y as f32);
        [t[0] + 1.5, t[1] - 1.0]
    });
    let zero = FlowField::new(160, 128, [0.0, 0.0]);
    let params = DisParams::default();
    let (target, source) = DisFrame::pair(&target, &source, &params);
    let guided = dense_flow_guided(&target, &source, &[&zero, &near], &params);
    let unguided = dense_flow_guided(&target, &source, &[&zero], &params);
    // Bands 20 px from the seam, where densification blends the two motions.
    for (half, xs) in [("left", 40..60), ("right", 100..120)] {
        let epe = band_epe(&guided, truth, xs.clone(), 12);
        assert!(epe < 0.3, "{half} half: EPE {epe}");
        let lost = band_epe(&unguided, truth, xs, 12);
        assert!(lost > 5.0, "{half} half found from a zero start alone (EPE {lost}): the case tests nothing");
    }
}

#[test]
fn guides_or_frames_of_another_size_give_a_zero_flow() {
    let (a, b) = (render(64, 48, |x, y| [x, y]), render(64, 48, |x, y| [x + 2.0, y]));
    let guide = FlowField::new(64, 48, [2.0, 0.0]);
    let params = DisParams::default();
    let zero = |f: &FlowField| (f.width(), f.height()) == (64, 48) && f.data().iter().all(|v| *v == [0.0, 0.0]);
    let small = render(32, 24, |x, y| [x, y]);
    let (a, b, small) = (DisFrame::new(&a, &params), DisFrame::new(&b, &params), DisFrame::new(&small, &params));
    assert!(zero(&dense_flow_guided(&b, &a, &[], &params)), "no guide");
    assert!(zero(&dense_flow_guided(&b, &a, &[&FlowField::new(32, 24, [2.0, 0.0])], &params)), "small guide");
    assert!(zero(&dense_flow_guided(&b, &small, &[&guide], &params)), "small source");
    assert!(!zero(&dense_flow_guided(&b, &a, &[&guide], &params)), "a valid call moves");
}

#[cfg(debug_assertions)]
#[test]
#[should_panic(expected = "a DisFrame built for other settings")]
fn a_frame_built_for_other_settings_is_a_bug_that_debug_builds_catch() {
    let (a, b) = (render(64, 48, |x, y| [x, y]), render(64, 48, |x, y| [x + 2.0, y]));
    let built = DisParams::default();
    let (a, b) = DisFrame::pair(&a, &b, &built);
    dense_flow_between(&b, &a, None, &DisParams { blur_sigma: 2.0 * built.blur_sigma, ..built });
}
