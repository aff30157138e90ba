//! Promise: `evsbox calibrate extrinsics` recovers the RGB camera's pose in the event
//! camera's frame (within 3 mm and 0.2°) and, with tags at known world poses, the box's pose
//! in the world (within 1 cm and 0.25°, and within 3σ of the accuracy it states) from a recording of a blinking AprilTag held at 10
//! places in front of a box with known calibration; it writes the versioned files, keeps a
//! better solve without --force, and says what is missing when the intrinsics are not there.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use evsbox_cli::calibrate::extrinsics::{extrinsics, WorldTag, WorldTags};
use evsbox_evt::codec::EventFormat;
use evsbox_sim::render::Rays;
use evsbox_sim::views::{tags_image, ShownTag};
use evsbox_vision::apriltag::tag_cells;
use evsbox_vision::calibration::{ExtrinsicsFile, IntrinsicsFile, StoredPose};
use evsbox_vision::camera::PinholeCamera;

const TAG_SIZE: f64 = 0.15;
const HELD_TAG: u32 = 3;
const WALL_TAGS: [u32; 4] = [10, 11, 12, 13];

struct Truth {
    event: PinholeCamera,
    rgb: PinholeCamera,
    event_from_rgb: Isometry3<f64>,
    world_from_event: Isometry3<f64>,
}

fn truth() -> Truth {
    Truth {
        event: PinholeCamera {
            distortion: [-0.05, 0.01, 0.0, 0.0, 0.0],
            ..PinholeCamera::ideal(640, 480, 600.0, 602.0, 321.3, 238.7)
        },
        rgb: PinholeCamera {
            distortion: [-0.1, 0.02, 0.0, 0.0, 0.0],
            ..PinholeCamera::ideal(960, 720, 820.0, 818.0, 481.0, 362.5)
        },
        event_from_rgb: Isometry3::from_parts(
            Translation3::new(0.045, -0.004, 0.002),
            UnitQuaternion::from_euler_angles(0.009, -0.017, 0.005),
        ),
        world_from_event: Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 1.5),
            UnitQuaternion::from_euler_angles(-1.2, 0.1, 0.3),
        ),
    }
}

/// Facing the camera: the tag's x along the camera's x, its y up, its face towards the camera.
fn facing(x: f64, y: f64, z: f64, tilt: UnitQuaternion<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        tilt * UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
    )
}

fn write_gray_png(path: &std::path::Path, w: u32, h: u32, gray: &[u8]) {
    let file = std::fs::File::create(path).unwrap();
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    encoder
        .write_header()
        .unwrap()
        .write_image_data(gray)
        .unwrap();
}

