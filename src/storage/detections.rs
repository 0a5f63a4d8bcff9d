//! Queries on stored detections.

use sqlx::Row;
use uuid::Uuid;

use super::database::Database;
use super::sites::to_micros;
use crate::domain::{Detection, SiteId};
use crate::error::{Error, Result};

/// What a listing of a site's detections selects; every bound is inclusive but `until_us`.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionQuery {
    /// Captured at or after (µs since the epoch).
    pub since_us: i64,
    /// Captured before (µs since the epoch).
    pub until_us: i64,
    /// Frame confidence at least this.
    pub min_confidence: f64,
    /// Live pose's x within `[min, max]`, metres.
    pub x: [f64; 2],
    /// Live pose's y within `[min, max]`, metres.
    pub y: [f64; 2],
    /// Continue after this (capture time µs, id), the last of the previous page.
    pub after: Option<(i64, Uuid)>,
    /// At most this many.
    pub limit: usize,
}

/// A page of detections, newest capture first, and where the next page starts.
pub struct DetectionPage {
    /// The detections.
    pub detections: Vec<Detection>,
    /// The last detection's (capture time µs, id) when more follow.
    pub next: Option<(i64, Uuid)>,
}

impl Database {
    /// Stores a detection (its blobs are already written) in one statement.
    pub async fn insert_detection(&self, detection: &Detection) -> Result<()> {
        let record = serde_json::to_string(detection).map_err(Error::internal)?;
        sqlx::query(
            "INSERT INTO detections (id, site_id, x, y, captured_at_us, created_at_us, reference_id, \
             frame_confidence, live_key, mask_key, probability_key, record) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)",
        )
        .bind(detection.id.to_string())
        .bind(detection.site.as_str())
        .bind(detection.pose.x)
        .bind(detection.pose.y)
        .bind(to_micros(detection.captured_at))
        .bind(to_micros(detection.created_at))
        .bind(detection.reference.id.to_string())
        .bind(detection.frame_confidence)
        .bind(&detection.live_key)
        .bind(&detection.mask_key)
        .bind(&detection.probability_key)
        .bind(record)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// A page of a site's detections, newest capture first (ties by id, descending), filtered by `q`.
    pub async fn list_detections(&self, site: &SiteId, q: &DetectionQuery) -> Result<DetectionPage> {
        let (after_us, after_id) = match q.after {
            Some((us, id)) => (us, id.to_string()),
            // Above every stored time: the first page.
            None => (i64::MAX, String::new()),
        };
        let rows = sqlx::query(
            "SELECT record FROM detections WHERE site_id = $1 AND captured_at_us >= $2 AND captured_at_us < $3 \
             AND frame_confidence >= $4 AND x >= $5 AND x <= $6 AND y >= $7 AND y <= $8 \
             AND (captured_at_us < $9 OR (captured_at_us = $9 AND id < $10)) \
             ORDER BY captured_at_us DESC, id DESC LIMIT $11",
        )
        .bind(site.as_str())
        .bind(q.since_us)
        .bind(q.until_us)
        .bind(q.min_confidence)
        .bind(q.x[0])
        .bind(q.x[1])
        .bind(q.y[0])
        .bind(q.y[1])
        .bind(after_us)
        .bind(after_id)
        .bind(i64::try_from(q.limit + 1).unwrap_or(i64::MAX))
        .fetch_all(&self.pool)
        .await?;
        let mut detections: Vec<Detection> = rows.iter().map(detection_from_row).collect::<Result<_>>()?;
        let next = if detections.len() > q.limit {
            detections.truncate(q.limit);
            detections.last().map(|d| (to_micros(d.captured_at), d.id))
        } else {
            None
        };
        Ok(DetectionPage { detections, next })
    }

    /// One detection of a site.
    pub async fn get_detection(&self, site: &SiteId, id: Uuid) -> Result<Option<Detection>> {
        let row = sqlx::query("SELECT record FROM detections WHERE site_id = $1 AND id = $2")
            .bind(site.as_str())
            .bind(id.to_string())
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(detection_from_row).transpose()
    }
}

/// A detection from its row's `record`.
fn detection_from_row(row: &sqlx::any::AnyRow) -> Result<Detection> {
    let record: String = row.try_get("record")?;
    serde_json::from_str(&record).map_err(|e| Error::internal(anyhow::anyhow!("a stored detection is invalid: {e}")))
}
