//! The reference map end to end, over HTTP and gRPC, on SQLite and PostgreSQL.

mod common;

use changedet::grpc::pb;
use common::{Backend, SseReader, TestData, TestServer, jpeg, metadata, stored_detection};
use serde_json::json;

/// A site with a straight run "a" of 30 frames along +x every 0.2 m, and a
/// run "b" of 5 frames along the same line facing the other way.
async fn seeded(backend: Backend) -> (TestData, TestServer) {
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    server.create_site("lab").await;
    for i in 0..30u32 {
        let (status, body) =
            server.register("lab", metadata("a", i.into(), f64::from(i) * 0.2, 0.0, 0.0), jpeg(64, 48, i)).await;
        assert_eq!(status, 201, "{body}");
    }
    for i in 0..5u32 {
        let (status, body) = server
            .register(
                "lab",
                metadata("b", i.into(), f64::from(i) * 0.2, 0.02, std::f64::consts::PI),
                jpeg(64, 48, 100 + i),
            )
            .await;
        assert_eq!(status, 201, "{body}");
    }
    (data, server)
}

async fn sites_are_created_listed_and_fetched(backend: Backend) {
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    server.create_site("alpha").await;
    let mut grpc = server.grpc().await;
    let created = grpc
        .create_site(pb::CreateSiteRequest { id: "beta".into(), name: "Beta floor".into(), camera: None })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(created.name, "Beta floor");
    let (status, listed) = server.get_json("/v1/sites").await;
    assert_eq!(status, 200);
    let ids: Vec<&str> = listed["sites"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["alpha", "beta"]);
    let via_grpc = grpc.list_sites(pb::ListSitesRequest {}).await.unwrap().into_inner();
    assert_eq!(via_grpc.sites.len(), 2);
    let (status, beta) = server.get_json("/v1/sites/beta").await;
    assert_eq!((status, beta["name"].as_str()), (200, Some("Beta floor")));
    let alpha = grpc.get_site(pb::GetSiteRequest { site_id: "alpha".into() }).await.unwrap().into_inner();
    assert_eq!(alpha.reference_count, 0);
}

