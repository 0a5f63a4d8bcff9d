//! ONNX Runtime, loaded dynamically from the shared library of the
//! `onnxruntime` wheel (ort's `load-dynamic`), one environment per process.
//!
//! The library path comes from `inference.ort_dylib_path` or `ORT_DYLIB_PATH`;
//! a missing or wrong library fails the start with a message that says how to
//! get it, instead of a panic on the first inference.

mod runtime;

pub use runtime::{RuntimeInfo, init_runtime};
