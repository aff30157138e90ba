//! preprocess daemon: wires config, iceoryx2 and the stage logic.

use anyhow::Context;
use evsbox_preprocess::{InputStats, PreprocessConfig};
use evsbox_runtime::prelude::*;
use evsbox_schemas::prelude::*;

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("preprocess", DaemonArgs::from_env(), &[FRAME_PAIRS]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let _config: PreprocessConfig = daemon.config.section("preprocess")?;
    let events: Inbox<PackedEvent, EventChunkHeader> =
        Inbox::open(&daemon.node, &EVENTS).context("event chunk subscriber")?;
    let rgb: Inbox<u8, RgbFrameHeader> =
        Inbox::open(&daemon.node, &RGB_FRAMES).context("RGB frame subscriber")?;
    let _pairs: Outbox<u8, FramePairHeader> =
        Outbox::open(&daemon.node, &FRAME_PAIRS).context("frame pair publisher")?;
    daemon.health.set_state(DaemonState::Degraded);
    daemon
        .health
        .note("counting input only; event image and pairing not built yet (issue #4)");

    let mut stats = InputStats::default();
    let mut rgb_frames = 0u64;
    let stop = daemon.run(&[events.listener(), rgb.listener()], |health, event| {
        let result = match event {
            LoopEvent::Input(0) => events
                .drain(|h, e| stats.observe_chunk(h, e), |e| health.error(e))
                .map(|_| ()),
            LoopEvent::Input(_) => rgb
                .drain(|_, _| rgb_frames += 1, |e| health.error(e))
                .map(|_| ()),
            _ => Ok(()),
        };
        if let Err(e) = result {
            health.error(e);
        }
        health.set_counter("chunks_in", stats.chunks);
        health.set_counter("events_in", stats.cd_events);
        health.set_counter("frame_starts_in", stats.rising_edges);
        health.set_counter("inconsistent_chunks", stats.inconsistent_chunks);
        health.set_counter("missed_chunks", events.sequence().missed);
        health.set_counter("producer_restarts", events.sequence().restarts);
        health.set_counter("rgb_frames_in", rgb_frames);
        health.gauge("last_event_t_us", stats.last_t_us as f64);
    })?;
    tracing::info!(?stop, "preprocess stopped");
    Ok(())
}
