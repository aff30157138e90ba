//! Frame ↔ trigger pairing: every RGB exposure appears in the event stream as a rising (then a
//! falling) EXT_TRIGGER edge; this matches each RGB frame to its rising edge on the event
//! clock.
//!
//! The model is `edge_t_us = offset + (1 + drift) · device_t_us`, estimated online by a
//! robust fit over recent pairs (median of offsets, median-of-slopes drift, residual gating).
//! Timing alone cannot tell which edge belongs to which frame (any shift by whole frame
//! periods fits a periodic signal equally well), so the model is bootstrapped from host
//! arrival times: a frame and its edge reach the host within half a frame period of each
//! other once the expected delivery latency (`expected_host_latency_us`, frame arrival minus
//! edge arrival) is taken off. That copes with the event camera starting before the RGB
//! camera or after it, and with edges missing at the start. A frame is paired only with a rising edge
//! within the tolerance of its prediction and never with an edge already taken; a frame
//! without one is reported unpaired, never paired wrongly. Extra rising edges close to a
//! matched one are counted as double edges.
//!
//! Owns: the association and the clock model. Never: reads clocks itself (times are given),
//! or decides before the event clock has passed the frame's tolerance window.

use std::collections::VecDeque;

/// Settings.
#[derive(Debug, Clone, Copy)]
pub struct PairingConfig {
    /// Nominal frame period, µs (30 Hz → 33 333).
    pub frame_period_us: u64,
    /// A rising edge is accepted within this distance of the prediction, µs.
    pub tolerance_us: u64,
    /// Two rising edges closer than this are a double edge, µs.
    pub double_edge_window_us: u64,
    /// Pairs kept for the fit.
    pub fit_window: usize,
    /// Frames used to bootstrap the offset.
    pub bootstrap_frames: usize,
    /// Host arrival of a frame minus host arrival of its rising edge, µs (exposure, readout
    /// and transfer of the frame against the event camera's buffering).
    pub expected_host_latency_us: i64,
}

impl Default for PairingConfig {
    fn default() -> Self {
        Self {
            frame_period_us: 33_333,
            tolerance_us: 4_000,
            double_edge_window_us: 2_000,
            fit_window: 256,
            bootstrap_frames: 8,
            expected_host_latency_us: 0,
        }
    }
}

/// A frame waiting for its edge.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameStamp {
    /// Camera frame id.
    pub frame_id: u64,
    /// Camera's exposure-start timestamp, µs on its own clock.
    pub device_t_us: u64,
    /// Host monotonic clock when the frame arrived, µs.
    pub host_us: u64,
}

/// The decision for one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pairing {
    /// Its rising edge, on the event clock.
    Paired {
        /// frame id
        frame_id: u64,
        /// edge time, µs
        edge_t_us: u64,
    },
    /// No edge could be matched (missing edge, or before the clock model exists).
    Unpaired {
        /// frame id
        frame_id: u64,
    },
}

/// Counters for the heartbeat and the hwtest report.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct PairingStats {
    /// Frames decided.
    pub frames: u64,
    /// Frames paired.
    pub paired: u64,
    /// Frames without an edge.
    pub unmatched_frames: u64,
    /// Rising edges close behind another rising edge.
    pub double_edges: u64,
    /// Rising edges that matched no frame (not counted as double).
    pub extra_edges: u64,
    /// Rising edges seen.
    pub rising_edges: u64,
    /// Falling edges seen.
    pub falling_edges: u64,
    /// Current offset estimate, µs (event clock minus device clock at device time 0).
    pub offset_us: f64,
    /// Current drift estimate, parts per million.
    pub drift_ppm: f64,
}

/// Online pairer.
#[derive(Debug, Clone)]
pub struct Pairer {
    config: PairingConfig,
    /// (event time, taken, host arrival µs)
    edges: VecDeque<(u64, bool, u64)>,
    frames: VecDeque<FrameStamp>,
    pairs: VecDeque<(u64, u64)>,
    model: Option<(f64, f64)>,
    last_rising: Option<u64>,
    event_clock_us: u64,
    stats: PairingStats,
}

// Not `evsbox_vision::stats::median`: the capture daemon must not link OpenCV for one sort.
fn median(values: &mut [f64]) -> f64 {
    values.sort_by(|a, b| a.total_cmp(b));
    let n = values.len();
    if n == 0 {
        0.0
    } else if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    }
}

