//! Bad input on both protocols: the right HTTP status and gRPC code, a message
//! that says what was wrong, and nothing already stored changed.

mod common;

use changedet::grpc::pb;
use common::{Backend, TestData, TestServer, files_below, jpeg, metadata, png_claiming};
use reqwest::multipart::{Form, Part};
use serde_json::{Value, json};

const LIMIT: usize = 200_000;
const BATCH_LIMIT: usize = 300_000;

fn grpc_item(run: &str, index: u64, pose: Option<pb::Pose>, image: Vec<u8>) -> pb::RegisterReferenceRequest {
    pb::RegisterReferenceRequest {
        site_id: "lab".into(),
        run_id: run.into(),
        index,
        pose,
        captured_at: "2026-12-01T10:00:00Z".into(),
        image,
    }
}

fn at(x: f64, y: f64, yaw: f64) -> Option<pb::Pose> {
    Some(pb::Pose { x, y, yaw })
}

async fn http_form(server: &TestServer, site: &str, form: Form) -> (u16, Value) {
    let r =
        server.client.post(server.url(&format!("/v1/sites/{site}/references"))).multipart(form).send().await.unwrap();
    (r.status().as_u16(), r.json().await.unwrap())
}

fn form(meta: &str, image: Vec<u8>) -> Form {
    Form::new().text("metadata", meta.to_owned()).part("image", Part::bytes(image))
}

fn expect_http(got: (u16, Value), status: u16, code: &str, words: &str) {
    assert_eq!(got.0, status, "{}", got.1);
    assert_eq!(got.1["error"]["code"], code, "{}", got.1);
    let message = got.1["error"]["message"].as_str().unwrap();
    assert!(message.contains(words), "message {message:?} should mention {words:?}");
}

fn expect_grpc<T: std::fmt::Debug>(got: Result<tonic::Response<T>, tonic::Status>, code: tonic::Code, words: &str) {
    let status = got.unwrap_err();
    assert_eq!(status.code(), code, "{status:?}");
    assert!(status.message().contains(words), "message {:?} should mention {words:?}", status.message());
}

