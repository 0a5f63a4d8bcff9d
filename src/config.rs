//! Typed configuration: embedded defaults, then an optional TOML file, then
//! `CHANGEDET__SECTION__KEY` environment variables.
//!
//! The embedded `config/default.toml` lists every key, so it doubles as the
//! schema: a file or environment variable naming a key it lacks is refused,
//! and an environment value is parsed as the type of its default. Every error
//! names the key, so a typo fails at start instead of being silently ignored.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::{Table, Value};

use crate::index::PairingParams;
use crate::vision::attention::AttentionParams;

const DEFAULTS: &str = include_str!("../config/default.toml");
const ENV_PREFIX: &str = "CHANGEDET__";

/// The whole configuration.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Listeners and request handling.
    pub server: ServerConfig,
    /// Database and blob store.
    pub storage: StorageConfig,
    /// Input size limits.
    pub limits: LimitsConfig,
    /// Pairing defaults (overridable per request).
    pub pairing: PairingParams,
    /// Stage 2's matching.
    pub attention: AttentionConfig,
    /// ONNX Runtime.
    pub inference: InferenceConfig,
    /// Logging.
    pub log: LogConfig,
}

/// `[server]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServerConfig {
    /// HTTP listen address.
    pub http_addr: SocketAddr,
    /// gRPC listen address.
    pub grpc_addr: SocketAddr,
    /// Per-request time limit, seconds.
    pub request_timeout_s: u64,
    /// Grace period for in-flight requests at shutdown, seconds.
    pub shutdown_grace_s: u64,
    /// Allow a non-loopback listener although there is no authentication.
    pub allow_remote_without_auth: bool,
    /// Concurrent CPU-heavy tasks (decode, vision, inference); 0 = one per core.
    pub cpu_workers: usize,
    /// Longest a request waits for a CPU worker before it is refused as overloaded, milliseconds.
    pub admission_wait_ms: u64,
    /// The `Retry-After` of the refusals that a later retry can pass (overload, every watch open, a paired
    /// reference deleted meanwhile), seconds.
    pub retry_after_s: u64,
}

impl ServerConfig {
    /// The CPU workers: `cpu_workers`, or one per core when it is 0.
    pub fn cpu_worker_count(&self) -> usize {
        match self.cpu_workers {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        }
    }
}

/// `[storage]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StorageConfig {
    /// `sqlite://...` or `postgres://...`.
    pub database_url: String,
    /// Root of the local blob store.
    pub blob_dir: PathBuf,
    /// Database pool size.
    pub max_connections: u32,
    /// Sweeper period, seconds.
    pub sweep_interval_s: u64,
    /// Minimum age of a blob before the sweeper may remove it, seconds.
    pub orphan_grace_s: u64,
}

/// `[limits]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// Largest encoded image, bytes.
    pub max_image_bytes: usize,
    /// Largest width, pixels.
    pub max_image_width: u32,
    /// Largest height, pixels.
    pub max_image_height: u32,
    /// Largest width × height.
    pub max_image_pixels: u64,
    /// Most items in one batch.
    pub max_batch_items: usize,
    /// Largest HTTP batch body, bytes.
    pub max_batch_bytes: usize,
    /// Most frames in one gRPC detection stream.
    pub max_stream_frames: u64,
    /// Most change watches (SSE and gRPC together) open at once.
    pub max_watches: usize,
}

/// Most ORT sessions per model.
pub const MAX_SESSIONS_PER_MODEL: usize = 16;

/// Most CPU workers (`server.cpu_workers`); each is a blocking thread doing a whole detection.
pub const MAX_CPU_WORKERS: usize = 256;

/// Most change watches (`limits.max_watches`); each is a task and a subscription, not a connection.
pub const MAX_WATCHES: usize = 100_000;

/// Most database connections of the pool.
pub const MAX_DB_CONNECTIONS: u64 = 1000;

/// A day and a year, seconds: the upper bounds of the time settings.
const DAY_S: u64 = 24 * 3600;
const YEAR_S: u64 = 365 * DAY_S;