impl Pairer {
    /// A pairer with `config`.
    pub fn new(config: PairingConfig) -> Self {
        Self {
            config,
            edges: VecDeque::new(),
            frames: VecDeque::new(),
            pairs: VecDeque::new(),
            model: None,
            last_rising: None,
            event_clock_us: 0,
            stats: PairingStats::default(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> PairingStats {
        self.stats
    }

    /// Predicted edge time of a device timestamp, when the model exists.
    pub fn predict(&self, device_t_us: u64) -> Option<f64> {
        self.model
            .map(|(offset, slope)| offset + slope * device_t_us as f64)
    }

    /// A trigger edge from the event stream (in time order), with the host time at which the
    /// USB buffer holding it arrived.
    pub fn push_edge(&mut self, t_us: u64, rising: bool, host_us: u64) {
        self.event_clock_us = self.event_clock_us.max(t_us);
        if !rising {
            self.stats.falling_edges += 1;
            return;
        }
        self.stats.rising_edges += 1;
        let double = self
            .last_rising
            .is_some_and(|last| t_us - last < self.config.double_edge_window_us);
        self.last_rising = Some(t_us);
        if double {
            self.stats.double_edges += 1;
            return;
        }
        self.edges.push_back((t_us, false, host_us));
    }

    /// Advances the event clock without an edge (e.g. from CD event times).
    pub fn advance_event_clock(&mut self, t_us: u64) {
        self.event_clock_us = self.event_clock_us.max(t_us);
    }

    /// A frame from the RGB camera (in frame order).
    pub fn push_frame(&mut self, frame: FrameStamp) {
        self.frames.push_back(frame);
    }

    /// Decides every frame whose tolerance window the event clock has passed.
    pub fn poll(&mut self, out: &mut Vec<Pairing>) {
        if self.model.is_none() {
            self.bootstrap();
            if self.model.is_none() {
                // Without a model only frames that can no longer be bootstrapped are decided.
                while self.frames.len() > 4 * self.config.bootstrap_frames {
                    if let Some(f) = self.frames.pop_front() {
                        self.decide_unpaired(f.frame_id, out);
                    }
                }
                return;
            }
        }
        while let Some(&frame) = self.frames.front() {
            let Some(predicted) = self.predict(frame.device_t_us) else {
                break;
            };
            if (self.event_clock_us as f64) < predicted + self.config.tolerance_us as f64 {
                break;
            }
            self.frames.pop_front();
            self.decide(frame, predicted, out);
        }
        self.drop_old_edges();
    }

    fn decide_unpaired(&mut self, frame_id: u64, out: &mut Vec<Pairing>) {
        self.stats.frames += 1;
        self.stats.unmatched_frames += 1;
        out.push(Pairing::Unpaired { frame_id });
    }

    fn decide(&mut self, frame: FrameStamp, predicted: f64, out: &mut Vec<Pairing>) {
        let tolerance = self.config.tolerance_us as f64;
        let best = self
            .edges
            .iter()
            .enumerate()
            .filter(|(_, (_, taken, _))| !taken)
            .map(|(i, (t, _, _))| (i, (*t as f64 - predicted).abs()))
            .filter(|(_, d)| *d <= tolerance)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match best {
            Some((i, _)) => {
                self.edges[i].1 = true;
                let edge = self.edges[i].0;
                self.stats.frames += 1;
                self.stats.paired += 1;
                self.pairs.push_back((frame.device_t_us, edge));
                if self.pairs.len() > self.config.fit_window {
                    self.pairs.pop_front();
                }
                self.refit();
                out.push(Pairing::Paired {
                    frame_id: frame.frame_id,
                    edge_t_us: edge,
                });
            }
            None => self.decide_unpaired(frame.frame_id, out),
        }
    }

    /// Edges far behind the event clock can match no future frame: count the unmatched ones.
    fn drop_old_edges(&mut self) {
        let horizon = self.config.tolerance_us + 4 * self.config.frame_period_us;
        while let Some(&(t, taken, _)) = self.edges.front() {
            if t + horizon > self.event_clock_us {
                break;
            }
            if !taken {
                self.stats.extra_edges += 1;
            }
            self.edges.pop_front();
        }
    }

    /// Matches the first frames to the edge that arrived at the host when the frame's
    /// arrival, less the expected latency, says it should (within half a period); the median
    /// of those offsets starts the model when most frames agree on it.
    fn bootstrap(&mut self) {
        let n = self.config.bootstrap_frames;
        if self.frames.len() < n || self.edges.is_empty() {
            return;
        }
        let half_period = self.config.frame_period_us as f64 / 2.0;
        let mut offsets: Vec<f64> = Vec::new();
        for f in self.frames.iter().take(n) {
            let expected_edge_host = f.host_us as f64 - self.config.expected_host_latency_us as f64;
            let nearest = self
                .edges
                .iter()
                .map(|(t, _, h)| (*t, (*h as f64 - expected_edge_host).abs()))
                .filter(|(_, d)| *d < half_period)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((t, _)) = nearest {
                offsets.push(t as f64 - f.device_t_us as f64);
            }
        }
        if offsets.len() * 2 < n {
            return;
        }
        let offset = median(&mut offsets.clone());
        let agreeing = offsets
            .iter()
            .filter(|o| (**o - offset).abs() <= self.config.tolerance_us as f64)
            .count();
        if agreeing * 2 >= n {
            self.model = Some((offset, 1.0));
            self.stats.offset_us = offset;
        }
    }

    /// Robust refit: median slope of pairs far enough apart, then median offset.
    fn refit(&mut self) {
        let pairs: Vec<(f64, f64)> = self
            .pairs
            .iter()
            .map(|&(d, e)| (d as f64, e as f64))
            .collect();
        let mut slope = self.model.map_or(1.0, |m| m.1);
        if pairs.len() >= 8 {
            let half = pairs.len() / 2;
            let mut slopes: Vec<f64> = (0..half)
                .filter_map(|i| {
                    let (a, b) = (pairs[i], pairs[i + half]);
                    let dx = b.0 - a.0;
                    (dx > 0.0).then(|| (b.1 - a.1) / dx)
                })
                .collect();
            if !slopes.is_empty() {
                slope = median(&mut slopes);
            }
        }
        let mut offsets: Vec<f64> = pairs.iter().map(|(d, e)| e - slope * d).collect();
        let offset = median(&mut offsets);
        self.model = Some((offset, slope));
        self.stats.offset_us = offset;
        self.stats.drift_ppm = (slope - 1.0) * 1e6;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Edges reach the host 2 ms after they happen (event clock = host clock + 3.9 s), frames
    /// 12 ms after their exposure start: the expected latency is 10 ms.
    fn run(
        frames: &[(u64, u64)],
        edges: &[u64],
        device_to_host: i64,
    ) -> (Vec<Pairing>, PairingStats) {
        let config = PairingConfig {
            expected_host_latency_us: 10_000,
            ..PairingConfig::default()
        };
        let mut pairer = Pairer::new(config);
        for &e in edges {
            let host = e - 3_900_000 + 2_000;
            pairer.push_edge(e, true, host);
            pairer.push_edge(e + 10_000, false, host + 10_000);
        }
        for &(id, d) in frames {
            let host = (d as i64 + device_to_host + 12_000) as u64;
            pairer.push_frame(FrameStamp {
                frame_id: id,
                device_t_us: d,
                host_us: host,
            });
        }
        pairer.advance_event_clock(u64::MAX / 4);
        let mut out = Vec::new();
        pairer.poll(&mut out);
        (out, pairer.stats())
    }

    #[test]
    fn pairs_with_offset_and_reports_a_missing_edge() {
        // device clock starts at 1 s, event clock at 5 s: offset 4 s; edge of frame 3 missing
        let frames: Vec<(u64, u64)> = (0..20).map(|k| (k, 1_000_000 + k * 33_333)).collect();
        let edges: Vec<u64> = (0..20)
            .filter(|k| *k != 3)
            .map(|k| 5_000_000 + 20 + k * 33_333)
            .collect();
        // device → host: +100 ms + 20 µs VSync→edge latency folded in: host of exposure start
        // equals edge host time minus the 2 ms event buffering
        let (out, stats) = run(&frames, &edges, 5_000_020 - 3_900_000 - 1_000_000);
        assert_eq!(out.len(), 20);
        assert_eq!(out[3], Pairing::Unpaired { frame_id: 3 });
        assert_eq!(
            out[4],
            Pairing::Paired {
                frame_id: 4,
                edge_t_us: 5_000_020 + 4 * 33_333
            }
        );
        assert_eq!((stats.paired, stats.unmatched_frames), (19, 1));
    }

    #[test]
    fn estimates_drift_and_never_pairs_wrongly() {
        // RGB clock runs 100 ppm slow against the event clock
        let frames: Vec<(u64, u64)> = (0..600).map(|k| (k, k * 33_333)).collect();
        let edges: Vec<u64> = (0..600)
            .map(|k| 4_000_777 + (k as f64 * 33_333.0 * 1.0001) as u64)
            .collect();
        let (out, stats) = run(&frames, &edges, 4_000_777 - 3_900_000);
        assert_eq!(stats.paired, 600);
        assert!((stats.drift_ppm - 100.0).abs() < 2.0, "{}", stats.drift_ppm);
        for (k, p) in out.iter().enumerate() {
            assert_eq!(
                *p,
                Pairing::Paired {
                    frame_id: k as u64,
                    edge_t_us: edges[k]
                }
            );
        }
    }
}
