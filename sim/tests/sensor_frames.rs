//! Promise (issue #21 item 4): `--sensor-frames` renders the box's RGB frame nearest each query
//! a second time at the sensor's 2048×1536, into `rgb-sensor/`, showing the same view as the
//! cheap frame; everything else of the dataset stays byte for byte what it was without it.

use std::path::Path;

use evsbox_dataset::frames::{read_index, read_png};
use evsbox_dataset::layout::{read_poses, SessionManifest};
use evsbox_sim::dataset::{generate, parse_sessions, SimOptions};
use evsbox_sim::venue::ScenePreset;
use evsbox_vision::view_warp::shrink;

fn options(out: &Path, sensor_frames: bool) -> SimOptions {
    SimOptions {
        duration_s: Some(1.4),
        reference_images: Some(2),
        holder: true,
        sensor_frames,
        ..SimOptions::new(
            ScenePreset::Office,
            parse_sessions("week1").unwrap(),
            out.to_path_buf(),
            21,
        )
    }
}

fn manifest(path: &Path) -> SessionManifest {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn gray(path: &Path) -> (usize, usize, Vec<u8>) {
    let (w, h, _, pixels) = read_png(path).unwrap();
    let gray = pixels
        .chunks_exact(3)
        .map(|p| ((p[0] as u32 + p[1] as u32 + p[2] as u32) / 3) as u8)
        .collect();
    (w as usize, h as usize, gray)
}

#[test]
fn the_frames_nearest_the_queries_are_rendered_again_at_the_sensors_resolution() {
    let tmp = tempfile::tempdir().unwrap();
    let (plain, sensor) = (tmp.path().join("plain"), tmp.path().join("sensor"));
    generate(&options(&plain, false), &mut |_, _, _| {}).unwrap();
    generate(&options(&sensor, true), &mut |_, _, _| {}).unwrap();
    let session = sensor.join("sessions/week1");
    let with = manifest(&session.join("session.json"));
    assert_eq!(with.rgb_sensor.as_deref(), Some("rgb-sensor"));
    let without = manifest(&plain.join("sessions/week1/session.json"));
    assert_eq!(without.rgb_sensor, None);

    // One sensor frame per query: the cheap frame whose mid-exposure is nearest its time.
    let frames = read_index(&session.join("rgb/frames.csv")).unwrap();
    let sensor_frames = read_index(&session.join("rgb-sensor/frames.csv")).unwrap();
    let queries = read_poses(&session.join("phone/queries.csv")).unwrap();
    assert_eq!(queries.len(), 3);
    let mut expected: Vec<u64> = queries
        .iter()
        .map(|q| {
            let t = q.timestamp_us.unwrap();
            frames
                .iter()
                .min_by_key(|f| (f.event_t_us.unwrap() + u64::from(f.exposure_us) / 2).abs_diff(t))
                .unwrap()
                .frame_id
        })
        .collect();
    expected.dedup();
    let got: Vec<u64> = sensor_frames.iter().map(|f| f.frame_id).collect();
    assert_eq!(got, expected);

    for row in &sensor_frames {
        let cheap = frames.iter().find(|f| f.frame_id == row.frame_id).unwrap();
        assert_eq!(row.event_t_us, cheap.event_t_us);
        let (sw, sh, big) = gray(&session.join("rgb-sensor").join(&row.file));
        assert_eq!((sw, sh), (2048, 1536));
        let (w, h, small) = gray(&session.join("rgb").join(&cheap.file));
        assert_eq!((w, h), (320, 240));
        // The same view: 32 sensor pixels are 5 cheap ones, so both shrink to 64 × 48 block
        // means of the same areas of the scene (render noise and edges differ a little).
        let (a, aw, ah) = shrink(&big, sw, sh, 32);
        let (b, bw, bh) = shrink(&small, w, h, 5);
        assert_eq!((aw, ah), (bw, bh));
        let mean_diff = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (*x as f64 - *y as f64).abs())
            .sum::<f64>()
            / a.len() as f64;
        assert!(mean_diff < 4.0, "frame {}: {mean_diff:.2}", row.frame_id);
    }

    // Nothing else moved: the cheap frames, events, phone images and truth are the same bytes.
    for rel in [
        "sessions/week1/events.raw",
        "sessions/week1/rgb/frames.csv",
        "sessions/week1/phone/queries.csv",
        "sessions/week1/gt/objects.csv",
    ] {
        assert!(
            std::fs::read(plain.join(rel)).unwrap() == std::fs::read(sensor.join(rel)).unwrap(),
            "{rel} differs"
        );
    }
    for row in &frames {
        let rel = format!("sessions/week1/rgb/{}", row.file);
        assert!(
            std::fs::read(plain.join(&rel)).unwrap() == std::fs::read(sensor.join(&rel)).unwrap(),
            "{rel} differs"
        );
    }
}
