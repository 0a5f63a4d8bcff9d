//! The HTTP adapter (axum): routes onto the service's use cases, body limits,
//! metrics, the request time limit and the OpenAPI document.

mod caching;
mod detection_dto;
mod dto;
mod error;
mod handlers;
mod multipart;
mod ops;
mod watch;

use std::sync::Arc;
use std::time::Duration;

use axum::error_handling::HandleErrorLayer;
use axum::extract::DefaultBodyLimit;
use axum::response::IntoResponse;
use axum::routing::{delete, get, post};
use axum::{BoxError, Router};
use tower::ServiceBuilder;
use utoipa::OpenApi;

pub use error::{ErrorBody, ErrorDetail};

use crate::config::LimitsConfig;
use crate::error::Error;
use crate::service::Service;
use crate::telemetry::{Metrics, track_http};

/// Largest body of the JSON endpoints, bytes.
pub const JSON_BODY_LIMIT: usize = 64 * 1024;
/// Room for the multipart framing and the metadata part around one image.
const FORM_OVERHEAD: usize = 256 * 1024;

fn single_body_limit(limits: &LimitsConfig) -> usize {
    limits.max_image_bytes + FORM_OVERHEAD
}

/// What every handler can reach.
#[derive(Clone)]
pub struct AppState {
    /// The use cases.
    pub service: Service,
    /// Request metrics.
    pub metrics: Arc<Metrics>,
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "changedet",
        description = "Small object change detection for indoor robots: reference map, detection and changes"
    ),
    paths(
        handlers::create_site,
        handlers::list_sites,
        handlers::get_site,
        handlers::register_reference,
        handlers::register_batch,
        handlers::list_references,
        handlers::query_references,
        handlers::get_reference,
        handlers::reference_image,
        handlers::list_runs,
        handlers::delete_run,
        handlers::pair,
        handlers::detect,
        handlers::list_changes,
        handlers::get_change,
        handlers::change_image,
        watch::watch_changes,
        ops::healthz,
        ops::readyz,
        ops::metrics,
    )
)]
struct ApiDoc;

/// The whole HTTP application, recording its requests in the service's metrics.
pub fn router(service: Service, request_timeout: Duration) -> Router {
    let limits = service.limits().clone();
    let metrics = service.metrics();
    let state = AppState { service, metrics: metrics.clone() };
    let references = Router::new()
        .route("/v1/sites/{site_id}/references", post(handlers::register_reference).get(handlers::list_references))
        .route("/v1/sites/{site_id}/detect", post(handlers::detect))
        .layer(DefaultBodyLimit::max(single_body_limit(&limits)))
        .route(
            "/v1/sites/{site_id}/references/batch",
            post(handlers::register_batch).layer(DefaultBodyLimit::max(limits.max_batch_bytes)),
        );
    let json = Router::new()
        .route("/v1/sites", post(handlers::create_site).get(handlers::list_sites))
        .route("/v1/sites/{site_id}", get(handlers::get_site))
        .route("/v1/sites/{site_id}/references/near", get(handlers::query_references))
        .route("/v1/sites/{site_id}/references/{reference_id}", get(handlers::get_reference))
        .route("/v1/sites/{site_id}/references/{reference_id}/image", get(handlers::reference_image))
        .route("/v1/sites/{site_id}/runs", get(handlers::list_runs))
        .route("/v1/sites/{site_id}/runs/{run_id}", delete(handlers::delete_run))
        .route("/v1/sites/{site_id}/pair", post(handlers::pair))
        .route("/v1/sites/{site_id}/changes", get(handlers::list_changes))
        .route("/v1/sites/{site_id}/changes/{change_id}", get(handlers::get_change))
        .route("/v1/sites/{site_id}/changes/{change_id}/{image}", get(handlers::change_image))
        .layer(DefaultBodyLimit::max(JSON_BODY_LIMIT));
    let timeout = ServiceBuilder::new()
        .layer(HandleErrorLayer::new(move |e: BoxError| async move {
            if e.is::<tower::timeout::error::Elapsed>() {
                Error::Unavailable(format!("request took longer than {} s", request_timeout.as_secs())).into_response()
            } else {
                Error::internal(anyhow::anyhow!(e)).into_response()
            }
        }))
        .timeout(request_timeout);
    let timed = Router::new()
        .merge(references)
        .merge(json)
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .route("/openapi.json", get(ops::openapi))
        .layer(timeout);
    Router::new()
        .merge(timed)
        // Outside the time limit, which would cut it: a watch is meant to stay open.
        .route(
            "/v1/sites/{site_id}/changes/watch",
            get(watch::watch_changes).layer(DefaultBodyLimit::max(JSON_BODY_LIMIT)),
        )
        .fallback(|| async { Error::NotFound("route".into()) })
        .method_not_allowed_fallback(|method: http::Method| async move { Error::MethodNotAllowed(method.to_string()) })
        .layer(axum::middleware::from_fn_with_state(metrics, track_http))
        .layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(state)
}
