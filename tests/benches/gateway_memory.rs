//! The gateway's resident memory under abuse (issue #24), against its own idle size in the
//! same run: the real `evsbox-gateway` process (release build, `make bench` builds it), no
//! optimizer behind it, attacked from this process. Figures are read from
//! `/proc/<pid>/status` (`VmRSS` now, `VmHWM` the peak so far) between phases:
//! 1. idle, after its first answer;
//! 2. a burst of 8 concurrent decompression bombs (a 2 KiB PNG declaring 30000×30000, with
//!    a 480×360 camera and a valid token);
//! 3. 20 concurrent token-less 15 MiB uploads;
//! 4. a flood: 8 clients × 250 malformed queries (valid token), RSS sampled throughout, to
//!    see whether the resident size stays flat or grows with the number of requests.
//!
//! It prints MiB above idle for each phase and writes `target/gateway_memory.json`.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use evsbox_e2e::{free_port, issue_token, wait_until, Domain, PATIENCE};

fn status_kib(pid: u32, field: &str) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("gateway status");
    text.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn mib(kib: u64) -> f64 {
    kib as f64 / 1024.0
}

/// One HTTP/1.1 request on a fresh connection; returns the status (0 when cut off).
fn request(port: u16, head: &str, body: &[u8]) -> u16 {
    let Ok(mut socket) = TcpStream::connect(("127.0.0.1", port)) else {
        return 0;
    };
    let _ = socket.set_read_timeout(Some(Duration::from_secs(30)));
    if socket.write_all(head.as_bytes()).is_err() {
        return 0;
    }
    // A refused body may be cut off mid-way: that is the server's right.
    let _ = socket.write_all(body);
    let mut answer = Vec::new();
    let _ = socket.read_to_end(&mut answer);
    String::from_utf8_lossy(&answer)
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0)
}

fn multipart(request_json: &str, image: &[u8]) -> (String, Vec<u8>) {
    let (content_type, body) = evsbox_api::multipart::multipart_body(
        image,
        "q.png",
        &serde_json::from_str(request_json).unwrap(),
    );
    (content_type, body)
}

fn localize_head(token: Option<&str>, content_type: &str, length: usize) -> String {
    let auth = token.map_or(String::new(), |t| format!("Authorization: Bearer {t}\r\n"));
    format!(
        "POST /v1/localize HTTP/1.1\r\nHost: box\r\n{auth}Content-Type: {content_type}\r\n\
         Content-Length: {length}\r\nConnection: close\r\n\r\n"
    )
}

