//! Promise: `evsbox calibrate rgb-intrinsics` recovers a camera's intrinsics from rendered
//! photos of a chessboard within 0.5 % (fx, fy, cx, cy), names the photo without a board,
//! writes the versioned JSON the daemons read, OpenCV's YAML and a report, and does not replace
//! a better calibration without --force.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use evsbox_cli::calibrate::rgb_intrinsics;
use evsbox_sim::views::chessboard_image;
use evsbox_vision::calibration::IntrinsicsFile;
use evsbox_vision::camera::{LensModel, PinholeCamera};

/// fx, fy, cx, cy of a calibration each within 0.5 % of the camera's.
fn assert_within_half_a_percent(
    result: &evsbox_cli::calibrate::IntrinsicsResult,
    camera: &PinholeCamera,
) {
    for (name, got, want) in [
        ("fx", result.fx, camera.fx),
        ("fy", result.fy, camera.fy),
        ("cx", result.cx, camera.cx),
        ("cy", result.cy, camera.cy),
    ] {
        let err = (got - want).abs() / want;
        assert!(
            err < 0.005,
            "{name}: {got:.2} vs {want:.2} ({:.3} %): {result:?}",
            err * 100.0
        );
    }
}

fn truth() -> PinholeCamera {
    PinholeCamera {
        distortion: [-0.12, 0.03, 0.0005, -0.0003, 0.0],
        ..PinholeCamera::ideal(1280, 960, 1000.0, 1004.0, 643.5, 478.2)
    }
}

fn write_png(path: &std::path::Path, w: u32, h: u32, gray: &[u8]) {
    let file = std::fs::File::create(path).unwrap();
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().unwrap();
    writer.write_image_data(gray).unwrap();
}

/// 14 photos of a 9×6 board of 4 cm squares, tilted and spread over the image, and one of
/// the wall alone.
fn photos(dir: &std::path::Path) {
    photos_by(dir, &truth(), 0.9, (0.22, 0.16));
}

/// The photos of [`photos`] by `camera`, the board from `near` m away and off-axis by
/// `spread` (x, y) of its distance.
fn photos_by(dir: &std::path::Path, camera: &PinholeCamera, near: f64, spread: (f64, f64)) {
    let camera = *camera;
    let (cols, rows, square) = (9u32, 6u32, 0.04);
    let centre = Vector3::new(4.0 * square, 2.5 * square, 0.0);
    for k in 0..14 {
        let a = k as f64 * 0.9;
        let z = near + 0.04 * k as f64;
        let offset = Vector3::new(spread.0 * z * a.cos(), spread.1 * z * a.sin(), z);
        let tilt =
            UnitQuaternion::from_euler_angles(0.45 * (a * 1.3).sin(), 0.5 * a.cos(), 0.2 * a.sin());
        let camera_from_board = Isometry3::from_parts(Translation3::from(offset), tilt)
            * Isometry3::translation(-centre.x, -centre.y, 0.0);
        let gray = chessboard_image(&camera, cols, rows, square, &camera_from_board, 2);
        write_png(&dir.join(format!("view{k:02}.png")), 1280, 960, &gray);
    }
    let away = Isometry3::translation(5.0, 5.0, 1.0);
    let wall = chessboard_image(&camera, cols, rows, square, &away, 1);
    write_png(&dir.join("wall.png"), 1280, 960, &wall);
}

