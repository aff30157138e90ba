//! Whole-process `evsbox events stats` on a sparse EVT 3.0 recording shaped like a real
//! IMX636's (`evsbox_evt::synthetic::imx636_sparse_evt3`: ~24 M events, the word mix issue #20
//! measured on an EVK4), against faery 0.7.1 decoding the same file in the same run
//! (`tests/independent/faery_count.py`), and beside a dense recording of vector triplets.
//! Both tools must count the same events. Runs alternate, the file stays in the page cache,
//! and the figure is the median of 7 runs, start-up included. Needs the release `evsbox`
//! (`make bench` builds it) and the test venv (`deploy/test-prereqs.sh`).

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use evsbox_evt::codec::{AnyEncoder, CdEvent, Event, EventFormat, Polarity};
use evsbox_evt::raw_file::{RawHeader, RawWriter};
use evsbox_evt::synthetic::imx636_sparse_evt3;

const RUNS: usize = 7;

fn write_raw(path: &Path, payload: &[u8]) {
    let mut w = RawWriter::create(path, &RawHeader::new(EventFormat::Evt3, 1280, 720)).unwrap();
    w.write_payload(payload).unwrap();
    w.finish().unwrap();
}

/// Runs `command` and returns its stdout parsed as JSON and the wall time.
fn timed(command: &mut Command) -> (serde_json::Value, f64) {
    let start = Instant::now();
    let out = command.output().expect("run");
    let seconds = start.elapsed().as_secs_f64();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    (serde_json::from_slice(&out.stdout).expect("JSON"), seconds)
}

fn median(mut v: Vec<f64>) -> f64 {
    evsbox_vision::stats::median(&mut v).expect("runs were timed")
}

struct Row {
    stream: &'static str,
    mb: f64,
    events: u64,
    evsbox_s: f64,
    faery_s: f64,
}

fn compare(stream: &'static str, path: &Path, evsbox: &Path, python: &Path) -> Row {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("independent/faery_count.py");
    let mut ours = Vec::new();
    let mut theirs = Vec::new();
    let mut events = 0;
    for _ in 0..RUNS {
        let (stats, s) = timed(
            Command::new(evsbox)
                .args(["events", "stats", "--json"])
                .arg(path),
        );
        ours.push(s);
        let (peer, s) = timed(Command::new(python).arg(&script).arg(path));
        theirs.push(s);
        for key in ["cd_events", "cd_on", "first_t_us", "last_t_us"] {
            assert_eq!(
                stats[key], peer[key],
                "{stream}: {key} differs from faery's"
            );
        }
        assert_eq!(stats["decode_errors"], 0, "{stream}");
        events = stats["cd_events"].as_u64().unwrap();
    }
    Row {
        stream,
        mb: std::fs::metadata(path).unwrap().len() as f64 / 1e6,
        events,
        evsbox_s: median(ours),
        faery_s: median(theirs),
    }
}

/// Rows of 32-pixel blocks ~75 % full, a few per µs (vector triplets).
fn dense_payload() -> Vec<u8> {
    let mut s = 11u64;
    let mut events = Vec::new();
    for t in 0..400_000u64 {
        for _ in 0..2 {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let (y, base) = ((s % 720) as u16, ((s >> 20) % 40) as u16 * 32);
            for i in 0..32u16 {
                if (s >> (i % 48)) & 3 != 0 {
                    let polarity = if s & (1 << 50) != 0 {
                        Polarity::On
                    } else {
                        Polarity::Off
                    };
                    events.push(Event::Cd(CdEvent {
                        t_us: t,
                        x: base + i,
                        y,
                        polarity,
                    }));
                }
            }
        }
    }
    let mut bytes = Vec::new();
    AnyEncoder::new(EventFormat::Evt3)
        .encode(&events, &mut bytes)
        .unwrap();
    bytes
}

fn main() {
    let evsbox = evsbox_e2e::bin("evsbox");
    let python = evsbox_e2e::python();
    let dir = tempfile::tempdir().unwrap();
    let sparse = dir.path().join("sparse.raw");
    let mut payload = Vec::new();
    imx636_sparse_evt3(1280, 720, 113_000.0, 172.0, 1, &mut payload);
    write_raw(&sparse, &payload);
    let dense = dir.path().join("dense.raw");
    write_raw(&dense, &dense_payload());
    drop(payload);

    let rows = [
        compare(
            "EVT 3.0 sparse, a real IMX636's word mix",
            &sparse,
            &evsbox,
            &python,
        ),
        compare("EVT 3.0 dense (vector triplets)", &dense, &evsbox, &python),
    ];
    println!();
    println!("| stream | MB | events | evsbox events stats | faery 0.7.1 | ratio |");
    println!("|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {:.0} | {:.1} M | {:.3} s | {:.3} s | {:.1}× |",
            r.stream,
            r.mb,
            r.events as f64 / 1e6,
            r.evsbox_s,
            r.faery_s,
            r.faery_s / r.evsbox_s
        );
    }
}
