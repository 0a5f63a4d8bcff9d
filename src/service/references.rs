//! Use cases on reference images and runs.

use bytes::Bytes;
use chrono::{DateTime, Utc};
use uuid::Uuid;

use super::{Caller, Service, TimeLimit, decode_image};
use crate::domain::{Invalid, Pose, Reference, Run, RunId, SiteId};
use crate::error::{Error, Result};

/// Default and largest page size of listings and radius queries.
pub const DEFAULT_PAGE: u32 = 100;
/// Largest page size.
pub const MAX_PAGE: u32 = 1000;
/// Largest radius of a pose query, metres.
pub const MAX_QUERY_RADIUS_M: f64 = 1000.0;

/// A registration as the adapters receive it, not yet validated.
#[derive(Debug, Clone)]
pub struct RegisterInput {
    /// Run name.
    pub run_id: String,
    /// Frame index in the run.
    pub index: u64,
    /// Pose (x, y, yaw); `None` when the client sent none.
    pub pose: Option<(f64, f64, f64)>,
    /// RFC 3339 capture time.
    pub captured_at: String,
    /// Encoded image.
    pub image: Bytes,
}

/// A reference found by a radius query.
#[derive(Debug, Clone)]
pub struct NearbyReference {
    /// The reference.
    pub reference: Reference,
    /// Its distance to the query point, metres.
    pub distance_m: f64,
}

/// Parses an RFC 3339 time, kept to the microsecond as it is stored.
pub(super) fn parse_time(field: &str, value: &str) -> Result<DateTime<Utc>> {
    DateTime::parse_from_rfc3339(value)
        .map(|t| crate::domain::stored_precision(t.with_timezone(&Utc)))
        .map_err(|e| Invalid::new(field, format!("must be an RFC 3339 time, got {value:?} ({e})")).into())
}

/// Validates a raw pose; `None` means the client sent none.
pub(super) fn parse_pose(pose: Option<(f64, f64, f64)>) -> Result<Pose> {
    let (x, y, yaw) = pose.ok_or_else(|| Invalid::new("pose", "is required"))?;
    Ok(Pose::new(x, y, yaw)?)
}

pub(super) fn page_size(limit: Option<u32>) -> Result<usize> {
    match limit {
        None | Some(0) => Ok(DEFAULT_PAGE as usize),
        Some(n) if n <= MAX_PAGE => Ok(n as usize),
        Some(n) => Err(Invalid::new("limit", format!("must be at most {MAX_PAGE}, got {n}")).into()),
    }
}

fn encode_page_token((run, index): &(RunId, u64)) -> String {
    format!("{run}/{index}")
}

/// The refusal of a `page_token` that no page of this API returned.
pub(super) fn foreign_page_token(token: &str) -> Error {
    Invalid::new("page_token", format!("{token:?} is not a token returned by this API")).into()
}

fn decode_page_token(token: &str) -> Result<(RunId, u64)> {
    let bad = || foreign_page_token(token);
    let (run, index) = token.split_once('/').ok_or_else(bad)?;
    Ok((RunId::parse(run).map_err(|_| bad())?, index.parse().map_err(|_| bad())?))
}

fn parse_reference_id(id: &str) -> Result<Uuid> {
    Uuid::parse_str(id).map_err(|_| Invalid::new("reference_id", format!("must be a UUID, got {id:?}")).into())
}

impl Service {
    /// Validates and stores one reference: image checked and decoded, its
    /// patch descriptors computed (when a descriptor model is loaded), both
    /// blobs written, then the row committed and the index updated.
    pub async fn register_reference(&self, caller: &Caller, site: &str, input: RegisterInput) -> Result<Reference> {
        self.register_reference_within(caller, site, input, None).await
    }

    /// [`Service::register_reference`] that gives up, storing nothing, if `limit` passes while it waits for
    /// a CPU worker (the work itself and the insert are never cut short).
    pub(super) async fn register_reference_within(
        &self,
        caller: &Caller,
        site: &str,
        input: RegisterInput,
        limit: Option<&TimeLimit>,
    ) -> Result<Reference> {
        let site = SiteId::parse(site)?;
        self.inner.indexes.get(&site)?;
        let run = RunId::parse(&input.run_id)?;
        let pose = parse_pose(input.pose)?;
        let captured_at = parse_time("captured_at", &input.captured_at)?;
        let limits = self.inner.limits.clone();
        let image = input.image.clone();
        let models = self.inner.models.clone();
        let (checked, descriptors) = self
            .run_cpu_within(limit, move || {
                let (checked, rgb) = decode_image(&image, &limits)?;
                let descriptors = models.descriptor.as_ref().map(|d| d.describe(&rgb)).transpose();
                Ok((checked, descriptors.map_err(|e| Error::internal(anyhow::anyhow!(e)))?))
            })
            .await?;
        let blobs = &self.inner.storage.blobs;
        let blob_key = blobs.put_image(input.image).await.map_err(Error::Internal)?;
        let descriptor_key = match descriptors {
            Some(grid) => Some(blobs.put_descriptors(grid.encode().into()).await.map_err(Error::Internal)?),
            None => None,
        };
        let reference = Reference {
            id: Uuid::new_v4(),
            site,
            run,
            index: input.index,
            pose,
            captured_at,
            width: checked.width,
            height: checked.height,
            format: checked.format,
            blob_key,
            descriptor_key,
        };
        // The storage puts the committed row into the pose index too.
        self.inner.storage.db.insert_reference(&reference).await?;
        tracing::debug!(caller = %caller.identity, site = %reference.site, run = %reference.run, index = reference.index, "reference registered");
        Ok(reference)
    }

