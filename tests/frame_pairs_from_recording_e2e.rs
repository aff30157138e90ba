//! Promise: a recording (RAW events with 30 Hz trigger pairs + a folder of RGB frames indexed
//! with their exposure times) replayed through capture gives one FramePair per frame from
//! preprocess, each holding exactly the events of that frame's exposure, and the tracker
//! receives them.

use std::time::Duration;

use evsbox_e2e::{metric, paired_recording, wait_until, Domain, PATIENCE};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, Inbox};
use evsbox_schemas::prelude::*;

const FRAMES: u64 = 20;
const PERIOD: u64 = 33_333;
const EXPOSURE: u64 = 10_000;

#[test]
fn one_frame_pair_per_frame_with_the_events_of_its_exposure() {
    let mut domain = Domain::new("pairs");
    let dir = tempfile::tempdir().unwrap();
    let recording = paired_recording(dir.path(), FRAMES, PERIOD, EXPOSURE);
    let (raw, frames_dir) = (&recording.raw, &recording.rgb);
    let (first_edge, in_exposure) = (recording.first_edge_us, &recording.events_in_exposure);
    let config = domain.config_file(
        "rec.toml",
        &format!(
            "[capture]\nevent_source = \"raw-replay\"\nreplay_file = \"{}\"\nrgb_source = \"folder\"\nrgb_folder = \"{}\"\n[preprocess]\nwindow = \"exposure\"\nresize_width = 32\nresize_height = 24\n",
            raw.display(),
            frames_dir.display()
        ),
    );
    let config_arg = config.to_str().unwrap();
    // this process subscribes to the frame pairs too, to check their content
    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let node = create_node(&EvsboxConfig::defaults().unwrap(), "e2e-frame-pair-reader").unwrap();
    let pairs: Inbox<u8, FramePairHeader> = Inbox::open(&node, &FRAME_PAIRS).unwrap();
    let _tracker = domain.spawn_daemon("tracker", &["--config", config_arg]);
    let _preprocess = domain.spawn_daemon("preprocess", &["--config", config_arg]);
    assert!(wait_until(PATIENCE, || {
        domain.status_of("preprocess")["alive"] == true
            && domain.status_of("tracker")["alive"] == true
    }));
    let _capture = domain.spawn_daemon("capture", &["--config", config_arg]);

    let mut seen = Vec::new();
    let mut count_planes: Vec<(u64, Vec<u8>)> = Vec::new();
    let deadline = std::time::Instant::now() + PATIENCE;
    // drained every 2 ms: a frame-pair subscriber buffers only four pairs
    while (seen.len() as u64) < FRAMES && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(2));
        pairs
            .drain(
                |h, payload| {
                    let rgb = h.planes[0];
                    let ev = h.planes[1];
                    assert_eq!((rgb.width, rgb.height, rgb.channels), (32, 24, 3));
                    assert_eq!((ev.width, ev.height), (1280, 720));
                    let count = h.planes[2];
                    assert_eq!(h.plane_count, 3);
                    assert_eq!(payload.len() as u64, count.offset + count.len);
                    // copied out (a memcpy) and summed later: the subscriber must keep up
                    count_planes.push((h.event_count, payload[count.offset as usize..].to_vec()));
                    seen.push((
                        h.frame_id,
                        h.event_count,
                        h.complete,
                        h.window_begin_us,
                        h.window_end_us,
                    ));
                },
                |e| panic!("{e}"),
            )
            .unwrap();
    }
    assert_eq!(
        seen.len() as u64,
        FRAMES,
        "frame pairs: {:?}",
        domain.status()
    );
    // the count plane holds every event of the window, once
    for (events, plane) in &count_planes {
        let total: u64 = plane
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]) as u64)
            .sum();
        assert_eq!(total, *events);
    }
    for (k, (id, count, complete, begin, end)) in seen.iter().enumerate() {
        assert_eq!(*id, k as u64);
        assert_eq!(*begin, first_edge + k as u64 * PERIOD);
        assert_eq!(*end, begin + EXPOSURE);
        assert_eq!(
            *count,
            in_exposure[k],
            "frame {k}: {:?}",
            domain.status_of("preprocess")
        );
        assert_eq!(*complete, 1, "frame {k}");
    }
    assert!(wait_until(PATIENCE, || metric(
        &domain.status_of("tracker"),
        "frame_pairs_in"
    ) >= FRAMES as f64));
    let p = domain.status_of("preprocess");
    assert_eq!(metric(&p, "frame_pairs"), FRAMES as f64);
    assert_eq!(metric(&p, "incomplete_pairs"), 0.0);
}
