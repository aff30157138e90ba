//! The capture stage's work per tick: pull from the event source, cut chunks, release the
//! RGB frames in the order a camera delivers them (recorded frames by the event clock, live
//! frames by their pairing decision), and report counters. The daemon's `main.rs` builds a
//! [`Pump`] from its configuration and calls [`Pump::tick`] from its timer; tests and tools
//! run the same pump with their own sinks.
//!
//! Owns: the order of chunks and frames, and the capture counters. Never: IPC (the sinks
//! publish), or opening devices (the caller hands in sources).

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use evsbox_evt::codec::{AnyDecoder, TriggerEdge};
use evsbox_runtime::health::Health;
use evsbox_schemas::capture_to_preprocess::{EventChunkHeader, EventKind, PackedEvent};
use evsbox_schemas::daemons_to_monitor::DaemonState;

use crate::chunker::{ChunkConsumer, ChunkInfo, ChunkPolicy, Chunker};
use crate::pairing::{FrameStamp, Pairer, Pairing};
use crate::release::{release_due, AwaitingPairing};
use crate::rgb::folder::FolderSource;
use crate::rgb::live::LiveRgb;
use crate::rgb::RgbFrame;
use crate::sources::raw_replay::{RawReplay, ReplayState};
use crate::test_pattern::TestPattern;
use crate::usb::live::LiveSource;

/// Wall time a tick gives the source, so that heartbeats keep flowing.
pub const PUMP_BUDGET: Duration = Duration::from_millis(20);

/// Where finished event chunks go (the daemon's publisher, or a collector).
pub trait ChunkSink {
    /// Why a chunk was not sent.
    type Error: std::fmt::Display;
    /// Sends one chunk.
    fn send(&mut self, header: EventChunkHeader, events: &[PackedEvent])
        -> Result<(), Self::Error>;
    /// Chunks not sent so far (a slow subscriber never blocks the source).
    fn dropped(&self) -> u64 {
        0
    }
}

/// Where RGB frames go.
pub trait FrameSink {
    /// Why a frame was not sent.
    type Error: std::fmt::Display;
    /// Sends one frame.
    fn send(&mut self, frame: &RgbFrame) -> Result<(), Self::Error>;
}

/// The event source a pump pulls from.
pub enum EventSource {
    /// Nothing configured: the pump publishes nothing.
    None,
    /// The synthetic test pattern, paced by the wall clock from `started`.
    TestPattern {
        /// The pattern.
        pattern: TestPattern,
        /// Its time origin.
        started: Instant,
    },
    /// A RAW recording.
    Replay {
        /// The replay.
        replay: Box<RawReplay>,
        /// Whether it ended (or failed): nothing more is pulled.
        finished: bool,
    },
    /// The live USB camera's buffers and their decoder.
    Usb {
        /// The transfer thread.
        live: Box<LiveSource>,
        /// EVT 3.0 decoder.
        decoder: Box<AnyDecoder>,
    },
}

/// A live RGB camera and what pairs its frames with their trigger edges.
pub struct LivePairing {
    /// The camera thread.
    pub camera: LiveRgb,
    /// The pairer.
    pub pairer: Pairer,
    /// Host-clock origin shared with the event side.
    pub epoch: Instant,
    awaiting: AwaitingPairing,
    decisions: Vec<Pairing>,
    errors_seen: u64,
}

impl LivePairing {
    /// Pairs `camera`'s frames with `pairer`.
    pub fn new(camera: LiveRgb, pairer: Pairer, epoch: Instant) -> Self {
        Self {
            camera,
            pairer,
            epoch,
            awaiting: AwaitingPairing::default(),
            decisions: Vec::new(),
            errors_seen: 0,
        }
    }
}

/// Builds chunk headers, counts what went out, and collects trigger edges for the pairer.
struct Counted<C> {
    sink: C,
    width: u16,
    height: u16,
    decode_errors: u64,
    cd: u64,
    triggers: u64,
    chunks: u64,
    errors: Vec<String>,
    collect_edges: bool,
    edges: Vec<(u64, bool)>,
    clock_us: u64,
}

impl<C: ChunkSink> ChunkConsumer for Counted<C> {
    fn chunk(&mut self, info: &ChunkInfo, packed: &[PackedEvent]) {
        self.clock_us = self.clock_us.max(info.last_t_us);
        if self.collect_edges && info.trigger_count > 0 {
            for e in packed.iter().filter(|e| e.kind() == EventKind::ExtTrigger) {
                self.edges.push((
                    info.base_t_us + e.dt_us as u64,
                    e.edge() == TriggerEdge::Rising,
                ));
            }
        }
        let mut header = EventChunkHeader::zeroed();
        header.base_t_us = info.base_t_us;
        header.first_t_us = info.first_t_us;
        header.last_t_us = info.last_t_us;
        header.cd_count = info.cd_count;
        header.trigger_count = info.trigger_count;
        header.width = self.width;
        header.height = self.height;
        header.decode_errors_total = self.decode_errors;
        header.dropped_chunks_total = self.sink.dropped();
        match self.sink.send(header, packed) {
            Ok(()) => {
                self.cd += info.cd_count as u64;
                self.triggers += info.trigger_count as u64;
                self.chunks += 1;
            }
            Err(e) => self.errors.push(e.to_string()),
        }
    }
}

