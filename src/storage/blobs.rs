//! Content-addressed blobs through `object_store` (a local directory by
//! default; the same trait serves S3-compatible stores for fleets).

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use bytes::Bytes;
use futures::TryStreamExt;
use object_store::local::LocalFileSystem;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, PutPayload};
use sha2::{Digest, Sha256};

const IMAGE_PREFIX: &str = "images";
const DESCRIPTOR_PREFIX: &str = "descriptors";

/// A content-addressed store of image bytes.
#[derive(Clone)]
pub struct BlobStore {
    store: Arc<dyn ObjectStore>,
}

impl BlobStore {
    /// Opens (creating if needed) a store in a local directory.
    pub fn open_local(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating blob directory {}", dir.display()))?;
        let store = LocalFileSystem::new_with_prefix(dir)
            .with_context(|| format!("opening blob directory {}", dir.display()))?;
        Ok(Self { store: Arc::new(store) })
    }

    /// The key that image bytes are stored under: `images/<2 hex>/<sha256 hex>`.
    pub fn image_key(bytes: &[u8]) -> String {
        content_key(IMAGE_PREFIX, bytes)
    }

    /// Stores image bytes (PNG or JPEG) under their content address and returns the key.
    pub async fn put_image(&self, bytes: Bytes) -> anyhow::Result<String> {
        self.put(content_key(IMAGE_PREFIX, &bytes), bytes).await
    }

    /// Stores an encoded descriptor grid under `descriptors/<2 hex>/<sha256 hex>` and returns the key.
    pub async fn put_descriptors(&self, bytes: Bytes) -> anyhow::Result<String> {
        self.put(content_key(DESCRIPTOR_PREFIX, &bytes), bytes).await
    }

    /// Writes atomically (the local store writes a temporary file and renames it).
    async fn put(&self, key: String, bytes: Bytes) -> anyhow::Result<String> {
        self.store
            .put(&ObjectPath::from(key.as_str()), PutPayload::from(bytes))
            .await
            .with_context(|| format!("writing blob {key}"))?;
        Ok(key)
    }

    /// Reads a blob.
    pub async fn get(&self, key: &str) -> anyhow::Result<Bytes> {
        let object = self.store.get(&ObjectPath::from(key)).await.with_context(|| format!("reading blob {key}"))?;
        Ok(object.bytes().await?)
    }

    /// Deletes a blob.
    pub async fn delete(&self, key: &str) -> anyhow::Result<()> {
        self.store.delete(&ObjectPath::from(key)).await.with_context(|| format!("deleting blob {key}"))
    }

    /// Keys of the blobs last written more than `age` ago.
    pub async fn older_than(&self, age: Duration) -> anyhow::Result<Vec<String>> {
        let cutoff = chrono::Utc::now() - chrono::Duration::from_std(age)?;
        let mut keys = Vec::new();
        for prefix in [IMAGE_PREFIX, DESCRIPTOR_PREFIX] {
            let objects: Vec<_> = self.store.list(Some(&ObjectPath::from(prefix))).try_collect().await?;
            keys.extend(
                objects.into_iter().filter(|meta| meta.last_modified < cutoff).map(|meta| meta.location.to_string()),
            );
        }
        Ok(keys)
    }
}

fn content_key(prefix: &str, bytes: &[u8]) -> String {
    let digest = hex::encode(Sha256::digest(bytes));
    format!("{prefix}/{}/{digest}", &digest[..2])
}
