//! Durability: what was registered answers the same after a restart, and the
//! sweeper removes only blobs that no row references.

mod common;

use common::{Backend, TestData, TestServer, files_below, jpeg, metadata};
use serde_json::json;

async fn pairing_answers_the_same_after_a_restart(backend: Backend) {
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    server.create_site("hall").await;
    for i in 0..15u32 {
        let yaw = if i % 2 == 0 { 0.0 } else { 0.3 };
        let (status, _) =
            server.register("hall", metadata("r1", i.into(), f64::from(i) * 0.3, 0.0, yaw), jpeg(32, 24, i)).await;
        assert_eq!(status, 201);
    }
    let queries = [
        json!({"pose": {"x": 1.0, "y": 0.05, "yaw": 0.0}}),
        json!({"pose": {"x": 2.9, "y": -0.1, "yaw": 0.31}, "options": {"sequence_half_length": 3}}),
        json!({"pose": {"x": 4.2, "y": 0.0, "yaw": 0.15}}),
    ];
    let mut before = Vec::new();
    for q in &queries {
        before.push(server.post_json("/v1/sites/hall/pair", q.clone()).await);
    }
    server.stop().await;

    let server = TestServer::start(data.config()).await;
    for (q, expected) in queries.iter().zip(&before) {
        assert_eq!(&server.post_json("/v1/sites/hall/pair", q.clone()).await, expected);
    }
    assert_eq!(before[0].0, 200);
    // The restarted index also takes new registrations and deletions.
    let (status, _) = server.register("hall", metadata("r2", 0, 1.0, 0.05, 0.0), jpeg(32, 24, 99)).await;
    assert_eq!(status, 201);
    let (_, paired) = server.post_json("/v1/sites/hall/pair", queries[0].clone()).await;
    assert_eq!(paired["matched"]["reference"]["run_id"], "r2");
    server.client.delete(server.url("/v1/sites/hall/runs/r2")).send().await.unwrap();
    assert_eq!(server.post_json("/v1/sites/hall/pair", queries[0].clone()).await, before[0]);
}

async fn sweeper_removes_only_orphans(backend: Backend) {
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    server.create_site("hall").await;
    for i in 0..3u32 {
        server.register("hall", metadata("keep", i.into(), f64::from(i), 0.0, 0.0), jpeg(16, 16, i)).await;
        server.register("hall", metadata("drop", i.into(), f64::from(i), 1.0, 0.0), jpeg(16, 16, 10 + i)).await;
    }
    // The same image in both runs: shared blob, must survive the deletion.
    server.register("hall", metadata("drop", 9, 5.0, 1.0, 0.0), jpeg(16, 16, 0)).await;
    // A blob left by an interrupted registration (written, never committed).
    let orphan = data.blob_dir().join("images/00/00deadbeef");
    std::fs::create_dir_all(orphan.parent().unwrap()).unwrap();
    std::fs::write(&orphan, b"left over").unwrap();
    let count = |kind: &str| files_below(&data.blob_dir().join(kind)).len();
    // Six distinct images (one shared) and the orphan; one descriptor blob per distinct image.
    assert_eq!((count("images"), count("descriptors")), (7, 6));

    // Young blobs are protected by the grace period.
    assert_eq!(server.service.storage().sweep_orphans(std::time::Duration::from_secs(3600)).await.unwrap(), 0);
    server.client.delete(server.url("/v1/sites/hall/runs/drop")).send().await.unwrap();
    assert_eq!(server.sweep_now().await, 7);
    assert_eq!((count("images"), count("descriptors")), (3, 3));
    let (_, page) = server.get_json("/v1/sites/hall/references").await;
    for reference in page["references"].as_array().unwrap() {
        let id = reference["id"].as_str().unwrap();
        let image =
            server.client.get(server.url(&format!("/v1/sites/hall/references/{id}/image"))).send().await.unwrap();
        assert_eq!(image.status(), 200);
    }
}

