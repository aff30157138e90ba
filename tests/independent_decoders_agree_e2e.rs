//! Promise: `evsbox events export` agrees event for event, trigger for trigger, in stream
//! order, with two independent decoders installed from PyPI by `deploy/test-prereqs.sh`:
//! evt3 0.4.1 for EVT 3.0 (CD and triggers), evlib 0.13.2 for EVT 2.0, 2.1 and 3.0 CD events,
//! and expelliarmus 1.1.12 for EVT 2.0. No decoder here reads EVT 2.1 in the `legacy` word
//! order of IMX636/646 (evlib reads every EVT 2.1 file as `little`); that order is covered by
//! the spec's byte-order example in `daemons/capture/tests/codec_words.rs`.
//! expelliarmus is not used for EVT 3.0: it counts every drop of TIME_LOW as a time-high
//! overflow even right after a TIME_HIGH word, so it adds 4096 µs at each time-high step of a
//! stream that follows OpenEB's rules (TIME_LOW restarts with each TIME_HIGH), and it stops at
//! EXT_TRIGGER words.
//!
//! The recordings are sensor-like streams written by evsbox's encoders (vector runs along
//! moving edges, isolated noise, 30 Hz trigger pairs, a 24-bit time wrap): no recording of a
//! real camera can be had on this machine.

use std::path::Path;
use std::process::Command;

use evsbox_e2e::{bin, python, text};
use evsbox_evt::codec::{
    CdEvent, Event, EventFormat, Evt21Endianness, Polarity, TriggerEdge, TriggerEvent,
};
use evsbox_evt::raw_file::write_events;

fn scene() -> Vec<Event> {
    let mut events = Vec::new();
    let mut state = 0x1234_5678_9abc_def0u64;
    let mut rng = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    // 1.2 s of a moving vertical edge (dense rows → vectors) plus noise, 30 Hz triggers …
    for step in 0..1200u64 {
        let t = 5_000 + step * 1000;
        if step % 33 == 0 {
            events.push(Event::Trigger(TriggerEvent {
                t_us: t,
                channel: 0,
                edge: TriggerEdge::Rising,
            }));
        }
        let edge_x = (step * 3 % 1200) as u16;
        for row in 0..6u16 {
            let y = (step as u16 * 7 + row * 97) % 720;
            for dx in 0..40u16 {
                if rng() % 5 != 0 {
                    events.push(Event::Cd(CdEvent {
                        t_us: t + row as u64,
                        x: edge_x + dx,
                        y,
                        polarity: if dx < 20 { Polarity::On } else { Polarity::Off },
                    }));
                }
            }
        }
        let noise_t = t + 500;
        events.push(Event::Cd(CdEvent {
            t_us: noise_t,
            x: (rng() % 1280) as u16,
            y: (rng() % 720) as u16,
            polarity: Polarity::Off,
        }));
        if step % 33 == 10 {
            events.push(Event::Trigger(TriggerEvent {
                t_us: t + 600,
                channel: 0,
                edge: TriggerEdge::Falling,
            }));
        }
    }
    // … then quiet until after the 2^24 µs wrap of EVT 3.0, and a few more events.
    for k in 0..50u64 {
        let t = (1 << 24) + 1_000 + k * 10_000;
        events.push(Event::Cd(CdEvent {
            t_us: t,
            x: (k * 25) as u16,
            y: (k * 14) as u16,
            polarity: Polarity::On,
        }));
    }
    events
}

fn write(path: &Path, format: EventFormat, events: &[Event]) {
    write_events(path, format, 1280, 720, events).unwrap();
}

#[test]
fn evsbox_export_matches_expelliarmus_and_evt3() {
    let dir = tempfile::tempdir().unwrap();
    let events = scene();
    let python = python();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("independent/compare_decoders.py");
    let without_triggers: Vec<Event> = events
        .iter()
        .copied()
        .filter(|e| matches!(e, Event::Cd(_)))
        .collect();
    for (name, format, decoders, stream) in [
        ("evt3", EventFormat::Evt3, "evt3,evlib", &events),
        ("evt2", EventFormat::Evt2, "evlib", &events),
        (
            "evt2",
            EventFormat::Evt2,
            "expelliarmus,evlib",
            &without_triggers,
        ),
        (
            "evt21",
            EventFormat::Evt21(Evt21Endianness::Little),
            "evlib",
            &events,
        ),
    ] {
        let tag = format!("{name}-{}", stream.len());
        let raw = dir.path().join(format!("{tag}.raw"));
        write(&raw, format, stream);
        let cd = dir.path().join(format!("{tag}-cd.csv"));
        let tr = dir.path().join(format!("{tag}-tr.csv"));
        let out = Command::new(bin("evsbox"))
            .args(["events", "export"])
            .arg(&raw)
            .arg("--cd")
            .arg(&cd)
            .arg("--triggers")
            .arg(&tr)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", text(&out));
        let out = Command::new(&python)
            .arg(&script)
            .arg(&raw)
            .arg(name)
            .arg(&cd)
            .arg(&tr)
            .arg(decoders)
            .output()
            .unwrap();
        let report = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(
            out.status.success(),
            "{name}: decoders disagree: {report}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let json: serde_json::Value = serde_json::from_str(report.trim()).unwrap();
        let cd_count = stream.iter().filter(|e| matches!(e, Event::Cd(_))).count() as u64;
        assert_eq!(json["evsbox"]["cd"], cd_count, "{report}");
        for decoder in decoders.split(',') {
            assert_eq!(json[decoder]["cd"], cd_count, "{decoder}: {report}");
        }
        if decoders.contains("evt3") {
            assert_eq!(json["evt3"]["cd"], cd_count, "{report}");
            let triggers = stream.len() as u64 - cd_count;
            assert_eq!(json["evt3"]["triggers"], triggers, "{report}");
        }
    }
}
