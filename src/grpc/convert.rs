//! Conversions between protocol messages and domain or service types.

use super::pb;
use crate::domain::{Camera, Invalid, Reference, Run, Site};
use crate::error::Error;
use crate::service::{ItemOutcome, PairedReference, PairingOverrides, RegisterInput};

impl From<Error> for tonic::Status {
    fn from(e: Error) -> Self {
        let mut status = tonic::Status::new(e.grpc_code(), e.public_message());
        if let Some(seconds) = e.retry_after_s() {
            status.metadata_mut().insert("retry-after", seconds.into());
        }
        status
    }
}

pub fn site(s: Site) -> pb::Site {
    pb::Site {
        id: s.id.to_string(),
        name: s.name,
        created_at: s.created_at.to_rfc3339(),
        reference_count: s.reference_count,
        camera: s.camera.map(camera_message),
    }
}

pub fn camera_message(c: Camera) -> pb::Camera {
    pb::Camera {
        width: Some(c.width),
        height: Some(c.height),
        fx: Some(c.fx),
        fy: Some(c.fy),
        cx: Some(c.cx),
        cy: Some(c.cy),
        height_m: Some(c.height_m),
        pitch_rad: Some(c.pitch_rad),
    }
}

/// A camera as the client sent it, every field present; [`crate::service::Service::create_site`] checks
/// the values.
pub fn camera(c: pb::Camera) -> Result<Camera, Invalid> {
    fn required<T>(value: Option<T>, field: &str) -> Result<T, Invalid> {
        value.ok_or_else(|| Invalid::new(format!("camera.{field}"), "is required"))
    }
    Ok(Camera {
        width: required(c.width, "width")?,
        height: required(c.height, "height")?,
        fx: required(c.fx, "fx")?,
        fy: required(c.fy, "fy")?,
        cx: required(c.cx, "cx")?,
        cy: required(c.cy, "cy")?,
        height_m: required(c.height_m, "height_m")?,
        pitch_rad: required(c.pitch_rad, "pitch_rad")?,
    })
}

pub fn reference(r: Reference) -> pb::Reference {
    pb::Reference {
        id: r.id.to_string(),
        site_id: r.site.to_string(),
        run_id: r.run.to_string(),
        index: r.index,
        pose: Some(pb::Pose { x: r.pose.x, y: r.pose.y, yaw: r.pose.yaw }),
        captured_at: r.captured_at.to_rfc3339(),
        width: r.width,
        height: r.height,
        format: r.format.as_str().to_owned(),
        blob_key: r.blob_key,
    }
}

pub fn run(r: Run) -> pb::Run {
    pb::Run {
        site_id: r.site.to_string(),
        run_id: r.id.to_string(),
        reference_count: r.reference_count,
        first_index: r.first_index,
        last_index: r.last_index,
    }
}

pub fn pose(p: Option<pb::Pose>) -> Option<(f64, f64, f64)> {
    p.map(|p| (p.x, p.y, p.yaw))
}

pub fn register_input(m: pb::RegisterReferenceRequest) -> RegisterInput {
    RegisterInput {
        run_id: m.run_id,
        index: m.index,
        pose: pose(m.pose),
        captured_at: m.captured_at,
        image: m.image.into(),
    }
}

pub fn paired(p: PairedReference) -> pb::PairedReference {
    pb::PairedReference {
        reference: Some(reference(p.reference)),
        distance_m: p.distance_m,
        yaw_difference_deg: p.yaw_difference_deg,
    }
}

pub fn item_result(o: ItemOutcome) -> pb::ItemResult {
    let outcome = match o.result {
        Ok(r) => pb::item_result::Outcome::Reference(reference(r)),
        Err(e) => pb::item_result::Outcome::Error(item_error(&e)),
    };
    pb::ItemResult { position: o.position, outcome: Some(outcome) }
}

pub fn pairing_overrides(options: Option<pb::PairingOptions>) -> PairingOverrides {
    let o = options.unwrap_or_default();
    PairingOverrides {
        max_yaw_deg: o.max_yaw_deg,
        max_distance_m: o.max_distance_m,
        max_yaw_gate_deg: o.max_yaw_gate_deg,
        sequence_half_length: o.sequence_half_length,
    }
}

pub fn item_error(e: &Error) -> pb::ItemError {
    pb::ItemError { code: e.code().to_owned(), message: e.public_message() }
}