/// The capture stage: one event source, optional recorded or live RGB frames, two sinks.
pub struct Pump<C: ChunkSink, F: FrameSink> {
    source: EventSource,
    chunker: Chunker<Counted<C>>,
    frames_out: F,
    stale_after: Duration,
    chunk_us: u64,
    recorded: Option<FolderSource>,
    recorded_passes: u64,
    live: Option<LivePairing>,
    pattern_buffer: Vec<PackedEvent>,
    usb_was_connected: bool,
    usb_failures_seen: u64,
}

impl<C: ChunkSink, F: FrameSink> Pump<C, F> {
    /// A pump of `source` (events of a `width`×`height` sensor) cut by `policy`, with the
    /// frames of a recording (`recorded`) or of a live camera (`live`), if any. A chunk
    /// waits at most `stale_after` for its slice to fill; `chunk_us` paces the test pattern.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        source: EventSource,
        (width, height): (u16, u16),
        policy: ChunkPolicy,
        stale_after: Duration,
        chunk_us: u64,
        chunks_out: C,
        frames_out: F,
        recorded: Option<FolderSource>,
        live: Option<LivePairing>,
    ) -> Self {
        let counted = Counted {
            sink: chunks_out,
            width,
            height,
            decode_errors: 0,
            cd: 0,
            triggers: 0,
            chunks: 0,
            errors: Vec::new(),
            collect_edges: live.is_some(),
            edges: Vec::new(),
            clock_us: 0,
        };
        Self {
            source,
            chunker: Chunker::new(policy, counted),
            frames_out,
            stale_after,
            chunk_us,
            recorded,
            recorded_passes: 0,
            live,
            pattern_buffer: Vec::new(),
            usb_was_connected: false,
            usb_failures_seen: 0,
        }
    }

    /// The chunk sink.
    pub fn chunk_sink(&self) -> &C {
        &self.chunker.consumer().sink
    }

    /// The frame sink.
    pub fn frame_sink(&self) -> &F {
        &self.frames_out
    }

    /// Stops the USB transfer thread and the camera thread, if any (the daemon's shutdown).
    pub fn stop(&mut self) {
        if let EventSource::Usb { live, .. } = &mut self.source {
            live.stop();
        }
        if let Some(live) = &mut self.live {
            live.camera.stop();
        }
    }

    /// Whether a replay has ended: nothing more will come from the source.
    pub fn finished(&self) -> bool {
        matches!(self.source, EventSource::Replay { finished: true, .. })
    }

    /// One tick: at most [`PUMP_BUDGET`] of source work, then the frames now due, then the
    /// counters into `health`.
    pub fn tick(&mut self, health: &mut Health) {
        let before = {
            let c = self.chunker.consumer();
            (c.cd, c.triggers, c.chunks)
        };
        self.pull_events(health);
        self.chunker.flush_stale(Instant::now(), self.stale_after);
        self.release_recorded(health);
        self.release_live(health);
        let counted = self.chunker.consumer_mut();
        for e in counted.errors.drain(..) {
            health.error(e);
        }
        health.add_with_rate("events", counted.cd - before.0);
        health.add_with_rate("triggers", counted.triggers - before.1);
        health.add("chunks", counted.chunks - before.2);
        health.set_counter("dropped_chunks", counted.sink.dropped());
    }

    fn pull_events(&mut self, health: &mut Health) {
        match &mut self.source {
            EventSource::None => {}
            EventSource::TestPattern { pattern, started } => {
                let now_us = started.elapsed().as_micros() as u64;
                while pattern.next_begin_us() + self.chunk_us <= now_us {
                    let span = pattern.next_chunk(&mut self.pattern_buffer);
                    let time_of = |e: Option<&PackedEvent>| {
                        e.map_or(span.begin_us, |e| span.begin_us + e.dt_us as u64)
                    };
                    let info = ChunkInfo {
                        base_t_us: span.begin_us,
                        first_t_us: time_of(self.pattern_buffer.first()),
                        last_t_us: time_of(self.pattern_buffer.last()),
                        cd_count: span.cd_count,
                        trigger_count: span.trigger_count,
                    };
                    self.chunker
                        .consumer_mut()
                        .chunk(&info, &self.pattern_buffer);
                }
            }
            EventSource::Replay { replay, finished } => {
                if !*finished {
                    self.chunker.consumer_mut().decode_errors = replay.decode_errors();
                    match replay.pump(&mut self.chunker, PUMP_BUDGET) {
                        Ok(ReplayState::Running) => {}
                        Ok(ReplayState::Finished) => {
                            self.chunker.flush();
                            *finished = true;
                            health.note("replay finished; publishing nothing more");
                        }
                        Err(e) => {
                            self.chunker.flush();
                            *finished = true;
                            health.error(e);
                        }
                    }
                    health.set_counter("decode_errors", replay.decode_errors());
                    health.set_counter("replay_loops", replay.loops_done);
                }
            }
            EventSource::Usb { live, decoder } => {
                let deadline = Instant::now() + PUMP_BUDGET;
                while Instant::now() < deadline {
                    let Ok(buffer) = live.receiver.try_recv() else {
                        break;
                    };
                    decoder.decode(&buffer, &mut self.chunker);
                }
                self.chunker.consumer_mut().decode_errors = decoder.stats().errors();
                let counters = &live.counters;
                let connected = counters.connected.load(Ordering::Relaxed);
                if connected != self.usb_was_connected {
                    health.note(if connected {
                        "event source: live USB camera (EVT3), streaming"
                    } else {
                        "event source: live USB camera, disconnected; retrying with backoff"
                    });
                    health.set_state(if connected {
                        DaemonState::Running
                    } else {
                        DaemonState::Degraded
                    });
                    self.usb_was_connected = connected;
                }
                let failures = counters.failures.load(Ordering::Acquire);
                if failures > self.usb_failures_seen {
                    self.usb_failures_seen = failures;
                    if let Ok(last) = counters.last_error.lock() {
                        health.error(&*last);
                    }
                }
                health.set_counter("usb_errors", failures);
                health.set_counter(
                    "usb_dropped_buffers",
                    counters.stream.dropped_buffers.load(Ordering::Relaxed),
                );
                health.set_counter("decode_errors", decoder.stats().errors());
            }
        }
    }

    /// A recording's frames go out once the event clock has passed the end of their
    /// exposure, after the events up to there: the order a camera delivers them in.
    fn release_recorded(&mut self, health: &mut Health) {
        let event_clock = match &self.source {
            EventSource::Replay { replay, finished } => Some(if *finished {
                u64::MAX
            } else {
                replay.clock_us()
            }),
            EventSource::TestPattern { pattern, .. } => Some(pattern.next_begin_us()),
            _ => None,
        };
        // A looping replay starts its next pass on a later clock: the folder's frames follow.
        let replay_pass = match &self.source {
            EventSource::Replay { replay, .. } => {
                Some((replay.loops_done, replay.loop_offset_us()))
            }
            _ => None,
        };
        let (Some(frames), Some(clock)) = (self.recorded.as_mut(), event_clock) else {
            return;
        };
        let (chunker, frames_out) = (&mut self.chunker, &mut self.frames_out);
        loop {
            let released =
                release_due(
                    frames,
                    clock,
                    &mut || chunker.flush(),
                    &mut |frame| match frames_out.send(&frame) {
                        Ok(()) => health.add_with_rate("rgb_frames", 1),
                        Err(e) => health.error(e),
                    },
                );
            if let Err(e) = released {
                health.error(e);
            }
            match replay_pass {
                Some((passes, offset)) if passes > self.recorded_passes => {
                    // The old pass's frames all went out above: the clock is past them.
                    let unsent = frames.follow_loop(offset);
                    health.add("rgb_frames_past_loop_end", unsent as u64);
                    self.recorded_passes = passes;
                }
                _ => break,
            }
        }
    }

    /// Live frames: each paired with its rising edge on the event clock, in arrival order.
    fn release_live(&mut self, health: &mut Health) {
        let Some(live) = self.live.as_mut() else {
            return;
        };
        let now_us = live.epoch.elapsed().as_micros() as u64;
        let counted = self.chunker.consumer_mut();
        for (t, rising) in counted.edges.drain(..) {
            live.pairer.push_edge(t, rising, now_us);
        }
        live.pairer.advance_event_clock(counted.clock_us);
        while let Ok((frame, host_us)) = live.camera.frames.try_recv() {
            live.pairer.push_frame(FrameStamp {
                frame_id: frame.frame_id,
                device_t_us: frame.device_timestamp_ns / 1000,
                host_us,
            });
            live.awaiting.push(frame);
        }
        live.pairer.poll(&mut live.decisions);
        for decision in live.decisions.drain(..) {
            if let Some(frame) = live.awaiting.decide(&decision) {
                if let Err(e) = self.frames_out.send(&frame) {
                    health.error(e);
                }
            }
        }
        live.awaiting.trim();
        health.set_counter("rgb_frames_dropped_undecided", live.awaiting.dropped());
        let stats = live.pairer.stats();
        let counters = &live.camera.counters;
        health.set_counter("rgb_frames", counters.frames.load(Ordering::Relaxed));
        health.set_counter("rgb_dropped", counters.dropped.load(Ordering::Relaxed));
        health.set_counter("paired_frames", stats.paired);
        health.set_counter("unmatched_frames", stats.unmatched_frames);
        health.set_counter("double_edges", stats.double_edges);
        health.gauge("clock_offset_us", stats.offset_us);
        health.gauge("clock_drift_ppm", stats.drift_ppm);
        let errors = counters.errors.load(Ordering::Acquire);
        if errors > live.errors_seen {
            live.errors_seen = errors;
            if let Ok(last) = counters.last_error.lock() {
                health.error(&*last);
            }
        }
    }
}
