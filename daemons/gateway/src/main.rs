//! gateway daemon: wires config, iceoryx2 and the bridge logic.

use evsbox_gateway::GatewayConfig;
use evsbox_runtime::prelude::*;
use evsbox_runtime::rpc;

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("gateway", DaemonArgs::from_env(), &[]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: GatewayConfig = daemon.config.section("gateway")?;
    let localize = rpc::open_localize(&daemon.node)?;
    let _client = rpc::localize_client(&localize)?;
    daemon
        .health
        .set_state(evsbox_schemas::daemons_to_monitor::DaemonState::Degraded);
    daemon.health.note(&format!(
        "HTTP API on {} not built yet (issue #9); localize client ready",
        config.listen
    ));
    let stop = daemon.run(&[], |_health, _event| {})?;
    tracing::info!(?stop, "gateway stopped");
    Ok(())
}
