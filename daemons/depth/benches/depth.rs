//! Per-frame cost of the depth stage at the paper's resolution (1280×720 event image, RGB
//! 1280×960, 12 tracked people): taking a frame pair (gray conversion, RGB change) and turning
//! its Tracks into DynamicFeatures (geometric depth per box and ORB features inside the boxes,
//! back-projected), with and without the event↔RGB plane sweep — against the baseline of ORB
//! on the whole RGB frame, what a stage that did not restrict itself to the boxes would pay.
//! The paper's dynamic-map step takes 31.5 ms on a GPU.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use evsbox_depth::geometric::{GeometricDepth, GeometricSettings};
use evsbox_depth::stage::{DepthStage, StageSettings};
use evsbox_schemas::capture_to_preprocess::PixelFormat;
use evsbox_schemas::preprocess_to_tracker::{ElementType, FramePairHeader, PlaneKind};
use evsbox_schemas::tracker_to_depth::{Track, Tracks};
use evsbox_vision::calibration::CalibrationSet;
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{FeatureExtractor, GrayImage, OrbExtractor};

const BOXES: [(f32, f32); 12] = [
    (60.0, 120.0),
    (160.0, 160.0),
    (260.0, 140.0),
    (360.0, 200.0),
    (460.0, 150.0),
    (560.0, 180.0),
    (660.0, 130.0),
    (760.0, 210.0),
    (860.0, 160.0),
    (960.0, 190.0),
    (1060.0, 140.0),
    (1160.0, 170.0),
];

fn calibration() -> CalibrationSet {
    // 4.5 m up, looking 35° down: people 4–15 m away.
    let pitch = 35f64.to_radians();
    let forward = Vector3::new(0.0, pitch.cos(), -pitch.sin());
    let right = Vector3::x();
    let down = forward.cross(&right);
    let rotation = nalgebra::Rotation3::from_basis_unchecked(&[right, down, forward]);
    CalibrationSet {
        event: PinholeCamera::ideal(1280, 720, 900.0, 900.0, 640.0, 360.0),
        rgb: PinholeCamera::ideal(1280, 960, 1000.0, 1000.0, 640.0, 480.0),
        event_from_rgb: Isometry3::translation(0.06, 0.0, 0.0),
        world_from_event: Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 4.5),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ),
    }
}

fn pair(k: u64) -> (FramePairHeader, Vec<u8>) {
    let (w, h, rw, rh) = (1280usize, 720usize, 1280usize, 960usize);
    let mut counts = vec![0u16; w * h];
    for &(x0, y0) in &BOXES {
        for y in y0 as usize..y0 as usize + 220 {
            for x in x0 as usize + k as usize..x0 as usize + 70 + k as usize {
                if (x * 7 + y * 13).is_multiple_of(3) {
                    counts[y * w + x] = 2;
                }
            }
        }
    }
    let rgb: Vec<u8> = (0..rw * rh)
        .flat_map(|i| {
            let (x, y) = (i % rw, i / rw);
            // Smooth texture with edges at a few scales, as venue surfaces and clothes have.
            let (fx, fy) = (x as f32 + k as f32, y as f32);
            let v = (128.0
                + 50.0 * (fx / 13.0).sin() * (fy / 17.0).cos()
                + 30.0 * ((fx + fy) / 7.0).sin()
                + 20.0 * (fx / 3.1 - fy / 4.3).sin()) as u8;
            [v, v, v]
        })
        .collect();
    let bytes: Vec<u8> = counts.iter().flat_map(|c| c.to_le_bytes()).collect();
    let mut header = FramePairHeader::zeroed();
    header.frame_id = k;
    header.window_end_us = k * 33_333;
    let mut payload = Vec::new();
    let rgb8 = PixelFormat::Rgb8 as u32;
    header.push_plane(
        &mut payload,
        PlaneKind::Rgb,
        ElementType::U8,
        3,
        rgb8,
        rw as u32,
        rh as u32,
        &rgb,
    );
    header.push_plane(
        &mut payload,
        PlaneKind::EventCount,
        ElementType::U16,
        1,
        0,
        w as u32,
        h as u32,
        &bytes,
    );
    (header, payload)
}

fn tracks(k: u64) -> Tracks {
    let mut t = Tracks::zeroed();
    t.frame_id = k;
    t.count = BOXES.len() as u32;
    for (i, &(x, y)) in BOXES.iter().enumerate() {
        t.tracks[i] = Track {
            id: i as u64 + 1,
            bbox: [x + k as f32, y, 70.0, 220.0],
            score: 1.0,
            ..Track::default()
        };
    }
    t
}

fn stage(stereo: bool) -> DepthStage {
    let calibration = calibration();
    let geometric = GeometricDepth::new(
        &calibration,
        Vec::new(),
        GeometricSettings {
            stereo,
            ..Default::default()
        },
    );
    DepthStage::new(
        calibration,
        geometric,
        None,
        Box::new(OrbExtractor::new(500).unwrap()),
        StageSettings::default(),
    )
}

fn bench(c: &mut Criterion) {
    let pairs: Vec<_> = (0..8).map(pair).collect();
    let mut group = c.benchmark_group("depth_1280x720");
    group.sample_size(20);
    group.bench_function("baseline_orb_whole_rgb_frame", |b| {
        let mut orb = OrbExtractor::new(2000).unwrap();
        let gray: Vec<u8> = pairs[0].1[..1280 * 960 * 3]
            .iter()
            .step_by(3)
            .copied()
            .collect();
        b.iter(|| {
            orb.extract(&GrayImage::new(1280, 960, &gray).unwrap())
                .unwrap()
                .keypoints
                .len()
        })
    });
    group.bench_function("take_pair_only", |b| {
        let mut stage = stage(false);
        let mut k = 0u64;
        b.iter(|| {
            k += 1;
            let (header, payload) = &pairs[(k % 8) as usize];
            let mut header = *header;
            header.frame_id = k;
            stage.on_pair(&header, payload).is_ok()
        })
    });
    for stereo in [false, true] {
        let name = if stereo {
            "frame_12_boxes_with_plane_sweep"
        } else {
            "frame_12_boxes"
        };
        group.bench_function(name, |b| {
            let mut stage = stage(stereo);
            let mut k = 0u64;
            b.iter(|| {
                k += 1;
                let (header, payload) = &pairs[(k % 8) as usize];
                let mut header = *header;
                header.frame_id = k;
                stage.on_pair(&header, payload).unwrap();
                let mut t = tracks(k % 8);
                t.frame_id = k;
                stage.on_tracks(&t).unwrap().features.len()
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
