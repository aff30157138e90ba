//! A simulated RGB + event camera pair: the RGB camera exposes at a nominal rate on its own
//! clock (which drifts against the event clock); each VSync reaches the event camera's Trigger
//! In after a latency with Gaussian jitter, and is sometimes lost or doubled; the event camera
//! may start after the RGB camera. Frames and edges reach the host with transfer latencies.
//! A simulated minute takes milliseconds: time is generated, not waited for.
//!
//! Owns: fault injection and the ground truth. Never: touches hardware.

use evsbox_capture::pairing::{FrameStamp, Pairer, Pairing, PairingConfig};

/// Faults and shape of a simulated run.
#[derive(Debug, Clone, Copy)]
pub struct SimulationConfig {
    /// Length of the run, minutes.
    pub minutes: f64,
    /// Frame rate, Hz.
    pub fps: f64,
    /// Mean VSync → edge latency, µs.
    pub latency_us: f64,
    /// Standard deviation of the latency, µs.
    pub jitter_us: f64,
    /// RGB clock drift against the event clock, ppm.
    pub drift_ppm: f64,
    /// Probability that an edge pair is lost.
    pub drop_rate: f64,
    /// Probability that a rising edge is doubled.
    pub double_rate: f64,
    /// The event camera starts this many seconds after the RGB camera.
    pub late_start_s: f64,
    /// Exposure (rising → falling edge), µs.
    pub exposure_us: f64,
    /// Random seed.
    pub seed: u64,
}

impl Default for SimulationConfig {
    fn default() -> Self {
        Self {
            minutes: 1.0,
            fps: 30.0,
            latency_us: 15.0,
            jitter_us: 2.0,
            drift_ppm: 0.0,
            drop_rate: 0.0,
            double_rate: 0.0,
            late_start_s: 0.0,
            exposure_us: 10_000.0,
            seed: 1,
        }
    }
}

/// What was injected, to compare the measurement with.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct GroundTruth {
    /// Frames exposed.
    pub frames: u64,
    /// Frames before the event camera started.
    pub frames_before_start: u64,
    /// Edge pairs dropped while both cameras ran.
    pub dropped_edges: u64,
    /// Extra rising edges.
    pub double_edges: u64,
}

/// One frame's measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTiming {
    /// Frame index.
    pub frame_id: u64,
    /// VSync → edge latency, µs (simulated truth).
    pub latency_us: f64,
    /// Edge interval minus the model's frame interval, µs.
    pub jitter_us: f64,
}

/// Everything a run measured.
#[derive(Debug, Clone)]
pub struct Measurement {
    /// Per-frame timing of paired frames.
    pub timings: Vec<FrameTiming>,
    /// Decisions of the pairer.
    pub decisions: Vec<Pairing>,
    /// Pairer counters.
    pub stats: evsbox_capture::pairing::PairingStats,
    /// What was injected.
    pub truth: GroundTruth,
}

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn gaussian(&mut self) -> f64 {
        let (u, v) = (self.next().max(1e-12), self.next());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// Runs the simulation through the capture daemon's pairer.
pub fn run(config: &SimulationConfig) -> Measurement {
    let mut rng = Rng(config.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let period_us = 1e6 / config.fps;
    let frames = (config.minutes * 60.0 * config.fps).round() as u64;
    let slope = 1.0 + config.drift_ppm * 1e-6;
    // the event clock reads 7.5 s when the RGB clock reads 0; the host clock is the RGB clock
    let event_offset_us = 7_500_000.0;
    let event_start_us = event_offset_us + config.late_start_s * 1e6;
    let mut pairer = Pairer::new(PairingConfig {
        frame_period_us: period_us as u64,
        expected_host_latency_us: 10_000,
        ..PairingConfig::default()
    });
    let mut truth = GroundTruth {
        frames,
        ..GroundTruth::default()
    };
    let mut vsync_event_clock = Vec::with_capacity(frames as usize);
    let mut decisions = Vec::new();
    for k in 0..frames {
        let device_t = k as f64 * period_us;
        let vsync = event_offset_us + slope * device_t;
        vsync_event_clock.push(vsync);
        let started = vsync >= event_start_us;
        if !started {
            truth.frames_before_start += 1;
        } else if rng.next() < config.drop_rate {
            truth.dropped_edges += 1;
        } else {
            let edge = vsync + config.latency_us + config.jitter_us * rng.gaussian();
            let edge = edge.max(0.0) as u64;
            // the event camera's buffers reach the host ~2 ms after the edge
            let edge_host = (edge as f64 - event_offset_us + 2_000.0) as u64;
            pairer.push_edge(edge, true, edge_host);
            if rng.next() < config.double_rate {
                truth.double_edges += 1;
                let extra = edge + 100 + (rng.next() * 1_400.0) as u64;
                pairer.push_edge(extra, true, edge_host + 100);
            }
            let falling = edge + config.exposure_us as u64;
            pairer.push_edge(falling, false, edge_host + config.exposure_us as u64);
        }
        // frames reach the host 12 ms ± 1 ms after exposure start
        let host = (device_t + 12_000.0 + 1_000.0 * (rng.next() - 0.5)) as u64;
        pairer.push_frame(FrameStamp {
            frame_id: k,
            device_t_us: device_t as u64,
            host_us: host,
        });
        pairer.advance_event_clock((vsync - 2.0 * period_us).max(0.0) as u64);
        pairer.poll(&mut decisions);
    }
    pairer.advance_event_clock(u64::MAX / 4);
    pairer.poll(&mut decisions);

    let mut timings = Vec::new();
    let mut previous: Option<(u64, u64)> = None;
    let stats = pairer.stats();
    let fitted_slope = 1.0 + stats.drift_ppm * 1e-6;
    for d in &decisions {
        if let Pairing::Paired {
            frame_id,
            edge_t_us,
        } = *d
        {
            let latency = edge_t_us as f64 - vsync_event_clock[frame_id as usize];
            let jitter = match previous {
                Some((f0, e0)) if f0 + 1 == frame_id => {
                    (edge_t_us as f64 - e0 as f64) - fitted_slope * period_us
                }
                _ => f64::NAN,
            };
            if jitter.is_finite() {
                timings.push(FrameTiming {
                    frame_id,
                    latency_us: latency,
                    jitter_us: jitter,
                });
            }
            previous = Some((frame_id, edge_t_us));
        } else {
            previous = None;
        }
    }
    Measurement {
        timings,
        decisions,
        stats,
        truth,
    }
}
