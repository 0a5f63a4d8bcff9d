//! The JSON shapes of detection and stored changes.

use base64::Engine;
use base64::engine::general_purpose::STANDARD;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::dto::PoseInput;
use crate::domain::{Detection, ModelVersion, PairedFrame, Pose, StageSwitches, StageTiming};
use crate::service::{AttentionGrid, DetectOptions, DetectionOutcome};
use crate::vision::attention::Polarity;
use crate::vision::regions::Region;

/// The `metadata` part of a detection request.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DetectMetadataDto {
    /// Live camera pose.
    pub pose: PoseInput,
    /// RFC 3339 capture time.
    pub captured_at: String,
    /// Stage switches, T, pairing overrides, outputs.
    #[serde(default)]
    pub options: DetectOptions,
}

/// A stored change (a detection result).
#[derive(Debug, Serialize, ToSchema)]
pub struct ChangeDto {
    /// Detection id.
    pub id: String,
    /// Site.
    pub site_id: String,
    /// Live pose.
    pub pose: Pose,
    /// RFC 3339 capture time.
    pub captured_at: String,
    /// RFC 3339 time of the answer.
    pub created_at: String,
    /// Live frame width (the mask's too).
    pub width: u32,
    /// Live frame height.
    pub height: u32,
    /// The matched reference.
    pub reference: PairedFrame,
    /// Reference sequence (ids, index order).
    pub sequence: Vec<String>,
    /// Stages that ran.
    pub stages: StageSwitches,
    /// Attention polarity used.
    pub polarity: Polarity,
    /// Threshold on the change confidence.
    pub threshold: f32,
    /// Change regions, largest first.
    pub regions: Vec<Region>,
    /// Pixels in the mask.
    pub changed_pixels: u64,
    /// Largest region confidence, 0 without regions.
    pub frame_confidence: f64,
    /// Per-stage wall times.
    pub timings: Vec<StageTiming>,
    /// Models used.
    pub models: Vec<ModelVersion>,
}

impl From<Detection> for ChangeDto {
    fn from(d: Detection) -> Self {
        Self {
            id: d.id.to_string(),
            site_id: d.site.to_string(),
            pose: d.pose,
            captured_at: d.captured_at.to_rfc3339(),
            created_at: d.created_at.to_rfc3339(),
            width: d.width,
            height: d.height,
            reference: d.reference,
            sequence: d.sequence.iter().map(ToString::to_string).collect(),
            stages: d.stages,
            polarity: d.polarity,
            threshold: d.threshold,
            regions: d.regions,
            changed_pixels: d.changed_pixels,
            frame_confidence: d.frame_confidence,
            timings: d.timings,
            models: d.models,
        }
    }
}

/// A page of stored changes, newest capture first.
#[derive(Debug, Serialize, ToSchema)]
pub struct ChangesDto {
    /// The changes.
    pub changes: Vec<ChangeDto>,
    /// Pass as `page_token` for the next page; absent on the last.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next_page_token: Option<String>,
}

/// Answer of `POST /v1/sites/{site_id}/detect`.
#[derive(Debug, Serialize, ToSchema)]
pub struct DetectionDto {
    /// The stored result.
    #[serde(flatten)]
    pub change: ChangeDto,
    /// Change mask, PNG, base64.
    pub mask_png: String,
    /// Confidence map, 8-bit PNG, base64 (when asked for).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub probability_png: Option<String>,
    /// Attention grid (when asked for).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub attention: Option<AttentionGrid>,
}

impl From<DetectionOutcome> for DetectionDto {
    fn from(o: DetectionOutcome) -> Self {
        Self {
            change: o.detection.into(),
            mask_png: STANDARD.encode(&o.mask_png),
            probability_png: o.probability_png.map(|p| STANDARD.encode(&p)),
            attention: o.attention,
        }
    }
}
