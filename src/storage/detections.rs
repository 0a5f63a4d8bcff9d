//! Queries on stored detections.

use sqlx::Row;
use uuid::Uuid;

use super::database::Database;
use super::sites::to_micros;
use crate::domain::{Detection, SiteId};
use crate::error::{Error, Result};

/// Which of a site's detections a listing or a watch wants, whenever captured; every bound is inclusive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectionScope {
    /// Frame confidence at least this.
    pub min_confidence: f64,
    /// Live pose's x within `[min, max]`, metres.
    pub x: [f64; 2],
    /// Live pose's y within `[min, max]`, metres.
    pub y: [f64; 2],
}

impl DetectionScope {
    /// Whether a detection is in scope: what the queries' `WHERE` selects, for detections that do not come
    /// from a query (a watch's announcements).
    pub fn contains(&self, d: &Detection) -> bool {
        let within = |[min, max]: [f64; 2], v: f64| min <= v && v <= max;
        d.frame_confidence >= self.min_confidence && within(self.x, d.pose.x) && within(self.y, d.pose.y)
    }
}

/// What a listing of a site's detections selects.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionQuery {
    /// Captured at or after (µs since the epoch).
    pub since_us: i64,
    /// Captured before (µs since the epoch).
    pub until_us: i64,
    /// Confidence and place.
    pub scope: DetectionScope,
    /// Continue after this (capture time µs, id), the last of the previous page.
    pub after: Option<(i64, Uuid)>,
    /// At most this many.
    pub limit: usize,
}

/// A position in a site's detections in the order they were stored: after the detection `id` among those
/// stored at `created_us` (µs since the epoch), or before the first of them when `id` is `None`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StoredAfter {
    /// Storage time, µs since the epoch.
    pub created_us: i64,
    /// The detection at that time after which to continue.
    pub id: Option<Uuid>,
}

impl StoredAfter {
    /// Just after `d` in storage order.
    pub fn at(d: &Detection) -> Self {
        Self { created_us: to_micros(d.created_at), id: Some(d.id) }
    }
}

/// A page of detections, newest capture first, and where the next page starts.
pub struct DetectionPage {
    /// The detections.
    pub detections: Vec<Detection>,
    /// The last detection's (capture time µs, id) when more follow.
    pub next: Option<(i64, Uuid)>,
}

impl Database {
    /// Stores a detection (its blobs are already written) and announces it to the watches
    /// ([`Database::subscribe_changes`]): with PostgreSQL by a notification in the insert's transaction.
    /// Both run in a task of their own, so that a caller that goes away (a request cut off by its time
    /// limit, a client gone) cannot leave a change stored but not announced.
    pub async fn insert_detection(&self, detection: &Detection) -> Result<()> {
        let (db, detection) = (self.clone(), detection.clone());
        tokio::spawn(async move { db.insert_and_announce(&detection).await }).await.map_err(Error::internal)?
    }

    async fn insert_and_announce(&self, detection: &Detection) -> Result<()> {
        let record = serde_json::to_string(detection).map_err(Error::internal)?;
        let insert = sqlx::query(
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
        .bind(record);
        if self.feed.notified_by_database() {
            let mut tx = self.pool.begin().await?;
            insert.execute(&mut *tx).await?;
            self.feed.notify_change(&mut tx, detection.id).await?;
            tx.commit().await?;
        } else {
            insert.execute(&self.pool).await?;
            self.feed.announce(detection);
        }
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
        .bind(q.scope.min_confidence)
        .bind(q.scope.x[0])
        .bind(q.scope.x[1])
        .bind(q.scope.y[0])
        .bind(q.scope.y[1])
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

    /// Up to `limit` of a site's detections in `scope` stored after `after`, in the order they were stored
    /// (ties by id). The redundant `created_at_us >= $7` gives PostgreSQL's planner the index range to
    /// start from (without it, it filtered the site's whole history).
    pub async fn list_stored_after(
        &self,
        site: &SiteId,
        scope: &DetectionScope,
        after: StoredAfter,
        limit: usize,
    ) -> Result<Vec<Detection>> {
        let rows = sqlx::query(
            "SELECT record FROM detections WHERE site_id = $1 \
             AND frame_confidence >= $2 AND x >= $3 AND x <= $4 AND y >= $5 AND y <= $6 \
             AND created_at_us >= $7 AND (created_at_us > $7 OR (created_at_us = $7 AND id > $8)) \
             ORDER BY created_at_us, id LIMIT $9",
        )
        .bind(site.as_str())
        .bind(scope.min_confidence)
        .bind(scope.x[0])
        .bind(scope.x[1])
        .bind(scope.y[0])
        .bind(scope.y[1])
        .bind(after.created_us)
        // Every id is above the empty string.
        .bind(after.id.map(|id| id.to_string()).unwrap_or_default())
        .bind(i64::try_from(limit).unwrap_or(i64::MAX))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(detection_from_row).collect()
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
pub(super) fn detection_from_row(row: &sqlx::any::AnyRow) -> Result<Detection> {
    let record: String = row.try_get("record")?;
    serde_json::from_str(&record).map_err(|e| Error::internal(anyhow::anyhow!("a stored detection is invalid: {e}")))
}
