//! evsbox-runtime: the one way an evsbox daemon starts, logs, reports health and stops.
//!
//! Owns: configuration loading and validation, logging set-up, the systemd protocol
//! (READY, WATCHDOG, STOPPING), the iceoryx2 node (with dead-node clean-up), the shared-memory
//! capacity check, typed ports built from `evsbox-schemas` service specs, the heartbeat, and
//! the event loop that ends on SIGTERM/SIGINT. Never: stage logic; that lives in each daemon's
//! `lib.rs`.
//!
//! A daemon's `main.rs` is a handful of lines:
//!
//! ```no_run
//! use evsbox_runtime::prelude::*;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let mut daemon = Daemon::start("tracker", DaemonArgs::from_env(), &[])?;
//! daemon.health.note("nothing to do yet");
//! let stop = daemon.run(&[], |_health, _event| {})?;
//! println!("stopped: {stop:?}");
//! # Ok(())
//! # }
//! ```
#![warn(missing_docs)]

pub mod config;
pub mod daemon;
pub mod health;
pub mod ipc;
pub mod leftovers;
pub mod logging;
pub mod rpc;
pub mod shm;
pub mod systemd;

/// The imports a daemon's `main.rs` needs.
pub mod prelude {
    pub use crate::config::{ConfigError, EvsboxConfig, Validate};
    pub use crate::daemon::{Daemon, DaemonArgs, LoopEvent, RunError, StartError, StopReason};
    pub use crate::health::{Health, Subject};
    pub use crate::ipc::{Inbox, Outbox, PortError, ServiceOpenError};
}
