//! Recent events kept by time so that the events of any exposure interval can be taken out
//! when its RGB frame arrives (frames and event chunks arrive independently, either first).
//!
//! Owns: a bounded history of chunks (copied out of shared memory, so that capture's samples
//! are released at once) and the notion of "the event clock has reached t". Never: grows
//! without bound (chunks older than the history length are dropped).

use std::collections::VecDeque;

use evsbox_schemas::capture_to_preprocess::PackedEvent;

struct Chunk {
    base_t_us: u64,
    last_t_us: u64,
    events: Vec<PackedEvent>,
}

/// The history.
pub struct EventWindow {
    chunks: VecDeque<Chunk>,
    history_us: u64,
    /// Latest event time seen, µs.
    pub clock_us: u64,
    spare: Vec<Vec<PackedEvent>>,
}

impl EventWindow {
    /// Keeps `history_us` of events.
    pub fn new(history_us: u64) -> Self {
        Self {
            chunks: VecDeque::new(),
            history_us,
            clock_us: 0,
            spare: Vec::new(),
        }
    }

    /// Adds a chunk (copied).
    pub fn push(&mut self, base_t_us: u64, last_t_us: u64, events: &[PackedEvent]) {
        let mut buffer = self.spare.pop().unwrap_or_default();
        buffer.clear();
        buffer.extend_from_slice(events);
        self.push_owned(base_t_us, last_t_us, buffer);
    }

    /// Adds a chunk the caller already owns (no copy: the evaluation hands over a whole
    /// session's events).
    pub fn push_owned(&mut self, base_t_us: u64, last_t_us: u64, buffer: Vec<PackedEvent>) {
        self.clock_us = self.clock_us.max(last_t_us);
        self.chunks.push_back(Chunk {
            base_t_us,
            last_t_us,
            events: buffer,
        });
        while let Some(front) = self.chunks.front() {
            if front.last_t_us + self.history_us >= self.clock_us {
                break;
            }
            if let Some(old) = self.chunks.pop_front() {
                self.spare.push(old.events);
            }
        }
    }

    /// Whether events up to `t_us` have all arrived (the clock passed it).
    pub fn covers(&self, t_us: u64) -> bool {
        self.clock_us >= t_us
    }

    /// Calls `visit(base_t_us, events)` for every chunk that may hold events in [begin, end).
    pub fn for_each_in(
        &self,
        begin_us: u64,
        end_us: u64,
        mut visit: impl FnMut(u64, &[PackedEvent]),
    ) {
        for c in &self.chunks {
            if c.last_t_us < begin_us || c.base_t_us >= end_us {
                continue;
            }
            visit(c.base_t_us, &c.events);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::capture_to_preprocess::Polarity;

    #[test]
    fn history_is_bounded_and_windows_find_their_chunks() {
        let mut w = EventWindow::new(10_000);
        for k in 0..100u64 {
            w.push(
                k * 1000,
                k * 1000 + 999,
                &[PackedEvent::cd(500, 1, 1, Polarity::On)],
            );
        }
        assert!(w.covers(99_999) && !w.covers(100_000));
        let mut bases = Vec::new();
        w.for_each_in(95_000, 97_000, |b, _| bases.push(b));
        assert_eq!(bases, vec![95_000, 96_000]);
        let mut all = 0;
        w.for_each_in(0, u64::MAX, |_, _| all += 1);
        assert!(all <= 12, "{all} chunks kept");
    }
}
