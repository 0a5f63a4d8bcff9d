//! The integration-test harness: starts the real server (both listeners on
//! port 0) on SQLite in a temporary directory or on PostgreSQL in a fresh
//! schema, and hands out HTTP and gRPC clients.
#![allow(dead_code)]

use std::io::Cursor;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use changedet::config::Config;
use changedet::grpc::pb::reference_map_client::ReferenceMapClient;
use changedet::startup::Application;
use tempfile::TempDir;
use tokio::sync::oneshot;
use tonic::transport::Channel;

/// PostgreSQL used by the tests (trust auth on this machine).
pub fn postgres_url() -> String {
    std::env::var("CHANGEDET_TEST_POSTGRES_URL").unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into())
}

/// The SQL engine a test runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// Generates one `#[tokio::test]` per backend for each listed async fn
/// taking a [`Backend`].
#[macro_export]
macro_rules! on_both_backends {
    ($($name:ident),* $(,)?) => {
        mod sqlite {
            $( #[tokio::test(flavor = "multi_thread", worker_threads = 2)] async fn $name() { super::$name($crate::common::Backend::Sqlite).await } )*
        }
        mod postgres {
            $( #[tokio::test(flavor = "multi_thread", worker_threads = 2)] async fn $name() {
                if $crate::common::postgres_available().await { super::$name($crate::common::Backend::Postgres).await }
            } )*
        }
    };
}

/// Whether PostgreSQL answers. Under CI (`CI` set) its absence fails the
/// test loudly; elsewhere the test is skipped with a warning.
pub async fn postgres_available() -> bool {
    let reachable =
        tokio::time::timeout(std::time::Duration::from_secs(5), tokio::net::TcpStream::connect("127.0.0.1:5432"))
            .await
            .is_ok_and(|r| r.is_ok());
    if !reachable {
        if std::env::var_os("CI").is_some() {
            panic!("PostgreSQL is not reachable on 127.0.0.1:5432, and CI needs it");
        }
        eprintln!("WARNING: PostgreSQL not reachable on 127.0.0.1:5432; skipping the PostgreSQL variant");
    }
    reachable
}

/// Drops the schemas of test runs older than an hour (tests never share
/// schemas, so an old one belongs to a finished run).
async fn drop_stale_schemas(pool: &sqlx::PgPool, now: u64) {
    let names: Vec<(String,)> =
        sqlx::query_as("SELECT nspname::text FROM pg_namespace WHERE nspname LIKE 'changedet_test_%'")
            .fetch_all(pool)
            .await
            .unwrap();
    for (name,) in names {
        let created: Option<u64> = name.split('_').nth(2).and_then(|t| t.parse().ok());
        if created.is_some_and(|t| t + 3600 < now) {
            let _ = sqlx::query(&format!("DROP SCHEMA IF EXISTS {name} CASCADE")).execute(pool).await;
        }
    }
}

/// Where a test server keeps its data, kept across restarts.
pub struct TestData {
    pub dir: TempDir,
    pub database_url: String,
}

impl TestData {
    /// Fresh storage on `backend`: a temporary SQLite file, or a new schema.
    pub async fn new(backend: Backend) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let database_url = match backend {
            Backend::Sqlite => format!("sqlite://{}/changedet.db", dir.path().display()),
            Backend::Postgres => {
                let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs();
                let schema = format!("changedet_test_{now}_{}", uuid::Uuid::new_v4().simple());
                let pool = sqlx::PgPool::connect(&postgres_url()).await.expect("PostgreSQL connection");
                drop_stale_schemas(&pool, now).await;
                sqlx::query(&format!("CREATE SCHEMA {schema}")).execute(&pool).await.unwrap();
                pool.close().await;
                format!("{}?options=-c%20search_path%3D{schema}", postgres_url())
            }
        };
        Self { dir, database_url }
    }

    pub fn blob_dir(&self) -> PathBuf {
        self.dir.path().join("blobs")
    }

    /// The configuration of a server on this data, listening on port 0.
    pub fn config(&self) -> Config {
        let mut config = Config::defaults();
        config.server.http_addr = "127.0.0.1:0".parse().unwrap();
        config.server.grpc_addr = "127.0.0.1:0".parse().unwrap();
        config.server.shutdown_grace_s = 5;
        // Detection in a debug build on a loaded 2-core machine can take seconds.
        config.server.request_timeout_s = 300;
        config.storage.database_url = self.database_url.clone();
        config.storage.blob_dir = self.blob_dir();
        config.storage.max_connections = 4;
        config
    }
}

