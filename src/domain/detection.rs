//! A detection: one live frame compared with the reference map, as stored and
//! returned (DESIGN §2). Images (the live frame, the change mask and the
//! probability map) are blobs; this record names them by key.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use uuid::Uuid;

use super::{Pose, RunId, SiteId};
use crate::vision::attention::Polarity;
use crate::vision::regions::Region;

/// Which stages ran (each can be switched off per request for ablations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct StageSwitches {
    /// Stage 1: dense alignment of the reference onto the live view.
    pub warp: bool,
    /// Stage 2: the attention mask (off: all ones).
    pub attention: bool,
    /// Stage 4: the product of the change probability with the alignment certainty.
    pub uncertainty: bool,
}

/// Wall time of one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct StageTiming {
    /// Stage name: pairing, load, decode (the live and the reference frame, side by side),
    /// reference_descriptors, descriptors, attention, alignment, geometry (the two-view refinement of
    /// alignment, on a site with a camera), warp, detector, postprocess, encode (the mask and probability
    /// PNGs), store, total.
    pub stage: String,
    /// Milliseconds.
    pub ms: f64,
}

/// A model that took part, by identity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ModelVersion {
    /// `changedet.kind`.
    pub kind: String,
    /// SHA-256 of the model file.
    pub sha256: String,
}

/// The reference that was paired with the live frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct PairedFrame {
    /// Reference id.
    pub id: Uuid,
    /// Its run.
    #[schema(value_type = String)]
    pub run: RunId,
    /// Its index in the run.
    pub index: u64,
    /// Distance to the live pose, metres.
    pub distance_m: f64,
    /// Yaw difference to the live pose, degrees.
    pub yaw_difference_deg: f64,
}

/// A stored detection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// Server-assigned id.
    pub id: Uuid,
    /// The site.
    pub site: SiteId,
    /// Live pose.
    pub pose: Pose,
    /// When the robot captured the frame.
    pub captured_at: DateTime<Utc>,
    /// When the service answered.
    pub created_at: DateTime<Utc>,
    /// Live frame width, pixels (masks have this size).
    pub width: u32,
    /// Live frame height, pixels.
    pub height: u32,
    /// The matched reference.
    pub reference: PairedFrame,
    /// The reference sequence, in index order (ids).
    pub sequence: Vec<Uuid>,
    /// Stages that ran.
    pub stages: StageSwitches,
    /// Attention polarity used.
    pub polarity: Polarity,
    /// Threshold on the change confidence.
    pub threshold: f32,
    /// Change regions, largest first.
    pub regions: Vec<Region>,
    /// Pixels in the change mask.
    pub changed_pixels: u64,
    /// Confidence that the frame shows a change: the largest region confidence, 0 without regions.
    pub frame_confidence: f64,
    /// Per-stage wall times.
    pub timings: Vec<StageTiming>,
    /// Models used.
    pub models: Vec<ModelVersion>,
    /// Blob of the live frame as sent.
    pub live_key: String,
    /// Blob of the change mask (8-bit PNG, 255 = change).
    pub mask_key: String,
    /// Blob of the change-confidence map (8-bit PNG, 255 = 1.0).
    pub probability_key: String,
}