/// `[inference]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InferenceConfig {
    /// Path of the ONNX Runtime shared library; empty means `ORT_DYLIB_PATH`.
    pub ort_dylib_path: String,
    /// The patch-descriptor model; empty: none (detection unavailable, references stored without descriptors).
    pub descriptor_model: String,
    /// The change-detector model; empty: none (detection unavailable).
    pub detector_model: String,
    /// A learned aligner that replaces stage 1's DIS flow and uncertainty; empty: none (DIS).
    pub aligner_model: String,
    /// ORT sessions per model, created at start: how many requests run a model at once.
    pub sessions_per_model: usize,
    /// Threads each session uses for one run; 0: ONNX Runtime's default (one per core).
    pub intra_threads: usize,
}

/// `[log]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogConfig {
    /// tracing-subscriber filter directives.
    pub filter: String,
    /// `text` or `json`.
    pub format: LogFormat,
}

/// `[attention]`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AttentionConfig {
    /// Window radius (cells) of the search in the sequence's other references; 0 = every pair.
    pub search_radius_cells: usize,
    /// RANSAC's most samples for the references searched in a window.
    pub window_ransac_samples: usize,
    /// Decoded reference descriptor grids kept in memory between detections; 0 = none.
    pub reference_grid_cache: usize,
}

/// Largest `attention.search_radius_cells`: beyond it the window covers any grid a model here produces.
pub const MAX_SEARCH_RADIUS_CELLS: usize = 64;

/// Largest `attention.window_ransac_samples`: RANSAC's own default budget is 2000 samples.
pub const MAX_WINDOW_RANSAC_SAMPLES: usize = 2000;

/// Largest `attention.reference_grid_cache`: 4096 grids of the shipped model hold 2.5 GB.
pub const MAX_REFERENCE_GRID_CACHE: usize = 4096;

impl AttentionConfig {
    /// Stage 2's settings with this search window and RANSAC budget.
    pub fn params(&self) -> AttentionParams {
        let search_radius_cells = (self.search_radius_cells > 0).then_some(self.search_radius_cells);
        AttentionParams {
            search_radius_cells,
            window_ransac_samples: self.window_ransac_samples,
            ..AttentionParams::default()
        }
    }
}

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line.
    Json,
}

/// A configuration that cannot be used, with the key at fault.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read or is not TOML.
    #[error("config file {path}: {message}")]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A key is unknown, mistyped or out of range.
    #[error("config key `{key}`{source_hint}: {message}")]
    Key {
        /// Dotted key, e.g. `limits.max_image_bytes`.
        key: String,
        /// Where the value came from, e.g. " (from CHANGEDET__LIMITS__MAX_IMAGE_BYTES)".
        source_hint: String,
        /// What is wrong.
        message: String,
    },
}

fn key_error(key: impl Into<String>, message: impl Into<String>) -> ConfigError {
    ConfigError::Key { key: key.into(), source_hint: String::new(), message: message.into() }
}

impl Config {
    /// Defaults, overridden by `file` (if any) and by the process environment.
    pub fn load(file: Option<&Path>) -> Result<Self, ConfigError> {
        Self::load_from(file, std::env::vars())
    }

