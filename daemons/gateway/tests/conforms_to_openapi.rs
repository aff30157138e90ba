//! Promise: every answer the phone API gives — each success and each error status — is
//! declared for its path and method in `docs/openapi.json` and has the declared shape
//! (validated with JSON Schema 2020-12, OpenAPI 3.1's dialect, by the jsonschema crate). The server runs in-process
//! on a real socket with a stand-in optimizer behind the queue.

use std::sync::Arc;
use std::time::Duration;

use evsbox_gateway::api::{router, AppState, Job, Limits};
use evsbox_gateway::serve::ServeSettings;
use evsbox_gateway::tokens::TokenStore;
use evsbox_schemas::fixed_str::FixedStr;
use evsbox_schemas::gateway_to_optimizer::{LocalizeReply, LocalizeStatus};
use serde_json::{json, Value};

/// The JSON pointer of `path` as a token (RFC 6901: `~` → `~0`, `/` → `~1`).
fn pointer_token(text: &str) -> String {
    text.replace('~', "~0").replace('/', "~1")
}

/// Checks `body` against the schema the document declares for `status` of `method path`,
/// with a JSON Schema 2020-12 validator (OpenAPI 3.1's dialect). The whole document is the
/// root, so the schema's `$ref`s into `#/components` resolve as an OpenAPI tool resolves them.
fn conforms(doc: &Value, path: &str, method: &str, status: u16, body: &Value) {
    let operation = &doc["paths"][path][method];
    assert!(
        operation.is_object(),
        "{method} {path} is not in the OpenAPI document"
    );
    let mut response = operation["responses"]
        .get(status.to_string())
        .unwrap_or_else(|| {
            panic!("{method} {path} answered {status}, which the document does not declare")
        });
    let mut pointer = format!(
        "#/paths/{}/{method}/responses/{status}",
        pointer_token(path)
    );
    if let Some(shared) = response.get("$ref").and_then(Value::as_str) {
        pointer = shared.to_string();
        response = doc
            .pointer(shared.trim_start_matches('#'))
            .unwrap_or_else(|| panic!("{shared} is not in the document"));
    }
    assert!(
        response["content"]["application/json"]["schema"].is_object(),
        "{method} {path} {status} declares no JSON schema"
    );
    let schema = format!(
        "{pointer}/content/{}/schema",
        pointer_token("application/json")
    );
    matches_schema(doc, &schema, body, &format!("{method} {path} {status}"));
}

/// Asserts that `body` is valid against the schema at `pointer` (`#/…`) of the document.
fn matches_schema(doc: &Value, pointer: &str, body: &Value, what: &str) {
    let errors = schema_errors(doc, pointer, body, what);
    assert!(
        errors.is_empty(),
        "{what}: {body} does not conform: {errors:?}"
    );
}

/// Every way `body` breaks the schema at `pointer`, each with the instance path.
fn schema_errors(doc: &Value, pointer: &str, body: &Value, what: &str) -> Vec<String> {
    let mut root = doc.clone();
    root["$ref"] = json!(pointer);
    let validator = jsonschema::options()
        .with_draft(jsonschema::Draft::Draft202012)
        .build(&root)
        .unwrap_or_else(|e| panic!("the schema of {what} does not build: {e}"));
    validator
        .iter_errors(body)
        .map(|e| format!("{}: {e}", e.instance_path()))
        .collect()
}

