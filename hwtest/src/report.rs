//! The trigger-timing report (JSON): keys `frames`, `paired`, `unmatched_frames`,
//! `missing_edges`, `double_edges`, `latency_us` {p50, p99, max}, `jitter_us` {p50, p99, max}
//! (absolute values), `clock_drift_ppm`, plus what the run was.
//!
//! Owns: the report's shape and statistics. Never: interprets hardware.

use evsbox_capture::pairing::Pairing;
use serde::Serialize;

use crate::simulation::Measurement;

/// Percentiles of a quantity.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Spread {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
}

/// Percentiles of `values` (0 when empty).
pub fn spread(mut values: Vec<f64>) -> Spread {
    if values.is_empty() {
        return Spread {
            p50: 0.0,
            p99: 0.0,
            max: 0.0,
        };
    }
    values.sort_by(|a, b| a.total_cmp(b));
    let at = |p: f64| values[((values.len() - 1) as f64 * p).round() as usize];
    Spread {
        p50: at(0.5),
        p99: at(0.99),
        max: values[values.len() - 1],
    }
}

/// The report.
#[derive(Debug, Clone, Serialize)]
pub struct TriggerTimingReport {
    /// "simulate" or "device".
    pub mode: String,
    /// Frames decided.
    pub frames: u64,
    /// Frames paired with an edge.
    pub paired: u64,
    /// Frames without an edge (including before the event camera started).
    pub unmatched_frames: u64,
    /// Unpaired frames between the first and the last paired frame: edges lost mid-stream.
    pub missing_edges: u64,
    /// Rising edges right behind another.
    pub double_edges: u64,
    /// VSync → edge latency, µs.
    pub latency_us: Spread,
    /// |edge interval − frame interval|, µs.
    pub jitter_us: Spread,
    /// Estimated drift of the RGB clock against the event clock, ppm.
    pub clock_drift_ppm: f64,
    /// Busy threads that loaded the CPU during the run.
    pub cpu_load_threads: usize,
    /// Minutes measured.
    pub minutes: f64,
}

/// Builds the report of a measurement.
pub fn build(
    measurement: &Measurement,
    mode: &str,
    minutes: f64,
    cpu_load_threads: usize,
) -> TriggerTimingReport {
    let first = measurement
        .decisions
        .iter()
        .position(|d| matches!(d, Pairing::Paired { .. }));
    let last = measurement
        .decisions
        .iter()
        .rposition(|d| matches!(d, Pairing::Paired { .. }));
    let missing_edges = match (first, last) {
        (Some(a), Some(b)) => measurement.decisions[a..=b]
            .iter()
            .filter(|d| matches!(d, Pairing::Unpaired { .. }))
            .count() as u64,
        _ => 0,
    };
    let stats = measurement.stats;
    TriggerTimingReport {
        mode: mode.to_string(),
        frames: stats.frames,
        paired: stats.paired,
        unmatched_frames: stats.unmatched_frames,
        missing_edges,
        double_edges: stats.double_edges,
        latency_us: spread(measurement.timings.iter().map(|t| t.latency_us).collect()),
        jitter_us: spread(
            measurement
                .timings
                .iter()
                .map(|t| t.jitter_us.abs())
                .collect(),
        ),
        clock_drift_ppm: stats.drift_ppm,
        cpu_load_threads,
        minutes,
    }
}
