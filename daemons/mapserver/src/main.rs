//! mapserver daemon: wires config, iceoryx2 and the stage logic.

use anyhow::Context;
use evsbox_mapserver::{snapshot_without_map, MapServerConfig};
use evsbox_runtime::ipc::FixedOutbox;
use evsbox_runtime::prelude::*;
use evsbox_runtime::rpc;
use evsbox_schemas::prelude::*;

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("mapserver", DaemonArgs::from_env(), &[MAP_VERSION]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let _config: MapServerConfig = daemon.config.section("mapserver")?;
    let features: Inbox<DynamicFeature, DynamicFeaturesHeader> =
        Inbox::open(&daemon.node, &DYNAMIC_FEATURES).context("dynamic features subscriber")?;
    let mut versions = FixedOutbox::<MapVersionChanged>::open(&daemon.node, &MAP_VERSION)
        .context("map version")?;
    let snapshot = rpc::open_map_snapshot(&daemon.node)?;
    let server = snapshot
        .server_builder()
        .initial_max_slice_len(MAX_SNAPSHOT_POINTS)
        .create()
        .map_err(|e| anyhow::anyhow!("map snapshot server: {e:?}"))?;
    let wakeup = rpc::open_wakeup(&daemon.node, &MAP_SNAPSHOT)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("map snapshot wake-up listener: {e:?}"))?;
    versions.send(MapVersionChanged::zeroed())?;
    daemon.health.set_state(DaemonState::Degraded);
    daemon
        .health
        .note("no static map loaded; maps not built yet (issue #6)");
    let dynamic_version = 0u64;
    let stop = daemon.run(&[features.listener(), &wakeup], |health, event| {
        match event {
            LoopEvent::Input(0) => match features.drain(|_, _| {}, |e| health.error(e)) {
                Ok(n) => health.add("feature_msgs_in", n as u64),
                Err(e) => health.error(e),
            },
            LoopEvent::Input(_) | LoopEvent::Tick => {
                let _ = wakeup.try_wait(|_| {});
                // Serve every waiting request; the tick also polls in case a wake-up was lost.
                loop {
                    let request = match server.receive() {
                        Ok(Some(r)) => r,
                        Ok(None) => break,
                        Err(e) => {
                            health.error(format!("snapshot receive: {e:?}"));
                            break;
                        }
                    };
                    if let Err(e) = request
                        .payload()
                        .header
                        .check(MessageKind::MapSnapshotRequest)
                    {
                        health.error(e);
                        continue;
                    }
                    let reply = snapshot_without_map(request.payload(), dynamic_version);
                    let sent = request.loan_slice_uninit(0).map(|mut r| {
                        *r.user_header_mut() = reply;
                        r.write_from_fn(|_| MapPoint::default())
                    });
                    match sent.map(|r| r.send()) {
                        Ok(Ok(())) => health.add_with_rate("snapshots", 1),
                        Ok(Err(e)) => health.error(format!("snapshot send: {e:?}")),
                        Err(e) => health.error(format!("snapshot loan: {e:?}")),
                    }
                }
            }
            LoopEvent::Timer(_) => {}
        }
    })?;
    tracing::info!(?stop, "mapserver stopped");
    Ok(())
}
