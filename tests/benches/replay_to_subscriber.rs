//! Sustained events/s of RAW replay through the real capture daemon to a subscriber in
//! another process (this one), beside the baseline of decoding and chunking the same file in
//! process with no IPC, in the same run. Needs the release binaries (`make bench` builds them).

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use criterion::Criterion;
use evsbox_capture::chunker::{ChunkInfo, ChunkPolicy, Chunker};
use evsbox_evt::codec::{AnyDecoder, AnyEncoder, CdEvent, Event, EventFormat, Polarity};
use evsbox_evt::raw_file::{RawHeader, RawWriter};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, Inbox};
use evsbox_schemas::prelude::*;

const CHUNK_EVENTS: usize = 65_536;

fn recording(path: &std::path::Path) -> (u64, Vec<u8>) {
    let mut events = Vec::new();
    let mut s = 99u64;
    for t in 0..60_000u64 {
        for row in 0..8u16 {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let y = (s % 720) as u16;
            let base = (s >> 20) as u16 % 39 * 32;
            for i in 0..32u16 {
                if (s >> (i % 48)) & 3 != 0 {
                    events.push(Event::Cd(CdEvent {
                        t_us: t * 10 + row as u64,
                        x: base + i,
                        y,
                        polarity: Polarity::On,
                    }));
                }
            }
        }
    }
    let mut bytes = Vec::new();
    AnyEncoder::new(EventFormat::Evt3)
        .encode(&events, &mut bytes)
        .unwrap();
    let mut w = RawWriter::create(path, &RawHeader::new(EventFormat::Evt3, 1280, 720)).unwrap();
    w.write_payload(&bytes).unwrap();
    w.finish().unwrap();
    (events.len() as u64, bytes)
}

fn main() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("bench.raw");
    let (count, payload) = recording(&raw);

    let decode_in_process = || {
        let mut received = 0u64;
        let mut chunker = Chunker::new(
            ChunkPolicy::Count {
                events: CHUNK_EVENTS,
            },
            |i: &ChunkInfo, _: &[PackedEvent]| received += i.cd_count as u64,
        );
        let mut decoder = AnyDecoder::new(EventFormat::Evt3, 1280, 720);
        for piece in payload.chunks(1 << 20) {
            decoder.decode(piece, &mut chunker);
        }
        chunker.flush();
        drop(chunker);
        received
    };
    let mut criterion = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();
    criterion.bench_function("replay/in_process_decode_and_chunk", |b| {
        b.iter(decode_in_process)
    });
    let start = Instant::now();
    assert_eq!(decode_in_process(), count);
    let baseline = count as f64 / start.elapsed().as_secs_f64();

    let domain = format!("benchreplay{}", std::process::id());
    std::env::set_var("EVSBOX_DOMAIN", &domain);
    let config = EvsboxConfig::defaults().unwrap();
    let node = create_node(&config, "bench-subscriber").unwrap();
    let inbox: Inbox<PackedEvent, EventChunkHeader> = Inbox::open(&node, &EVENTS).unwrap();
    let toml = dir.path().join("bench.toml");
    std::fs::write(&toml, format!("[capture]\nevent_source = \"raw-replay\"\nreplay_file = \"{}\"\nreplay_pacing = \"fast\"\nchunk_mode = \"count\"\nchunk_events = {CHUNK_EVENTS}\n", raw.display())).unwrap();
    let mut capture = Command::new(evsbox_e2e::bin("evsbox-capture"))
        .arg("--config")
        .arg(&toml)
        .env("EVSBOX_DOMAIN", &domain)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (mut received, mut first, mut last) = (0u64, None, Instant::now());
    let deadline = Instant::now() + Duration::from_secs(60);
    while Instant::now() < deadline {
        let n = inbox
            .drain(
                |h, _| {
                    received += h.cd_count as u64;
                },
                |_| {},
            )
            .unwrap();
        if n > 0 {
            first.get_or_insert_with(Instant::now);
            last = Instant::now();
        } else if first.is_some() && last.elapsed() > Duration::from_millis(500) {
            break;
        }
        std::hint::spin_loop();
    }
    let _ = capture.kill();
    let _ = capture.wait();
    let elapsed = first.map_or(0.0, |f| last.duration_since(f).as_secs_f64());
    let through_daemon = received as f64 / elapsed.max(1e-9);
    println!("\n| path | events | Mev/s | share delivered |");
    println!("|---|---|---|---|");
    println!(
        "| in-process decode + chunk (baseline) | {count} | {:.0} | 100 % |",
        baseline / 1e6
    );
    println!(
        "| RAW replay → capture daemon → iceoryx2 → subscriber | {received} | {:.0} | {:.1} % |",
        through_daemon / 1e6,
        100.0 * received as f64 / count as f64
    );
    println!("daemon path / baseline = {:.2}", through_daemon / baseline);
    criterion.final_summary();
}