on_both_backends!(pairing_answers_the_same_after_a_restart, sweeper_removes_only_orphans);

/// gRPC health of one service, as a load balancer sees it.
async fn health_of(server: &TestServer, service: &str) -> i32 {
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    health.check(tonic_health::pb::HealthCheckRequest { service: service.into() }).await.unwrap().into_inner().status
}

/// Waits (at most 60 s: a ping of a cut-off database waits out the pool's acquire timeout) until the
/// reference map's gRPC health is `status`.
async fn await_health(server: &TestServer, status: tonic_health::pb::health_check_response::ServingStatus) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while health_of(server, "changedet.v1.ReferenceMap").await != status as i32 {
        assert!(std::time::Instant::now() < deadline, "gRPC health never became {status:?}");
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    }
}

/// A PostgreSQL server that cannot be reached (here: the connections to it cut) makes requests 503 /
/// UNAVAILABLE, not 500 / INTERNAL, without the cause in the answer; readiness and gRPC health say so;
/// once it is back, the same server serves again with nothing lost.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_that_cannot_be_reached_is_unavailable_until_it_is_back() {
    use tonic_health::pb::health_check_response::ServingStatus;
    if !common::postgres_available().await {
        return;
    }
    let proxy = common::CuttableProxy::start("127.0.0.1:5432").await;
    let data = TestData::new(Backend::Postgres).await;
    let mut config = data.config();
    config.storage.database_url = through(&proxy, &data);
    assert_ne!(config.storage.database_url, data.database_url, "the proxy is in the path");
    let server = TestServer::start(config).await;
    server.create_site("lab").await;
    await_health(&server, ServingStatus::Serving).await;

    proxy.cut();
    let (status, body) = server.get_json("/v1/sites/lab").await;
    assert_eq!((status, body["error"]["code"].as_str()), (503, Some("unavailable")), "{body}");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains("retry later") && !message.contains("127.0.0.1"), "{message}");
    let refused =
        server.grpc().await.get_site(changedet::grpc::pb::GetSiteRequest { site_id: "lab".into() }).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::Unavailable, "{refused:?}");
    let (status, ready) = server.get_json("/readyz").await;
    assert_eq!(status, 503, "{ready}");
    assert!(ready["database"].as_str().unwrap().starts_with("unavailable") && !ready.to_string().contains("127.0.0.1"));
    await_health(&server, ServingStatus::NotServing).await;

    proxy.restore();
    await_health(&server, ServingStatus::Serving).await;
    let (status, site) = server.get_json("/v1/sites/lab").await;
    assert_eq!(status, 200, "{site}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_watch_hears_of_another_replicas_changes_and_of_those_its_lost_listener_missed() {
    if !common::postgres_available().await {
        return;
    }
    let data = TestData::new(Backend::Postgres).await;
    let writer = TestServer::start(data.config()).await;
    writer.create_site("lab").await;
    let proxy = common::CuttableProxy::start("127.0.0.1:5432").await;
    let mut config = data.config();
    config.storage.database_url = through(&proxy, &data);
    let watcher = TestServer::start(config).await;
    let response = watcher.client.get(watcher.url("/v1/sites/lab/changes/watch")).send().await.unwrap();
    let mut watch = common::SseReader::new(response);
    let store = |minute| {
        let service = writer.service.clone();
        async move {
            let mut d = common::stored_detection("lab", minute, 0.9, 1.0);
            // Stored now, as the detection path stamps it: reading back starts from the watch's clock.
            d.created_at = changedet::domain::now();
            service.storage().db.insert_detection(&d).await.unwrap();
            d.id.to_string()
        }
    };

    // Stored by the other replica: heard through PostgreSQL.
    let first = store(1).await;
    assert_eq!(watch.next_change().await, first);

    // Stored while the watching replica cannot reach PostgreSQL: its notification is lost, and the
    // listener's reconnection makes it good from the database, without repeating the first.
    proxy.cut();
    let missed = store(2).await;
    proxy.restore();
    assert_eq!(watch.next_change().await, missed);
    let after = store(3).await;
    assert_eq!(watch.next_change().await, after);
    watcher.stop().await;
    writer.stop().await;
}

