//! The request time limit on both protocols: a client that stalls does not hold a worker forever. A
//! single upload is cut off with 503; a batch stream answers what it stored before the limit.

mod common;

use std::time::Duration;

use changedet::grpc::pb;
use common::{Backend, TestData, TestServer, jpeg, metadata};

async fn stalled_requests_hit_the_time_limit(backend: Backend) {
    let data = TestData::new(backend).await;
    let mut config = data.config();
    config.server.request_timeout_s = 1;
    let server = TestServer::start(config).await;
    server.create_site("lab").await;

    // HTTP: a multipart upload that sends its metadata and then stalls.
    let boundary = "stall";
    let head = format!(
        "--{boundary}\r\nContent-Disposition: form-data; name=\"metadata\"\r\n\r\n{}\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"image\"\r\n\r\n",
        metadata("a", 0, 0.0, 0.0, 0.0)
    );
    let chunks = futures::stream::unfold(0, move |step| {
        let head = head.clone();
        async move {
            match step {
                0 => Some((Ok::<_, std::io::Error>(head.into_bytes()), 1)),
                1 => {
                    tokio::time::sleep(Duration::from_secs(3)).await;
                    Some((Ok(b"late".to_vec()), 2))
                }
                _ => None,
            }
        }
    });
    let response = server
        .client
        .post(server.url("/v1/sites/lab/references"))
        .header("content-type", format!("multipart/form-data; boundary={boundary}"))
        .body(reqwest::Body::wrap_stream(chunks))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 503);
    let body: serde_json::Value = response.json().await.unwrap();
    assert!(body["error"]["message"].as_str().unwrap().contains("longer than 1 s"), "{body}");

    // gRPC: a registration stream that sends one item and then stalls.
    let first = pb::RegisterReferenceRequest {
        site_id: "lab".into(),
        run_id: "a".into(),
        index: 1,
        pose: Some(pb::Pose { x: 0.0, y: 0.0, yaw: 0.0 }),
        captured_at: "2026-12-01T10:00:00Z".into(),
        image: jpeg(16, 16, 1),
    };
    let stream = futures::stream::unfold(Some(first), |item| async move {
        match item {
            Some(item) => Some((item, None)),
            None => {
                tokio::time::sleep(Duration::from_secs(3)).await;
                None
            }
        }
    });
    // A batch answers before the limit cuts it off (tests/errors.rs has the details): the item before the
    // stall is stored and answered, the stall is the break.
    let answer = server.grpc().await.register_references(stream).await.expect("answered in time").into_inner();
    assert_eq!((answer.registered, answer.aborted.map(|a| a.code)), (1, Some("unavailable".into())));
    let (_, site) = server.get_json("/v1/sites/lab").await;
    assert_eq!(site["reference_count"], 1);
}

on_both_backends!(stalled_requests_hit_the_time_limit);
