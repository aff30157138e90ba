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
//! In the same run: the query's feature extraction alone (the floor under any matcher), the
//! query without the solver's ambiguity check (its cost), and, at 640×480, the same query
//! matched against the whole map without retrieval. Then the same map and queries with SIFT
//! descriptors (`[features] backend = "sift"`), retrieval only.

use std::cell::RefCell;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};

use evsbox_optimizer::localize::{localize, LayerPoints, LocalizeSettings};
use evsbox_optimizer::prior::Prior;
use evsbox_optimizer::Method;
use evsbox_sim::venue::ScenePreset;
use evsbox_sim::views::{office_ring, office_ring_pose, phone_like, shoot};
use evsbox_static_map::build::{build_with, BuildOptions, PosedInput};
use evsbox_static_map::model::{Image, Observation, Point, TrackElement};
use evsbox_static_map::{format, MappedMap};
use evsbox_vision::features::{
    rgb_to_gray, DescriptorKind, FeatureExtractor, GrayImage, OrbExtractor,
};
use evsbox_vision::sift::SiftExtractor;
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

/// A query extractor of `kind` with 2 000 features (the default budget).
fn extractor(kind: DescriptorKind) -> Box<dyn FeatureExtractor> {
    match kind {
        DescriptorKind::Sift => Box::new(SiftExtractor::new(2000).expect("SIFT")),
        _ => Box::new(OrbExtractor::new(2000).expect("ORB")),
    }
}

/// A random descriptor of `kind` for a padding point: 256 random bits for ORB; for SIFT a
/// unit vector of 64 non-negative floats, as folded RootSIFT is.
fn random_descriptor(kind: DescriptorKind, next: &mut impl FnMut() -> u64) -> Vec<u8> {
    if kind == DescriptorKind::Sift {
        let values: Vec<f32> = (0..64).map(|_| (next() % 1_000_000) as f32).collect();
        let norm = values.iter().map(|v| v * v).sum::<f32>().sqrt().max(1.0);
        return values
            .iter()
            .flat_map(|v| (v / norm).to_le_bytes())
            .collect();
    }
    (0..4).flat_map(|_| next().to_le_bytes()).collect()
}

/// The office views built into a map of `kind`, padded to `MAP_POINTS` with images of
/// random points.
fn million_point_map(kind: DescriptorKind) -> MappedMap {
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
    // ORB builds on every core (None); another kind with its own extractor.
    let mut map_extractor = (kind != DescriptorKind::Orb).then(|| extractor(kind));
    let (mut map, report) = build_with(
        &inputs,
        &BuildOptions::default(),
        map_extractor
            .as_mut()
            .map(|e| e.as_mut() as &mut dyn FeatureExtractor),
        &mut |_, _, _| {},
    )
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
            let descriptor = random_descriptor(kind, &mut next);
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
    if s.is_empty() {
        return; // filtered out on the command line
    }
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
    for kind in [DescriptorKind::Orb, DescriptorKind::Sift] {
        latency_of(c, kind);
    }
}

/// The cases of one descriptor kind; ORB runs them all, SIFT retrieval alone.
fn latency_of(c: &mut Criterion, kind: DescriptorKind) {
    let orb = kind == DescriptorKind::Orb;
    let mapped = million_point_map(kind);
    let settings = LocalizeSettings::default();
    let mut unchecked = settings;
    unchecked.pnp.ambiguity_ratio = 0.0;
    let with_retrieval =
        LayerPoints::from_static_map(&mapped, &settings.retrieval).expect("descriptors");
    assert!(with_retrieval.covisibility.is_some());
    let mut whole = with_retrieval.clone();
    whole.covisibility = None;
    let dynamic = LayerPoints::empty(kind);
    let truth = office_ring_pose(0.3, 1.45);
    for (width, height, brute_force) in [(640u32, 480u32, orb), (1920, 1440, false)] {
        let camera = phone_like(width, height);
        let gray = rgb_to_gray(&shoot(ScenePreset::Office, camera, truth, 99));
        let image = GrayImage::new(width as usize, height as usize, &gray).expect("sizes agree");
        let mut extract = extractor(kind);
        let answer = localize(
            extract.as_mut(),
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
        let kind_name = kind.name();
        eprintln!(
            "{kind_name} {width}×{height}: {error:.3} m from the truth, {} inliers",
            answer.inliers_static
        );
        let samples = RefCell::new(Vec::new());
        let group_name = if orb {
            format!("localize_{width}x{height}_1M_points")
        } else {
            format!("localize_{kind_name}_{width}x{height}_1M_points")
        };
        let mut group = c.benchmark_group(group_name);
        group
            .sample_size(20)
            .measurement_time(Duration::from_secs(20));
        group.bench_function("baseline_extract_features_only", |b| {
            b.iter_custom(timed(&samples, || {
                extract.extract(&image).map(|f| f.keypoints.len())
            }))
        });
        report(&format!("{kind_name} {width}×{height} extract"), &samples);
        // With the phone's prior: the true pose (admitted: the gate's cost alone), and one 3 m
        // off (the answer refused, the static layer matched again near the prior: the worst
        // case a prior adds).
        let priors: &[(&str, f64)] = if orb {
            &[("with_true_prior", 0.0), ("with_prior_3m_off_refused", 3.0)]
        } else {
            &[]
        };
        for &(name, offset) in priors {
            let prior = Prior {
                source: evsbox_optimizer::prior::PriorSource::Phone,
                world_from_camera: Isometry3::translation(offset, 0.0, 0.0) * truth,
                sigma_position_m: 0.3,
                sigma_orientation_deg: 3.0,
            };
            let mut run = || {
                localize(
                    extract.as_mut(),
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
        let mut localize_on = |layer: &LayerPoints, settings: &LocalizeSettings| {
            localize(
                extract.as_mut(),
                None,
                &image,
                &camera,
                layer,
                &dynamic,
                Method::Cvpo,
                None,
                settings,
            )
            .map(|a| a.inliers_static)
        };
        group.bench_function("retrieval", |b| {
            b.iter_custom(timed(&samples, || localize_on(&with_retrieval, &settings)))
        });
        report(&format!("{kind_name} {width}×{height} retrieval"), &samples);
        if orb {
            group.bench_function("retrieval_without_ambiguity_check", |b| {
                b.iter_custom(timed(&samples, || localize_on(&with_retrieval, &unchecked)))
            });
            report(
                &format!("{width}×{height} retrieval, no ambiguity check"),
                &samples,
            );
        }
        if brute_force {
            group
                .sample_size(10)
                .measurement_time(Duration::from_secs(30));
            group.bench_function("whole_map_without_retrieval", |b| {
                b.iter_custom(timed(&samples, || localize_on(&whole, &settings)))
            });
            report(&format!("{width}×{height} whole map"), &samples);
        }
        group.finish();
    }
}

criterion_group!(benches, latency);
criterion_main!(benches);
