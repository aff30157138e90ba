//! What one ESIM sample of the box's event camera costs: re-rendering only the tiles that
//! people touch over the cached static venue, against the baseline of rendering the whole
//! image, at quarter (CI) and full (1280×720) resolution; and the simulator step on those
//! pixels.

use criterion::{criterion_group, criterion_main, Criterion};

use evsbox_sim::esim::{log_intensity, EsimConfig, EventSimulator};
use evsbox_sim::lighting::{luminance, LightingKind};
use evsbox_sim::render::{render, Overlay, Rays, Shot};
use evsbox_sim::rig::{BoxRig, Resolution};
use evsbox_sim::venue::{ScenePreset, Venue};
use evsbox_sim::walkers::people;

fn bench(c: &mut Criterion) {
    let venue = Venue::new(ScenePreset::Office, 1);
    let scene = venue.static_scene(0.0);
    let lighting = venue.lighting(LightingKind::Day);
    let walkers = people(&venue, &scene, 1, "week1");
    for (label, resolution) in [("quarter", Resolution::Quarter), ("full", Resolution::Full)] {
        let rig = BoxRig::new(&venue.mount, resolution);
        let rays = Rays::new(rig.event_camera, 1);
        let shot = Shot {
            rays: &rays,
            world_from_camera: rig.world_from_event,
            solids: &scene,
            lighting: &lighting,
        };
        let base = render(&shot);
        let overlay = Overlay {
            rays: &rays,
            world_from_camera: rig.world_from_event,
            base: &base,
            lighting: &lighting,
        };
        let movers: Vec<_> = walkers.iter().flat_map(|w| w.parts_at(1.0)).collect();
        let placed = overlay.place(&movers);
        let mut group = c.benchmark_group(format!("event_camera_{label}"));
        group.sample_size(10);
        group.bench_function("baseline_full_render", |b| b.iter(|| render(&shot)));
        group.bench_function("people_tiles_only", |b| {
            b.iter(|| {
                let mut n = 0.0f32;
                for &tile in placed.tiles() {
                    for (x, y) in rays.tile_pixels(tile) {
                        n += overlay.pixel(x, y, &placed).0[0];
                    }
                }
                n
            })
        });
        let initial: Vec<f32> = base
            .radiance
            .iter()
            .map(|&r| log_intensity(luminance(r)))
            .collect();
        let mut samples = Vec::new();
        for &tile in placed.tiles() {
            for (x, y) in rays.tile_pixels(tile) {
                let level = log_intensity(luminance(overlay.pixel(x, y, &placed).0));
                samples.push((y * base.width + x, level));
            }
        }
        group.bench_function("esim_step_on_people_tiles", |b| {
            let mut sim = EventSimulator::new(
                base.width,
                base.height,
                EsimConfig::default(),
                &initial,
                0,
                1,
            );
            let (mut t, mut out) = (0u64, Vec::new());
            let flipped: Vec<(usize, f32)> = samples.iter().map(|&(i, l)| (i, l + 0.6)).collect();
            b.iter(|| {
                t += 1000;
                out.clear();
                sim.step(
                    t,
                    if (t / 1000) % 2 == 0 {
                        &samples
                    } else {
                        &flipped
                    },
                    &mut out,
                );
                out.len()
            })
        });
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
