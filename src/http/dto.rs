//! The JSON shapes of the HTTP API (documented in `/openapi.json`).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::domain::{Camera, Pose, Reference, Run, Site};
use crate::service::{BatchOutcome, NearbyReference, PairedReference, PairingOutcome, PairingOverrides};

use super::error::ErrorDetail;

/// A site.
#[derive(Debug, Serialize, ToSchema)]
pub struct SiteDto {
    /// Identifier.
    pub id: String,
    /// Name.
    pub name: String,
    /// RFC 3339.
    pub created_at: String,
    /// References in the site.
    pub reference_count: u64,
    /// The robots' camera, when the site was created with one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera: Option<Camera>,
}

impl From<Site> for SiteDto {
    fn from(s: Site) -> Self {
        Self {
            id: s.id.to_string(),
            name: s.name,
            created_at: s.created_at.to_rfc3339(),
            reference_count: s.reference_count,
            camera: s.camera,
        }
    }
}

/// Body of `POST /v1/sites`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateSiteDto {
    /// 1–64 characters of a-z, 0-9, '-', '_'.
    pub id: String,
    /// Human-readable name (defaults to the id).
    #[serde(default)]
    pub name: String,
    /// The robots' camera (intrinsics in the OpenCV / ROS convention, and mounting); stage 1 then uses
    /// the two-view geometry. Optional; it cannot be changed later.
    #[serde(default)]
    pub camera: Option<Camera>,
}

/// A list of sites.
#[derive(Debug, Serialize, ToSchema)]
pub struct SitesDto {
    /// The sites, by id.
    pub sites: Vec<SiteDto>,
}

/// A reference image's metadata.
#[derive(Debug, Serialize, ToSchema)]
pub struct ReferenceDto {
    /// Server-assigned UUID.
    pub id: String,
    /// Site.
    pub site_id: String,
    /// Run.
    pub run_id: String,
    /// Frame index in the run.
    pub index: u64,
    /// Camera pose.
    pub pose: Pose,
    /// RFC 3339.
    pub captured_at: String,
    /// Pixels.
    pub width: u32,
    /// Pixels.
    pub height: u32,
    /// "png" or "jpeg".
    pub format: String,
    /// Content address in the blob store: `images/<first 2 hex digits>/<sha256 hex>`.
    pub blob_key: String,
}

impl From<Reference> for ReferenceDto {
    fn from(r: Reference) -> Self {
        Self {
            id: r.id.to_string(),
            site_id: r.site.to_string(),
            run_id: r.run.to_string(),
            index: r.index,
            pose: r.pose,
            captured_at: r.captured_at.to_rfc3339(),
            width: r.width,
            height: r.height,
            format: r.format.as_str().to_owned(),
            blob_key: r.blob_key,
        }
    }
}

/// The `metadata` part of a registration.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RegisterMetadataDto {
    /// Run the frame belongs to.
    pub run_id: String,
    /// Frame index within the run.
    pub index: u64,
    /// Camera pose.
    pub pose: PoseInput,
    /// RFC 3339 capture time.
    pub captured_at: String,
}

/// A pose as sent by clients (validated by the service).
#[derive(Debug, Clone, Copy, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseInput {
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Radians, within [-2π, 2π].
    pub yaw: f64,
}

impl PoseInput {
    /// As the service takes it.
    pub fn tuple(self) -> (f64, f64, f64) {
        (self.x, self.y, self.yaw)
    }
}

/// The outcome of one batch item.
#[derive(Debug, Serialize, ToSchema)]
pub struct ItemResultDto {
    /// Position in the batch, from 0.
    pub position: u32,
    /// The stored reference, on success.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference: Option<ReferenceDto>,
    /// Why the item was refused.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorDetail>,
}

/// Answer of a batch registration.
#[derive(Debug, Serialize, ToSchema)]
pub struct BatchDto {
    /// One result per item, in order.
    pub results: Vec<ItemResultDto>,
    /// Items stored.
    pub registered: u32,
    /// Items refused.
    pub failed: u32,
    /// Present when the form broke off after `results` (a malformed part, the body over its limit): the
    /// items listed were read (and those with a reference stored); nothing after them was.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub aborted: Option<ErrorDetail>,
}

