//! Phone-query latency against a 1 M-point static map on this machine, p50 and p99, for
//! 640×480 and 1920×1440 queries (the paper's optimizer takes 142.6 ms on a desktop GPU).
//!
//! The map is real where the query looks: 36 rendered views of the synthetic office built into
//! a map by the mapserver's own builder; the rest of the million points are 2 000 further
//! reference images of random-descriptor points elsewhere (what a large venue adds: points
//! the query does not see but must not be slowed down by). The map goes through the file
//! format and the optimizer's loading code. Before timing, each query must localize within
//! 10 cm of its true pose.
//!
//! In the same run: the query's feature extraction alone (the floor under any matcher) and,
//! at 640×480, the same query matched against the whole map without retrieval.

use std::cell::RefCell;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};

use evsbox_optimizer::localize::{localize, LayerPoints, LocalizeSettings};
use evsbox_optimizer::prior::Prior;
use evsbox_optimizer::Method;
use evsbox_sim::venue::ScenePreset;
use evsbox_sim::views::{office_ring, office_ring_pose, phone_like, shoot};
use evsbox_static_map::build::{build, BuildOptions, PosedInput};
use evsbox_static_map::model::{Image, Observation, Point, TrackElement};
use evsbox_static_map::{format, MappedMap};
use evsbox_vision::features::{
    rgb_to_gray, DescriptorKind, FeatureExtractor, GrayImage, OrbExtractor,
};
use nalgebra::Isometry3;

const MAP_POINTS: usize = 1_000_000;
const POINTS_PER_FAKE_IMAGE: usize = 500;

fn xorshift(seed: u64) -> impl FnMut() -> u64 {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    }
}

/// The office views built into a map, padded to `MAP_POINTS` with images of random points.
fn million_point_map() -> MappedMap {
    let camera = phone_like(640, 480);
    let inputs: Vec<PosedInput> = office_ring(camera, 36)
        .into_iter()
        .map(|(name, world_from_camera, rgb)| PosedInput {
            name,
            camera,
            world_from_camera,
            rgb,
        })
        .collect();
    let (mut map, report) = build(&inputs, &BuildOptions::default(), &mut |_, _, _| {})
        .expect("the office views build into a map");
    eprintln!("office map from {} views: {report:?}", inputs.len());
    let mut next = xorshift(11);
    let mut point_id = map.points.iter().map(|p| p.id).max().unwrap_or(0) + 1;
    let mut image_id = map.images.iter().map(|i| i.id).max().unwrap_or(0) + 1;
    let camera_id = map.images[0].camera_id;
    while map.points.len() < MAP_POINTS {
        let mut image = Image {
            id: image_id,
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [0.0; 3],
            camera_id,
            name: format!("elsewhere/{image_id}.png"),
            observations: Vec::new(),
        };
        for k in 0..POINTS_PER_FAKE_IMAGE.min(MAP_POINTS - map.points.len()) {
            let mut descriptor = [0u8; 32];
            for chunk in descriptor.chunks_exact_mut(8) {
                chunk.copy_from_slice(&next().to_le_bytes());
            }
            let r = |v: u64| (v % 10_000) as f64 / 100.0;
            map.points.push(Point {
                id: point_id,
                xyz: [100.0 + r(next()), 100.0 + r(next()), r(next()) / 10.0],
                rgb: [128; 3],
                error: 0.5,
                track: vec![TrackElement {
                    image_id,
                    point2d_idx: k as u32,
                }],
            });
            map.descriptors.extend_from_slice(&descriptor);
            image.observations.push(Observation {
                x: 10.0,
                y: 10.0,
                point3d_id: Some(point_id),
            });
            point_id += 1;
        }
        map.images.push(image);
        image_id += 1;
    }
    let bytes = format::encode(&map).expect("the padded map encodes");
    MappedMap::from_bytes(std::path::Path::new("bench.evsmap"), bytes, true)
        .expect("the padded map loads")
}

/// Times `run` per call into `samples`.
fn timed<'a, R>(
    samples: &'a RefCell<Vec<Duration>>,
    mut run: impl FnMut() -> R + 'a,
) -> impl FnMut(u64) -> Duration + 'a {
    move |iterations| {
        let mut total = Duration::ZERO;
        for _ in 0..iterations {
            let start = Instant::now();
            std::hint::black_box(run());
            let spent = start.elapsed();
            samples.borrow_mut().push(spent);
            total += spent;
        }
        total
    }
}

