//! capture daemon: wires config, iceoryx2 and the event source. Logic lives in the library.

use std::time::{Duration, Instant};

use anyhow::Context;
use evsbox_capture::chunker::{ChunkInfo, ChunkPolicy, Chunker};
use evsbox_capture::sources::raw_replay::{Pacing, RawReplay, ReplayState};
use evsbox_capture::test_pattern::TestPattern;
use evsbox_capture::{CaptureConfig, ChunkMode, EventSourceKind, ReplayPacing};
use evsbox_runtime::prelude::*;
use evsbox_schemas::prelude::*;

/// Wall time the loop gives the source per timer tick, so heartbeats keep flowing.
const PUMP_BUDGET: Duration = Duration::from_millis(20);

/// Publishes finished chunks and counts what went out.
struct ChunkPublisher {
    outbox: Outbox<PackedEvent, EventChunkHeader>,
    width: u16,
    height: u16,
    cd: u64,
    triggers: u64,
    chunks: u64,
    errors: Vec<String>,
}

impl ChunkPublisher {
    fn publish(&mut self, info: &ChunkInfo, packed: &[PackedEvent], decode_errors: u64) {
        let mut header = EventChunkHeader::zeroed();
        header.base_t_us = info.base_t_us;
        header.first_t_us = info.first_t_us;
        header.last_t_us = info.last_t_us;
        header.cd_count = info.cd_count;
        header.trigger_count = info.trigger_count;
        header.width = self.width;
        header.height = self.height;
        header.decode_errors_total = decode_errors;
        header.dropped_chunks_total = self.outbox.failed_sends;
        match self.outbox.send_copy(header, packed) {
            Ok(()) => {
                self.cd += info.cd_count as u64;
                self.triggers += info.trigger_count as u64;
                self.chunks += 1;
            }
            // a slow subscriber never blocks the source: the chunk is dropped and counted
            Err(e) => self.errors.push(e.to_string()),
        }
    }
}

enum Source {
    None,
    TestPattern(TestPattern, Instant),
    Replay(Box<RawReplay>, bool),
}

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("capture", DaemonArgs::from_env(), &[EVENTS, RGB_FRAMES]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: CaptureConfig = daemon.config.section("capture")?;
    let events: Outbox<PackedEvent, EventChunkHeader> =
        Outbox::open(&daemon.node, &EVENTS).context("event chunk publisher")?;
    let _rgb: Outbox<u8, RgbFrameHeader> =
        Outbox::open(&daemon.node, &RGB_FRAMES).context("RGB frame publisher")?;

    let (mut width, mut height) = (config.width, config.height);
    let mut source = match config.event_source {
        EventSourceKind::TestPattern => {
            daemon
                .health
                .note("event source: test pattern; RGB source: none yet");
            Source::TestPattern(
                TestPattern::new(width, height, config.test_pattern_rate_eps, config.chunk_us),
                Instant::now(),
            )
        }
        EventSourceKind::RawReplay => {
            let pacing = match config.replay_pacing {
                ReplayPacing::Realtime => Pacing::RealTime,
                ReplayPacing::Fast => Pacing::AsFastAsPossible,
            };
            let replay =
                RawReplay::open(config.replay_file.as_ref(), pacing, config.replay_loop)
                    .with_context(|| format!("capture.replay_file = {:?}", config.replay_file))?;
            (width, height) = replay.geometry();
            daemon.health.note(&format!(
                "event source: replay of {} ({:?}{})",
                config.replay_file,
                config.replay_pacing,
                if config.replay_loop { ", looping" } else { "" }
            ));
            Source::Replay(Box::new(replay), false)
        }
        EventSourceKind::Usb => {
            anyhow::bail!("event_source = \"usb\": the live camera source is not wired into this release's daemon yet; use raw-replay or test-pattern")
        }
        EventSourceKind::None => {
            daemon.health.set_state(DaemonState::Degraded);
            daemon
                .health
                .note("event source: none configured; publishing nothing");
            Source::None
        }
    };
    let policy = match config.chunk_mode {
        ChunkMode::Time => ChunkPolicy::Time {
            slice_us: config.chunk_us as u64,
        },
        ChunkMode::Count => ChunkPolicy::Count {
            events: config.chunk_events as usize,
        },
    };
    let mut out = ChunkPublisher {
        outbox: events,
        width,
        height,
        cd: 0,
        triggers: 0,
        chunks: 0,
        errors: Vec::new(),
    };
    let mut pattern_buffer = Vec::new();
    let pace = Duration::from_millis(2);
    let stop = daemon.run_with_timers(&[], &[pace], |health, event| {
        if event != LoopEvent::Timer(0) {
            return;
        }
        let before = (out.cd, out.triggers, out.chunks);
        match &mut source {
            Source::None => {}
            Source::TestPattern(pattern, started) => {
                let now_us = started.elapsed().as_micros() as u64;
                while pattern.next_begin_us() + config.chunk_us as u64 <= now_us {
                    let span = pattern.next_chunk(&mut pattern_buffer);
                    let info = ChunkInfo {
                        base_t_us: span.begin_us,
                        first_t_us: pattern_buffer
                            .first()
                            .map_or(span.begin_us, |e| span.begin_us + e.dt_us as u64),
                        last_t_us: pattern_buffer
                            .last()
                            .map_or(span.begin_us, |e| span.begin_us + e.dt_us as u64),
                        cd_count: span.cd_count,
                        trigger_count: span.trigger_count,
                    };
                    out.publish(&info, &pattern_buffer, 0);
                }
            }
            Source::Replay(replay, finished) => {
                if !*finished {
                    let errors = replay.decode_errors();
                    let mut chunker =
                        Chunker::new(policy, |info, packed| out.publish(info, packed, errors));
                    let state = replay.pump(&mut chunker, PUMP_BUDGET);
                    // Time chunks end at slice boundaries: flush only at the end of the file.
                    match state {
                        Ok(ReplayState::Finished) => {
                            chunker.flush();
                            *finished = true;
                            health.note("replay finished; publishing nothing more");
                        }
                        Ok(ReplayState::Running) => chunker.flush(),
                        Err(e) => {
                            chunker.flush();
                            *finished = true;
                            health.error(e);
                        }
                    }
                    health.set_counter("decode_errors", replay.decode_errors());
                    health.set_counter("replay_loops", replay.loops_done);
                }
            }
        }
        for e in out.errors.drain(..) {
            health.error(e);
        }
        health.add_with_rate("events", out.cd - before.0);
        health.add_with_rate("triggers", out.triggers - before.1);
        health.add("chunks", out.chunks - before.2);
        health.set_counter("dropped_chunks", out.outbox.failed_sends);
    })?;
    tracing::info!(?stop, "capture stopped");
    Ok(())
}
