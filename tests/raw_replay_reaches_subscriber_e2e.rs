//! Promise: the capture daemon replays a RAW recording through the real decoder and iceoryx2,
//! and its subscriber receives every event and every frame trigger of the file.

use evsbox_e2e::{metric, wait_until, Domain, PATIENCE};
use evsbox_evt::codec::{CdEvent, Event, EventFormat, Polarity, TriggerEdge, TriggerEvent};
use evsbox_evt::raw_file::write_events;

#[test]
fn every_event_of_a_recording_arrives() {
    let mut domain = Domain::new("replay");
    // 1.5 s at 30 Hz: 45 exposures (rising + falling edge each) and 120 k CD events
    let mut events = Vec::new();
    let mut cd_count = 0u64;
    for k in 0..1500u64 {
        let t = 10_000 + k * 1000;
        if k % 33 == 0 && k / 33 < 45 {
            events.push(Event::Trigger(TriggerEvent {
                t_us: t,
                channel: 0,
                edge: TriggerEdge::Rising,
            }));
        }
        for i in 0..80u64 {
            events.push(Event::Cd(CdEvent {
                t_us: t + i,
                x: ((k + i * 16) % 1280) as u16,
                y: ((k * 3 + i) % 720) as u16,
                polarity: if i % 2 == 0 {
                    Polarity::On
                } else {
                    Polarity::Off
                },
            }));
            cd_count += 1;
        }
        if k % 33 == 10 && k / 33 < 45 {
            events.push(Event::Trigger(TriggerEvent {
                t_us: t + 500,
                channel: 0,
                edge: TriggerEdge::Falling,
            }));
        }
    }
    let raw = domain.config_file("rec.raw", "");
    write_events(&raw, EventFormat::Evt3, 1280, 720, &events).unwrap();
    let config = domain.config_file(
        "replay.toml",
        &format!(
            "[capture]\nevent_source = \"raw-replay\"\nreplay_file = \"{}\"\nreplay_pacing = \"realtime\"\n",
            raw.display()
        ),
    );
    let _preprocess = domain.spawn_daemon("preprocess", &[]);
    assert!(wait_until(PATIENCE, || domain.status_of("preprocess")
        ["alive"]
        == true));
    let _capture = domain.spawn_daemon("capture", &["--config", config.to_str().unwrap()]);

    assert!(
        wait_until(PATIENCE, || {
            metric(&domain.status_of("preprocess"), "events_in") >= cd_count as f64
        }),
        "not all events arrived: {:?}",
        domain.status()
    );
    let p = domain.status_of("preprocess");
    assert_eq!(metric(&p, "events_in"), cd_count as f64);
    assert_eq!(metric(&p, "frame_starts_in"), 45.0);
    assert_eq!(metric(&p, "missed_chunks"), 0.0);
    assert_eq!(metric(&p, "inconsistent_chunks"), 0.0);
    let c = domain.status_of("capture");
    assert_eq!(metric(&c, "decode_errors"), 0.0);
    assert!(
        c["note"].as_str().unwrap().contains("replay finished"),
        "{c}"
    );
}
