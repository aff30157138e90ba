//! Promise: a real HTTP client localizes synthetic phone queries end to end through the running
//! daemons (gateway → optimizer → mapserver), and malformed, oversized, unauthenticated and
//! flooding requests each get the right JSON error while well-formed ones keep being served;
//! with the optimizer gone the answer is 503, not a hang.

use std::time::Duration;

use evsbox_api::multipart::multipart_body;
use evsbox_dataset::layout::{read_poses, ColmapCamera};
use evsbox_e2e::{
    bin, camera_arg, evsbox_ok, free_port, issue_token, shared_office_with_map, wait_until, Domain,
    PATIENCE,
};
use nix::sys::signal::Signal;
use serde_json::{json, Value};

struct Client {
    agent: ureq::Agent,
    base: String,
}

impl Client {
    fn post(&self, token: Option<&str>, content_type: &str, body: &[u8]) -> (u16, Value) {
        let mut request = self
            .agent
            .post(format!("{}/v1/localize", self.base))
            .header("Content-Type", content_type);
        if let Some(t) = token {
            request = request.header("Authorization", &format!("Bearer {t}"));
        }
        let mut response = request.send(body).unwrap();
        let status = response.status().as_u16();
        let text = response.body_mut().read_to_string().unwrap_or_default();
        (
            status,
            serde_json::from_str(&text).unwrap_or(json!({"raw": text})),
        )
    }

    /// Posts until the device's bucket has refilled (it refills at the device's rate): the
    /// first answer that is not 429.
    fn post_within_the_rate(&self, token: &str, content_type: &str, body: &[u8]) -> (u16, Value) {
        let mut answer = (0, Value::Null);
        assert!(
            wait_until(PATIENCE, || {
                answer = self.post(Some(token), content_type, body);
                answer.0 != 429
            }),
            "the device's bucket never refilled"
        );
        answer
    }

    fn get(&self, path: &str, token: Option<&str>) -> (u16, Value) {
        let mut request = self.agent.get(format!("{}{path}", self.base));
        if let Some(t) = token {
            request = request.header("Authorization", &format!("Bearer {t}"));
        }
        let mut response = request.call().unwrap();
        let status = response.status().as_u16();
        let text = response.body_mut().read_to_string().unwrap_or_default();
        (
            status,
            serde_json::from_str(&text).unwrap_or(json!({"raw": text})),
        )
    }
}

