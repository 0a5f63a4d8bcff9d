//! The gRPC adapter (tonic): `changedet.v1.ReferenceMap` and `changedet.v1.ChangeDetection` over the
//! same use cases as HTTP, plus `grpc.health.v1` and reflection (v1 and
//! v1alpha, so `grpcurl` works without the proto files).

pub(crate) mod convert;
mod detection;
mod metrics;
mod reference_map;

use tonic::service::Routes;

use crate::service::Service;

/// The generated protocol types.
pub mod pb {
    #![allow(missing_docs, clippy::all, clippy::pedantic)]
    tonic::include_proto!("changedet.v1");

    /// The encoded file descriptor set, for reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("changedet_descriptor");
}

pub use detection::ChangeDetectionApi;
pub use metrics::MetricsLayer;
pub use reference_map::ReferenceMapApi;

/// Room for the other fields of a registration message around its image.
const MESSAGE_OVERHEAD: usize = 64 * 1024;

/// The largest message either service decodes: an image at its limit and the fields around it.
fn message_limit(service: &Service) -> usize {
    service.limits().max_image_bytes + MESSAGE_OVERHEAD
}

/// Every gRPC service of the server, and the health reporter to flip when
/// readiness changes.
pub async fn routes(service: Service) -> anyhow::Result<(Routes, tonic_health::server::HealthReporter)> {
    let limit = message_limit(&service);
    let api = pb::reference_map_server::ReferenceMapServer::new(ReferenceMapApi::new(service.clone()))
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    let detection = pb::change_detection_server::ChangeDetectionServer::new(ChangeDetectionApi::new(service.clone()))
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    let (reporter, health) = tonic_health::server::health_reporter();
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let routes = Routes::new(api)
        .add_service(detection)
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha);
    Ok((routes, reporter))
}

/// Reports health as `/readyz` judges readiness: the reference map serves while the database answers;
/// detection (and the server as a whole, "") only while it does and both models are loaded.
pub async fn set_serving(reporter: &tonic_health::server::HealthReporter, database_ok: bool, models_loaded: bool) {
    use tonic_health::ServingStatus::{NotServing, Serving};
    let reference_map = if database_ok { Serving } else { NotServing };
    reporter
        .set_service_status(
            <pb::reference_map_server::ReferenceMapServer<ReferenceMapApi> as tonic::server::NamedService>::NAME,
            reference_map,
        )
        .await;
    let detection = if database_ok && models_loaded { Serving } else { NotServing };
    reporter
        .set_service_status(
            <pb::change_detection_server::ChangeDetectionServer<ChangeDetectionApi> as tonic::server::NamedService>::NAME,
            detection,
        )
        .await;
    reporter.set_service_status("", detection).await;
}
