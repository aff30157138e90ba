//! The daemon life cycle: start (config, logging, /dev/shm check, node, heartbeat), run (event
//! loop on an iceoryx2 WaitSet: input wake-ups and a tick), stop (SIGTERM/SIGINT → STOPPING=1,
//! ports released, exit 0).
//!
//! Owns: the order of start-up steps and the loop. Never: stage logic, or a blocking call in
//! the loop other than the WaitSet wait.

use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
use evsbox_schemas::daemons_to_monitor::{DaemonState, Heartbeat, HEARTBEAT_PERIOD_MS};
use evsbox_schemas::services::{PubSubSpec, HEARTBEATS};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;

use crate::config::{ConfigError, EvsboxConfig};
use crate::health::Health;
use crate::ipc::{create_node, FixedOutbox, NodeError, OpenPortError};
use crate::logging::{self, LogSink};
use crate::shm::{self, ShmCheckError};
use crate::systemd;

/// Build version reported in heartbeats.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// Command line of every daemon.
#[derive(Debug, Clone, Parser)]
#[command(
    version,
    about = "An evsbox daemon (normally started by `evsbox run` or systemd)."
)]
pub struct DaemonArgs {
    /// Configuration file (default: $EVSBOX_CONFIG, then /etc/evsbox/evsbox.toml, then the
    /// built-in defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Load and validate the configuration, print the result, and exit.
    #[arg(long)]
    pub check_config: bool,
}

impl DaemonArgs {
    /// Parses the process's arguments (exits with usage on error, as CLIs do).
    pub fn from_env() -> Self {
        Self::parse()
    }
}

