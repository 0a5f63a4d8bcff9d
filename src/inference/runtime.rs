//! The process-wide ONNX Runtime environment.

use std::path::PathBuf;
use std::sync::OnceLock;

use crate::config::InferenceConfig;

/// What was loaded, for `/readyz` and logs.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct RuntimeInfo {
    /// Whether the environment is up.
    pub loaded: bool,
    /// The shared library in use.
    pub library: String,
    /// ONNX Runtime's build information string.
    pub build_info: String,
}

const HOW_TO_GET_IT: &str = "run `make deps` (it downloads the onnxruntime 1.31 wheel from PyPI into .deps/) \
     and point ORT_DYLIB_PATH or inference.ort_dylib_path (CHANGEDET__INFERENCE__ORT_DYLIB_PATH) at \
     .deps/onnxruntime-1.31.1/libonnxruntime.so.1.31.1";

/// The environment lives for the whole process; ort only keeps a weak
/// reference, so it is held here. Tests start many servers in one process:
/// all of them share it.
static RUNTIME: OnceLock<Result<(ort::environment::Environment, RuntimeInfo), String>> = OnceLock::new();

fn library_path(config: &InferenceConfig) -> Result<PathBuf, String> {
    let configured = config.ort_dylib_path.trim();
    let path = if configured.is_empty() {
        std::env::var("ORT_DYLIB_PATH").map_err(|_| {
            format!("ONNX Runtime shared library not configured: neither inference.ort_dylib_path nor ORT_DYLIB_PATH is set; {HOW_TO_GET_IT}")
        })?
    } else {
        configured.to_owned()
    };
    let path = PathBuf::from(path);
    if !path.is_file() {
        return Err(format!("ONNX Runtime shared library {} does not exist; {HOW_TO_GET_IT}", path.display()));
    }
    Ok(path)
}

/// The process-wide environment, once [`init_runtime`] has succeeded.
pub(super) fn environment() -> Option<&'static ort::environment::Environment> {
    RUNTIME.get().and_then(|loaded| loaded.as_ref().ok()).map(|(env, _)| env)
}

/// Loads the library and creates the environment (once per process).
pub fn init_runtime(config: &InferenceConfig) -> Result<RuntimeInfo, String> {
    let path = library_path(config)?;
    let loaded = RUNTIME.get_or_init(|| {
        let builder = ort::init_from(&path).map_err(|e| format!("loading ONNX Runtime: {e}; {HOW_TO_GET_IT}"))?;
        let environment = builder
            .with_name("changedet")
            .build()
            .map_err(|e| format!("creating the ONNX Runtime environment: {e}"))?;
        let info =
            RuntimeInfo { loaded: true, library: path.display().to_string(), build_info: ort::info().to_owned() };
        tracing::info!(library = %info.library, build = %info.build_info, "ONNX Runtime ready");
        Ok((environment, info))
    });
    loaded.as_ref().map(|(_, info)| info.clone()).map_err(Clone::clone)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn a_missing_library_is_refused_with_instructions() {
        let config =
            InferenceConfig { ort_dylib_path: "/nonexistent/libonnxruntime.so".into(), ..Config::defaults().inference };
        let err = library_path(&config).unwrap_err();
        assert!(err.contains("/nonexistent/libonnxruntime.so") && err.contains("make deps"), "{err}");
    }
}
