//! Frame ↔ trigger pairing throughput: frames paired per second by the online pairer (with
//! drift refits), beside a baseline that only pushes and drops the same inputs, in one run.

use std::time::Duration;

use criterion::{Criterion, Throughput};
use evsbox_capture::pairing::{FrameStamp, Pairer, PairingConfig};

const FRAMES: u64 = 30 * 60 * 10; // ten minutes at 30 Hz

fn run(pair: bool) -> u64 {
    let mut pairer = Pairer::new(PairingConfig {
        expected_host_latency_us: 10_000,
        ..PairingConfig::default()
    });
    let mut out = Vec::new();
    let mut decided = 0u64;
    for k in 0..FRAMES {
        let device = k * 33_333;
        let edge = 5_000_000 + (device as f64 * 1.00005) as u64;
        pairer.push_edge(edge, true, device + 2_000);
        pairer.push_edge(edge + 10_000, false, device + 12_000);
        pairer.push_frame(FrameStamp {
            frame_id: k,
            device_t_us: device,
            host_us: device + 12_000,
        });
        pairer.advance_event_clock(edge.saturating_sub(70_000));
        if pair {
            pairer.poll(&mut out);
            decided += out.len() as u64;
            out.clear();
        }
    }
    decided
}

fn main() {
    let mut criterion = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();
    let mut group = criterion.benchmark_group("pairing_10min_30Hz");
    group.throughput(Throughput::Elements(FRAMES));
    group.bench_function("pair", |b| b.iter(|| run(true)));
    group.bench_function("baseline_push_only", |b| b.iter(|| run(false)));
    group.finish();
    criterion.final_summary();
}