fn report(name: &str, samples: &RefCell<Vec<Duration>>) {
    let mut s = samples.borrow_mut();
    s.sort_unstable();
    let at = |q: f64| s[((s.len() - 1) as f64 * q).round() as usize].as_secs_f64() * 1e3;
    eprintln!(
        "{name}: p50 {:.1} ms, p99 {:.1} ms over {} queries",
        at(0.5),
        at(0.99),
        s.len()
    );
    s.clear();
}

fn latency(c: &mut Criterion) {
    let mapped = million_point_map();
    let settings = LocalizeSettings::default();
    let with_retrieval =
        LayerPoints::from_static_map(&mapped, &settings.retrieval).expect("ORB descriptors");
    assert!(with_retrieval.covisibility.is_some());
    let mut whole = with_retrieval.clone();
    whole.covisibility = None;
    let dynamic = LayerPoints::empty(DescriptorKind::Orb);
    let truth = office_ring_pose(0.3, 1.45);
    for (width, height, brute_force) in [(640u32, 480u32, true), (1920, 1440, false)] {
        let camera = phone_like(width, height);
        let gray = rgb_to_gray(&shoot(ScenePreset::Office, camera, truth, 99));
        let image = GrayImage::new(width as usize, height as usize, &gray).expect("sizes agree");
        let mut orb = OrbExtractor::new(2000).expect("ORB");
        let answer = localize(
            &mut orb,
            None,
            &image,
            &camera,
            &with_retrieval,
            &dynamic,
            Method::Cvpo,
            None,
            &settings,
        )
        .expect("the query localizes through retrieval");
        let error = (answer.world_from_camera.translation.vector - truth.translation.vector).norm();
        assert!(error < 0.1, "{width}×{height}: {error:.3} m from the truth");
        eprintln!(
            "{width}×{height}: {error:.3} m from the truth, {} inliers",
            answer.inliers_static
        );
        let samples = RefCell::new(Vec::new());
        let mut group = c.benchmark_group(format!("localize_{width}x{height}_1M_points"));
        group
            .sample_size(20)
            .measurement_time(Duration::from_secs(20));
        group.bench_function("baseline_extract_features_only", |b| {
            b.iter_custom(timed(&samples, || {
                orb.extract(&image).map(|f| f.keypoints.len())
            }))
        });
        report(&format!("{width}×{height} extract"), &samples);
        // With the phone's prior: the true pose (admitted: the gate's cost alone), and one 3 m
        // off (the answer refused, the static layer matched again near the prior: the worst
        // case a prior adds).
        for (name, offset) in [("with_true_prior", 0.0), ("with_prior_3m_off_refused", 3.0)] {
            let prior = Prior {
                source: evsbox_optimizer::prior::PriorSource::Phone,
                world_from_camera: Isometry3::translation(offset, 0.0, 0.0) * truth,
                sigma_position_m: 0.3,
                sigma_orientation_deg: 3.0,
            };
            let mut run = || {
                localize(
                    &mut orb,
                    None,
                    &image,
                    &camera,
                    &with_retrieval,
                    &dynamic,
                    Method::Cvpo,
                    Some(&prior),
                    &settings,
                )
            };
            let answer = run();
            assert_eq!(answer.is_ok(), offset == 0.0, "{name}: {:?}", answer.err());
            group.bench_function(name, |b| b.iter_custom(timed(&samples, || run().is_ok())));
            report(&format!("{width}×{height} retrieval, {name}"), &samples);
        }
        let mut localize_on = |layer: &LayerPoints| {
            localize(
                &mut orb,
                None,
                &image,
                &camera,
                layer,
                &dynamic,
                Method::Cvpo,
                None,
                &settings,
            )
            .map(|a| a.inliers_static)
        };
        group.bench_function("retrieval", |b| {
            b.iter_custom(timed(&samples, || localize_on(&with_retrieval)))
        });
        report(&format!("{width}×{height} retrieval"), &samples);
        if brute_force {
            group
                .sample_size(10)
                .measurement_time(Duration::from_secs(30));
            group.bench_function("whole_map_without_retrieval", |b| {
                b.iter_custom(timed(&samples, || localize_on(&whole)))
            });
            report(&format!("{width}×{height} whole map"), &samples);
        }
        group.finish();
    }
}

criterion_group!(benches, latency);
criterion_main!(benches);
