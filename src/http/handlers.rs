//! The HTTP handlers: each reads the request, calls one use case and shapes
//! the answer. No rule of the API lives here.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use serde::Deserialize;
use utoipa::IntoParams;

use super::detection_dto::{ChangeDto, ChangesDto, DetectionDto};
use super::dto::*;
use super::error::{ApiJson, ApiMultipart, ApiQuery, ErrorBody};
use super::multipart::{read_detection, read_items, read_single};
use super::{AppState, caching};
use crate::error::{Error, Result};
use crate::service::{Batch, Caller, ChangeFilter, ChangeImage};

/// Create a site.
#[utoipa::path(post, path = "/v1/sites", request_body = CreateSiteDto, tag = "sites",
    responses((status = 201, body = SiteDto), (status = 400, body = ErrorBody), (status = 409, body = ErrorBody)))]
pub async fn create_site(
    State(app): State<AppState>,
    ApiJson(body): ApiJson<CreateSiteDto>,
) -> Result<(StatusCode, Json<SiteDto>)> {
    let site = app.service.create_site(&Caller::anonymous(), &body.id, &body.name, body.camera).await?;
    Ok((StatusCode::CREATED, Json(site.into())))
}

/// List sites.
#[utoipa::path(get, path = "/v1/sites", tag = "sites", responses((status = 200, body = SitesDto)))]
pub async fn list_sites(State(app): State<AppState>) -> Result<Json<SitesDto>> {
    let sites = app.service.list_sites(&Caller::anonymous()).await?;
    Ok(Json(SitesDto { sites: sites.into_iter().map(Into::into).collect() }))
}

/// Get a site.
#[utoipa::path(get, path = "/v1/sites/{site_id}", tag = "sites",
    responses((status = 200, body = SiteDto), (status = 404, body = ErrorBody)))]
pub async fn get_site(State(app): State<AppState>, Path(site_id): Path<String>) -> Result<Json<SiteDto>> {
    Ok(Json(app.service.get_site(&Caller::anonymous(), &site_id).await?.into()))
}

/// Register one reference: multipart with a JSON `metadata` part
/// (`run_id`, `index`, `pose`, `captured_at`) and an `image` part (PNG or JPEG).
#[utoipa::path(post, path = "/v1/sites/{site_id}/references", tag = "references",
    request_body(content_type = "multipart/form-data", description = "parts `metadata` (JSON) then `image`"),
    responses((status = 201, body = ReferenceDto), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody), (status = 413, body = ErrorBody), (status = 415, body = ErrorBody), (status = 422, body = ErrorBody),
        (status = 503, body = ErrorBody)))]
pub async fn register_reference(
    State(app): State<AppState>,
    Path(site_id): Path<String>,
    ApiMultipart(form): ApiMultipart,
) -> Result<(StatusCode, Json<ReferenceDto>)> {
    let limits = app.service.limits();
    let input = read_single(form, limits.max_image_bytes, super::single_body_limit(limits)).await?;
    let reference = app.service.register_reference(&Caller::anonymous(), &site_id, input).await?;
    Ok((StatusCode::CREATED, Json(reference.into())))
}

/// Register many references: `metadata` and `image` parts repeated in pairs.
/// Each item is stored on its own and gets its own result.
#[utoipa::path(post, path = "/v1/sites/{site_id}/references/batch", tag = "references",
    request_body(content_type = "multipart/form-data", description = "pairs of parts `metadata` (JSON) then `image`"),
    responses((status = 200, body = BatchDto), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody), (status = 413, body = ErrorBody),
        (status = 503, body = ErrorBody)))]
pub async fn register_batch(
    State(app): State<AppState>,
    Path(site_id): Path<String>,
    ApiMultipart(form): ApiMultipart,
) -> Result<Json<BatchDto>> {
    let caller = Caller::anonymous();
    let limits = app.service.limits().clone();
    let batch = Batch::start(&app.service, &caller, &site_id, app.service.batch_time_limit(None))?;
    let time = Some(batch.time_limit());
    let batch = tokio::sync::Mutex::new(batch);
    let shared = &batch;
    let read = read_items(form, limits.max_image_bytes, limits.max_batch_bytes, time, |item| async move {
        shared.lock().await.add(item).await
    })
    .await;
    Ok(Json(batch.into_inner().finish_after(read.map(|_| ()))?.into()))
}