    /// A page of a site's references, optionally of one run, in (run, index) order.
    pub async fn list_references(
        &self,
        _caller: &Caller,
        site: &str,
        run: Option<&str>,
        page_token: Option<&str>,
        limit: Option<u32>,
    ) -> Result<(Vec<Reference>, Option<String>)> {
        let site = SiteId::parse(site)?;
        self.inner.indexes.get(&site)?;
        let run = run.filter(|r| !r.is_empty()).map(RunId::parse).transpose()?;
        let after = page_token.filter(|t| !t.is_empty()).map(decode_page_token).transpose()?;
        let page =
            self.inner.storage.db.list_references(&site, run.as_ref(), after.as_ref(), page_size(limit)?).await?;
        Ok((page.references, page.next.as_ref().map(encode_page_token)))
    }

    /// References within `radius_m` of (x, y), nearest first.
    pub async fn query_references(
        &self,
        _caller: &Caller,
        site: &str,
        (x, y): (f64, f64),
        radius_m: f64,
        limit: Option<u32>,
    ) -> Result<Vec<NearbyReference>> {
        let site = SiteId::parse(site)?;
        let index = self.inner.indexes.get(&site)?;
        let centre = Pose::new(x, y, 0.0)?;
        if !(radius_m.is_finite() && radius_m > 0.0 && radius_m <= MAX_QUERY_RADIUS_M) {
            return Err(Invalid::new(
                "radius_m",
                format!("must be in (0, {MAX_QUERY_RADIUS_M}] metres, got {radius_m}"),
            )
            .into());
        }
        let found =
            index.read().expect("site index lock poisoned").within(centre.x, centre.y, radius_m, page_size(limit)?);
        let ids: Vec<Uuid> = found.iter().map(|(id, _)| *id).collect();
        let mut rows = self.inner.storage.db.get_references(&site, &ids).await?;
        let mut nearby = Vec::with_capacity(found.len());
        for (id, distance_m) in found {
            if let Some(at) = rows.iter().position(|r| r.id == id) {
                nearby.push(NearbyReference { reference: rows.swap_remove(at), distance_m });
            }
        }
        Ok(nearby)
    }

    /// One reference's metadata.
    pub async fn get_reference(&self, _caller: &Caller, site: &str, id: &str) -> Result<Reference> {
        let site = SiteId::parse(site)?;
        self.inner.indexes.get(&site)?;
        let id = parse_reference_id(id)?;
        self.inner
            .storage
            .db
            .get_reference(&site, id)
            .await?
            .ok_or_else(|| Error::NotFound(format!("reference {id} in site {site}")))
    }

    /// The image bytes of a reference read with [`Service::get_reference`].
    pub async fn reference_image(&self, reference: &Reference) -> Result<Bytes> {
        self.inner.storage.blobs.get(&reference.blob_key).await.map_err(Error::Internal)
    }

    /// The runs of a site.
    pub async fn list_runs(&self, _caller: &Caller, site: &str) -> Result<Vec<Run>> {
        let site = SiteId::parse(site)?;
        self.inner.indexes.get(&site)?;
        self.inner.storage.db.list_runs(&site).await
    }

    /// Deletes a run and its references; their blobs go with the next sweep.
    pub async fn delete_run(&self, caller: &Caller, site: &str, run: &str) -> Result<u64> {
        let site = SiteId::parse(site)?;
        let run = RunId::parse(run)?;
        self.inner.indexes.get(&site)?;
        // The storage takes the run out of the pose index too.
        let deleted = self.inner.storage.db.delete_run(&site, &run).await?;
        tracing::info!(caller = %caller.identity, site = %site, run = %run, deleted, "run deleted");
        Ok(deleted)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_are_kept_to_the_microsecond_they_are_stored_at() {
        let t = parse_time("captured_at", "2026-12-01T10:00:00.123456789+01:00").unwrap();
        assert_eq!(t.to_rfc3339(), "2026-12-01T09:00:00.123456+00:00");
        assert!(parse_time("captured_at", "yesterday").is_err());
    }

    #[test]
    fn page_tokens_round_trip_and_bad_ones_are_refused() {
        let run = RunId::parse("r1").unwrap();
        let token = encode_page_token(&(run.clone(), 7));
        assert_eq!(decode_page_token(&token).unwrap(), (run, 7));
        assert!(decode_page_token("nope").is_err());
        assert!(decode_page_token("r1/x").is_err());
    }

    #[test]
    fn page_size_is_bounded() {
        assert_eq!(page_size(None).unwrap(), 100);
        assert_eq!(page_size(Some(1000)).unwrap(), 1000);
        assert!(page_size(Some(1001)).is_err());
    }
}
