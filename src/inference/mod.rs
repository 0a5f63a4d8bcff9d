//! ONNX Runtime and the models it runs (DESIGN §3).
//!
//! The runtime is loaded dynamically from the shared library of the
//! `onnxruntime` wheel (ort's `load-dynamic`), one environment per process;
//! the library path comes from `inference.ort_dylib_path` or `ORT_DYLIB_PATH`,
//! and a missing or wrong library fails the start with a message that says how
//! to get it, instead of a panic on the first inference. Each configured model
//! is checked against its contract at load and served from a fixed pool of
//! sessions.

mod contract;
mod models;
mod pool;
mod runtime;

pub use contract::{CONTRACT_VERSION, DEFAULT_THRESHOLD, ModelKind, Scoring};
pub use models::{Aligner, ChangeDetector, ModelInfo, Models, PatchDescriptor};
pub use runtime::{RuntimeInfo, init_runtime};

/// What the unit tests that run real models share.
#[cfg(test)]
pub(crate) mod testing {
    use crate::config::{Config, InferenceConfig};

    /// The contract fixture of `training/changedet_training/fixtures.py` (`make fixtures`): a 320×240
    /// aligner whose flow is (4, −2) px everywhere and whose uncertainty is 4 · |live − reference|.
    pub const ALIGNER_FIXTURE: &str = "tests/fixtures/aligner_constant_shift.onnx";

    /// The embedded default `[inference]` (the shipped models) with ONNX Runtime initialised.
    pub fn inference_config() -> InferenceConfig {
        let config = Config::defaults().inference;
        super::init_runtime(&config).expect("ONNX Runtime (run through `make test`, which sets ORT_DYLIB_PATH)");
        config
    }
}
