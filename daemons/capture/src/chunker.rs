//! Cuts the decoded event stream into EventChunks: by event-clock time slice (default 1 ms,
//! aligned to multiples of the slice) or by event count, and never beyond what one chunk can
//! carry. Each finished chunk goes to a callback (the daemon publishes it).
//!
//! Owns: chunk boundaries and packing into [`PackedEvent`]. Never: allocates per event (the
//! buffer is reused), or reorders events.

use std::time::{Duration, Instant};

use evsbox_schemas::capture_to_preprocess::{PackedEvent, Polarity, TriggerEdge};
use evsbox_schemas::services::MAX_EVENTS_PER_CHUNK;

use crate::codec::EventSink;

/// How chunks are cut.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkPolicy {
    /// One chunk per slice of this many µs of event time.
    Time {
        /// slice length
        slice_us: u64,
    },
    /// One chunk per this many events.
    Count {
        /// events per chunk
        events: usize,
    },
}

/// What a finished chunk covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkInfo {
    /// Time the events' `dt_us` are relative to.
    pub base_t_us: u64,
    /// First event time.
    pub first_t_us: u64,
    /// Last event time.
    pub last_t_us: u64,
    /// CD events.
    pub cd_count: u32,
    /// Trigger edges.
    pub trigger_count: u32,
}

/// Receives finished chunks.
pub trait ChunkConsumer {
    /// One finished chunk.
    fn chunk(&mut self, info: &ChunkInfo, events: &[PackedEvent]);
}

impl<F: FnMut(&ChunkInfo, &[PackedEvent])> ChunkConsumer for F {
    fn chunk(&mut self, info: &ChunkInfo, events: &[PackedEvent]) {
        self(info, events)
    }
}

/// The sink that cuts chunks; its consumer gets each finished one.
pub struct Chunker<F: ChunkConsumer> {
    policy: ChunkPolicy,
    events: Vec<PackedEvent>,
    info: ChunkInfo,
    slice_end: u64,
    opened_at: Option<Instant>,
    emit: F,
}

impl<F: ChunkConsumer> Chunker<F> {
    /// The consumer.
    pub fn consumer(&self) -> &F {
        &self.emit
    }

    /// The consumer, mutably.
    pub fn consumer_mut(&mut self) -> &mut F {
        &mut self.emit
    }

    /// Emits the chunk in progress when its first event arrived more than `max_age` of wall
    /// time before `now`: a quiet sensor must not hold events back until the next one.
    pub fn flush_stale(&mut self, now: Instant, max_age: Duration) {
        if self
            .opened_at
            .is_some_and(|t| now.saturating_duration_since(t) > max_age)
        {
            self.flush();
        }
    }

    /// A chunker with `policy` handing chunks to `emit`.
    pub fn new(policy: ChunkPolicy, emit: F) -> Self {
        let capacity = match policy {
            ChunkPolicy::Count { events } => events.min(MAX_EVENTS_PER_CHUNK),
            ChunkPolicy::Time { .. } => 65_536,
        };
        Self {
            policy,
            events: Vec::with_capacity(capacity),
            info: ChunkInfo {
                base_t_us: 0,
                first_t_us: 0,
                last_t_us: 0,
                cd_count: 0,
                trigger_count: 0,
            },
            slice_end: 0,
            opened_at: None,
            emit,
        }
    }

    /// Emits the chunk in progress (e.g. at the end of a file), if it holds anything.
    pub fn flush(&mut self) {
        if !self.events.is_empty() {
            self.emit.chunk(&self.info, &self.events);
            self.events.clear();
        }
        self.opened_at = None;
    }

    #[inline]
    fn before_event(&mut self, t_us: u64) {
        let full = self.events.len() >= MAX_EVENTS_PER_CHUNK;
        let boundary = match self.policy {
            ChunkPolicy::Time { .. } => !self.events.is_empty() && t_us >= self.slice_end,
            ChunkPolicy::Count { events } => self.events.len() >= events,
        };
        // dt_us is 32 bits: a chunk never spans more than ~71 minutes anyway.
        let too_long = !self.events.is_empty() && t_us - self.info.base_t_us > u32::MAX as u64;
        if boundary || full || too_long {
            self.flush();
        }
        if self.events.is_empty() {
            self.opened_at = Some(Instant::now());
            if let ChunkPolicy::Time { slice_us } = self.policy {
                self.slice_end = (t_us / slice_us + 1) * slice_us;
            }
            self.info = ChunkInfo {
                base_t_us: match self.policy {
                    ChunkPolicy::Time { slice_us } => t_us / slice_us * slice_us,
                    ChunkPolicy::Count { .. } => t_us,
                },
                first_t_us: t_us,
                last_t_us: t_us,
                cd_count: 0,
                trigger_count: 0,
            };
        }
        self.info.last_t_us = t_us;
    }
}

