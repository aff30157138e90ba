//! RAW replay: feeds a recording through the decoder at real-time pace (event clock mapped to
//! the wall clock, event by event) or as fast as possible, once or in a loop (times keep
//! increasing across loops so that consumers see one monotonic clock).
//!
//! Owns: pacing and looping. Never: blocks for longer than the budget it is given (the
//! daemon's loop must keep its heartbeat), or loads the file whole.

use std::collections::VecDeque;
use std::path::Path;
use std::time::{Duration, Instant};

use crate::codec::{AnyDecoder, DecodeStats, EventSink, Polarity, TriggerEdge};
use crate::raw_file::{RawFileError, RawReader};

/// How fast to replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// Event time advances with the wall clock.
    RealTime,
    /// No waiting.
    AsFastAsPossible,
}

/// Where a replay stands after a pump.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplayState {
    /// More to come.
    Running,
    /// The file ended and looping is off.
    Finished,
}

/// Adds the loop offset and remembers the stream's clock.
struct Clocked<'a, S: EventSink> {
    inner: &'a mut S,
    offset: u64,
    first: &'a mut Option<u64>,
    latest: &'a mut u64,
}

impl<S: EventSink> Clocked<'_, S> {
    #[inline]
    fn see(&mut self, t: u64) -> u64 {
        let t = t + self.offset;
        if self.first.is_none() {
            *self.first = Some(t);
        }
        *self.latest = t;
        t
    }
}

impl<S: EventSink> EventSink for Clocked<'_, S> {
    #[inline]
    fn cd(&mut self, t: u64, x: u16, y: u16, p: Polarity) {
        let t = self.see(t);
        self.inner.cd(t, x, y, p);
    }
    #[inline]
    fn cd_vector(&mut self, t: u64, x: u16, y: u16, mask: u32, p: Polarity) {
        let t = self.see(t);
        self.inner.cd_vector(t, x, y, mask, p);
    }
    fn trigger(&mut self, t: u64, channel: u8, edge: TriggerEdge) {
        let t = self.see(t);
        self.inner.trigger(t, channel, edge);
    }
}

/// A decoded event held until its time comes (real-time pacing), loop offset applied.
#[derive(Debug, Clone, Copy)]
enum Held {
    Cd(u64, u16, u16, Polarity),
    Vector(u64, u16, u16, u32, Polarity),
    Trigger(u64, u8, TriggerEdge),
}

impl Held {
    fn t_us(&self) -> u64 {
        match *self {
            Held::Cd(t, ..) | Held::Vector(t, ..) | Held::Trigger(t, ..) => t,
        }
    }

    fn emit<S: EventSink>(self, sink: &mut S) {
        match self {
            Held::Cd(t, x, y, p) => sink.cd(t, x, y, p),
            Held::Vector(t, x, y, mask, p) => sink.cd_vector(t, x, y, mask, p),
            Held::Trigger(t, channel, edge) => sink.trigger(t, channel, edge),
        }
    }
}

/// Decodes into the hold queue (real-time pacing): adds the loop offset and notes the first
/// time; the stream's clock advances only as events are released.
struct Holding<'a> {
    queue: &'a mut VecDeque<Held>,
    offset: u64,
    first: &'a mut Option<u64>,
}

impl Holding<'_> {
    #[inline]
    fn see(&mut self, t: u64) -> u64 {
        let t = t + self.offset;
        self.first.get_or_insert(t);
        t
    }
}

impl EventSink for Holding<'_> {
    #[inline]
    fn cd(&mut self, t: u64, x: u16, y: u16, p: Polarity) {
        let t = self.see(t);
        self.queue.push_back(Held::Cd(t, x, y, p));
    }
    #[inline]
    fn cd_vector(&mut self, t: u64, x: u16, y: u16, mask: u32, p: Polarity) {
        let t = self.see(t);
        self.queue.push_back(Held::Vector(t, x, y, mask, p));
    }
    fn trigger(&mut self, t: u64, channel: u8, edge: TriggerEdge) {
        let t = self.see(t);
        self.queue.push_back(Held::Trigger(t, channel, edge));
    }
}

