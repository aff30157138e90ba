//! The guided search of the dynamic layer per query: LighterGlue over the points in view and
//! the query keypoints inside their windows (`guided::glued_matches`) against the descriptor
//! search inside the same windows (`guided::guided_matches`, the baseline), on a 640×480 query
//! at the sizes a box serves: 64, 128, 256 and 1024 dynamic points in view.
//!
//! The cost of both depends on the sizes, not on what the descriptors show, so the points and
//! keypoints are random (XFeat-shaped: 64 unit floats); each point has query keypoints inside
//! its window. Needs the installed model (`evsbox models install lighterglue --models-dir
//! .evsbox/models`, which `make test` does); without it the bench says so and measures nothing.

use std::path::Path;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{Isometry3, Matrix3, Point2, Point3};

use evsbox_optimizer::guided::{glued_matches, guided_matches, GuidedSettings};
use evsbox_optimizer::layer::LayerPoints;
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{DescriptorKind, Descriptors};
use evsbox_vision::lighterglue::LighterGlueMatcher;
use evsbox_vision::onnx_runtime::OnnxRuntime;

fn xorshift(seed: u64) -> impl FnMut() -> f64 {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn unit_descriptor(next: &mut impl FnMut() -> f64) -> Vec<u8> {
    let v: Vec<f32> = (0..64).map(|_| (next() - 0.5) as f32).collect();
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter().flat_map(|x| (x / norm).to_le_bytes()).collect()
}

/// `points` dynamic points 4 m in front of the camera, and three query keypoints inside each
/// one's window.
fn scene(camera: &PinholeCamera, points: usize) -> (LayerPoints, Vec<Point2<f64>>, Descriptors) {
    let mut next = xorshift(points as u64);
    let mut layer = LayerPoints::empty(DescriptorKind::XFeat);
    let mut keypoints = Vec::new();
    let mut query = Descriptors::empty(DescriptorKind::XFeat);
    for _ in 0..points {
        let u = Point2::new(20.0 + next() * 600.0, 20.0 + next() * 440.0);
        let ray = camera.ray(&u);
        layer.positions.push(Point3::from(ray / ray.z * 4.0));
        layer.covariances.push(Matrix3::identity() * 0.05 * 0.05);
        layer.descriptors.push(&unit_descriptor(&mut next));
        for _ in 0..3 {
            keypoints.push(Point2::new(
                u.x + (next() - 0.5) * 20.0,
                u.y + (next() - 0.5) * 20.0,
            ));
            query.push(&unit_descriptor(&mut next));
        }
    }
    (layer, keypoints, query)
}

fn dynamic_matching(c: &mut Criterion) {
    let model = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../.evsbox/models/lighterglue/lighterglue.onnx");
    if !model.is_file() {
        eprintln!(
            "{} is missing: run `evsbox models install lighterglue --models-dir .evsbox/models`; nothing measured",
            model.display()
        );
        return;
    }
    let runtime = OnnxRuntime::get(None).expect("ONNX Runtime");
    let mut glue = LighterGlueMatcher::open(runtime, &model, 2).expect("LighterGlue opens");
    let camera = PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0);
    let pose = Isometry3::identity();
    let settings = GuidedSettings::default();
    let mut group = c.benchmark_group("dynamic_matching_640x480");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(10));
    for points in [64usize, 128, 256, 1024] {
        let (layer, keypoints, query) = scene(&camera, points);
        group.bench_function(format!("baseline_window_{points}_points"), |b| {
            b.iter(|| guided_matches(&camera, &pose, &keypoints, &query, &layer, &settings).len())
        });
        group.bench_function(format!("lighterglue_{points}_points"), |b| {
            b.iter(|| {
                glued_matches(
                    &camera, &pose, &keypoints, &query, &layer, &settings, &mut glue,
                )
                .expect("LighterGlue runs")
                .len()
            })
        });
    }
    group.finish();
}

criterion_group!(benches, dynamic_matching);
criterion_main!(benches);