async fn bad_input_is_refused_and_nothing_changes(backend: Backend) {
    let data = TestData::new(backend).await;
    let mut config = data.config();
    config.limits.max_image_bytes = LIMIT;
    config.limits.max_batch_bytes = BATCH_LIMIT;
    let server = TestServer::start(config).await;
    server.create_site("lab").await;
    let (status, _) = server.register("lab", metadata("a", 0, 0.0, 0.0, 0.0), jpeg(64, 48, 0)).await;
    assert_eq!(status, 201);
    let mut grpc = server.grpc().await;
    grpc.register_reference(grpc_item("a", 1, at(0.2, 0.0, 0.0), jpeg(64, 48, 1))).await.unwrap();
    let blobs_before = files_below(&data.blob_dir());
    let (_, listing_before) = server.get_json("/v1/sites/lab/references").await;
    let meta = metadata("a", 5, 1.0, 0.0, 0.0).to_string();

    // Image bytes that do not decode.
    expect_http(
        http_form(&server, "lab", form(&meta, b"\x89PNG\r\n\x1a\nbroken".to_vec())).await,
        422,
        "bad_image",
        "does not decode",
    );
    expect_grpc(
        grpc.register_reference(grpc_item("a", 5, at(1.0, 0.0, 0.0), b"garbage".to_vec())).await,
        tonic::Code::InvalidArgument,
        "neither PNG nor JPEG",
    );

    // An image over the byte limit (the service's own check) ...
    let big = vec![0u8; LIMIT + 1];
    expect_http(
        http_form(&server, "lab", form(&meta, big.clone())).await,
        413,
        "payload_too_large",
        &LIMIT.to_string(),
    );
    expect_grpc(
        grpc.register_reference(grpc_item("a", 5, at(1.0, 0.0, 0.0), big)).await,
        tonic::Code::ResourceExhausted,
        &LIMIT.to_string(),
    );
    // ... and a body over the transport limit: a batch whose second image
    // ends past `limits.max_batch_bytes`. The first item (small, so that it
    // arrives before the body passes the limit) was read and refused on its
    // own, so the batch is answered: that item's outcome, and the break as
    // `aborted`.
    let batch = Form::new()
        .text("metadata", meta.clone())
        .part("image", Part::bytes(vec![1u8; 1000]))
        .text("metadata", meta.clone())
        .part("image", Part::bytes(vec![2u8; BATCH_LIMIT]));
    let r = server.client.post(server.url("/v1/sites/lab/references/batch")).multipart(batch).send().await.unwrap();
    let (status, body): (u16, Value) = (r.status().as_u16(), r.json().await.unwrap());
    assert_eq!(status, 200, "{body}");
    // (The second image is over `max_image_bytes` too: whether its own refusal is read before the body's
    // depends on how the upload was split into reads, so only what holds either way is asserted.)
    assert_eq!(body["registered"], 0, "{body}");
    assert_eq!(body["results"][0]["error"]["code"], "bad_image", "{body}");
    assert_eq!(body["aborted"]["code"], "payload_too_large", "{body}");
    let message = body["aborted"]["message"].as_str().unwrap();
    assert!(message.contains(&format!("request body exceeds the limit of {BATCH_LIMIT} bytes")), "{body}");
    // A form that breaks before its first item is refused as a whole.
    let broken =
        Form::new().text("thumbnail", "x").text("metadata", meta.clone()).part("image", Part::bytes(jpeg(8, 8, 9)));
    let r = server.client.post(server.url("/v1/sites/lab/references/batch")).multipart(broken).send().await.unwrap();
    expect_http(
        (r.status().as_u16(), r.json().await.unwrap()),
        400,
        "malformed_request",
        "unexpected part `thumbnail`",
    );
    let huge = vec![0u8; LIMIT * 4];
    let status = grpc.register_reference(grpc_item("a", 5, at(1.0, 0.0, 0.0), huge)).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::OutOfRange, "{status:?}");
    assert!(status.message().contains("too large"), "{status:?}");

    // A PNG whose header claims 100000×100000 pixels.
    let bomb = png_claiming(100_000, 100_000);
    expect_http(http_form(&server, "lab", form(&meta, bomb.clone())).await, 413, "image_too_large", "100000x100000");
    expect_grpc(
        grpc.register_reference(grpc_item("a", 5, at(1.0, 0.0, 0.0), bomb)).await,
        tonic::Code::InvalidArgument,
        "100000x100000",
    );

    // Non-finite or out-of-range pose values (JSON has no NaN: an overflowing number stands in).
    let out_of_range = metadata("a", 5, 1.0, 0.0, 9.0).to_string();
    expect_http(
        http_form(&server, "lab", form(&out_of_range, jpeg(8, 8, 5))).await,
        400,
        "invalid_argument",
        "pose.yaw",
    );
    let overflow = meta.replace("\"x\":1.0", "\"x\":1e999");
    expect_http(http_form(&server, "lab", form(&overflow, jpeg(8, 8, 5))).await, 400, "malformed_request", "metadata");
    expect_grpc(
        grpc.register_reference(grpc_item("a", 5, at(f64::NAN, 0.0, 0.0), jpeg(8, 8, 5))).await,
        tonic::Code::InvalidArgument,
        "pose.x",
    );
    expect_grpc(
        grpc.register_reference(grpc_item("a", 5, at(0.0, 2e6, 0.0), jpeg(8, 8, 5))).await,
        tonic::Code::InvalidArgument,
        "pose.y",
    );
    let (status, body) =
        server.post_json("/v1/sites/lab/pair", json!({"pose": {"x": 0.0, "y": 0.0, "yaw": -7.0}})).await;
    expect_http((status, body), 400, "invalid_argument", "pose.yaw");
    expect_grpc(
        grpc.pair(pb::PairRequest { site_id: "lab".into(), pose: at(0.0, f64::INFINITY, 0.0), options: None }).await,
        tonic::Code::InvalidArgument,
        "pose.y",
    );
    let bad_option = pb::PairingOptions { max_yaw_deg: Some(-1.0), ..Default::default() };
    expect_grpc(
        grpc.pair(pb::PairRequest { site_id: "lab".into(), pose: at(0.0, 0.0, 0.0), options: Some(bad_option) }).await,
        tonic::Code::InvalidArgument,
        "options.max_yaw_deg",
    );

    // Unknown site.
    expect_http(http_form(&server, "nope", form(&meta, jpeg(8, 8, 5))).await, 404, "not_found", "site nope");
    expect_grpc(
        grpc.register_reference(pb::RegisterReferenceRequest {
            site_id: "nope".into(),
            ..grpc_item("a", 5, at(1.0, 0.0, 0.0), jpeg(8, 8, 5))
        })
        .await,
        tonic::Code::NotFound,
        "site nope",
    );
    expect_http(
        server.post_json("/v1/sites/nope/pair", json!({"pose": {"x": 0.0, "y": 0.0, "yaw": 0.0}})).await,
        404,
        "not_found",
        "site nope",
    );

    // Duplicate (run, index), with a different image (so a new blob is written and must be swept, not kept).
    expect_http(
        server.register("lab", metadata("a", 1, 9.0, 9.0, 0.0), jpeg(64, 48, 7)).await,
        409,
        "already_exists",
        "index 1 in run a",
    );
    expect_grpc(
        grpc.register_reference(grpc_item("a", 0, at(9.0, 9.0, 0.0), jpeg(64, 48, 8))).await,
        tonic::Code::AlreadyExists,
        "index 0 in run a",
    );
    expect_http(server.post_json("/v1/sites", json!({"id": "lab"})).await, 409, "already_exists", "site lab");

    // A missing part (gRPC: a missing field).
    let no_image = Form::new().text("metadata", meta.clone());
    expect_http(http_form(&server, "lab", no_image).await, 400, "malformed_request", "missing part `image`");
    let no_metadata = Form::new().part("image", Part::bytes(jpeg(8, 8, 5)));
    expect_http(http_form(&server, "lab", no_metadata).await, 400, "malformed_request", "missing part `metadata`");
    expect_grpc(
        grpc.register_reference(grpc_item("a", 5, None, jpeg(8, 8, 5))).await,
        tonic::Code::InvalidArgument,
        "pose: is required",
    );
    expect_grpc(
        grpc.register_reference(grpc_item("a", 5, at(1.0, 0.0, 0.0), Vec::new())).await,
        tonic::Code::InvalidArgument,
        "empty",
    );

    // Malformed JSON (gRPC: a malformed text field).
    expect_http(
        http_form(&server, "lab", form("{\"run_id\": \"a\",", jpeg(8, 8, 5))).await,
        400,
        "malformed_request",
        "metadata",
    );
    let r = server
        .client
        .post(server.url("/v1/sites/lab/pair"))
        .header("content-type", "application/json")
        .body("{\"pose\": ")
        .send()
        .await
        .unwrap();
    expect_http((r.status().as_u16(), r.json().await.unwrap()), 400, "malformed_request", "JSON syntax");
    let mut bad_time = grpc_item("a", 5, at(1.0, 0.0, 0.0), jpeg(8, 8, 5));
    bad_time.captured_at = "yesterday".into();
    expect_grpc(grpc.register_reference(bad_time).await, tonic::Code::InvalidArgument, "captured_at");

    // A wrong content type (gRPC: an image of another format).
    let r = server
        .client
        .post(server.url("/v1/sites/lab/references"))
        .header("content-type", "text/plain")
        .body("hello")
        .send()
        .await
        .unwrap();
    expect_http((r.status().as_u16(), r.json().await.unwrap()), 415, "unsupported_media_type", "multipart/form-data");
    let r = server.client.post(server.url("/v1/sites/lab/pair")).body("{}").send().await.unwrap();
    expect_http((r.status().as_u16(), r.json().await.unwrap()), 415, "unsupported_media_type", "application/json");
    expect_grpc(
        grpc.register_reference(grpc_item("a", 5, at(1.0, 0.0, 0.0), b"GIF89a\x01\x00\x01\x00\x00\x00\x00;".to_vec()))
            .await,
        tonic::Code::InvalidArgument,
        "gif",
    );

    // Nothing already stored changed: same rows, and after a sweep the same blobs.
    let (_, listing_after) = server.get_json("/v1/sites/lab/references").await;
    assert_eq!(listing_before, listing_after);
    server.sweep_now().await;
    assert_eq!(files_below(&data.blob_dir()), blobs_before);
}