async fn pair_at(server: &TestServer, x: f64) -> (u16, serde_json::Value) {
    server.post_json("/v1/sites/lab/pair", json!({"pose": {"x": x, "y": 0.0, "yaw": 0.0}})).await
}

/// The run and index of the reference a pairing matched, if it matched one.
fn matched((status, body): (u16, serde_json::Value)) -> Option<(String, u64)> {
    (status == 200).then(|| {
        let reference = &body["matched"]["reference"];
        (reference["run_id"].as_str().unwrap().to_owned(), reference["index"].as_u64().unwrap())
    })
}

/// The indices of the references within 10 m of (1, 0), sorted.
async fn indices_near(server: &TestServer) -> Vec<u64> {
    let (status, near) = server.get_json("/v1/sites/lab/references/near?x=1&y=0&radius_m=10").await;
    assert_eq!(status, 200, "{near}");
    let mut indices: Vec<u64> =
        near["references"].as_array().unwrap().iter().map(|n| n["reference"]["index"].as_u64().unwrap()).collect();
    indices.sort_unstable();
    indices
}

/// Polls `probe` every 50 ms until it returns `Some`, for at most `within` (a notification's delay is
/// milliseconds; a reconnection takes about a second).
async fn eventually<T, F: std::future::Future<Output = Option<T>>>(
    what: &str,
    within: std::time::Duration,
    mut probe: impl FnMut() -> F,
) -> T {
    let deadline = tokio::time::Instant::now() + within;
    loop {
        if let Some(found) = probe().await {
            return found;
        }
        assert!(tokio::time::Instant::now() < deadline, "{what} within {within:?}");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}

/// `data`'s PostgreSQL URL, pointed at `proxy` instead of the server.
fn through(proxy: &common::CuttableProxy, data: &TestData) -> String {
    data.database_url.replace("127.0.0.1:5432", &proxy.addr.to_string())
}

const SECONDS_10: std::time::Duration = std::time::Duration::from_secs(10);

/// A server on `data`'s PostgreSQL schema that reaches it through `proxy`, in plain text so that the proxy
/// can tell its listening connection from the others.
async fn behind(proxy: &common::CuttableProxy, data: &TestData) -> TestServer {
    let mut config = data.config();
    config.storage.database_url = format!("{}&sslmode=disable", through(proxy, data));
    TestServer::start(config).await
}

/// Replicas share one reference map: a site created, references registered and a run deleted through one
/// replica reach the pairing of another that started before them, and the replica that made an edit has
/// it when its request returns; edits made while the other's database listener was cut off are made good
/// when it reconnects.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_pairs_with_what_another_registered_and_forgets_what_it_deleted() {
    if !common::postgres_available().await {
        return;
    }
    let data = TestData::new(Backend::Postgres).await;
    let proxy = common::CuttableProxy::start("127.0.0.1:5432").await;
    let reader = behind(&proxy, &data).await;
    // The writer hears its own edits back late, so that an answer given before its index has them shows.
    let slow = common::CuttableProxy::start("127.0.0.1:5432").await;
    let writer = behind(&slow, &data).await;
    assert_eq!(slow.delay_listeners(std::time::Duration::from_millis(300)), 1);

    // Each edit returns once the writer heard it back, not at the 5 s limit of that wait.
    let quick = |started: std::time::Instant| assert!(started.elapsed().as_secs_f64() < 3.0, "{:?}", started.elapsed());
    let started = std::time::Instant::now();
    writer.create_site("lab").await;
    quick(started);
    assert_eq!(writer.get_json("/v1/sites/lab/runs").await.0, 200, "the writer reads its own site at once");
    eventually("the other replica's site", SECONDS_10, || async {
        (reader.get_json("/v1/sites/lab/runs").await.0 == 200).then_some(())
    })
    .await;
    for i in 0..5u32 {
        let started = std::time::Instant::now();
        let (status, _) =
            writer.register("lab", metadata("r1", i.into(), f64::from(i), 0.0, 0.0), jpeg(32, 24, i)).await;
        assert_eq!(status, 201);
        quick(started);
        assert_eq!(matched(pair_at(&writer, f64::from(i) + 0.1).await), Some(("r1".to_owned(), i.into())));
    }
    eventually("the other replica's references", SECONDS_10, || async {
        (indices_near(&reader).await == [0, 1, 2, 3, 4]).then_some(())
    })
    .await;
    assert_eq!(matched(pair_at(&reader, 2.1).await), Some(("r1".to_owned(), 2)));

    let started = std::time::Instant::now();
    let deleted = writer.client.delete(writer.url("/v1/sites/lab/runs/r1")).send().await.unwrap();
    assert_eq!(deleted.status(), 200);
    quick(started);
    assert_eq!(pair_at(&writer, 2.1).await.0, 422, "the writer forgets its deletion at once");
    // Until the reader hears of it, a pairing may find the run in its index and not in SQL: 503, retry.
    let refused = eventually("the deletion on the other replica", SECONDS_10, || async {
        let (status, body) = pair_at(&reader, 2.1).await;
        (status == 422).then_some(body)
    })
    .await;
    assert!(refused["error"]["message"].as_str().unwrap().contains("has no references"), "{refused}");

    // Edited while the reader's listener is cut off: its notifications are lost, its reconnection reloads.
    proxy.cut();
    writer.create_site("annex").await;
    for i in 0..3u32 {
        writer.register("lab", metadata("r2", i.into(), f64::from(i), 0.0, 0.0), jpeg(32, 24, 10 + i)).await;
    }
    proxy.restore();
    let found =
        eventually("the edits missed while cut off", SECONDS_10, || async { matched(pair_at(&reader, 1.1).await) })
            .await;
    assert_eq!(found, ("r2".to_owned(), 1));
    // A reload adds new sites before it swaps any site's references.
    assert_eq!(reader.get_json("/v1/sites/annex/runs").await.0, 200);
    for server in [&writer, &reader] {
        assert_eq!(indices_near(server).await, [0, 1, 2]);
    }
    reader.stop().await;
    writer.stop().await;
}

