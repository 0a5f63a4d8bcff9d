//! Persistence: metadata in SQL (SQLite or PostgreSQL through `sqlx`'s `Any`
//! driver, so one set of queries serves both engines) and images in a
//! content-addressed object store.
//!
//! Write order is what keeps the two consistent: a blob is written first, then
//! its row in one transaction. A crash in between leaves only an orphan blob,
//! which [`Storage::sweep_orphans`] removes later; never a row without a blob.

mod blobs;
pub(crate) mod database;
mod detections;
mod feeds;
mod map_feed;
mod references;
mod sites;

use std::time::Duration;

pub use blobs::BlobStore;
pub use database::Database;
pub use detections::{DetectionPage, DetectionQuery, DetectionScope, StoredAfter};
pub use feeds::FeedEvent;
pub use map_feed::{MapEdit, MapIndex, MapSnapshot};
pub use references::ReferencePage;

use crate::config::StorageConfig;

/// Database and blob store together.
#[derive(Clone)]
pub struct Storage {
    /// Metadata.
    pub db: Database,
    /// Images.
    pub blobs: BlobStore,
}

impl Storage {
    /// Connects, applies migrations and opens the blob store.
    pub async fn open(config: &StorageConfig) -> anyhow::Result<Self> {
        let db = Database::connect(&config.database_url, config.max_connections).await?;
        let blobs = BlobStore::open_local(&config.blob_dir)?;
        Ok(Self { db, blobs })
    }

    /// Removes blobs that no row references and that are older than `grace`
    /// (younger ones may belong to a registration still in flight). Returns
    /// how many were removed.
    pub async fn sweep_orphans(&self, grace: Duration) -> anyhow::Result<usize> {
        let mut removed = 0;
        for key in self.blobs.older_than(grace).await? {
            if !self.db.blob_is_referenced(&key).await? {
                self.blobs.delete(&key).await?;
                removed += 1;
            }
        }
        if removed > 0 {
            tracing::info!(removed, "swept orphan blobs");
        }
        Ok(removed)
    }
}
