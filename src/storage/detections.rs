//! Queries on stored detections.

use sqlx::Row;
use uuid::Uuid;

use super::database::Database;
use super::sites::to_micros;
use crate::domain::{Detection, SiteId};
use crate::error::{Error, Result};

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

    /// One detection of a site.
    pub async fn get_detection(&self, site: &SiteId, id: Uuid) -> Result<Option<Detection>> {
        let row = sqlx::query("SELECT record FROM detections WHERE site_id = $1 AND id = $2")
            .bind(site.as_str())
            .bind(id.to_string())
            .fetch_optional(&self.pool)
            .await?;
        row.map(|row| {
            let record: String = row.try_get("record")?;
            serde_json::from_str(&record)
                .map_err(|e| Error::internal(anyhow::anyhow!("stored detection {id} is invalid: {e}")))
        })
        .transpose()
    }
}
