//! Promise: `evsbox sim` writes sessions whose RAW file decodes, with the independent `evt3`
//! decoder from PyPI, into exactly one rising/falling trigger pair per RGB frame at the times
//! in frames.csv and into CD events that lie on the people the ground truth says are moving
//! (everything else is the configured background noise); and its ground-truth poses reproject
//! the venue's surveyed chessboard corners onto the rendered phone and reference images
//! within a pixel, measured by OpenCV's corner detector.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use evsbox_dataset::layout::{read_manifest, read_poses, ColmapCamera, SessionManifest};
use evsbox_e2e::{bin, python, text};
use evsbox_vision::camera::PinholeCamera;
use nalgebra::Point3;
use opencv::core::{Point2f, Size, TermCriteria, Vector};

fn generate(out: &Path) -> serde_json::Value {
    let output = Command::new(bin("evsbox"))
        .args(["sim", "--scene", "office", "--sessions", "week1,week2"])
        .args([
            "--duration",
            "1.5",
            "--reference-images",
            "6",
            "--seed",
            "5",
            "--json",
        ])
        .arg("--out")
        .arg(out)
        .output()
        .expect("run evsbox sim");
    assert!(
        output.status.success(),
        "evsbox sim failed: {}",
        text(&output)
    );
    serde_json::from_slice(&output.stdout).expect("JSON summary")
}

fn read_i64_table(path: &Path, columns: usize) -> Vec<Vec<i64>> {
    let bytes = std::fs::read(path).expect("decoded table");
    bytes
        .chunks_exact(8 * columns)
        .map(|row| {
            row.chunks_exact(8)
                .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")))
                .collect()
        })
        .collect()
}

fn decode_independently(raw: &Path, out: &Path) -> (Vec<Vec<i64>>, Vec<Vec<i64>>) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("independent/decode_evt3.py");
    let output = Command::new(python())
        .arg(script)
        .arg(raw)
        .arg(out)
        .output()
        .expect("run the independent decoder");
    assert!(output.status.success(), "decoder failed: {}", text(&output));
    (
        read_i64_table(&out.join("cd.i64"), 4),
        read_i64_table(&out.join("triggers.i64"), 3),
    )
}

struct FrameRow {
    event_t_us: i64,
    exposure_us: i64,
}

fn frames(dir: &Path) -> Vec<FrameRow> {
    let text = std::fs::read_to_string(dir.join("rgb/frames.csv")).expect("frames.csv");
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            FrameRow {
                event_t_us: f[2].parse().expect("event_t_us"),
                exposure_us: f[3].parse().expect("exposure_us"),
            }
        })
        .collect()
}

/// Event-camera boxes of the people per frame: frame id → (x0, y0, x1, y1, pixels).
fn person_boxes(dir: &Path) -> HashMap<i64, Vec<[i64; 5]>> {
    let text = std::fs::read_to_string(dir.join("gt/objects.csv")).expect("objects.csv");
    let mut out: HashMap<i64, Vec<[i64; 5]>> = HashMap::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f[20] == "0" {
            continue;
        }
        let n = |i: usize| f[i].parse::<i64>().expect("integer");
        out.entry(n(0))
            .or_default()
            .push([n(16), n(17), n(18), n(19), n(20)]);
    }
    out
}