/// A replay in progress.
pub struct RawReplay {
    reader: RawReader,
    decoder: AnyDecoder,
    pacing: Pacing,
    looping: bool,
    buffer: Vec<u8>,
    /// Real-time pacing: events of the last piece read whose time has not come yet. A piece
    /// of a quiet recording can span seconds; released whole, it would reach consumers in
    /// bursts (and the RGB frames that follow the event clock with it).
    held: VecDeque<Held>,
    started: Option<Instant>,
    first_t: Option<u64>,
    latest_t: u64,
    offset: u64,
    /// Completed passes over the file.
    pub loops_done: u64,
    errors_before: u64,
}

impl RawReplay {
    /// Opens `path` for replay.
    pub fn open(path: &Path, pacing: Pacing, looping: bool) -> Result<Self, RawFileError> {
        let reader = RawReader::open(path)?;
        let decoder = AnyDecoder::new(
            reader.header.format,
            reader.header.width,
            reader.header.height,
        );
        let piece = match pacing {
            // small pieces in real time: the events of one piece are held until their time
            Pacing::RealTime => 8 << 10,
            Pacing::AsFastAsPossible => 1 << 20,
        };
        Ok(Self {
            reader,
            decoder,
            pacing,
            looping,
            buffer: vec![0; piece],
            held: VecDeque::new(),
            started: None,
            first_t: None,
            latest_t: 0,
            offset: 0,
            loops_done: 0,
            errors_before: 0,
        })
    }

    /// Latest event time replayed so far, µs (loop offset included).
    pub fn clock_us(&self) -> u64 {
        self.latest_t
    }

    /// What this pass adds to the file's event times, µs (0 on the first pass).
    pub fn loop_offset_us(&self) -> u64 {
        self.offset
    }

    /// Sensor geometry of the recording.
    pub fn geometry(&self) -> (u16, u16) {
        (self.reader.header.width, self.reader.header.height)
    }

    /// Decoder counters, summed over loops.
    pub fn decode_errors(&self) -> u64 {
        self.errors_before + self.decoder.stats().errors()
    }

    /// Current decoder counters (this pass).
    pub fn stats(&self) -> &DecodeStats {
        self.decoder.stats()
    }

    /// Replays into `sink` for at most `budget` of wall time.
    pub fn pump<S: EventSink>(
        &mut self,
        sink: &mut S,
        budget: Duration,
    ) -> Result<ReplayState, RawFileError> {
        let pump_start = Instant::now();
        let started = *self.started.get_or_insert(pump_start);
        loop {
            if self.pacing == Pacing::RealTime {
                if let Some(first) = self.first_t {
                    let due = first + started.elapsed().as_micros() as u64;
                    while let Some(event) = self.held.front().copied() {
                        if event.t_us() > due {
                            return Ok(ReplayState::Running);
                        }
                        self.held.pop_front();
                        self.latest_t = event.t_us();
                        event.emit(sink);
                    }
                }
            }
            if pump_start.elapsed() >= budget {
                return Ok(ReplayState::Running);
            }
            let n = self.reader.read_payload(&mut self.buffer)?;
            if n == 0 {
                self.decoder.finish();
                if !self.looping {
                    return Ok(ReplayState::Finished);
                }
                self.loops_done += 1;
                self.errors_before += self.decoder.stats().errors();
                self.reader.rewind()?;
                let h = &self.reader.header;
                self.decoder = AnyDecoder::new(h.format, h.width, h.height);
                // The next pass starts 1 µs after the last event of this one. `first_t` is the
                // first event of the first pass, which had no offset: the file's own first time.
                let file_first = self.first_t.unwrap_or(0).min(self.latest_t);
                self.offset = self.latest_t + 1 - file_first;
                continue;
            }
            if self.pacing == Pacing::RealTime {
                let mut holding = Holding {
                    queue: &mut self.held,
                    offset: self.offset,
                    first: &mut self.first_t,
                };
                self.decoder.decode(&self.buffer[..n], &mut holding);
                continue;
            }
            let mut clocked = Clocked {
                inner: sink,
                offset: self.offset,
                first: &mut self.first_t,
                latest: &mut self.latest_t,
            };
            self.decoder.decode(&self.buffer[..n], &mut clocked);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{AnyEncoder, CdEvent, Event, EventFormat};
    use crate::raw_file::{RawHeader, RawWriter};

    fn recording(dir: &Path, count: u64, spacing_us: u64) -> std::path::PathBuf {
        let events: Vec<Event> = (0..count)
            .map(|k| {
                Event::Cd(CdEvent {
                    t_us: 500 + k * spacing_us,
                    x: (k % 1280) as u16,
                    y: 3,
                    polarity: Polarity::On,
                })
            })
            .collect();
        let mut bytes = Vec::new();
        AnyEncoder::new(EventFormat::Evt3)
            .encode(&events, &mut bytes)
            .unwrap();
        let path = dir.join("rec.raw");
        let mut w =
            RawWriter::create(&path, &RawHeader::new(EventFormat::Evt3, 1280, 720)).unwrap();
        w.write_payload(&bytes).unwrap();
        w.finish().unwrap();
        path
    }

    #[test]
    fn fast_replay_once_and_looped_with_monotonic_time() {
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), 1000, 100);
        let mut once = RawReplay::open(&path, Pacing::AsFastAsPossible, false).unwrap();
        let mut events: Vec<Event> = Vec::new();
        while once.pump(&mut events, Duration::from_secs(1)).unwrap() == ReplayState::Running {}
        assert_eq!(events.len(), 1000);

        let mut looped = RawReplay::open(&path, Pacing::AsFastAsPossible, true).unwrap();
        let mut events: Vec<Event> = Vec::new();
        while looped.loops_done < 3 {
            looped.pump(&mut events, Duration::from_millis(1)).unwrap();
        }
        assert!(events.len() >= 3000);
        assert!(
            events.windows(2).all(|w| w[0].t_us() < w[1].t_us()),
            "time must keep increasing"
        );
        assert_eq!(events[1000].t_us(), events[999].t_us() + 1);
        assert_eq!(events[2000].t_us(), events[1999].t_us() + 1);
    }

