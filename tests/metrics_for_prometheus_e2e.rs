//! Promise: the gateway's admin listener serves every daemon's heartbeat counters to
//! Prometheus at `GET /metrics` (`evsbox_<counter>{daemon="…"}`, text format 0.0.4), and a
//! daemon that stops shows as `evsbox_up 0` there. The real capture (test pattern) and
//! gateway run; this test scrapes as Prometheus would.

use std::io::{Read, Write};
use std::time::Duration;

use evsbox_e2e::{free_port, wait_until, Domain, PATIENCE};
use nix::sys::signal::Signal;

/// One scrape: the Content-Type and the body.
fn scrape(port: u16) -> Option<(String, String)> {
    let mut socket = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    socket
        .set_read_timeout(Some(Duration::from_secs(10)))
        .ok()?;
    socket
        .write_all(b"GET /metrics HTTP/1.1\r\nHost: box\r\nConnection: close\r\n\r\n")
        .ok()?;
    let mut answer = String::new();
    socket.read_to_string(&mut answer).ok()?;
    let (head, body) = answer.split_once("\r\n\r\n")?;
    if !head.starts_with("HTTP/1.1 200") {
        return None;
    }
    let content_type = head
        .lines()
        .find_map(|l| l.strip_prefix("content-type: "))?
        .to_string();
    Some((content_type, body.to_string()))
}

/// The value of the sample `series` (name and labels) in an exposition.
fn sample(body: &str, series: &str) -> Option<f64> {
    body.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
}

#[test]
fn every_daemon_counter_is_scraped_and_a_stopped_daemon_shows_down() {
    let mut domain = Domain::new("metrics");
    let (port, admin) = (free_port(), free_port());
    let config = domain.config_file(
        "metrics.toml",
        &format!(
            "[gateway]\nlisten = \"127.0.0.1:{port}\"\ntls_cert = \"\"\ntls_key = \"\"\nadmin_listen = \"127.0.0.1:{admin}\"\nmdns_instance = \"\"\ntokens_file = {:?}\n",
            std::env::temp_dir()
                .join(format!("evsbox-metrics-{}.json", std::process::id()))
                .display()
                .to_string()
        ),
    );
    let config = config.to_str().unwrap();
    let capture = domain.spawn_daemon("capture", &["--config", config]);
    domain.spawn_daemon("gateway", &["--config", config]);
    let mut last = String::new();
    assert!(
        wait_until(PATIENCE, || {
            let Some((content_type, body)) = scrape(admin) else {
                return false;
            };
            assert_eq!(content_type, "text/plain; version=0.0.4; charset=utf-8");
            last = body;
            sample(&last, "evsbox_up{daemon=\"capture\"}") == Some(1.0)
                && sample(&last, "evsbox_up{daemon=\"gateway\"}") == Some(1.0)
                && sample(&last, "evsbox_events{daemon=\"capture\"}").is_some_and(|n| n > 0.0)
        }),
        "no scrape showed both daemons up with capture's events counted:\n{last}"
    );
    assert!(last.contains("# TYPE evsbox_events counter\n"), "{last}");
    assert!(
        last.contains("evsbox_state{daemon=\"capture\",state=\"running\"} 1\n"),
        "{last}"
    );
    // Capture stops: its last heartbeat goes stale and the scrape says so.
    domain.signal_and_wait(capture, Signal::SIGTERM, Duration::from_secs(10));
    assert!(
        wait_until(PATIENCE, || scrape(admin).is_some_and(|(_, body)| {
            last = body;
            sample(&last, "evsbox_up{daemon=\"capture\"}") == Some(0.0)
        })),
        "capture stopped but still shows up:\n{last}"
    );
}
