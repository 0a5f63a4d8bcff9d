//! Errors as HTTP responses, and extractor rejections as service errors.
//!
//! Every refusal has the same JSON body, `{"error": {"code", "message"}}`,
//! whatever produced it: a use case, a malformed JSON body, a multipart body
//! that is cut off by the size limit.

use axum::Json;
use axum::extract::multipart::MultipartError;
use axum::extract::rejection::JsonRejection;
use axum::extract::{FromRequest, FromRequestParts, Multipart, Query, Request};
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;

use crate::error::Error;

/// The body of every error response.
#[derive(Debug, serde::Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    /// The error.
    pub error: ErrorDetail,
}

/// What went wrong.
#[derive(Debug, serde::Serialize, utoipa::ToSchema)]
pub struct ErrorDetail {
    /// Machine-readable kind, e.g. `invalid_argument`.
    pub code: String,
    /// What was wrong, in words.
    pub message: String,
}

impl ErrorDetail {
    /// The detail of a service error.
    pub fn of(e: &Error) -> Self {
        Self { code: e.code().to_owned(), message: e.public_message() }
    }
}

impl IntoResponse for Error {
    fn into_response(self) -> Response {
        let body = ErrorBody { error: ErrorDetail::of(&self) };
        let mut response = (self.http_status(), Json(body)).into_response();
        if let Some(seconds) = self.retry_after_s() {
            response.headers_mut().insert(http::header::RETRY_AFTER, http::HeaderValue::from(seconds));
        }
        response
    }
}

/// Converts a multipart read failure; `limit` is the body limit in force.
pub fn multipart_error(e: MultipartError, limit: usize) -> Error {
    if e.status() == http::StatusCode::PAYLOAD_TOO_LARGE {
        Error::PayloadTooLarge { what: "request body".into(), limit }
    } else {
        Error::MalformedRequest(format!("multipart body: {}", e.body_text()))
    }
}

/// `Multipart` whose rejection (no multipart content type or boundary) is a
/// service error with our body.
pub struct ApiMultipart(pub Multipart);

impl<S: Send + Sync> FromRequest<S> for ApiMultipart {
    type Rejection = Error;

    async fn from_request(request: Request, state: &S) -> Result<Self, Error> {
        Multipart::from_request(request, state).await.map(Self).map_err(|e| {
            Error::UnsupportedMediaType(format!(
                "expected Content-Type: multipart/form-data with a boundary ({})",
                e.body_text()
            ))
        })
    }
}

/// `Query<T>` whose rejection (a parameter missing, unknown, repeated or of the
/// wrong type) is a service error with our body.
pub struct ApiQuery<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequestParts<S> for ApiQuery<T> {
    type Rejection = Error;

    async fn from_request_parts(parts: &mut http::request::Parts, state: &S) -> Result<Self, Error> {
        Query::<T>::from_request_parts(parts, state)
            .await
            .map(|Query(value)| Self(value))
            .map_err(|e| Error::MalformedRequest(format!("query string: {}", e.body_text())))
    }
}

/// `Json<T>` whose rejections are service errors with our body.
pub struct ApiJson<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for ApiJson<T> {
    type Rejection = Error;

    async fn from_request(request: Request, state: &S) -> Result<Self, Error> {
        match Json::<T>::from_request(request, state).await {
            Ok(Json(value)) => Ok(Self(value)),
            Err(JsonRejection::MissingJsonContentType(_)) => {
                Err(Error::UnsupportedMediaType("expected Content-Type: application/json".into()))
            }
            Err(JsonRejection::JsonSyntaxError(e)) => {
                Err(Error::MalformedRequest(format!("JSON syntax: {}", e.body_text())))
            }
            Err(JsonRejection::JsonDataError(e)) => {
                Err(Error::MalformedRequest(format!("JSON fields: {}", e.body_text())))
            }
            Err(other) if other.status() == http::StatusCode::PAYLOAD_TOO_LARGE => {
                Err(Error::PayloadTooLarge { what: "JSON request body".into(), limit: super::JSON_BODY_LIMIT })
            }
            Err(other) => Err(Error::MalformedRequest(other.body_text())),
        }
    }
}