/// A recording in `evsbox record`'s layout: the held tag at 10 poses for 0.5 s each, blinking
/// at 10 Hz; four printed tags on the wall 2 m ahead; RGB frames at ~7 Hz alternating between
/// the blink's phases. Returns the world tags' poses.
fn recording(dir: &std::path::Path, t: &Truth) -> Vec<WorldTag> {
    let rgb_from_event = t.event_from_rgb.inverse();
    let wall: Vec<(u32, Isometry3<f64>)> = WALL_TAGS
        .iter()
        .zip([(-0.6, -0.35), (0.55, -0.38), (-0.58, 0.33), (0.6, 0.36)])
        .map(|(&id, (x, y))| {
            (
                id,
                facing(x, y, 2.0, UnitQuaternion::from_euler_angles(0.0, 0.1, 0.0)),
            )
        })
        .collect();
    let (ew, eh) = (t.event.width as usize, t.event.height as usize);
    let mut events = Vec::new();
    let mut index = String::from("frame_id,device_timestamp_ns,event_t_us,exposure_us,file\n");
    std::fs::create_dir_all(dir.join("rgb")).unwrap();
    let mut noise = 0x2545_f491_4f6c_dd1du64;
    let mut frame_id = 0u64;
    let (event_rays, rgb_rays) = (Rays::new(t.event, 2), Rays::new(t.rgb, 2));
    for k in 0..10u64 {
        let a = k as f64 * 0.7;
        let z = 0.7 + 0.05 * k as f64;
        let held = facing(
            0.25 * z * a.cos(),
            0.18 * z * a.sin(),
            z,
            UnitQuaternion::from_euler_angles(0.5 * (a * 1.3).sin(), 0.5 * a.cos(), 0.3 * a),
        );
        let shown = |camera_from_event: &Isometry3<f64>, dark: bool, with_wall: bool| {
            let mut tags = vec![ShownTag {
                camera_from_tag: camera_from_event * held,
                cells: tag_cells(HELD_TAG).unwrap(),
                size_m: TAG_SIZE,
                dark,
            }];
            if with_wall {
                for (id, pose) in &wall {
                    tags.push(ShownTag {
                        camera_from_tag: camera_from_event * pose,
                        cells: tag_cells(*id).unwrap(),
                        size_m: TAG_SIZE,
                        dark: true,
                    });
                }
            }
            tags
        };
        // Event camera: a pixel fires when its log intensity changes by more than the
        // contrast threshold (0.25) between the blink's phases — the held tag's black cells,
        // and the pixels they partly cover; the wall's tags are still.
        let dark = tags_image(&event_rays, &shown(&Isometry3::identity(), true, false));
        let white = tags_image(&event_rays, &shown(&Isometry3::identity(), false, false));
        let blinking: Vec<usize> = (0..ew * eh)
            .filter(|&i| (white[i].max(1) as f64 / dark[i].max(1) as f64).ln() > 0.25)
            .collect();
        events.extend(evsbox_sim::views::blinking_events(
            &blinking,
            ew,
            eh,
            k * 500_000 + 40_000,
            8,
            50_000,
            &mut noise,
        ));
        // RGB frames: 3 per pose, the blink's white phase in the middle one.
        for j in 0..3u64 {
            let t_us = k * 500_000 + 100_000 + j * 150_000;
            let dark = j % 2 == 0;
            let image = tags_image(&rgb_rays, &shown(&rgb_from_event, dark, true));
            let file = format!("{frame_id:06}.png");
            write_gray_png(
                &dir.join("rgb").join(&file),
                t.rgb.width,
                t.rgb.height,
                &image,
            );
            index.push_str(&format!("{frame_id},{},{t_us},5000,{file}\n", t_us * 1000));
            frame_id += 1;
        }
    }
    std::fs::write(dir.join("rgb").join("frames.csv"), index).unwrap();
    events.sort_by_key(|e| e.t_us());
    evsbox_evt::raw_file::write_events(
        &dir.join("events.raw"),
        EventFormat::Evt3,
        ew as u16,
        eh as u16,
        &events,
    )
    .unwrap();
    wall.iter()
        .map(|(id, event_from_tag)| WorldTag {
            id: *id,
            world_from_tag: StoredPose::from_isometry(&(t.world_from_event * event_from_tag)),
        })
        .collect()
}

fn write_intrinsics(dir: &std::path::Path, t: &Truth) {
    std::fs::create_dir_all(dir).unwrap();
    for (file, camera) in [
        ("event_intrinsics.json", t.event),
        ("rgb_intrinsics.json", t.rgb),
    ] {
        let f = IntrinsicsFile {
            version: 1,
            camera,
            rms_px: 0.2,
            source: "test truth".into(),
        };
        std::fs::write(dir.join(file), serde_json::to_string(&f).unwrap()).unwrap();
    }
}

fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let d = a.inverse() * b;
    (
        (a.translation.vector - b.translation.vector).norm(),
        d.rotation.angle().to_degrees(),
    )
}

