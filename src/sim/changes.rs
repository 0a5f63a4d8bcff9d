//! Object changes between the reference state and a live run.
//!
//! Each live run gets 1–4 changes of small objects (5–30 cm) that the robot passes: an object appears on a
//! free spot of a supporting surface, a reference object is removed, or one is moved by 10–40 cm on its
//! surface. Changes are drawn only where the live run will see them: in view, within 5 m and unoccluded in
//! at least three of its frames.

use super::camera::{Camera, Pose2};
use super::domains::{Site, Slot};
use super::math::Vec3;
use super::rng::Rng;
use super::scene::{Object, Scene, Shape};
use serde::{Deserialize, Serialize};

/// What happened to an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChangeKind {
    /// Present in the live run only.
    Appeared,
    /// Present in the reference only.
    Removed,
    /// Present in both, at different places.
    Moved,
}

/// One changed object, as recorded in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Change {
    /// Object key (the value of the object's pixels in key buffers).
    pub key: u32,
    /// What happened.
    pub kind: ChangeKind,
    /// `"box"` or `"cylinder"`.
    pub shape: String,
    /// Extent along map x, y, z, metres.
    pub size_m: [f32; 3],
    /// Centre of the object's base in the reference state (map frame), if present there.
    pub before: Option<[f32; 3]>,
    /// Centre of the object's base in the live state, if present there.
    pub after: Option<[f32; 3]>,
    /// Number of live frames in which the change is visible (filled in after rendering).
    pub visible_frames: usize,
}

/// The live-state clutter and the changes that produced it.
#[derive(Debug, Clone)]
pub struct LiveState {
    /// Movable objects in the live state.
    pub clutter: Vec<Object>,
    /// The changes.
    pub changes: Vec<Change>,
}

/// Frames in which a change must be seen (at most half the run's frames).
const MIN_VIEWS: usize = 3;

/// Whether the live run sees a spot: its centre projects well inside the image, between 0.3 and 5 m
/// away, with nothing of the reference scene in front of it, in at least [`MIN_VIEWS`] frames.
struct Viewer<'a> {
    scene: &'a Scene,
    camera: &'a Camera,
    poses: &'a [Pose2],
}

impl Viewer<'_> {
    fn sees(&self, shape: &Shape) -> bool {
        let (lo, hi) = shape.bounds();
        let centre = (lo + hi) * 0.5;
        let size = (hi - lo).x.max((hi - lo).y).max((hi - lo).z);
        let (w, h) = (self.camera.intrinsics.width as f32, self.camera.intrinsics.height as f32);
        let views = self
            .poses
            .iter()
            .filter(|&&pose| {
                let f = self.camera.frame(pose);
                let Some((u, v, z)) = f.project(centre) else {
                    return false;
                };
                let inside = u > 0.05 * w && u < 0.95 * w && v > 0.05 * h && v < 0.95 * h;
                inside && (0.3..5.0).contains(&z) && self.scene.intersect(f.origin, f.ray_dir(u, v)).t > z - size
            })
            .count();
        views >= MIN_VIEWS.min(self.poses.len().div_ceil(2))
    }
}

/// Draws the changes of one live run with true `poses`, seen by `camera`, against the `reference` scene.
pub fn sample_changes(
    site: &mut Site,
    reference: &Scene,
    camera: &Camera,
    poses: &[Pose2],
    (min, max): (usize, usize),
    rng: &mut Rng,
) -> LiveState {
    let viewer = Viewer { scene: reference, camera, poses };
    let mut clutter = site.clutter.clone();
    let mut changes = Vec::new();
    let want = rng.int(min, max.max(min));
    for _ in 0..want * 200 {
        if changes.len() == want {
            break;
        }
        let kind = *rng.pick(&[ChangeKind::Appeared, ChangeKind::Removed, ChangeKind::Moved]);
        let changed: Vec<u32> = changes.iter().map(|c: &Change| c.key).collect();
        let change = match kind {
            ChangeKind::Appeared => appear(site, &clutter, &viewer, rng),
            _ => {
                let i = rng.int(0, clutter.len().max(1) - 1);
                let Some(o) = clutter.get(i).copied() else {
                    continue;
                };
                if changed.contains(&o.key) || !viewer.sees(&o.shape) {
                    continue;
                }
                if kind == ChangeKind::Removed {
                    Some((record(&o, kind, Some(&o), None), None))
                } else {
                    relocate(site, &clutter, &o, rng).map(|m| (record(&o, kind, Some(&o), Some(&m)), Some(m)))
                }
            }
        };
        let Some((rec, new_obj)) = change else {
            continue;
        };
        clutter.retain(|o| o.key != rec.key);
        clutter.extend(new_obj);
        changes.push(rec);
    }
    LiveState { clutter, changes }
}

fn appear(site: &mut Site, clutter: &[Object], viewer: &Viewer, rng: &mut Rng) -> Option<(Change, Option<Object>)> {
    let slot = *rng.pick(&site.slots);
    let (x, y) = (rng.range(slot.min.0, slot.max.0), rng.range(slot.min.1, slot.max.1));
    let o = site.small_object(rng, x, y, slot.z, slot.clearance);
    let ok = on_slot(&o.shape, &slot) && site.fits(&o.shape, clutter, 0.35) && viewer.sees(&o.shape);
    ok.then(|| (record(&o, ChangeKind::Appeared, None, Some(&o)), Some(o)))
}

/// Moves `o` by 10–40 cm on the slot that supports it, if a free spot is found.
fn relocate(site: &Site, clutter: &[Object], o: &Object, rng: &mut Rng) -> Option<Object> {
    let (lo, hi) = o.shape.bounds();
    let slot = site.slots.iter().find(|s| (s.z - lo.z).abs() < 1e-4 && on_slot(&o.shape, s))?;
    let others: Vec<Object> = clutter.iter().filter(|c| c.key != o.key).copied().collect();
    for _ in 0..20 {
        let (dist, ang) = (rng.range(0.1, 0.4), rng.range(0.0, std::f32::consts::TAU));
        let shape = o.shape.translated(Vec3::new(dist * ang.cos(), dist * ang.sin(), 0.0));
        // Must leave its old footprint at least partly, or the change would be hard to see at all.
        let (nlo, _) = shape.bounds();
        let moved_enough = (nlo.x - lo.x).abs() > 0.5 * (hi.x - lo.x) || (nlo.y - lo.y).abs() > 0.5 * (hi.y - lo.y);
        if moved_enough && on_slot(&shape, slot) && site.fits(&shape, &others, 0.35) {
            return Some(Object { shape, ..*o });
        }
    }
    None
}

fn on_slot(shape: &Shape, slot: &Slot) -> bool {
    let (lo, hi) = shape.bounds();
    lo.x >= slot.min.0 && hi.x <= slot.max.0 && lo.y >= slot.min.1 && hi.y <= slot.max.1
}

fn base(o: &Object) -> [f32; 3] {
    let (lo, hi) = o.shape.bounds();
    [0.5 * (lo.x + hi.x), 0.5 * (lo.y + hi.y), lo.z]
}

fn record(o: &Object, kind: ChangeKind, before: Option<&Object>, after: Option<&Object>) -> Change {
    let (lo, hi) = o.shape.bounds();
    Change {
        key: o.key,
        kind,
        shape: match o.shape {
            Shape::Box { .. } => "box".into(),
            Shape::Cylinder { .. } => "cylinder".into(),
        },
        size_m: [hi.x - lo.x, hi.y - lo.y, hi.z - lo.z],
        before: before.map(base),
        after: after.map(base),
        visible_frames: 0,
    }
}
