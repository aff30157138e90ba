//! Publisher → subscriber latency of RgbFrame-sized payloads between two processes: iceoryx2
//! (zero-copy shared memory, as the daemons use it) against a Unix domain socket, in the same
//! run. The bench re-executes itself as the receiving process.
//!
//! One-way latency = receiver's CLOCK_MONOTONIC at receipt − sender's just before send (one
//! clock, one host). The payload is written before the clock starts in both cases (a camera
//! frame is in memory before it is published); the receiver reads the header and the first
//! payload byte (a zero-copy receiver has the frame at that point; the socket receiver has
//! copied all of it).
//! Receivers busy-poll so that the number is the transport's, not the scheduler's wake-up.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::Duration;

use criterion::Criterion;
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::create_node;
use evsbox_schemas::capture_to_preprocess::RgbFrameHeader;
use iceoryx2::prelude::*;

const SIZES: [(usize, &str); 3] = [(1024, "1KiB"), (1 << 20, "1MiB"), (2048 * 1536 * 3, "9MiB")];
const ROLE_ENV: &str = "EVSBOX_BENCH_ROLE";

fn now_ns() -> u64 {
    let t = nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC).expect("monotonic clock");
    t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
}

fn domain_config(domain: &str) -> EvsboxConfig {
    std::env::set_var("EVSBOX_DOMAIN", domain);
    EvsboxConfig::defaults().expect("defaults")
}

fn data_service(
    node: &Node<ipc::Service>,
) -> iceoryx2::service::port_factory::publish_subscribe::PortFactory<
    ipc::Service,
    [u8],
    RgbFrameHeader,
> {
    node.service_builder(&ServiceName::new("bench/frames").unwrap())
        .publish_subscribe::<[u8]>()
        .user_header::<RgbFrameHeader>()
        .max_publishers(1)
        .max_subscribers(1)
        .subscriber_max_buffer_size(2)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .expect("bench data service")
}

fn ack_service(
    node: &Node<ipc::Service>,
) -> iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, u64, ()> {
    node.service_builder(&ServiceName::new("bench/ack").unwrap())
        .publish_subscribe::<u64>()
        .max_publishers(1)
        .max_subscribers(1)
        .subscriber_max_buffer_size(2)
        .enable_safe_overflow(true)
        .open_or_create()
        .expect("bench ack service")
}

/// Receiving process, iceoryx2: acknowledge each frame with the receipt time.
fn iceoryx2_receiver(domain: &str) {
    let node = create_node(&domain_config(domain), "bench-receiver").expect("node");
    let subscriber = data_service(&node)
        .subscriber_builder()
        .buffer_size(2)
        .create()
        .expect("sub");
    let ack = ack_service(&node)
        .publisher_builder()
        .create()
        .expect("ack pub");
    loop {
        match subscriber.receive() {
            Ok(Some(sample)) => {
                let received = now_ns();
                let touch = sample.payload()[0] as u64;
                if sample.user_header().frame_id == u64::MAX {
                    return;
                }
                std::hint::black_box(touch);
                ack.send_copy(received).expect("ack");
            }
            Ok(None) => std::hint::spin_loop(),
            Err(_) => return,
        }
    }
}

/// Receiving process, Unix socket: read a length-prefixed frame, answer the receipt time.
fn uds_receiver(path: &str) {
    let mut stream = UnixStream::connect(path).expect("connect");
    let mut buffer = vec![0u8; SIZES[2].0];
    let mut len_bytes = [0u8; 8];
    while stream.read_exact(&mut len_bytes).is_ok() {
        let len = u64::from_le_bytes(len_bytes) as usize;
        if len == 0 {
            return;
        }
        stream.read_exact(&mut buffer[..len]).expect("payload");
        let received = now_ns();
        std::hint::black_box(buffer[0]);
        stream.write_all(&received.to_le_bytes()).expect("ack");
    }
}

struct Iceoryx2Pair {
    _node: Node<ipc::Service>,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], RgbFrameHeader>,
    ack: iceoryx2::port::subscriber::Subscriber<ipc::Service, u64, ()>,
    child: std::process::Child,
    frame: Vec<u8>,
}

impl Iceoryx2Pair {
    fn start() -> Self {
        let domain = format!("bench{}", std::process::id());
        let node = create_node(&domain_config(&domain), "bench-sender").expect("node");
        let publisher = data_service(&node)
            .publisher_builder()
            .initial_max_slice_len(SIZES[2].0)
            .create()
            .expect("pub");
        let ack = ack_service(&node)
            .subscriber_builder()
            .create()
            .expect("ack sub");
        let child = std::process::Command::new(std::env::current_exe().unwrap())
            .env(ROLE_ENV, format!("iceoryx2:{domain}"))
            .spawn()
            .expect("spawn receiver");
        let mut pair = Self {
            _node: node,
            publisher,
            ack,
            child,
            frame: (0..SIZES[2].0).map(|i| i as u8).collect(),
        };
        // wait until the receiver is connected: a frame gets acknowledged
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while pair.try_one(1024, Duration::from_millis(200)).is_none() {
            assert!(
                std::time::Instant::now() < deadline,
                "iceoryx2 receiver never connected"
            );
        }
        pair
    }

