//! Feature extraction and matching on this machine, XFeat against ORB in the same run:
//! extraction at 640×480 and 1280×720 (rendered synthetic-world-like texture), and matching
//! 2 000 × 2 000 descriptors (cosine GEMM for XFeat, brute-force Hamming for ORB). XFeat runs
//! when `.evsbox/models/xfeat/xfeat.onnx` exists (`evsbox models install xfeat`), with the
//! intra-op threads of `EVSBOX_BENCH_THREADS` (default 2).

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};

use evsbox_vision::features::{
    DescriptorKind, DescriptorMatcher, Descriptors, FeatureExtractor, GrayImage, HammingMatcher,
    OrbExtractor,
};
use evsbox_vision::onnx_runtime::OnnxRuntime;
use evsbox_vision::xfeat::{CosineMatcher, XFeatExtractor};

fn texture(w: usize, h: usize) -> Vec<u8> {
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let mut img = vec![120u8; w * h];
    for _ in 0..(w * h / 600) {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        let (x0, y0) = ((s % w as u64) as usize, ((s >> 20) % h as u64) as usize);
        let (rw, rh, v) = (
            3 + (s >> 40) as usize % 25,
            3 + (s >> 48) as usize % 25,
            (s >> 56) as u8,
        );
        for y in y0..(y0 + rh).min(h) {
            for x in x0..(x0 + rw).min(w) {
                img[y * w + x] = v;
            }
        }
    }
    img
}

fn xfeat() -> Option<XFeatExtractor> {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.evsbox/models/xfeat/xfeat.onnx");
    let threads = std::env::var("EVSBOX_BENCH_THREADS")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(2);
    match OnnxRuntime::get(None)
        .map_err(|e| e.to_string())
        .and_then(|rt| XFeatExtractor::open(rt, &model, threads, 2000).map_err(|e| e.to_string()))
    {
        Ok(x) => Some(x),
        Err(e) => {
            eprintln!("XFeat not benchmarked: {e}");
            None
        }
    }
}

fn extraction(c: &mut Criterion) {
    let mut orb = OrbExtractor::new(2000).unwrap();
    let mut xfeat = xfeat();
    for (w, h) in [(640usize, 480usize), (1280, 720)] {
        let img = texture(w, h);
        let image = GrayImage::new(w, h, &img).unwrap();
        let mut group = c.benchmark_group(format!("extract_{w}x{h}"));
        group.sample_size(10);
        group.bench_function("orb_2000", |b| {
            b.iter(|| orb.extract(&image).unwrap().keypoints.len())
        });
        if let Some(x) = xfeat.as_mut() {
            group.bench_function("xfeat_2000", |b| {
                b.iter(|| x.extract(&image).unwrap().keypoints.len())
            });
        }
        group.finish();
    }
}

fn matching(c: &mut Criterion) {
    let mut s = 1u64;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    };
    let mut orb = (
        Descriptors::empty(DescriptorKind::Orb),
        Descriptors::empty(DescriptorKind::Orb),
    );
    let mut xf = (
        Descriptors::empty(DescriptorKind::XFeat),
        Descriptors::empty(DescriptorKind::XFeat),
    );
    for set in [&mut orb.0, &mut orb.1] {
        for _ in 0..2000 {
            let d: Vec<u8> = (0..32).map(|_| next() as u8).collect();
            set.push(&d);
        }
    }
    for set in [&mut xf.0, &mut xf.1] {
        for _ in 0..2000 {
            let mut v: Vec<f32> = (0..64)
                .map(|_| (next() % 2001) as f32 / 1000.0 - 1.0)
                .collect();
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.iter_mut().for_each(|x| *x /= n);
            set.push(&v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>());
        }
    }
    let mut group = c.benchmark_group("match_2000x2000");
    group.sample_size(10);
    group.bench_function("orb_hamming_ratio_mutual", |b| {
        b.iter(|| {
            HammingMatcher::default()
                .match_sets(&orb.0, &orb.1)
                .unwrap()
                .len()
        })
    });
    group.bench_function("xfeat_cosine_mutual", |b| {
        b.iter(|| {
            CosineMatcher::default()
                .match_sets(&xf.0, &xf.1)
                .unwrap()
                .len()
        })
    });
    group.finish();
}

criterion_group!(benches, extraction, matching);
criterion_main!(benches);