impl<F: ChunkConsumer> EventSink for Chunker<F> {
    #[inline]
    fn cd(&mut self, t_us: u64, x: u16, y: u16, polarity: Polarity) {
        self.before_event(t_us);
        self.events.push(PackedEvent::cd(
            (t_us - self.info.base_t_us) as u32,
            x,
            y,
            polarity,
        ));
        self.info.cd_count += 1;
    }

    #[inline]
    fn cd_vector(&mut self, t_us: u64, x_base: u16, y: u16, mask: u32, polarity: Polarity) {
        self.before_event(t_us);
        let dt = (t_us - self.info.base_t_us) as u32;
        let mut bits = mask;
        while bits != 0 {
            if self.events.len() >= MAX_EVENTS_PER_CHUNK {
                self.before_event(t_us);
            }
            let i = bits.trailing_zeros() as u16;
            self.events
                .push(PackedEvent::cd(dt, x_base + i, y, polarity));
            self.info.cd_count += 1;
            bits &= bits - 1;
        }
    }

    fn trigger(&mut self, t_us: u64, channel: u8, edge: TriggerEdge) {
        self.before_event(t_us);
        self.events.push(PackedEvent::trigger(
            (t_us - self.info.base_t_us) as u32,
            channel as u16,
            edge,
        ));
        self.info.trigger_count += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::capture_to_preprocess::EventKind;

    #[test]
    fn time_slices_are_aligned_and_complete() {
        let mut chunks: Vec<(ChunkInfo, Vec<PackedEvent>)> = Vec::new();
        {
            let mut c = Chunker::new(
                ChunkPolicy::Time { slice_us: 1000 },
                |i: &ChunkInfo, e: &[PackedEvent]| chunks.push((*i, e.to_vec())),
            );
            for t in [10u64, 999, 1000, 1500, 4200] {
                c.cd(t, 1, 2, Polarity::On);
            }
            c.trigger(4300, 0, TriggerEdge::Rising);
            c.cd_vector(4300, 32, 5, 0b1011, Polarity::Off);
            c.flush();
        }
        let bases: Vec<u64> = chunks.iter().map(|(i, _)| i.base_t_us).collect();
        assert_eq!(bases, vec![0, 1000, 4000]);
        assert_eq!(
            chunks[0].1.iter().map(|e| e.dt_us).collect::<Vec<_>>(),
            vec![10, 999]
        );
        let last = &chunks[2];
        assert_eq!((last.0.cd_count, last.0.trigger_count), (4, 1));
        assert_eq!(last.1[1].kind(), EventKind::ExtTrigger);
        assert_eq!(
            last.1[2..].iter().map(|e| e.x()).collect::<Vec<_>>(),
            vec![32, 33, 35]
        );
        assert_eq!((last.0.first_t_us, last.0.last_t_us), (4200, 4300));
    }

    #[test]
    fn count_policy_and_the_chunk_capacity_bound() {
        let mut sizes = Vec::new();
        {
            let mut c = Chunker::new(
                ChunkPolicy::Count { events: 3 },
                |i: &ChunkInfo, e: &[PackedEvent]| {
                    assert_eq!(i.cd_count as usize, e.len());
                    sizes.push(e.len())
                },
            );
            for t in 0..8u64 {
                c.cd(t, 0, 0, Polarity::On);
            }
            c.flush();
        }
        assert_eq!(sizes, vec![3, 3, 2]);
        let mut flushed = 0;
        {
            let mut c = Chunker::new(
                ChunkPolicy::Time { slice_us: 1000 },
                |_: &ChunkInfo, _: &[PackedEvent]| flushed += 1,
            );
            c.cd(1, 0, 0, Polarity::On);
            c.flush_stale(Instant::now(), Duration::from_secs(60));
            c.flush_stale(
                Instant::now() + Duration::from_secs(61),
                Duration::from_secs(60),
            );
            c.flush_stale(
                Instant::now() + Duration::from_secs(62),
                Duration::from_secs(60),
            );
        }
        assert_eq!(flushed, 1);
        let mut total = 0usize;
        let mut largest = 0usize;
        {
            let mut c = Chunker::new(
                ChunkPolicy::Time { slice_us: 1000 },
                |_: &ChunkInfo, e: &[PackedEvent]| {
                    total += e.len();
                    largest = largest.max(e.len());
                },
            );
            for _ in 0..(MAX_EVENTS_PER_CHUNK / 32 + 10) {
                c.cd_vector(5, 0, 0, u32::MAX, Polarity::On);
            }
            c.flush();
        }
        assert_eq!(total, (MAX_EVENTS_PER_CHUNK / 32 + 10) * 32);
        assert_eq!(largest, MAX_EVENTS_PER_CHUNK);
    }
}