/// Filters of a reference listing.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct ListQuery {
    /// Only this run.
    run_id: Option<String>,
    /// At most this many (default 100, at most 1000).
    limit: Option<u32>,
    /// From a previous page's `next_page_token`.
    page_token: Option<String>,
}

/// List references by site and run, in (run, index) order.
#[utoipa::path(get, path = "/v1/sites/{site_id}/references", tag = "references", params(ListQuery),
    responses((status = 200, body = ReferencesDto), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn list_references(
    State(app): State<AppState>,
    Path(site_id): Path<String>,
    ApiQuery(q): ApiQuery<ListQuery>,
) -> Result<Json<ReferencesDto>> {
    let (references, next) = app
        .service
        .list_references(&Caller::anonymous(), &site_id, q.run_id.as_deref(), q.page_token.as_deref(), q.limit)
        .await?;
    Ok(Json(ReferencesDto { references: references.into_iter().map(Into::into).collect(), next_page_token: next }))
}

/// A radius query.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct NearQuery {
    /// Metres.
    x: f64,
    /// Metres.
    y: f64,
    /// Metres, at most 1000.
    radius_m: f64,
    /// At most this many (default 100, at most 1000).
    limit: Option<u32>,
}

/// References within a radius of a position, nearest first.
#[utoipa::path(get, path = "/v1/sites/{site_id}/references/near", tag = "references", params(NearQuery),
    responses((status = 200, body = NearbyListDto), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn query_references(
    State(app): State<AppState>,
    Path(site_id): Path<String>,
    ApiQuery(q): ApiQuery<NearQuery>,
) -> Result<Json<NearbyListDto>> {
    let found = app.service.query_references(&Caller::anonymous(), &site_id, (q.x, q.y), q.radius_m, q.limit).await?;
    Ok(Json(NearbyListDto { references: found.into_iter().map(Into::into).collect() }))
}

/// One reference's metadata.
#[utoipa::path(get, path = "/v1/sites/{site_id}/references/{reference_id}", tag = "references",
    responses((status = 200, body = ReferenceDto), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn get_reference(
    State(app): State<AppState>,
    Path((site_id, reference_id)): Path<(String, String)>,
) -> Result<Json<ReferenceDto>> {
    Ok(Json(app.service.get_reference(&Caller::anonymous(), &site_id, &reference_id).await?.into()))
}

/// The image of a reference, as registered.
#[utoipa::path(get, path = "/v1/sites/{site_id}/references/{reference_id}/image", tag = "references",
    responses((status = 200, content_type = "image/png", description = "the image bytes (PNG or JPEG)"), (status = 400, body = ErrorBody),
        (status = 404, body = ErrorBody)))]
pub async fn reference_image(
    State(app): State<AppState>,
    Path((site_id, reference_id)): Path<(String, String)>,
    request: HeaderMap,
) -> Result<Response> {
    let reference = app.service.get_reference(&Caller::anonymous(), &site_id, &reference_id).await?;
    let image = async { Ok((app.service.reference_image(&reference).await?, reference.format.content_type())) };
    caching::stored_image(&request, caching::etag(reference.id), image).await
}

/// The runs of a site.
#[utoipa::path(get, path = "/v1/sites/{site_id}/runs", tag = "references",
    responses((status = 200, body = RunsDto), (status = 404, body = ErrorBody)))]
pub async fn list_runs(State(app): State<AppState>, Path(site_id): Path<String>) -> Result<Json<RunsDto>> {
    let runs = app.service.list_runs(&Caller::anonymous(), &site_id).await?;
    Ok(Json(RunsDto { runs: runs.into_iter().map(Into::into).collect() }))
}

/// Delete a run and its references.
#[utoipa::path(delete, path = "/v1/sites/{site_id}/runs/{run_id}", tag = "references",
    responses((status = 200, body = DeletedDto), (status = 404, body = ErrorBody)))]
pub async fn delete_run(
    State(app): State<AppState>,
    Path((site_id, run_id)): Path<(String, String)>,
) -> Result<Json<DeletedDto>> {
    let deleted = app.service.delete_run(&Caller::anonymous(), &site_id, &run_id).await?;
    Ok(Json(DeletedDto { deleted }))
}

