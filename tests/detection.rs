//! Detection end to end through the running server, on simulator data: a
//! data set is rendered once per test binary, the references near its live
//! frames are registered over HTTP, and live frames are sent over HTTP and
//! gRPC.

mod common;

use std::sync::OnceLock;

use base64::Engine;
use changedet::grpc::pb;
use changedet::grpc::pb::change_detection_client::ChangeDetectionClient;
use changedet::sim::{Dataset, Domain, FrameEntry, Preset, RunKind, SimConfig, generate};
use common::{Backend, TestData, TestServer};
use serde_json::{Value, json};
use tempfile::TempDir;

/// The shipped detector's domain (a site it never saw): the end-to-end overlap is asserted where the
/// model is meant to work; docs/results.md has the other domains.
const DOMAIN: Domain = Domain::Flooring;
const SITE: &str = "flooring";

/// One data set of `DOMAIN`: a reference run at 0.3 m spacing and one live run of three frames with new objects.
fn dataset() -> &'static (TempDir, Dataset) {
    static DATA: OnceLock<(TempDir, Dataset)> = OnceLock::new();
    DATA.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SimConfig { live_runs: 1, live_frames: 3, ..Preset::Small.config() };
        generate(dir.path(), &cfg, "test", 5, &[DOMAIN]).unwrap();
        let ds = Dataset::load(dir.path()).unwrap();
        (dir, ds)
    })
}

fn runs(kind: RunKind) -> Vec<(String, FrameEntry)> {
    let ds = &dataset().1;
    let domain = ds.domain(DOMAIN).unwrap();
    domain
        .runs
        .iter()
        .filter(|r| r.kind == kind)
        .flat_map(|r| r.frames.iter().map(move |f| (r.id.clone(), f.clone())))
        .collect()
}

fn file(rel: &str) -> Vec<u8> {
    std::fs::read(dataset().1.root.join(rel)).unwrap()
}

/// The references within 2 m of any live frame: the ones the tests register.
fn references_near_live() -> Vec<(String, FrameEntry)> {
    let live = runs(RunKind::Live);
    let near = |f: &FrameEntry| {
        live.iter().any(|(_, l)| (l.slam_pose.x - f.slam_pose.x).hypot(l.slam_pose.y - f.slam_pose.y) < 2.0)
    };
    runs(RunKind::Reference).into_iter().filter(|(_, f)| near(f)).collect()
}

/// Registers [`references_near_live`].
async fn register_references(server: &TestServer) {
    server.create_site(SITE).await;
    register_references_in(server, SITE).await;
}

/// Registers [`references_near_live`] in an existing `site`.
async fn register_references_in(server: &TestServer, site: &str) {
    for (run, f) in references_near_live() {
        let p = f.slam_pose;
        let meta = common::metadata(&run, f.index as u64, p.x, p.y, p.yaw);
        let (status, body) = server.register(site, meta, file(&f.rgb)).await;
        assert_eq!(status, 201, "{body}");
    }
}

async fn detect(server: &TestServer, frame: &FrameEntry, options: Value) -> (u16, Value) {
    detect_in(server, SITE, frame, options).await
}

async fn detect_in(server: &TestServer, site: &str, frame: &FrameEntry, options: Value) -> (u16, Value) {
    let p = frame.slam_pose;
    let meta =
        json!({"pose": {"x": p.x, "y": p.y, "yaw": p.yaw}, "captured_at": "2026-12-12T10:00:00Z", "options": options});
    detect_raw_in(server, site, meta.to_string(), file(&frame.rgb)).await
}

async fn detect_raw(server: &TestServer, metadata: String, image: Vec<u8>) -> (u16, Value) {
    detect_raw_in(server, SITE, metadata, image).await
}

async fn detect_raw_in(server: &TestServer, site: &str, metadata: String, image: Vec<u8>) -> (u16, Value) {
    let form = reqwest::multipart::Form::new()
        .part("metadata", reqwest::multipart::Part::text(metadata).mime_str("application/json").unwrap())
        .part("image", reqwest::multipart::Part::bytes(image).file_name("live"));
    let r = server.client.post(server.url(&format!("/v1/sites/{site}/detect"))).multipart(form).send().await.unwrap();
    (r.status().as_u16(), r.json().await.unwrap())
}

/// A gRPC detection of `frame` at its SLAM pose, with `image` as its bytes and the default options.
fn grpc_request(frame: &FrameEntry, image: Vec<u8>) -> pb::DetectRequest {
    let p = frame.slam_pose;
    pb::DetectRequest {
        site_id: SITE.into(),
        pose: Some(pb::Pose { x: p.x, y: p.y, yaw: p.yaw }),
        captured_at: "2026-12-12T10:00:00Z".into(),
        image,
        options: None,
    }
}

fn png_field(body: &Value, field: &str) -> image::GrayImage {
    let bytes = base64::engine::general_purpose::STANDARD.decode(body[field].as_str().unwrap()).unwrap();
    image::load_from_memory(&bytes).unwrap().into_luma8()
}

fn ground_truth(frame: &FrameEntry) -> image::GrayImage {
    image::load_from_memory(&file(frame.mask.as_ref().unwrap())).unwrap().into_luma8()
}

fn iou(mask: &image::GrayImage, truth: &image::GrayImage) -> (f64, u64) {
    let (mut inter, mut union) = (0u64, 0u64);
    for (m, t) in mask.pixels().zip(truth.pixels()) {
        let (m, t) = (m[0] > 127, t[0] > 127);
        inter += u64::from(m && t);
        union += u64::from(m || t);
    }
    (if union == 0 { 0.0 } else { inter as f64 / union as f64 }, inter)
}

fn stage_names(body: &Value) -> Vec<String> {
    body["timings"].as_array().unwrap().iter().map(|t| t["stage"].as_str().unwrap().to_owned()).collect()
}

