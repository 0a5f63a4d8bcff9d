//! The one error type of the service layer and its mapping onto HTTP statuses
//! and gRPC codes.
//!
//! Both adapters convert with [`Error::http_status`] and [`Error::grpc_code`];
//! the matches have no wildcard arm, so a new case cannot be added without
//! deciding how each protocol reports it. Internal errors are logged with their
//! cause and answered with a generic message: 5xx never leaks internals.

use crate::domain::Invalid;

/// Everything a use case can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A field of the request breaks a rule.
    #[error("invalid {0}")]
    InvalidArgument(#[from] Invalid),
    /// The request body is not what the endpoint takes (missing part,
    /// malformed JSON, wrong content type).
    #[error("malformed request: {0}")]
    MalformedRequest(String),
    /// The image bytes are not a PNG or JPEG that decodes.
    #[error("image does not decode: {0}")]
    BadImage(String),
    /// The image's encoding is neither PNG nor JPEG.
    #[error("unsupported image format: {0}; send PNG or JPEG")]
    UnsupportedImageFormat(String),
    /// The request's content type is not what the endpoint takes.
    #[error("unsupported content type: {0}")]
    UnsupportedMediaType(String),
    /// A body, message or image exceeds a configured byte limit.
    #[error("{what} exceeds the limit of {limit} bytes")]
    PayloadTooLarge {
        /// What was too large, e.g. "image of 17000000 bytes".
        what: String,
        /// The configured limit.
        limit: usize,
    },
    /// The image's declared dimensions exceed the configured limits.
    #[error("image is {width}x{height} pixels, over the limit of {limit}")]
    ImageTooLarge {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// The limit that was broken, in words.
        limit: String,
    },
    /// The named thing does not exist.
    #[error("{0} not found")]
    NotFound(String),
    /// The route exists but not with this HTTP method (HTTP only: a gRPC path has no methods).
    #[error("method {0} is not allowed on this route; the Allow header lists those that are")]
    MethodNotAllowed(String),
    /// The thing to create exists already.
    #[error("{0} already exists")]
    AlreadyExists(String),
    /// A batch holds more items than allowed.
    #[error("batch has more than {limit} items")]
    TooManyItems {
        /// The configured limit.
        limit: usize,
    },
    /// No reference of the site can be paired with the live pose.
    #[error("no reference can be paired with the pose: {0}")]
    NoReference(String),
    /// The request insists on the site's camera (`options.camera: true`) and the site or the server
    /// cannot use one: the request is well formed, the state it needs is missing.
    #[error("options.camera: {0}")]
    NoCamera(String),
    /// A dependency (database, models) is not available now.
    #[error("service unavailable: {0}")]
    Unavailable(String),
    /// The site's map changed between the request's two reads of it (the pose index and SQL): a reference it
    /// paired with was deleted in between, here or on another replica. The index has the deletion within a
    /// notification's delay, so a retry pairs with what is left; the code stays `unavailable`, which clients
    /// already retry, and the retry hint says when.
    #[error("{message}; retry in {retry_after_s} s")]
    MapChanged {
        /// What changed.
        message: String,
        /// When to retry, seconds.
        retry_after_s: u64,
    },
    /// Every CPU worker stayed busy for as long as a request may wait to start.
    #[error("overloaded: all {workers} CPU workers stayed busy for {waited_ms} ms; retry in {retry_after_s} s")]
    Overloaded {
        /// How many CPU workers there are.
        workers: usize,
        /// How long the request waited.
        waited_ms: u64,
        /// When to retry, seconds (also the `Retry-After` header / `retry-after` metadata).
        retry_after_s: u64,
    },
    /// Every watch of the server's allowance is open.
    #[error("all {limit} change watches of this server are open (limits.max_watches); retry in {retry_after_s} s")]
    TooManyWatches {
        /// The configured limit.
        limit: usize,
        /// When to retry, seconds.
        retry_after_s: u64,
    },
    /// A bug or an infrastructure failure; the cause is logged, not returned.
    #[error("internal error")]
    Internal(#[source] anyhow::Error),
}

/// Result of a use case.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Wraps an infrastructure failure.
    pub fn internal(cause: impl Into<anyhow::Error>) -> Self {
        Self::Internal(cause.into())
    }

    /// A stable, machine-readable name of the case, used in error bodies.
    pub fn code(&self) -> &'static str {
        match self {
            Self::InvalidArgument(_) => "invalid_argument",
            Self::MalformedRequest(_) => "malformed_request",
            Self::BadImage(_) => "bad_image",
            Self::UnsupportedImageFormat(_) => "unsupported_image_format",
            Self::UnsupportedMediaType(_) => "unsupported_media_type",
            Self::PayloadTooLarge { .. } => "payload_too_large",
            Self::ImageTooLarge { .. } => "image_too_large",
            Self::NotFound(_) => "not_found",
            Self::MethodNotAllowed(_) => "method_not_allowed",
            Self::AlreadyExists(_) => "already_exists",
            Self::TooManyItems { .. } => "too_many_items",
            Self::NoReference(_) => "no_reference",
            Self::NoCamera(_) => "no_camera",
            Self::Unavailable(_) | Self::MapChanged { .. } => "unavailable",
            Self::Overloaded { .. } => "overloaded",
            Self::TooManyWatches { .. } => "too_many_watches",
            Self::Internal(_) => "internal",
        }
    }

    /// The HTTP status of the case.
    pub fn http_status(&self) -> http::StatusCode {
        use http::StatusCode as S;
        match self {
            Self::InvalidArgument(_) | Self::MalformedRequest(_) => S::BAD_REQUEST,
            Self::BadImage(_) => S::UNPROCESSABLE_ENTITY,
            Self::UnsupportedImageFormat(_) | Self::UnsupportedMediaType(_) => S::UNSUPPORTED_MEDIA_TYPE,
            Self::PayloadTooLarge { .. } | Self::ImageTooLarge { .. } | Self::TooManyItems { .. } => {
                S::PAYLOAD_TOO_LARGE
            }
            Self::NotFound(_) => S::NOT_FOUND,
            Self::MethodNotAllowed(_) => S::METHOD_NOT_ALLOWED,
            Self::AlreadyExists(_) => S::CONFLICT,
            Self::NoReference(_) | Self::NoCamera(_) => S::UNPROCESSABLE_ENTITY,
            Self::Unavailable(_) | Self::MapChanged { .. } | Self::Overloaded { .. } | Self::TooManyWatches { .. } => {
                S::SERVICE_UNAVAILABLE
            }
            Self::Internal(_) => S::INTERNAL_SERVER_ERROR,
        }
    }

    /// The gRPC code of the case.
    pub fn grpc_code(&self) -> tonic::Code {
        use tonic::Code as C;
        match self {
            Self::InvalidArgument(_)
            | Self::MalformedRequest(_)
            | Self::BadImage(_)
            | Self::UnsupportedImageFormat(_)
            | Self::UnsupportedMediaType(_)
            | Self::ImageTooLarge { .. } => C::InvalidArgument,
            Self::PayloadTooLarge { .. }
            | Self::TooManyItems { .. }
            | Self::Overloaded { .. }
            | Self::TooManyWatches { .. } => C::ResourceExhausted,
            Self::NotFound(_) => C::NotFound,
            Self::MethodNotAllowed(_) => C::Unimplemented,
            Self::AlreadyExists(_) => C::AlreadyExists,
            Self::NoReference(_) | Self::NoCamera(_) => C::FailedPrecondition,
            Self::Unavailable(_) | Self::MapChanged { .. } => C::Unavailable,
            Self::Internal(_) => C::Internal,
        }
    }

    /// Seconds after which the client should retry, for the cases that have one.
    pub fn retry_after_s(&self) -> Option<u64> {
        match self {
            Self::Overloaded { retry_after_s, .. }
            | Self::TooManyWatches { retry_after_s, .. }
            | Self::MapChanged { retry_after_s, .. } => Some(*retry_after_s),
            _ => None,
        }
    }

    /// The message for the client: the case in words, never an internal cause.
    pub fn public_message(&self) -> String {
        if let Self::Internal(cause) = self {
            tracing::error!(error = ?cause, "internal error");
        }
        self.to_string()
    }
}

