//! Generation parameters and the named presets.
//!
//! Everything that shapes a data set lives in one serialisable [`SimConfig`], which is written into the
//! manifest, so a data set records exactly how it was made and can be regenerated from it and the seed.

use super::camera::{Camera, Intrinsics};
use serde::{Deserialize, Serialize};

/// Statistics of the SLAM pose error: a stationary AR(1) process per component, so errors drift smoothly
/// along a run like real SLAM errors while keeping the configured marginal standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseNoise {
    /// Standard deviation of the x and y errors, metres.
    pub xy_std_m: f64,
    /// Standard deviation of the yaw error, degrees.
    pub yaw_std_deg: f64,
    /// Frame-to-frame correlation of the errors in `[0, 1)`; 0 gives independent errors.
    pub correlation: f64,
}

impl Default for PoseNoise {
    fn default() -> Self {
        Self { xy_std_m: 0.03, yaw_std_deg: 0.5, correlation: 0.9 }
    }
}

/// The parameters of a data set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Camera height above the floor, metres.
    pub camera_height_m: f64,
    /// Downward camera pitch, degrees.
    pub camera_pitch_deg: f64,
    /// Reference runs per domain (each along the whole reference path).
    pub reference_runs: usize,
    /// Distance between consecutive reference frames, metres.
    pub reference_spacing_m: f64,
    /// Live runs per domain.
    pub live_runs: usize,
    /// Frames per live run.
    pub live_frames: usize,
    /// Length of the stretch of the reference path a live run covers, metres.
    pub live_segment_m: f64,
    /// Largest lateral offset of a live path from the reference path, metres.
    pub max_lateral_m: f64,
    /// Largest yaw offset of a live run from the path direction, degrees.
    pub max_yaw_deg: f64,
    /// Fewest object changes per live run.
    pub min_changes: usize,
    /// Most object changes per live run.
    pub max_changes: usize,
    /// SLAM pose error.
    pub pose_noise: PoseNoise,
    /// Sensor noise of reference runs, 8-bit levels.
    pub reference_noise_std: f32,
    /// Sensor noise of live runs, 8-bit levels.
    pub live_noise_std: f32,
    /// Supersample edge pixels.
    pub anti_alias: bool,
}

/// Named presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// A few frames per domain at 160×120, for unit tests.
    Tiny,
    /// About a hundred frames per domain at 640×480, for demos.
    Small,
    /// The paper's scale: about 500 reference and 480 live frames per domain at 640×480.
    Paper,
}

impl Preset {
    /// The configuration of this preset.
    pub fn config(self) -> SimConfig {
        let base = SimConfig {
            width: 640,
            height: 480,
            camera_height_m: 1.0,
            camera_pitch_deg: 10.0,
            reference_runs: 1,
            reference_spacing_m: 0.05,
            live_runs: 8,
            live_frames: 60,
            live_segment_m: 7.0,
            max_lateral_m: 0.3,
            max_yaw_deg: 5.0,
            min_changes: 1,
            max_changes: 4,
            pose_noise: PoseNoise::default(),
            reference_noise_std: 1.0,
            live_noise_std: 3.0,
            anti_alias: true,
        };
        match self {
            Preset::Paper => base,
            Preset::Small => {
                SimConfig { reference_spacing_m: 0.3, live_runs: 2, live_frames: 20, live_segment_m: 5.0, ..base }
            }
            Preset::Tiny => SimConfig {
                width: 160,
                height: 120,
                reference_spacing_m: 2.5,
                live_runs: 1,
                live_frames: 6,
                live_segment_m: 2.0,
                ..base
            },
        }
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Tiny => "tiny",
            Preset::Small => "small",
            Preset::Paper => "paper",
        }
    }
}

impl SimConfig {
    /// The camera these parameters describe.
    pub fn camera(&self) -> Camera {
        Camera {
            intrinsics: Intrinsics::for_size(self.width, self.height),
            height_m: self.camera_height_m,
            pitch_rad: self.camera_pitch_deg.to_radians(),
        }
    }
}
