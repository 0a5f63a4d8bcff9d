//! The pairing use case: which reference sequence detection would use for a
//! live pose. The detection request calls this same code.

use super::references::parse_pose;
use super::{Caller, Service};
use crate::domain::{Pose, Reference, SiteId, angle_difference};
use crate::error::{Error, Result};
use crate::index::{PairingParams, PairingRule};

/// Per-request overrides; `None` keeps the configured value.
#[derive(Debug, Clone, Copy, Default, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PairingOverrides {
    /// Yaw difference (degrees) below which a reference is preferred.
    pub max_yaw_deg: Option<f64>,
    /// Farthest usable reference, metres.
    pub max_distance_m: Option<f64>,
    /// Largest yaw difference (degrees) of a fallback reference.
    pub max_yaw_gate_deg: Option<f64>,
    /// T: half-length of the reference sequence.
    pub sequence_half_length: Option<u32>,
}

impl PairingOverrides {
    fn apply(&self, base: PairingParams) -> Result<PairingParams> {
        let params = PairingParams {
            max_yaw_deg: self.max_yaw_deg.unwrap_or(base.max_yaw_deg),
            max_distance_m: self.max_distance_m.unwrap_or(base.max_distance_m),
            max_yaw_gate_deg: self.max_yaw_gate_deg.unwrap_or(base.max_yaw_gate_deg),
            sequence_half_length: self.sequence_half_length.unwrap_or(base.sequence_half_length),
        };
        params.validate("options.")?;
        Ok(params)
    }
}

/// A reference with its offset from the live pose.
#[derive(Debug, Clone)]
pub struct PairedReference {
    /// The reference.
    pub reference: Reference,
    /// Distance between the positions, metres.
    pub distance_m: f64,
    /// Absolute yaw difference, degrees in [0, 180].
    pub yaw_difference_deg: f64,
}

impl PairedReference {
    fn new(reference: Reference, live: &Pose) -> Self {
        Self {
            distance_m: reference.pose.distance(live),
            yaw_difference_deg: angle_difference(reference.pose.yaw, live.yaw).to_degrees(),
            reference,
        }
    }
}

/// The matched reference and its sequence.
#[derive(Debug, Clone)]
pub struct PairingOutcome {
    /// The matched reference.
    pub matched: PairedReference,
    /// Which branch of the rule matched.
    pub rule: PairingRule,
    /// The sequence, in index order, including the matched frame.
    pub sequence: Vec<PairedReference>,
}

impl Service {
    /// Pairs a live pose with a reference sequence of the site.
    pub async fn pair(
        &self,
        _caller: &Caller,
        site: &str,
        pose: Option<(f64, f64, f64)>,
        overrides: &PairingOverrides,
    ) -> Result<PairingOutcome> {
        let site = SiteId::parse(site)?;
        let index = self.inner.indexes.get(&site)?;
        let live = parse_pose(pose)?;
        let params = overrides.apply(self.inner.pairing)?;
        let pairing = index.read().expect("site index lock poisoned").pair(&live, &params).map_err(|e| {
            Error::NoReference(match e.nearest {
                None => format!("site {site} has no references"),
                Some((distance, yaw)) => format!(
                    "the nearest reference is {distance:.3} m away with a yaw difference of {yaw:.1}°; \
                         limits are max_distance_m = {} and max_yaw_gate_deg = {}",
                    params.max_distance_m, params.max_yaw_gate_deg
                ),
            })
        })?;
        let mut rows = self.inner.storage.db.get_references(&site, &pairing.sequence).await?;
        rows.sort_by_key(|r| r.index);
        let sequence: Vec<PairedReference> = rows.into_iter().map(|r| PairedReference::new(r, &live)).collect();
        // The index had it and SQL no longer does: its run was deleted (here or on another replica) between
        // the two reads. A retry pairs with what is left.
        let matched =
            sequence.iter().find(|r| r.reference.id == pairing.matched).cloned().ok_or_else(|| Error::MapChanged {
                message: format!("reference {} was deleted while it was being paired", pairing.matched),
                retry_after_s: self.inner.cpu.retry_after_s(),
            })?;
        Ok(PairingOutcome { matched, rule: pairing.rule, sequence })
    }
}