/// A wide-angle lens (about 130° across the diagonal) calibrated with `--model fisheye`.
#[test]
fn rendered_fisheye_photos_give_the_true_fisheye_intrinsics() {
    let camera = PinholeCamera {
        distortion: [0.03, -0.008, 0.001, 0.0, 0.0],
        model: LensModel::KannalaBrandt,
        ..PinholeCamera::ideal(1280, 960, 520.0, 521.0, 641.3, 478.6)
    };
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("photos");
    std::fs::create_dir_all(&images).unwrap();
    photos_by(&images, &camera, 0.45, (0.75, 0.55));
    let out = dir.path().join("calibration");
    let result = rgb_intrinsics(
        &images,
        "chessboard:9x6:0.04",
        LensModel::KannalaBrandt,
        &out,
        false,
    )
    .unwrap();
    eprintln!("fisheye photos: {result:?}");
    assert_within_half_a_percent(&result, &camera);
    assert_eq!(result.model, "fisheye");
    assert!(result.rms_px < 0.5, "RMS {}", result.rms_px);
    let stored: IntrinsicsFile =
        serde_json::from_str(&std::fs::read_to_string(out.join("rgb_intrinsics.json")).unwrap())
            .unwrap();
    assert_eq!(stored.camera.model, LensModel::KannalaBrandt);
    // The four terms trade off against each other; what matters is the lens they describe:
    // directions out to 55° off-axis, in the regions the photos covered, land within 1 px of
    // where the true lens puts them.
    for (x, y) in [
        (0.0, 0.0),
        (0.5, 0.3),
        (-1.0, 0.6),
        (1.2, -0.8),
        (-0.9, -0.9),
    ] {
        let p = nalgebra::Point3::new(x, y, 1.0);
        let (got, want) = (
            stored.camera.project(&p).unwrap(),
            camera.project(&p).unwrap(),
        );
        assert!((got - want).norm() < 1.0, "{x} {y}: {got} vs {want}");
    }
    let yaml = std::fs::read_to_string(out.join("rgb_intrinsics.yaml")).unwrap();
    assert!(
        yaml.contains("model: fisheye") && yaml.contains("   cols: 4\n"),
        "{yaml}"
    );
    // The fisheye calibration explains its own photos; verify uses the same model.
    let fresh = evsbox_cli::calibrate::verify(&images, "chessboard:9x6:0.04", &out).unwrap();
    assert_eq!(fresh.verdict, "ok", "{fresh:?}");
}

