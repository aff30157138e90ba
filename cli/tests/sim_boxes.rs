//! Promise (issue #25): `evsbox sim --boxes N` writes one dataset per box of one venue: the
//! same venue, people and phone queries in each, every box in its own corner with its own
//! calibration and registration, all registered in the one map frame; `evsbox replay` plays a
//! box's session with its calibration.

use std::process::Command;

fn read_json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("file")).expect("JSON")
}

#[test]
fn one_dataset_per_box_with_its_own_registration() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("venue");
    let status = Command::new(env!("CARGO_BIN_EXE_evsbox"))
        .args(["sim", "--scene", "concourse", "--sessions", "week1"])
        .args([
            "--duration",
            "0.5",
            "--reference-images",
            "2",
            "--boxes",
            "3",
        ])
        .arg("--out")
        .arg(&out)
        .status()
        .expect("evsbox runs");
    assert!(status.success());
    let box_dir = |k: usize| out.join(format!("box{k}"));
    let registration = |k: usize| {
        read_json(&box_dir(k).join("calibration/extrinsics.json"))["world_from_event"]
            ["translation"]
            .clone()
    };
    let queries = |k: usize| {
        std::fs::read_to_string(box_dir(k).join("sessions/week1/phone/queries.csv")).unwrap()
    };
    let eyes: Vec<[f64; 3]> = (1..=3)
        .map(|k| serde_json::from_value(registration(k)).unwrap())
        .collect();
    // Three corners of the 30 × 18 m concourse, at one height.
    for (a, b) in [(0, 1), (0, 2), (1, 2)] {
        let apart = (eyes[a][0] - eyes[b][0]).hypot(eyes[a][1] - eyes[b][1]);
        assert!(apart > 17.0, "boxes {a} and {b}: {apart:.1} m apart");
        assert_eq!(eyes[a][2], eyes[b][2]);
    }
    // The same phones walk the same venue in every box's dataset.
    assert_eq!(queries(1), queries(2));
    assert_eq!(queries(1), queries(3));
    // Each box records its own view of it.
    let events = |k: usize| std::fs::read(box_dir(k).join("sessions/week1/events.raw")).unwrap();
    assert_ne!(events(1), events(2));
    // `evsbox replay` plays a box's session with that box's calibration.
    let config = evsbox_runtime::config::EvsboxConfig::defaults().unwrap();
    let session = box_dir(2).join("sessions/week1");
    let overlay: toml::Table = evsbox_cli::record::replay_overlay(&config, &session, true, false)
        .unwrap()
        .parse()
        .unwrap();
    let text = |section: &str, key: &str| overlay[section][key].as_str().unwrap().to_string();
    let calibration = std::fs::canonicalize(box_dir(2).join("calibration")).unwrap();
    assert!(text("capture", "replay_file").ends_with("box2/sessions/week1/events.raw"));
    assert_eq!(
        text("tracker", "calibration_dir"),
        calibration.display().to_string()
    );
    assert_eq!(
        text("preprocess", "calibration_file"),
        calibration
            .join("event_intrinsics.json")
            .display()
            .to_string()
    );
    let intrinsics = read_json(&box_dir(2).join("calibration/event_intrinsics.json"));
    assert_eq!(
        overlay["capture"]["width"].as_integer(),
        intrinsics["width"].as_i64()
    );
}