    /// Like [`Config::load`] with an explicit environment (for tests).
    pub fn load_from(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, ConfigError> {
        let mut table: Table = DEFAULTS.parse().expect("embedded defaults are valid TOML");
        if let Some(path) = file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| ConfigError::File { path: path.to_owned(), message: e.to_string() })?;
            let overrides: Table = text.parse().map_err(|e: toml::de::Error| ConfigError::File {
                path: path.to_owned(),
                message: e.message().to_owned(),
            })?;
            merge_file(&mut table, overrides)?;
        }
        let mut env: Vec<(String, String)> = env.into_iter().filter(|(k, _)| k.starts_with(ENV_PREFIX)).collect();
        env.sort();
        for (name, raw) in env {
            apply_env(&mut table, &name, &raw)?;
        }
        let config: Config = serde_path_to_error::deserialize(Value::Table(table))
            .map_err(|e| key_error(e.path().to_string(), e.inner().to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// The embedded defaults alone.
    pub fn defaults() -> Self {
        Self::load_from(None, std::iter::empty()).expect("embedded defaults are valid")
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let limits = &self.limits;
        let positive = [
            ("limits.max_image_bytes", limits.max_image_bytes as u64),
            ("limits.max_image_width", u64::from(limits.max_image_width)),
            ("limits.max_image_height", u64::from(limits.max_image_height)),
            ("limits.max_image_pixels", limits.max_image_pixels),
            ("limits.max_batch_items", limits.max_batch_items as u64),
            ("limits.max_batch_bytes", limits.max_batch_bytes as u64),
            ("limits.max_stream_frames", limits.max_stream_frames),
            ("limits.max_watches", limits.max_watches as u64),
            ("storage.max_connections", u64::from(self.storage.max_connections)),
            ("storage.sweep_interval_s", self.storage.sweep_interval_s),
            ("server.request_timeout_s", self.server.request_timeout_s),
            ("server.retry_after_s", self.server.retry_after_s),
            ("inference.sessions_per_model", self.inference.sessions_per_model as u64),
        ];
        if let Some((key, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(key_error(*key, "must be greater than 0"));
        }
        // Upper bounds that keep each value's arithmetic and allocations sane (a pool of 4·10⁹ connections
        // aborted the start; a grace of 2⁶³ s overflowed the sweeper's clock on every tick).
        let at_most = [
            ("storage.max_connections", u64::from(self.storage.max_connections), MAX_DB_CONNECTIONS),
            ("server.request_timeout_s", self.server.request_timeout_s, DAY_S),
            ("server.shutdown_grace_s", self.server.shutdown_grace_s, DAY_S),
            ("server.retry_after_s", self.server.retry_after_s, DAY_S),
            ("storage.sweep_interval_s", self.storage.sweep_interval_s, YEAR_S),
            ("storage.orphan_grace_s", self.storage.orphan_grace_s, YEAR_S),
            ("inference.intra_threads", self.inference.intra_threads as u64, MAX_CPU_WORKERS as u64),
            ("server.cpu_workers", self.server.cpu_workers as u64, MAX_CPU_WORKERS as u64),
            ("limits.max_watches", limits.max_watches as u64, MAX_WATCHES as u64),
        ];
        if let Some((key, _, max)) = at_most.iter().find(|(_, v, max)| v > max) {
            return Err(key_error(*key, format!("must be at most {max}")));
        }
        if self.storage.orphan_grace_s < self.server.request_timeout_s {
            return Err(key_error(
                "storage.orphan_grace_s",
                format!(
                    "must be at least server.request_timeout_s ({} s): a younger blob may belong to a registration still in flight",
                    self.server.request_timeout_s
                ),
            ));
        }
        if let Err(e) = tracing_subscriber::EnvFilter::try_new(&self.log.filter) {
            return Err(key_error("log.filter", format!("is not a tracing filter: {e}")));
        }
        if self.attention.search_radius_cells > MAX_SEARCH_RADIUS_CELLS {
            return Err(key_error(
                "attention.search_radius_cells",
                format!("must be at most {MAX_SEARCH_RADIUS_CELLS} (0 searches every pair)"),
            ));
        }
        if !(1..=MAX_WINDOW_RANSAC_SAMPLES).contains(&self.attention.window_ransac_samples) {
            return Err(key_error(
                "attention.window_ransac_samples",
                format!("must be between 1 and {MAX_WINDOW_RANSAC_SAMPLES}"),
            ));
        }
        if self.attention.reference_grid_cache > MAX_REFERENCE_GRID_CACHE {
            return Err(key_error(
                "attention.reference_grid_cache",
                format!("must be at most {MAX_REFERENCE_GRID_CACHE} (each grid of the shipped model holds 0.6 MB)"),
            ));
        }
        if self.inference.sessions_per_model > MAX_SESSIONS_PER_MODEL {
            return Err(key_error(
                "inference.sessions_per_model",
                format!("must be at most {MAX_SESSIONS_PER_MODEL} (each session holds its own copy of the model)"),
            ));
        }
        if self.server.admission_wait_ms >= self.server.request_timeout_s * 1000 {
            return Err(key_error(
                "server.admission_wait_ms",
                format!(
                    "must be shorter than server.request_timeout_s ({} s), or the timeout answers first",
                    self.server.request_timeout_s
                ),
            ));
        }
        if limits.max_image_bytes > 1 << 30 {
            return Err(key_error("limits.max_image_bytes", "must be at most 1 GiB"));
        }
        if limits.max_batch_bytes < limits.max_image_bytes {
            return Err(key_error("limits.max_batch_bytes", "must be at least limits.max_image_bytes"));
        }
        let url = &self.storage.database_url;
        if !(url.starts_with("sqlite:") || url.starts_with("postgres://") || url.starts_with("postgresql://")) {
            return Err(key_error("storage.database_url", "must start with sqlite:, postgres:// or postgresql://"));
        }
        self.pairing.validate("pairing.").map_err(|e| key_error(e.field, e.message))?;
        if !self.server.allow_remote_without_auth {
            for (key, addr) in
                [("server.http_addr", self.server.http_addr), ("server.grpc_addr", self.server.grpc_addr)]
            {
                if !addr.ip().is_loopback() {
                    return Err(key_error(
                        key,
                        format!(
                            "{addr} is not a loopback address and there is no authentication yet; set server.allow_remote_without_auth = true to accept that"
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

fn merge_file(base: &mut Table, overrides: Table) -> Result<(), ConfigError> {
    for (section, value) in overrides {
        let Some(Value::Table(base_section)) = base.get_mut(&section) else {
            return Err(key_error(section, "unknown section"));
        };
        let Value::Table(entries) = value else {
            return Err(key_error(section, "must be a table"));
        };
        for (key, value) in entries {
            let dotted = format!("{section}.{key}");
            let Some(default) = base_section.get(&key) else {
                return Err(key_error(dotted, "unknown key"));
            };
            let value = match (default, value) {
                (Value::Float(_), Value::Integer(i)) => Value::Float(i as f64),
                (d, v) if d.same_type(&v) => v,
                (d, v) => {
                    return Err(key_error(dotted, format!("expected {}, got {}", d.type_str(), v.type_str())));
                }
            };
            base_section.insert(key, value);
        }
    }
    Ok(())
}

fn apply_env(base: &mut Table, name: &str, raw: &str) -> Result<(), ConfigError> {
    let hint = format!(" (from {name})");
    let fail = |key: String, message: String| ConfigError::Key { key, source_hint: hint.clone(), message };
    let rest = &name[ENV_PREFIX.len()..];
    let Some((section, key)) = rest.split_once("__") else {
        return Err(fail(rest.to_lowercase(), "expected CHANGEDET__SECTION__KEY".into()));
    };
    let (section, key) = (section.to_lowercase(), key.to_lowercase());
    let dotted = format!("{section}.{key}");
    let Some(default) = base.get(&section).and_then(|s| s.get(&key)) else {
        return Err(fail(dotted, "unknown key".into()));
    };
    let value = match default {
        Value::String(_) => Value::String(raw.to_owned()),
        Value::Integer(_) => Value::Integer(
            raw.trim().parse().map_err(|_| fail(dotted.clone(), format!("expected an integer, got {raw:?}")))?,
        ),
        Value::Float(_) => Value::Float(
            raw.trim().parse().map_err(|_| fail(dotted.clone(), format!("expected a number, got {raw:?}")))?,
        ),
        Value::Boolean(_) => Value::Boolean(
            raw.trim().parse().map_err(|_| fail(dotted.clone(), format!("expected true or false, got {raw:?}")))?,
        ),
        other => return Err(fail(dotted, format!("cannot be set from the environment ({})", other.type_str()))),
    };
    if let Some(Value::Table(section)) = base.get_mut(&section) {
        section.insert(key, value);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    #[test]
    fn defaults_load_and_match_the_documented_values() {
        let c = Config::defaults();
        assert_eq!(c.server.http_addr.port(), 8080);
        assert_eq!(c.server.grpc_addr.port(), 50051);
        assert_eq!(c.pairing, PairingParams::default());
        assert_eq!(c.storage.database_url, "sqlite://data/changedet.db");
    }

    #[test]
    fn file_then_environment_override_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "[pairing]\nmax_distance_m = 2\nsequence_half_length = 5\n").unwrap();
        let c =
            Config::load_from(Some(&path), env(&[("CHANGEDET__PAIRING__SEQUENCE_HALF_LENGTH", "3"), ("OTHER", "x")]))
                .unwrap();
        assert_eq!(c.pairing.max_distance_m, 2.0);
        assert_eq!(c.pairing.sequence_half_length, 3);
    }

    #[test]
    fn errors_name_the_key() {
        let err = Config::load_from(None, env(&[("CHANGEDET__LIMITS__MAX_IMAGE_BYTES", "lots")])).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("limits.max_image_bytes") && text.contains("CHANGEDET__LIMITS__MAX_IMAGE_BYTES"),
            "{text}"
        );
        let err = Config::load_from(None, env(&[("CHANGEDET__PAIRING__MAX_YAW", "1")])).unwrap_err();
        assert!(err.to_string().contains("pairing.max_yaw"), "{err}");
        let err = Config::load_from(None, env(&[("CHANGEDET__SERVER__HTTP_ADDR", "nowhere")])).unwrap_err();
        assert!(err.to_string().contains("server.http_addr"), "{err}");
        let err = Config::load_from(None, env(&[("CHANGEDET__PAIRING__MAX_YAW_DEG", "400")])).unwrap_err();
        assert!(err.to_string().contains("pairing.max_yaw_deg"), "{err}");
    }

    #[test]
    fn file_with_unknown_key_or_wrong_type_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "[limits]\nmax_image_byte = 1\n").unwrap();
        assert!(Config::load_from(Some(&path), env(&[])).unwrap_err().to_string().contains("limits.max_image_byte"));
        std::fs::write(&path, "[limits]\nmax_image_bytes = \"big\"\n").unwrap();
        assert!(Config::load_from(Some(&path), env(&[])).unwrap_err().to_string().contains("expected integer"));
    }

    #[test]
    fn admission_limits_are_checked_against_each_other() {
        let c = Config::defaults();
        assert_eq!((c.server.cpu_workers, c.server.admission_wait_ms, c.server.retry_after_s), (0, 10000, 1));
        assert!(c.server.cpu_worker_count() >= 1);
        let err = Config::load_from(None, env(&[("CHANGEDET__SERVER__ADMISSION_WAIT_MS", "30000")])).unwrap_err();
        assert!(err.to_string().contains("server.admission_wait_ms") && err.to_string().contains("shorter"), "{err}");
        let err = Config::load_from(None, env(&[("CHANGEDET__SERVER__RETRY_AFTER_S", "0")])).unwrap_err();
        assert!(err.to_string().contains("server.retry_after_s"), "{err}");
        let err = Config::load_from(None, env(&[("CHANGEDET__SERVER__CPU_WORKERS", "1000")])).unwrap_err();
        assert!(err.to_string().contains("server.cpu_workers"), "{err}");
        let c = Config::load_from(None, env(&[("CHANGEDET__SERVER__CPU_WORKERS", "3")])).unwrap();
        assert_eq!(c.server.cpu_worker_count(), 3);
    }

    #[test]
    fn values_too_large_for_their_arithmetic_are_refused_with_their_key() {
        for (variable, value, key, words) in [
            ("CHANGEDET__STORAGE__MAX_CONNECTIONS", "4000000000", "storage.max_connections", "at most 1000"),
            ("CHANGEDET__SERVER__REQUEST_TIMEOUT_S", "18446744073709552", "server.request_timeout_s", "at most 86400"),
            ("CHANGEDET__STORAGE__ORPHAN_GRACE_S", "9223372036854775807", "storage.orphan_grace_s", "at most"),
            ("CHANGEDET__STORAGE__ORPHAN_GRACE_S", "0", "storage.orphan_grace_s", "at least server.request_timeout_s"),
            ("CHANGEDET__INFERENCE__INTRA_THREADS", "100000000000", "inference.intra_threads", "at most 256"),
            ("CHANGEDET__LOG__FILTER", "foo=[[bad", "log.filter", "is not a tracing filter"),
        ] {
            let err = Config::load_from(None, env(&[(variable, value)])).unwrap_err().to_string();
            assert!(err.contains(&format!("`{key}`")) && err.contains(words), "{variable}={value}: {err}");
        }
        let c = Config::load_from(None, env(&[("CHANGEDET__STORAGE__ORPHAN_GRACE_S", "30")])).unwrap();
        assert_eq!(c.storage.orphan_grace_s, 30);
    }

    #[test]
    fn the_attention_search_window_is_configured_and_bounded() {
        let default = Config::defaults().attention.params();
        assert_eq!(default, AttentionParams::default());
        assert_eq!(default.search_radius_cells, Some(4));
        let every_pair = Config::load_from(None, env(&[("CHANGEDET__ATTENTION__SEARCH_RADIUS_CELLS", "0")])).unwrap();
        assert_eq!(every_pair.attention.params().search_radius_cells, None);
        let wide = Config::load_from(None, env(&[("CHANGEDET__ATTENTION__SEARCH_RADIUS_CELLS", "64")])).unwrap();
        assert_eq!(wide.attention.params().search_radius_cells, Some(64));
        let err = Config::load_from(None, env(&[("CHANGEDET__ATTENTION__SEARCH_RADIUS_CELLS", "65")])).unwrap_err();
        assert!(err.to_string().contains("attention.search_radius_cells") && err.to_string().contains("64"), "{err}");
    }

    #[test]
    fn the_window_ransac_budget_is_configured_and_bounded() {
        assert_eq!(Config::defaults().attention.params().window_ransac_samples, 300);
        let set = |v: &str| Config::load_from(None, env(&[("CHANGEDET__ATTENTION__WINDOW_RANSAC_SAMPLES", v)]));
        assert_eq!(set("2000").unwrap().attention.params().window_ransac_samples, 2000);
        assert_eq!(set("1").unwrap().attention.params().window_ransac_samples, 1);
        for bad in ["0", "2001"] {
            let err = set(bad).unwrap_err().to_string();
            assert!(err.contains("attention.window_ransac_samples") && err.contains("2000"), "{bad}: {err}");
        }
    }

    #[test]
    fn the_reference_grid_cache_is_configured_and_bounded() {
        assert_eq!(Config::defaults().attention.reference_grid_cache, 128);
        let off = Config::load_from(None, env(&[("CHANGEDET__ATTENTION__REFERENCE_GRID_CACHE", "0")])).unwrap();
        assert_eq!(off.attention.reference_grid_cache, 0);
        let err = Config::load_from(None, env(&[("CHANGEDET__ATTENTION__REFERENCE_GRID_CACHE", "4097")])).unwrap_err();
        assert!(
            err.to_string().contains("attention.reference_grid_cache") && err.to_string().contains("4096"),
            "{err}"
        );
    }

    #[test]
    fn remote_listener_needs_an_explicit_opt_in() {
        let e = env(&[("CHANGEDET__SERVER__HTTP_ADDR", "0.0.0.0:8080")]);
        assert!(Config::load_from(None, e.clone()).unwrap_err().to_string().contains("server.http_addr"));
        let mut ok = e;
        ok.push(("CHANGEDET__SERVER__ALLOW_REMOTE_WITHOUT_AUTH".into(), "true".into()));
        assert!(Config::load_from(None, ok).is_ok());
    }
}
