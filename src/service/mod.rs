//! The use cases of the reference map, shared by the HTTP and gRPC adapters.
//!
//! All validation lives here so that both protocols accept and refuse exactly
//! the same requests. Every method takes the [`Caller`]: authentication is a
//! later addition, and roles can then be checked here without touching every
//! handler.

mod admission;
mod batch;
mod changes;
mod detect;
mod grid_cache;
mod image_check;
mod pairing;
mod png;
mod references;
mod site_indexes;
mod sites;
mod watch;

use std::sync::Arc;

pub use admission::Admission;
pub use batch::{Batch, BatchOutcome, ItemOutcome, TimeLimit};
pub use changes::{ChangeFilter, ChangeImage};
pub use detect::{AttentionGrid, DetectInput, DetectOptions, DetectionOutcome};
pub use image_check::{CheckedImage, decode_image};
pub use pairing::{PairedReference, PairingOutcome, PairingOverrides};
pub use references::{NearbyReference, RegisterInput};
pub use watch::{ChangeWatch, SETTLE as WATCH_SETTLE, WatchFilter};

use crate::config::{AttentionConfig, LimitsConfig, StorageConfig};
use crate::error::{Error, Result};
use crate::index::PairingParams;
use crate::inference::{ModelInfo, Models, RuntimeInfo};
use crate::storage::Storage;
use crate::vision::attention::AttentionParams;
use grid_cache::GridCache;
use site_indexes::SiteIndexes;
use watch::Watches;

/// Who is calling. Today every caller is anonymous; API keys and roles come
/// with authentication.
#[derive(Debug, Clone)]
pub struct Caller {
    /// A name for logs and, later, for authorisation.
    pub identity: String,
}

impl Caller {
    /// The caller of an unauthenticated request.
    pub fn anonymous() -> Self {
        Self { identity: "anonymous".into() }
    }
}

/// The application's use cases. Cheap to clone.
#[derive(Clone)]
pub struct Service {
    inner: Arc<Inner>,
}

struct Inner {
    storage: Storage,
    /// Kept equal to the stored map by the storage, which holds it weakly.
    indexes: Arc<SiteIndexes>,
    limits: LimitsConfig,
    pairing: PairingParams,
    /// Stage 2's matching settings.
    attention: AttentionParams,
    /// Decoded reference descriptors of recent sequences.
    grids: GridCache,
    /// Bounds CPU-heavy work (decoding, vision, inference) and refuses what cannot start in time.
    cpu: Admission,
    runtime: RuntimeInfo,
    models: Arc<Models>,
    /// How long a batch registration may take (see [`batch`]).
    batch_time_limit: std::time::Duration,
    /// The open change watches.
    watches: Watches,
    /// This server's Prometheus metrics: the protocols record their calls, the service its detections.
    metrics: Arc<crate::telemetry::Metrics>,
}

/// What `/readyz` reports.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct Readiness {
    /// Whether every dependency answers.
    pub ready: bool,
    /// "ok" or the database error.
    pub database: String,
    /// The ONNX Runtime environment.
    pub onnxruntime: RuntimeInfo,
    /// The models loaded and checked at start.
    pub models: Vec<ModelInfo>,
}

/// What the configuration decides of the service's behaviour.
pub struct Settings {
    /// Input limits.
    pub limits: LimitsConfig,
    /// Pairing's defaults.
    pub pairing: PairingParams,
    /// Stage 2's settings.
    pub attention: AttentionConfig,
    /// How long a batch registration may take (see [`batch`]).
    pub batch_time_limit: std::time::Duration,
}

impl Service {
    /// Builds the service over opened storage, loading the pose index from SQL; the storage keeps it equal
    /// to the stored map from then on (with PostgreSQL, whichever replica edits it).
    pub async fn new(
        storage: Storage,
        settings: Settings,
        runtime: RuntimeInfo,
        models: Models,
        cpu: Admission,
    ) -> anyhow::Result<Self> {
        let Settings { limits, pairing, attention, batch_time_limit } = settings;
        let indexes = Arc::new(SiteIndexes::default());
        let served: Arc<dyn crate::storage::MapIndex> = indexes.clone();
        storage.db.serve_map_index(Arc::downgrade(&served)).await?;
        let models = Arc::new(models);
        let grids = GridCache::new(attention.reference_grid_cache);
        let attention = attention.params();
        let watches = Watches::new(limits.max_watches, cpu.retry_after_s());
        let inner = Inner {
            storage,
            indexes,
            limits,
            pairing,
            attention,
            grids,
            cpu,
            runtime,
            models,
            batch_time_limit,
            watches,
            metrics: Arc::new(crate::telemetry::Metrics::new()),
        };
        Ok(Self { inner: Arc::new(inner) })
    }

    /// This server's metrics, which the HTTP and gRPC layers record their calls in.
    pub fn metrics(&self) -> Arc<crate::telemetry::Metrics> {
        self.inner.metrics.clone()
    }

    /// The configured input limits.
    pub fn limits(&self) -> &LimitsConfig {
        &self.inner.limits
    }

    /// The storage the service writes to.
    pub fn storage(&self) -> &Storage {
        &self.inner.storage
    }

    /// Whether both models of the detection pipeline are loaded.
    pub fn models_loaded(&self) -> bool {
        self.inner.models.descriptor.is_some() && self.inner.models.detector.is_some()
    }

    /// Checks the dependencies: ready means the database answers and both models are loaded.
    pub async fn readiness(&self) -> Readiness {
        let database = match self.inner.storage.db.ping().await {
            Ok(()) => "ok".to_owned(),
            Err(e) => {
                // The cause names hosts and databases: the log's, not the (unauthenticated) answer's.
                tracing::warn!(error = %e, "readiness: database unavailable");
                "unavailable (the cause is in the server log)".to_owned()
            }
        };
        Readiness {
            ready: database == "ok" && self.inner.runtime.loaded && self.models_loaded(),
            database,
            onnxruntime: self.inner.runtime.clone(),
            models: self.inner.models.infos(),
        }
    }

    /// Runs CPU-heavy work on the blocking pool once admitted (see [`Admission`]).
    async fn run_cpu<T: Send + 'static>(&self, work: impl FnOnce() -> Result<T> + Send + 'static) -> Result<T> {
        self.run_cpu_within(None, work).await
    }

    /// [`Service::run_cpu`] whose wait for a worker also ends when `limit` passes; work once started runs
    /// to its end (its worker stays taken until then).
    async fn run_cpu_within<T: Send + 'static>(
        &self,
        limit: Option<&TimeLimit>,
        work: impl FnOnce() -> Result<T> + Send + 'static,
    ) -> Result<T> {
        let _permit = TimeLimit::maybe(limit, self.inner.cpu.admit()).await?;
        tokio::task::spawn_blocking(work).await.map_err(Error::internal)?
    }

    /// Removes unreferenced blobs older than the grace period.
    pub async fn sweep(&self, config: &StorageConfig) -> anyhow::Result<usize> {
        self.inner.storage.sweep_orphans(std::time::Duration::from_secs(config.orphan_grace_s)).await
    }
}