    #[test]
    fn a_quiet_recording_is_released_event_by_event_in_real_time() {
        let dir = tempfile::tempdir().unwrap();
        // 40 events 25 ms apart: one read piece holds all 1 s of them.
        let path = recording(dir.path(), 40, 25_000);
        let mut replay = RawReplay::open(&path, Pacing::RealTime, false).unwrap();
        let mut events: Vec<Event> = Vec::new();
        // The first pump reads the piece and releases the first event: the replay's clock
        // starts there, between these two instants.
        let started = Instant::now();
        replay.pump(&mut events, Duration::from_millis(10)).unwrap();
        let first_done = started.elapsed().as_micros() as u64;
        assert_eq!(events.len(), 1);
        while started.elapsed() < Duration::from_millis(300) {
            std::thread::sleep(Duration::from_millis(2));
            let before = started.elapsed().as_micros() as u64;
            replay.pump(&mut events, Duration::from_millis(10)).unwrap();
            let after = started.elapsed().as_micros() as u64;
            // Exactly the events whose time has come, whatever this machine's speed: all of
            // those due before the pump, none due only after it.
            let due_by = |wall_us: u64| (wall_us / 25_000 + 1).min(40) as usize;
            assert!(
                events.len() >= due_by(before.saturating_sub(first_done))
                    && events.len() <= due_by(after),
                "{} events released {before}..{after} µs after the start",
                events.len()
            );
            assert_eq!(replay.clock_us(), events.last().map_or(0, Event::t_us));
        }
    }

    #[test]
    fn real_time_replay_does_not_run_ahead_of_the_clock() {
        let dir = tempfile::tempdir().unwrap();
        // 10 s of events at 50 kev/s: far more than one 64 KiB read piece
        let path = recording(dir.path(), 500_000, 20);
        let mut replay = RawReplay::open(&path, Pacing::RealTime, false).unwrap();
        let mut events: Vec<Event> = Vec::new();
        let started = Instant::now();
        while started.elapsed() < Duration::from_millis(200) {
            replay.pump(&mut events, Duration::from_millis(10)).unwrap();
            std::thread::sleep(Duration::from_millis(5));
        }
        let wall_us = started.elapsed().as_micros() as u64;
        let span = events.last().unwrap().t_us() - events[0].t_us();
        // at most one read piece (~2 k events, ~40 ms) ahead of the wall clock, never the file
        assert!(
            span <= wall_us + 60_000,
            "span {span} µs after {wall_us} µs"
        );
        assert!(span >= 100_000, "replay stalled: span {span} µs");
        assert!(events.len() < 100_000);
    }
}