on_both_backends!(bad_input_is_refused_and_nothing_changes);

/// A multipart request of `parts` (name, bytes) for `path`, as raw HTTP/1.1.
fn raw_form(path: &str, parts: &[(&str, &[u8])]) -> Vec<u8> {
    let boundary = "raw-form-boundary";
    let mut body = Vec::new();
    for (name, bytes) in parts {
        body.extend_from_slice(
            format!("--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n").as_bytes(),
        );
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    let mut request = format!(
        "POST {path} HTTP/1.1\r\nHost: localhost\r\nContent-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    request.extend_from_slice(&body);
    request
}

/// Writes `request` on an open connection while reading its response (a
/// refusal may come before the upload ends); the status, the body, and
/// whether the whole request could be written.
async fn exchange(stream: &mut tokio::net::TcpStream, request: &[u8]) -> (u16, String, std::io::Result<()>) {
    use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt};
    let (reader, mut writer) = stream.split();
    let write = writer.write_all(request);
    let read = async {
        let mut reader = tokio::io::BufReader::new(reader);
        let (mut status, mut length) = (0, 0);
        loop {
            let mut line = String::new();
            reader.read_line(&mut line).await.expect("the response is readable");
            assert!(!line.is_empty(), "the server closed the connection without (the rest of) a response");
            let line = line.trim_end();
            if line.is_empty() {
                break;
            }
            if let Some(code) = line.strip_prefix("HTTP/1.1 ") {
                status = code[..3].parse().unwrap();
            } else if let Some((name, value)) = line.split_once(':') {
                if name.eq_ignore_ascii_case("content-length") {
                    length = value.trim().parse().unwrap();
                }
            }
        }
        let mut body = vec![0; length];
        reader.read_exact(&mut body).await.expect("the response body is readable");
        (status, String::from_utf8(body).unwrap())
    };
    let (written, (status, body)) = tokio::join!(write, read);
    (status, body, written)
}

/// A form refused on its first part while its large image is still being
/// uploaded: the client can send it all, reads the refusal with its reason,
/// and the same connection serves the next request.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_form_refused_early_is_read_to_its_end_and_the_connection_stays_open() {
    let data = TestData::new(Backend::Sqlite).await;
    let server = TestServer::start(data.config()).await;
    server.create_site("lab").await;
    let image = vec![0u8; 8 << 20];
    let address = server.http.trim_start_matches("http://");
    let mut connection = tokio::net::TcpStream::connect(address).await.unwrap();

    let detection = raw_form("/v1/sites/lab/detect", &[("metadata", b"{not json"), ("image", &image)]);
    let (status, body, written) = exchange(&mut connection, &detection).await;
    assert_eq!(status, 400, "{body}");
    assert!(body.contains("not valid detection JSON"), "{body}");
    written.expect("the whole detection upload is read");

    let registration = raw_form("/v1/sites/lab/references", &[("thumbnail", &image), ("image", &image)]);
    let (status, body, written) = exchange(&mut connection, &registration).await;
    assert_eq!(status, 400, "{body}");
    assert!(body.contains("unexpected part `thumbnail`"), "{body}");
    written.expect("the whole registration upload is read");

    let health = b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n";
    let (status, body, written) = exchange(&mut connection, health).await;
    assert_eq!(status, 200, "{body}");
    written.unwrap();
    server.stop().await;
}

