//! Reading registration forms: a JSON `metadata` part and an `image` part,
//! once for a single registration, repeated (in that order) for a batch; and
//! detection forms (a detection `metadata` part and the live `image`).
//!
//! A form refused part-way is read to its end before the refusal is sent
//! (`discard_rest`): a client still uploading its image would otherwise find
//! the connection closed under it, with unread bytes in the server's buffer, and
//! the kernel's reset can reach it before the response does, so it sees a
//! broken pipe instead of the reason. The body limit and the request time
//! limit bound what is read this way.

use axum::extract::Multipart;
use axum::extract::multipart::Field;
use bytes::{Bytes, BytesMut};

use super::detection_dto::DetectMetadataDto;
use super::dto::RegisterMetadataDto;
use super::error::multipart_error;
use crate::error::{Error, Result};
use crate::service::{DetectInput, RegisterInput, TimeLimit};

/// Reads one part's bytes. The outer error is a fault of the body (the form
/// cannot be read on); the inner one refuses this part alone, as soon as it
/// passes `limit` (the rest of it is skipped when the next part is read).
async fn read_part(mut field: Field<'_>, what: &str, limit: usize, body_limit: usize) -> Result<Result<Bytes>> {
    let mut buffer = BytesMut::new();
    while let Some(chunk) = field.chunk().await.map_err(|e| multipart_error(e, body_limit))? {
        if buffer.len() + chunk.len() > limit {
            return Ok(Err(Error::PayloadTooLarge { what: format!("part `{what}`"), limit }));
        }
        buffer.extend_from_slice(&chunk);
    }
    Ok(Ok(buffer.freeze()))
}

fn parse_metadata(bytes: &[u8]) -> Result<RegisterMetadataDto> {
    serde_json::from_slice(bytes)
        .map_err(|e| Error::MalformedRequest(format!("part `metadata` is not valid registration JSON: {e}")))
}

fn input(metadata: RegisterMetadataDto, image: Bytes) -> RegisterInput {
    RegisterInput {
        run_id: metadata.run_id,
        index: metadata.index,
        pose: Some(metadata.pose.tuple()),
        captured_at: metadata.captured_at,
        image,
    }
}

/// Largest `metadata` part, bytes.
const MAX_METADATA_BYTES: usize = 64 * 1024;

/// `read`, after reading and dropping what is left of the form when it is a
/// refusal (see [`drain`]).
async fn discard_rest<T>(form: &mut Multipart, read: Result<T>) -> Result<T> {
    if read.is_err() {
        drain(form).await;
    }
    read
}

/// Reads and drops what is left of a form, stopping at the first fault of the body itself (past its limit,
/// cut off, malformed): a client still uploading then reads the answer instead of a reset connection.
async fn drain(form: &mut Multipart) {
    while let Ok(Some(mut field)) = form.next_field().await {
        while let Ok(Some(_)) = field.chunk().await {}
    }
}

/// How long the rest of a batch form is still read, after the answer, once the batch's time limit has
/// passed (the body limit bounds it too).
const DRAIN_AFTER_TIME_LIMIT: std::time::Duration = std::time::Duration::from_secs(30);

/// Reads the items of a registration form, calling `each` as every
/// (metadata, image) pair completes. A structural fault (unknown part, an
/// image without metadata, a missing last image) fails the whole form; a bad
/// metadata JSON is handed to `each` as that item's error.
///
/// `each` answers whether to read on. With a `time` limit (a batch), reading stops with its error once
/// `each` says no or the next part does not arrive in time; what is left of the form is then read behind
/// the answer, for at most [`DRAIN_AFTER_TIME_LIMIT`].
pub async fn read_items<F, Fut>(
    mut form: Multipart,
    image_limit: usize,
    body_limit: usize,
    time: Option<TimeLimit>,
    each: F,
) -> Result<usize>
where
    F: FnMut(Result<RegisterInput>) -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let read = read_items_from(&mut form, image_limit, body_limit, time, each).await;
    let Some(time) = time else { return discard_rest(&mut form, read).await };
    if read.is_err() {
        // Within the batch's time if it has some left: the answer must come before the transport's limit.
        let drained = time.within(async {
            drain(&mut form).await;
            Ok(())
        });
        let _ = drained.await;
    }
    if time.passed() {
        // Out of time with the body still arriving: answer now, and read the rest behind the answer, so
        // that the connection is not reset under the client (which would lose the answer).
        tokio::spawn(async move { tokio::time::timeout(DRAIN_AFTER_TIME_LIMIT, drain(&mut form)).await });
    }
    read
}