async fn detects_stores_and_serves_results(backend: Backend) {
    let data = TestData::new(backend).await;
    let server = TestServer::start(data.config()).await;
    register_references(&server).await;
    let live = runs(RunKind::Live);
    let options = json!({"return_probability": true, "return_attention": true, "pairing": {"sequence_half_length": 2}});
    let (mut overlapping, mut ious) = (0, Vec::new());
    // A dashboard watching the site hears of each detection as it is stored.
    let watch = server.client.get(server.url(&format!("/v1/sites/{SITE}/changes/watch"))).send().await.unwrap();
    let mut watch = common::SseReader::new(watch);
    for (_, frame) in &live {
        let (status, body) = detect(&server, frame, options.clone()).await;
        assert_eq!(status, 201, "{body}");
        assert_eq!(watch.next_change().await, body["id"].as_str().unwrap());
        let mask = png_field(&body, "mask_png");
        assert_eq!(mask.dimensions(), (640, 480));
        assert!(mask.pixels().all(|p| p[0] == 0 || p[0] == 255));
        let changed = mask.pixels().filter(|p| p[0] == 255).count() as u64;
        assert_eq!(body["changed_pixels"].as_u64().unwrap(), changed);
        assert_eq!(png_field(&body, "probability_png").dimensions(), (640, 480));
        assert_eq!((body["attention"]["rows"].as_u64(), body["attention"]["cols"].as_u64()), (Some(30), Some(40)));
        assert!(body["sequence"].as_array().unwrap().len() <= 5);
        assert_eq!(body["models"].as_array().unwrap().len(), 2);
        for stage in [
            "pairing",
            "decode",
            "descriptors",
            "attention",
            "alignment",
            "warp",
            "detector",
            "postprocess",
            "encode",
            "store",
        ] {
            assert!(stage_names(&body).iter().any(|s| s == stage), "no {stage} timing in {:?}", stage_names(&body));
        }
        let (iou, inter) = iou(&mask, &ground_truth(frame));
        eprintln!(
            "frame {}: IoU {iou:.3}, {changed} changed pixels, confidence {}",
            frame.index, body["frame_confidence"]
        );
        overlapping += usize::from(inter > 0);
        ious.push(iou);
        for region in body["regions"].as_array().unwrap() {
            assert!(region["area"].as_u64().unwrap() >= 16);
            assert!((0.0..=1.0).contains(&region["confidence"].as_f64().unwrap()));
        }

        // Stored: the change, its mask as answered, the overlay and the live frame as sent.
        let id = body["id"].as_str().unwrap();
        let (status, stored) = server.get_json(&format!("/v1/sites/{SITE}/changes/{id}")).await;
        assert_eq!(status, 200, "{stored}");
        assert_eq!(stored["regions"], body["regions"]);
        assert_eq!(stored["reference"], body["reference"]);
        let get = |image: &str| server.client.get(server.url(&format!("/v1/sites/{SITE}/changes/{id}/{image}"))).send();
        let stored_mask = get("mask.png").await.unwrap();
        assert_eq!(stored_mask.headers()["content-type"], "image/png");
        assert_eq!(image::load_from_memory(&stored_mask.bytes().await.unwrap()).unwrap().into_luma8(), mask);
        let overlay = get("overlay.png").await.unwrap();
        let etag = overlay.headers()["etag"].to_str().unwrap().to_owned();
        assert_eq!(etag, format!("\"{id}/overlay.png\""));
        let overlay = image::load_from_memory(&overlay.bytes().await.unwrap()).unwrap();
        assert_eq!((overlay.width(), overlay.height()), (640, 480));
        let url = server.url(&format!("/v1/sites/{SITE}/changes/{id}/overlay.png"));
        let cached = server.client.get(&url).header("if-none-match", &etag).send().await.unwrap();
        assert_eq!(cached.status(), 304, "an overlay the client has is not drawn again");
        assert_eq!(get("live").await.unwrap().bytes().await.unwrap().to_vec(), file(&frame.rgb));
        assert_eq!(get("nope.png").await.unwrap().status(), 404);
    }
    // The shipped detector on a site of its domain that it never saw: every new object is found (F1 on
    // other domains: docs/results.md).
    eprintln!("{overlapping} of {} live frames have a mask overlapping the new objects", live.len());
    assert_eq!(overlapping, live.len(), "some live frames got no mask on their new objects");
    let mean_iou = ious.iter().sum::<f64>() / ious.len() as f64;
    assert!(mean_iou >= 0.25, "mean IoU with the new objects {mean_iou:.3} (per frame {ious:?})");

    // A frame without change: a registered reference sent as live at its own pose gets little or no mask.
    let registered = references_near_live();
    for (_, unchanged) in registered.iter().step_by((registered.len() / 3).max(1)) {
        let (status, body) = detect(&server, unchanged, options.clone()).await;
        assert_eq!(status, 201, "{body}");
        let changed = body["changed_pixels"].as_u64().unwrap();
        eprintln!("unchanged reference {}: {changed} changed pixels", unchanged.index);
        assert!(changed < 640 * 480 / 100, "an unchanged frame got {changed} changed pixels");
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_request_gives_the_same_answer_and_switches_change_what_they_should() {
    let data = TestData::new(Backend::Sqlite).await;
    let server = TestServer::start(data.config()).await;
    register_references(&server).await;
    let frame = &runs(RunKind::Live)[0].1;
    let base = json!({"return_probability": true, "return_attention": true, "pairing": {"sequence_half_length": 0}});
    let with = |extra: Value| {
        let mut o = base.clone();
        o.as_object_mut().unwrap().extend(extra.as_object().unwrap().clone());
        o
    };
    let (_, a) = detect(&server, frame, base.clone()).await;
    let (_, b) = detect(&server, frame, base.clone()).await;
    assert_ne!(a["id"], b["id"]);
    for field in ["mask_png", "probability_png", "regions", "attention", "reference", "sequence"] {
        assert_eq!(a[field], b[field], "{field} differs between identical requests");
    }

    // T = 0: the sequence is the matched frame alone, so the two polarities are exact complements.
    let (_, inliers) = detect(&server, frame, with(json!({"polarity": "inliers"}))).await;
    let (_, unexplained) = detect(&server, frame, with(json!({"polarity": "unexplained"}))).await;
    let cells =
        |b: &Value| b["attention"]["cells"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).collect::<Vec<_>>();
    assert_eq!(inliers["sequence"].as_array().unwrap().len(), 1);
    assert!(cells(&inliers).iter().zip(cells(&unexplained)).all(|(x, y)| x + y == 1));
    assert!(cells(&inliers).contains(&1), "the matched reference verifies no live patch");
    // Disagreement compares descriptors where the matched reference's homography puts each patch. Most
    // of this frame's patches are held there, mutual nearest neighbours or not, so it attends to fewer
    // than `unexplained` (as on the simulator's sites, docs/results.md).
    let (_, disagreement) = detect(&server, frame, with(json!({"polarity": "disagreement"}))).await;
    assert_eq!(disagreement["polarity"], "disagreement");
    let attended = |b: &Value| cells(b).iter().sum::<u64>();
    assert_eq!(cells(&disagreement).len(), cells(&unexplained).len());
    assert!(attended(&disagreement) < attended(&unexplained), "{} {}", attended(&disagreement), attended(&unexplained));

    let (_, no_attention) = detect(&server, frame, with(json!({"attention": false}))).await;
    assert!(cells(&no_attention).iter().all(|&c| c == 1));
    assert_eq!(no_attention["stages"]["attention"], false);
    assert_eq!(no_attention["polarity"], "none");

    let (_, no_warp) = detect(&server, frame, with(json!({"warp": false}))).await;
    assert_eq!(no_warp["stages"]["warp"], false);
    assert!(!stage_names(&no_warp).iter().any(|s| s == "alignment" || s == "warp"));
    assert_ne!(no_warp["probability_png"], a["probability_png"]);

    // Without the certainty product the confidence can only grow. The default is the model's
    // (`changedet.uncertainty_product`), and each answer says which scoring and threshold it used.
    let (_, product) = detect(&server, frame, with(json!({"uncertainty": true}))).await;
    let (_, no_uncertainty) = detect(&server, frame, with(json!({"uncertainty": false}))).await;
    assert_eq!(
        (product["stages"]["uncertainty"].clone(), no_uncertainty["stages"]["uncertainty"].clone()),
        (json!(true), json!(false))
    );
    let default_scoring = if a["stages"]["uncertainty"] == true { &product } else { &no_uncertainty };
    assert_eq!(a["threshold"], default_scoring["threshold"]);
    assert_eq!(a["probability_png"], default_scoring["probability_png"]);
    let (with_u, without_u) = (png_field(&product, "probability_png"), png_field(&no_uncertainty, "probability_png"));
    assert!(with_u.pixels().zip(without_u.pixels()).all(|(p, q)| p[0] <= q[0].saturating_add(1)));
    assert!(with_u.pixels().zip(without_u.pixels()).any(|(p, q)| p[0] < q[0]));

    // A higher threshold keeps fewer pixels.
    let (_, strict) = detect(&server, frame, with(json!({"threshold": 0.95}))).await;
    assert!(strict["changed_pixels"].as_u64() <= a["changed_pixels"].as_u64());
    server.stop().await;
}

/// `/metrics` counts detections by outcome (stored, or the refusal's error code) and times the stages of
/// the stored ones, whichever protocol brought them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_detections_by_outcome_and_time_their_stages() {
    let data = TestData::new(Backend::Sqlite).await;
    let server = TestServer::start(data.config()).await;
    register_references(&server).await;
    let frame = &runs(RunKind::Live)[0].1;
    let (status, stored) = detect(&server, frame, json!({})).await;
    assert_eq!(status, 201, "{stored}");
    let far = json!({"pose": {"x": 500.0, "y": 500.0, "yaw": 0.0}, "captured_at": "2026-12-12T10:00:00Z"});
    let (status, body) = detect_raw(&server, far.to_string(), file(&frame.rgb)).await;
    assert_eq!(status, 422, "{body}");
    let mut grpc = ChangeDetectionClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let request = || grpc_request(frame, file(&frame.rgb));
    let unary = grpc.detect(request()).await.unwrap().into_inner();
    let mut answers = grpc.detect_stream(tokio_stream::iter(vec![request()])).await.unwrap().into_inner();
    let answer = answers.message().await.unwrap().expect("one answer");
    let Some(pb::detect_stream_response::Outcome::Result(streamed)) = answer.outcome else { panic!("{answer:?}") };

    let metrics = server.client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let value = |series: &str| {
        metrics
            .lines()
            .find_map(|l| l.strip_prefix(series).and_then(|rest| rest.strip_prefix(' ')))
            .unwrap_or_else(|| panic!("no {series} in\n{metrics}"))
            .to_owned()
    };
    assert_eq!(value(r#"changedet_detections_total{outcome="stored"}"#), "3");
    assert_eq!(value(r#"changedet_detections_total{outcome="no_reference"}"#), "1");
    let stages = stage_names(&stored);
    assert!(stages.contains(&"detector".to_owned()) && stages.contains(&"total".to_owned()), "{stages:?}");
    for stage in stages {
        assert_eq!(value(&format!(r#"changedet_detection_stage_duration_seconds_count{{stage="{stage}"}}"#)), "3");
    }
    // The histogram's sum is the three answers' own totals, in seconds.
    let http_total =
        stored["timings"].as_array().unwrap().iter().find(|t| t["stage"] == "total").unwrap()["ms"].as_f64().unwrap();
    let grpc_total =
        |r: pb::DetectResponse| r.change.unwrap().timings.into_iter().find(|t| t.stage == "total").unwrap().ms;
    let want_s = (http_total + grpc_total(unary) + grpc_total(streamed)) / 1000.0;
    let sum: f64 = value(r#"changedet_detection_stage_duration_seconds_sum{stage="total"}"#).parse().unwrap();
    assert!((sum - want_s).abs() < 1e-6 * want_s.max(1.0), "sum {sum} s against the answers' {want_s} s");
    server.stop().await;
}

/// How both protocols refuse an unknown polarity (as the other options' values: `invalid_argument`).
const POLARITY_REFUSAL: &str = "options.polarity: must be inliers, unexplained, disagreement or none";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_detection_requests_are_refused_with_the_reason() {
    let data = TestData::new(Backend::Sqlite).await;
    let server = TestServer::start(data.config()).await;
    register_references(&server).await;
    let frame = &runs(RunKind::Live)[0].1;
    let meta = |pose: Value, options: Value| {
        json!({"pose": pose, "captured_at": "2026-12-12T10:00:00Z", "options": options}).to_string()
    };
    let pose = json!({"x": frame.slam_pose.x, "y": frame.slam_pose.y, "yaw": frame.slam_pose.yaw});
    let cases: Vec<(String, Vec<u8>, u16, &str)> = vec![
        (meta(json!({"x": 500.0, "y": 500.0, "yaw": 0.0}), json!({})), file(&frame.rgb), 422, "m away"),
        (meta(pose.clone(), json!({})), b"not an image".to_vec(), 422, "neither PNG nor JPEG"),
        (meta(pose.clone(), json!({"threshold": 1.5})), file(&frame.rgb), 400, "options.threshold"),
        (meta(pose.clone(), json!({"min_region_area_px": 0})), file(&frame.rgb), 400, "options.min_region_area_px"),
        (meta(pose.clone(), json!({"polarity": "sideways"})), file(&frame.rgb), 400, POLARITY_REFUSAL),
        (meta(pose.clone(), json!({"warp": false, "speed": 2})), file(&frame.rgb), 400, "speed"),
        (
            meta(pose.clone(), json!({"pairing": {"sequence_half_length": 1000}})),
            file(&frame.rgb),
            400,
            "sequence_half_length",
        ),
        (meta(json!({"x": 1.0, "y": f64::MAX, "yaw": 0.0}), json!({})), file(&frame.rgb), 400, "pose"),
        (json!({"pose": pose, "captured_at": "yesterday"}).to_string(), file(&frame.rgb), 400, "captured_at"),
    ];
    for (metadata, image, status, needle) in cases {
        let (got, body) = detect_raw(&server, metadata.clone(), image).await;
        assert_eq!(got, status, "{metadata}: {body}");
        assert!(body.to_string().contains(needle), "{metadata}: {body} does not mention {needle:?}");
    }
    let (status, body) = server.get_json(&format!("/v1/sites/{SITE}/changes/not-a-uuid")).await;
    assert_eq!(status, 400, "{body}");
    let (status, _) = server.get_json(&format!("/v1/sites/{SITE}/changes/{}", uuid::Uuid::new_v4())).await;
    assert_eq!(status, 404);

    // gRPC maps the same cases to their codes.
    let mut grpc = ChangeDetectionClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let request = |x: f64, image: Vec<u8>| pb::DetectRequest {
        site_id: SITE.into(),
        pose: Some(pb::Pose { x, y: frame.slam_pose.y, yaw: frame.slam_pose.yaw }),
        captured_at: "2026-12-12T10:00:00Z".into(),
        image,
        options: None,
    };
    let far = grpc.detect(request(500.0, file(&frame.rgb))).await.unwrap_err();
    assert_eq!(far.code(), tonic::Code::FailedPrecondition, "{far:?}");
    assert!(far.message().contains("m away"), "{}", far.message());
    let bad = grpc.detect(request(frame.slam_pose.x, b"nope".to_vec())).await.unwrap_err();
    assert_eq!(bad.code(), tonic::Code::InvalidArgument, "{bad:?}");
    let sideways = pb::DetectRequest {
        options: Some(pb::DetectOptions { polarity: Some("sideways".into()), ..Default::default() }),
        ..request(frame.slam_pose.x, file(&frame.rgb))
    };
    let sideways = grpc.detect(sideways).await.unwrap_err();
    assert_eq!(sideways.code(), tonic::Code::InvalidArgument, "{sideways:?}");
    assert!(sideways.message().contains(POLARITY_REFUSAL), "{}", sideways.message());
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_that_find_every_cpu_worker_busy_are_refused_with_a_retry_hint() {
    let data = TestData::new(Backend::Sqlite).await;
    let mut config = data.config();
    config.server.cpu_workers = 1;
    config.server.admission_wait_ms = 0;
    config.server.retry_after_s = 2;
    let server = TestServer::start(config).await;
    register_references(&server).await;
    let frame = &runs(RunKind::Live)[0].1;
    let p = frame.slam_pose;
    let metadata = json!({"pose": {"x": p.x, "y": p.y, "yaw": p.yaw}, "captured_at": "2026-12-12T10:00:00Z"});
    let send = || {
        let form = reqwest::multipart::Form::new()
            .part(
                "metadata",
                reqwest::multipart::Part::text(metadata.to_string()).mime_str("application/json").unwrap(),
            )
            .part("image", reqwest::multipart::Part::bytes(file(&frame.rgb)).file_name("live"));
        server.client.post(server.url(&format!("/v1/sites/{SITE}/detect"))).multipart(form).send()
    };
    // Three at once on one worker that refuses at once: one runs, the others are told to come back.
    let answers = futures::future::join_all((0..3).map(|_| send())).await;
    let (mut ran, mut refused) = (0, 0);
    for answer in answers {
        let answer = answer.unwrap();
        match answer.status().as_u16() {
            201 => ran += 1,
            503 => {
                assert_eq!(answer.headers()["retry-after"], "2");
                let body: Value = answer.json().await.unwrap();
                assert_eq!(body["error"]["code"], "overloaded", "{body}");
                assert!(body["error"]["message"].as_str().unwrap().contains("1 CPU workers"), "{body}");
                refused += 1;
            }
            other => panic!("unexpected status {other}: {}", answer.text().await.unwrap()),
        }
    }
    assert!(ran >= 1 && refused >= 1, "{ran} ran, {refused} refused");

    // gRPC: RESOURCE_EXHAUSTED with the hint in the metadata, while an HTTP detection holds the worker.
    let grpc = ChangeDetectionClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let request = || grpc_request(frame, file(&frame.rgb));
    let (mut a, mut b) = (grpc.clone(), grpc.clone());
    let (http, first, second) = tokio::join!(send(), a.detect(request()), b.detect(request()));
    let refusals: Vec<tonic::Status> = [first, second].into_iter().filter_map(Result::err).collect();
    assert!(!refusals.is_empty(), "both gRPC detections ran beside the HTTP one on a single worker");
    for status in &refusals {
        assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
        assert_eq!(status.metadata().get("retry-after").unwrap(), "2");
    }
    assert!(matches!(http.unwrap().status().as_u16(), 201 | 503));
    // Once the worker is free, the next one runs.
    assert_eq!(send().await.unwrap().status(), 201);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_detects_unary_and_over_a_stream_that_survives_a_bad_frame() {
    let data = TestData::new(Backend::Sqlite).await;
    let server = TestServer::start(data.config()).await;
    register_references(&server).await;
    let live = runs(RunKind::Live);
    let mut grpc = ChangeDetectionClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let request = |frame: &FrameEntry, image: Vec<u8>| pb::DetectRequest {
        options: Some(pb::DetectOptions {
            pairing: Some(pb::PairingOptions { sequence_half_length: Some(1), ..Default::default() }),
            ..Default::default()
        }),
        ..grpc_request(frame, image)
    };
    let unary = grpc.detect(request(&live[0].1, file(&live[0].1.rgb))).await.unwrap().into_inner();
    let change = unary.change.unwrap();
    assert_eq!(image::load_from_memory(&unary.mask_png).unwrap().width(), 640);
    let stored = grpc
        .get_change(pb::GetChangeRequest { site_id: SITE.into(), change_id: change.id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stored.regions, change.regions);
    let overlay = grpc
        .get_change_image(pb::GetChangeImageRequest {
            site_id: SITE.into(),
            change_id: change.id.clone(),
            image: "overlay".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(overlay.content_type, "image/png");

    let frames = vec![
        request(&live[0].1, file(&live[0].1.rgb)),
        request(&live[1].1, b"broken".to_vec()),
        request(&live[1].1, file(&live[1].1.rgb)),
    ];
    let mut answers = grpc.detect_stream(tokio_stream::iter(frames)).await.unwrap().into_inner();
    let mut got = Vec::new();
    while let Some(answer) = answers.message().await.unwrap() {
        got.push(answer);
    }
    assert_eq!(got.iter().map(|a| a.sequence_number).collect::<Vec<_>>(), [0, 1, 2]);
    use pb::detect_stream_response::Outcome;
    assert!(matches!(&got[0].outcome, Some(Outcome::Result(_))));
    assert!(matches!(&got[1].outcome, Some(Outcome::Error(e)) if e.code == "bad_image"), "{:?}", got[1].outcome);
    let Some(Outcome::Result(last)) = &got[2].outcome else { panic!("{:?}", got[2].outcome) };
    // Answered means stored.
    let id = &last.change.as_ref().unwrap().id;
    let (status, _) = server.get_json(&format!("/v1/sites/{SITE}/changes/{id}")).await;
    assert_eq!(status, 200);

    // A frame over the transport limit cannot be read, nor anything after it: the answers end with its
    // status instead of a silent OK.
    let over_transport_limit = vec![0u8; server.service.limits().max_image_bytes + (1 << 20)];
    let frames = vec![
        request(&live[0].1, file(&live[0].1.rgb)),
        request(&live[1].1, over_transport_limit),
        request(&live[1].1, file(&live[1].1.rgb)),
    ];
    let mut answers = grpc.detect_stream(tokio_stream::iter(frames)).await.unwrap().into_inner();
    let first = answers.message().await.unwrap().expect("the first frame is answered");
    assert!(matches!(&first.outcome, Some(Outcome::Result(_))), "{:?}", first.outcome);
    let status = answers.message().await.expect_err("the stream ends with the transport's refusal");
    assert_eq!(status.code(), tonic::Code::OutOfRange, "{status:?}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_models_detection_is_unavailable_and_health_says_so() {
    let data = TestData::new(Backend::Sqlite).await;
    let mut config = data.config();
    config.inference.detector_model = String::new();
    let server = TestServer::start(config).await;
    register_references(&server).await;
    let (status, body) = detect(&server, &runs(RunKind::Live)[0].1, json!({})).await;
    assert_eq!(status, 503, "{body}");
    assert!(body.to_string().contains("models not loaded"), "{body}");
    let (status, ready) = server.get_json("/readyz").await;
    assert_eq!(status, 503, "{ready}");
    assert_eq!(ready["models"].as_array().unwrap().len(), 1);
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    use tonic_health::pb::health_check_response::ServingStatus;
    for (service, expected) in [
        ("", ServingStatus::NotServing),
        ("changedet.v1.ChangeDetection", ServingStatus::NotServing),
        ("changedet.v1.ReferenceMap", ServingStatus::Serving),
    ] {
        let reply = health.check(tonic_health::pb::HealthCheckRequest { service: service.into() }).await.unwrap();
        assert_eq!(reply.into_inner().status, expected as i32, "{service:?}");
    }
    let unavailable = ChangeDetectionClient::new(channel)
        .detect(pb::DetectRequest { site_id: SITE.into(), ..Default::default() })
        .await
        .unwrap_err();
    assert_eq!(unavailable.code(), tonic::Code::Unavailable);
    server.stop().await;
}

/// The contract fixture of `training/changedet_training/fixtures.py`: flow (4, −2) px at 320×240
/// everywhere, uncertainty 4 · |live − reference|.
const ALIGNER_FIXTURE: &str = "tests/fixtures/aligner_constant_shift.onnx";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_configured_aligner_takes_over_stage_one() {
    let data = TestData::new(Backend::Sqlite).await;
    let mut config = data.config();
    config.inference.aligner_model = ALIGNER_FIXTURE.into();
    let server = TestServer::start(config).await;
    let (status, ready) = server.get_json("/readyz").await;
    assert_eq!(status, 200, "{ready}");
    let kinds: Vec<&str> = ready["models"].as_array().unwrap().iter().map(|m| m["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["patch_descriptor", "change_detector", "aligner"]);
    register_references(&server).await;

    // Its uncertainty is what the product uses: zero for a reference sent as live at its own pose (so the
    // product changes nothing) except where the (8, −4) px shift leaves the reference (x ≥ 632 or y < 4 of
    // the 640×480 frame: fully uncertain, so no confidence), positive where a live frame with new objects
    // differs from its reference.
    let (_, unchanged) = &references_near_live()[0];
    let options = |product: bool| json!({"return_probability": true, "uncertainty": product});
    let (status, same_with) = detect(&server, unchanged, options(true)).await;
    assert_eq!(status, 201, "{same_with}");
    let (_, same_without) = detect(&server, unchanged, options(false)).await;
    let (p, q) = (png_field(&same_with, "probability_png"), png_field(&same_without, "probability_png"));
    for (x, y, a) in p.enumerate_pixels() {
        let b = q.get_pixel(x, y)[0];
        // (A one-pixel band at the border is left out: the rescaled shift is 8 px up to float rounding.)
        if x < 631 && y > 4 {
            assert_eq!(a[0], b, "at {x},{y}: the product changed a certain pixel");
        } else if x > 632 || y < 3 {
            assert_eq!(a[0], 0, "at {x},{y}: confidence where the correspondence leaves the reference");
        }
    }

    let live = &runs(RunKind::Live)[0].1;
    let (status, with) = detect(&server, live, options(true)).await;
    assert_eq!(status, 201, "{with}");
    let (_, without) = detect(&server, live, options(false)).await;
    let (p, q) = (png_field(&with, "probability_png"), png_field(&without, "probability_png"));
    assert!(p.pixels().zip(q.pixels()).all(|(a, b)| a[0] <= b[0].saturating_add(1)));
    assert!(p.pixels().zip(q.pixels()).any(|(a, b)| a[0] + 1 < b[0]), "the aligner's uncertainty lowered nothing");
    assert!(stage_names(&with).iter().any(|s| s == "alignment"));
    // Insisting on the camera is refused as a state the server lacks: its stage 1 takes no camera.
    let (status, body) = detect(&server, live, json!({"camera": true})).await;
    assert_eq!((status, body["error"]["code"].as_str()), (422, Some("no_camera")), "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("options.camera: this server's stage 1"), "{body}");
    let mut grpc = ChangeDetectionClient::connect(format!("http://{}", server.grpc_addr)).await.unwrap();
    let options = pb::DetectOptions { camera: Some(true), ..Default::default() };
    let request = pb::DetectRequest { options: Some(options), ..grpc_request(live, file(&live.rgb)) };
    let refused = grpc.detect(request).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::FailedPrecondition, "{refused:?}");
    assert!(refused.message().contains("learned aligner"), "{}", refused.message());
    let sha = hex::encode(<sha2::Sha256 as sha2::Digest>::digest(std::fs::read(ALIGNER_FIXTURE).unwrap()));
    assert!(
        with["models"].as_array().unwrap().contains(&json!({"kind": "aligner", "sha256": sha})),
        "{}",
        with["models"]
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_model_is_refused_at_start_with_the_mismatch_named() {
    let data = TestData::new(Backend::Sqlite).await;
    let mut config = data.config();
    config.inference.detector_model = "models/patch_descriptor.onnx".into();
    let err = changedet::startup::Application::build(config).await.err().expect("the start is refused").to_string();
    for needle in [
        "inference.detector_model",
        "changedet.kind is \"patch_descriptor\"",
        "input \"live\" is missing",
        "unexpected input \"image\"",
    ] {
        assert!(err.contains(needle), "{err:?} does not mention {needle:?}");
    }
    let mut config = data.config();
    config.inference.aligner_model = "models/change_detector.onnx".into();
    let err = changedet::startup::Application::build(config).await.err().expect("the start is refused").to_string();
    assert!(err.contains("inference.aligner_model") && err.contains("input \"source\" is missing"), "{err}");
    let mut config = data.config();
    config.inference.descriptor_model = "models/missing.onnx".into();
    let err = changedet::startup::Application::build(config).await.err().expect("the start is refused").to_string();
    assert!(err.contains("inference.descriptor_model") && err.contains("cannot read the model file"), "{err}");
}

mod sqlite {
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn detects_stores_and_serves_results() {
        super::detects_stores_and_serves_results(super::Backend::Sqlite).await
    }
}

mod postgres {
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn detects_stores_and_serves_results() {
        if crate::common::postgres_available().await {
            super::detects_stores_and_serves_results(super::Backend::Postgres).await
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn preprocess_writes_what_the_service_computes() {
    let out = tempfile::tempdir().unwrap();
    let args = changedet::preprocess::PreprocessArgs {
        data: dataset().1.root.clone(),
        out: out.path().to_path_buf(),
        domains: vec![DOMAIN],
        sequence_half_length: Some(1),
        config: None,
        overwrite: false,
        camera: false,
    };
    let run_args = args.clone();
    tokio::task::spawn_blocking(move || changedet::preprocess::run(&run_args)).await.unwrap().unwrap();
    let manifest: Value = serde_json::from_slice(&std::fs::read(out.path().join("preprocess.json")).unwrap()).unwrap();
    let frames = manifest["frames"].as_array().unwrap();
    assert_eq!(frames.len(), runs(RunKind::Live).len(), "{manifest}");
    let read = |rel: &Value| image::open(out.path().join(rel.as_str().unwrap())).unwrap();
    let first = &frames[0];
    assert_eq!((read(&first["warped"]).width(), read(&first["warped"]).height()), (640, 480));
    assert_eq!((read(&first["uncertainty"]).width(), read(&first["uncertainty"]).height()), (640, 480));
    // `seen` is the warp's validity: 0 exactly where the warped reference is black (no correspondence).
    let seen = read(&first["seen"]).into_luma8();
    assert_eq!(seen.dimensions(), (640, 480));
    assert!(seen.pixels().all(|p| p.0[0] == 0 || p.0[0] == 255));
    assert!(seen.pixels().filter(|p| p.0[0] == 255).count() > 640 * 480 / 2, "the reference sees most of the view");
    // The first live frame is off its reference's pose (seeded data), so part of its view is not seen.
    let unseen: Vec<(u32, u32)> =
        seen.enumerate_pixels().filter(|(_, _, p)| p.0[0] == 0).map(|(x, y, _)| (x, y)).collect();
    assert!(!unseen.is_empty(), "the warp leaves the reference somewhere");
    let warped = read(&first["warped"]).into_rgb8();
    assert!(unseen.iter().all(|&(x, y)| warped.get_pixel(x, y).0 == [0, 0, 0]), "an unseen pixel has content");
    let preprocessed = read(&first["attention_inliers"]).into_luma8();
    assert_eq!(preprocessed.dimensions(), (40, 30));
    // A second run into the same folder is refused unless asked to replace it.
    let again = tokio::task::spawn_blocking(move || changedet::preprocess::run(&args)).await.unwrap();
    assert!(again.unwrap_err().to_string().contains("--overwrite"));

    // The service computes the same attention for the same frame and T.
    let data = TestData::new(Backend::Sqlite).await;
    let server = TestServer::start(data.config()).await;
    register_references(&server).await;
    let frame = runs(RunKind::Live)
        .into_iter()
        .find(|(run, f)| *run == first["run"] && f.index as u64 == first["index"])
        .unwrap()
        .1;
    let options = json!({
        "polarity": "inliers", "return_attention": true, "return_probability": true,
        "pairing": {"sequence_half_length": 1}
    });
    let (status, body) = detect(&server, &frame, options).await;
    assert_eq!(status, 201, "{body}");
    assert_eq!(body["reference"]["index"], first["reference"][1]);
    let served: Vec<u8> =
        body["attention"]["cells"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap() as u8 * 255).collect();
    assert_eq!(served, preprocessed.into_raw());
    // The service claims nothing where preprocess says the reference has no content (same warp).
    let probability = png_field(&body, "probability_png");
    assert_eq!(probability.dimensions(), seen.dimensions());
    assert!(
        unseen.iter().all(|&(x, y)| probability.get_pixel(x, y).0[0] == 0),
        "a served probability where preprocess found no reference content"
    );
    server.stop().await;
}

/// `changedet preprocess --camera` checks the data set's camera as site creation checks a site's, and
/// refuses one that a site would refuse, naming the field, before it writes anything.
#[test]
fn preprocess_refuses_a_data_set_camera_that_a_site_would_refuse() {
    let ds = &dataset().1;
    // The same data set, but for a camera with a negative focal length: its manifest rewritten beside
    // links to the original's domain folders.
    let data = tempfile::tempdir().unwrap();
    let mut manifest: Value = serde_json::from_slice(&std::fs::read(ds.root.join("manifest.json")).unwrap()).unwrap();
    manifest["camera"]["intrinsics"]["fx"] = json!(-512.0);
    std::fs::write(data.path().join("manifest.json"), manifest.to_string()).unwrap();
    for entry in std::fs::read_dir(&ds.root).unwrap() {
        let entry = entry.unwrap();
        if entry.file_name() != "manifest.json" {
            std::os::unix::fs::symlink(entry.path(), data.path().join(entry.file_name())).unwrap();
        }
    }
    let out = tempfile::tempdir().unwrap();
    let args = |camera| changedet::preprocess::PreprocessArgs {
        data: data.path().to_path_buf(),
        out: out.path().to_path_buf(),
        domains: vec![DOMAIN],
        sequence_half_length: Some(1),
        config: None,
        overwrite: false,
        camera,
    };
    let error = changedet::preprocess::run(&args(true)).unwrap_err().to_string();
    assert!(error.contains("--camera: the data set's camera.fx: must be in [64, 64000] pixels, got -512"), "{error}");
    assert_eq!(std::fs::read_dir(out.path()).unwrap().count(), 0, "nothing is written");
}

/// `changedet preprocess --camera` warps with the two-view geometry, as the service does on a site with a
/// camera: on the unchanged pixels, the reference it writes is nearer the reference warped by the true flow
/// (the simulator's depth and true poses) than the plain warp is.
#[test]
fn preprocess_with_the_camera_refines_the_warp() {
    let ds = &dataset().1;
    let outputs = [false, true].map(|camera| {
        let out = tempfile::tempdir().unwrap();
        let args = changedet::preprocess::PreprocessArgs {
            data: ds.root.clone(),
            out: out.path().to_path_buf(),
            domains: vec![DOMAIN],
            sequence_half_length: Some(1),
            config: None,
            overwrite: false,
            camera,
        };
        changedet::preprocess::run(&args).unwrap();
        let manifest: Value =
            serde_json::from_slice(&std::fs::read(out.path().join("preprocess.json")).unwrap()).unwrap();
        assert_eq!(manifest["camera"], camera, "{manifest}");
        (out, manifest)
    });
    let find = |kind: RunKind, run: &Value, index: &Value| {
        runs(kind).into_iter().find(|(r, f)| r == run && f.index as u64 == *index).unwrap().1
    };
    let (mut plain_error, mut camera_error, mut pixels) = (0u64, 0u64, 0u64);
    for (n, record) in outputs[0].1["frames"].as_array().unwrap().iter().enumerate() {
        assert_eq!(record["index"], outputs[1].1["frames"][n]["index"]);
        let live = find(RunKind::Live, &record["run"], &record["index"]);
        let reference = find(RunKind::Reference, &record["reference"][0], &record["reference"][1]);
        let truth = ground_truth(&live);
        let gt = changedet::sim::ground_truth_flow(
            &ds.manifest.camera,
            &ds.depth_m(&live).unwrap(),
            live.pose,
            &ds.depth_m(&reference).unwrap(),
            reference.pose,
        );
        let (w, h) = (gt.width as usize, gt.height as usize);
        let reference_rgb = image::load_from_memory(&file(&reference.rgb)).unwrap().into_rgb8();
        let reference_rgb = changedet::vision::RgbImage::from_rgb8(w, h, reference_rgb.as_raw()).unwrap();
        let true_flow = changedet::vision::flow::FlowField::from_vec(w, h, gt.flow.clone()).unwrap();
        let true_warp = changedet::vision::warp::warp(&reference_rgb, &true_flow).unwrap();
        let true_rgb = true_warp.image.to_rgb8();
        let warped = |(out, manifest): &(TempDir, Value)| {
            let rel = manifest["frames"][n]["warped"].as_str().unwrap();
            image::open(out.path().join(rel)).unwrap().into_rgb8().into_raw()
        };
        let (plain, refined) = (warped(&outputs[0]), warped(&outputs[1]));
        assert_ne!(plain, refined, "frame {}: the camera left the warp unchanged", live.index);
        for i in (0..w * h).filter(|&i| gt.valid[i] && true_warp.valid.data()[i] && truth.as_raw()[i] == 0) {
            let error =
                |warp: &[u8]| (0..3).map(|c| u64::from(warp[3 * i + c].abs_diff(true_rgb[3 * i + c]))).sum::<u64>();
            (plain_error, camera_error, pixels) =
                (plain_error + error(&plain), camera_error + error(&refined), pixels + 1);
        }
    }
    assert!(pixels > 640 * 480, "only {pixels} unchanged pixels with a true correspondence");
    let (plain, refined) = (plain_error as f64 / pixels as f64, camera_error as f64 / pixels as f64);
    eprintln!("mean absolute difference from the true warp: plain {plain:.2}, with the camera {refined:.2}");
    assert!(refined < 0.8 * plain, "with the camera {refined:.2} against {plain:.2} without");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eval_scores_every_live_frame_against_the_ground_truth() {
    let data = TestData::new(Backend::Sqlite).await;
    let server = TestServer::start(data.config()).await;
    let out = tempfile::tempdir().unwrap();
    let args = changedet::eval::EvalArgs {
        data: dataset().1.root.clone(),
        grpc: format!("http://{}", server.grpc_addr),
        domains: vec![DOMAIN],
        out: out.path().to_path_buf(),
        label: "check".into(),
        site_prefix: "eval".into(),
        no_warp: false,
        no_attention: false,
        uncertainty: None,
        polarity: None,
        sequence_half_length: Some(1),
        threshold: None,
        max_frames: None,
        camera: false,
    };
    let first = args.clone();
    tokio::task::spawn_blocking(move || changedet::eval::run(&first)).await.unwrap().unwrap();
    let report: Value = serde_json::from_slice(&std::fs::read(out.path().join("check.json")).unwrap()).unwrap();
    let live = runs(RunKind::Live);
    let scored = &report["domains"][SITE];
    assert_eq!(scored["frames"].as_u64().unwrap() + scored["skipped"].as_u64().unwrap(), live.len() as u64);
    // Every ground-truth pixel of a scored frame is either found or missed.
    for frame in report["frames"].as_array().unwrap() {
        let (_, entry) = live.iter().find(|(run, f)| *run == frame["run"] && f.index as u64 == frame["index"]).unwrap();
        let truth = ground_truth(entry).pixels().filter(|p| p[0] > 127).count() as u64;
        let counts = &frame["counts"];
        assert_eq!(counts["tp"].as_u64().unwrap() + counts["fn_"].as_u64().unwrap(), truth);
    }
    assert_eq!(report["options"]["uncertainty"], Value::Null);
    assert_eq!(report["options"]["sequence_half_length"], 1);
    let md = std::fs::read_to_string(out.path().join("check.md")).unwrap();
    assert!(md.contains(&format!("| {SITE} |")), "{md}");
    assert!(
        md.contains("warp on, attention on, camera off, uncertainty product the model's, polarity the model's, T 1,"),
        "{md}"
    );
    // A second run reuses the registered site.
    let (_, site) = server.get_json(&format!("/v1/sites/eval-{SITE}")).await;
    let registered = site["reference_count"].as_u64().unwrap();
    tokio::task::spawn_blocking({
        let again = args.clone();
        move || changedet::eval::run(&again)
    })
    .await
    .unwrap()
    .unwrap();
    assert_eq!(
        server.get_json(&format!("/v1/sites/eval-{SITE}")).await.1["reference_count"].as_u64().unwrap(),
        registered
    );
    // With the camera: its sites are created with the data set's camera, and a site made without one is
    // not silently evaluated without it.
    let with_camera = changedet::eval::EvalArgs { camera: true, max_frames: Some(1), ..args.clone() };
    let refused = tokio::task::spawn_blocking(move || changedet::eval::run(&with_camera)).await.unwrap();
    assert!(refused.unwrap_err().to_string().contains("exists without the data set's camera"));
    let with_camera =
        changedet::eval::EvalArgs { camera: true, max_frames: Some(1), site_prefix: "eval-camera".into(), ..args };
    tokio::task::spawn_blocking(move || changedet::eval::run(&with_camera)).await.unwrap().unwrap();
    let (_, site) = server.get_json(&format!("/v1/sites/eval-camera-{SITE}")).await;
    assert_eq!(site["camera"], serde_json::to_value(dataset().1.manifest.camera.site_camera()).unwrap());
    let md = std::fs::read_to_string(out.path().join("check.md")).unwrap();
    assert!(md.contains("camera on"), "{md}");
    server.stop().await;
}

/// A site created with its robots' camera: stage 1 refines DIS with the two-view geometry (its own
/// "geometry" timing), the new objects are still found, and the option switches it off per request. A site
/// without a camera refuses a request that insists on one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_site_with_a_camera_refines_stage_one_with_the_geometry() {
    let data = TestData::new(Backend::Sqlite).await;
    let server = TestServer::start(data.config()).await;
    let camera = serde_json::to_value(dataset().1.manifest.camera.site_camera()).unwrap();
    let (status, site) = server.post_json("/v1/sites", json!({"id": "with-camera", "camera": camera})).await;
    assert_eq!(status, 201, "{site}");
    register_references_in(&server, "with-camera").await;
    let live = runs(RunKind::Live);
    let mut ious = Vec::new();
    for (_, frame) in &live {
        let (status, with) = detect_in(&server, "with-camera", frame, json!({"return_probability": true})).await;
        assert_eq!(status, 201, "{with}");
        let stages = stage_names(&with);
        assert!(stages.iter().any(|s| s == "geometry"), "no geometry timing in {stages:?}");
        let (iou, _) = iou(&png_field(&with, "mask_png"), &ground_truth(frame));
        eprintln!("frame {} with the camera: IoU {iou:.3}", frame.index);
        ious.push(iou);
        let options = json!({"camera": false, "return_probability": true});
        let (status, without) = detect_in(&server, "with-camera", frame, options).await;
        assert_eq!(status, 201, "{without}");
        assert!(!stage_names(&without).iter().any(|s| s == "geometry"), "{:?}", stage_names(&without));
        // The refined warp is what the detector saw: its confidence differs from the plain warp's.
        let (a, b) = (png_field(&with, "probability_png"), png_field(&without, "probability_png"));
        let differing = a.pixels().zip(b.pixels()).filter(|(p, q)| p[0] != q[0]).count();
        assert!(differing > 640 * 480 / 100, "only {differing} pixels of confidence differ with the camera");
    }
    // Where the camera cannot be used, insisting on it is refused: stage 1 switched off, or a live frame
    // that is not the camera's view (another aspect ratio: a crop).
    let (status, body) = detect_in(&server, "with-camera", &live[0].1, json!({"camera": true, "warp": false})).await;
    assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_argument")), "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("options.camera: needs stage 1"), "{body}");
    let full = image::load_from_memory(&file(&live[0].1.rgb)).unwrap();
    let mut crop = Vec::new();
    full.crop_imm(0, 60, 640, 360).write_to(&mut std::io::Cursor::new(&mut crop), image::ImageFormat::Png).unwrap();
    let p = live[0].1.slam_pose;
    let meta = json!({"pose": {"x": p.x, "y": p.y, "yaw": p.yaw}, "captured_at": "2026-12-12T10:00:00Z"});
    let (status, body) = detect_raw_in(&server, "with-camera", meta.to_string(), crop).await;
    assert_eq!((status, body["error"]["code"].as_str()), (400, Some("invalid_argument")), "{body}");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains("image: the live frame is 640x360, not the site camera's 640x480 view"), "{body}");
    let mean_iou = ious.iter().sum::<f64>() / ious.len() as f64;
    assert!(mean_iou >= 0.25, "mean IoU with the new objects {mean_iou:.3} (per frame {ious:?})");

    server.create_site("no-camera").await;
    register_references_in(&server, "no-camera").await;
    // The options are fine there; the site lacks the camera they need.
    let (status, body) = detect_in(&server, "no-camera", &live[0].1, json!({"camera": true})).await;
    assert_eq!((status, body["error"]["code"].as_str()), (422, Some("no_camera")), "{body}");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains("options.camera: site no-camera has no camera"), "{body}");
    server.stop().await;
}
