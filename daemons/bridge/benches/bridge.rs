//! The bridge between boxes (issue #25), measured with real bridge daemons on loopback TCP:
//!
//! 1. **Latency**: a frame of dynamic features published by box B's depth stage reaching box
//!    A's mapserver input (B's iceoryx2 → B's bridge → Zenoh → A's bridge → A's iceoryx2),
//!    against the local path in the same run (A's depth stage → A's mapserver input: one
//!    iceoryx2 hop). One clock, one host: the sender writes its wall time into `frame_id`,
//!    which the bridges carry through; the receiver busy-polls.
//! 2. **Throughput**: three boxes, each publishing 12 people × 40 features at 30 Hz for
//!    10 s; every box receives the other two. Reported: frames delivered against frames sent,
//!    bytes on the wire, and each bridge's CPU (utime + stime from /proc over the run).
//!
//! Needs the release bridge (`cargo build --release -p evsbox-bridge`; `make bench` builds
//! every binary). Run: `cargo bench -p evsbox-bridge --bench bridge`.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, Inbox, Outbox};
use evsbox_schemas::message_header::wall_clock_ns;
use evsbox_schemas::prelude::*;
use iceoryx2::node::Node;
use iceoryx2::service::ipc::Service;

const PEOPLE: usize = 12;
const FEATURES_PER_PERSON: usize = 40;

fn release_binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().and_then(|d| d.parent()).unwrap();
    let path = dir.join(name);
    assert!(
        path.is_file(),
        "{} missing: run `cargo build --release -p evsbox-bridge` first (make bench does)",
        path.display()
    );
    path
}

fn node(domain: &str, name: &str) -> Node<Service> {
    let mut config = EvsboxConfig::defaults().expect("defaults");
    config.runtime.domain = domain.to_string();
    create_node(&config, name).expect("node")
}

/// One box: a domain and its bridge process.
struct Bridge {
    domain: String,
    child: Child,
    _dir: tempfile::TempDir,
}

impl Drop for Bridge {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_bridges(venue: &str, ports: &[u16]) -> Vec<Bridge> {
    (0..ports.len())
        .map(|k| {
            let dir = tempfile::tempdir().unwrap();
            let others: Vec<String> = (0..ports.len())
                .filter(|&j| j != k)
                .map(|j| format!("\"tcp/127.0.0.1:{}\"", ports[j]))
                .collect();
            let config = dir.path().join("bridge.toml");
            std::fs::write(
                &config,
                format!(
                    "[logging]\nlevel = \"warn\"\n[bridge]\nvenue = \"{venue}\"\nbox = \"b{k}\"\nscouting = false\nlisten = [\"tcp/127.0.0.1:{}\"]\nconnect = [{}]\nheartbeat_interval_s = 0.2\n",
                    ports[k],
                    others.join(", ")
                ),
            )
            .unwrap();
            let domain = format!("bb{}_{k}", std::process::id());
            let child = Command::new(release_binary("evsbox-bridge"))
                .arg("--config")
                .arg(&config)
                .env("EVSBOX_DOMAIN", &domain)
                .env_remove("NOTIFY_SOCKET")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::inherit())
                .spawn()
                .expect("start the bridge");
            Bridge {
                domain,
                child,
                _dir: dir,
            }
        })
        .collect()
}

/// A frame of `PEOPLE` people's features, stamped with the wall time in `frame_id`.
fn frame() -> Vec<DynamicFeature> {
    (0..PEOPLE * FEATURES_PER_PERSON)
        .map(|i| {
            let mut f = DynamicFeature {
                track_id: (i / FEATURES_PER_PERSON) as u64 + 1,
                position: [i as f64 * 0.01, 2.0, 1.0],
                covariance: [0.01, 0.0, 0.0, 0.01, 0.0, 0.04],
                pixel: [100.0, 200.0],
                descriptor_len: 32,
                descriptor_kind: 1,
                ..DynamicFeature::default()
            };
            f.descriptor[..32].fill(i as u8);
            f
        })
        .collect()
}

fn send(out: &mut Outbox<DynamicFeature, DynamicFeaturesHeader>, features: &[DynamicFeature]) {
    let mut header = DynamicFeaturesHeader::zeroed();
    let now = wall_clock_ns();
    header.frame_id = now;
    header.t_us = now / 1000;
    header.count = features.len() as u32;
    header.descriptor_kind = 1;
    out.send_copy(header, features).expect("send");
}

/// Percentile `p` (0–100) of `values`, sorted here.
fn percentile(values: &mut [f64], p: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    let i = ((values.len() - 1) as f64 * p / 100.0).round() as usize;
    values[i]
}

