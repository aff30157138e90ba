//! tracker daemon: wires config, iceoryx2 and the stage logic.

use anyhow::Context;
use evsbox_runtime::ipc::FixedOutbox;
use evsbox_runtime::prelude::*;
use evsbox_schemas::prelude::*;
use evsbox_tracker::TrackerConfig;

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("tracker", DaemonArgs::from_env(), &[TRACKS]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: TrackerConfig = daemon.config.section("tracker")?;
    let pairs: Inbox<u8, FramePairHeader> =
        Inbox::open(&daemon.node, &FRAME_PAIRS).context("frame pair subscriber")?;
    let _tracks = FixedOutbox::<Tracks>::open(&daemon.node, &TRACKS).context("tracks publisher")?;
    daemon.health.set_state(DaemonState::Degraded);
    daemon.health.note(&format!(
        "backend {:?} configured; tracking not built yet (issue #8): no tracks published",
        config.backend
    ));
    let stop = daemon.run(&[pairs.listener()], |health, event| {
        if let LoopEvent::Input(_) = event {
            match pairs.drain(|_, _| {}, |e| health.error(e)) {
                Ok(n) => health.add_with_rate("frame_pairs_in", n as u64),
                Err(e) => health.error(e),
            }
        }
    })?;
    tracing::info!(?stop, "tracker stopped");
    Ok(())
}
