//! gRPC call metrics: a tower layer around every gRPC service that counts and times each call by service,
//! method and status code, in the registry `/metrics` serves beside the HTTP request metrics.
//!
//! A call's status is known only when its response ends: in the headers of a trailers-only response (how
//! tonic answers a call that fails before its first message), or else in the trailers after the last
//! message. So the response body is wrapped and the call is recorded once: when its trailers pass, when the
//! body ends without them (`Unknown`), or when it is dropped first with no status seen, which is a call cut
//! off (the client went away, or the server's request time limit fired before the handler answered):
//! `Cancelled`, what tonic answers in that case. A stream is one call, timed from its request to its end.
//!
//! Unknown services and methods are answered `Unimplemented` by tonic's router; their paths are client
//! input, so every `Unimplemented` call is counted under `unmatched` rather than one label per path. (Our
//! handlers never answer it; tonic does too for a known method called with a compression it does not
//! support, which is then `unmatched` as well.)
//!
//! Codes are labelled with the names other gRPC Prometheus exporters use (`OK`, `Canceled`,
//! `InvalidArgument`, …: Go's `codes.Code.String()`), so that existing dashboards apply.

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;

use futures::future::BoxFuture;
use http_body::{Body, Frame, SizeHint};
use tonic::Code;
use tower::{Layer, Service};

use crate::telemetry::Metrics;

/// The header (trailers-only responses) or trailer carrying a call's status.
const GRPC_STATUS: &str = "grpc-status";

/// Wraps a gRPC service in [`Metered`].
#[derive(Clone)]
pub struct MetricsLayer {
    metrics: Arc<Metrics>,
}

impl MetricsLayer {
    /// A layer recording into `metrics`.
    pub fn new(metrics: Arc<Metrics>) -> Self {
        Self { metrics }
    }
}

impl<S> Layer<S> for MetricsLayer {
    type Service = Metered<S>;

    fn layer(&self, inner: S) -> Metered<S> {
        Metered { inner, metrics: self.metrics.clone() }
    }
}

/// A gRPC service whose calls are counted and timed.
#[derive(Clone)]
pub struct Metered<S> {
    inner: S,
    metrics: Arc<Metrics>,
}

impl<S, ReqBody, ResBody> Service<http::Request<ReqBody>> for Metered<S>
where
    S: Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    ResBody: Body + Unpin,
{
    type Response = http::Response<MeteredBody<ResBody>>;
    type Error = S::Error;
    type Future = BoxFuture<'static, Result<Self::Response, Self::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<ReqBody>) -> Self::Future {
        let mut call = Call::new(self.metrics.clone(), request.uri().path());
        let response = self.inner.call(request);
        Box::pin(async move {
            // Dropped before the response (time limit, client gone): `call` records the cut-off call.
            let response = response.await?;
            call.code = response.headers().get(GRPC_STATUS).map(|v| Code::from_bytes(v.as_bytes()));
            Ok(response.map(|inner| MeteredBody { inner, call: Some(call) }))
        })
    }
}

/// One call, recorded exactly once, when dropped: with the status seen, or `Cancelled` if none was.
struct Call {
    metrics: Arc<Metrics>,
    path: String,
    started: Instant,
    code: Option<Code>,
}

impl Call {
    fn new(metrics: Arc<Metrics>, path: &str) -> Self {
        Self { metrics, path: path.to_owned(), started: Instant::now(), code: None }
    }
}

impl Drop for Call {
    fn drop(&mut self) {
        let code = self.code.unwrap_or(Code::Cancelled);
        let (service, method) = match code {
            Code::Unimplemented => ("unmatched", "unmatched"),
            _ => self.path.trim_start_matches('/').split_once('/').unwrap_or(("unmatched", "unmatched")),
        };
        self.metrics.record_grpc(service, method, code_label(code), self.started.elapsed().as_secs_f64());
    }
}

/// The label of a status code, as other gRPC exporters name it.
fn code_label(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "Canceled",
        Code::Unknown => "Unknown",
        Code::InvalidArgument => "InvalidArgument",
        Code::DeadlineExceeded => "DeadlineExceeded",
        Code::NotFound => "NotFound",
        Code::AlreadyExists => "AlreadyExists",
        Code::PermissionDenied => "PermissionDenied",
        Code::ResourceExhausted => "ResourceExhausted",
        Code::FailedPrecondition => "FailedPrecondition",
        Code::Aborted => "Aborted",
        Code::OutOfRange => "OutOfRange",
        Code::Unimplemented => "Unimplemented",
        Code::Internal => "Internal",
        Code::Unavailable => "Unavailable",
        Code::DataLoss => "DataLoss",
        Code::Unauthenticated => "Unauthenticated",
    }
}

/// A response body that ends its call (records it) when the status passes, the body ends, or it is dropped.
pub struct MeteredBody<B> {
    inner: B,
    call: Option<Call>,
}

impl<B: Body + Unpin> Body for MeteredBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(status) = frame.trailers_ref().and_then(|t| t.get(GRPC_STATUS)) {
                    let code = Code::from_bytes(status.as_bytes());
                    if let Some(mut call) = self.call.take() {
                        call.code = Some(code);
                    }
                }
            }
            Poll::Ready(None) => {
                if let Some(mut call) = self.call.take() {
                    call.code.get_or_insert(Code::Unknown);
                }
            }
            Poll::Ready(Some(Err(_))) | Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::convert::Infallible;

    fn counted(metrics: &Metrics, method: &str, code: &str) -> bool {
        metrics.render().lines().any(|l| {
            l.starts_with("changedet_grpc_requests_total{")
                && l.contains(&format!(r#"grpc_method="{method}""#))
                && l.contains(&format!(r#"grpc_code="{code}""#))
                && l.ends_with(" 1")
        })
    }

    fn request(path: &str) -> http::Request<tonic::body::Body> {
        http::Request::builder().uri(path).body(tonic::body::Body::empty()).unwrap()
    }

    #[tokio::test]
    async fn a_call_cut_off_before_its_answer_counts_as_cancelled() {
        let metrics = Arc::new(Metrics::new());
        let never = tower::service_fn(|_: http::Request<tonic::body::Body>| {
            std::future::pending::<Result<http::Response<tonic::body::Body>, Infallible>>()
        });
        let mut svc = MetricsLayer::new(metrics.clone()).layer(never);
        let call = svc.call(request("/changedet.v1.ChangeDetection/Detect"));
        assert!(tokio::time::timeout(std::time::Duration::from_millis(10), call).await.is_err());
        assert!(counted(&metrics, "Detect", "Canceled"), "{}", metrics.render());
    }

    #[tokio::test]
    async fn a_status_in_the_headers_is_kept_and_a_body_ending_without_one_is_unknown() {
        let metrics = Arc::new(Metrics::new());
        let answer = tower::service_fn(|r: http::Request<tonic::body::Body>| async move {
            let mut response = http::Response::new(tonic::body::Body::empty());
            if r.uri().path().ends_with("Refused") {
                response.headers_mut().insert(GRPC_STATUS, http::HeaderValue::from_static("3"));
            }
            Ok::<_, Infallible>(response)
        });
        let mut svc = MetricsLayer::new(metrics.clone()).layer(answer);
        for path in ["/changedet.v1.ReferenceMap/Refused", "/changedet.v1.ReferenceMap/Silent"] {
            let mut body = svc.call(request(path)).await.unwrap().into_body();
            while std::future::poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await.is_some() {}
        }
        assert!(counted(&metrics, "Refused", "InvalidArgument"), "{}", metrics.render());
        assert!(counted(&metrics, "Silent", "Unknown"), "{}", metrics.render());
    }
}
