//! A site's changes as they are stored, as Server-Sent Events (`text/event-stream`), the way a browser's
//! `EventSource` reads them.
//!
//! Each change is an event `change` whose `id` is the change's id and whose `data` is the JSON of
//! `GET …/changes/{change_id}`. An `EventSource` that loses the connection reconnects by itself and sends
//! the last id it saw as `Last-Event-ID`, so it resumes without loss (see `service::watch`). A comment every
//! [`KEEP_ALIVE`] keeps proxies from closing a quiet stream. A watch that fails (the database, the server
//! shutting down) sends one event `error` with the usual error body and ends. The route is outside the
//! request time limit: a watch is meant to stay open.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Path, State};
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures::{Stream, StreamExt};

use super::AppState;
use super::detection_dto::ChangeDto;
use super::error::{ApiQuery, ErrorBody, ErrorDetail};
use crate::domain::{Detection, Invalid};
use crate::error::{Error, Result};
use crate::service::{Caller, WatchFilter};

/// How often a quiet stream carries a comment.
pub const KEEP_ALIVE: Duration = Duration::from_secs(15);

/// Watch a site's changes as Server-Sent Events: each change stored from now on (and, with `after` or
/// `Last-Event-ID`, those stored after that change) as an event `change` with the change's id and JSON.
#[utoipa::path(get, path = "/v1/sites/{site_id}/changes/watch", tag = "changes",
    params(WatchFilter, ("Last-Event-ID" = Option<String>, Header,
        description = "Sent by EventSource on reconnection: resume after this change (replaces `after`)")),
    responses(
        (status = 200, content_type = "text/event-stream", body = String,
            description = "Events `change` (data: the change's JSON, id: its id) and, last, at most one `error`"),
        (status = 400, body = ErrorBody), (status = 404, body = ErrorBody), (status = 503, body = ErrorBody)))]
pub async fn watch_changes(
    State(app): State<AppState>,
    Path(site_id): Path<String>,
    headers: HeaderMap,
    ApiQuery(filter): ApiQuery<WatchFilter>,
) -> Result<Sse<impl Stream<Item = std::result::Result<Event, Infallible>>>> {
    let last_event_id =
        match headers.get("last-event-id") {
            None => None,
            Some(value) => Some(value.to_str().map_err(|_| {
                Error::from(Invalid::new("Last-Event-ID", "must be the id of a change (visible ASCII)"))
            })?),
        };
    let watch = app.service.watch_changes(&Caller::anonymous(), &site_id, &filter, last_event_id).await?;
    Ok(Sse::new(watch.map(|item| Ok(event(item)))).keep_alive(KeepAlive::new().interval(KEEP_ALIVE)))
}

fn event(item: Result<Arc<Detection>>) -> Event {
    match item {
        Ok(detection) => {
            let id = detection.id.to_string();
            let change = ChangeDto::from(Arc::unwrap_or_clone(detection));
            Event::default()
                .event("change")
                .id(id)
                .json_data(change)
                .unwrap_or_else(|e| error_event(&Error::internal(e)))
        }
        Err(e) => error_event(&e),
    }
}

fn error_event(e: &Error) -> Event {
    let body = serde_json::to_string(&ErrorBody { error: ErrorDetail::of(e) }).unwrap_or_default();
    Event::default().event("error").data(body)
}