fn bomb() -> Vec<u8> {
    let mut bytes = Vec::new();
    let mut encoder = png::Encoder::new(&mut bytes, 48, 36);
    encoder.set_color(png::ColorType::Grayscale);
    let mut writer = encoder.write_header().unwrap();
    writer.write_image_data(&[128u8; 48 * 36]).unwrap();
    drop(writer);
    bytes[16..20].copy_from_slice(&30000u32.to_be_bytes());
    bytes[20..24].copy_from_slice(&30000u32.to_be_bytes());
    bytes
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let mut domain = Domain::new("gw_memory");
    let port = free_port();
    let tokens = std::env::temp_dir().join(format!("evsbox-gw-memory-{}.json", std::process::id()));
    let token = issue_token(&tokens, "attacker");
    let config = domain.config_file(
        "gateway.toml",
        &format!(
            "[gateway]\nlisten = \"127.0.0.1:{port}\"\nmdns_instance = \"\"\ntls_cert = \"\"\ntls_key = \"\"\nadmin_listen = \"\"\ntokens_file = {:?}\n\
             optimizer_timeout_ms = 200\nrate_per_s = 1000\nburst = 1000\n",
            tokens.display().to_string()
        ),
    );
    let pid = domain.spawn_daemon("gateway", &["--config", config.to_str().unwrap()]);
    assert!(
        wait_until(PATIENCE, || request(
            port,
            "GET /v1/health HTTP/1.1\r\nHost: box\r\nConnection: close\r\n\r\n",
            b""
        ) == 200),
        "the gateway never answered"
    );
    let idle = status_kib(pid, "VmRSS");
    let camera = r#"{"id": "bomb", "camera": {"model": "PINHOLE", "width": 480, "height": 360, "params": [400, 400, 240, 180]}}"#;

    // 2. Decompression bombs.
    let (content_type, body) = multipart(camera, &bomb());
    let started = Instant::now();
    let statuses: Vec<u16> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..8)
            .map(|_| {
                let head = localize_head(Some(&token), &content_type, body.len());
                let body = &body;
                s.spawn(move || request(port, &head, body))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let bomb_ms = started.elapsed().as_secs_f64() * 1e3;
    let after_bombs = (status_kib(pid, "VmHWM"), status_kib(pid, "VmRSS"));
    println!("bombs answered {statuses:?} in {bomb_ms:.0} ms");

    // 3. Unauthenticated 15 MiB uploads.
    let big = vec![0x5Au8; 15 << 20];
    let (content_type, body) = multipart(camera, &big);
    let statuses: Vec<u16> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..20)
            .map(|_| {
                let head = localize_head(None, &content_type, body.len());
                let body = &body;
                s.spawn(move || request(port, &head, body))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let after_uploads = (status_kib(pid, "VmHWM"), status_kib(pid, "VmRSS"));
    println!("token-less uploads answered {statuses:?}");

    // 4. A flood of malformed queries; RSS sampled after each client's every 50th.
    let (content_type, body) = multipart(
        r#"{"id": "x", "camera": {"model": "NOPE", "width": 4, "height": 4, "params": []}}"#,
        &bomb(),
    );
    let samples = std::sync::Mutex::new(Vec::new());
    let flood_started = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..8 {
            let head = localize_head(Some(&token), &content_type, body.len());
            let (body, samples) = (&body, &samples);
            s.spawn(move || {
                for k in 0..250 {
                    request(port, &head, body);
                    if k % 50 == 49 {
                        samples.lock().unwrap().push(status_kib(pid, "VmRSS"));
                    }
                }
            });
        }
    });
    let flood_s = flood_started.elapsed().as_secs_f64();
    let samples = samples.into_inner().unwrap();
    let end = status_kib(pid, "VmRSS");
    let peak = status_kib(pid, "VmHWM");
    let quarter = samples.len() / 4;
    let early = samples[..quarter.max(1)].iter().copied().max().unwrap_or(0);
    let late = samples[samples.len() - quarter.max(1)..]
        .iter()
        .copied()
        .max()
        .unwrap_or(0);

    let above = |kib: u64| mib(kib.saturating_sub(idle));
    println!(
        "\ngateway resident memory, MiB above its idle {:.1} MiB (same run)",
        mib(idle)
    );
    println!("| phase | peak (VmHWM) | after (VmRSS) |");
    println!("|---|---|---|");
    println!(
        "| 8 decompression bombs | +{:.1} | +{:.1} |",
        above(after_bombs.0),
        above(after_bombs.1)
    );
    println!(
        "| 20 token-less 15 MiB uploads | +{:.1} | +{:.1} |",
        above(after_uploads.0),
        above(after_uploads.1)
    );
    println!(
        "| flood of 2000 malformed queries ({:.0}/s) | +{:.1} | +{:.1} (first quarter +{:.1}, last quarter +{:.1}) |",
        2000.0 / flood_s,
        above(peak),
        above(end),
        above(early),
        above(late)
    );
    let report = serde_json::json!({
        "idle_mib": mib(idle),
        "bombs": {"peak_mib": mib(after_bombs.0), "after_mib": mib(after_bombs.1), "ms": bomb_ms},
        "unauthenticated_uploads": {"peak_mib": mib(after_uploads.0), "after_mib": mib(after_uploads.1)},
        "flood": {"peak_mib": mib(peak), "end_mib": mib(end), "first_quarter_max_mib": mib(early), "last_quarter_max_mib": mib(late), "queries_per_s": 2000.0 / flood_s},
    });
    let out =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/gateway_memory.json");
    let _ = std::fs::write(&out, serde_json::to_string_pretty(&report).unwrap());
    let _ = std::fs::remove_file(&tokens);
    drop(domain);
}