#[test]
fn rendered_chessboard_photos_give_the_true_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("photos");
    std::fs::create_dir_all(&images).unwrap();
    photos(&images);
    let out = dir.path().join("calibration");
    let result = rgb_intrinsics(
        &images,
        "chessboard:9x6:0.04",
        LensModel::BrownConrady,
        &out,
        false,
    )
    .unwrap();
    eprintln!("rendered photos: {result:?}");
    let t = truth();
    assert_within_half_a_percent(&result, &t);
    assert!(
        (result.dist[0] - t.distortion[0]).abs() < 0.02,
        "k1 {:?}",
        result.dist
    );
    assert!(result.rms_px < 0.5, "RMS {}", result.rms_px);
    assert_eq!(result.views_without_board, vec!["wall.png".to_string()]);
    assert!(result.views_used >= 12, "{result:?}");

    // The daemons' loader reads what was written; OpenCV's YAML and the report are there.
    let stored: IntrinsicsFile =
        serde_json::from_str(&std::fs::read_to_string(out.join("rgb_intrinsics.json")).unwrap())
            .unwrap();
    assert_eq!(stored.version, 1);
    assert_eq!(stored.camera.fx, result.fx);
    let yaml = std::fs::read_to_string(out.join("rgb_intrinsics.yaml")).unwrap();
    assert!(yaml.starts_with("%YAML:1.0") && yaml.contains("camera_matrix: !!opencv-matrix"));
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("rgb_intrinsics.report.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(report["views"].as_array().unwrap().len(), 15);

    // A worse calibration (fewer, one-sided views) does not replace it without --force.
    let few = dir.path().join("few");
    std::fs::create_dir_all(&few).unwrap();
    for k in [0, 7, 1, 8, 2, 9] {
        let name = format!("view{k:02}.png");
        std::fs::copy(images.join(&name), few.join(&name)).unwrap();
    }
    let mut worse = IntrinsicsFile {
        rms_px: result.rms_px * 0.5,
        ..stored.clone()
    };
    worse.source = "a better one".into();
    std::fs::write(
        out.join("rgb_intrinsics.json"),
        serde_json::to_string(&worse).unwrap(),
    )
    .unwrap();
    let kept = rgb_intrinsics(
        &few,
        "chessboard:9x6:0.04",
        LensModel::BrownConrady,
        &out,
        false,
    )
    .unwrap();
    assert!(kept.written.is_empty());
    let still: IntrinsicsFile =
        serde_json::from_str(&std::fs::read_to_string(out.join("rgb_intrinsics.json")).unwrap())
            .unwrap();
    assert_eq!(still.source, "a better one");
    let forced = rgb_intrinsics(
        &few,
        "chessboard:9x6:0.04",
        LensModel::BrownConrady,
        &out,
        true,
    )
    .unwrap();
    assert_eq!(forced.written.len(), 3);

    // Verify: the same camera's fresh photos fit; another camera's (a refocused lens) do not.
    let fresh = evsbox_cli::calibrate::verify(&images, "chessboard:9x6:0.04", &out).unwrap();
    assert_eq!(fresh.verdict, "ok", "{fresh:?}");
    let refocused = dir.path().join("refocused");
    std::fs::create_dir_all(&refocused).unwrap();
    let other = PinholeCamera {
        cx: 668.0,
        distortion: [-0.25, 0.05, 0.0, 0.0, 0.0],
        ..truth()
    };
    for k in 0..3 {
        let pose = Isometry3::from_parts(
            Translation3::new(0.12 * k as f64 - 0.12, 0.08, 0.9),
            UnitQuaternion::from_euler_angles(0.3, 0.2 * k as f64 - 0.2, 0.0),
        ) * Isometry3::translation(-0.16, -0.1, 0.0);
        let gray = chessboard_image(&other, 9, 6, 0.04, &pose, 2);
        write_png(&refocused.join(format!("r{k}.png")), 1280, 960, &gray);
    }
    let moved = evsbox_cli::calibrate::verify(&refocused, "chessboard:9x6:0.04", &out).unwrap();
    assert_eq!(moved.verdict, "recalibrate", "{moved:?}");
    assert!(
        moved.reason.contains("evsbox calibrate rgb-intrinsics"),
        "{}",
        moved.reason
    );

    // Bad input says what to do.
    let e = rgb_intrinsics(
        &images,
        "chessboard:9x6",
        LensModel::BrownConrady,
        &out,
        false,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("chessboard:COLSxROWS:SQUARE_M"), "{e}");
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = rgb_intrinsics(
        &empty,
        "chessboard:9x6:0.04",
        LensModel::BrownConrady,
        &out,
        false,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no PNG or JPEG"), "{e}");
}

/// OpenCV's sample chessboard photos (left01..14.jpg, 9×6), unpacked by
/// deploy/test-prereqs.sh from the Debian package opencv-doc.
fn workspace() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

#[test]
fn real_photos_agree_with_opencvs_own_calibration() {
    let root = workspace();
    let samples = root.join(".evsbox/opencv-samples");
    let python = root.join(".evsbox/pyenv/bin/python");
    assert!(
        samples.join("left14.jpg").is_file() && python.is_file(),
        "run `bash deploy/test-prereqs.sh` (make test does): it unpacks OpenCV's chessboard photos and installs opencv-python"
    );
    let dir = tempfile::tempdir().unwrap();
    let ours = rgb_intrinsics(
        &samples,
        "chessboard:9x6:0.025",
        LensModel::BrownConrady,
        dir.path(),
        false,
    )
    .unwrap();
    // OpenCV's recipe on the photos we kept (ours rejects views that disagree with the rest).
    let output = std::process::Command::new(&python)
        .arg(root.join("tests/calibration/opencv_reference.py"))
        .arg(&samples)
        .args(["9", "6"])
        .args(&ours.views_rejected)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let reference: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(reference["views"].as_u64(), Some(ours.views_used as u64));
    eprintln!("real photos: ours {ours:?}, OpenCV's {reference}");
    for (name, got) in [
        ("fx", ours.fx),
        ("fy", ours.fy),
        ("cx", ours.cx),
        ("cy", ours.cy),
    ] {
        let want = reference[name].as_f64().unwrap();
        let err = (got - want).abs() / want;
        assert!(
            err < 0.005,
            "{name}: ours {got:.2}, OpenCV's {want:.2} ({:.2} %); ours used {} views, rejected {:?}",
            err * 100.0,
            ours.views_used,
            ours.views_rejected
        );
    }
    assert!(ours.rms_px < 0.6, "RMS {}", ours.rms_px);
}

/// A RAW recording of the blinking pattern held at 16 poses for 0.5 s each in front of an
/// event camera with known intrinsics: at every blink the black squares' pixels fire (ON when
/// they turn white, OFF back), plus background noise.
fn blinking_recording(path: &std::path::Path, camera: &PinholeCamera) {
    use evsbox_evt::codec::EventFormat;
    let (cols, rows, square) = (9u32, 6u32, 0.03);
    let centre = Vector3::new(4.0 * square, 2.5 * square, 0.0);
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut noise = 0x9e37_79b9_7f4a_7c15u64;
    let mut events = Vec::new();
    for k in 0..16u64 {
        let a = k as f64 * 1.1;
        let z = 0.7 + 0.025 * k as f64;
        let offset = Vector3::new(0.27 * z * a.cos(), 0.2 * z * a.sin(), z);
        let tilt =
            UnitQuaternion::from_euler_angles(0.4 * (a * 1.3).sin(), 0.45 * a.cos(), 0.1 * a.sin());
        let pose = Isometry3::from_parts(Translation3::from(offset), tilt)
            * Isometry3::translation(-centre.x, -centre.y, 0.0);
        let gray = chessboard_image(camera, cols, rows, square, &pose, 2);
        let blinking: Vec<usize> = (0..w * h).filter(|&i| gray[i] < 128).collect();
        events.extend(evsbox_sim::views::blinking_events(
            &blinking,
            w,
            h,
            k * 500_000 + 40_000,
            8,
            50_000,
            &mut noise,
        ));
    }
    events.sort_by_key(|e| e.t_us());
    evsbox_evt::raw_file::write_events(path, EventFormat::Evt3, w as u16, h as u16, &events)
        .unwrap();
}

#[test]
fn a_blinking_pattern_recording_gives_the_event_cameras_intrinsics() {
    let camera = PinholeCamera {
        distortion: [-0.05, 0.01, 0.0, 0.0, 0.0],
        ..PinholeCamera::ideal(640, 480, 600.0, 602.0, 321.3, 238.7)
    };
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("pattern.raw");
    blinking_recording(&raw, &camera);
    let out = dir.path().join("calibration");
    let result =
        evsbox_cli::calibrate::event_intrinsics(&raw, "chessboard:9x6:0.03", 500, &out, false)
            .unwrap();
    eprintln!("blinking pattern: {result:?}");
    assert_within_half_a_percent(&result, &camera);
    assert!(result.views_used >= 12, "{result:?}");
    let stored: IntrinsicsFile =
        serde_json::from_str(&std::fs::read_to_string(out.join("event_intrinsics.json")).unwrap())
            .unwrap();
    assert_eq!((stored.camera.width, stored.camera.height), (640, 480));

    // verify --raw: the recording fits the calibration made from it; one through a lens
    // whose focal length moved 4 % does not.
    let fresh =
        evsbox_cli::calibrate::verify_event(&raw, "chessboard:9x6:0.03", 500, &out).unwrap();
    assert_eq!(fresh.verdict, "ok", "{fresh:?}");
    let moved = dir.path().join("moved.raw");
    blinking_recording(
        &moved,
        &PinholeCamera {
            fx: camera.fx * 1.04,
            fy: camera.fy * 1.04,
            ..camera
        },
    );
    let stale =
        evsbox_cli::calibrate::verify_event(&moved, "chessboard:9x6:0.03", 500, &out).unwrap();
    assert_eq!(stale.verdict, "recalibrate", "{stale:?}");
    assert!(
        stale.reason.contains("evsbox calibrate event-intrinsics"),
        "{}",
        stale.reason
    );

    // The pattern page for the screen blinks the black squares of the same board.
    let board = evsbox_vision::chessboard::Board::parse("chessboard:9x6:0.03").unwrap();
    let page = evsbox_cli::calibrate::pattern_page(&board, 10.0).unwrap();
    assert!(
        page.contains("const SX = 10, SY = 7, HALF_PERIOD_MS = 50;"),
        "{page}"
    );
}

/// A ChArUco board (10×7 squares, 5×5 markers) in 14 photos, several of them with the board
/// running off the image: those are used in part (a chessboard there would be lost), and the
/// camera still comes out within 0.5 %.
#[test]
fn charuco_photos_with_the_board_cut_off_give_the_true_intrinsics() {
    use evsbox_vision::chessboard::{find_corners, Board};
    use evsbox_vision::features::GrayImage;
    let board_text = "charuco:10x7:0.04:0.03:5x5_1000";
    let board = Board::parse(board_text).unwrap();
    let camera = truth();
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("photos");
    std::fs::create_dir_all(&images).unwrap();
    let centre = Vector3::new(4.0 * 0.04, 2.5 * 0.04, 0.0);
    let mut partial = 0;
    let mut offsets = Vec::new();
    for k in 0..14 {
        let a = k as f64 * 0.9;
        let z = 0.8 + 0.04 * k as f64;
        // Every third view far off-axis: the board hangs over the image's edge.
        let spread = if k % 3 == 0 { 0.5 } else { 0.22 };
        let offset = Vector3::new(spread * z * a.cos(), 0.7 * spread * z * a.sin(), z);
        let tilt =
            UnitQuaternion::from_euler_angles(0.45 * (a * 1.3).sin(), 0.5 * a.cos(), 0.2 * a.sin());
        let camera_from_board = Isometry3::from_parts(Translation3::from(offset), tilt)
            * Isometry3::translation(-centre.x, -centre.y, 0.0);
        let gray =
            evsbox_sim::views::charuco_image(&camera, &board, &camera_from_board, 3).unwrap();
        let corners = find_corners(&GrayImage::new(1280, 960, &gray).unwrap(), &board).unwrap();
        if let Some(c) = &corners {
            // The corners found sit on their ids' board points, unbiased: OpenCV 4.6 alone
            // puts them +0.5 px off in x and y.
            let object = board.object_points();
            for (&id, p) in c.ids.iter().zip(&c.points) {
                let o = object[id];
                let truth = camera
                    .project(&(camera_from_board * nalgebra::Point3::new(o[0], o[1], o[2])))
                    .unwrap();
                offsets.push(p - truth);
            }
            partial += usize::from(c.ids.len() < 54);
        }
        write_png(&images.join(format!("view{k:02}.png")), 1280, 960, &gray);
    }
    assert!(partial >= 3, "only {partial} views with part of the board");
    let within = |limit: f64| offsets.iter().filter(|d| d.norm() < limit).count();
    let bias = offsets.iter().sum::<nalgebra::Vector2<f64>>() / offsets.len() as f64;
    eprintln!(
        "{} corners, {} within 0.5 px, {} within 1 px, mean offset {bias:?}",
        offsets.len(),
        within(0.5),
        within(1.0)
    );
    assert!(bias.norm() < 0.1, "corners biased by {bias:?}");
    assert!(within(1.0) * 100 >= 98 * offsets.len());
    let out = dir.path().join("calibration");
    let result = rgb_intrinsics(&images, board_text, LensModel::BrownConrady, &out, false).unwrap();
    eprintln!("charuco photos ({partial} partial): {result:?}");
    assert_within_half_a_percent(&result, &camera);
    assert!(result.views_used >= 12, "{result:?}");
    let fresh = evsbox_cli::calibrate::verify(&images, board_text, &out).unwrap();
    assert_eq!(fresh.verdict, "ok", "{fresh:?}");

    // The blinking page shows this very board: its embedded PNG is OpenCV's face of it.
    use base64::Engine as _;
    let page = evsbox_cli::calibrate::pattern_page(&board, 5.0).unwrap();
    let data = page
        .split("data:image/png;base64,")
        .nth(1)
        .and_then(|rest| rest.split('"').next())
        .unwrap();
    let png_bytes = base64::engine::general_purpose::STANDARD
        .decode(data)
        .unwrap();
    let mut reader = png::Decoder::new(std::io::Cursor::new(png_bytes))
        .read_info()
        .unwrap();
    let mut shown = vec![0; reader.output_buffer_size().unwrap()];
    reader.next_frame(&mut shown).unwrap();
    let (w, h, face) = board.charuco_face(60).unwrap().unwrap();
    assert_eq!((w, h), (600, 420));
    assert_eq!(shown, face);
    assert!(page.contains("}, 100);"), "half period of 5 Hz");
}