/// Refusals that come from the HTTP layer itself (a query string that does not parse, a method the route
/// does not take) have the same JSON error body as the service's; a truncated JPEG is refused; a time is
/// answered at the precision it is stored at.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_layer_refusals_have_the_error_body_and_times_read_back_as_answered() {
    let data = TestData::new(Backend::Sqlite).await;
    let server = TestServer::start(data.config()).await;
    server.create_site("lab").await;
    for (query, words) in [
        ("/v1/sites/lab/references?limit=abc", "limit"),
        ("/v1/sites/lab/references?colour=red", "colour"),
        ("/v1/sites/lab/references/near?x=1&y=2", "radius_m"),
    ] {
        expect_http(server.get_json(query).await, 400, "malformed_request", words);
    }
    let response = server.client.delete(server.url("/v1/sites/lab")).send().await.unwrap();
    assert_eq!(response.headers()["allow"], "GET,HEAD");
    let got = (response.status().as_u16(), response.json::<Value>().await.unwrap());
    expect_http(got, 405, "method_not_allowed", "DELETE");

    let whole = jpeg(64, 48, 1);
    let truncated = whole[..whole.len() / 2].to_vec();
    let meta = json!({"run_id": "a", "index": 0, "pose": {"x": 0.0, "y": 0.0, "yaw": 0.0},
        "captured_at": "2026-12-01T10:00:00.123456789Z"});
    expect_http(server.register("lab", meta.clone(), truncated).await, 422, "bad_image", "truncated");
    let (status, created) = server.register("lab", meta, whole).await;
    assert_eq!(status, 201, "{created}");
    assert_eq!(created["captured_at"], "2026-12-01T10:00:00.123456+00:00");
    let (_, listed) = server.get_json("/v1/sites/lab/references").await;
    assert_eq!(listed["references"][0]["captured_at"], created["captured_at"]);
    let (status, created) = server.post_json("/v1/sites", json!({"id": "lab-2"})).await;
    assert_eq!(status, 201, "{created}");
    let (_, read) = server.get_json("/v1/sites/lab-2").await;
    assert_eq!(read["created_at"], created["created_at"]);
    server.stop().await;
}

