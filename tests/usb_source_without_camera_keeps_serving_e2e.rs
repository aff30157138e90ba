//! Promise: configured for the live USB camera on a machine without one, the capture daemon
//! keeps running, says in its heartbeat what is missing and that it retries, and still stops
//! cleanly on SIGTERM (the USB thread is joined).

use std::time::Duration;

use evsbox_e2e::{metric, wait_until, Domain, PATIENCE};
use nix::sys::signal::Signal;

#[test]
fn missing_camera_is_reported_and_retried() {
    let mut domain = Domain::new("nousb");
    let config = domain.config_file("usb.toml", "[capture]\nevent_source = \"usb\"\n");
    let capture = domain.spawn_daemon("capture", &["--config", config.to_str().unwrap()]);
    assert!(
        wait_until(PATIENCE, || {
            let c = domain.status_of("capture");
            c["alive"] == true && metric(&c, "usb_errors") >= 1.0
        }),
        "{:?}",
        domain.status_of("capture")
    );
    let c = domain.status_of("capture");
    assert_eq!(c["state"], "degraded");
    let error = c["last_error"].as_str().unwrap();
    // no board here: either none is found, or libusb has no usbfs to look in
    assert!(
        error.contains("no Prophesee-compatible event camera found") || error.contains("USB error"),
        "{error}"
    );
    assert_eq!(
        domain.signal_and_wait(capture, Signal::SIGTERM, Duration::from_secs(10)),
        Some(0)
    );
}

#[test]
fn missing_rgb_cameras_are_reported_and_retried() {
    for (source, expected) in [("v4l2", "/dev/video-evsbox-test"), ("u3v", "USB3 Vision")] {
        let mut domain = Domain::new(&format!("norgb{source}"));
        let config = domain.config_file(
            "rgb.toml",
            &format!(
                "[capture]\nrgb_source = \"{source}\"\nrgb_device = \"/dev/video-evsbox-test\"\n"
            ),
        );
        let capture = domain.spawn_daemon("capture", &["--config", config.to_str().unwrap()]);
        assert!(
            wait_until(PATIENCE, || {
                let c = domain.status_of("capture");
                c["alive"] == true
                    && c["last_error"]
                        .as_str()
                        .is_some_and(|e| e.contains(expected))
            }),
            "{source}: {:?}",
            domain.status_of("capture")
        );
        // the event side keeps running meanwhile (test pattern)
        assert!(metric(&domain.status_of("capture"), "events") > 0.0);
        assert_eq!(
            domain.signal_and_wait(capture, Signal::SIGTERM, Duration::from_secs(10)),
            Some(0)
        );
    }
}