async fn references_are_listed_queried_fetched_and_deleted(backend: Backend) {
    let (_data, server) = seeded(backend).await;
    let mut grpc = server.grpc().await;

    let (status, page) = server.get_json("/v1/sites/lab/references?run_id=a&limit=20").await;
    assert_eq!(status, 200);
    assert_eq!(page["references"].as_array().unwrap().len(), 20);
    let token = page["next_page_token"].as_str().unwrap().to_owned();
    let rest = grpc
        .list_references(pb::ListReferencesRequest {
            site_id: "lab".into(),
            run_id: "a".into(),
            limit: 20,
            page_token: token,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(rest.references.len(), 10);
    assert!(rest.next_page_token.is_empty());
    assert_eq!(rest.references[0].index, 20);

    let (_, near) = server.get_json("/v1/sites/lab/references/near?x=1.0&y=0&radius_m=0.25").await;
    let near_ids: Vec<u64> =
        near["references"].as_array().unwrap().iter().map(|n| n["reference"]["index"].as_u64().unwrap()).collect();
    assert_eq!(&near_ids[..1], &[5], "{near}");
    let grpc_near = grpc
        .query_references(pb::QueryReferencesRequest {
            site_id: "lab".into(),
            x: 1.0,
            y: 0.0,
            radius_m: 0.25,
            limit: 0,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(grpc_near.references.len(), near_ids.len());
    assert!(grpc_near.references.windows(2).all(|w| w[0].distance_m <= w[1].distance_m));

    let first = &page["references"][0];
    let id = first["id"].as_str().unwrap();
    let image_url = server.url(&format!("/v1/sites/lab/references/{id}/image"));
    let image = server.client.get(&image_url).send().await.unwrap();
    assert_eq!(image.headers()["content-type"], "image/jpeg");
    assert_eq!(image.headers()["cache-control"], "private, max-age=31536000, immutable");
    let etag = image.headers()["etag"].to_str().unwrap().to_owned();
    assert_eq!(etag, format!("\"{id}\""));
    assert_eq!(image.bytes().await.unwrap().to_vec(), jpeg(64, 48, 0));
    // A stored image never changes: a conditional request naming its tag is answered 304 without it.
    let again = server.client.get(&image_url).header("if-none-match", format!("W/\"x\", {etag}")).send().await.unwrap();
    assert_eq!((again.status().as_u16(), again.headers()["etag"].to_str().unwrap()), (304, etag.as_str()));
    assert!(again.bytes().await.unwrap().is_empty());
    let other = server.client.get(&image_url).header("if-none-match", "\"another\"").send().await.unwrap();
    assert_eq!(other.status(), 200);
    let unknown = uuid::Uuid::new_v4();
    let gone = server.client.get(server.url(&format!("/v1/sites/lab/references/{unknown}/image")));
    let gone = gone.header("if-none-match", "*").send().await.unwrap();
    assert_eq!(gone.status(), 404, "a conditional request for what does not exist is still 404");
    let via_grpc = grpc
        .get_reference_image(pb::GetReferenceImageRequest { site_id: "lab".into(), reference_id: id.into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(via_grpc.image, jpeg(64, 48, 0));
    assert_eq!(via_grpc.reference.unwrap().width, 64);

    let (_, runs) = server.get_json("/v1/sites/lab/runs").await;
    assert_eq!(runs["runs"][0]["reference_count"], 30);
    assert_eq!(runs["runs"][1]["last_index"], 4);

    let deleted = server.client.delete(server.url("/v1/sites/lab/runs/b")).send().await.unwrap();
    assert_eq!(deleted.json::<serde_json::Value>().await.unwrap()["deleted"], 5);
    let again = grpc.delete_run(pb::DeleteRunRequest { site_id: "lab".into(), run_id: "b".into() }).await.unwrap_err();
    assert_eq!(again.code(), tonic::Code::NotFound);
    let site = grpc.get_site(pb::GetSiteRequest { site_id: "lab".into() }).await.unwrap().into_inner();
    assert_eq!(site.reference_count, 30);
}

async fn pairing_returns_the_sequence_on_both_protocols(backend: Backend) {
    let (_data, server) = seeded(backend).await;
    let (status, http) =
        server.post_json("/v1/sites/lab/pair", json!({"pose": {"x": 2.01, "y": 0.1, "yaw": 0.005}})).await;
    assert_eq!(status, 200, "{http}");
    assert_eq!(http["rule"], "yaw");
    assert_eq!(http["matched"]["reference"]["index"], 10);
    let indices: Vec<u64> =
        http["sequence"].as_array().unwrap().iter().map(|r| r["reference"]["index"].as_u64().unwrap()).collect();
    assert_eq!(indices, (0..=20).collect::<Vec<_>>());

    let mut grpc = server.grpc().await;
    let reply = grpc
        .pair(pb::PairRequest {
            site_id: "lab".into(),
            pose: Some(pb::Pose { x: 2.01, y: 0.1, yaw: 0.005 }),
            options: None,
        })
        .await
        .unwrap()
        .into_inner();
    let matched = reply.matched.unwrap();
    assert_eq!(matched.reference.unwrap().id, http["matched"]["reference"]["id"].as_str().unwrap());
    assert!((matched.distance_m - http["matched"]["distance_m"].as_f64().unwrap()).abs() < 1e-12);
    assert_eq!(reply.sequence.len(), 21);

    // Facing the other way, the robot gets run "b"; T = 1 is clipped at its start.
    let options = pb::PairingOptions { sequence_half_length: Some(1), ..Default::default() };
    let reply = grpc
        .pair(pb::PairRequest {
            site_id: "lab".into(),
            pose: Some(pb::Pose { x: 0.0, y: 0.0, yaw: -179.9f64.to_radians() }),
            options: Some(options),
        })
        .await
        .unwrap()
        .into_inner();
    let runs: Vec<(String, u64)> =
        reply.sequence.iter().map(|p| p.reference.as_ref().map(|r| (r.run_id.clone(), r.index)).unwrap()).collect();
    assert_eq!(runs, [("b".to_string(), 0), ("b".to_string(), 1)]);

    // Too far: refused with the distance found.
    let (status, err) =
        server.post_json("/v1/sites/lab/pair", json!({"pose": {"x": 20.0, "y": 0.0, "yaw": 0.0}})).await;
    assert_eq!(status, 422);
    assert!(err["error"]["message"].as_str().unwrap().contains("14.200 m"), "{err}");
    let status = grpc
        .pair(pb::PairRequest {
            site_id: "lab".into(),
            pose: Some(pb::Pose { x: 20.0, y: 0.0, yaw: 0.0 }),
            options: None,
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::FailedPrecondition);
    assert!(status.message().contains("14.200 m"));
    // ... unless the request widens the limit.
    let (status, _) = server
        .post_json(
            "/v1/sites/lab/pair",
            json!({"pose": {"x": 20.0, "y": 0.0, "yaw": 0.0}, "options": {"max_distance_m": 15.0}}),
        )
        .await;
    assert_eq!(status, 200);
}

async fn batches_report_each_item(backend: Backend) {
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    server.create_site("lab").await;
    let mut form = reqwest::multipart::Form::new();
    for (i, image) in [jpeg(32, 32, 1), b"not an image".to_vec(), jpeg(32, 32, 2)].into_iter().enumerate() {
        form = form
            .text("metadata", metadata("r", i as u64, i as f64, 0.0, 0.0).to_string())
            .part("image", reqwest::multipart::Part::bytes(image));
    }
    form = form
        .text("metadata", metadata("r", 0, 9.0, 0.0, 0.0).to_string())
        .part("image", reqwest::multipart::Part::bytes(jpeg(32, 32, 3)));
    let r = server.client.post(server.url("/v1/sites/lab/references/batch")).multipart(form).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!((body["registered"].as_u64(), body["failed"].as_u64()), (Some(2), Some(2)), "{body}");
    assert_eq!(body["results"][1]["error"]["code"], "bad_image");
    assert_eq!(body["results"][3]["error"]["code"], "already_exists");

    let items = (0..3u32).map(|i| pb::RegisterReferenceRequest {
        site_id: "lab".into(),
        run_id: "g".into(),
        index: u64::from(i % 2),
        pose: Some(pb::Pose { x: f64::from(i), y: 1.0, yaw: 0.0 }),
        captured_at: "2026-12-01T10:00:00Z".into(),
        image: jpeg(32, 32, 10 + i),
    });
    let mut grpc = server.grpc().await;
    let reply = grpc.register_references(tokio_stream::iter(items.collect::<Vec<_>>())).await.unwrap().into_inner();
    assert_eq!((reply.registered, reply.failed), (2, 1));
    match &reply.results[2].outcome {
        Some(pb::item_result::Outcome::Error(e)) => assert_eq!(e.code, "already_exists"),
        other => panic!("expected an error, got {other:?}"),
    }
    let (_, site) = server.get_json("/v1/sites/lab").await;
    assert_eq!(site["reference_count"], 4);
}

async fn batch_items_beyond_the_limit_are_refused_not_stored(backend: Backend) {
    let data = TestData::new(backend).await;
    let mut config = data.config();
    config.limits.max_batch_items = 2;
    let server = TestServer::start(config).await;
    server.create_site("lab").await;
    let items: Vec<_> = (0..3u32)
        .map(|i| pb::RegisterReferenceRequest {
            site_id: "lab".into(),
            run_id: "g".into(),
            index: i.into(),
            pose: Some(pb::Pose { x: f64::from(i), y: 0.0, yaw: 0.0 }),
            captured_at: "2026-12-01T10:00:00Z".into(),
            image: jpeg(16, 16, i),
        })
        .collect();
    let reply = server.grpc().await.register_references(tokio_stream::iter(items)).await.unwrap().into_inner();
    assert_eq!((reply.registered, reply.failed), (2, 1));
    match &reply.results[2].outcome {
        Some(pb::item_result::Outcome::Error(e)) => assert_eq!(e.code, "too_many_items"),
        other => panic!("expected too_many_items, got {other:?}"),
    }
}

/// A robot camera as the API takes it (OpenCV / ROS convention).
fn camera_json() -> serde_json::Value {
    json!({"width": 640, "height": 480, "fx": 512.0, "fy": 511.25, "cx": 319.5, "cy": 239.5,
           "height_m": 0.9, "pitch_rad": 0.2617993877991494})
}

async fn sites_keep_the_camera_they_were_created_with(backend: Backend) {
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    let (status, created) = server.post_json("/v1/sites", json!({"id": "robots", "camera": camera_json()})).await;
    assert_eq!(status, 201, "{created}");
    assert_eq!(created["camera"], camera_json());
    let (_, fetched) = server.get_json("/v1/sites/robots").await;
    assert_eq!(fetched["camera"], camera_json(), "every value comes back as it was sent, to the last bit");
    let mut grpc = server.grpc().await;
    let via_grpc = grpc.get_site(pb::GetSiteRequest { site_id: "robots".into() }).await.unwrap().into_inner();
    let camera = via_grpc.camera.expect("the camera is kept");
    assert_eq!((camera.width, camera.fy, camera.pitch_rad), (Some(640), Some(511.25), Some(0.2617993877991494)));
    let made = grpc
        .create_site(pb::CreateSiteRequest { id: "grpc-robots".into(), name: String::new(), camera: Some(camera) })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(made.camera, Some(camera));
    let (_, over_http) = server.get_json("/v1/sites/grpc-robots").await;
    assert_eq!(over_http["camera"], camera_json());
    // A site without a camera says nothing of one.
    server.create_site("plain").await;
    let (_, plain) = server.get_json("/v1/sites/plain").await;
    assert!(plain.get("camera").is_none(), "{plain}");
    assert_eq!(grpc.get_site(pb::GetSiteRequest { site_id: "plain".into() }).await.unwrap().into_inner().camera, None);

    // A camera out of range is refused by field on both protocols, and no site is stored.
    let mut bad = camera_json();
    bad["fx"] = json!(-512.0);
    let (status, body) = server.post_json("/v1/sites", json!({"id": "bad", "camera": bad})).await;
    assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_argument")), "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("camera.fx: must be in [64, 64000] pixels, got -512"));
    // Over gRPC every field must be set: an unset cx would otherwise read as 0, a valid but wrong value.
    for (unset, field) in [
        (pb::Camera { cx: None, ..camera }, "camera.cx: is required"),
        (pb::Camera { pitch_rad: None, ..camera }, "camera.pitch_rad: is required"),
        (pb::Camera { fx: Some(-512.0), ..camera }, "camera.fx: must be in [64, 64000] pixels"),
    ] {
        let refused = grpc
            .create_site(pb::CreateSiteRequest { id: "bad".into(), name: String::new(), camera: Some(unset) })
            .await
            .unwrap_err();
        assert_eq!(refused.code(), tonic::Code::InvalidArgument, "{refused:?}");
        assert!(refused.message().contains(field), "{refused:?}");
    }
    // A camera missing a field, or with one the API does not know, is a malformed body.
    let mut missing = camera_json();
    missing.as_object_mut().unwrap().remove("pitch_rad");
    let mut extra = camera_json();
    extra["k1"] = json!(0.1);
    for (camera, says) in [(missing, "missing field `pitch_rad`"), (extra, "unknown field `k1`")] {
        let (status, body) = server.post_json("/v1/sites", json!({"id": "bad", "camera": camera})).await;
        assert_eq!(status, 400, "{body}");
        assert!(body["error"]["message"].as_str().unwrap().contains(says), "{body}");
    }
    let (status, _) = server.get_json("/v1/sites/bad").await;
    assert_eq!(status, 404, "a refused site is not stored");
}

async fn site_names_are_limited_in_length_and_free_of_control_characters(backend: Backend) {
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    let longest = "é".repeat(200);
    let (status, site) = server.post_json("/v1/sites", json!({"id": "long", "name": longest})).await;
    assert_eq!((status, site["name"].as_str()), (201, Some(longest.as_str())), "{site}");
    let too_long = "é".repeat(201);
    for (id, name, says) in [
        ("toolong", too_long.as_str(), "at most 200 characters"),
        ("nul", "a\u{0}b", "U+0000 at character 2"),
        ("newline", "two\nlines", "U+000A at character 4"),
    ] {
        let (status, body) = server.post_json("/v1/sites", json!({"id": id, "name": name})).await;
        assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_argument")), "{body}");
        assert!(body["error"]["message"].as_str().unwrap().contains(says), "{body}");
        let refused = server
            .grpc()
            .await
            .create_site(pb::CreateSiteRequest { id: id.into(), name: name.into(), camera: None })
            .await
            .unwrap_err();
        assert_eq!(refused.code(), tonic::Code::InvalidArgument, "{refused:?}");
        assert!(refused.message().contains(says), "{refused:?}");
        let (status, _) = server.get_json(&format!("/v1/sites/{id}")).await;
        assert_eq!(status, 404, "a refused site is not stored");
    }
}

async fn operations_endpoints_answer(backend: Backend) {
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    let health = server.client.get(server.url("/healthz")).send().await.unwrap();
    assert_eq!(health.status(), 200);
    let (status, ready) = server.get_json("/readyz").await;
    assert_eq!(status, 200, "{ready}");
    assert_eq!(ready["database"], "ok");
    assert!(ready["onnxruntime"]["build_info"].as_str().unwrap().contains("ORT Build Info"), "{ready}");
    let (_, spec) = server.get_json("/openapi.json").await;
    assert!(spec["paths"]["/v1/sites/{site_id}/pair"]["post"].is_object());
    openapi_parameters_are_where_the_paths_say(&spec);
    server.get_json("/v1/sites/nope").await;
    let metrics = server.client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(
        metrics.lines().any(|l| l.starts_with("changedet_http_requests_total")
            && l.contains(r#"route="/v1/sites/{site_id}""#)
            && l.contains(r#"status="404""#)),
        "{metrics}"
    );
    assert!(metrics.contains("changedet_http_request_duration_seconds_bucket"));
    let invented = reqwest::Method::from_bytes(b"M123Q").unwrap();
    let odd = server.client.request(invented, server.url("/healthz")).send().await.unwrap();
    assert_eq!(odd.status(), 405);
    let metrics = server.client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(!metrics.contains("M123Q"), "a method a client made up must not become a label: {metrics}");
    assert!(
        metrics.lines().any(|l| l.starts_with("changedet_http_requests_total")
            && l.contains(r#"method="other""#)
            && l.contains(r#"status="405""#)),
        "{metrics}"
    );

    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    for service in ["", "changedet.v1.ReferenceMap"] {
        let reply =
            health.check(tonic_health::pb::HealthCheckRequest { service: service.into() }).await.unwrap().into_inner();
        assert_eq!(reply.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    }
    grpc_calls_are_counted_by_method_and_code(&server, channel).await;
}

/// Every path parameter of the OpenAPI document is in its path template and every template variable is a
/// declared path parameter; the query parameters are declared `in: query` (a generated client needs both).
fn openapi_parameters_are_where_the_paths_say(spec: &serde_json::Value) {
    let mut queries = Vec::new();
    for (path, operations) in spec["paths"].as_object().unwrap() {
        let variables: Vec<&str> = path.split('/').filter_map(|s| s.strip_prefix('{')?.strip_suffix('}')).collect();
        for (method, operation) in operations.as_object().unwrap() {
            let parameters = operation["parameters"].as_array().cloned().unwrap_or_default();
            let declared: Vec<String> = parameters
                .iter()
                .filter(|p| p["in"] == "path")
                .map(|p| p["name"].as_str().unwrap().to_owned())
                .collect();
            for name in &declared {
                assert!(
                    variables.contains(&name.as_str()),
                    "{method} {path}: path parameter {name} not in the template"
                );
            }
            for variable in &variables {
                assert!(declared.iter().any(|d| d == variable), "{method} {path}: {{{variable}}} is not declared");
            }
            queries.extend(parameters.iter().filter(|p| p["in"] == "query").map(|p| format!("{path}?{}", p["name"])));
        }
    }
    for expected in
        [r#"/v1/sites/{site_id}/references?"page_token""#, r#"/v1/sites/{site_id}/references/near?"radius_m""#]
    {
        assert!(queries.iter().any(|q| q == expected), "{expected} not a query parameter: {queries:?}");
    }
}

/// `/metrics` counts gRPC calls too: unary answers, a refusal, a client stream, an unknown method.
async fn grpc_calls_are_counted_by_method_and_code(server: &TestServer, channel: tonic::transport::Channel) {
    let mut grpc = server.grpc().await;
    let missing = grpc.get_site(pb::GetSiteRequest { site_id: "absent".into() }).await.unwrap_err();
    assert_eq!(missing.code(), tonic::Code::NotFound);
    grpc.create_site(pb::CreateSiteRequest { id: "metered".into(), name: "Metered".into(), camera: None })
        .await
        .unwrap();
    let item = pb::RegisterReferenceRequest {
        site_id: "metered".into(),
        run_id: "a".into(),
        index: 0,
        pose: Some(pb::Pose { x: 0.0, y: 0.0, yaw: 0.0 }),
        captured_at: "2026-12-01T10:00:00Z".into(),
        image: jpeg(16, 16, 0),
    };
    grpc.register_references(tokio_stream::iter(vec![item])).await.unwrap();
    let mut raw = tonic::client::Grpc::new(channel);
    raw.ready().await.unwrap();
    let unknown = raw
        .unary::<pb::ListSitesRequest, pb::ListSitesResponse, _>(
            tonic::Request::new(pb::ListSitesRequest {}),
            "/changedet.v1.Nowhere/Missing".parse().unwrap(),
            tonic_prost::ProstCodec::default(),
        )
        .await
        .unwrap_err();
    assert_eq!(unknown.code(), tonic::Code::Unimplemented);

    let expected = [
        ("grpc.health.v1.Health", "Check", "OK", 2),
        ("changedet.v1.ReferenceMap", "GetSite", "NotFound", 1),
        ("changedet.v1.ReferenceMap", "CreateSite", "OK", 1),
        ("changedet.v1.ReferenceMap", "RegisterReferences", "OK", 1),
        ("unmatched", "unmatched", "Unimplemented", 1),
    ];
    let counted = |metrics: &str, (service, method, code, n): (&str, &str, &str, u32)| {
        metrics.lines().any(|l| {
            l.starts_with("changedet_grpc_requests_total{")
                && l.contains(&format!(r#"grpc_service="{service}""#))
                && l.contains(&format!(r#"grpc_method="{method}""#))
                && l.contains(&format!(r#"grpc_code="{code}""#))
                && l.ends_with(&format!(" {n}"))
        })
    };
    // A call is recorded as its response ends on the server, which may be a moment after the client has it.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    loop {
        let metrics = server.client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
        if expected.iter().all(|&e| counted(&metrics, e)) {
            assert!(metrics.contains("changedet_grpc_request_duration_seconds_bucket"), "{metrics}");
            assert!(!metrics.contains("Nowhere"), "an unknown path must not become a label: {metrics}");
            break;
        }
        assert!(std::time::Instant::now() < deadline, "expected {expected:?} in\n{metrics}");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}

async fn reflection_v1_lists_the_services(backend: Backend) {
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut client = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = client.server_reflection_info(tokio_stream::iter([request])).await.unwrap().into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else { panic!("{reply:?}") };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"changedet.v1.ReferenceMap".to_string()), "{names:?}");
    assert!(names.contains(&"grpc.health.v1.Health".to_string()), "{names:?}");
}

on_both_backends!(
    reflection_v1_lists_the_services,
    sites_are_created_listed_and_fetched,
    sites_keep_the_camera_they_were_created_with,
    references_are_listed_queried_fetched_and_deleted,
    pairing_returns_the_sequence_on_both_protocols,
    batches_report_each_item,
    batch_items_beyond_the_limit_are_refused_not_stored,
    operations_endpoints_answer,
    site_names_are_limited_in_length_and_free_of_control_characters,
    changes_are_listed_newest_first_filtered_and_paged,
    changes_are_watched_as_they_are_stored,
    a_watch_that_falls_behind_reads_back_what_it_missed,
);

async fn changes_are_listed_newest_first_filtered_and_paged(backend: Backend) {
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    server.create_site("lab").await;
    server.create_site("other").await;
    // Minutes 0..12, two detections sharing each even minute's time (ties are ordered by id).
    let mut stored = Vec::new();
    for minute in 0..12u32 {
        let copies = if minute % 2 == 0 { 2 } else { 1 };
        for _ in 0..copies {
            let d = stored_detection("lab", minute, f64::from(minute) / 12.0, f64::from(minute));
            server.service.storage().db.insert_detection(&d).await.unwrap();
            stored.push(d);
        }
    }
    server.service.storage().db.insert_detection(&stored_detection("other", 5, 0.9, 5.0)).await.unwrap();
    let mut newest_first = stored.clone();
    newest_first.sort_by_key(|d| std::cmp::Reverse((d.captured_at, d.id.to_string())));
    let expected: Vec<String> = newest_first.iter().map(|d| d.id.to_string()).collect();

    // Every page of 5 over HTTP, then over gRPC: each change once, newest first.
    let ids = |page: &serde_json::Value| -> Vec<String> {
        page["changes"].as_array().unwrap().iter().map(|c| c["id"].as_str().unwrap().to_owned()).collect()
    };
    let (mut walked, mut token) = (Vec::new(), String::new());
    loop {
        let (status, page) = server.get_json(&format!("/v1/sites/lab/changes?limit=5&page_token={token}")).await;
        assert_eq!(status, 200, "{page}");
        walked.extend(ids(&page));
        match page["next_page_token"].as_str() {
            Some(next) => token = next.to_owned(),
            None => break,
        }
    }
    assert_eq!(walked, expected);
    let mut grpc = changedet::grpc::pb::change_detection_client::ChangeDetectionClient::connect(format!(
        "http://{}",
        server.grpc_addr
    ))
    .await
    .unwrap();
    let (mut walked, mut token) = (Vec::new(), String::new());
    loop {
        let request =
            pb::ListChangesRequest { site_id: "lab".into(), page_token: token, limit: 7, ..Default::default() };
        let page = grpc.list_changes(request).await.unwrap().into_inner();
        walked.extend(page.changes.iter().map(|c| c.id.clone()));
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    assert_eq!(walked, expected);

    // Filters: capture time (since inclusive, until exclusive), confidence, where the robot was.
    for (query, expected) in [
        ("since=2026-12-02T09:04:00Z&until=2026-12-02T09:08:00Z", 2 + 1 + 2 + 1),
        ("min_confidence=0.75", 1 + 2 + 1),
        ("x_min=2&x_max=3.5", 2 + 1),
        ("since=2026-12-02T10:04:00%2B01:00&x_max=6", 2 + 1 + 2),
    ] {
        let (status, page) = server.get_json(&format!("/v1/sites/lab/changes?limit=1000&{query}")).await;
        assert_eq!(status, 200, "{query}: {page}");
        assert_eq!(page["changes"].as_array().unwrap().len(), expected, "{query}: {page}");
    }
    let request = pb::ListChangesRequest { site_id: "lab".into(), min_confidence: Some(0.75), ..Default::default() };
    assert_eq!(grpc.list_changes(request).await.unwrap().into_inner().changes.len(), 4);

    // Bad filters name their field on both protocols; an unknown site is 404 / NOT_FOUND.
    for (query, field) in [
        ("since=yesterday", "since"),
        ("since=2026-12-02T09:08:00Z&until=2026-12-02T09:04:00Z", "until"),
        ("min_confidence=1.5", "min_confidence"),
        ("x_min=5&x_max=1", "x_max"),
        ("y_min=1e9", "y_min"),
        ("limit=1001", "limit"),
        ("page_token=nope", "page_token"),
    ] {
        let (status, body) = server.get_json(&format!("/v1/sites/lab/changes?{query}")).await;
        assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_argument")), "{query}: {body}");
        assert!(
            body["error"]["message"].as_str().unwrap().starts_with(&format!("invalid {field}:")),
            "{query}: {body}"
        );
    }
    let refused = grpc
        .list_changes(pb::ListChangesRequest { site_id: "lab".into(), since: "yesterday".into(), ..Default::default() })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), tonic::Code::InvalidArgument, "{refused:?}");
    let (status, _) = server.get_json("/v1/sites/nowhere/changes").await;
    assert_eq!(status, 404);
    let (status, body) = server.get_json("/v1/sites/lab/changes?colour=red").await;
    assert_eq!(status, 400, "{body}");
}

async fn changes_are_watched_as_they_are_stored(backend: Backend) {
    use tokio_stream::StreamExt;
    let data = TestData::new(backend).await;
    let mut config = data.config();
    config.limits.max_watches = 4;
    let server = TestServer::start(config).await;
    server.create_site("lab").await;
    server.create_site("other").await;
    let watch = |query: &str| server.client.get(server.url(&format!("/v1/sites/lab/changes/watch{query}"))).send();
    let mut grpc = pb::change_detection_client::ChangeDetectionClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap();
    let grpc_watch =
        |after: &str| pb::WatchChangesRequest { site_id: "lab".into(), after: after.into(), ..Default::default() };

    // Two watches from now on: SSE filtered by confidence and place, gRPC without filters.
    let mut confident = SseReader::new(watch("?min_confidence=0.5&x_max=4.5").await.unwrap());
    let mut every = grpc.watch_changes(grpc_watch("")).await.unwrap().into_inner();
    let store = |d: changedet::domain::Detection| {
        let service = server.service.clone();
        async move {
            service.storage().db.insert_detection(&d).await.unwrap();
            d.id.to_string()
        }
    };
    let d1 = store(stored_detection("lab", 1, 0.9, 1.0)).await;
    let d2 = store(stored_detection("lab", 2, 0.2, 2.0)).await;
    let _elsewhere = store(stored_detection("other", 3, 0.9, 3.0)).await;
    let d4 = store(stored_detection("lab", 4, 0.8, 4.0)).await;
    // In the order stored; the filtered-out and the other site's never come (d4 follows them).
    assert_eq!(confident.next_change().await, d1);
    assert_eq!(confident.next_change().await, d4);
    let mut received = Vec::new();
    for _ in 0..3 {
        received.push(every.next().await.unwrap().unwrap().id);
    }
    assert_eq!(received, [d1.clone(), d2.clone(), d4.clone()]);

    // Resuming: SSE's Last-Event-ID (which replaces `after`), gRPC's `after`: what was stored after that
    // change comes first, then new changes.
    let resumed = server
        .client
        .get(server.url("/v1/sites/lab/changes/watch?after=not-looked-at"))
        .header("Last-Event-ID", &d1)
        .send()
        .await
        .unwrap();
    let mut resumed = SseReader::new(resumed);
    assert_eq!(resumed.next_change().await, d2);
    assert_eq!(resumed.next_change().await, d4);
    let mut resumed_grpc = grpc.watch_changes(grpc_watch(&d2)).await.unwrap().into_inner();
    assert_eq!(resumed_grpc.next().await.unwrap().unwrap().id, d4);
    let d5 = store(stored_detection("lab", 5, 0.7, 5.0)).await;
    let d6 = store(stored_detection("lab", 6, 0.7, 4.2)).await;
    assert_eq!(resumed.next_change().await, d5);
    assert_eq!(resumed_grpc.next().await.unwrap().unwrap().id, d5);
    // x = 5 is outside the first watch's rectangle.
    assert_eq!(confident.next_change().await, d6);
    assert_eq!(every.next().await.unwrap().unwrap().id, d5);
    assert_eq!(every.next().await.unwrap().unwrap().id, d6);

    // Four watches are open, the limit: a fifth is refused on both protocols, with a retry hint.
    let metrics = server.client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.lines().any(|l| l == "changedet_watches_open 4"), "{metrics}");
    let refused = watch("").await.unwrap();
    assert_eq!(refused.status(), 503);
    assert_eq!(refused.headers()["retry-after"], "1");
    let body: serde_json::Value = refused.json().await.unwrap();
    assert_eq!(body["error"]["code"], "too_many_watches", "{body}");
    let status = grpc.watch_changes(grpc_watch("")).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
    assert_eq!(status.metadata().get("retry-after").unwrap(), "1");
    // A client that goes frees its place.
    drop(resumed);
    let mut again = None;
    for _ in 0..100 {
        let r = watch("").await.unwrap();
        if r.status() == 200 {
            again = Some(SseReader::new(r));
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    let mut again = again.expect("a watch is accepted once another client has gone");

    // Refusals before anything is sent: the field at fault is named. A malformed request is refused as
    // such even while every watch is taken.
    let (got, body) = server.get_json("/v1/sites/lab/changes/watch?after=nope").await;
    assert_eq!((got, body["error"]["code"].as_str()), (400, Some("invalid_argument")), "{body}");
    drop(resumed_grpc);
    // The server notices the gRPC client's going in its own time; the cases below need a free place.
    for _ in 0..100 {
        if server.service.open_watches() < 4 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    assert!(server.service.open_watches() < 4, "the dropped gRPC watch still holds its place");
    let unknown = uuid::Uuid::new_v4();
    for (path, status, code) in [
        ("/v1/sites/nowhere/changes/watch", 404, "not_found"),
        ("/v1/sites/lab/changes/watch?after=nope", 400, "invalid_argument"),
        (&format!("/v1/sites/lab/changes/watch?after={unknown}"), 404, "not_found"),
        ("/v1/sites/lab/changes/watch?min_confidence=2", 400, "invalid_argument"),
        ("/v1/sites/lab/changes/watch?x_min=3&x_max=1", 400, "invalid_argument"),
        ("/v1/sites/lab/changes/watch?colour=red", 400, "malformed_request"),
    ] {
        let (got, body) = server.get_json(path).await;
        assert_eq!((got, body["error"]["code"].as_str()), (status, Some(code)), "{path}: {body}");
    }
    let (_, body) = server.get_json("/v1/sites/lab/changes/watch?after=nope").await;
    assert!(body["error"]["message"].as_str().unwrap().starts_with("invalid after:"), "{body}");
    let refused = server
        .client
        .get(server.url("/v1/sites/lab/changes/watch"))
        .header("Last-Event-ID", "nope")
        .send()
        .await
        .unwrap();
    let body: serde_json::Value = refused.json().await.unwrap();
    assert!(body["error"]["message"].as_str().unwrap().starts_with("invalid Last-Event-ID:"), "{body}");
    let (status, body) = server.post_json("/v1/sites/lab/changes/watch", json!({})).await;
    assert_eq!((status, body["error"]["code"].as_str()), (405, Some("method_not_allowed")), "{body}");
    for (request, code) in [
        (pb::WatchChangesRequest { site_id: "nowhere".into(), ..Default::default() }, tonic::Code::NotFound),
        (grpc_watch("nope"), tonic::Code::InvalidArgument),
        (grpc_watch(&unknown.to_string()), tonic::Code::NotFound),
        (
            pb::WatchChangesRequest { site_id: "lab".into(), y_min: Some(f64::NAN), ..Default::default() },
            tonic::Code::InvalidArgument,
        ),
    ] {
        let refused = grpc.watch_changes(request).await.unwrap_err();
        assert_eq!(refused.code(), code, "{refused:?}");
    }

    // Shutting down ends every watch with `unavailable` instead of holding the server for its grace period.
    server.stop().await;
    for reader in [&mut confident, &mut again] {
        let last = reader.next().await.expect("an error event");
        assert_eq!(last.event, "error", "{last:?}");
        assert!(last.data.contains("\"unavailable\""), "{last:?}");
        assert!(reader.next().await.is_none());
    }
    let ended = every.next().await.unwrap().unwrap_err();
    assert_eq!(ended.code(), tonic::Code::Unavailable, "{ended:?}");
}

async fn a_watch_that_falls_behind_reads_back_what_it_missed(backend: Backend) {
    use tokio_stream::StreamExt;
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    server.create_site("lab").await;
    // HTTP/2's smallest windows, so that a client that does not read holds back the server at once.
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .initial_stream_window_size(65_535)
        .initial_connection_window_size(65_535)
        .connect()
        .await
        .unwrap();
    let mut grpc = pb::change_detection_client::ChangeDetectionClient::new(channel);
    let request = pb::WatchChangesRequest { site_id: "lab".into(), ..Default::default() };
    let mut watch = grpc.watch_changes(request).await.unwrap().into_inner();
    // Not read while they are stored: more than the feed's 1024, the watch's 16 and what the windows hold,
    // so the watch falls behind the feed.
    let mut stored = std::collections::HashSet::new();
    for i in 0..1500u32 {
        let mut d = stored_detection("lab", i % 60, 0.9, 1.0);
        d.created_at = changedet::domain::now();
        server.service.storage().db.insert_detection(&d).await.unwrap();
        stored.insert(d.id.to_string());
    }
    let mut received = std::collections::HashSet::new();
    while received.len() < stored.len() {
        let change = tokio::time::timeout(std::time::Duration::from_secs(30), watch.next())
            .await
            .expect("a change within 30 s")
            .unwrap()
            .unwrap();
        assert!(received.insert(change.id.clone()), "{} came twice", change.id);
    }
    assert_eq!(received, stored);
    server.stop().await;
}
