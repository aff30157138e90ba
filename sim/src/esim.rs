//! ESIM-style event generation (Rebecq et al., CoRL 2018): each pixel keeps the log intensity
//! at its last event; whenever the rendered log intensity has moved by a contrast threshold
//! since then, it fires one event per threshold crossed, timed by linear interpolation between
//! the two samples. Thresholds vary per pixel, a refractory period suppresses bursts, and
//! background-activity noise fires at random pixels.
//!
//! Owns: per-pixel reference levels and the noise process. Never: rendering or encoding; the
//! caller gives it samples of log intensity and gets `CdEvent`s in time order.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};
use serde::{Deserialize, Serialize};

use evsbox_evt::codec::{CdEvent, Polarity};

/// Sensor parameters of the simulated event camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EsimConfig {
    /// Mean contrast threshold (log intensity) of ON events.
    pub threshold_on: f32,
    /// Mean contrast threshold of OFF events.
    pub threshold_off: f32,
    /// Standard deviation of the per-pixel thresholds.
    pub threshold_sigma: f32,
    /// No second event from a pixel within this time, µs.
    pub refractory_us: u32,
    /// Background-activity rate per pixel, Hz.
    pub noise_rate_hz: f64,
}

impl Default for EsimConfig {
    fn default() -> Self {
        Self {
            threshold_on: 0.25,
            threshold_off: 0.25,
            threshold_sigma: 0.03,
            refractory_us: 100,
            noise_rate_hz: 0.05,
        }
    }
}

/// Log of linear intensity, offset so that black does not go to −∞.
pub fn log_intensity(linear: f32) -> f32 {
    (linear.max(0.0) + 0.01).ln()
}

/// The simulator state of one sensor.
pub struct EventSimulator {
    width: usize,
    height: usize,
    config: EsimConfig,
    threshold_on: Vec<f32>,
    threshold_off: Vec<f32>,
    reference: Vec<f32>,
    last_sample: Vec<f32>,
    last_event_us: Vec<u64>,
    last_time_us: u64,
    rng: ChaCha8Rng,
    pending: Vec<CdEvent>,
}

impl EventSimulator {
    /// A sensor of `width`×`height` whose pixels start at `initial` log intensity at `t_us`.
    pub fn new(
        width: usize,
        height: usize,
        config: EsimConfig,
        initial: &[f32],
        t_us: u64,
        seed: u64,
    ) -> Self {
        assert_eq!(initial.len(), width * height, "one initial level per pixel");
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut thresholds = |mean: f32| -> Vec<f32> {
            // Invariant: sigma ≥ 0 is checked by the caller's config validation; fall back to
            // a zero spread rather than fail.
            let spread = Normal::new(mean, config.threshold_sigma.max(0.0))
                .unwrap_or_else(|_| Normal::new(mean, 0.0).expect("zero spread is valid"));
            (0..width * height)
                .map(|_| spread.sample(&mut rng).max(0.05))
                .collect()
        };
        let threshold_on = thresholds(config.threshold_on);
        let threshold_off = thresholds(config.threshold_off);
        Self {
            width,
            height,
            config,
            threshold_on,
            threshold_off,
            reference: initial.to_vec(),
            last_sample: initial.to_vec(),
            last_event_us: vec![0; width * height],
            last_time_us: t_us,
            rng,
            pending: Vec::new(),
        }
    }

    /// Feeds new log-intensity samples at `t_us` for the listed pixels (pixels not listed did
    /// not change since the last sample) and appends the events of (last sample, `t_us`], in
    /// time order, to `out`.
    pub fn step(&mut self, t_us: u64, pixels: &[(usize, f32)], out: &mut Vec<CdEvent>) {
        let t0 = self.last_time_us;
        let span = t_us.saturating_sub(t0) as f64;
        self.pending.clear();
        for &(i, level) in pixels {
            let old = self.last_sample[i];
            self.last_sample[i] = level;
            let delta = level - old;
            if delta == 0.0 {
                continue;
            }
            let (x, y) = ((i % self.width) as u16, (i / self.width) as u16);
            loop {
                let gap = level - self.reference[i];
                let (polarity, step) = if gap >= self.threshold_on[i] {
                    (Polarity::On, self.threshold_on[i])
                } else if -gap >= self.threshold_off[i] {
                    (Polarity::Off, -self.threshold_off[i])
                } else {
                    break;
                };
                self.reference[i] += step;
                let fraction = ((self.reference[i] - old) / delta).clamp(0.0, 1.0) as f64;
                let t_event = t0 + (fraction * span).round() as u64;
                let t_event = t_event.clamp(t0 + 1, t_us.max(t0 + 1));
                // The refractory period drops the event; the reference still moves on, as in
                // a real pixel whose comparator is reset after the dead time.
                if self.last_event_us[i] != 0
                    && t_event < self.last_event_us[i] + self.config.refractory_us as u64
                {
                    continue;
                }
                self.last_event_us[i] = t_event;
                self.pending.push(CdEvent {
                    t_us: t_event,
                    x,
                    y,
                    polarity,
                });
            }
        }
        self.add_noise(t0, t_us);
        self.pending
            .sort_by_key(|e| (e.t_us, e.y, e.polarity as u8, e.x));
        out.extend_from_slice(&self.pending);
        self.last_time_us = t_us;
    }