/// A listener connection that dies without a reset (a partition that drops packets, a forgetful NAT) is
/// found by the listener's liveness check after a quiet spell and replaced; the edits it missed are
/// reloaded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_listener_whose_connection_dies_silently_is_replaced() {
    if !common::postgres_available().await {
        return;
    }
    let data = TestData::new(Backend::Postgres).await;
    let proxy = common::CuttableProxy::start("127.0.0.1:5432").await;
    let reader = behind(&proxy, &data).await;
    let writer = TestServer::start(data.config()).await;
    writer.create_site("lab").await;
    eventually("the other replica's site", SECONDS_10, || async {
        (reader.get_json("/v1/sites/lab/runs").await.0 == 200).then_some(())
    })
    .await;

    assert_eq!(proxy.freeze_listeners(), 1, "the reader's one listening connection");
    let (status, _) = writer.register("lab", metadata("r1", 0, 0.0, 0.0, 0.0), jpeg(32, 24, 1)).await;
    assert_eq!(status, 201);
    // Ten quiet seconds, five for the check to fail, one to reconnect.
    let found = eventually("the edit missed by the silent connection", 3 * SECONDS_10, || async {
        matched(pair_at(&reader, 0.1).await)
    })
    .await;
    assert_eq!(found, ("r1".to_owned(), 0));
    reader.stop().await;
    writer.stop().await;
}
