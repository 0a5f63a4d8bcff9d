//! Queries on sites.

use chrono::{DateTime, Utc};
use sqlx::Row;
use sqlx::any::AnyRow;

use super::database::{Database, is_unique_violation};
use super::map_feed::MapEdit;
use crate::domain::{Camera, Site, SiteId};
use crate::error::{Error, Result};

const SELECT_SITES: &str = "SELECT s.id, s.name, s.created_at_us, s.camera, \
     (SELECT COUNT(*) FROM reference_images r WHERE r.site_id = s.id) AS reference_count \
     FROM sites s";

pub(super) fn to_micros(t: DateTime<Utc>) -> i64 {
    t.timestamp_micros()
}

pub(super) fn from_micros(us: i64) -> Result<DateTime<Utc>> {
    DateTime::from_timestamp_micros(us).ok_or_else(|| Error::internal(anyhow::anyhow!("stored time {us} out of range")))
}

pub(super) fn column_u64(row: &AnyRow, column: &str) -> Result<u64> {
    let value: i64 = row.try_get(column)?;
    u64::try_from(value).map_err(|_| Error::internal(anyhow::anyhow!("negative {column} in the database")))
}

fn site_from_row(row: &AnyRow) -> Result<Site> {
    let id: String = row.try_get("id")?;
    Ok(Site {
        id: SiteId::parse(&id).map_err(|e| Error::internal(anyhow::anyhow!("stored site id: {e}")))?,
        name: row.try_get("name")?,
        created_at: from_micros(row.try_get("created_at_us")?)?,
        reference_count: column_u64(row, "reference_count")?,
        camera: camera_from_column(row.try_get("camera")?)?,
    })
}

fn camera_from_column(json: Option<String>) -> Result<Option<Camera>> {
    json.map(|j| serde_json::from_str(&j).map_err(|e| Error::internal(anyhow::anyhow!("stored camera: {e}"))))
        .transpose()
}

impl Database {
    /// Stores a new site and adds it to every replica's pose index; [`Error::AlreadyExists`] if the id is
    /// taken.
    pub async fn insert_site(&self, site: &Site) -> Result<()> {
        let mut tx = self.pool.begin().await?;
        let camera = site.camera.map(|c| serde_json::to_string(&c)).transpose().map_err(Error::internal)?;
        let inserted = sqlx::query("INSERT INTO sites (id, name, created_at_us, camera) VALUES ($1, $2, $3, $4)")
            .bind(site.id.as_str())
            .bind(&site.name)
            .bind(to_micros(site.created_at))
            .bind(camera)
            .execute(&mut *tx)
            .await;
        match inserted {
            Ok(_) => {}
            Err(e) if is_unique_violation(&e) => return Err(Error::AlreadyExists(format!("site {}", site.id))),
            Err(e) => return Err(e.into()),
        }
        self.feed.commit_map_edit(tx, MapEdit::SiteCreated(site.id.clone())).await
    }

    /// One site, if it exists.
    pub async fn get_site(&self, id: &SiteId) -> Result<Option<Site>> {
        let row = sqlx::query(&format!("{SELECT_SITES} WHERE s.id = $1"))
            .bind(id.as_str())
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(site_from_row).transpose()
    }

    /// A site's camera: `Ok(None)` for a site without one or no such site (detection pairs next, and
    /// pairing refuses an unknown site).
    pub async fn site_camera(&self, id: &SiteId) -> Result<Option<Camera>> {
        let row =
            sqlx::query("SELECT camera FROM sites WHERE id = $1").bind(id.as_str()).fetch_optional(&self.pool).await?;
        camera_from_column(row.map(|r| r.try_get("camera")).transpose()?.flatten())
    }

    /// Every site, ordered by id.
    pub async fn list_sites(&self) -> Result<Vec<Site>> {
        let rows = sqlx::query(&format!("{SELECT_SITES} ORDER BY s.id")).fetch_all(&self.pool).await?;
        rows.iter().map(site_from_row).collect()
    }
}
