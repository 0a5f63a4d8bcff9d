//! The on-disk data set: manifest types, image encoding, and the loader used by training and evaluation.
//!
//! The layout is described in the module docs of [`crate::sim`] and in `docs/sim-format.md`. Everything a
//! reader needs (camera, poses, changes, file names) is in `manifest.json`; images are plain PNGs so any
//! tool can read them.

use super::camera::{Camera, Pose2};
use super::changes::Change;
use super::config::SimConfig;
use super::domains::Domain;
use super::render::{Lighting, Sensor};
use anyhow::{Context, Result, bail, ensure};
use image::{GrayImage, ImageBuffer, Luma, RgbImage};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Version of the layout written by this module. Readers refuse other versions.
pub const FORMAT_VERSION: u32 = 1;

/// Contents of `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Layout version, [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Name and version of the generator.
    pub generator: String,
    /// Master seed.
    pub seed: u64,
    /// Preset name the configuration came from.
    pub preset: String,
    /// The generation parameters.
    pub config: SimConfig,
    /// Intrinsics and mounting of the camera (shared by all frames).
    pub camera: Camera,
    /// One entry per domain.
    pub domains: Vec<DomainEntry>,
}

/// One site of one domain.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DomainEntry {
    /// The domain.
    pub domain: Domain,
    /// Seed the site was generated from.
    pub site_seed: u64,
    /// Reference runs first, then live runs.
    pub runs: Vec<RunEntry>,
}

/// Whether a run is a reference or a live run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunKind {
    /// Captured in the reference state.
    Reference,
    /// Captured after changes; frames have masks.
    Live,
}

/// One traversal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunEntry {
    /// Identifier, unique within the domain (`ref00`, `live03`, ...), also the folder name.
    pub id: String,
    /// Reference or live.
    pub kind: RunKind,
    /// Illumination of the run.
    pub lighting: Lighting,
    /// Sensor of the run.
    pub sensor: Sensor,
    /// Object changes against the reference state (empty for reference runs).
    pub changes: Vec<Change>,
    /// Frames in capture order.
    pub frames: Vec<FrameEntry>,
}

/// One image with its poses and files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameEntry {
    /// Index within the run, from 0.
    pub index: usize,
    /// True pose.
    pub pose: Pose2,
    /// Pose as reported by SLAM (true pose plus noise).
    pub slam_pose: Pose2,
    /// RGB PNG, relative to the data set root.
    pub rgb: String,
    /// 16-bit depth PNG in millimetres (0 = no depth), relative to the root.
    pub depth: String,
    /// Change mask PNG (0 / 255), live frames only.
    pub mask: Option<String>,
    /// Number of changed pixels (live frames only).
    pub changed_pixels: Option<u64>,
}

/// A data set on disk: its root folder and parsed manifest.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// Root folder.
    pub root: PathBuf,
    /// The manifest.
    pub manifest: Manifest,
}

impl Dataset {
    /// Reads `dir/manifest.json`, refusing unknown format versions.
    pub fn load(dir: impl AsRef<Path>) -> Result<Dataset> {
        let root = dir.as_ref().to_path_buf();
        let path = root.join("manifest.json");
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let value: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let version = value.get("format_version").and_then(|v| v.as_u64());
        if version != Some(FORMAT_VERSION as u64) {
            bail!("{}: format_version {version:?}, this reader supports {FORMAT_VERSION}", path.display());
        }
        let manifest = serde_json::from_value(value).with_context(|| format!("parsing {}", path.display()))?;
        Ok(Dataset { root, manifest })
    }

    /// The entry of `domain`, if the data set has it.
    pub fn domain(&self, domain: Domain) -> Option<&DomainEntry> {
        self.manifest.domains.iter().find(|d| d.domain == domain)
    }

    /// Decodes a frame's RGB image.
    pub fn rgb(&self, frame: &FrameEntry) -> Result<RgbImage> {
        let p = self.root.join(&frame.rgb);
        Ok(image::open(&p).with_context(|| format!("reading {}", p.display()))?.into_rgb8())
    }

    /// Decodes a frame's depth map into metres (row-major, 0 = no depth).
    pub fn depth_m(&self, frame: &FrameEntry) -> Result<Vec<f32>> {
        let p = self.root.join(&frame.depth);
        let img = image::open(&p).with_context(|| format!("reading {}", p.display()))?;
        let img = img.as_luma16().with_context(|| format!("{}: not a 16-bit grey PNG", p.display()))?;
        Ok(img.as_raw().iter().map(|&mm| mm as f32 / 1000.0).collect())
    }

    /// Decodes a live frame's change mask (0 / 255); `None` for reference frames.
    pub fn mask(&self, frame: &FrameEntry) -> Result<Option<GrayImage>> {
        let Some(m) = &frame.mask else {
            return Ok(None);
        };
        let p = self.root.join(m);
        Ok(Some(image::open(&p).with_context(|| format!("reading {}", p.display()))?.into_luma8()))
    }
}

/// Writes an interleaved RGB buffer as PNG.
pub fn write_rgb(path: &Path, w: u32, h: u32, rgb: Vec<u8>) -> Result<()> {
    let img = RgbImage::from_raw(w, h, rgb).context("RGB buffer size")?;
    img.save(path).with_context(|| format!("writing {}", path.display()))
}

/// Writes an 8-bit grey buffer as PNG.
pub fn write_gray(path: &Path, w: u32, h: u32, px: Vec<u8>) -> Result<()> {
    let img = GrayImage::from_raw(w, h, px).context("grey buffer size")?;
    img.save(path).with_context(|| format!("writing {}", path.display()))
}

/// Writes depth in metres as a 16-bit PNG in millimetres (saturating at 65.535 m).
pub fn write_depth(path: &Path, w: u32, h: u32, depth: &[f32]) -> Result<()> {
    ensure!(depth.len() == (w * h) as usize, "depth buffer size");
    let mm: Vec<u16> = depth.iter().map(|&d| (d * 1000.0).round().clamp(0.0, 65535.0) as u16).collect();
    let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(w, h, mm).context("depth buffer size")?;
    img.save(path).with_context(|| format!("writing {}", path.display()))
}