#[test]
fn phones_localize_over_http_and_bad_requests_get_their_errors() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, map) = shared_office_with_map(4.0);
    let tokens = dir.path().join("tokens.json");
    let token = issue_token(&tokens, "phone-1");
    let revoked = issue_token(&tokens, "old-phone");
    let revoked_id = revoked.split('_').nth(1).unwrap().to_string();
    evsbox_ok(&[
        "token",
        "revoke",
        &revoked_id,
        "--tokens-file",
        tokens.to_str().unwrap(),
    ]);
    let shm = dir.path().join("shm");
    std::fs::create_dir_all(&shm).unwrap();
    let port = free_port();
    let mut domain = Domain::new("http");
    let config = domain.config_file(
        "http.toml",
        &format!(
            "[mapserver]\nstatic_map = {:?}\nshared_dir = {:?}\nstate_dir = {:?}\n[features]\nbackend = \"orb\"\n[optimizer]\nmethod = \"static\"\n[gateway]\nlisten = \"127.0.0.1:{port}\"\ntls_cert = \"\"\ntls_key = \"\"\nadmin_listen = \"\"\ntokens_file = {:?}\nmax_body_mib = 1\nrate_per_s = 2.0\nburst = 20\nqueue = 2\noptimizer_timeout_ms = 3000\n",
            map.display().to_string(),
            shm.display().to_string(),
            dir.path().join("state").display().to_string(),
            tokens.display().to_string(),
        ),
    );
    let config_arg = config.to_str().unwrap();
    domain.spawn_daemon("mapserver", &["--config", config_arg]);
    let optimizer = domain.spawn_daemon("optimizer", &["--config", config_arg]);
    domain.spawn_daemon("gateway", &["--config", config_arg]);
    let client = Client {
        agent: ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(30)))
            .build()
            .into(),
        base: format!("http://127.0.0.1:{port}"),
    };
    assert!(wait_until(PATIENCE, || {
        ["mapserver", "optimizer", "gateway"]
            .iter()
            .all(|d| domain.status_of(d)["alive"] == true)
            && std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
    }));
    let (status, health) = client.get("/v1/health", None);
    assert_eq!(
        (status, health["status"].as_str()),
        (200, Some("ok")),
        "{health}"
    );

    let phone = dataset.join("sessions/week1/phone");
    let colmap: ColmapCamera =
        serde_json::from_str(&std::fs::read_to_string(phone.join("camera.json")).unwrap()).unwrap();
    let camera_json = json!({"model": colmap.model, "width": colmap.width, "height": colmap.height, "params": colmap.params});
    let queries = read_poses(&phone.join("queries.csv")).unwrap();

    // The phone-like client binary, against ground truth.
    let camera_arg = camera_arg(&colmap);
    let (mut localized, mut refused, mut errors) = (0, 0, Vec::new());
    let mut placed = None;
    for q in &queries {
        let output = std::process::Command::new(bin("evsbox"))
            .args([
                "query",
                "--url",
                &client.base,
                "--token",
                &token,
                "--camera",
                &camera_arg,
                "--image",
            ])
            .arg(phone.join(&q.name))
            .args(["--timestamp", &q.timestamp_us.unwrap_or(0).to_string()])
            .output()
            .unwrap();
        let answer: Value = serde_json::from_slice(&output.stdout).unwrap();
        if output.status.success() {
            localized += 1;
            placed.get_or_insert(q);
            let p: Vec<f64> = answer["pose"]["position"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let truth = q.world_from_camera.translation.vector;
            errors.push(
                ((p[0] - truth.x).powi(2) + (p[1] - truth.y).powi(2) + (p[2] - truth.z).powi(2))
                    .sqrt(),
            );
            assert_eq!(answer["pose"]["frame"], "map");
            assert!(answer["accuracy"]["position_m"].as_f64().unwrap() > 0.0);
            assert!(answer["inliers"]["static"].as_u64().unwrap() >= 12);
        } else {
            refused += 1;
            assert_eq!(answer["error"]["code"], "not_localized", "{answer}");
        }
    }
    let mean = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
    eprintln!("{localized}/{} localized over HTTP, mean position error {mean:.3} m ({refused} not localized)", queries.len());
    assert!(localized * 2 >= queries.len());
    assert!(mean < 0.3, "{mean}");

    // A query with its VIO path (`--motion`): the gateway carries it to the optimizer, whose
    // answer says which tracked person holds the phone — here nobody, as no perception daemon
    // runs, and the reason says so.
    let placed = placed.expect("a query was placed");
    let vio = dir.path().join("vio.csv");
    let t0 = placed.timestamp_us.unwrap_or(0).saturating_sub(3_000_000);
    let rows: String = (0..30)
        .map(|i| {
            format!(
                "{},{},1.4,{},1,0,0,0\n",
                t0 + i * 100_000,
                i as f64 * 0.1,
                -(i as f64) * 0.05
            )
        })
        .collect();
    std::fs::write(&vio, format!("t_us,x,y,z,qw,qx,qy,qz\n{rows}")).unwrap();
    let output = std::process::Command::new(bin("evsbox"))
        .args(["query", "--url", &client.base, "--token", &token])
        .args(["--camera", &camera_arg, "--motion"])
        .arg(&vio)
        .arg("--image")
        .arg(phone.join(&placed.name))
        .args(["--timestamp", &placed.timestamp_us.unwrap_or(0).to_string()])
        .output()
        .unwrap();
    let answer: Value = serde_json::from_slice(&output.stdout).unwrap();
    assert!(output.status.success(), "{answer}");
    assert_eq!(answer["holder"]["status"], "refused", "{answer}");
    assert!(
        answer["holder"]["reason"]
            .as_str()
            .unwrap()
            .contains("no track covers"),
        "{answer}"
    );

    // A prior 3 m from where the phone is: the gateway passes it on and the answer is refused
    // with the disagreement, over HTTP and through the client's --prior.
    let first = &queries[0];
    let (t, r) = (
        first.world_from_camera.translation.vector,
        first.world_from_camera.rotation,
    );
    let far_prior = format!(
        "{},{},{},{},{},{},{},0.3,3",
        t.x + 3.0,
        t.y,
        t.z,
        r.w,
        r.i,
        r.j,
        r.k
    );
    let output = std::process::Command::new(bin("evsbox"))
        .args(["query", "--url", &client.base, "--token", &token])
        .args(["--camera", &camera_arg, "--prior", &far_prior, "--image"])
        .arg(phone.join(&first.name))
        .args(["--timestamp", &first.timestamp_us.unwrap_or(0).to_string()])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let answer: Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(answer["error"]["code"], "not_localized", "{answer}");
    assert!(
        answer["error"]["message"]
            .as_str()
            .unwrap()
            .contains("from the prior"),
        "{answer}"
    );

    let png = std::fs::read(phone.join(&queries[0].name)).unwrap();
    let request = json!({"id": "q", "camera": camera_json});
    let (ct, good_body) = multipart_body(&png, "q.png", &request);
    // Unauthenticated, unknown and revoked tokens.
    assert_eq!(client.post(None, &ct, &good_body).0, 401);
    assert_eq!(
        client.post(Some("evsbox_0000_ffff"), &ct, &good_body).0,
        401
    );
    let (status, body) = client.post(Some(&revoked), &ct, &good_body);
    assert_eq!(status, 401, "{body}");
    assert_eq!(body["error"]["code"], "unauthorized");
    // Not an image; not JPEG/PNG; broken JSON; a body over 1 MiB; an unknown path.
    let (ct2, body2) = multipart_body(b"GIF89a......", "q.gif", &request);
    let (status, answer) = client.post(Some(&token), &ct2, &body2);
    assert_eq!(status, 415, "{answer}");
    // Requests the gateway refuses before the optimizer: 400 `malformed`, the message saying
    // what is wrong.
    let malformed = |request: &Value, says: &str| {
        let (ct, body) = multipart_body(&png, "q.png", request);
        let (status, answer) = client.post(Some(&token), &ct, &body);
        assert_eq!(
            (status, answer["error"]["code"].as_str()),
            (400, Some("malformed")),
            "{answer}"
        );
        let message = answer["error"]["message"].as_str().unwrap();
        assert!(message.contains(says), "{answer}");
    };
    malformed(
        &json!({"id": "q", "camera": {"model": "WARP", "width": 1, "height": 1, "params": []}}),
        "WARP",
    );
    // A prior whose orientation is no rotation at all.
    malformed(
        &json!({"id": "q", "camera": camera_json, "prior": {"position": [1.0, 2.0, 1.5], "orientation": [0.0, 0.0, 0.0, 0.0]}}),
        "quaternion",
    );
    // A VIO trajectory whose times go back: the sample and the field are named.
    let sample = |t_us: u64| json!({"t_us": t_us, "position": [0.0, 1.4, 0.0], "orientation": [1.0, 0.0, 0.0, 0.0]});
    malformed(
        &json!({"id": "q", "camera": camera_json, "motion": [sample(2_000), sample(1_000)]}),
        "motion[1].t_us",
    );
    let (status, answer) = client.post(
        Some(&token),
        "multipart/form-data; boundary=x",
        b"--x\r\nContent-Disposition: form-data; name=\"request\"\r\n\r\n{not json\r\n--x--\r\n",
    );
    assert_eq!(status, 400, "{answer}");
    let big = vec![0xFFu8; 2 << 20];
    let (ct4, body4) = multipart_body(&big, "big.jpg", &request);
    assert_eq!(client.post(Some(&token), &ct4, &body4).0, 413);
    assert_eq!(client.get("/v2/nothing", None).0, 404);
    // A flood from one device: beyond its burst, 429 with Retry-After; the others go on.
    let mut limited = 0;
    for _ in 0..30 {
        if client.post(Some(&token), &ct2, &body2).0 == 429 {
            limited += 1;
        }
    }
    assert!(limited > 0, "no 429 in a flood of 30");
    let (status, answer) = client.post_within_the_rate(&token, &ct, &good_body);
    assert!(status == 200 || status == 422, "{status} {answer}");
    let (status, info) = client.get("/v1/map", Some(&token));
    assert_eq!(status, 200);
    assert!(info["map_version"].as_u64().unwrap() > 0, "{info}");
    // The optimizer goes away: 503, and the gateway keeps serving.
    // Its exit is awaited; the query past the device's rate limit is answered from the
    // gateway's own timeout.
    domain.signal_and_wait(optimizer, Signal::SIGTERM, Duration::from_secs(10));
    let (status, answer) = client.post_within_the_rate(&token, &ct, &good_body);
    assert_eq!(status, 503, "{answer}");
    assert_eq!(client.get("/v1/health", None).0, 200);
}