async fn read_items_from<F, Fut>(
    form: &mut Multipart,
    image_limit: usize,
    body_limit: usize,
    time: Option<TimeLimit>,
    mut each: F,
) -> Result<usize>
where
    F: FnMut(Result<RegisterInput>) -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let mut pending: Option<Result<RegisterMetadataDto>> = None;
    let mut items = 0;
    while let Some(field) =
        TimeLimit::maybe(time.as_ref(), async { form.next_field().await.map_err(|e| multipart_error(e, body_limit)) })
            .await?
    {
        let name = field.name().unwrap_or_default().to_owned();
        match name.as_str() {
            "metadata" => {
                if pending.is_some() {
                    return Err(Error::MalformedRequest(
                        "part `metadata` follows another `metadata` without an `image` between".into(),
                    ));
                }
                let bytes =
                    TimeLimit::maybe(time.as_ref(), read_part(field, "metadata", MAX_METADATA_BYTES, body_limit))
                        .await??;
                pending = Some(parse_metadata(&bytes));
            }
            "image" => {
                let metadata = pending
                    .take()
                    .ok_or_else(|| Error::MalformedRequest("missing part `metadata` before part `image`".into()))?;
                let image = TimeLimit::maybe(time.as_ref(), read_part(field, "image", image_limit, body_limit)).await?;
                let item = match (metadata, image) {
                    (Ok(metadata), Ok(image)) => Ok(input(metadata, image)),
                    (Err(e), _) | (_, Err(e)) => Err(e),
                };
                let read_on = each(item).await;
                items += 1;
                if !read_on && let Some(time) = time {
                    return Err(time.error());
                }
            }
            other => {
                return Err(Error::MalformedRequest(format!(
                    "unexpected part `{other}`; expected `metadata` and `image`"
                )));
            }
        }
    }
    if pending.is_some() {
        return Err(Error::MalformedRequest("missing part `image` after the last `metadata`".into()));
    }
    if items == 0 {
        return Err(Error::MalformedRequest("missing parts `metadata` and `image`".into()));
    }
    Ok(items)
}

/// Reads a detection form: one `metadata` part (detection JSON), then one `image` part.
pub async fn read_detection(mut form: Multipart, image_limit: usize, body_limit: usize) -> Result<DetectInput> {
    let read = read_detection_from(&mut form, image_limit, body_limit).await;
    discard_rest(&mut form, read).await
}

async fn read_detection_from(form: &mut Multipart, image_limit: usize, body_limit: usize) -> Result<DetectInput> {
    let mut metadata: Option<DetectMetadataDto> = None;
    let mut image: Option<Bytes> = None;
    while let Some(field) = form.next_field().await.map_err(|e| multipart_error(e, body_limit))? {
        let name = field.name().unwrap_or_default().to_owned();
        match (name.as_str(), &metadata, &image) {
            ("metadata", None, None) => {
                let bytes = read_part(field, "metadata", MAX_METADATA_BYTES, body_limit).await??;
                let mut json = serde_json::Deserializer::from_slice(&bytes);
                metadata = Some(serde_path_to_error::deserialize(&mut json).map_err(|e| {
                    Error::MalformedRequest(format!(
                        "part `metadata` is not valid detection JSON: at `{}`: {}",
                        e.path(),
                        e.inner()
                    ))
                })?);
            }
            ("image", Some(_), None) => image = Some(read_part(field, "image", image_limit, body_limit).await??),
            ("image", None, _) => {
                return Err(Error::MalformedRequest("missing part `metadata` before part `image`".into()));
            }
            ("metadata" | "image", _, _) => {
                return Err(Error::MalformedRequest(
                    "a detection takes one `metadata` part and one `image` part".into(),
                ));
            }
            (other, _, _) => {
                return Err(Error::MalformedRequest(format!(
                    "unexpected part `{other}`; expected `metadata` and `image`"
                )));
            }
        }
    }
    let metadata = metadata.ok_or_else(|| Error::MalformedRequest("missing parts `metadata` and `image`".into()))?;
    let image = image.ok_or_else(|| Error::MalformedRequest("missing part `image` after `metadata`".into()))?;
    Ok(DetectInput {
        pose: Some(metadata.pose.tuple()),
        captured_at: metadata.captured_at,
        image,
        options: metadata.options,
    })
}

/// Reads exactly one (metadata, image) pair.
pub async fn read_single(form: Multipart, image_limit: usize, body_limit: usize) -> Result<RegisterInput> {
    let mut item = None;
    let count = read_items(form, image_limit, body_limit, None, |i| {
        item.get_or_insert(i);
        std::future::ready(true)
    })
    .await?;
    if count > 1 {
        return Err(Error::MalformedRequest(
            "one registration takes one `metadata` and one `image`; use /references/batch for more".into(),
        ));
    }
    item.expect("read_items yields at least one item")
}
