//! The holder association's cost per query (issue #22's budget: ≤ 2 ms with 30 tracks in
//! view): the phone's 10 s VIO path at 20 Hz (200 samples, the API's most) fitted against 30
//! tracks of 10 s at 30 Hz, against the cost of fitting one track in the same run.

use criterion::{criterion_group, criterion_main, Criterion};
use evsbox_vision::holder::{
    associate, fit_track, AssociationSettings, PhoneSample, TrackHistory, TrackSample,
};
use nalgebra::Vector2;

fn track(k: usize) -> Vec<TrackSample> {
    let (mut p, mut h) = (Vector2::new(k as f64, 0.0), k as f64);
    (0..300u64)
        .map(|i| {
            let s = TrackSample {
                t_us: i * 33_333,
                floor: p,
            };
            h += 0.02 * ((i as f64) * 0.01 * (k + 1) as f64).sin();
            p += Vector2::new(h.cos(), h.sin()) * 0.04;
            s
        })
        .collect()
}

fn association(c: &mut Criterion) {
    let tracks: Vec<Vec<TrackSample>> = (0..30).map(track).collect();
    let histories: Vec<TrackHistory> = tracks
        .iter()
        .enumerate()
        .map(|(id, samples)| TrackHistory {
            id: id as u64,
            samples,
            sigma_m: 0.15,
        })
        .collect();
    let phone: Vec<PhoneSample> = (0..200u64)
        .map(|i| {
            let t_us = i * 50_000 + 1_000;
            let floor = evsbox_vision::holder::position_at(&tracks[7], t_us, 100_000)
                .unwrap_or(tracks[7][299].floor);
            PhoneSample { t_us, floor }
        })
        .collect();
    let settings = AssociationSettings::default();
    c.bench_function("holder: fit one track (baseline)", |b| {
        b.iter(|| fit_track(&phone, &histories[0], &settings))
    });
    c.bench_function("holder: associate among 30 tracks", |b| {
        b.iter(|| associate(&phone, &histories, &settings))
    });
}

criterion_group!(benches, association);
criterion_main!(benches);
