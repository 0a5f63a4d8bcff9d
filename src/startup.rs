//! Building and running the server: load the runtime and models, open storage, build the
//! service, bind both listeners, then serve until told to stop.
//!
//! Listeners are bound in [`Application::build`], before serving, so that a
//! port conflict fails the start and tests can bind port 0 and read the
//! addresses back.

use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_stream::wrappers::TcpListenerStream;

use crate::config::Config;
use crate::inference::{Models, init_runtime};
use crate::service::{Admission, Service, Settings, TimeLimit};
use crate::storage::Storage;

/// A server with its listeners bound, ready to run.
pub struct Application {
    config: Config,
    service: Service,
    http: TcpListener,
    grpc: TcpListener,
}

impl Application {
    /// Loads ONNX Runtime and the models (each checked against its contract:
    /// a wrong one stops the start), opens and migrates storage, rebuilds the
    /// pose index and binds both listeners. Nothing is served before the
    /// models are loaded, so `/readyz` and gRPC health never report a server
    /// whose models are still loading.
    pub async fn build(config: Config) -> anyhow::Result<Self> {
        let runtime = init_runtime(&config.inference).map_err(anyhow::Error::msg)?;
        let inference = config.inference.clone();
        let models =
            tokio::task::spawn_blocking(move || Models::load(&inference)).await?.map_err(anyhow::Error::msg)?;
        let storage = Storage::open(&config.storage).await?;
        let server = &config.server;
        let admission = Admission::new(
            server.cpu_worker_count(),
            Duration::from_millis(server.admission_wait_ms),
            server.retry_after_s,
        );
        let request_timeout = Duration::from_secs(server.request_timeout_s);
        let settings = Settings {
            limits: config.limits.clone(),
            pairing: config.pairing,
            attention: config.attention,
            batch_time_limit: TimeLimit::leaving_time_to_answer(request_timeout),
        };
        let service = Service::new(storage, settings, runtime, models, admission).await?;
        let http = TcpListener::bind(config.server.http_addr)
            .await
            .with_context(|| format!("binding HTTP on {}", config.server.http_addr))?;
        let grpc = TcpListener::bind(config.server.grpc_addr)
            .await
            .with_context(|| format!("binding gRPC on {}", config.server.grpc_addr))?;
        Ok(Self { config, service, http, grpc })
    }

    /// The bound HTTP address.
    pub fn http_addr(&self) -> SocketAddr {
        self.http.local_addr().expect("bound listener has an address")
    }

    /// The bound gRPC address.
    pub fn grpc_addr(&self) -> SocketAddr {
        self.grpc.local_addr().expect("bound listener has an address")
    }

    /// The service (for tests and tools that run in-process).
    pub fn service(&self) -> &Service {
        &self.service
    }

