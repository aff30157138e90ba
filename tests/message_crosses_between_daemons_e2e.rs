//! Promise: two real daemon processes exchange messages over iceoryx2, both publish
//! heartbeats that `evsbox status` sees, and SIGTERM stops both with exit code 0.

use std::time::Duration;

use evsbox_e2e::{metric, wait_until, Domain, PATIENCE};
use nix::sys::signal::Signal;

#[test]
fn event_chunks_cross_and_sigterm_stops_cleanly() {
    let mut domain = Domain::new("crossing");
    let preprocess = domain.spawn_daemon("preprocess", &[]);
    let capture = domain.spawn_daemon("capture", &[]);

    assert!(
        wait_until(PATIENCE, || {
            let s = domain.status_of("preprocess");
            s["alive"] == true && metric(&s, "chunks_in") >= 200.0
        }),
        "preprocess never received 200 chunks: {:?}",
        domain.status()
    );
    let capture_status = domain.status_of("capture");
    let preprocess_status = domain.status_of("preprocess");
    assert_eq!(capture_status["alive"], true);
    assert_eq!(capture_status["state"], "running");
    assert_eq!(preprocess_status["state"], "running");
    // default test pattern: 2 Mev/s in 1 ms chunks → exactly 2000 CD events per chunk
    let chunks = metric(&preprocess_status, "chunks_in");
    assert_eq!(metric(&preprocess_status, "events_in"), chunks * 2000.0);
    assert_eq!(metric(&preprocess_status, "inconsistent_chunks"), 0.0);
    assert_eq!(metric(&preprocess_status, "missed_chunks"), 0.0);
    // 30 Hz frame starts: about 33 per 1000 chunks
    let frames = metric(&preprocess_status, "frame_starts_in");
    assert!(
        (frames - chunks * 0.030).abs() <= 2.0,
        "{frames} frame starts in {chunks} chunks"
    );
    assert!(metric(&capture_status, "events_per_s") > 1.0e6);

    assert_eq!(
        domain.signal_and_wait(capture, Signal::SIGTERM, Duration::from_secs(10)),
        Some(0)
    );
    assert_eq!(
        domain.signal_and_wait(preprocess, Signal::SIGTERM, Duration::from_secs(10)),
        Some(0)
    );
    assert!(wait_until(PATIENCE, || {
        domain.status().iter().all(|s| s["alive"] == false)
    }));
}
