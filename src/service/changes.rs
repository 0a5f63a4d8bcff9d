//! Reading stored detections ("changes") and their images back.

use bytes::Bytes;
use uuid::Uuid;

use super::png::overlay_png;
use super::references::{foreign_page_token, page_size, parse_time};
use super::{Caller, Service, decode_image};
use crate::domain::{Detection, Invalid, MAX_COORDINATE_M, SiteId};
use crate::error::{Error, Result};
use crate::storage::{DetectionQuery, DetectionScope};

/// The images stored or rendered for a change.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChangeImage {
    /// The change mask.
    Mask,
    /// The change-confidence map.
    Probability,
    /// The live frame with the mask drawn on it.
    Overlay,
    /// The live frame as the robot sent it.
    Live,
}

/// Filters of a change listing, as the adapters receive them; every field is optional.
#[derive(Debug, Clone, Default, serde::Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct ChangeFilter {
    /// RFC 3339: captured at or after.
    pub since: Option<String>,
    /// RFC 3339: captured before.
    pub until: Option<String>,
    /// Frame confidence at least this, in [0, 1].
    pub min_confidence: Option<f64>,
    /// The live pose within this map rectangle, metres: `x_min`, `x_max`, `y_min`, `y_max` (each optional).
    pub x_min: Option<f64>,
    /// See `x_min`.
    pub x_max: Option<f64>,
    /// See `x_min`.
    pub y_min: Option<f64>,
    /// See `x_min`.
    pub y_max: Option<f64>,
    /// From a previous page's `next_page_token`.
    pub page_token: Option<String>,
    /// At most this many (default 100, at most 1000).
    pub limit: Option<u32>,
}

impl ChangeFilter {
    /// The storage query, every value checked; the field at fault is named.
    fn query(&self) -> Result<DetectionQuery> {
        let time = |field: &str, value: &Option<String>, default: i64| -> Result<i64> {
            match value.as_deref().filter(|v| !v.is_empty()) {
                Some(v) => Ok(parse_time(field, v)?.timestamp_micros()),
                None => Ok(default),
            }
        };
        let (since_us, until_us) = (time("since", &self.since, i64::MIN)?, time("until", &self.until, i64::MAX)?);
        if since_us >= until_us {
            return Err(Invalid::new("until", "must be after since").into());
        }
        let scope = scope(self.min_confidence, [self.x_min, self.x_max, self.y_min, self.y_max])?;
        let after = self.page_token.as_deref().filter(|t| !t.is_empty()).map(decode_change_token).transpose()?;
        Ok(DetectionQuery { since_us, until_us, scope, after, limit: page_size(self.limit)? })
    }
}

/// The scope of a listing or a watch from its filters (`x_min`, `x_max`, `y_min`, `y_max`), each checked;
/// the field at fault is named.
pub(super) fn scope(
    min_confidence: Option<f64>,
    [x_min, x_max, y_min, y_max]: [Option<f64>; 4],
) -> Result<DetectionScope> {
    let min_confidence = min_confidence.unwrap_or(0.0);
    if !(0.0..=1.0).contains(&min_confidence) {
        return Err(Invalid::new("min_confidence", format!("must be in [0, 1], got {min_confidence}")).into());
    }
    let bound = |field: &str, value: Option<f64>, default: f64| match value {
        None => Ok(default),
        Some(v) if v.is_finite() && v.abs() <= MAX_COORDINATE_M => Ok(v),
        Some(v) => Err(Error::from(Invalid::new(field, format!("must be within ±{MAX_COORDINATE_M} m, got {v}")))),
    };
    let x = [bound("x_min", x_min, -MAX_COORDINATE_M)?, bound("x_max", x_max, MAX_COORDINATE_M)?];
    let y = [bound("y_min", y_min, -MAX_COORDINATE_M)?, bound("y_max", y_max, MAX_COORDINATE_M)?];
    for (field, [lo, hi]) in [("x_max", x), ("y_max", y)] {
        if lo > hi {
            return Err(Invalid::new(field, format!("must be at least the minimum, got {hi} < {lo}")).into());
        }
    }
    Ok(DetectionScope { min_confidence, x, y })
}

fn encode_change_token((captured_us, id): (i64, Uuid)) -> String {
    format!("{captured_us}/{id}")
}

fn decode_change_token(token: &str) -> Result<(i64, Uuid)> {
    let bad = || foreign_page_token(token);
    let (time, id) = token.split_once('/').ok_or_else(bad)?;
    Ok((time.parse().map_err(|_| bad())?, Uuid::parse_str(id).map_err(|_| bad())?))
}

pub(super) fn parse_change_id(id: &str) -> Result<Uuid> {
    Uuid::parse_str(id).map_err(|_| Invalid::new("change_id", format!("must be a UUID, got {id:?}")).into())
}

impl Service {
    /// One stored detection.
    pub async fn get_change(&self, _caller: &Caller, site: &str, id: &str) -> Result<Detection> {
        let site = SiteId::parse(site)?;
        self.inner.indexes.get(&site)?;
        let id = parse_change_id(id)?;
        self.inner
            .storage
            .db
            .get_detection(&site, id)
            .await?
            .ok_or_else(|| Error::NotFound(format!("change {id} in site {site}")))
    }

    /// A page of a site's changes, newest capture first, filtered by capture time, frame confidence and
    /// where the robot was; and the token of the next page when more follow.
    pub async fn list_changes(
        &self,
        _caller: &Caller,
        site: &str,
        filter: &ChangeFilter,
    ) -> Result<(Vec<Detection>, Option<String>)> {
        let site = SiteId::parse(site)?;
        self.inner.indexes.get(&site)?;
        let page = self.inner.storage.db.list_detections(&site, &filter.query()?).await?;
        Ok((page.detections, page.next.map(encode_change_token)))
    }

    /// One of a change's images (the change read with [`Service::get_change`]) and its content type: PNG,
    /// except the live frame, in its own encoding.
    pub async fn change_image(&self, detection: &Detection, which: ChangeImage) -> Result<(Bytes, &'static str)> {
        let bytes = self.change_image_bytes(detection, which).await?;
        let content_type = match image::guess_format(&bytes) {
            Ok(image::ImageFormat::Jpeg) => "image/jpeg",
            _ => "image/png",
        };
        Ok((bytes, content_type))
    }

    async fn change_image_bytes(&self, detection: &Detection, which: ChangeImage) -> Result<Bytes> {
        let blobs = &self.inner.storage.blobs;
        let get = |key: &String| {
            let key = key.clone();
            async move { blobs.get(&key).await.map_err(Error::Internal) }
        };
        match which {
            ChangeImage::Mask => get(&detection.mask_key).await,
            ChangeImage::Probability => get(&detection.probability_key).await,
            ChangeImage::Live => get(&detection.live_key).await,
            ChangeImage::Overlay => {
                let live = get(&detection.live_key).await?;
                let mask = get(&detection.mask_key).await?;
                let limits = self.inner.limits.clone();
                self.run_cpu(move || {
                    let (_, live) = decode_image(&live, &limits)?;
                    let mask = image::load_from_memory(&mask).map_err(Error::internal)?.into_luma8();
                    overlay_png(&live, &mask)
                })
                .await
            }
        }
    }
}
