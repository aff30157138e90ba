//! Promise: the tracker's and the depth stage's ONNX backends feed a model exactly the tensors
//! of their contracts (docs/models.md) and use its outputs as specified. The models are built
//! by `tests/models/contract_models.py` and compute known functions: the tracker model boxes
//! the event centroid with half the event spread, the depth model counts its calls in its
//! recurrent state. A model that breaks the contract is refused with the reason.

use std::path::{Path, PathBuf};
use std::process::Command;

use evsbox_depth::recurrent::{RecurrentDepth, RecurrentError};
use evsbox_e2e::python;
use evsbox_schemas::capture_to_preprocess::PixelFormat;
use evsbox_schemas::preprocess_to_tracker::{ElementType, FramePairHeader, PlaneKind};
use evsbox_tracker::classical::ClassicalTracker;
use evsbox_tracker::detect::DetectorConfig;
use evsbox_tracker::onnx::{OnnxTracker, OnnxTrackerError};
use evsbox_tracker::rgb_confirm::BoxMapping;
use evsbox_tracker::tracking::TrackingConfig;

fn contract_model(kind: &str, dir: &Path) -> PathBuf {
    let out = dir.join(format!("{kind}.onnx"));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/contract_models.py");
    let status = Command::new(python())
        .arg(script)
        .arg(kind)
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success(), "contract_models.py {kind} failed");
    out
}

/// A 160×90 event image with a uniform 16×40 blob at `x`, and a gray RGB frame.
fn pair(frame: u64, x: usize) -> (FramePairHeader, Vec<u8>) {
    let (w, h) = (160u32, 90u32);
    let counts: Vec<u8> = (0..w * h)
        .flat_map(|i| {
            let (xx, yy) = ((i % w) as usize, (i / w) as usize);
            let inside = (x..x + 16).contains(&xx) && (25..65).contains(&yy);
            (inside as u16 * 3).to_le_bytes()
        })
        .collect();
    let mut header = FramePairHeader::zeroed();
    header.frame_id = frame;
    header.window_end_us = frame * 33_333;
    let mut payload = Vec::new();
    let rgb = vec![90u8; (w * h * 3) as usize];
    let rgb8 = PixelFormat::Rgb8 as u32;
    assert!(header.push_plane(
        &mut payload,
        PlaneKind::Rgb,
        ElementType::U8,
        3,
        rgb8,
        w,
        h,
        &rgb
    ));
    assert!(header.push_plane(
        &mut payload,
        PlaneKind::EventCount,
        ElementType::U16,
        1,
        0,
        w,
        h,
        &counts
    ));
    (header, payload)
}

#[test]
fn the_learned_tracker_decides_the_boxes_of_confirmed_tracks() {
    let dir = tempfile::tempdir().unwrap();
    let model = contract_model("tracker", dir.path());
    let learned = OnnxTracker::open(&model, 1, BoxMapping::SameView).unwrap();
    assert_eq!(learned.sides(), (32, 64));
    let mut tracker = ClassicalTracker::new(DetectorConfig::default(), TrackingConfig::default())
        .with_learned_tracker(learned);
    let mut last = None;
    for k in 0..8u64 {
        let x = 30 + 3 * k as usize;
        let (h, p) = pair(k, x);
        let tracks = tracker.process(&h, &p).unwrap();
        assert!(
            tracker.learned_errors.is_empty(),
            "{:?}",
            tracker.learned_errors
        );
        if k >= 2 {
            assert_eq!(tracks.count, 1, "frame {k}");
            assert_eq!(tracks.backend, 2, "the learned backend ran");
            let [bx, by, bw, bh] = tracks.tracks[0].bbox;
            // The model's answer: the blob's centre, half its spread (16×40 → ≈ 8×20).
            let (cx, cy) = (x as f32 + 8.0, 45.0);
            assert!(
                (bx + bw / 2.0 - cx).abs() < 0.75,
                "frame {k}: {:?}",
                tracks.tracks[0]
            );
            assert!(
                (by + bh / 2.0 - cy).abs() < 0.75,
                "frame {k}: {:?}",
                tracks.tracks[0]
            );
            assert!(
                (bw - 8.0).abs() < 1.0 && (bh - 20.0).abs() < 1.5,
                "{bw}×{bh}"
            );
            assert!(tracks.tracks[0].score > 0.9);
            last = Some(tracks.tracks[0].id);
        }
    }
    assert!(last.is_some());
    // The depth model is not a tracker.
    let depth_model = contract_model("depth", dir.path());
    let err = OnnxTracker::open(&depth_model, 1, BoxMapping::SameView)
        .err()
        .expect("refused");
    assert!(matches!(err, OnnxTrackerError::Contract { .. }), "{err}");
    assert!(err.to_string().contains("docs/models.md"), "{err}");
    let missing = OnnxTracker::open(&dir.path().join("none.onnx"), 1, BoxMapping::SameView)
        .err()
        .expect("refused");
    assert!(missing.to_string().contains("no model at"), "{missing}");
}

#[test]
fn the_depth_network_keeps_its_state_and_resets_it_on_gaps() {
    let dir = tempfile::tempdir().unwrap();
    let model = contract_model("depth", dir.path());
    let mut network = RecurrentDepth::open(&model, 1, 200_000).unwrap();
    assert_eq!(network.size(), (64, 48));
    let (events, rgb) = (vec![0.5f32; 64 * 48], vec![0.2f32; 64 * 48 * 3]);
    let bbox = [40.0, 30.0, 20.0, 40.0]; // in a 320×240 event image
    for (k, expected) in [(0u64, 2.0), (1, 3.0), (2, 4.0)] {
        network.step(k * 33_333, &events, &rgb).unwrap();
        let d = network.box_depth(bbox, (320, 240)).unwrap();
        assert!((d.depth_m - expected).abs() < 1e-5, "call {k}: {d:?}");
        assert!(
            (d.sigma_m - 0.1 * expected).abs() < 1e-5,
            "no sigma output: 10 %"
        );
    }
    // A gap longer than 200 ms: the state starts over.
    network.step(2 * 33_333 + 500_000, &events, &rgb).unwrap();
    assert!((network.box_depth(bbox, (320, 240)).unwrap().depth_m - 2.0).abs() < 1e-5);
    assert_eq!(network.resets, 2);
    assert!(matches!(
        network.step(3_000_000, &events[..10], &rgb),
        Err(RecurrentError::Inference(_))
    ));
    let tracker_model = contract_model("tracker", dir.path());
    let err = RecurrentDepth::open(&tracker_model, 1, 200_000)
        .err()
        .expect("refused");
    assert!(matches!(err, RecurrentError::Contract { .. }), "{err}");
}