fn check_events(dataset: &Path, name: &str, scratch: &Path) {
    let dir = dataset.join("sessions").join(name);
    let manifest: SessionManifest =
        serde_json::from_str(&std::fs::read_to_string(dir.join("session.json")).unwrap()).unwrap();
    let (cd, triggers) = decode_independently(&dir.join("events.raw"), &scratch.join(name));
    assert_eq!(cd.len() as u64, manifest.cd_events, "{name}: CD count");

    // Exactly one trigger pair per RGB frame, at the indexed exposure.
    let frames = frames(&dir);
    assert_eq!(frames.len() as u64, manifest.rgb_frames);
    assert_eq!(triggers.len(), 2 * frames.len(), "{name}: trigger edges");
    for (k, frame) in frames.iter().enumerate() {
        let (rise, fall) = (&triggers[2 * k], &triggers[2 * k + 1]);
        assert_eq!(
            (rise[1], rise[2]),
            (0, 1),
            "{name}: edge {} is a rising edge on channel 0",
            2 * k
        );
        assert_eq!(fall[2], 0, "{name}: edge {} is falling", 2 * k + 1);
        assert_eq!(
            rise[0], frame.event_t_us,
            "{name}: frame {k} rising edge time"
        );
        assert_eq!(
            fall[0] - rise[0],
            frame.exposure_us,
            "{name}: frame {k} pulse length"
        );
    }

    // Events lie on the moving people (dilated by the motion of half a frame), except noise.
    let boxes = person_boxes(&dir);
    let margin = 4;
    let frame_of = |t: i64| -> i64 {
        let k = (t - 10_000 + 16_667).div_euclid(33_333);
        k.clamp(0, frames.len() as i64 - 1)
    };
    let mut inside = 0usize;
    let mut per_box: HashMap<(i64, usize), usize> = HashMap::new();
    for e in &cd {
        let (t, x, y) = (e[0], e[1], e[2]);
        assert!(
            (0..320).contains(&x) && (0..180).contains(&y),
            "{name}: event at ({x}, {y})"
        );
        let k = frame_of(t);
        if let Some(list) = boxes.get(&k) {
            let mut on_someone = false;
            for (i, b) in list.iter().enumerate() {
                if x >= b[0] - margin
                    && x <= b[2] + margin
                    && y >= b[1] - margin
                    && y <= b[3] + margin
                {
                    on_someone = true;
                    *per_box.entry((k, i)).or_default() += 1;
                }
            }
            inside += on_someone as usize;
        }
    }
    let outside = cd.len() - inside;
    let noise = manifest.event_noise_rate_hz.expect("noise rate")
        * 320.0
        * 180.0
        * manifest.duration_us as f64
        * 1e-6;
    assert!(
        (outside as f64) < 1.3 * noise + 0.03 * cd.len() as f64,
        "{name}: {outside} of {} events off the moving people; background noise explains {noise:.0}",
        cd.len()
    );
    let mut visible = 0;
    for (k, list) in &boxes {
        for (i, b) in list.iter().enumerate() {
            if b[4] >= 150 && *k > 0 {
                visible += 1;
                let n = per_box.get(&(*k, i)).copied().unwrap_or(0);
                assert!(
                    n >= 5,
                    "{name}: frame {k}, person box {b:?} has only {n} events"
                );
            }
        }
    }
    assert!(
        visible > 20,
        "{name}: only {visible} well-visible person boxes"
    );
}

fn camera_of(path: &Path) -> PinholeCamera {
    let c: ColmapCamera = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert_eq!(c.model, "OPENCV");
    let p = &c.params;
    PinholeCamera {
        distortion: [p[4], p[5], p[6], p[7], 0.0],
        ..PinholeCamera::ideal(c.width, c.height, p[0], p[1], p[2], p[3])
    }
}

/// Detected minus projected chessboard corners.
struct Reprojection {
    /// Largest distance, px.
    worst: f64,
    /// Mean offset (a convention error such as a half-pixel shift shows here), px.
    mean: (f64, f64),
}