    fn add_noise(&mut self, t0: u64, t1: u64) {
        let pixels = (self.width * self.height) as f64;
        let mean = self.config.noise_rate_hz * pixels * (t1.saturating_sub(t0)) as f64 * 1e-6;
        if mean <= 0.0 || t1 <= t0 {
            return;
        }
        let count = match Poisson::new(mean) {
            Ok(p) => p.sample(&mut self.rng) as usize,
            Err(_) => 0,
        };
        for _ in 0..count {
            let i = self.rng.random_range(0..self.width * self.height);
            let t = self.rng.random_range(t0 + 1..=t1);
            let polarity = if self.rng.random_bool(0.5) {
                Polarity::On
            } else {
                Polarity::Off
            };
            self.pending.push(CdEvent {
                t_us: t,
                x: (i % self.width) as u16,
                y: (i / self.width) as u16,
                polarity,
            });
        }
    }

    /// Sensor size.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quiet() -> EsimConfig {
        EsimConfig {
            threshold_sigma: 0.0,
            noise_rate_hz: 0.0,
            refractory_us: 0,
            ..EsimConfig::default()
        }
    }

    #[test]
    fn a_step_of_three_thresholds_fires_three_on_events_in_order() {
        let mut sim = EventSimulator::new(2, 1, quiet(), &[0.0, 0.0], 1000, 1);
        let mut out = Vec::new();
        sim.step(2000, &[(1, 0.76)], &mut out);
        assert_eq!(out.len(), 3);
        assert!(out.iter().all(|e| e.x == 1 && e.polarity == Polarity::On));
        // Crossings at 0.25, 0.5, 0.75 of a ramp to 0.76 over 1000 µs.
        let times: Vec<u64> = out.iter().map(|e| e.t_us).collect();
        assert_eq!(times, vec![1329, 1658, 1987]);
        out.clear();
        sim.step(3000, &[(1, 0.0)], &mut out);
        assert_eq!(out.len(), 3);
        assert!(out.iter().all(|e| e.polarity == Polarity::Off));
    }

    #[test]
    fn sub_threshold_changes_accumulate_across_samples() {
        let mut sim = EventSimulator::new(1, 1, quiet(), &[0.0], 0, 1);
        let mut out = Vec::new();
        for k in 1..=10 {
            sim.step(k * 100, &[(0, 0.03 * k as f32)], &mut out);
        }
        assert_eq!(out.len(), 1, "0.30 total crosses the 0.25 threshold once");
        assert!(out[0].t_us > 800 && out[0].t_us <= 900);
    }

    #[test]
    fn refractory_period_drops_bursts() {
        let config = EsimConfig {
            refractory_us: 500,
            ..quiet()
        };
        let mut sim = EventSimulator::new(1, 1, config, &[0.0], 0, 1);
        let mut out = Vec::new();
        sim.step(100, &[(0, 1.3)], &mut out);
        assert_eq!(out.len(), 1, "five crossings within 100 µs, one survives");
    }

    #[test]
    fn noise_rate_matches_the_configuration() {
        let config = EsimConfig {
            noise_rate_hz: 2.0,
            ..quiet()
        };
        let mut sim = EventSimulator::new(100, 100, config, &vec![0.0; 10_000], 0, 9);
        let mut out = Vec::new();
        for k in 1..=100 {
            sim.step(k * 10_000, &[], &mut out);
        }
        // 2 Hz × 10 000 px × 1 s = 20 000 expected; Poisson spread is ±141.
        assert!(
            (19_400..20_600).contains(&out.len()),
            "{} noise events",
            out.len()
        );
        assert!(out.windows(2).all(|w| w[0].t_us <= w[1].t_us));
    }
}