/// A running server.
pub struct TestServer {
    pub http: String,
    pub service: changedet::service::Service,
    pub grpc_addr: SocketAddr,
    pub client: reqwest::Client,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
}

impl TestServer {
    /// Starts a server with `config`.
    pub async fn start(config: Config) -> Self {
        let app = Application::build(config).await.expect("server starts");
        let http = format!("http://{}", app.http_addr());
        let grpc_addr = app.grpc_addr();
        let service = app.service().clone();
        let (stop, stopped) = oneshot::channel();
        let task = tokio::spawn(app.run(async {
            let _ = stopped.await;
        }));
        Self { http, service, grpc_addr, client: reqwest::Client::new(), stop: Some(stop), task: Some(task) }
    }

    /// Stops the server and waits until it has closed its listeners and database.
    pub async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        self.task.take().unwrap().await.unwrap().unwrap();
    }

    /// Removes orphan blobs now, with no grace period.
    pub async fn sweep_now(&self) -> usize {
        self.service.storage().sweep_orphans(std::time::Duration::ZERO).await.unwrap()
    }

    pub async fn grpc(&self) -> ReferenceMapClient<Channel> {
        ReferenceMapClient::connect(format!("http://{}", self.grpc_addr)).await.unwrap()
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.http)
    }

    /// Creates a site over HTTP.
    pub async fn create_site(&self, id: &str) {
        let r = self
            .client
            .post(self.url("/v1/sites"))
            .json(&serde_json::json!({"id": id, "name": id}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    }

    /// Registers a reference over HTTP; returns the status and JSON body.
    pub async fn register(&self, site: &str, metadata: serde_json::Value, image: Vec<u8>) -> (u16, serde_json::Value) {
        let form = reqwest::multipart::Form::new()
            .part(
                "metadata",
                reqwest::multipart::Part::text(metadata.to_string()).mime_str("application/json").unwrap(),
            )
            .part("image", reqwest::multipart::Part::bytes(image).file_name("frame"));
        let r =
            self.client.post(self.url(&format!("/v1/sites/{site}/references"))).multipart(form).send().await.unwrap();
        (r.status().as_u16(), r.json().await.unwrap())
    }

    /// GET as JSON.
    pub async fn get_json(&self, path: &str) -> (u16, serde_json::Value) {
        let r = self.client.get(self.url(path)).send().await.unwrap();
        (r.status().as_u16(), r.json().await.unwrap())
    }

    /// POST JSON.
    pub async fn post_json(&self, path: &str, body: serde_json::Value) -> (u16, serde_json::Value) {
        let r = self.client.post(self.url(path)).json(&body).send().await.unwrap();
        (r.status().as_u16(), r.json().await.unwrap())
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

/// Registration metadata as JSON.
pub fn metadata(run: &str, index: u64, x: f64, y: f64, yaw: f64) -> serde_json::Value {
    serde_json::json!({"run_id": run, "index": index, "pose": {"x": x, "y": y, "yaw": yaw}, "captured_at": "2026-12-01T10:00:00Z"})
}

/// A small JPEG whose content depends on `seed` (distinct blobs).
pub fn jpeg(width: u32, height: u32, seed: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x * 7 + seed * 13) as u8, (y * 5 + seed * 3) as u8, ((x + y + seed) * 11) as u8])
    });
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

/// A small PNG.
pub fn png(width: u32, height: u32) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    image::RgbImage::new(width, height).write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// A valid PNG signature and header claiming `width`×`height` pixels, with
/// almost no data: a decompression bomb's shape.
pub fn png_claiming(width: u32, height: u32) -> Vec<u8> {
    let mut bytes = png(1, 1);
    bytes[16..20].copy_from_slice(&width.to_be_bytes());
    bytes[20..24].copy_from_slice(&height.to_be_bytes());
    let crc = crc32fast::hash(&bytes[12..29]);
    bytes[29..33].copy_from_slice(&crc.to_be_bytes());
    bytes
}

/// Files below a directory (the blob store's content).
pub fn files_below(dir: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                stack.push(path);
            } else {
                found.push(path);
            }
        }
    }
    found.sort();
    found
}

/// A TCP proxy in front of a real server (PostgreSQL) that a test can cut, as a network partition or a
/// database restart would: [`CuttableProxy::cut`] resets every open connection and closes new ones at once;
/// [`CuttableProxy::restore`] lets connections through again. [`CuttableProxy::freeze_listeners`] silences
/// the open connections that listen for notifications without closing them, as a partition that sends no
/// reset does, and [`CuttableProxy::delay_listeners`] holds back what the server sends them (their traffic
/// must be plain text: `sslmode=disable`).
pub struct CuttableProxy {
    pub addr: SocketAddr,
    cut: std::sync::Arc<std::sync::atomic::AtomicBool>,
    connections: std::sync::Arc<std::sync::Mutex<Vec<ProxiedConnection>>>,
    accept: tokio::task::JoinHandle<()>,
}

