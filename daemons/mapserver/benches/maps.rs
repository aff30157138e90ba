//! Map benchmarks, each with a baseline in the same run:
//! - snapshot "global map at t" over 1 M static points (100 k of them down-weighted would be
//!   unusual; 1 000 are) and 100 k dynamic features, against copying the same number of points;
//! - loading a 1 M-point map file: mapped with and without the payload checksum, against
//!   parsing it into owned structures;
//! - building a map from 12 rendered reference images of the synthetic office, against
//!   extracting their features alone.

use criterion::{criterion_group, criterion_main, Criterion};

use evsbox_mapserver::dynamic_map::{DynamicMap, DynamicMapConfig};
use evsbox_mapserver::static_map::build::{build, BuildOptions, PosedInput};
use evsbox_mapserver::static_map::model::{
    model_by_name, Camera, Image, Observation, Point, TrackElement,
};
use evsbox_mapserver::static_map::{format, MappedMap, StaticMap};
use evsbox_schemas::depth_to_mapserver::DynamicFeature;
use evsbox_schemas::optimizer_to_mapserver::MapPoint;
use evsbox_vision::features::{FeatureExtractor, GrayImage, OrbExtractor};

fn big_map(points: usize) -> StaticMap {
    let mut map = StaticMap::empty();
    map.descriptor_kind = Some(evsbox_vision::features::DescriptorKind::Orb);
    map.cameras.push(Camera {
        id: 1,
        model: model_by_name("PINHOLE").unwrap(),
        width: 640,
        height: 480,
        params: vec![500.0, 500.0, 320.0, 240.0],
    });
    let images = 1000;
    for i in 0..images {
        map.images.push(Image {
            id: i + 1,
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [0.0; 3],
            camera_id: 1,
            name: format!("images/{i:06}.png"),
            observations: Vec::new(),
        });
    }
    for p in 0..points {
        let mut track = Vec::new();
        for k in 0..3u32 {
            let image = ((p as u32 * 7 + k * 131) % images) as usize;
            track.push(TrackElement {
                image_id: image as u32 + 1,
                point2d_idx: map.images[image].observations.len() as u32,
            });
            map.images[image].observations.push(Observation {
                x: 100.5,
                y: 200.5,
                point3d_id: Some(p as u64 + 1),
            });
        }
        map.points.push(Point {
            id: p as u64 + 1,
            xyz: [p as f64 * 1e-4, 1.0, 2.0],
            rgb: [9, 9, 9],
            error: 0.5,
            track,
        });
        map.descriptors.extend((0..32).map(|b| (p * 31 + b) as u8));
    }
    map
}

fn snapshots(c: &mut Criterion) {
    let statics: Vec<[f64; 3]> = (0..1_000_000)
        .map(|i| [(i % 1000) as f64 * 0.02, (i / 1000) as f64 * 0.02, 1.0])
        .collect();
    let mut dynamic = DynamicMap::new(
        DynamicMapConfig {
            short_term_s: 2.0,
            long_term_s: 5.0,
            ..DynamicMapConfig::default()
        },
        statics,
    );
    // 100 k features: 500 frames of 200 over 16.7 s at 30 Hz; one standing track gets promoted.
    for frame in 0..500u64 {
        let t = frame * 33_333;
        let features: Vec<DynamicFeature> = (0..200u64)
            .map(|i| {
                let standing = i % 10 == 0;
                let walking =
                    (i % 10) as f64 * 0.5 + if standing { 0.0 } else { frame as f64 * 0.05 };
                DynamicFeature {
                    track_id: i % 10,
                    position: [walking, 3.0, 1.0],
                    ..Default::default()
                }
            })
            .collect();
        dynamic.insert(t, &features);
    }
    let mut out = Vec::new();
    let truncated = dynamic.snapshot(16_000_000, 7, 65_536, &mut out);
    let n = out.len();
    eprintln!(
        "snapshot at 16 s: {n} points (truncated {truncated}), layers {:?}",
        dynamic.counts()
    );
    let mut group = c.benchmark_group("snapshot_1M_static_100k_dynamic");
    group.bench_function("snapshot", |b| {
        b.iter(|| dynamic.snapshot(16_000_000, 7, 65_536, &mut out))
    });
    let copy: Vec<MapPoint> = out.clone();
    let mut dst: Vec<MapPoint> = Vec::with_capacity(copy.len());
    group.bench_function("baseline_copy_same_points", |b| {
        b.iter(|| {
            dst.clear();
            dst.extend_from_slice(&copy);
            dst.len()
        })
    });
    group.finish();
}

