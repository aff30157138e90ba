//! Per-frame cost of the classical tracker at the paper's resolution (1280×720 count image,
//! 12 walking blobs and background noise): detection alone, and detection + multi-object
//! tracking, against the baseline of one pass that sums the count image (the least any
//! detector on this plane must read). The paper's GPU tracker takes 14.8 ms per frame.

use criterion::{criterion_group, criterion_main, Criterion};

use evsbox_tracker::detect::{detect, DetectorConfig};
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
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