    fn send(&self, len: usize, frame_id: u64) -> u64 {
        let sample = self.publisher.loan_slice_uninit(len).expect("loan");
        let mut sample = sample.write_from_slice(&self.frame[..len]);
        // header last, as a producer finishing a frame does
        sample.user_header_mut().frame_id = frame_id;
        let sent = now_ns();
        sample.send().expect("send");
        sent
    }

    fn try_one(&mut self, len: usize, timeout: Duration) -> Option<u64> {
        let sent = self.send(len, 0);
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if let Ok(Some(ack)) = self.ack.receive() {
                return Some(ack.payload().saturating_sub(sent));
            }
            if std::time::Instant::now() > deadline {
                return None;
            }
            std::hint::spin_loop();
        }
    }

    fn one(&mut self, len: usize) -> u64 {
        self.try_one(len, Duration::from_secs(5))
            .expect("iceoryx2 ack timed out")
    }
}

impl Drop for Iceoryx2Pair {
    fn drop(&mut self) {
        let _ = self.send(1, u64::MAX);
        let _ = self.child.wait();
    }
}

struct UdsPair {
    stream: UnixStream,
    child: std::process::Child,
    frame: Vec<u8>,
    _dir: tempfile::TempDir,
}

impl UdsPair {
    fn start() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bench.sock");
        let listener = UnixListener::bind(&path).unwrap();
        let child = std::process::Command::new(std::env::current_exe().unwrap())
            .env(ROLE_ENV, format!("uds:{}", path.display()))
            .spawn()
            .expect("spawn receiver");
        let (stream, _) = listener.accept().unwrap();
        Self {
            stream,
            child,
            frame: (0..SIZES[2].0).map(|i| i as u8).collect(),
            _dir: dir,
        }
    }

    fn one(&mut self, len: usize) -> u64 {
        let sent = now_ns();
        self.stream.write_all(&(len as u64).to_le_bytes()).unwrap();
        self.stream.write_all(&self.frame[..len]).unwrap();
        let mut ack = [0u8; 8];
        self.stream.read_exact(&mut ack).unwrap();
        u64::from_le_bytes(ack).saturating_sub(sent)
    }
}

impl Drop for UdsPair {
    fn drop(&mut self) {
        let _ = self.stream.write_all(&0u64.to_le_bytes());
        let _ = self.child.wait();
    }
}

fn percentile(sorted: &[u64], p: f64) -> f64 {
    let index = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[index] as f64 / 1000.0
}

fn samples(mut one: impl FnMut() -> u64, count: usize) -> Vec<u64> {
    for _ in 0..count / 10 {
        one();
    }
    let mut v: Vec<u64> = (0..count).map(|_| one()).collect();
    v.sort_unstable();
    v
}

fn main() {
    if let Ok(role) = std::env::var(ROLE_ENV) {
        match role.split_once(':') {
            Some(("iceoryx2", domain)) => iceoryx2_receiver(domain),
            Some(("uds", path)) => uds_receiver(path),
            _ => panic!("unknown bench role {role}"),
        }
        return;
    }
    let mut iox = Iceoryx2Pair::start();
    let mut uds = UdsPair::start();

    let mut criterion = Criterion::default()
        .sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();
    {
        let mut group = criterion.benchmark_group("ipc_one_way_latency");
        for (len, label) in SIZES {
            group.bench_function(format!("iceoryx2/{label}"), |b| {
                b.iter_custom(|iters| Duration::from_nanos((0..iters).map(|_| iox.one(len)).sum()))
            });
            group.bench_function(format!("unix_socket/{label}"), |b| {
                b.iter_custom(|iters| Duration::from_nanos((0..iters).map(|_| uds.one(len)).sum()))
            });
        }
        group.finish();
    }

    println!("\n| payload | iceoryx2 p50 (µs) | iceoryx2 p99 (µs) | Unix socket p50 (µs) | Unix socket p99 (µs) | socket / iceoryx2 (p50) |");
    println!("|---|---|---|---|---|---|");
    let mut iox_p50_first = 0.0;
    for (i, (len, label)) in SIZES.into_iter().enumerate() {
        let count = if len > 1 << 20 { 300 } else { 2000 };
        let a = samples(|| iox.one(len), count);
        let b = samples(|| uds.one(len), count);
        let (a50, a99, b50, b99) = (
            percentile(&a, 0.5),
            percentile(&a, 0.99),
            percentile(&b, 0.5),
            percentile(&b, 0.99),
        );
        if i == 0 {
            iox_p50_first = a50;
        }
        println!(
            "| {label} | {a50:.1} | {a99:.1} | {b50:.1} | {b99:.1} | {:.0}× |",
            b50 / a50.max(0.001)
        );
        if i == SIZES.len() - 1 {
            println!(
                "\niceoryx2 9MiB p50 / 1KiB p50 = {:.2} (target ≤ 2); socket/iceoryx2 at 9MiB = {:.0}× (target ≥ 100×)",
                a50 / iox_p50_first.max(0.001),
                b50 / a50.max(0.001)
            );
        }
    }
    criterion.final_summary();
}