impl From<BatchOutcome> for BatchDto {
    fn from(BatchOutcome { items: outcomes, aborted }: BatchOutcome) -> Self {
        let registered = outcomes.iter().filter(|o| o.result.is_ok()).count() as u32;
        let failed = outcomes.len() as u32 - registered;
        let results = outcomes
            .into_iter()
            .map(|o| match o.result {
                Ok(r) => ItemResultDto { position: o.position, reference: Some(r.into()), error: None },
                Err(e) => ItemResultDto { position: o.position, reference: None, error: Some(ErrorDetail::of(&e)) },
            })
            .collect();
        Self { results, registered, failed, aborted: aborted.as_ref().map(ErrorDetail::of) }
    }
}

/// A page of references.
#[derive(Debug, Serialize, ToSchema)]
pub struct ReferencesDto {
    /// The references, in (run, index) order.
    pub references: Vec<ReferenceDto>,
    /// Pass as `page_token` for the next page; absent on the last.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub next_page_token: Option<String>,
}

/// A reference near a query point.
#[derive(Debug, Serialize, ToSchema)]
pub struct NearbyDto {
    /// The reference.
    pub reference: ReferenceDto,
    /// Metres from the query point.
    pub distance_m: f64,
}

impl From<NearbyReference> for NearbyDto {
    fn from(n: NearbyReference) -> Self {
        Self { reference: n.reference.into(), distance_m: n.distance_m }
    }
}

/// Answer of a radius query.
#[derive(Debug, Serialize, ToSchema)]
pub struct NearbyListDto {
    /// Nearest first.
    pub references: Vec<NearbyDto>,
}

/// A run.
#[derive(Debug, Serialize, ToSchema)]
pub struct RunDto {
    /// Run id.
    pub run_id: String,
    /// References in the run.
    pub reference_count: u64,
    /// Smallest index.
    pub first_index: u64,
    /// Largest index.
    pub last_index: u64,
}

impl From<Run> for RunDto {
    fn from(r: Run) -> Self {
        Self {
            run_id: r.id.to_string(),
            reference_count: r.reference_count,
            first_index: r.first_index,
            last_index: r.last_index,
        }
    }
}

/// The runs of a site.
#[derive(Debug, Serialize, ToSchema)]
pub struct RunsDto {
    /// By run id.
    pub runs: Vec<RunDto>,
}

/// Answer of a run deletion.
#[derive(Debug, Serialize, ToSchema)]
pub struct DeletedDto {
    /// References deleted.
    pub deleted: u64,
}

/// Body of `POST /v1/sites/{site_id}/pair`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PairRequestDto {
    /// The live pose.
    pub pose: PoseInput,
    /// Overrides of the configured pairing parameters.
    #[serde(default)]
    pub options: PairingOverrides,
}

/// A reference with its offset from the live pose.
#[derive(Debug, Serialize, ToSchema)]
pub struct PairedDto {
    /// The reference.
    pub reference: ReferenceDto,
    /// Metres.
    pub distance_m: f64,
    /// Degrees in [0, 180].
    pub yaw_difference_deg: f64,
}

impl From<PairedReference> for PairedDto {
    fn from(p: PairedReference) -> Self {
        Self { reference: p.reference.into(), distance_m: p.distance_m, yaw_difference_deg: p.yaw_difference_deg }
    }
}

/// Answer of a pairing.
#[derive(Debug, Serialize, ToSchema)]
pub struct PairResponseDto {
    /// The matched reference.
    pub matched: PairedDto,
    /// "yaw" or "nearest".
    pub rule: String,
    /// The reference sequence, in index order.
    pub sequence: Vec<PairedDto>,
}

impl From<PairingOutcome> for PairResponseDto {
    fn from(p: PairingOutcome) -> Self {
        Self {
            matched: p.matched.into(),
            rule: p.rule.as_str().to_owned(),
            sequence: p.sequence.into_iter().map(Into::into).collect(),
        }
    }
}