fn loading(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("big.evsmap");
    format::write(&big_map(1_000_000), &path).unwrap();
    eprintln!(
        "1 M-point map: {} MB",
        std::fs::metadata(&path).unwrap().len() / 1_000_000
    );
    let mut group = c.benchmark_group("load_1M_point_map");
    group.sample_size(10);
    group.bench_function("mapped_no_checksum", |b| {
        b.iter(|| MappedMap::open(&path, false).unwrap().points().len())
    });
    group.bench_function("mapped_with_checksum", |b| {
        b.iter(|| MappedMap::open(&path, true).unwrap().points().len())
    });
    group.bench_function("baseline_parsed_into_structs", |b| {
        b.iter(|| {
            let bytes = std::fs::read(&path).unwrap();
            MappedMap::from_bytes(&path, bytes, true)
                .unwrap()
                .to_model()
                .unwrap()
                .points
                .len()
        })
    });
    group.finish();
}

fn building(c: &mut Criterion) {
    use evsbox_sim::lighting::LightingKind;
    use evsbox_sim::render::{render, Rays, Shot};
    use evsbox_sim::rig::{phone_camera, Resolution};
    use evsbox_sim::venue::{ScenePreset, Venue};
    let venue = Venue::new(ScenePreset::Office, 1);
    let scene = venue.static_scene(0.0);
    let lighting = venue.lighting(LightingKind::Day);
    let camera = phone_camera(Resolution::Quarter);
    let rays = Rays::new(camera, 1);
    let mut rng = rand_like(5);
    let inputs: Vec<PosedInput> = (0..12)
        .map(|k| {
            // A ring of views around the room's centre, looking outward at the walls.
            let a = k as f64 / 12.0 * std::f64::consts::TAU;
            let eye =
                nalgebra::Point3::new(5.0 + 0.8 * a.cos(), 3.5 + 0.8 * a.sin(), 1.5 + 0.1 * rng());
            let pose = evsbox_sim::rig::camera_looking(
                &eye,
                &nalgebra::Vector3::new(a.cos(), a.sin(), -0.1),
            );
            let layer = render(&Shot {
                rays: &rays,
                world_from_camera: pose,
                solids: &scene,
                lighting: &lighting,
            });
            let exposure = evsbox_sim::exposure::auto_exposure(&layer.radiance, 100, 33_000);
            let rgb = evsbox_sim::exposure::develop(
                &layer.radiance,
                exposure,
                &mut evsbox_sim::rng::stream(k, "bench"),
            );
            PosedInput {
                name: format!("{k}.png"),
                camera,
                world_from_camera: pose,
                rgb,
            }
        })
        .collect();
    let mut group = c.benchmark_group("map_build_12_images_480x360");
    group.sample_size(10);
    group.bench_function("build", |b| {
        b.iter(|| {
            build(&inputs, &BuildOptions::default(), &mut |_, _, _| {})
                .unwrap()
                .1
                .points
        })
    });
    group.bench_function("baseline_extract_features_only", |b| {
        b.iter(|| {
            let mut orb = OrbExtractor::new(2000).unwrap();
            inputs
                .iter()
                .map(|i| {
                    let gray = evsbox_vision::features::rgb_to_gray(&i.rgb);
                    orb.extract(&GrayImage::new(480, 360, &gray).unwrap())
                        .unwrap()
                        .keypoints
                        .len()
                })
                .sum::<usize>()
        })
    });
    group.finish();
}

fn rand_like(seed: u64) -> impl FnMut() -> f64 {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    }
}

criterion_group!(benches, snapshots, loading, building);
criterion_main!(benches);
