//! HTTP caching of stored images.
//!
//! A reference's image and a change's images (mask, confidence map, overlay, live frame) never change once
//! stored; a dashboard that shows the same change again should not fetch it again, and an overlay, which is
//! drawn on each request under admission control, should not be drawn again. So they are answered with a
//! strong `ETag` (the stored record's id and which image) and `Cache-Control: private, max-age=31536000,
//! immutable` (private: the API has no authentication yet, and shared caches should not keep site images);
//! a request whose `If-None-Match` names the tag gets 304 once the record is known to exist, without its
//! blobs being read or drawn.

use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;

use crate::error::Result;

/// The `Cache-Control` of a stored image.
const IMMUTABLE: &str = "private, max-age=31536000, immutable";

/// The entity tag of a stored image: the quoted `identity` (a record id, with which image of it).
pub fn etag(identity: impl std::fmt::Display) -> String {
    format!("\"{identity}\"")
}

/// The answer for a stored image tagged `etag`, whose record is known to exist: 304 when `request`'s
/// `If-None-Match` names the tag (or is `*`), without awaiting `image`; else the image `(bytes, content
/// type)` that `image` loads, with its caching headers.
pub async fn stored_image(
    request: &HeaderMap,
    etag: String,
    image: impl Future<Output = Result<(Bytes, &'static str)>>,
) -> Result<Response> {
    let named = request
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(str::trim)
        .any(|tag| tag == "*" || tag.trim_start_matches("W/") == etag);
    if named {
        return Ok((StatusCode::NOT_MODIFIED, cache_headers(&etag)).into_response());
    }
    let (bytes, content_type) = image.await?;
    let mut headers = cache_headers(&etag);
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    Ok((headers, bytes).into_response())
}

fn cache_headers(etag: &str) -> HeaderMap {
    let mut headers = HeaderMap::new();
    if let Ok(value) = HeaderValue::from_str(etag) {
        headers.insert(header::ETAG, value);
    }
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static(IMMUTABLE));
    headers
}
