//! Promise: a SIGKILLed publisher is shown dead within 2 s; when it starts again it cleans
//! up what the dead one left and its subscriber receives from it again.

use std::time::{Duration, Instant};

use evsbox_e2e::{metric, wait_until, Domain, PATIENCE};
use nix::sys::signal::Signal;

#[test]
fn sigkilled_capture_is_dead_then_reconnects() {
    let mut domain = Domain::new("restart");
    let _preprocess = domain.spawn_daemon("preprocess", &[]);
    let capture = domain.spawn_daemon("capture", &[]);
    assert!(wait_until(PATIENCE, || {
        metric(&domain.status_of("preprocess"), "chunks_in") >= 100.0
    }));

    let killed_at = Instant::now();
    assert_eq!(
        domain.signal_and_wait(capture, Signal::SIGKILL, Duration::from_secs(5)),
        None
    );
    assert!(
        wait_until(Duration::from_secs(2), || domain.status_of("capture")
            ["alive"]
            == false),
        "capture not shown dead"
    );
    assert!(killed_at.elapsed() < Duration::from_secs(2) + Duration::from_millis(800));

    let before = metric(&domain.status_of("preprocess"), "chunks_in");
    let restarted = domain.spawn_daemon("capture", &[]);
    assert!(
        wait_until(PATIENCE, || {
            let p = domain.status_of("preprocess");
            metric(&p, "chunks_in") >= before + 100.0 && metric(&p, "producer_restarts") >= 1.0
        }),
        "preprocess did not receive from the restarted capture: {:?}",
        domain.status()
    );
    let capture_status = domain.status_of("capture");
    assert_eq!(capture_status["alive"], true);
    assert_eq!(capture_status["pid"], restarted);
}
