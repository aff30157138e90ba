//! Promise: `evsbox calibrate register` puts the box where it is in the static map — the RGB
//! camera within 3 cm and 0.5° of the truth from its images localized against a map built
//! from the office's reference views, the event camera through the stored extrinsics — names
//! an image taken from elsewhere as disagreeing, keeps the event↔RGB extrinsics untouched, and
//! refuses without the extrinsics.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use evsbox_cli::calibrate::register::{register, FeatureSettings};
use evsbox_sim::venue::ScenePreset;
use evsbox_sim::views::{office_ring, office_ring_pose, phone_like, shoot};
use evsbox_static_map::build::{build, BuildOptions, PosedInput};
use evsbox_vision::calibration::{ExtrinsicsFile, IntrinsicsFile, StoredPose};

fn write_rgb_png(path: &std::path::Path, w: u32, h: u32, rgb: &[u8]) {
    evsbox_dataset::frames::write_png_rgb(path, w, h, rgb).unwrap();
}

fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        a.rotation.angle_to(&b.rotation).to_degrees(),
    )
}

#[test]
fn the_box_images_register_it_in_the_static_map() {
    let camera = phone_like(640, 480);
    let dir = tempfile::tempdir().unwrap();
    // The static map, from 24 posed reference views of the office.
    let inputs: Vec<PosedInput> = office_ring(camera, 24)
        .into_iter()
        .map(|(name, world_from_camera, rgb)| PosedInput {
            name,
            camera,
            world_from_camera,
            rgb,
        })
        .collect();
    let (map, _) = build(&inputs, &BuildOptions::default(), &mut |_, _, _| {}).unwrap();
    let map_path = dir.path().join("office.evsmap");
    evsbox_static_map::format::write(&map, &map_path).unwrap();

    // The box's RGB camera between two reference views; four frames of it (sensor noise
    // differs), and one taken after somebody turned the box.
    let truth = office_ring_pose(0.3, 1.45);
    let images = dir.path().join("box");
    std::fs::create_dir_all(&images).unwrap();
    for seed in 0..4u64 {
        let rgb = shoot(ScenePreset::Office, camera, truth, 100 + seed);
        write_rgb_png(&images.join(format!("frame{seed}.png")), 640, 480, &rgb);
    }
    let turned = shoot(ScenePreset::Office, camera, office_ring_pose(1.9, 1.5), 7);
    write_rgb_png(&images.join("turned.png"), 640, 480, &turned);

    let cal = dir.path().join("calibration");
    std::fs::create_dir_all(&cal).unwrap();
    let rgb = IntrinsicsFile {
        version: 1,
        camera,
        rms_px: 0.2,
        source: "test truth".into(),
    };
    std::fs::write(
        cal.join("rgb_intrinsics.json"),
        serde_json::to_string(&rgb).unwrap(),
    )
    .unwrap();
    let features = FeatureSettings {
        models_dir: "/nonexistent".into(),
        max_features: 2000,
        intra_threads: 1,
    };
    let e = register(&map_path, &images, &cal, false, &features).unwrap_err();
    assert!(
        format!("{e:#}").contains("evsbox calibrate extrinsics"),
        "{e:#}"
    );

    let event_from_rgb = Isometry3::from_parts(
        Translation3::new(0.045, -0.004, 0.002),
        UnitQuaternion::from_euler_angles(0.009, -0.017, 0.005),
    );
    let before = ExtrinsicsFile {
        version: 1,
        event_from_rgb: StoredPose::from_isometry(&event_from_rgb),
        world_from_event: StoredPose::from_isometry(&Isometry3::identity()),
        world_from_rgb: StoredPose::from_isometry(&event_from_rgb),
        rms_px: 0.3,
        registration_rms_px: 0.0,
        registration_sigma_m: 0.0,
        source: "evsbox calibrate extrinsics: test".into(),
    };
    std::fs::write(
        cal.join("extrinsics.json"),
        serde_json::to_string(&before).unwrap(),
    )
    .unwrap();
    let result = register(&map_path, &images, &cal, false, &features).unwrap();
    eprintln!("register: {result:?}");
    let (dt, dr) = pose_error(&result.world_from_rgb.to_isometry(), &truth);
    eprintln!("world_from_rgb error: {:.1} mm, {dr:.3}°", dt * 1000.0);
    assert!(dt < 0.03 && dr < 0.5, "{dt} m {dr}°: {result:?}");
    assert_eq!(result.images_used, 4, "{result:?}");
    assert_eq!(result.images_disagreeing, vec!["turned.png".to_string()]);
    let event_truth = truth * event_from_rgb.inverse();
    let (et, er) = pose_error(&result.world_from_event.to_isometry(), &event_truth);
    assert!(et < 0.03 && er < 0.5, "{et} m {er}°");

    let after: ExtrinsicsFile =
        serde_json::from_str(&std::fs::read_to_string(cal.join("extrinsics.json")).unwrap())
            .unwrap();
    assert_eq!(after.event_from_rgb, before.event_from_rgb);
    assert_eq!(after.rms_px, before.rms_px);
    assert!(after.registration_sigma_m > 0.0);
    assert!(after
        .source
        .contains("registered by evsbox calibrate register"));
    let (ct, _) = pose_error(
        &(after.world_from_event.to_isometry() * event_from_rgb),
        &after.world_from_rgb.to_isometry(),
    );
    assert!(ct < 1e-9);
    assert!(cal.join("registration.report.json").is_file());
}