impl From<sqlx::Error> for Error {
    fn from(e: sqlx::Error) -> Self {
        if crate::storage::database::is_unavailable(&e) {
            // The cause (host, database name, OS error) is for the log, not for the client.
            tracing::warn!(error = %e, "database unavailable");
            return Self::Unavailable("the database cannot be reached or cannot serve now; retry later".into());
        }
        Self::internal(e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn internal_errors_hide_their_cause() {
        let e = Error::internal(anyhow::anyhow!("password=hunter2 at db:5432"));
        assert_eq!(e.public_message(), "internal error");
        assert_eq!(e.http_status(), http::StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(e.grpc_code(), tonic::Code::Internal);
    }

    #[test]
    fn an_overload_tells_both_protocols_when_to_retry() {
        let overloaded = || Error::Overloaded { workers: 2, waited_ms: 10, retry_after_s: 3 };
        let response = axum::response::IntoResponse::into_response(overloaded());
        assert_eq!(response.status(), http::StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(response.headers()[http::header::RETRY_AFTER], "3");
        let status = tonic::Status::from(overloaded());
        assert_eq!(status.code(), tonic::Code::ResourceExhausted);
        assert_eq!(status.metadata().get("retry-after").expect("retry-after metadata"), "3");
        assert_eq!(status.message(), "overloaded: all 2 CPU workers stayed busy for 10 ms; retry in 3 s");
    }

    #[test]
    fn a_map_changed_under_a_request_is_unavailable_with_a_retry_hint() {
        let changed = || Error::MapChanged {
            message: "reference r1 was deleted while it was being paired".into(),
            retry_after_s: 1,
        };
        let response = axum::response::IntoResponse::into_response(changed());
        assert_eq!(response.status(), http::StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(response.headers()[http::header::RETRY_AFTER], "1");
        assert_eq!(changed().code(), "unavailable");
        let status = tonic::Status::from(changed());
        assert_eq!(status.code(), tonic::Code::Unavailable);
        assert_eq!(status.metadata().get("retry-after").expect("retry-after metadata"), "1");
        assert_eq!(status.message(), "reference r1 was deleted while it was being paired; retry in 1 s");
    }

    #[test]
    fn messages_name_what_was_wrong() {
        let e = Error::from(Invalid::new("pose.x", "must be a finite number, got NaN"));
        assert_eq!(e.public_message(), "invalid pose.x: must be a finite number, got NaN");
        assert_eq!((e.http_status().as_u16(), e.grpc_code()), (400, tonic::Code::InvalidArgument));
    }
}
