//! Event image + 5×5 blur at 1280×720 with 1 M events per frame, beside OpenCV's GaussianBlur
//! of the same image in the same run (one core). Target: < 3 ms per frame. Events uniformly
//! spread over the sensor (the worst case for the cache) and clustered on moving objects.

use std::time::Duration;

use criterion::Criterion;
use evsbox_preprocess::event_image::EventImage;
use evsbox_schemas::capture_to_preprocess::{PackedEvent, Polarity};
use evsbox_vision::opencv_backend::gaussian_blur_f32;

fn main() {
    let (w, h) = (1280usize, 720usize);
    let mut state = 11u64;
    let events: Vec<PackedEvent> = (0..1_000_000u32)
        .map(|i| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let x = (state % w as u64) as u16;
            let y = ((state >> 20) % h as u64) as u16;
            PackedEvent::cd(
                i / 100,
                x,
                y,
                if state & 1 == 0 {
                    Polarity::On
                } else {
                    Polarity::Off
                },
            )
        })
        .collect();
    // the same count clustered on 24 people-sized moving objects, as a venue produces
    let clustered: Vec<PackedEvent> = (0..1_000_000u32)
        .map(|i| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let blob = (state % 24) as u16;
            let x = (blob * 53 + (state >> 8) as u16 % 60) % w as u16;
            let y = (blob * 29 + (state >> 24) as u16 % 120) % h as u16;
            PackedEvent::cd(
                i / 100,
                x,
                y,
                if state & 1 == 0 {
                    Polarity::On
                } else {
                    Polarity::Off
                },
            )
        })
        .collect();
    let mut image = EventImage::new(w, h);
    let mut criterion = Criterion::default()
        .sample_size(30)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3))
        .configure_from_args();
    let mut group = criterion.benchmark_group("event_image_1280x720_1M_events");
    group.bench_function("evsbox/accumulate+blur5", |b| {
        b.iter(|| {
            image.clear();
            image.accumulate(0, &events, 0, u64::MAX);
            image.finish_blurred(5);
            std::hint::black_box(&image.signed);
        })
    });
    group.bench_function("evsbox/accumulate+blur5_clustered", |b| {
        b.iter(|| {
            image.clear();
            image.accumulate(0, &clustered, 0, u64::MAX);
            image.finish_blurred(5);
            std::hint::black_box(&image.signed);
        })
    });
    group.bench_function("evsbox/accumulate_only", |b| {
        b.iter(|| {
            image.clear();
            image.accumulate(0, &events, 0, u64::MAX);
            std::hint::black_box(&image.signed);
        })
    });
    image.clear();
    image.accumulate(0, &events, 0, u64::MAX);
    image.finish();
    let accumulated = image.signed.clone();
    group.bench_function("evsbox/blur5_only", |b| {
        b.iter(|| {
            image.signed.copy_from_slice(&accumulated);
            image.blur(5);
            std::hint::black_box(&image.signed);
        })
    });
    group.bench_function("opencv/GaussianBlur5", |b| {
        b.iter(|| std::hint::black_box(gaussian_blur_f32(&accumulated, w, h, 5).unwrap()))
    });
    group.finish();
    criterion.final_summary();
}
