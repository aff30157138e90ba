//! Promise: `evsbox eval` measures the pipeline that ships. On a configuration that
//! undistorts the event planes (a calibration file) and resizes the RGB plane, the frame
//! pairs eval builds for a recording are, byte for byte, the ones the capture and preprocess
//! daemons publish when it is replayed through them.

use std::collections::BTreeMap;
use std::time::Duration;

use evsbox_e2e::{paired_recording, wait_until, Domain, PATIENCE};
use evsbox_preprocess::PreprocessConfig;
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, Inbox};
use evsbox_schemas::prelude::*;

const FRAMES: u64 = 12;
const PERIOD: u64 = 33_333;
const EXPOSURE: u64 = 10_000;

/// Header fields a pair is made of (the rest are stamps of the moment it went out).
fn shape(h: &FramePairHeader) -> String {
    format!(
        "id {} window {}..{} blur {} undistorted {} complete {} events {} planes {:?}",
        h.frame_id,
        h.window_begin_us,
        h.window_end_us,
        h.blur_kernel,
        h.undistorted,
        h.complete,
        h.event_count,
        &h.planes[..h.plane_count as usize]
    )
}

#[test]
fn eval_pairs_equal_the_daemons_pairs_when_calibrated_and_resized() {
    let mut domain = Domain::new("evalpairs");
    let dir = tempfile::tempdir().unwrap();
    let recording = paired_recording(dir.path(), FRAMES, PERIOD, EXPOSURE);
    // A barrel-distorted event camera: undistortion moves most counts.
    let calibration = dir.path().join("event_intrinsics.json");
    std::fs::write(
        &calibration,
        r#"{"width":1280,"height":720,"fx":900.0,"fy":900.0,"cx":641.5,"cy":358.0,"dist":[-0.25,0.08,0.001,-0.0005,0.0]}"#,
    )
    .unwrap();
    let config = domain.config_file(
        "pairs.toml",
        &format!(
            "[capture]\nevent_source = \"raw-replay\"\nreplay_file = \"{}\"\nrgb_source = \"folder\"\nrgb_folder = \"{}\"\n[preprocess]\nresize_width = 40\nresize_height = 30\nblur_kernel = 3\ncalibration_file = \"{}\"\n",
            recording.raw.display(),
            recording.rgb.display(),
            calibration.display()
        ),
    );
    let preprocess: PreprocessConfig = EvsboxConfig::load(Some(&config))
        .unwrap()
        .section("preprocess")
        .unwrap();

    let mut from_eval: BTreeMap<u64, (String, Vec<u8>)> = BTreeMap::new();
    evsbox_cli::eval::frame_pairs(dir.path(), &preprocess, &mut |h, payload| {
        from_eval.insert(h.frame_id, (shape(h), payload.to_vec()));
        Ok(())
    })
    .unwrap();
    assert_eq!(from_eval.len() as u64, FRAMES);

    let config_arg = config.to_str().unwrap();
    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let node = create_node(&EvsboxConfig::defaults().unwrap(), "e2e-eval-pairs").unwrap();
    let pairs: Inbox<u8, FramePairHeader> = Inbox::open(&node, &FRAME_PAIRS).unwrap();
    let _preprocess = domain.spawn_daemon("preprocess", &["--config", config_arg]);
    assert!(wait_until(PATIENCE, || domain.status_of("preprocess")
        ["alive"]
        == true));
    let _capture = domain.spawn_daemon("capture", &["--config", config_arg]);
    let mut from_daemons: BTreeMap<u64, (String, Vec<u8>)> = BTreeMap::new();
    let deadline = std::time::Instant::now() + PATIENCE;
    while (from_daemons.len() as u64) < FRAMES && std::time::Instant::now() < deadline {
        // A frame-pair subscriber buffers four pairs: drain often.
        std::thread::sleep(Duration::from_millis(2));
        pairs
            .drain(
                |h, payload| {
                    from_daemons.insert(h.frame_id, (shape(h), payload.to_vec()));
                },
                |e| panic!("{e}"),
            )
            .unwrap();
    }
    assert_eq!(
        from_daemons.len() as u64,
        FRAMES,
        "pairs from the daemons: {:?}",
        domain.status_of("preprocess")
    );
    for (id, (daemon_shape, daemon_payload)) in &from_daemons {
        let (eval_shape, eval_payload) = &from_eval[id];
        assert_eq!(eval_shape, daemon_shape, "frame {id}");
        assert!(daemon_shape.contains("undistorted 1"), "{daemon_shape}");
        assert!(
            eval_payload == daemon_payload,
            "frame {id}: payloads differ in {} of {} bytes",
            eval_payload
                .iter()
                .zip(daemon_payload)
                .filter(|(a, b)| a != b)
                .count(),
            daemon_payload.len()
        );
    }
}
