//! The view-normalized search per query (`normalized::normalized_matches`): XFeat on each
//! object's crop warped into the phone and on the query's region where it lands, matched by
//! LighterGlue, against the window search of 256 dynamic points (`guided::guided_matches`, the
//! baseline the optimizer runs today) in the same run; 640×480 query, one and three people in
//! view, each a 0.8 × 1.8 m textured front 4 m from the box and 2.5 m from the phone.
//!
//! Needs the installed models (`evsbox models install xfeat` and `lighterglue` with
//! `--models-dir .evsbox/models`, which `make test` does); without them the bench says so and
//! measures nothing.

use std::path::Path;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{Matrix3, Point2, Point3, Vector3};

use evsbox_optimizer::guided::{guided_matches, GuidedSettings};
use evsbox_optimizer::layer::LayerPoints;
use evsbox_optimizer::normalized::{
    crop_camera, normalized_matches, NormalizedSettings, ObjectCrop,
};
use evsbox_vision::backend::{choose_extractor, open_lighterglue, Preference};
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{DescriptorKind, GrayImage};
use evsbox_vision::pose::level_camera;
use evsbox_vision::view_warp::{cut, render_plane, PlacedCamera, Plane};

/// Grey blocks of 8 cm on the fronts of the people at x = `lanes`, y = 4 (0.8 m wide, 1.8 m
/// tall), a plain grey elsewhere.
fn look(lanes: &[f64]) -> impl Fn(&Point3<f64>) -> u8 + '_ {
    move |p| {
        let Some(lane) = lanes.iter().find(|x| (p.x - *x).abs() < 0.4) else {
            return 90;
        };
        if p.z < 0.0 || p.z > 1.8 {
            return 90;
        }
        let (i, j) = (
            ((p.x - lane) / 0.08).floor() as i64,
            (p.z / 0.08).floor() as i64,
        );
        let h = ((i * 73_856_093) ^ (j * 19_349_663)).wrapping_mul(0x5851_F42D_4C95_7F2D);
        ((h >> 40) & 0xff) as u8
    }
}

