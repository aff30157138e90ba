//! Promise: a SIGKILLed publisher is shown dead by the first status after it is gone (its
//! process is checked, not only its heartbeat's age — a stale heartbeat alone takes
//! `HEARTBEAT_DEAD_AFTER_MS`, which `evsbox status`'s unit tests cover); when it starts again
//! it cleans up what the dead one left and its subscriber receives from it again.

use std::time::Duration;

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

    assert_eq!(
        domain.signal_and_wait(capture, Signal::SIGKILL, Duration::from_secs(5)),
        None
    );
    // Reaped: the next status must say so, whatever its heartbeat's age.
    let after_kill = domain.status_of("capture");
    assert_eq!(after_kill["alive"], false, "{after_kill}");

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