/// One connection through a [`CuttableProxy`].
struct ProxiedConnection {
    task: tokio::task::AbortHandle,
    /// Whether the client has sent `LISTEN`.
    listening: std::sync::Arc<std::sync::atomic::AtomicBool>,
    freeze: std::sync::Arc<tokio::sync::Notify>,
    /// How long each chunk from the server is held back, milliseconds.
    delay_ms: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl CuttableProxy {
    /// Listens on a free loopback port and forwards to `upstream`.
    pub async fn start(upstream: &str) -> Self {
        use std::sync::Arc;
        use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let cut = Arc::new(AtomicBool::new(false));
        let connections = Arc::new(std::sync::Mutex::new(Vec::new()));
        let (upstream, is_cut, open) = (upstream.to_owned(), cut.clone(), connections.clone());
        let accept = tokio::spawn(async move {
            while let Ok((mut client, _)) = listener.accept().await {
                if is_cut.load(Ordering::SeqCst) {
                    continue; // dropped: the client's connection closes at once
                }
                let upstream = upstream.clone();
                let listening = Arc::new(AtomicBool::new(false));
                let freeze = Arc::new(tokio::sync::Notify::new());
                let delay_ms = Arc::new(AtomicU64::new(0));
                let (marks, frozen, delay) = (listening.clone(), freeze.clone(), delay_ms.clone());
                let task = tokio::spawn(async move {
                    let Ok(mut server) = tokio::net::TcpStream::connect(&upstream).await else { return };
                    let (mut from_client, mut to_client) = client.split();
                    let (mut from_server, mut to_server) = server.split();
                    let upward = pump(&mut from_client, &mut to_server, |chunk| {
                        if chunk.windows(6).any(|w| w == b"LISTEN") {
                            marks.store(true, Ordering::SeqCst);
                        }
                        std::future::ready(())
                    });
                    let downward = pump(&mut from_server, &mut to_client, |_| {
                        let held = std::time::Duration::from_millis(delay.load(Ordering::SeqCst));
                        async move {
                            if !held.is_zero() {
                                tokio::time::sleep(held).await;
                            }
                        }
                    });
                    tokio::select! {
                        _ = async { tokio::join!(upward, downward) } => {}
                        // Both sockets stay open and nothing more passes, until the test ends.
                        _ = frozen.notified() => std::future::pending::<()>().await,
                    }
                });
                open.lock().unwrap().push(ProxiedConnection { task: task.abort_handle(), listening, freeze, delay_ms });
            }
        });
        Self { addr, cut, connections, accept }
    }

    /// Breaks every open connection and refuses new ones.
    pub fn cut(&self) {
        self.cut.store(true, std::sync::atomic::Ordering::SeqCst);
        for connection in self.connections.lock().unwrap().drain(..) {
            connection.task.abort();
        }
    }

    /// Lets connections through again.
    pub fn restore(&self) {
        self.cut.store(false, std::sync::atomic::Ordering::SeqCst);
    }

    /// Silences every open connection that has sent `LISTEN`, leaving it open; returns how many. Connections
    /// made later pass as usual.
    pub fn freeze_listeners(&self) -> usize {
        self.each_listening(|c| c.freeze.notify_one())
    }

    /// Holds back each chunk that the server sends an open connection that has sent `LISTEN` by `delay`;
    /// returns how many such connections there are.
    pub fn delay_listeners(&self, delay: std::time::Duration) -> usize {
        self.each_listening(|c| c.delay_ms.store(delay.as_millis() as u64, std::sync::atomic::Ordering::SeqCst))
    }

    /// Does `act` to every open connection that has sent `LISTEN`; returns how many there are.
    fn each_listening(&self, act: impl Fn(&ProxiedConnection)) -> usize {
        let connections = self.connections.lock().unwrap();
        connections.iter().filter(|c| c.listening.load(std::sync::atomic::Ordering::SeqCst)).map(act).count()
    }
}

/// Copies `from` to `to` chunk by chunk until `from` ends, awaiting `before_passing` on each chunk first.
async fn pump<F: std::future::Future<Output = ()>>(
    from: &mut (impl tokio::io::AsyncRead + Unpin),
    to: &mut (impl tokio::io::AsyncWrite + Unpin),
    mut before_passing: impl FnMut(&[u8]) -> F,
) -> std::io::Result<()> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut buf = vec![0u8; 16 * 1024];
    loop {
        let n = from.read(&mut buf).await?;
        if n == 0 {
            return to.shutdown().await;
        }
        before_passing(&buf[..n]).await;
        to.write_all(&buf[..n]).await?;
    }
}