fn view_normalized(c: &mut Criterion) {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.evsbox/models");
    let (Ok(chosen), Ok(mut glue)) = (
        choose_extractor(Preference::XFeat, &models, 1024, 2),
        open_lighterglue(&models, 2),
    ) else {
        eprintln!(
            "XFeat or LighterGlue is missing in {}: run `evsbox models install xfeat` and `… lighterglue` with `--models-dir .evsbox/models`; nothing measured",
            models.display()
        );
        return;
    };
    let mut extractor = chosen.extractor;
    let box_camera = PinholeCamera::ideal(640, 480, 600.0, 600.0, 319.5, 239.5);
    let phone_camera = PinholeCamera::ideal(640, 480, 520.0, 520.0, 319.5, 239.5);
    let box_pose = level_camera(Vector3::new(0.3, -2.0, 1.2), 0.05);
    let phone_pose = level_camera(Vector3::new(1.1, 1.6, 0.9), 0.43);
    let wall = Plane {
        point: Point3::new(0.0, 4.0, 0.9),
        normal: Vector3::new(0.0, -1.0, 0.0),
    };
    let lanes = [-1.0, 0.0, 1.0];
    let box_placed = PlacedCamera {
        camera: &box_camera,
        world_from_camera: box_pose,
    };
    let phone_placed = PlacedCamera {
        camera: &phone_camera,
        world_from_camera: phone_pose,
    };
    let frame = render_plane(&box_placed, &wall, &look(&lanes));
    let phone = render_plane(&phone_placed, &wall, &look(&lanes));
    let crops: Vec<ObjectCrop> = lanes
        .iter()
        .enumerate()
        .map(|(k, &x)| {
            let corners: Vec<Point2<f64>> = [
                (x - 0.45, 0.0),
                (x + 0.45, 0.0),
                (x - 0.45, 1.9),
                (x + 0.45, 1.9),
            ]
            .iter()
            .filter_map(|&(cx, cz)| box_placed.pixel(&Point3::new(cx, 4.0, cz)))
            .collect();
            let clamp = |v: f64, hi: u32| v.clamp(0.0, hi as f64 - 1.0) as u32;
            let rect = [
                clamp(corners.iter().map(|c| c.x).fold(f64::MAX, f64::min), 640),
                clamp(corners.iter().map(|c| c.y).fold(f64::MAX, f64::min), 480),
                clamp(corners.iter().map(|c| c.x).fold(f64::MIN, f64::max), 640),
                clamp(corners.iter().map(|c| c.y).fold(f64::MIN, f64::max), 480),
            ];
            let (pixels, _, _) = cut(&frame, 640, rect);
            ObjectCrop {
                track_id: k as u64,
                t_us: 0,
                camera: crop_camera(&box_camera, rect),
                world_from_camera: box_pose,
                pixels,
                centre: Point3::new(x, 4.0, 0.9),
                covariance: Matrix3::identity() * 0.01,
            }
        })
        .collect();
    let query = GrayImage::new(640, 480, &phone).expect("the phone's image");
    // The baseline: 256 dynamic points in view, three query keypoints in each window.
    let mut layer = LayerPoints::empty(DescriptorKind::XFeat);
    let mut keypoints = Vec::new();
    let mut descriptors = evsbox_vision::features::Descriptors::empty(DescriptorKind::XFeat);
    let unit = |k: usize| -> Vec<u8> {
        let v: Vec<f32> = (0..64)
            .map(|i| (((k * 31 + i * 17) % 97) as f32 - 48.0) / 48.0)
            .collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
        v.iter().flat_map(|x| (x / n).to_le_bytes()).collect()
    };
    for k in 0..256 {
        let u = Point2::new(20.0 + (k % 16) as f64 * 37.0, 20.0 + (k / 16) as f64 * 27.0);
        let ray = phone_camera.ray(&u);
        layer
            .positions
            .push(phone_pose * Point3::from(ray / ray.z * 4.0));
        layer.covariances.push(Matrix3::identity() * 0.0025);
        layer.descriptors.push(&unit(k));
        for j in 0..3 {
            keypoints.push(Point2::new(u.x + j as f64 * 3.0, u.y));
            descriptors.push(&unit(k * 3 + j + 1000));
        }
    }
    let settings = NormalizedSettings::default();
    let guided = GuidedSettings::default();
    // The view-normalized matches of `crops` under `settings`: what every case below times.
    let mut search = |crops: &[ObjectCrop], settings: &NormalizedSettings| {
        normalized_matches(
            &phone_camera,
            &phone_pose,
            &query,
            crops,
            &mut *extractor,
            Some(&mut glue),
            settings,
        )
        .expect("the search runs")
        .len()
    };
    eprintln!(
        "view-normalized matches on three people: {}",
        search(&crops, &settings)
    );
    let mut group = c.benchmark_group("view_normalized_640x480");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(10));
    group.bench_function("baseline_window_256_points", |b| {
        b.iter(|| {
            guided_matches(
                &phone_camera,
                &phone_pose,
                &keypoints,
                &descriptors,
                &layer,
                &guided,
            )
            .len()
        })
    });
    for people in [1usize, 3] {
        group.bench_function(format!("normalized_{people}_people"), |b| {
            b.iter(|| search(&crops[..people], &settings))
        });
    }
    // The strongest keypoints only, per side of an object (LighterGlue's cost falls with the
    // square of the cap, the two XFeat runs stay), and large regions matched a whole factor
    // smaller (both XFeat runs and the warp fall with the pixels).
    for (cap, side) in [
        (128usize, 0u32),
        (256, 0),
        (512, 0),
        (1024, 160),
        (256, 160),
        (256, 96),
    ] {
        let capped = NormalizedSettings {
            max_keypoints: cap,
            max_region_side_px: side,
            ..settings
        };
        eprintln!(
            "capped at {cap} keypoints, regions at most {side} px (0: any): view-normalized matches on three people: {}",
            search(&crops, &capped)
        );
        group.bench_function(format!("normalized_3_people_cap_{cap}_side_{side}"), |b| {
            b.iter(|| search(&crops, &capped))
        });
    }
    group.finish();
}

criterion_group!(benches, view_normalized);
criterion_main!(benches);
