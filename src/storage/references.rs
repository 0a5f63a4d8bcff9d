//! Queries on reference images and runs.

use sqlx::Row;
use sqlx::any::AnyRow;
use uuid::Uuid;

use super::database::{Database, is_unique_violation};
use super::map_feed::{MapEdit, MapSnapshot};
use super::sites::{column_u64, from_micros, to_micros};
use crate::domain::{ImageFormat, Pose, Reference, Run, RunId, SiteId};
use crate::error::{Error, Result};

const COLUMNS: &str =
    "id, site_id, run_id, frame_index, x, y, yaw, captured_at_us, width, height, format, blob_key, descriptor_key";

/// One page of references in (run, index) order.
#[derive(Debug, Clone)]
pub struct ReferencePage {
    /// The references of the page.
    pub references: Vec<Reference>,
    /// Where the next page starts, if there is one.
    pub next: Option<(RunId, u64)>,
}

fn corrupt(what: &str, detail: impl std::fmt::Display) -> Error {
    Error::internal(anyhow::anyhow!("stored {what} is invalid: {detail}"))
}

/// A reference's place in the map (site, id, run, index, pose): what the pose index keeps of a row.
fn place_from_row(row: &AnyRow) -> Result<(SiteId, Uuid, RunId, u64, Pose)> {
    let id: String = row.try_get("id")?;
    let site: String = row.try_get("site_id")?;
    let run: String = row.try_get("run_id")?;
    Ok((
        SiteId::parse(&site).map_err(|e| corrupt("site id", e))?,
        Uuid::parse_str(&id).map_err(|e| corrupt("reference id", e))?,
        RunId::parse(&run).map_err(|e| corrupt("run id", e))?,
        column_u64(row, "frame_index")?,
        Pose::new(row.try_get("x")?, row.try_get("y")?, row.try_get("yaw")?).map_err(|e| corrupt("pose", e))?,
    ))
}

fn reference_from_row(row: &AnyRow) -> Result<Reference> {
    let (site, id, run, index, pose) = place_from_row(row)?;
    let format: String = row.try_get("format")?;
    let dimension =
        |column: &str| -> Result<u32> { u32::try_from(column_u64(row, column)?).map_err(|e| corrupt(column, e)) };
    Ok(Reference {
        id,
        site,
        run,
        index,
        pose,
        captured_at: from_micros(row.try_get("captured_at_us")?)?,
        width: dimension("width")?,
        height: dimension("height")?,
        format: ImageFormat::from_name(&format).ok_or_else(|| corrupt("format", &format))?,
        blob_key: row.try_get("blob_key")?,
        descriptor_key: row.try_get("descriptor_key")?,
    })
}

fn as_i64(value: u64, field: &str) -> Result<i64> {
    i64::try_from(value).map_err(|_| Error::InvalidArgument(crate::domain::Invalid::new(field, "must be below 2^63")))
}

impl Database {
    /// Stores a reference and, if new, its run, in one transaction, and puts it in every replica's pose index.
    /// [`Error::AlreadyExists`] if the run already has a frame with that index.
    pub async fn insert_reference(&self, reference: &Reference) -> Result<()> {
        let now = to_micros(chrono::Utc::now());
        let mut tx = self.pool.begin().await?;
        sqlx::query("INSERT INTO runs (site_id, run_id, created_at_us) VALUES ($1, $2, $3) ON CONFLICT DO NOTHING")
            .bind(reference.site.as_str())
            .bind(reference.run.as_str())
            .bind(now)
            .execute(&mut *tx)
            .await?;
        let inserted = sqlx::query(&format!(
            "INSERT INTO reference_images ({COLUMNS}, created_at_us) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14)"
        ))
        .bind(reference.id.to_string())
        .bind(reference.site.as_str())
        .bind(reference.run.as_str())
        .bind(as_i64(reference.index, "index")?)
        .bind(reference.pose.x)
        .bind(reference.pose.y)
        .bind(reference.pose.yaw)
        .bind(to_micros(reference.captured_at))
        .bind(i64::from(reference.width))
        .bind(i64::from(reference.height))
        .bind(reference.format.as_str())
        .bind(&reference.blob_key)
        .bind(reference.descriptor_key.as_deref())
        .bind(now)
        .execute(&mut *tx)
        .await;
        match inserted {
            Ok(_) => {}
            Err(e) if is_unique_violation(&e) => {
                return Err(Error::AlreadyExists(format!(
                    "reference with index {} in run {} of site {}",
                    reference.index, reference.run, reference.site
                )));
            }
            Err(e) => return Err(e.into()),
        }
        self.feed.commit_map_edit(tx, MapEdit::added(reference)).await
    }

    /// One reference of a site.
    pub async fn get_reference(&self, site: &SiteId, id: Uuid) -> Result<Option<Reference>> {
        let row = sqlx::query(&format!("SELECT {COLUMNS} FROM reference_images WHERE site_id = $1 AND id = $2"))
            .bind(site.as_str())
            .bind(id.to_string())
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(reference_from_row).transpose()
    }