#[test]
fn the_validator_refuses_answers_that_break_the_document() {
    let doc = openapi();
    let answer = json!({
        "id": "q", "pose": {"position": [0.0, 0.0, 0.0], "orientation": [1.0, 0.0, 0.0, 0.0], "frame": "map"},
        "accuracy": {"position_m": 0.1, "orientation_deg": 1.0},
        "inliers": {"static": 10, "dynamic": 0}, "map_version": 1,
        "timings_ms": {"total": 1.0, "optimizer": 1.0}, "method_note": "static"
    });
    let localization = "#/components/schemas/Localization";
    assert_eq!(
        schema_errors(&doc, localization, &answer, "a whole answer"),
        Vec::<String>::new()
    );
    // The holder, as the gateway writes it (`holder_json`): associated, or refused with why.
    for holder in [
        json!({"status": "associated", "track_id": 41, "odometry_yaw_deg": 40.0,
               "odometry_yaw_sigma_deg": 0.3, "residual_m": 0.02, "floor_position": [4.6, 2.7]}),
        json!({"status": "refused", "reason": "no track covers the phone's trajectory (0 tracks in view)"}),
    ] {
        let mut with_holder = answer.clone();
        with_holder["holder"] = holder;
        assert_eq!(
            schema_errors(
                &doc,
                localization,
                &with_holder,
                "an answer with its holder"
            ),
            Vec::<String>::new()
        );
    }
    let mut unknown_holder = answer.clone();
    unknown_holder["holder"] = json!({"status": "maybe"});
    assert!(!schema_errors(&doc, localization, &unknown_holder, "a holder status").is_empty());
    let mut no_pose = answer.clone();
    no_pose.as_object_mut().unwrap().remove("pose");
    assert!(!schema_errors(&doc, localization, &no_pose, "no pose").is_empty());
    let mut short = answer.clone();
    short["pose"]["orientation"] = json!("north");
    let errors = schema_errors(&doc, localization, &short, "a string orientation");
    assert!(
        errors.iter().any(|e| e.starts_with("/pose/orientation")),
        "{errors:?}"
    );
}

fn openapi() -> Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/openapi.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Serves `state` on a free local port; the runtime must live as long as the test uses it.
fn serve(state: Arc<AppState>) -> (tokio::runtime::Runtime, std::net::SocketAddr) {
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .unwrap();
    let address = listener.local_addr().unwrap();
    let app = router(state);
    let settings = ServeSettings {
        header_read_timeout: HEADER_READ_TIMEOUT,
        max_connections: 64,
    };
    runtime.spawn(evsbox_gateway::serve::serve(
        listener,
        app,
        settings,
        Arc::default(),
        None,
    ));
    (runtime, address)
}

/// The test server's header deadline (the shipped default is 10 s).
const HEADER_READ_TIMEOUT: Duration = Duration::from_secs(1);