/// The reference sequence detection would use for a live pose.
#[utoipa::path(post, path = "/v1/sites/{site_id}/pair", tag = "pairing", request_body = PairRequestDto,
    responses((status = 200, body = PairResponseDto), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody), (status = 422, body = ErrorBody)))]
pub async fn pair(
    State(app): State<AppState>,
    Path(site_id): Path<String>,
    ApiJson(body): ApiJson<PairRequestDto>,
) -> Result<Json<PairResponseDto>> {
    let outcome = app.service.pair(&Caller::anonymous(), &site_id, Some(body.pose.tuple()), &body.options).await?;
    Ok(Json(outcome.into()))
}

/// Detect changes in a live frame: multipart with a JSON `metadata` part
/// (`pose`, `captured_at`, `options`) and an `image` part (PNG or JPEG).
/// The result is stored; its id is the change id.
#[utoipa::path(post, path = "/v1/sites/{site_id}/detect", tag = "detection",
    request_body(content_type = "multipart/form-data", description = "parts `metadata` (JSON) then `image`"),
    responses((status = 201, body = DetectionDto), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 413, body = ErrorBody), (status = 415, body = ErrorBody), (status = 422, body = ErrorBody),
        (status = 503, body = ErrorBody)))]
pub async fn detect(
    State(app): State<AppState>,
    Path(site_id): Path<String>,
    ApiMultipart(form): ApiMultipart,
) -> Result<(StatusCode, Json<DetectionDto>)> {
    let limits = app.service.limits();
    let input = read_detection(form, limits.max_image_bytes, super::single_body_limit(limits)).await?;
    let outcome = app.service.detect(&Caller::anonymous(), &site_id, input).await?;
    Ok((StatusCode::CREATED, Json(outcome.into())))
}

/// Get a stored change.
#[utoipa::path(get, path = "/v1/sites/{site_id}/changes/{change_id}", tag = "changes",
    responses((status = 200, body = ChangeDto), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn get_change(
    State(app): State<AppState>,
    Path((site_id, change_id)): Path<(String, String)>,
) -> Result<Json<ChangeDto>> {
    Ok(Json(app.service.get_change(&Caller::anonymous(), &site_id, &change_id).await?.into()))
}

/// Stored changes of a site, newest capture first, filtered by capture time (`since` inclusive, `until`
/// exclusive, RFC 3339), frame confidence and where the robot was (a map rectangle).
#[utoipa::path(get, path = "/v1/sites/{site_id}/changes", tag = "changes", params(ChangeFilter),
    responses((status = 200, body = ChangesDto), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn list_changes(
    State(app): State<AppState>,
    Path(site_id): Path<String>,
    ApiQuery(filter): ApiQuery<ChangeFilter>,
) -> Result<Json<ChangesDto>> {
    let (changes, next) = app.service.list_changes(&Caller::anonymous(), &site_id, &filter).await?;
    Ok(Json(ChangesDto { changes: changes.into_iter().map(Into::into).collect(), next_page_token: next }))
}

/// An image of a stored change: `mask.png`, `probability.png`, `overlay.png` or `live` (as sent).
#[utoipa::path(get, path = "/v1/sites/{site_id}/changes/{change_id}/{image}", tag = "changes",
    params(("image" = String, Path, description = "mask.png, probability.png, overlay.png or live")),
    responses((status = 200, content_type = "image/png", body = Vec<u8>), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 503, body = ErrorBody)))]
pub async fn change_image(
    State(app): State<AppState>,
    Path((site_id, change_id, image)): Path<(String, String, String)>,
    request: HeaderMap,
) -> Result<Response> {
    let which = match image.as_str() {
        "mask.png" => ChangeImage::Mask,
        "probability.png" => ChangeImage::Probability,
        "overlay.png" => ChangeImage::Overlay,
        "live" => ChangeImage::Live,
        other => {
            return Err(Error::NotFound(format!(
                "image {other:?} of a change (mask.png, probability.png, overlay.png, live)"
            )));
        }
    };
    let detection = app.service.get_change(&Caller::anonymous(), &site_id, &change_id).await?;
    let etag = caching::etag(format!("{}/{image}", detection.id));
    caching::stored_image(&request, etag, app.service.change_image(&detection, which)).await
}
