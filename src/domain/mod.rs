//! Domain types: sites, runs, references, poses and detections.
//!
//! Plain data with its validation rules and nothing else: no I/O, no async, no
//! transport or database types, so that the HTTP and gRPC adapters, storage and
//! the pose index all speak the same language and validate input the same way.

mod camera;
mod detection;
mod ids;
mod pose;
mod reference;

pub use camera::{
    Camera, MAX_CAMERA_HEIGHT_M, MAX_CAMERA_PITCH_RAD, MAX_CAMERA_SIDE_PX, MAX_FOCAL_PER_SIDE, MIN_CAMERA_HEIGHT_M,
    MIN_FOCAL_PER_SIDE,
};
pub use detection::{Detection, ModelVersion, PairedFrame, StageSwitches, StageTiming};
pub use ids::{RunId, SiteId};
pub use pose::{MAX_COORDINATE_M, Pose, angle_difference, normalize_yaw};
pub use reference::{ImageFormat, NewReference, Reference, ReferenceId, Run, Site};

/// `t` at the precision the databases keep, microseconds (`created_at_us`, `captured_at_us`): every time
/// the service takes in or stamps goes through it, so that what a create answers is what a read returns.
pub fn stored_precision(t: chrono::DateTime<chrono::Utc>) -> chrono::DateTime<chrono::Utc> {
    chrono::DateTime::from_timestamp_micros(t.timestamp_micros()).unwrap_or(t)
}

/// The current time at [`stored_precision`].
pub fn now() -> chrono::DateTime<chrono::Utc> {
    stored_precision(chrono::Utc::now())
}

/// A rule that input broke, with the offending field named.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct Invalid {
    /// The field (or dotted path) that is wrong, as the caller spelled it.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

impl Invalid {
    /// A violation of `field`.
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self { field: field.into(), message: message.into() }
    }
}
