//! The test pattern: a 16-pixel bar sweeping across the sensor at 640 px/s, producing CD events
//! at a configured rate (ON at its leading half, OFF at its trailing half), and a 30 Hz trigger
//! (rising edge at each frame start, falling edge 10 ms later), like the box's RGB VSync.
//!
//! Owns: deterministic event generation on the event clock. Never: wall-clock reads (the
//! caller paces it), allocation per chunk once the buffer has grown.

use evsbox_schemas::capture_to_preprocess::{PackedEvent, Polarity, TriggerEdge};

/// Trigger period: 30 Hz.
pub const FRAME_PERIOD_US: u64 = 33_333;
/// Exposure (rising → falling edge).
pub const EXPOSURE_US: u64 = 10_000;
/// Bar width, px.
pub const BAR_WIDTH: u16 = 16;
/// Bar speed, px/s.
pub const BAR_SPEED_PX_S: u64 = 640;

/// What one generated chunk covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkSpan {
    /// Start of the chunk, µs (inclusive); `PackedEvent::dt_us` is relative to it.
    pub begin_us: u64,
    /// End of the chunk, µs (exclusive).
    pub end_us: u64,
    /// CD events in it.
    pub cd_count: u32,
    /// Trigger edges in it.
    pub trigger_count: u32,
}

/// Deterministic generator.
#[derive(Debug, Clone)]
pub struct TestPattern {
    width: u16,
    height: u16,
    rate_eps: u64,
    chunk_us: u64,
    next_begin_us: u64,
    rng: u64,
    /// Events owed from rounding, in millionths of an event.
    carry_micro_events: u64,
}

impl TestPattern {
    /// A pattern for a `width`×`height` sensor.
    pub fn new(width: u16, height: u16, rate_eps: u64, chunk_us: u32) -> Self {
        Self {
            width,
            height,
            rate_eps,
            chunk_us: chunk_us as u64,
            next_begin_us: 0,
            rng: 0x9E37_79B9_7F4A_7C15,
            carry_micro_events: 0,
        }
    }

    /// Start of the next chunk on the event clock.
    pub fn next_begin_us(&self) -> u64 {
        self.next_begin_us
    }

    fn next_random(&mut self) -> u64 {
        // xorshift64*: fast, deterministic, good enough for pixel positions
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        self.rng.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Left edge of the bar at time `t_us`.
    pub fn bar_x(&self, t_us: u64) -> u16 {
        let span = (self.width.saturating_sub(BAR_WIDTH) as u64).max(1);
        ((t_us * BAR_SPEED_PX_S / 1_000_000) % span) as u16
    }

    /// Fills `out` with the next chunk's events in time order.
    pub fn next_chunk(&mut self, out: &mut Vec<PackedEvent>) -> ChunkSpan {
        out.clear();
        let begin = self.next_begin_us;
        let end = begin + self.chunk_us;
        self.next_begin_us = end;

        let owed = self.rate_eps * self.chunk_us + self.carry_micro_events;
        let cd_count = owed / 1_000_000;
        self.carry_micro_events = owed % 1_000_000;

        let mut triggers: [(u64, TriggerEdge); 4] = [(u64::MAX, TriggerEdge::Rising); 4];
        let mut trigger_count = 0usize;
        let first_frame = begin.div_ceil(FRAME_PERIOD_US).saturating_sub(1);
        let mut frame = first_frame;
        while frame * FRAME_PERIOD_US < end && trigger_count < 4 {
            for (t, edge) in [
                (frame * FRAME_PERIOD_US, TriggerEdge::Rising),
                (frame * FRAME_PERIOD_US + EXPOSURE_US, TriggerEdge::Falling),
            ] {
                if t >= begin && t < end && trigger_count < 4 {
                    triggers[trigger_count] = (t, edge);
                    trigger_count += 1;
                }
            }
            frame += 1;
        }
        triggers[..trigger_count].sort_by_key(|(t, _)| *t);

        let mut next_trigger = 0;
        for i in 0..cd_count {
            let t = begin + i * self.chunk_us / cd_count.max(1);
            while next_trigger < trigger_count && triggers[next_trigger].0 <= t {
                let (tt, edge) = triggers[next_trigger];
                out.push(PackedEvent::trigger((tt - begin) as u32, 0, edge));
                next_trigger += 1;
            }
            let r = self.next_random();
            let dx = (r % BAR_WIDTH as u64) as u16;
            let y = ((r >> 16) % self.height as u64) as u16;
            let x = (self.bar_x(t) + dx).min(self.width - 1);
            let polarity = if dx >= BAR_WIDTH / 2 {
                Polarity::On
            } else {
                Polarity::Off
            };
            out.push(PackedEvent::cd((t - begin) as u32, x, y, polarity));
        }
        while next_trigger < trigger_count {
            let (tt, edge) = triggers[next_trigger];
            out.push(PackedEvent::trigger((tt - begin) as u32, 0, edge));
            next_trigger += 1;
        }
        ChunkSpan {
            begin_us: begin,
            end_us: end,
            cd_count: cd_count as u32,
            trigger_count: trigger_count as u32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::capture_to_preprocess::EventKind;

    #[test]
    fn one_second_has_the_rate_and_thirty_trigger_pairs() {
        let mut pattern = TestPattern::new(1280, 720, 1_000_000, 1000);
        let mut buf = Vec::new();
        let (mut cd, mut rising, mut falling) = (0u64, 0u64, 0u64);
        let mut last_t = 0u64;
        for _ in 0..1000 {
            let span = pattern.next_chunk(&mut buf);
            for e in &buf {
                let t = span.begin_us + e.dt_us as u64;
                assert!(t >= last_t, "events out of order");
                assert!(t < span.end_us);
                last_t = t;
                match (e.kind(), e.edge()) {
                    (EventKind::Cd, _) => {
                        cd += 1;
                        assert!(e.x() < 1280 && e.y() < 720);
                    }
                    (EventKind::ExtTrigger, TriggerEdge::Rising) => rising += 1,
                    (EventKind::ExtTrigger, TriggerEdge::Falling) => falling += 1,
                }
            }
        }
        assert_eq!(cd, 1_000_000);
        // frames start at 0, 33333, …, 999990: 31 rising edges within [0, 1 s)
        assert_eq!(rising, 31);
        assert_eq!(falling, 30);
    }

    #[test]
    fn deterministic_and_bar_bound() {
        let mut a = TestPattern::new(1280, 720, 500_000, 1000);
        let mut b = a.clone();
        let (mut ba, mut bb) = (Vec::new(), Vec::new());
        for _ in 0..50 {
            let span = a.next_chunk(&mut ba);
            b.next_chunk(&mut bb);
            assert_eq!(ba, bb);
            for e in ba.iter().filter(|e| e.kind() == EventKind::Cd) {
                let bar = a.bar_x(span.begin_us + e.dt_us as u64);
                assert!(e.x() >= bar && e.x() < bar + BAR_WIDTH);
            }
        }
    }
}
