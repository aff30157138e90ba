//! capture daemon: wires config, iceoryx2 and the event source. Logic lives in the library.

use std::time::{Duration, Instant};

use anyhow::Context;
use evsbox_capture::test_pattern::TestPattern;
use evsbox_capture::{CaptureConfig, EventSourceKind};
use evsbox_runtime::prelude::*;
use evsbox_schemas::prelude::*;

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("capture", DaemonArgs::from_env(), &[EVENTS, RGB_FRAMES]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: CaptureConfig = daemon.config.section("capture")?;
    let mut events: Outbox<PackedEvent, EventChunkHeader> =
        Outbox::open(&daemon.node, &EVENTS).context("event chunk publisher")?;
    let _rgb: Outbox<u8, RgbFrameHeader> =
        Outbox::open(&daemon.node, &RGB_FRAMES).context("RGB frame publisher")?;

    let mut pattern = match config.event_source {
        EventSourceKind::TestPattern => {
            daemon
                .health
                .note("event source: test pattern; RGB source: none yet");
            Some(TestPattern::new(
                config.width,
                config.height,
                config.test_pattern_rate_eps,
                config.chunk_us,
            ))
        }
        EventSourceKind::None => {
            daemon.health.set_state(DaemonState::Degraded);
            daemon
                .health
                .note("event source: none configured; publishing nothing");
            None
        }
    };
    let started = Instant::now();
    let mut buffer = Vec::new();
    let pace = Duration::from_millis(5);
    let stop = daemon.run_with_timers(&[], &[pace], |health, event| {
        let (LoopEvent::Timer(_), Some(pattern)) = (event, pattern.as_mut()) else {
            return;
        };
        // Real-time pacing: emit every chunk whose end has passed on the wall clock.
        let now_us = started.elapsed().as_micros() as u64;
        while pattern.next_begin_us() + config.chunk_us as u64 <= now_us {
            let span = pattern.next_chunk(&mut buffer);
            let mut header = EventChunkHeader::zeroed();
            header.base_t_us = span.begin_us;
            header.first_t_us = buffer
                .first()
                .map_or(span.begin_us, |e| span.begin_us + e.dt_us as u64);
            header.last_t_us = buffer
                .last()
                .map_or(span.begin_us, |e| span.begin_us + e.dt_us as u64);
            header.cd_count = span.cd_count;
            header.trigger_count = span.trigger_count;
            header.width = config.width;
            header.height = config.height;
            header.dropped_chunks_total = events.failed_sends;
            match events.send_copy(header, &buffer) {
                Ok(()) => {
                    health.add_with_rate("events", span.cd_count as u64);
                    health.add_with_rate("triggers", span.trigger_count as u64);
                    health.add("chunks", 1);
                }
                Err(e) => health.error(e),
            }
        }
        health.set_counter("dropped_chunks", events.failed_sends);
    })?;
    tracing::info!(?stop, "capture stopped");
    Ok(())
}