/// A batch that breaks off part-way is answered with the items before the break, those stored, and the
/// break as `aborted`, on both protocols; an image over its limit inside a batch is that item's refusal.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_broken_off_part_way_answers_the_items_it_stored() {
    let data = TestData::new(Backend::Sqlite).await;
    let mut config = data.config();
    config.limits.max_image_bytes = LIMIT;
    config.limits.max_batch_bytes = BATCH_LIMIT * 4;
    let server = TestServer::start(config).await;
    server.create_site("lab").await;
    let meta = |index: u64| metadata("a", index, index as f64, 0.0, 0.0).to_string();
    let batch = Form::new()
        .text("metadata", meta(10))
        .part("image", Part::bytes(jpeg(16, 16, 10)))
        .text("metadata", meta(11))
        .part("image", Part::bytes(vec![3u8; LIMIT + 1]))
        .text("metadata", meta(12))
        .part("image", Part::bytes(jpeg(16, 16, 12)))
        .text("thumbnail", "not a part of a batch");
    let r = server.client.post(server.url("/v1/sites/lab/references/batch")).multipart(batch).send().await.unwrap();
    let (status, body): (u16, Value) = (r.status().as_u16(), r.json().await.unwrap());
    assert_eq!(status, 200, "{body}");
    assert_eq!((body["registered"].as_u64(), body["failed"].as_u64()), (Some(2), Some(1)), "{body}");
    assert_eq!(body["results"][1]["error"]["code"], "payload_too_large", "{body}");
    assert_eq!(body["results"][2]["reference"]["index"], 12, "{body}");
    assert_eq!(body["aborted"]["code"], "malformed_request", "{body}");
    assert!(body["aborted"]["message"].as_str().unwrap().contains("thumbnail"), "{body}");
    let (_, listed) = server.get_json("/v1/sites/lab/references").await;
    let indices: Vec<u64> =
        listed["references"].as_array().unwrap().iter().map(|r| r["index"].as_u64().unwrap()).collect();
    assert_eq!(indices, [10, 12]);

    // gRPC: the second message is over the transport limit; the first is answered and stored.
    let items = vec![
        grpc_item("b", 0, at(0.0, 1.0, 0.0), jpeg(16, 16, 20)),
        grpc_item("b", 1, at(0.0, 1.1, 0.0), vec![0u8; LIMIT * 4]),
    ];
    let answer = server.grpc().await.register_references(futures::stream::iter(items)).await.unwrap().into_inner();
    assert_eq!((answer.registered, answer.failed, answer.results.len()), (1, 0, 1), "{answer:?}");
    let aborted = answer.aborted.expect("the break is reported");
    assert_eq!(aborted.code, "payload_too_large", "{aborted:?}");
    let (_, listed) = server.get_json("/v1/sites/lab/references?run_id=b").await;
    assert_eq!(listed["references"].as_array().unwrap().len(), 1);
    server.stop().await;
}

