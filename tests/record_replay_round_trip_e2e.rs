//! Promise: `evsbox record` takes what the capture daemon publishes while it replays a
//! synthetic session and writes a session directory whose events (CD and trigger edges, every
//! one, same times) and RGB frames (same index, same pixels) are those of the session, losing
//! nothing; `evsbox replay` feeds that recording back through capture, and recording the
//! replay gives the same events and frames again.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use evsbox_dataset::frames::{read_png, INDEX_FILE};
use evsbox_e2e::{bin, synthetic_week, text, Domain, PATIENCE};
use evsbox_evt::codec::{AnyDecoder, Event};
use evsbox_evt::raw_file::RawReader;

fn events_of(path: &Path) -> Vec<Event> {
    let mut reader = RawReader::open(path).unwrap();
    let h = &reader.header;
    let mut decoder = AnyDecoder::new(h.format, h.width, h.height);
    let mut events: Vec<Event> = Vec::new();
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let n = reader.read_payload(&mut buffer).unwrap();
        if n == 0 {
            break;
        }
        decoder.decode(&buffer[..n], &mut events);
    }
    decoder.finish();
    assert_eq!(decoder.stats().errors(), 0, "{}", path.display());
    events
}

/// The index rows (without the file names, which differ) and the pixels of every frame.
fn frames_of(rgb: &Path) -> Vec<(String, Vec<u8>)> {
    let index = std::fs::read_to_string(rgb.join(INDEX_FILE)).unwrap();
    index
        .lines()
        .skip(1)
        .map(|line| {
            let fields: Vec<&str> = line.split(',').collect();
            let (_, _, _, pixels) = read_png(&rgb.join(fields[4])).unwrap();
            (fields[..4].join(","), pixels)
        })
        .collect()
}

fn start_recorder(domain: &Domain, out: &Path, seconds: f64) -> Child {
    let child = domain
        .command("evsbox")
        .args([
            "record",
            "--json",
            "--duration",
            &seconds.to_string(),
            "--out",
        ])
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut partial = out.as_os_str().to_owned();
    partial.push(".partial");
    let start = Instant::now();
    while !Path::new(&partial).exists() {
        assert!(start.elapsed() < PATIENCE, "recorder never subscribed");
        std::thread::sleep(Duration::from_millis(20));
    }
    child
}

fn finish(child: Child) -> serde_json::Value {
    let output = child.wait_with_output().unwrap();
    assert!(output.status.success(), "evsbox record: {}", text(&output));
    serde_json::from_slice(&output.stdout).unwrap()
}

#[test]
fn a_recorded_session_replays_into_the_same_events_and_frames() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = synthetic_week(dir.path(), "office", 2.0, Some(2));
    let session = dataset.join("sessions/week1");
    let original_events = events_of(&session.join("events.raw"));
    let original_frames = frames_of(&session.join("rgb"));
    assert!(original_events.len() > 10_000 && original_frames.len() >= 50);

    // 1. Record capture replaying the session.
    let mut domain = Domain::new("record");
    let config = domain.config_file(
        "capture.toml",
        &format!(
            "[capture]\nevent_source = \"raw-replay\"\nreplay_file = {:?}\nwidth = 320\nheight = 180\nrgb_source = \"folder\"\nrgb_folder = {:?}\n",
            session.join("events.raw").display().to_string(),
            session.join("rgb").display().to_string(),
        ),
    );
    let first = dir.path().join("first");
    let recorder = start_recorder(&domain, &first, 5.0);
    domain.spawn_daemon("capture", &["--config", config.to_str().unwrap()]);
    let manifest = finish(recorder);
    assert_eq!(manifest["missed_chunks"], 0, "{manifest}");
    assert_eq!(manifest["missed_frames"], 0, "{manifest}");
    assert_eq!(manifest["dropped_frames"], 0, "{manifest}");
    let recorded_events = events_of(&first.join("events.raw"));
    assert_eq!(recorded_events.len(), original_events.len());
    assert!(recorded_events == original_events, "events differ");
    assert_eq!(
        manifest["cd_events"].as_u64().unwrap() + manifest["triggers"].as_u64().unwrap(),
        original_events.len() as u64
    );
    let recorded_frames = frames_of(&first.join("rgb"));
    assert_eq!(recorded_frames.len(), original_frames.len());
    assert!(recorded_frames == original_frames, "frames differ");

    // 2. Replay the recording through capture (as `evsbox replay` runs it) and record again.
    let replay_domain = Domain::new("replay");
    let second = dir.path().join("second");
    let recorder = start_recorder(&replay_domain, &second, 5.0);
    let mut replay: Child = replay_domain
        .command("evsbox")
        .args(["replay", "--only", "capture", "--bin-dir"])
        .arg(bin("evsbox").parent().unwrap())
        .arg(&first)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let manifest = finish(recorder);
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(replay.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    assert!(
        replay.wait().unwrap().success(),
        "evsbox replay stops cleanly on SIGTERM"
    );
    assert_eq!(manifest["missed_chunks"], 0, "{manifest}");
    assert!(
        events_of(&second.join("events.raw")) == recorded_events,
        "replayed events differ"
    );
    assert!(
        frames_of(&second.join("rgb")) == recorded_frames,
        "replayed frames differ"
    );
    drop(replay_domain);
    drop(domain);

    // A recording is never replaced.
    let output = Command::new(bin("evsbox"))
        .args(["record", "--duration", "1", "--out"])
        .arg(&first)
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(text(&output).contains("exists"), "{}", text(&output));
}