    /// Serves both protocols until `shutdown` resolves, then drains in-flight
    /// requests for at most `server.shutdown_grace_s` and closes the database.
    pub async fn run(self, shutdown: impl Future<Output = ()> + Send + 'static) -> anyhow::Result<()> {
        let (http_addr, grpc_addr) = (self.http_addr(), self.grpc_addr());
        let server = &self.config.server;
        let timeout = Duration::from_secs(server.request_timeout_s);
        let grace = Duration::from_secs(server.shutdown_grace_s);
        let (stop_tx, stop_rx) = watch::channel(false);

        let router = crate::http::router(self.service.clone(), timeout);
        let http = axum::serve(self.http, router).with_graceful_shutdown(stopped(stop_rx.clone()));

        let (routes, health) = crate::grpc::routes(self.service.clone()).await?;
        let database_ok = database_answers(&self.service).await;
        crate::grpc::set_serving(&health, database_ok, self.service.models_loaded()).await;
        let health = tokio::spawn(report_health(self.service.clone(), health, database_ok, stop_rx.clone()));
        let grpc = tonic::transport::Server::builder()
            .timeout(timeout)
            // A watch of a quiet site sends nothing for hours: pings find a client that vanished without
            // closing its connection, whose watch would otherwise hold its place for ever.
            .http2_keepalive_interval(Some(GRPC_KEEPALIVE_INTERVAL))
            .http2_keepalive_timeout(Some(GRPC_KEEPALIVE_TIMEOUT))
            .layer(crate::grpc::MetricsLayer::new(self.service.metrics()))
            .add_routes(routes)
            .serve_with_incoming_shutdown(TcpListenerStream::new(self.grpc), stopped(stop_rx.clone()));

        let sweeper = tokio::spawn(sweep_periodically(self.service.clone(), self.config.clone(), stop_rx.clone()));
        tracing::info!(%http_addr, %grpc_addr, "changedet listening http={http_addr} grpc={grpc_addr}");

        let http = tokio::spawn(async move { http.await.context("HTTP server") });
        let grpc = tokio::spawn(async move { grpc.await.context("gRPC server") });
        shutdown.await;
        tracing::info!("shutting down");
        let _ = stop_tx.send(true);
        // Open watches would hold their connections for the whole grace period.
        self.service.end_watches();
        let drained = tokio::time::timeout(grace, async {
            let (h, g) = tokio::join!(http, grpc);
            h??;
            g??;
            anyhow::Ok(())
        })
        .await;
        sweeper.abort();
        health.abort();
        self.service.storage().db.close().await;
        match drained {
            Ok(result) => result,
            Err(_) => {
                tracing::warn!(grace_s = grace.as_secs(), "in-flight requests cut off at the end of the grace period");
                Ok(())
            }
        }
    }
}

async fn stopped(mut stop: watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// How often an idle gRPC connection is pinged, and how long the answer may take before it is closed.
const GRPC_KEEPALIVE_INTERVAL: Duration = Duration::from_secs(30);
const GRPC_KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(10);

/// How often the gRPC health service re-checks the database.
const HEALTH_PROBE_INTERVAL: Duration = Duration::from_secs(2);

/// How long a health ping may wait (a database that does not answer would otherwise hold it for the pool's
/// 10 s acquire timeout); a pool busy for this long is as good as unavailable to new work.
const HEALTH_PROBE_TIMEOUT: Duration = Duration::from_secs(3);

/// Whether the database answers a ping within [`HEALTH_PROBE_TIMEOUT`].
async fn database_answers(service: &Service) -> bool {
    tokio::time::timeout(HEALTH_PROBE_TIMEOUT, service.storage().db.ping()).await.is_ok_and(|r| r.is_ok())
}

/// Keeps gRPC health in step with readiness: the database is pinged every [`HEALTH_PROBE_INTERVAL`] and the
/// services' statuses are set whenever the answer changes from `reported`, so a load balancer that
/// watches gRPC health stops sending work while `/readyz` says 503.
async fn report_health(
    service: Service,
    reporter: tonic_health::server::HealthReporter,
    mut reported: bool,
    mut stop: watch::Receiver<bool>,
) {
    let mut tick = tokio::time::interval(HEALTH_PROBE_INTERVAL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stop.wait_for(|s| *s) => return,
        }
        let database_ok = database_answers(&service).await;
        if database_ok != reported {
            tracing::warn!(database_ok, "gRPC health follows the database");
            crate::grpc::set_serving(&reporter, database_ok, service.models_loaded()).await;
            reported = database_ok;
        }
    }
}

async fn sweep_periodically(service: Service, config: Config, mut stop: watch::Receiver<bool>) {
    let mut tick = tokio::time::interval(Duration::from_secs(config.storage.sweep_interval_s));
    loop {
        tokio::select! {
            _ = tick.tick() => {
                if let Err(e) = service.sweep(&config.storage).await {
                    tracing::warn!(error = %e, "orphan sweep failed");
                }
            }
            _ = stop.changed() => return,
        }
    }
}