/// A batch still open when its time limit (the request's less a tenth) passes is answered with the items
/// it stored and `aborted` `unavailable`, before the transport's limit would cut it off with a bare 503
/// (HTTP) or CANCELLED (gRPC) that hides what was stored. Here the client stalls after its first item.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_that_runs_out_of_time_answers_the_items_it_stored() {
    let data = TestData::new(Backend::Sqlite).await;
    let mut config = data.config();
    config.server.request_timeout_s = 5;
    let server = TestServer::start(config).await;
    server.create_site("lab").await;

    // HTTP: the form's first item, then nothing more of the body its length announces.
    let image = jpeg(16, 16, 1);
    let first = raw_form(
        "/v1/sites/lab/references/batch",
        &[("metadata", metadata("a", 0, 0.0, 0.0, 0.0).to_string().as_bytes()), ("image", &image)],
    );
    let head_end = first.windows(4).position(|w| w == b"\r\n\r\n").unwrap() + 4;
    let head = String::from_utf8(first[..head_end].to_vec()).unwrap();
    let length = first.len() - head_end;
    // The first item and the next part's boundary, which ends it; the rest of the form (a second item's
    // metadata part of 200 kB) comes only after the answer.
    let body = &first[head_end..];
    let mut sent = body.strip_suffix(b"--raw-form-boundary--\r\n").unwrap().to_vec();
    sent.extend_from_slice(b"--raw-form-boundary\r\n");
    let mut rest = b"Content-Disposition: form-data; name=\"metadata\"\r\n\r\n".to_vec();
    rest.extend_from_slice(&vec![b' '; 200_000]);
    rest.extend_from_slice(b"\r\n--raw-form-boundary--\r\n");
    let announced = format!("Content-Length: {}", sent.len() + rest.len());
    let mut stalled = head.replace(&format!("Content-Length: {length}"), &announced).into_bytes();
    stalled.extend_from_slice(&sent);
    let address = server.http.trim_start_matches("http://");
    let mut connection = tokio::net::TcpStream::connect(address).await.unwrap();
    let started = std::time::Instant::now();
    let (status, answer, _) = exchange(&mut connection, &stalled).await;
    let waited = started.elapsed();
    assert_eq!(status, 200, "{answer}");
    let answer: Value = serde_json::from_str(&answer).unwrap();
    assert_eq!((answer["registered"].as_u64(), answer["failed"].as_u64()), (Some(1), Some(0)), "{answer}");
    assert_eq!(answer["aborted"]["code"], "unavailable", "{answer}");
    assert!(answer["aborted"]["message"].as_str().unwrap().contains("time limit of 4.5 s"), "{answer}");
    assert!(waited >= std::time::Duration::from_millis(4400), "answered after {waited:?}");
    // The rest of the upload is read behind the answer: the client can finish it, and the connection
    // serves its next request.
    tokio::io::AsyncWriteExt::write_all(&mut connection, &rest).await.expect("the rest of the upload is read");
    let (status, body, _) = exchange(&mut connection, b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n").await;
    assert_eq!(status, 200, "{body}");

    // gRPC: the stream's first item, then the client holds the stream open past its own deadline (3 s,
    // sooner than the server's), which the batch answers before: 3 s less a tenth.
    let (send, items) = tokio::sync::mpsc::channel(1);
    send.send(grpc_item("b", 0, at(0.0, 1.0, 0.0), jpeg(16, 16, 2))).await.unwrap();
    let mut call = tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(items));
    call.set_timeout(std::time::Duration::from_secs(3));
    let answer = server.grpc().await.register_references(call).await.expect("answered, not cancelled").into_inner();
    drop(send);
    assert_eq!((answer.registered, answer.failed), (1, 0), "{answer:?}");
    let aborted = answer.aborted.expect("the time limit is reported");
    assert_eq!(aborted.code, "unavailable", "{aborted:?}");
    assert!(aborted.message.contains("time limit of 2.7 s"), "{aborted:?}");

    for run in ["a", "b"] {
        let (_, listed) = server.get_json(&format!("/v1/sites/lab/references?run_id={run}")).await;
        assert_eq!(listed["references"].as_array().unwrap().len(), 1, "run {run}: {listed}");
    }
    server.stop().await;
}
