//! Promise: `evsbox calibrate rgb-intrinsics --live` takes its views from the running capture
//! daemon (here replaying a looped session whose RGB frames show a chessboard at 15 poses),
//! skips repeats of a pose it already has, keeps the views under OUT/views/, and solves the
//! camera within 0.5 % (fx, fy, cx, cy); without capture it gives up with a message naming
//! the cause.

use std::process::Stdio;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use evsbox_e2e::{text, Domain};
use evsbox_evt::codec::{CdEvent, Event, EventFormat, Polarity, TriggerEdge, TriggerEvent};
use evsbox_sim::views::chessboard_image;
use evsbox_vision::camera::PinholeCamera;

fn truth() -> PinholeCamera {
    PinholeCamera {
        distortion: [-0.08, 0.01, 0.0, 0.0, 0.0],
        ..PinholeCamera::ideal(640, 480, 560.0, 562.0, 322.4, 238.1)
    }
}

/// A session directory: the board at 15 poses, each held for 3 frames (10 Hz) as a technician
/// holds it still, and the frames' trigger edges.
fn session(dir: &std::path::Path) {
    let camera = truth();
    let rgb = dir.join("rgb");
    std::fs::create_dir_all(&rgb).unwrap();
    let (cols, rows, square) = (9u32, 6u32, 0.025);
    let centre = Vector3::new(4.0 * square, 2.5 * square, 0.0);
    let mut index = format!("{}\n", evsbox_dataset::frames::INDEX_HEADER);
    let mut events = Vec::new();
    let mut rgb_pixels = Vec::new();
    for k in 0..45u64 {
        let held = k / 3;
        let a = held as f64 * 0.9;
        let z = 0.5 + 0.025 * held as f64;
        let offset = Vector3::new(0.3 * z * a.cos(), 0.22 * z * a.sin(), z);
        let tilt =
            UnitQuaternion::from_euler_angles(0.45 * (a * 1.3).sin(), 0.5 * a.cos(), 0.2 * a.sin());
        let pose = Isometry3::from_parts(Translation3::from(offset), tilt)
            * Isometry3::translation(-centre.x, -centre.y, 0.0);
        if k % 3 == 0 {
            let gray = chessboard_image(&camera, cols, rows, square, &pose, 2);
            rgb_pixels = gray.iter().flat_map(|&v| [v, v, v]).collect();
        }
        let name = format!("{k:06}.png");
        evsbox_dataset::frames::write_png_rgb(&rgb.join(&name), 640, 480, &rgb_pixels).unwrap();
        let t = 10_000 + k * 100_000;
        index.push_str(&format!("{k},{},{t},5000,{name}\n", t * 1000));
        events.push(Event::Trigger(TriggerEvent {
            t_us: t,
            channel: 0,
            edge: TriggerEdge::Rising,
        }));
        events.push(Event::Trigger(TriggerEvent {
            t_us: t + 5000,
            channel: 0,
            edge: TriggerEdge::Falling,
        }));
        for n in 0..50u64 {
            events.push(Event::Cd(CdEvent {
                t_us: t + 100 * n,
                x: (n * 7 % 640) as u16,
                y: (n * 13 % 480) as u16,
                polarity: Polarity::On,
            }));
        }
    }
    events.sort_by_key(|e| e.t_us());
    std::fs::write(rgb.join("frames.csv"), index).unwrap();
    evsbox_evt::raw_file::write_events(
        &dir.join("events.raw"),
        EventFormat::Evt3,
        640,
        480,
        &events,
    )
    .unwrap();
}

#[test]
fn live_views_from_capture_calibrate_the_rgb_camera() {
    let dir = tempfile::tempdir().unwrap();
    let session_dir = dir.path().join("session");
    session(&session_dir);
    let mut domain = Domain::new("calibrate-live");
    let config = domain.config_file(
        "capture.toml",
        &format!(
            "[capture]\nevent_source = \"raw-replay\"\nreplay_file = {:?}\nreplay_loop = true\nwidth = 640\nheight = 480\nrgb_source = \"folder\"\nrgb_folder = {:?}\n",
            session_dir.join("events.raw").display().to_string(),
            session_dir.join("rgb").display().to_string(),
        ),
    );
    let out = dir.path().join("calibration");

    // Nothing publishes: a clear message after the timeout.
    let live = |domain: &Domain, views: &str, timeout: &str| {
        let mut command = domain.command("evsbox");
        command
            .args(["calibrate", "rgb-intrinsics", "--live", "--views", views])
            .args(["--timeout", timeout, "--board", "chessboard:9x6:0.025"])
            .args(["--json", "--out"])
            .arg(&out);
        command
    };
    let lonely = live(&domain, "8", "2").output().unwrap();
    assert!(!lonely.status.success());
    assert!(
        text(&lonely).contains("no frame arrived — is capture running"),
        "{}",
        text(&lonely)
    );

    // The timeout only catches a hang: how long the views take depends on how fast this
    // machine searches frames, and the frames looked at are a random pick, never a fixed
    // phase of the replay's loop.
    let calibrate = live(&domain, "12", "600")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Not a wait for a condition: a technician may start the calibration before capture, and
    // this puts capture's start after the CLI's (the CLI waits for frames up to its timeout).
    std::thread::sleep(Duration::from_millis(500));
    domain.spawn_daemon("capture", &["--config", config.to_str().unwrap()]);
    let started = Instant::now();
    let output = calibrate.wait_with_output().unwrap();
    eprintln!(
        "live calibration took {:?}: {}",
        started.elapsed(),
        text(&output)
    );
    assert!(output.status.success(), "{}", text(&output));
    let result: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let t = truth();
    for (name, want) in [("fx", t.fx), ("fy", t.fy), ("cx", t.cx), ("cy", t.cy)] {
        let got = result[name].as_f64().unwrap();
        assert!(
            (got - want).abs() / want < 0.005,
            "{name}: {got} vs {want}: {result}"
        );
    }
    assert_eq!(
        result["views_used"].as_u64().unwrap()
            + result["views_rejected"].as_array().unwrap().len() as u64,
        12
    );
    // The views stay with the calibration, and guidance was printed.
    let views: Vec<_> = std::fs::read_dir(out.join("views"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(views.len(), 1);
    // Repeats were skipped: each pose is held for three identical frames, and no two views
    // kept are the same image.
    let mut images: Vec<Vec<u8>> = std::fs::read_dir(&views[0])
        .unwrap()
        .map(|e| std::fs::read(e.unwrap().path()).unwrap())
        .collect();
    assert_eq!(images.len(), 12);
    images.sort();
    images.dedup();
    assert_eq!(images.len(), 12, "two views are the same frame");
    assert!(
        text(&output).contains("view 12/12 taken"),
        "{}",
        text(&output)
    );
}
