//! optimizer daemon: wires config, iceoryx2 and the stage logic.

use evsbox_optimizer::{answer, OptimizerConfig};
use evsbox_runtime::config::FeaturesSection;
use evsbox_runtime::prelude::*;
use evsbox_runtime::rpc;
use evsbox_schemas::prelude::*;

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("optimizer", DaemonArgs::from_env(), &[]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: OptimizerConfig = daemon.config.section("optimizer")?;
    let localize = rpc::open_localize(&daemon.node)?;
    let server = localize
        .server_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("localize server: {e:?}"))?;
    let wakeup = rpc::open_wakeup(&daemon.node, &LOCALIZE)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("localize wake-up listener: {e:?}"))?;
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
        "method {:?} configured; {feature_note}; solvers not built yet (issue #9): answers NotImplemented",
        config.method
    ));
    let stop = daemon.run(&[&wakeup], |health, _event| {
        let _ = wakeup.try_wait(|_| {});
        loop {
            let request = match server.receive() {
                Ok(Some(r)) => r,
                Ok(None) => break,
                Err(e) => {
                    health.error(format!("localize receive: {e:?}"));
                    break;
                }
            };
            let header = request.user_header();
            if let Err(e) = header.header.check(MessageKind::LocalizeRequest) {
                health.error(e);
                continue;
            }
            let reply = answer(header, request.payload());
            match request.send_copy(reply) {
                Ok(()) => health.add_with_rate("queries", 1),
                Err(e) => health.error(format!("localize reply: {e:?}")),
            }
        }
    })?;
    tracing::info!(?stop, "optimizer stopped");
    Ok(())
}
