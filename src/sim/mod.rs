//! Indoor change simulator: synthetic sites, robot runs and exact ground truth.
//!
//! No indoor small-object change data set can be downloaded, yet training, tests, evaluation and demos
//! need sites with reference runs, live runs with small object changes, SLAM-like poses and exact change
//! masks (the paper's §IV-A data: four environments, 378–534 images each at 640×480). This module renders
//! them with a small ray caster written here: analytic geometry (room shell, axis-aligned boxes, vertical
//! cylinders) in a bounding volume hierarchy, procedural textures, ambient + directional + lamp lighting,
//! adaptive anti-aliasing on edges, and per-run illumination and sensor noise. Output is deterministic for
//! a seed, whatever the thread count.
//!
//! # Domains
//!
//! `flooring` (open room, patterned floor, few objects), `store` (narrow aisles, shelves full of small
//! colourful items), `office` (desks, chairs, cabinets, clutter), `hallway` (long corridor, doors,
//! repetitive tiles). See [`domains`].
//!
//! # Conventions
//!
//! * Map frame: metres, z up, floor at z = 0. Poses are SE(2): `x`, `y` in metres, `yaw` in radians,
//!   counter-clockwise, yaw 0 looking along +x.
//! * Camera: optical centre at `camera.height_m` above the floor at the pose's `(x, y)`, optical axis along
//!   the yaw direction pitched down by `camera.pitch_rad`, no roll. Camera frame (OpenCV): x right, y down,
//!   z forward. A map point `P` has camera coordinates `(r·(P−C), d·(P−C), f·(P−C))` with
//!   `f = (cos yaw cos pitch, sin yaw cos pitch, −sin pitch)`, `r = (sin yaw, −cos yaw, 0)`, `d = f × r`.
//! * Pixels: `u = fx·x/z + cx`, `v = fy·y/z + cy`; column `i`, row `j` has its centre at
//!   `(i + 0.5, j + 0.5)`. Depth is camera z (not ray length).
//! * Flow ([`ground_truth_flow`]): per target pixel, `source = target + flow`, in pixels.
//!
//! # On-disk layout (format_version 1)
//!
//! ```text
//! <out>/manifest.json                      everything except pixels (see dataset::Manifest)
//! <out>/<domain>/<run>/rgb/<index>.png     8-bit RGB, width × height
//! <out>/<domain>/<run>/depth/<index>.png   16-bit grey, camera depth in millimetres, 0 = none
//! <out>/<domain>/<run>/mask/<index>.png    8-bit grey, 255 = changed, 0 = unchanged (live runs only)
//! ```
//!
//! `<domain>` is `flooring`, `store`, `office` or `hallway`; `<run>` is `ref00`, `ref01`, … for reference
//! runs and `live00`, … for live runs; `<index>` is the frame index, six digits. `manifest.json` holds
//! `format_version`, `generator`, `seed`, `preset`, `config` (all generation parameters), `camera`
//! (`intrinsics` {`width`, `height`, `fx`, `fy`, `cx`, `cy`}, `height_m`, `pitch_rad`) and `domains`: per
//! domain its `site_seed` and `runs`; per run `id`, `kind` (`reference`/`live`), `lighting`, `sensor`,
//! `changes` (per changed object: `key`, `kind` appeared/removed/moved, `shape`, `size_m`, `before`, `after`
//! base centres in the map frame, `visible_frames`) and `frames` (per frame: `index`, `pose` (true),
//! `slam_pose` (noisy), file paths relative to the root, `changed_pixels`). A live frame's mask marks
//! pixels showing a changed object in the live state and pixels where a removed or moved object was visible
//! from that viewpoint in the reference state. [`Dataset::load`] reads it back.
//!
//! The same description, with an example, is in `docs/sim-format.md`.

mod bvh;
pub mod camera;
pub mod changes;
mod cli;
pub mod config;
pub mod dataset;
pub mod domains;
mod generate;
pub mod ground_truth;
pub mod math;
pub mod render;
pub mod rng;
pub mod runs;
pub mod scene;
mod stats;
pub mod texture;

pub use camera::{Camera, Intrinsics, Pose2};
pub use changes::{Change, ChangeKind};
pub use cli::{SimArgs, run};
pub use config::{PoseNoise, Preset, SimConfig};
pub use dataset::{Dataset, DomainEntry, FORMAT_VERSION, FrameEntry, Manifest, RunEntry, RunKind};
pub use domains::Domain;
pub use generate::generate;
pub use ground_truth::{Flow, change_mask, ground_truth_flow};
pub use stats::{DomainStats, compute as compute_stats, report as stats_report};
