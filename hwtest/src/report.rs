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

/// What a synchronized pair must meet to pass `evsbox calibrate sync-check`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyncLimits {
    /// Least share of frames (after the event camera started) paired with their edge.
    pub min_paired_share: f64,
    /// Most edges lost between the first and the last paired frame.
    pub max_missing_edges: u64,
    /// Most doubled rising edges.
    pub max_double_edges: u64,
    /// Largest p99 of the edge-interval jitter, µs.
    pub max_jitter_p99_us: f64,
    /// Largest drift of the RGB clock against the event clock, ppm (|value|).
    pub max_drift_ppm: f64,
}

impl Default for SyncLimits {
    fn default() -> Self {
        Self {
            min_paired_share: 0.99,
            max_missing_edges: 0,
            max_double_edges: 0,
            max_jitter_p99_us: 100.0,
            max_drift_ppm: 200.0,
        }
    }
}

/// A sync check's outcome in words.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SyncVerdict {
    /// True when every limit is met.
    pub pass: bool,
    /// One sentence: PASS or FAIL and the figures behind it.
    pub summary: String,
    /// Each limit missed: what was seen and what to check.
    pub problems: Vec<String>,
}

/// Judges `report` against `limits`.
pub fn verdict(report: &TriggerTimingReport, limits: &SyncLimits) -> SyncVerdict {
    let mut problems = Vec::new();
    let decided = report.paired + report.missing_edges;
    if report.paired == 0 {
        problems.push(format!(
            "no frame of {} was paired with a trigger edge: is the RGB camera's VSync wired to the event camera's trigger input, and is the input enabled?",
            report.frames
        ));
    } else {
        let share = report.paired as f64 / decided.max(1) as f64;
        if share < limits.min_paired_share || report.missing_edges > limits.max_missing_edges {
            problems.push(format!(
                "{} trigger edges lost mid-stream ({:.1} % of frames paired): check the trigger cable and its connectors, and that the RGB camera's strobe output stays enabled",
                report.missing_edges,
                100.0 * share
            ));
        }
    }
    if report.double_edges > limits.max_double_edges {
        problems.push(format!(
            "{} doubled trigger edges: the trigger line bounces or picks up noise — use a shielded cable and check its ground",
            report.double_edges
        ));
    }
    if report.jitter_us.p99 > limits.max_jitter_p99_us {
        problems.push(format!(
            "edge timing jitter p99 {:.1} µs over {:.0} µs: the trigger is not driven by the RGB camera's exposure (software trigger?)",
            report.jitter_us.p99, limits.max_jitter_p99_us
        ));
    }
    if report.clock_drift_ppm.abs() > limits.max_drift_ppm {
        problems.push(format!(
            "the RGB clock drifts {:.1} ppm against the event clock (over {:.0} ppm): check the RGB camera's frame-rate setting",
            report.clock_drift_ppm, limits.max_drift_ppm
        ));
    }
    let pass = problems.is_empty();
    let summary = format!(
        "{}: {} of {} frames paired with their trigger edge, {} lost, {} doubled; VSync → edge latency p50 {:.1} µs; jitter p99 {:.1} µs; clock drift {:.2} ppm",
        if pass { "PASS" } else { "FAIL" },
        report.paired,
        report.frames,
        report.missing_edges,
        report.double_edges,
        report.latency_us.p50,
        report.jitter_us.p99,
        report.clock_drift_ppm
    );
    SyncVerdict {
        pass,
        summary,
        problems,
    }
}
