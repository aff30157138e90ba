//! Per-frame cost of the classical tracker at the paper's resolution (1280×720 count image,
//! 12 walking blobs and background noise): detection alone, and detection + multi-object
//! tracking, the whole frame-pair step with the RGB check on a 1280×960 RGB plane, against the
//! baseline of one pass that sums the count image (the least any detector on this plane must
//! read). The paper's GPU tracker takes 14.8 ms per frame.

use criterion::{criterion_group, criterion_main, Criterion};

use evsbox_schemas::capture_to_preprocess::PixelFormat;
use evsbox_schemas::preprocess_to_tracker::{ElementType, FramePairHeader, PlaneKind};
use evsbox_tracker::classical::ClassicalTracker;
use evsbox_tracker::detect::{detect, DetectorConfig};
use evsbox_tracker::rgb_confirm::{BoxMapping, ConfirmSettings, RgbConfirm};
use evsbox_tracker::tracking::{MultiTracker, TrackingConfig};

fn frame(k: usize, w: usize, h: usize) -> Vec<u16> {
    let mut counts = vec![0u16; w * h];
    let mut s = 0x2545_f491_4f6c_dd1du64 ^ k as u64;
    for _ in 0..20_000 {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        counts[(s % (w * h) as u64) as usize] += 1;
    }
    for b in 0..12 {
        let (x0, y0) = ((60 + b * 97 + 4 * k) % (w - 80), 100 + (b * 37) % (h - 340));
        for y in y0..y0 + 220 {
            for x in x0..x0 + 70 {
                if !(x * 7 + y * 13 + k).is_multiple_of(3) {
                    counts[y * w + x] += 2;
                }
            }
        }
    }
    counts
}

/// The RGB frame of the same scene: a static textured venue, and the 12 blobs as people in
/// clothes of their own colours (with a texture), where the event blobs are (both cameras share
/// their field of view), so that the RGB check, the box growth and the colours do their work.
fn rgb_frame(k: usize, (rw, rh): (usize, usize), (w, h): (usize, usize)) -> Vec<u8> {
    let mut rgb: Vec<u8> = (0..rw * rh)
        .flat_map(|i| {
            let v = (60 + (i * 31 + i / rw * 17) % 97) as u8;
            [v, v, v]
        })
        .collect();
    for b in 0..12usize {
        let (x0, y0) = ((60 + b * 97 + 4 * k) % (w - 80), 100 + (b * 37) % (h - 340));
        let colour = [
            (40 + b * 53 % 180) as u8,
            (200 - b * 31 % 160) as u8,
            (90 + b * 71 % 150) as u8,
        ];
        let (ry0, ry1) = (y0 * rh / h, (y0 + 220) * rh / h);
        for y in ry0..ry1 {
            for x in x0 * rw / w..(x0 + 70) * rw / w {
                let shade = ((x * 7 + y * 5) % 40) as u8;
                let p = &mut rgb[3 * (y * rw + x)..3 * (y * rw + x) + 3];
                for (c, &v) in p.iter_mut().zip(&colour) {
                    *c = v.saturating_add(shade);
                }
            }
        }
    }
    rgb
}

fn bench(c: &mut Criterion) {
    let (w, h) = (1280, 720);
    let frames: Vec<Vec<u16>> = (0..30).map(|k| frame(k, w, h)).collect();
    let config = DetectorConfig::default();
    let mut group = c.benchmark_group("tracker_1280x720");
    group.bench_function("baseline_sum_count_image", |b| {
        let mut k = 0;
        b.iter(|| {
            k = (k + 1) % frames.len();
            frames[k].iter().map(|&c| c as u64).sum::<u64>()
        })
    });
    group.bench_function("detect", |b| {
        let mut k = 0;
        b.iter(|| {
            k = (k + 1) % frames.len();
            detect(&frames[k], w, h, &config).len()
        })
    });
    group.bench_function("detect_and_track", |b| {
        let mut mot = MultiTracker::new(TrackingConfig::default());
        let (mut k, mut t) = (0, 0u64);
        b.iter(|| {
            k = (k + 1) % frames.len();
            t += 33_333;
            mot.update(t, &detect(&frames[k], w, h, &config));
            mot.confirmed().count()
        })
    });
    let (rw, rh) = (1280u32, 960u32);
    let pairs: Vec<(FramePairHeader, Vec<u8>)> = frames
        .iter()
        .enumerate()
        .map(|(k, counts)| {
            let mut header = FramePairHeader::zeroed();
            header.frame_id = k as u64;
            header.window_end_us = k as u64 * 33_333;
            let rgb = rgb_frame(k, (rw as usize, rh as usize), (w, h));
            let bytes: Vec<u8> = counts.iter().flat_map(|c| c.to_le_bytes()).collect();
            let mut payload = Vec::new();
            let rgb8 = PixelFormat::Rgb8 as u32;
            header.push_plane(
                &mut payload,
                PlaneKind::Rgb,
                ElementType::U8,
                3,
                rgb8,
                rw,
                rh,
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
        })
        .collect();
    group.bench_function("frame_pair_step_with_rgb_check", |b| {
        let mut tracker =
            ClassicalTracker::new(config, TrackingConfig::default()).with_rgb_confirmation(
                RgbConfirm::new(ConfirmSettings::default(), BoxMapping::SameView),
            );
        let mut k = 0;
        b.iter(|| {
            k = (k + 1) % pairs.len();
            let (header, payload) = &pairs[k];
            tracker
                .process(header, payload)
                .map(|t| t.count)
                .unwrap_or(0)
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
