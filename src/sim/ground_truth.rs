//! Ground truth: change masks and optical flow.
//!
//! A live pixel is changed when the surface visible there belongs to a changed object in the live state
//! (it appeared or moved there) or in the reference state seen from the same live viewpoint (it was removed
//! or moved away, uncovering something else). Both views are ray cast, so the mask is exact, including
//! occlusions. Flow is derived from depth and poses alone, so it is available between any two frames.

use super::camera::{Camera, Pose2};
use super::render::RenderedFrame;
use super::scene::{Object, intersect_shape};
use rayon::prelude::*;

/// Change mask (0 or 255 per pixel) from the surface keys of the live state and of the reference state,
/// both seen from the live viewpoint, and the keys of the changed objects.
pub fn change_mask(live_keys: &[u32], reference_keys: &[u32], changed: &[u32]) -> Vec<u8> {
    live_keys
        .iter()
        .zip(reference_keys)
        .map(|(l, r)| if changed.contains(l) || changed.contains(r) { 255 } else { 0 })
        .collect()
}

/// Change mask of a rendered live frame and the changed keys visible in it, without ray casting the whole
/// reference state. This is exact: where the live surface is not a changed object, it is the nearest static
/// surface, which the reference state shares; the reference view then shows a changed object exactly when
/// one of the reference state's changed objects (`reference_changed`: the removed ones and the moved ones
/// at their old places) is hit nearer than that surface. Only those few objects are intersected.
pub fn live_change_mask(
    live: &RenderedFrame,
    camera: &Camera,
    pose: Pose2,
    reference_changed: &[Object],
    changed: &[u32],
) -> (Vec<u8>, Vec<u32>) {
    let w = live.width as usize;
    let frame = camera.frame(pose);
    let per_pixel: Vec<u32> = (0..live.keys.len())
        .into_par_iter()
        .map(|idx| {
            let key = live.keys[idx];
            if changed.contains(&key) {
                return key;
            }
            let d = frame.ray_dir((idx % w) as f32 + 0.5, (idx / w) as f32 + 0.5);
            let inv = super::math::Vec3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
            let mut nearest = (live.depth[idx], 0);
            for o in reference_changed {
                if let Some((t, _)) = intersect_shape(&o.shape, frame.origin, d, inv)
                    && t < nearest.0
                {
                    nearest = (t, o.key);
                }
            }
            nearest.1
        })
        .collect();
    let mut visible: Vec<u32> = changed.iter().copied().filter(|k| per_pixel.contains(k)).collect();
    visible.dedup();
    let mask = per_pixel.iter().map(|&k| if k != 0 { 255 } else { 0 }).collect();
    (mask, visible)
}

/// Dense flow from a target frame to a source frame.
#[derive(Debug, Clone)]
pub struct Flow {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Per target pixel, the displacement `(du, dv)` in pixels to where its surface point appears in the
    /// source frame: `source = target + flow`. Row-major.
    pub flow: Vec<[f32; 2]>,
    /// Whether the correspondence exists: the point has depth, projects in front of the source camera and
    /// inside its image, and is not occluded there (its depth agrees with the source depth map).
    pub valid: Vec<bool>,
}

/// Relative depth disagreement (plus 1 cm) above which a reprojected point counts as occluded.
const OCCLUSION_TOLERANCE: f32 = 0.02;