/// Compares OpenCV's corners with the projected ground truth; None when OpenCV finds no board.
fn reprojection_error(
    image: &Path,
    camera: &PinholeCamera,
    pose: &nalgebra::Isometry3<f64>,
    corners: &[Point3<f64>],
) -> Option<Reprojection> {
    let gray =
        opencv::imgcodecs::imread(image.to_str().unwrap(), opencv::imgcodecs::IMREAD_GRAYSCALE)
            .unwrap();
    let mut found: Vector<Point2f> = Vector::new();
    let ok = opencv::calib3d::find_chessboard_corners(
        &gray,
        Size::new(7, 5),
        &mut found,
        opencv::calib3d::CALIB_CB_ADAPTIVE_THRESH | opencv::calib3d::CALIB_CB_NORMALIZE_IMAGE,
    )
    .unwrap();
    if !ok {
        return None;
    }
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT | opencv::core::TermCriteria_EPS,
        50,
        1e-3,
    )
    .unwrap();
    opencv::imgproc::corner_sub_pix(
        &gray,
        &mut found,
        Size::new(5, 5),
        Size::new(-1, -1),
        criteria,
    )
    .unwrap();
    let camera_from_world = pose.inverse();
    let projected: Vec<(f64, f64)> = corners
        .iter()
        .map(|p| {
            let uv = camera
                .project(&(camera_from_world * p))
                .expect("corner in front");
            (uv.x, uv.y)
        })
        .collect();
    let detected: Vec<(f64, f64)> = found.iter().map(|p| (p.x as f64, p.y as f64)).collect();
    // A board of even squares looks the same turned by 180°: OpenCV may start at either end.
    let distance =
        |d: &(f64, f64), p: &(f64, f64)| ((d.0 - p.0).powi(2) + (d.1 - p.1).powi(2)).sqrt();
    let forward: f64 = detected
        .iter()
        .zip(&projected)
        .map(|(d, p)| distance(d, p))
        .sum();
    let reverse: f64 = detected
        .iter()
        .rev()
        .zip(&projected)
        .map(|(d, p)| distance(d, p))
        .sum();
    type Pair<'a> = (&'a (f64, f64), &'a (f64, f64));
    let pairs: Vec<Pair> = if forward <= reverse {
        detected.iter().zip(&projected).collect()
    } else {
        detected.iter().rev().zip(&projected).collect()
    };
    let worst = pairs
        .iter()
        .map(|(d, p)| distance(d, p))
        .fold(0.0, f64::max);
    let n = pairs.len() as f64;
    let mean = pairs.iter().fold((0.0, 0.0), |a, (d, p)| {
        (a.0 + (d.0 - p.0) / n, a.1 + (d.1 - p.1) / n)
    });
    Some(Reprojection { worst, mean })
}

#[test]
fn synthetic_sessions_decode_independently_and_ground_truth_reprojects() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("office");
    let summary = generate(&dataset);
    assert_eq!(summary["sessions"].as_array().map(Vec::len), Some(2));
    let manifest = read_manifest(&dataset).expect("dataset.json");
    assert_eq!(manifest.sessions[1].lighting, "night");

    for session in &manifest.sessions {
        check_events(&dataset, &session.name, dir.path());
    }

    let venue: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dataset.join("venue.json")).unwrap())
            .unwrap();
    let corners: Vec<Point3<f64>> = venue["poster"]["corners"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            Point3::new(
                c[0].as_f64().unwrap(),
                c[1].as_f64().unwrap(),
                c[2].as_f64().unwrap(),
            )
        })
        .collect();
    let mut checked: Vec<(PathBuf, Reprojection)> = Vec::new();
    let mut sets = vec![dataset.join("reference")];
    sets.extend(
        manifest
            .sessions
            .iter()
            .map(|s| dataset.join(&s.dir).join("phone")),
    );
    for set in &sets {
        let camera = camera_of(&set.join("camera.json"));
        let table = read_poses(&set.join(if set.ends_with("reference") {
            "poses.csv"
        } else {
            "queries.csv"
        }))
        .unwrap();
        let mut found_here = 0;
        for image in &table {
            let path = set.join(&image.name);
            if let Some(error) =
                reprojection_error(&path, &camera, &image.world_from_camera, &corners)
            {
                found_here += 1;
                checked.push((path, error));
            }
        }
        assert!(
            found_here >= 1,
            "{}: no image shows the chessboard",
            set.display()
        );
    }
    for (path, error) in &checked {
        assert!(
            error.worst < 1.0,
            "{}: ground truth reprojects {:.3} px from the detected corners",
            path.display(),
            error.worst
        );
        assert!(
            error.mean.0.abs() < 0.15 && error.mean.1.abs() < 0.15,
            "{}: detected corners are offset by {:?} px on average",
            path.display(),
            error.mean
        );
    }
    eprintln!(
        "chessboard reprojection: {} images, worst {:.3} px",
        checked.len(),
        checked.iter().map(|c| c.1.worst).fold(0.0, f64::max)
    );
}
