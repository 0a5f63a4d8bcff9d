//! Logs (tracing) and Prometheus metrics (HTTP requests here; gRPC calls through `grpc::metrics`;
//! detections, by outcome and per stage, from the service, since both protocols and every detection call
//! shape end there).
//!
//! Metrics live in a registry owned by each server's service rather than in a global one, so that several
//! servers in one test process do not share counters.

use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;
use prometheus::{HistogramOpts, HistogramVec, IntCounterVec, IntGauge, Opts, Registry, TextEncoder};

use crate::config::{LogConfig, LogFormat};

/// Installs the global tracing subscriber (once; later calls are no-ops).
pub fn init_tracing(config: &LogConfig) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&config.filter));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = match config.format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}

/// Latency buckets, seconds, of both protocols' request histograms.
const LATENCY_BUCKETS: [f64; 13] = [0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

/// A server's metrics: both protocols' calls, the open watches, the detections.
pub struct Metrics {
    registry: Registry,
    requests: IntCounterVec,
    latency: HistogramVec,
    grpc_calls: IntCounterVec,
    grpc_latency: HistogramVec,
    watches_open: IntGauge,
    detections: IntCounterVec,
    detection_stages: HistogramVec,
}

impl Metrics {
    /// Registers the metrics in a fresh registry.
    pub fn new() -> Self {
        let registry = Registry::new();
        let labels = ["method", "route", "status"];
        let requests = IntCounterVec::new(
            Opts::new("changedet_http_requests_total", "HTTP requests answered, by route and status"),
            &labels,
        )
        .expect("valid metric");
        let latency = HistogramVec::new(
            HistogramOpts::new("changedet_http_request_duration_seconds", "HTTP request latency, by route and status")
                .buckets(LATENCY_BUCKETS.to_vec()),
            &labels,
        )
        .expect("valid metric");
        let grpc_labels = ["grpc_service", "grpc_method", "grpc_code"];
        let grpc_calls = IntCounterVec::new(
            Opts::new("changedet_grpc_requests_total", "gRPC calls ended, by service, method and status code"),
            &grpc_labels,
        )
        .expect("valid metric");
        let grpc_latency = HistogramVec::new(
            HistogramOpts::new(
                "changedet_grpc_request_duration_seconds",
                "gRPC call duration (a stream's from its request to its end), by service, method and status code",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &grpc_labels,
        )
        .expect("valid metric");
        let watches_open =
            IntGauge::new("changedet_watches_open", "Change watches (SSE and gRPC) open now").expect("valid metric");
        registry.register(Box::new(watches_open.clone())).expect("unique metric");
        let detections = IntCounterVec::new(
            Opts::new(
                "changedet_detections_total",
                "Detection requests the service ran, by outcome: stored, or the error code (no_reference, overloaded, ...)",
            ),
            &["outcome"],
        )
        .expect("valid metric");
        let detection_stages = HistogramVec::new(
            HistogramOpts::new(
                "changedet_detection_stage_duration_seconds",
                "Time of each stage of the stored detections (their timings' stages; total: up to the database insert)",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &["stage"],
        )
        .expect("valid metric");
        for metric in [&requests, &grpc_calls, &detections] {
            registry.register(Box::new(metric.clone())).expect("unique metric");
        }
        for metric in [&latency, &grpc_latency, &detection_stages] {
            registry.register(Box::new(metric.clone())).expect("unique metric");
        }
        Self { registry, requests, latency, grpc_calls, grpc_latency, watches_open, detections, detection_stages }
    }

    /// Counts one ended detection request by `outcome` and, for a stored one, observes its stage `timings`
    /// (stage name, milliseconds).
    pub fn record_detection<'a>(&self, outcome: &'static str, timings: impl IntoIterator<Item = (&'a str, f64)>) {
        self.detections.with_label_values(&[outcome]).inc();
        for (stage, ms) in timings {
            self.detection_stages.with_label_values(&[stage]).observe(ms / 1000.0);
        }
    }

    /// Counts and times one ended gRPC call.
    pub fn record_grpc(&self, service: &str, method: &str, code: &str, seconds: f64) {
        let labels = [service, method, code];
        self.grpc_calls.with_label_values(&labels).inc();
        self.grpc_latency.with_label_values(&labels).observe(seconds);
    }

    /// Sets how many change watches are open (read from the service when the metrics are scraped).
    pub fn set_watches_open(&self, open: usize) {
        self.watches_open.set(i64::try_from(open).unwrap_or(i64::MAX));
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        TextEncoder::new()
            .encode_to_string(&self.registry.gather())
            .unwrap_or_else(|e| format!("# metrics encoding failed: {e}\n"))
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

/// The method as a label: a client may send any token as its method, so only the standard ones are
/// their own label and every other is `other` (one series per invented method would grow without bound).
fn method_label(method: &http::Method) -> &str {
    use http::Method;
    let standard = [
        Method::GET,
        Method::HEAD,
        Method::POST,
        Method::PUT,
        Method::DELETE,
        Method::PATCH,
        Method::OPTIONS,
        Method::CONNECT,
        Method::TRACE,
    ];
    if standard.contains(method) { method.as_str() } else { "other" }
}

/// Middleware: counts and times every request by its route template.
pub async fn track_http(State(metrics): State<std::sync::Arc<Metrics>>, request: Request, next: Next) -> Response {
    let started = Instant::now();
    let method = method_label(request.method()).to_owned();
    let route =
        request.extensions().get::<MatchedPath>().map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let response = next.run(request).await;
    let status = response.status().as_u16().to_string();
    let labels = [method.as_str(), route.as_str(), status.as_str()];
    metrics.requests.with_label_values(&labels).inc();
    metrics.latency.with_label_values(&labels).observe(started.elapsed().as_secs_f64());
    response
}