/// Ground-truth flow, target pixel → source pixel, from both frames' depth maps (metres, camera z, 0 = no
/// depth) and true poses, for a static scene. Changed objects break the static assumption: combine with
/// the change mask where that matters.
pub fn ground_truth_flow(
    camera: &Camera,
    target_depth: &[f32],
    target_pose: Pose2,
    source_depth: &[f32],
    source_pose: Pose2,
) -> Flow {
    let (w, h) = (camera.intrinsics.width as usize, camera.intrinsics.height as usize);
    let (tf, sf) = (camera.frame(target_pose), camera.frame(source_pose));
    let (flow, valid): (Vec<[f32; 2]>, Vec<bool>) = (0..w * h)
        .into_par_iter()
        .map(|idx| {
            let (i, j) = (idx % w, idx / w);
            let (u, v) = (i as f32 + 0.5, j as f32 + 0.5);
            let z = target_depth[idx];
            if z <= 0.0 {
                return ([0.0, 0.0], false);
            }
            let Some((us, vs, zs)) = sf.project(tf.backproject(u, v, z)) else {
                return ([0.0, 0.0], false);
            };
            let f = [us - u, vs - v];
            if us < 0.0 || vs < 0.0 || us >= w as f32 || vs >= h as f32 {
                return (f, false);
            }
            let ds = source_depth[vs as usize * w + us as usize];
            let visible = ds > 0.0 && (ds - zs).abs() <= OCCLUSION_TOLERANCE * zs + 0.01;
            (f, visible)
        })
        .unzip();
    Flow { width: w as u32, height: h as u32, flow, valid }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::changes::sample_changes;
    use crate::sim::config::Preset;
    use crate::sim::domains::{Domain, Site};
    use crate::sim::render::{render, render_keys};
    use crate::sim::rng::Rng;
    use crate::sim::runs::{PathCurve, live_run, sample_lighting};

    #[test]
    fn mask_is_exactly_where_the_scenes_differ() {
        let cfg = Preset::Tiny.config();
        let cam = cfg.camera();
        let mut checked = 0;
        for domain in Domain::ALL {
            let mut site = Site::generate(domain, 3);
            let path = PathCurve::new(&site.path);
            let mut rng = Rng::new(9);
            let run = live_run(&path, &cfg, site.lamp_power, &mut rng);
            let reference = site.scene_with(&site.clutter);
            let state = sample_changes(&mut site, &reference, &cam, &run.poses, (3, 4), &mut rng);
            let changed: Vec<u32> = state.changes.iter().map(|c| c.key).collect();
            let live = site.scene_with(&state.clutter);
            let light = sample_lighting(&mut rng, site.lamp_power);
            for &pose in &run.poses {
                let a = render(&live, &cam, pose, &light, false, None);
                let b = render(&reference, &cam, pose, &light, false, None);
                let mask = change_mask(&a.keys, &b.keys, &changed);
                let ref_changed: Vec<_> = site.clutter.iter().filter(|o| changed.contains(&o.key)).copied().collect();
                assert_eq!(live_change_mask(&a, &cam, pose, &ref_changed, &changed).0, mask, "{domain:?}");
                let (mut masked, mut unexplained) = (0, 0);
                for (p, &m) in mask.iter().enumerate() {
                    let differs = a.rgb[p * 3..p * 3 + 3] != b.rgb[p * 3..p * 3 + 3];
                    let same_moved_object = a.keys[p] == b.keys[p];
                    assert!(!differs || m == 255, "{domain:?}: pixel {p} differs outside the mask");
                    masked += (m == 255) as usize;
                    unexplained += (m == 255 && !differs && !same_moved_object) as usize;
                }
                // A changed object can match what it hides only by 8-bit coincidence.
                assert!(unexplained * 100 <= masked, "{domain:?}: {unexplained} of {masked}");
                checked += masked;
            }
        }
        assert!(checked > 0, "no change was visible in any test view");
    }

    #[test]
    fn flow_agrees_with_reprojected_depth() {
        let mut cfg = Preset::Tiny.config();
        (cfg.width, cfg.height) = (320, 240);
        let cam = cfg.camera();
        let site = Site::generate(Domain::Office, 1);
        let scene = site.scene_with(&site.clutter);
        let path = PathCurve::new(&site.path);
        let target = path.pose(2.0);
        let mut source = path.pose(2.4);
        source.y += 0.1;
        source.yaw += 0.05;
        let (_, td) = render_keys(&scene, &cam, target);
        let (_, sd) = render_keys(&scene, &cam, source);
        let flow = ground_truth_flow(&cam, &td, target, &sd, source);
        let (w, h) = (cfg.width as usize, cfg.height as usize);
        let (tf, sf) = (cam.frame(target), cam.frame(source));
        let (mut tested, mut worst) = (0, 0f32);
        for idx in 0..w * h {
            if !flow.valid[idx] {
                continue;
            }
            let (u, v) = ((idx % w) as f32 + 0.5, (idx / w) as f32 + 0.5);
            let (us, vs) = (u + flow.flow[idx][0], v + flow.flow[idx][1]);
            // Bilinear source depth at the flow target, on smooth surfaces only.
            let (x0, y0) = ((us - 0.5).floor(), (vs - 0.5).floor());
            if x0 < 0.0 || y0 < 0.0 || x0 as usize + 1 >= w || y0 as usize + 1 >= h {
                continue;
            }
            let (fx, fy) = (us - 0.5 - x0, vs - 0.5 - y0);
            let at = |dx: usize, dy: usize| sd[(y0 as usize + dy) * w + x0 as usize + dx];
            let d = [at(0, 0), at(1, 0), at(0, 1), at(1, 1)];
            let (lo, hi) = d.iter().fold((f32::MAX, 0f32), |(l, h), &x| (l.min(x), h.max(x)));
            if hi - lo > 0.01 * lo {
                continue;
            }
            let z = (d[0] * (1.0 - fx) + d[1] * fx) * (1.0 - fy) + (d[2] * (1.0 - fx) + d[3] * fx) * fy;
            let (ut, vt, _) = tf.project(sf.backproject(us, vs, z)).unwrap();
            worst = worst.max(((ut - u).powi(2) + (vt - v).powi(2)).sqrt());
            tested += 1;
        }
        assert!(tested > w * h / 2, "only {tested} pixels tested");
        assert!(worst < 0.5, "reprojection error {worst} px");
    }
}