#[test]
fn a_blinking_tag_recording_gives_the_box_extrinsics_and_its_world_pose() {
    let t = truth();
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("recording");
    let started = std::time::Instant::now();
    let wall = recording(&rec, &t);
    eprintln!("recording made in {:?}", started.elapsed());
    let tags_file = dir.path().join("world_tags.json");
    std::fs::write(
        &tags_file,
        serde_json::to_string(&WorldTags {
            version: 1,
            tags: wall,
        })
        .unwrap(),
    )
    .unwrap();
    let cal = dir.path().join("calibration");

    // Without intrinsics: a clear error naming the command to run first.
    let e = extrinsics(&rec, TAG_SIZE, Some(&tags_file), 500, &cal, false).unwrap_err();
    assert!(
        format!("{e:#}").contains("evsbox calibrate event-intrinsics"),
        "{e:#}"
    );

    write_intrinsics(&cal, &t);
    let result = extrinsics(&rec, TAG_SIZE, Some(&tags_file), 500, &cal, false).unwrap();
    eprintln!("extrinsics: {result:?}");
    let got = result.event_from_rgb.to_isometry();
    let (dt, dr) = pose_error(&got, &t.event_from_rgb);
    eprintln!("event_from_rgb error: {:.2} mm, {dr:.3}°", dt * 1000.0);
    assert!(dt < 0.003 && dr < 0.2, "{dt} m, {dr}°: {result:?}");
    assert!(result.views_used >= 8, "{result:?}");
    assert!(result.rms_px < 0.5, "{result:?}");
    let world = result.world_from_event.unwrap().to_isometry();
    let (wt, wr) = pose_error(&world, &t.world_from_event);
    eprintln!("world_from_event error: {:.2} mm, {wr:.3}°", wt * 1000.0);
    assert!(wt < 0.01 && wr < 0.25, "{wt} m, {wr}°: {result:?}");
    let (sigma_m, sigma_deg) = result.registration_accuracy.unwrap();
    assert!(
        wt < 3.0 * sigma_m && wr < 3.0 * sigma_deg,
        "{wt} m {wr}° vs σ {sigma_m} m {sigma_deg}°"
    );
    assert_eq!(result.world_tags_seen, WALL_TAGS.to_vec());

    // The daemons' file: the same poses, versioned, with the residuals.
    let stored: ExtrinsicsFile =
        serde_json::from_str(&std::fs::read_to_string(cal.join("extrinsics.json")).unwrap())
            .unwrap();
    assert_eq!(stored.version, 1);
    assert!((stored.rms_px - result.rms_px).abs() < 1e-12);
    assert!(stored.registration_rms_px > 0.0);
    let composed = stored.world_from_event.to_isometry() * stored.event_from_rgb.to_isometry();
    let (ct, cr) = pose_error(&composed, &stored.world_from_rgb.to_isometry());
    assert!(ct < 1e-9 && cr < 1e-6);
    let yaml = std::fs::read_to_string(cal.join("extrinsics.yaml")).unwrap();
    assert!(
        yaml.starts_with("%YAML:1.0")
            && yaml.contains("\nR: !!opencv-matrix")
            && yaml.contains("\nT: !!opencv-matrix"),
        "{yaml}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cal.join("extrinsics.report.json")).unwrap())
            .unwrap();
    assert_eq!(report["views"].as_array().unwrap().len(), 10);

    // A better solve already there is kept.
    let mut better = stored.clone();
    better.rms_px = result.rms_px / 2.0;
    let better_text = serde_json::to_string(&better).unwrap();
    std::fs::write(cal.join("extrinsics.json"), &better_text).unwrap();
    let started = std::time::Instant::now();
    let again = extrinsics(&rec, TAG_SIZE, None, 500, &cal, false).unwrap();
    eprintln!("second solve: {:?}", started.elapsed());
    assert!(again.written.is_empty());
    assert_eq!(
        std::fs::read_to_string(cal.join("extrinsics.json")).unwrap(),
        better_text
    );
}