#[test]
fn a_client_trickling_its_header_is_disconnected() {
    use std::io::{Read, Write};
    let (jobs, _queue) = tokio::sync::mpsc::channel(1);
    let state = AppState::new("/nonexistent".into(), Limits::default(), jobs);
    let (_runtime, address) = serve(state);
    // Slowloris: a byte of header every 100 ms, never the blank line that ends it. Before
    // the deadline existed such a socket stayed open as long as the client kept trickling.
    let mut socket = std::net::TcpStream::connect(address).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    socket
        .write_all(b"GET /v1/health HTTP/1.1\r\nHost: box\r\n")
        .unwrap();
    let started = std::time::Instant::now();
    let mut closed = false;
    let mut byte = [0u8; 512];
    while started.elapsed() < HEADER_READ_TIMEOUT * 20 {
        if socket.write_all(b"X").is_err() {
            closed = true;
            break;
        }
        match socket.read(&mut byte) {
            // The server's 408, or its close.
            Ok(_) => {
                closed = true;
                break;
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(_) => {
                closed = true;
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        closed,
        "a socket trickling its header was kept for {:?}",
        started.elapsed()
    );
    // A client that sends its request at once is served as before.
    let mut prompt = std::net::TcpStream::connect(address).unwrap();
    prompt
        .write_all(b"GET /v1/health HTTP/1.1\r\nHost: box\r\nConnection: close\r\n\r\n")
        .unwrap();
    let mut answer = String::new();
    prompt.read_to_string(&mut answer).unwrap();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
}

fn png(w: u32, h: u32) -> Vec<u8> {
    use opencv::prelude::*;
    let image = opencv::core::Mat::new_rows_cols_with_default(
        h as i32,
        w as i32,
        opencv::core::CV_8UC1,
        opencv::core::Scalar::all(90.0),
    )
    .unwrap();
    let mut out = opencv::core::Vector::<u8>::new();
    opencv::imgcodecs::imencode(".png", &image, &mut out, &opencv::core::Vector::new()).unwrap();
    assert!(!image.empty());
    out.to_vec()
}

fn multipart(image: &[u8], request: &Value) -> (String, Vec<u8>) {
    let b = "conformance-boundary";
    let mut body = format!("--{b}\r\nContent-Disposition: form-data; name=\"request\"\r\n\r\n{request}\r\n--{b}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"q.png\"\r\nContent-Type: image/png\r\n\r\n").into_bytes();
    body.extend_from_slice(image);
    body.extend_from_slice(format!("\r\n--{b}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={b}"), body)
}

/// A token file in a fresh directory (kept alive by the caller) with one device's token.
fn token_file(device: &str) -> (tempfile::TempDir, std::path::PathBuf, String) {
    let dir = tempfile::tempdir().unwrap();
    let tokens_path = dir.path().join("tokens.json");
    let (token, _) = TokenStore::open(&tokens_path)
        .unwrap()
        .issue(device)
        .unwrap();
    (dir, tokens_path, token)
}

#[test]
fn every_answer_is_declared_and_shaped_as_documented() {
    let doc = openapi();
    let (_dir, tokens_path, token) = token_file("tester");
    let (jobs_in, mut jobs_out) = tokio::sync::mpsc::channel::<Job>(4);
    // Stand-in optimizer: 64-px-wide queries are localized, others are not.
    std::thread::spawn(move || {
        while let Some(job) = jobs_out.blocking_recv() {
            let mut reply = LocalizeReply::zeroed();
            reply.query_id = job.header.query_id;
            reply.map_version = 7;
            if job.header.camera.width == 64 {
                reply.status = LocalizeStatus::Localized as u32;
                reply.position = [1.0, 2.0, 1.5];
                reply.orientation = [1.0, 0.0, 0.0, 0.0];
                reply.accuracy_position_m = 0.05;
                reply.accuracy_orientation_deg = 0.5;
                reply.inliers_static = 40;
            } else {
                reply.status = LocalizeStatus::NotLocalized as u32;
                reply.reason = FixedStr::new("not localized: 3 inliers, 12 needed");
            }
            let _ = job.reply.send(Some(reply));
        }
    });
    let limits = Limits {
        max_body_bytes: 1 << 20,
        rate_per_s: 1.0,
        burst: 12.0,
        optimizer_timeout: Duration::from_secs(2),
        ..Limits::default()
    };
    let state = AppState::new(tokens_path, limits, jobs_in);
    let (_runtime, address) = serve(Arc::clone(&state));
    let base = format!("http://{address}");
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let post = |token: Option<&str>, content_type: &str, body: &[u8]| -> (u16, Value) {
        let mut r = agent
            .post(format!("{base}/v1/localize"))
            .header("Content-Type", content_type);
        if let Some(t) = token {
            r = r.header("Authorization", &format!("Bearer {t}"));
        }
        let mut response = r.send(body).unwrap();
        (
            response.status().as_u16(),
            serde_json::from_str(&response.body_mut().read_to_string().unwrap()).unwrap(),
        )
    };
    let camera = |w: u32, h: u32| json!({"model": "PINHOLE", "width": w, "height": h, "params": [50.0, 50.0, w as f64 / 2.0, h as f64 / 2.0]});
    let mut seen = std::collections::BTreeSet::new();
    let mut expect = |status: u16, answer: (u16, Value)| {
        assert_eq!(answer.0, status, "{}", answer.1);
        conforms(&doc, "/v1/localize", "post", answer.0, &answer.1);
        seen.insert(status);
    };
    let (ct, body) = multipart(
        &png(64, 48),
        &json!({"id": "a", "camera": camera(64, 48), "timestamp": 5}),
    );
    let ok = post(Some(&token), &ct, &body);
    assert_eq!(ok.1["id"], "a");
    assert_eq!(ok.1["map_version"], 7);
    expect(200, ok);
    let (ct, body) = multipart(&png(80, 48), &json!({"id": "b", "camera": camera(80, 48)}));
    expect(422, post(Some(&token), &ct, &body));
    let (ct, body) = multipart(&png(64, 48), &json!({"id": "c", "camera": camera(64, 40)}));
    expect(400, post(Some(&token), &ct, &body)); // image size differs from the camera
    expect(401, post(None, &ct, &body));
    let (ct, body) = multipart(
        b"BM not an image",
        &json!({"id": "d", "camera": camera(64, 48)}),
    );
    expect(415, post(Some(&token), &ct, &body));
    let (ct, body) = multipart(
        &vec![0u8; 2 << 20],
        &json!({"id": "e", "camera": camera(64, 48)}),
    );
    expect(413, post(Some(&token), &ct, &body));
    // The refused body is left unread, so the answer closes the connection and says so.
    let refused = agent
        .post(format!("{base}/v1/localize"))
        .header("Content-Type", &ct)
        .header("Authorization", &format!("Bearer {token}"))
        .send(&body[..])
        .unwrap();
    assert_eq!(refused.status().as_u16(), 413);
    assert_eq!(
        refused
            .headers()
            .get("connection")
            .and_then(|v| v.to_str().ok()),
        Some("close")
    );
    let (ct, body) = multipart(&png(64, 48), &json!({"id": "f", "camera": camera(64, 48)}));
    let mut limited = None;
    for _ in 0..20 {
        let answer = post(Some(&token), &ct, &body);
        if answer.0 == 429 {
            limited = Some(answer);
            break;
        }
    }
    expect(429, limited.expect("a flood is rate limited"));
    let mut health = agent.get(format!("{base}/v1/health")).call().unwrap();
    let health_body: Value =
        serde_json::from_str(&health.body_mut().read_to_string().unwrap()).unwrap();
    conforms(
        &doc,
        "/v1/health",
        "get",
        health.status().as_u16(),
        &health_body,
    );
    let mut map = agent
        .get(format!("{base}/v1/map"))
        .header("Authorization", &format!("Bearer {token}"))
        .call()
        .unwrap();
    let map_body: Value = serde_json::from_str(&map.body_mut().read_to_string().unwrap()).unwrap();
    conforms(&doc, "/v1/map", "get", map.status().as_u16(), &map_body);
    let mut denied = agent.get(format!("{base}/v1/map")).call().unwrap();
    let denied_body: Value =
        serde_json::from_str(&denied.body_mut().read_to_string().unwrap()).unwrap();
    conforms(
        &doc,
        "/v1/map",
        "get",
        denied.status().as_u16(),
        &denied_body,
    );
    // 503 (optimizer gone) is exercised against the real daemons in
    // tests/phone_api_over_http_e2e.rs; its body is the same Error shape as these.
    assert_eq!(seen.len(), 7, "{seen:?}");
}

#[test]
fn the_stream_answers_each_query_message_in_the_documented_shapes() {
    let doc = openapi();
    assert!(doc["paths"]["/v1/stream"]["get"]["responses"]["101"].is_object());
    let (_dir, tokens_path, token) = token_file("walker");
    let (jobs_in, mut jobs_out) = tokio::sync::mpsc::channel::<Job>(4);
    std::thread::spawn(move || {
        while let Some(job) = jobs_out.blocking_recv() {
            let mut reply = LocalizeReply::zeroed();
            reply.status = LocalizeStatus::Localized as u32;
            reply.orientation = [1.0, 0.0, 0.0, 0.0];
            reply.map_version = 3;
            let _ = job.reply.send(Some(reply));
        }
    });
    let state = AppState::new(tokens_path, Limits::default(), jobs_in);
    let (_runtime, address) = serve(state);
    // Without a token the upgrade is refused.
    let refused = tungstenite::connect(format!("ws://{address}/v1/stream"));
    assert!(
        matches!(refused, Err(tungstenite::Error::Http(ref r)) if r.status() == 401),
        "{refused:?}"
    );
    let mut request = tungstenite::client::IntoClientRequest::into_client_request(format!(
        "ws://{address}/v1/stream"
    ))
    .unwrap();
    request
        .headers_mut()
        .insert("Authorization", format!("Bearer {token}").parse().unwrap());
    let (mut socket, response) = tungstenite::connect(request).unwrap();
    assert_eq!(response.status(), 101);
    for k in 0..3 {
        let json = json!({"id": format!("walk-{k}"), "camera": {"model": "PINHOLE", "width": 64, "height": 48, "params": [50.0, 50.0, 32.0, 24.0]}}).to_string();
        let mut message = (json.len() as u32).to_le_bytes().to_vec();
        message.extend_from_slice(json.as_bytes());
        message.extend_from_slice(&png(64, 48));
        socket
            .send(tungstenite::Message::Binary(message.into()))
            .unwrap();
        let answer: Value =
            serde_json::from_str(socket.read().unwrap().to_text().unwrap()).unwrap();
        assert_eq!(answer["id"], format!("walk-{k}"));
        matches_schema(
            &doc,
            "#/components/schemas/Localization",
            &answer,
            "stream answer",
        );
    }
    socket
        .send(tungstenite::Message::Binary(
            vec![200, 0, 0, 0, b'{'].into(),
        ))
        .unwrap();
    let error: Value = serde_json::from_str(socket.read().unwrap().to_text().unwrap()).unwrap();
    assert_eq!(error["status"], 400);
    matches_schema(
        &doc,
        "#/components/schemas/StreamError",
        &error,
        "stream error",
    );
    socket
        .send(tungstenite::Message::Text("hello".into()))
        .unwrap();
    let error: Value = serde_json::from_str(socket.read().unwrap().to_text().unwrap()).unwrap();
    assert_eq!(error["error"]["code"], "malformed");
}

/// A stand-in optimizer that answers every query "not localized".
fn refusing_optimizer() -> tokio::sync::mpsc::Sender<Job> {
    let (jobs_in, mut jobs_out) = tokio::sync::mpsc::channel::<Job>(4);
    std::thread::spawn(move || {
        while let Some(job) = jobs_out.blocking_recv() {
            let mut reply = LocalizeReply::zeroed();
            reply.query_id = job.header.query_id;
            reply.status = LocalizeStatus::NotLocalized as u32;
            reply.reason = FixedStr::new("not localized: 0 inliers");
            let _ = job.reply.send(Some(reply));
        }
    });
    jobs_in
}

#[test]
fn abuse_and_standards_are_answered_in_the_contract() {
    let doc = openapi();
    let (_dir, tokens_path, token) = token_file("prober");
    let limits = Limits {
        max_body_bytes: 1 << 20,
        burst: 100.0,
        ..Limits::default()
    };
    let state = AppState::new(tokens_path, limits, refusing_optimizer());
    let (_runtime, address) = serve(state);
    let base = format!("http://{address}");
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let read = |mut response: ureq::http::Response<ureq::Body>| -> (u16, Value, Option<String>) {
        let www = response
            .headers()
            .get("www-authenticate")
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        let status = response.status().as_u16();
        let text = response.body_mut().read_to_string().unwrap();
        let body = serde_json::from_str(&text)
            .unwrap_or_else(|e| panic!("status {status}: not JSON ({e}): {text:?}"));
        (status, body, www)
    };

    // Every 401 names its scheme; the scheme's name is case-insensitive.
    let (status, body, www) = read(agent.get(format!("{base}/v1/map")).call().unwrap());
    assert_eq!(status, 401);
    conforms(&doc, "/v1/map", "get", status, &body);
    assert_eq!(www.as_deref(), Some("Bearer realm=\"evsbox\""));
    for scheme in ["bearer", "BEARER", "Bearer"] {
        let (status, body, _) = read(
            agent
                .get(format!("{base}/v1/map"))
                .header("Authorization", &format!("{scheme} {token}"))
                .call()
                .unwrap(),
        );
        assert_eq!(status, 200, "{scheme}: {body}");
        // What /v1/map lists is what a query may name.
        let models = body["camera_models"].as_array().unwrap().clone();
        assert!(models.contains(&json!("OPENCV_FISHEYE")), "{body}");
        for model in models {
            let request = json!({"id": "m", "camera": {"model": model, "width": 64, "height": 48, "params": [50.0, 50.0, 32.0, 24.0]}});
            let (ct, payload) = multipart(&png(64, 48), &request);
            let (status, answer, _) = read(
                agent
                    .post(format!("{base}/v1/localize"))
                    .header("Content-Type", &ct)
                    .header("Authorization", &format!("Bearer {token}"))
                    .send(&payload[..])
                    .unwrap(),
            );
            assert!(
                !answer.to_string().contains("unknown camera model"),
                "{model}: {status} {answer}"
            );
        }
    }
    let (status, _, www) = read(
        agent
            .get(format!("{base}/v1/map"))
            .header("Authorization", "Bearer not-a-token")
            .call()
            .unwrap(),
    );
    assert_eq!((status, www.is_some()), (401, true));

    // A method an endpoint does not take: 405, in the Error shape.
    for (method, path) in [
        ("GET", "/v1/localize"),
        ("PUT", "/v1/map"),
        ("POST", "/v1/health"),
    ] {
        let request = ureq::http::Request::builder()
            .method(method)
            .uri(format!("{base}{path}"))
            .body(())
            .unwrap();
        let (status, body, _) = read(agent.run(request).unwrap());
        assert_eq!(status, 405, "{method} {path}: {body}");
        assert_eq!(body["error"]["code"], "method_not_allowed");
        let declared = doc["paths"][path]
            .as_object()
            .unwrap()
            .keys()
            .next()
            .unwrap()
            .clone();
        conforms(&doc, path, &declared, status, &body);
    }

    // The stream without upgrade headers: the token first (401), then the upgrade (400).
    let (status, body, _) = read(agent.get(format!("{base}/v1/stream")).call().unwrap());
    assert_eq!(status, 401, "{body}");
    let (status, body, _) = read(
        agent
            .get(format!("{base}/v1/stream"))
            .header("Authorization", &format!("Bearer {token}"))
            .call()
            .unwrap(),
    );
    assert_eq!(status, 400, "{body}");
    conforms(&doc, "/v1/stream", "get", status, &body);

    // A decompression bomb is refused from its header, before any decoding.
    let mut bomb = png(48, 36);
    bomb[16..20].copy_from_slice(&30000u32.to_be_bytes());
    bomb[20..24].copy_from_slice(&30000u32.to_be_bytes());
    let request = json!({"id": "bomb", "camera": {"model": "PINHOLE", "width": 480, "height": 360, "params": [400.0, 400.0, 240.0, 180.0]}});
    let post = |image: &[u8], request: &Value| {
        let (ct, payload) = multipart(image, request);
        read(
            agent
                .post(format!("{base}/v1/localize"))
                .header("Content-Type", &ct)
                .header("Authorization", &format!("Bearer {token}"))
                .send(&payload[..])
                .unwrap(),
        )
    };
    let (status, body, _) = post(&bomb, &request);
    assert_eq!(status, 400, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("30000×30000"),
        "{body}"
    );
    conforms(&doc, "/v1/localize", "post", status, &body);

    // A truncated JPEG is malformed (400), not a query that failed to localize (422).
    let jpeg = {
        use opencv::prelude::*;
        let image = opencv::core::Mat::new_rows_cols_with_default(
            48,
            64,
            opencv::core::CV_8UC1,
            opencv::core::Scalar::all(90.0),
        )
        .unwrap();
        assert!(!image.empty());
        let mut out = opencv::core::Vector::<u8>::new();
        opencv::imgcodecs::imencode(".jpg", &image, &mut out, &opencv::core::Vector::new())
            .unwrap();
        out.to_vec()
    };
    let request = json!({"id": "cut", "camera": {"model": "PINHOLE", "width": 64, "height": 48, "params": [50.0, 50.0, 32.0, 24.0]}});
    let (status, _, _) = post(&jpeg, &request);
    assert_eq!(status, 422, "the whole JPEG reaches the optimizer");
    let (status, body, _) = post(&jpeg[..jpeg.len() * 2 / 3], &request);
    assert_eq!(status, 400, "{body}");
    conforms(&doc, "/v1/localize", "post", status, &body);

    use std::io::{Read, Write};
    // A body declared at 1 GiB, of which 1 KiB comes: 413 from the header, no wait for the
    // rest (the client here never sends it, and never closes).
    let mut socket = std::net::TcpStream::connect(address).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    socket
        .write_all(
            format!(
                "POST /v1/localize HTTP/1.1\r\nHost: box\r\nAuthorization: Bearer {token}\r\nContent-Type: multipart/form-data; boundary=x\r\nContent-Length: 1073741824\r\n\r\n"
            )
            .as_bytes(),
        )
        .unwrap();
    socket.write_all(&[b'x'; 1024]).unwrap();
    let mut answer = vec![0u8; 4096];
    let n = socket.read(&mut answer).unwrap();
    let answer = String::from_utf8_lossy(&answer[..n]).to_string();
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    assert!(answer.contains("declares 1073741824 bytes"), "{answer}");

    // A chunked body (no Content-Length to judge it by) that runs past the limit inside the
    // image part: 413 when the limit trips, not a 400 about a broken stream.
    let mut socket = std::net::TcpStream::connect(address).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    let part = format!("--x\r\nContent-Disposition: form-data; name=\"image\"; filename=\"q.png\"\r\nContent-Type: image/png\r\n\r\n{}", "p".repeat(2 << 20));
    socket
        .write_all(
            format!(
                "POST /v1/localize HTTP/1.1\r\nHost: box\r\nAuthorization: Bearer {token}\r\nContent-Type: multipart/form-data; boundary=x\r\nTransfer-Encoding: chunked\r\n\r\n{:x}\r\n{part}\r\n",
                part.len()
            )
            .as_bytes(),
        )
        .ok(); // the server may answer and stop reading before all of it is sent
    let mut answer = vec![0u8; 4096];
    let n = socket.read(&mut answer).unwrap();
    let answer = String::from_utf8_lossy(&answer[..n]).to_string();
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    assert!(answer.contains("the body exceeds"), "{answer}");

    // HTTP/1.1 without Host: 400 in the Error shape.
    let mut socket = std::net::TcpStream::connect(address).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    socket
        .write_all(b"GET /v1/health HTTP/1.1\r\nConnection: close\r\n\r\n")
        .unwrap();
    let mut raw = String::new();
    socket.read_to_string(&mut raw).unwrap();
    assert!(raw.starts_with("HTTP/1.1 400"), "{raw}");
    let body: Value = serde_json::from_str(raw.split("\r\n\r\n").nth(1).unwrap()).unwrap();
    conforms(&doc, "/v1/health", "get", 400, &body);
}