/// utime + stime of `pid`, s.
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the command name in parentheses: utime and stime are 14th and 15th.
    let after = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    // /proc counts in USER_HZ, 100 on every Linux this runs on.
    (ticks(11) + ticks(12)) / 100.0
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        println!("bridge: bench");
        return;
    }
    let venue = format!("bench{}", std::process::id());
    let ports: Vec<u16> = (0..3)
        .map(|_| {
            std::net::TcpListener::bind("127.0.0.1:0")
                .unwrap()
                .local_addr()
                .unwrap()
                .port()
        })
        .collect();
    let bridges = start_bridges(&venue, &ports);
    let nodes: Vec<Node<Service>> = bridges
        .iter()
        .map(|b| node(&b.domain, "evsbox-bench"))
        .collect();
    let mut depth: Vec<Outbox<DynamicFeature, DynamicFeaturesHeader>> = nodes
        .iter()
        .map(|n| Outbox::open(n, &DYNAMIC_FEATURES).unwrap())
        .collect();
    let remote: Vec<Inbox<DynamicFeature, RemoteFeaturesHeader>> = nodes
        .iter()
        .map(|n| Inbox::open(n, &REMOTE_FEATURES).unwrap())
        .collect();
    let local_in: Inbox<DynamicFeature, DynamicFeaturesHeader> =
        Inbox::open(&nodes[0], &DYNAMIC_FEATURES).unwrap();
    // The venue forms: every box's heartbeats reach the others.
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut heard = [false; 3];
    while !heard.iter().all(|h| *h) {
        assert!(Instant::now() < deadline, "the bridges did not connect");
        for (k, inbox) in remote.iter().enumerate() {
            let _ = inbox.drain(|h, _| heard[k] |= h.count == 0, |_| {});
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let features = frame();

    // 1. Latency, B (box 1) → A (box 0), and A's local path, alternating, 600 frames each.
    let (mut remote_us, mut local_us) = (Vec::new(), Vec::new());
    for i in 0..1200 {
        let remote_path = i % 2 == 0;
        let out = if remote_path { 1 } else { 0 };
        send(&mut depth[out], &features);
        let sent = Instant::now();
        let mut got = None;
        while got.is_none() && sent.elapsed() < Duration::from_secs(1) {
            if remote_path {
                let _ = remote[0].drain(
                    |h, _| {
                        if h.count > 0 && h.source_box.as_str() == "b1" {
                            got = Some(h.frame_id)
                        }
                    },
                    |_| {},
                );
            } else {
                let _ = local_in.drain(|h, _| got = Some(h.frame_id), |_| {});
            }
        }
        let arrived = wall_clock_ns();
        match got {
            Some(t) if remote_path => remote_us.push((arrived - t) as f64 / 1e3),
            Some(t) => local_us.push((arrived - t) as f64 / 1e3),
            None => {}
        }
        // Drain what the other boxes got, so that their queues do not overflow.
        for inbox in &remote[1..] {
            let _ = inbox.drain(|_, _| {}, |_| {});
        }
        std::thread::sleep(Duration::from_millis(16));
    }
    let (lost_remote, lost_local) = (600 - remote_us.len(), 600 - local_us.len());
    let (r50, r99) = (
        percentile(&mut remote_us, 50.0),
        percentile(&mut remote_us, 99.0),
    );
    let (l50, l99) = (
        percentile(&mut local_us, 50.0),
        percentile(&mut local_us, 99.0),
    );
    println!(
        "latency of a frame of {} features (ORB), p50 / p99:",
        features.len()
    );
    println!("  local iceoryx2 (depth → mapserver)      {l50:>8.1} µs / {l99:>8.1} µs  (lost {lost_local} of 600)");
    println!("  remote box over Zenoh (loopback TCP)     {r50:>8.1} µs / {r99:>8.1} µs  (lost {lost_remote} of 600)");
    println!(
        "  remote / local (p50)                     {:>8.0}×",
        r50 / l50
    );

    // 2. Throughput: three boxes at 30 Hz for 10 s, from empty queues.
    std::thread::sleep(Duration::from_millis(300));
    for inbox in &remote {
        let _ = inbox.drain(|_, _| {}, |_| {});
    }
    let _ = local_in.drain(|_, _| {}, |_| {});
    let cpu_before: Vec<f64> = bridges.iter().map(|b| cpu_s(b.child.id())).collect();
    let started = Instant::now();
    let mut delivered = [0u64; 3];
    let mut sent = 0u64;
    let period = Duration::from_micros(33_333);
    let mut next = Instant::now();
    while started.elapsed() < Duration::from_secs(10) {
        for out in depth.iter_mut() {
            send(out, &features);
        }
        sent += 1;
        next += period;
        while Instant::now() < next {
            for (k, inbox) in remote.iter().enumerate() {
                let _ = inbox.drain(|h, _| delivered[k] += (h.count > 0) as u64, |_| {});
            }
            let _ = local_in.drain(|_, _| {}, |_| {});
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    // What is still in flight.
    let tail = Instant::now();
    while tail.elapsed() < Duration::from_millis(500) {
        for (k, inbox) in remote.iter().enumerate() {
            let _ = inbox.drain(|h, _| delivered[k] += (h.count > 0) as u64, |_| {});
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let elapsed = started.elapsed().as_secs_f64();
    let head = evsbox_bridge::wire::FrameHead {
        frame_id: 0,
        t_us: 0,
        event_to_wall_us: 0,
        descriptor_kind: 1,
    };
    let bytes_per_frame = evsbox_bridge::wire::encode_features("b0", &head, &features).len();
    println!(
        "throughput: 3 boxes × {PEOPLE} people × {FEATURES_PER_PERSON} features × 30 Hz for {:.1} s ({} frames per box, {:.0} kB per frame on the wire, {:.2} MB/s out of each box)",
        elapsed,
        sent,
        bytes_per_frame as f64 / 1e3,
        bytes_per_frame as f64 * sent as f64 / elapsed / 1e6
    );
    for (k, b) in bridges.iter().enumerate() {
        let cpu = cpu_s(b.child.id()) - cpu_before[k];
        println!(
            "  box {k}: received {} of {} frames from the other two; its bridge used {:.1} % of one core",
            delivered[k],
            2 * sent,
            100.0 * cpu / elapsed
        );
    }
}