impl Drop for CuttableProxy {
    fn drop(&mut self) {
        self.cut();
        self.accept.abort();
    }
}

/// A stored detection as the detection path writes it (its blobs are not needed to list it).
pub fn stored_detection(site: &str, minute: u32, confidence: f64, x: f64) -> changedet::domain::Detection {
    use changedet::domain::{Detection, PairedFrame, Pose, RunId, SiteId, StageSwitches};
    let at = chrono::DateTime::parse_from_rfc3339(&format!("2026-12-02T09:{minute:02}:00Z")).unwrap().to_utc();
    Detection {
        id: uuid::Uuid::new_v4(),
        site: SiteId::parse(site).unwrap(),
        pose: Pose::new(x, 0.0, 0.0).unwrap(),
        captured_at: at,
        created_at: at,
        width: 64,
        height: 48,
        reference: PairedFrame {
            id: uuid::Uuid::new_v4(),
            run: RunId::parse("a").unwrap(),
            index: 0,
            distance_m: 0.1,
            yaw_difference_deg: 0.0,
        },
        sequence: vec![],
        stages: StageSwitches { warp: true, attention: true, uncertainty: false },
        polarity: changedet::vision::attention::Polarity::Unexplained,
        threshold: 0.5,
        regions: vec![],
        changed_pixels: 0,
        frame_confidence: confidence,
        timings: vec![],
        models: vec![],
        live_key: "images/00/live".into(),
        mask_key: "images/00/mask".into(),
        probability_key: "images/00/probability".into(),
    }
}

/// A Server-Sent Events response read event by event.
pub struct SseReader {
    body: std::pin::Pin<Box<dyn futures::Stream<Item = reqwest::Result<bytes::Bytes>> + Send>>,
    buffer: Vec<u8>,
}

/// One server-sent event.
#[derive(Debug, Clone)]
pub struct SseEvent {
    pub event: String,
    pub id: Option<String>,
    pub data: String,
}

impl SseReader {
    /// Reads `response`, which must be a 200 `text/event-stream`.
    pub fn new(response: reqwest::Response) -> Self {
        assert_eq!(response.status(), 200);
        assert_eq!(response.headers()["content-type"], "text/event-stream");
        Self { body: Box::pin(response.bytes_stream()), buffer: Vec::new() }
    }

    /// The next event, comments skipped; `None` once the stream has ended. Panics after 30 s without one
    /// (keep-alive comments do not count).
    pub async fn next(&mut self) -> Option<SseEvent> {
        use futures::StreamExt;
        let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(30);
        loop {
            if let Some(end) = self.buffer.windows(2).position(|w| w == b"\n\n") {
                let block = String::from_utf8(self.buffer.drain(..end + 2).collect()).unwrap();
                let mut event = SseEvent { event: "message".into(), id: None, data: String::new() };
                let mut fields = 0;
                for line in block.lines().filter(|l| !l.starts_with(':') && !l.is_empty()) {
                    let (field, value) = line.split_once(':').unwrap_or((line, ""));
                    let value = value.strip_prefix(' ').unwrap_or(value).to_owned();
                    fields += 1;
                    match field {
                        "event" => event.event = value,
                        "id" => event.id = Some(value),
                        "data" if event.data.is_empty() => event.data = value,
                        "data" => event.data = format!("{}\n{value}", event.data),
                        _ => {}
                    }
                }
                if fields > 0 {
                    return Some(event);
                }
                continue;
            }
            let chunk = tokio::time::timeout_at(deadline, self.body.next()).await.expect("an event within 30 s");
            match chunk {
                Some(bytes) => self.buffer.extend_from_slice(&bytes.unwrap()),
                None => return None,
            }
        }
    }

    /// The next event, which must be a change: its id.
    pub async fn next_change(&mut self) -> String {
        let event = self.next().await.expect("a change before the end of the stream");
        assert_eq!(event.event, "change", "{event:?}");
        let change: serde_json::Value = serde_json::from_str(&event.data).unwrap();
        assert_eq!(change["id"].as_str(), event.id.as_deref(), "{event:?}");
        event.id.unwrap()
    }
}