    /// The references of a site with the given ids, in no particular order.
    pub async fn get_references(&self, site: &SiteId, ids: &[Uuid]) -> Result<Vec<Reference>> {
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        let placeholders: Vec<String> = (0..ids.len()).map(|i| format!("${}", i + 2)).collect();
        let sql = format!(
            "SELECT {COLUMNS} FROM reference_images WHERE site_id = $1 AND id IN ({})",
            placeholders.join(", ")
        );
        let mut query = sqlx::query(&sql).bind(site.as_str());
        for id in ids {
            query = query.bind(id.to_string());
        }
        let rows = query.fetch_all(&self.pool).await?;
        rows.iter().map(reference_from_row).collect()
    }

    /// A page of a site's references (optionally of one run), ordered by
    /// (run, index), starting after `after`.
    pub async fn list_references(
        &self,
        site: &SiteId,
        run: Option<&RunId>,
        after: Option<&(RunId, u64)>,
        limit: usize,
    ) -> Result<ReferencePage> {
        let (after_run, after_index) = match after {
            Some((run, index)) => (run.as_str().to_owned(), as_i64(*index, "page_token")?),
            None => (String::new(), -1),
        };
        let rows = sqlx::query(&format!(
            "SELECT {COLUMNS} FROM reference_images WHERE site_id = $1 AND ($2 = '' OR run_id = $2) \
             AND (run_id > $3 OR (run_id = $3 AND frame_index > $4)) ORDER BY run_id, frame_index LIMIT $5"
        ))
        .bind(site.as_str())
        .bind(run.map(RunId::as_str).unwrap_or_default())
        .bind(after_run)
        .bind(after_index)
        .bind(i64::try_from(limit + 1).unwrap_or(i64::MAX))
        .fetch_all(&self.pool)
        .await?;
        let mut references: Vec<Reference> = rows.iter().map(reference_from_row).collect::<Result<_>>()?;
        let next = if references.len() > limit {
            references.truncate(limit);
            references.last().map(|r| (r.run.clone(), r.index))
        } else {
            None
        };
        Ok(ReferencePage { references, next })
    }

    /// The runs of a site, ordered by id.
    pub async fn list_runs(&self, site: &SiteId) -> Result<Vec<Run>> {
        let rows = sqlx::query(
            "SELECT run_id, COUNT(*) AS n, MIN(frame_index) AS first_index, MAX(frame_index) AS last_index \
             FROM reference_images WHERE site_id = $1 GROUP BY run_id ORDER BY run_id",
        )
        .bind(site.as_str())
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                let run: String = row.try_get("run_id")?;
                Ok(Run {
                    site: site.clone(),
                    id: RunId::parse(&run).map_err(|e| corrupt("run id", e))?,
                    reference_count: column_u64(row, "n")?,
                    first_index: column_u64(row, "first_index")?,
                    last_index: column_u64(row, "last_index")?,
                })
            })
            .collect()
    }

    /// Deletes a run and its references in one transaction, and takes them out of every replica's pose
    /// index; returns how many references went, or [`Error::NotFound`] if the run does not exist.
    pub async fn delete_run(&self, site: &SiteId, run: &RunId) -> Result<u64> {
        let mut tx = self.pool.begin().await?;
        let deleted = sqlx::query("DELETE FROM reference_images WHERE site_id = $1 AND run_id = $2")
            .bind(site.as_str())
            .bind(run.as_str())
            .execute(&mut *tx)
            .await?
            .rows_affected();
        let runs = sqlx::query("DELETE FROM runs WHERE site_id = $1 AND run_id = $2")
            .bind(site.as_str())
            .bind(run.as_str())
            .execute(&mut *tx)
            .await?
            .rows_affected();
        if runs == 0 {
            return Err(Error::NotFound(format!("run {run} of site {site}")));
        }
        self.feed.commit_map_edit(tx, MapEdit::RunDeleted { site: site.clone(), run: run.clone() }).await?;
        Ok(deleted)
    }

    /// Whether any reference or detection points at the blob.
    pub async fn blob_is_referenced(&self, key: &str) -> Result<bool> {
        let row = sqlx::query(
            "SELECT 1 AS one FROM reference_images WHERE blob_key = $1 OR descriptor_key = $1 \
             UNION ALL SELECT 1 AS one FROM detections WHERE live_key = $1 OR mask_key = $1 OR probability_key = $1 \
             LIMIT 1",
        )
        .bind(key)
        .fetch_optional(&self.pool)
        .await?;
        Ok(row.is_some())
    }
}

/// Every site and every reference's place in the map, as the pose index loads them (at start and when it
/// may have missed edits).
pub(super) async fn map_snapshot(pool: &sqlx::AnyPool) -> Result<MapSnapshot> {
    let site_rows = sqlx::query("SELECT id FROM sites").fetch_all(pool).await?;
    let sites = site_rows
        .iter()
        .map(|row| SiteId::parse(&row.try_get::<String, _>("id")?).map_err(|e| corrupt("site id", e)))
        .collect::<Result<_>>()?;
    let rows =
        sqlx::query("SELECT id, site_id, run_id, frame_index, x, y, yaw FROM reference_images").fetch_all(pool).await?;
    let references = rows.iter().map(place_from_row).collect::<Result<_>>()?;
    Ok(MapSnapshot { sites, references })
}