/// Why a daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// Configuration problem.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// /dev/shm too small or missing.
    #[error(transparent)]
    Shm(#[from] ShmCheckError),
    /// iceoryx2 node.
    #[error(transparent)]
    Node(#[from] NodeError),
    /// A service or port.
    #[error(transparent)]
    Port(#[from] OpenPortError),
    /// `--check-config` was given and the configuration is valid: nothing to run.
    #[error("configuration is valid")]
    ConfigChecked,
}

/// Why the loop failed (as opposed to stopping on request).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// WaitSet creation or attachment failed.
    #[error("event loop set-up failed: {0}")]
    Setup(#[source] crate::ipc::Cause),
    /// Waiting failed.
    #[error("event loop wait failed: {0}")]
    Wait(#[source] crate::ipc::Cause),
}

/// How the loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// SIGTERM.
    Terminated,
    /// SIGINT.
    Interrupted,
}

/// What woke the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopEvent {
    /// The input with this index (in the order given to [`Daemon::run`]) has new data.
    Input(usize),
    /// The timer with this index (in the order given to [`Daemon::run`]) fired.
    Timer(usize),
    /// The periodic tick, just before the heartbeat is published.
    Tick,
}

/// A started daemon.
pub struct Daemon {
    /// Daemon name.
    pub name: &'static str,
    /// Loaded, validated configuration.
    pub config: EvsboxConfig,
    /// The iceoryx2 node all ports are created from.
    pub node: Node<ipc::Service>,
    /// Reported health.
    pub health: Health,
    /// Where logs go.
    pub log_sink: LogSink,
    heartbeat: FixedOutbox<Heartbeat>,
    tick: Duration,
}

impl Daemon {
    /// Starts daemon `name` that will publish on `publishes` (for the /dev/shm check).
    pub fn start(
        name: &'static str,
        args: DaemonArgs,
        publishes: &[PubSubSpec],
    ) -> Result<Self, StartError> {
        let config = EvsboxConfig::load(args.config.as_deref())?;
        if args.check_config {
            println!("{name}: configuration from {} is valid", config.origin);
            return Err(StartError::ConfigChecked);
        }
        let log_sink = logging::init(name, &config.logging);
        let mut needs: Vec<PubSubSpec> = publishes.to_vec();
        needs.push(HEARTBEATS);
        shm::check(
            &config.runtime.shm_dir,
            &needs,
            config.runtime.shm_headroom_mib,
        )?;
        let node = create_node(&config, &format!("evsbox-{name}"))?;
        let heartbeat = FixedOutbox::<Heartbeat>::open(&node, &HEARTBEATS)?;
        let mut tick = Duration::from_millis(HEARTBEAT_PERIOD_MS);
        if let Some(watchdog) = systemd::watchdog_interval() {
            tick = tick.min(watchdog);
        }
        tracing::info!(
            daemon = name,
            version = VERSION,
            config = %config.origin,
            domain = %config.runtime.domain,
            "started"
        );
        Ok(Self {
            name,
            config,
            node,
            health: Health::new(name),
            log_sink,
            heartbeat,
            tick,
        })
    }

    /// Publishes a heartbeat now.
    pub fn publish_heartbeat(&mut self) {
        let hb = self.health.heartbeat(VERSION);
        if let Err(e) = self.heartbeat.send(hb) {
            tracing::warn!(error = %e, "heartbeat not published");
        }
    }

    /// Runs the loop until SIGTERM or SIGINT: `handler` gets every input wake-up and tick.
    pub fn run(
        &mut self,
        inputs: &[&Listener<ipc::Service>],
        handler: impl FnMut(&mut Health, LoopEvent),
    ) -> Result<StopReason, RunError> {
        self.run_with_timers(inputs, &[], handler)
    }

    /// As [`Daemon::run`], plus periodic `timers` reported as [`LoopEvent::Timer`].
    pub fn run_with_timers(
        &mut self,
        inputs: &[&Listener<ipc::Service>],
        timers: &[Duration],
        mut handler: impl FnMut(&mut Health, LoopEvent),
    ) -> Result<StopReason, RunError> {
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| RunError::Setup(Box::new(e)))?;
        let tick_guard = waitset
            .attach_interval(self.tick)
            .map_err(|e| RunError::Setup(Box::new(e)))?;
        let mut input_guards = Vec::with_capacity(inputs.len());
        for listener in inputs {
            input_guards.push(
                waitset
                    .attach_notification(*listener)
                    .map_err(|e| RunError::Setup(Box::new(e)))?,
            );
        }
        let mut timer_guards = Vec::with_capacity(timers.len());
        for period in timers {
            timer_guards.push(
                waitset
                    .attach_interval(*period)
                    .map_err(|e| RunError::Setup(Box::new(e)))?,
            );
        }
        if self.health.state() == DaemonState::Starting {
            self.health.set_state(DaemonState::Running);
        }
        self.publish_heartbeat();
        systemd::notify_ready(&format!("{} running", self.name));

        let result = waitset.wait_and_process(|attachment| {
            for (index, guard) in input_guards.iter().enumerate() {
                if attachment.has_event_from(guard) {
                    handler(&mut self.health, LoopEvent::Input(index));
                }
            }
            for (index, guard) in timer_guards.iter().enumerate() {
                if attachment.has_event_from(guard) {
                    handler(&mut self.health, LoopEvent::Timer(index));
                }
            }
            if attachment.has_event_from(&tick_guard) {
                handler(&mut self.health, LoopEvent::Tick);
                self.publish_heartbeat();
                systemd::notify_watchdog();
            }
            CallbackProgression::Continue
        });
        let reason = match result {
            Ok(WaitSetRunResult::Interrupt) => StopReason::Interrupted,
            Ok(_) => StopReason::Terminated,
            Err(e) => return Err(RunError::Wait(Box::new(e))),
        };
        systemd::notify_stopping();
        self.health.set_state(DaemonState::Stopping);
        self.publish_heartbeat();
        tracing::info!(daemon = self.name, ?reason, "stopping");
        Ok(reason)
    }
}

/// This host's name (`/etc/hostname`, else "evsbox"): what the gateway announces on the LAN
/// and what the bridge names the box by when `[bridge] box` is empty.
pub fn host_name() -> String {
    std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "evsbox".into())
}
