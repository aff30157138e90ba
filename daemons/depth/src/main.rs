//! depth daemon: wires config, iceoryx2 and the stage logic.

use anyhow::Context;
use evsbox_depth::DepthConfig;
use evsbox_runtime::config::FeaturesSection;
use evsbox_runtime::ipc::FixedInbox;
use evsbox_runtime::prelude::*;
use evsbox_schemas::prelude::*;

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("depth", DaemonArgs::from_env(), &[DYNAMIC_FEATURES]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: DepthConfig = daemon.config.section("depth")?;
    let pairs: Inbox<u8, FramePairHeader> =
        Inbox::open(&daemon.node, &FRAME_PAIRS).context("frame pair subscriber")?;
    let tracks =
        FixedInbox::<Tracks>::open(&daemon.node, &TRACKS, 0).context("tracks subscriber")?;
    let _features: Outbox<DynamicFeature, DynamicFeaturesHeader> =
        Outbox::open(&daemon.node, &DYNAMIC_FEATURES).context("dynamic features publisher")?;
    let features: FeaturesSection = daemon.config.section("features")?;
    let chosen = evsbox_vision::backend::choose_configured(
        &features.backend,
        &features.models_dir,
        features.max_features,
        features.intra_threads,
    )?;
    chosen.log();
    let feature_note = &chosen.note;
    daemon.health.set_state(DaemonState::Degraded);
    daemon.health.note(&format!(
        "backend {:?} configured; {feature_note}; depth not built yet (issue #8): no features published",
        config.backend
    ));
    let stop = daemon.run(&[pairs.listener(), tracks.listener()], |health, event| {
        let result = match event {
            LoopEvent::Input(0) => pairs
                .drain(|_, _| {}, |e| health.error(e))
                .map(|n| health.add("frame_pairs_in", n as u64)),
            LoopEvent::Input(_) => tracks
                .drain(|_| {})
                .map(|n| health.add("tracks_in", n as u64)),
            _ => Ok(()),
        };
        if let Err(e) = result {
            health.error(e);
        }
    })?;
    tracing::info!(?stop, "depth stopped");
    Ok(())
}
