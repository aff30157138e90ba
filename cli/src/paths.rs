//! Where the supervisor keeps its pid file and log, per domain.
//!
//! Owns: the runtime directory layout. Never: anything durable (it is all under /tmp or
//! $XDG_RUNTIME_DIR and may vanish at reboot).

use std::path::PathBuf;

/// Runtime directory of `domain`: `$XDG_RUNTIME_DIR/evsbox-<domain>` or `/tmp/evsbox-<domain>`.
pub fn runtime_dir(domain: &str) -> PathBuf {
    let base = std::env::var_os("XDG_RUNTIME_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/tmp"));
    base.join(format!("evsbox-{domain}"))
}

/// Pid file of the supervisor of `domain`.
pub fn supervisor_pid_file(domain: &str) -> PathBuf {
    runtime_dir(domain).join("supervisor.pid")
}

/// Default log file of a detached supervisor.
pub fn default_log_file(domain: &str) -> PathBuf {
    runtime_dir(domain).join("run.log")
}
