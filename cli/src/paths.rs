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

/// The daemons the supervisor of `domain` runs, one name per line (what `status --wait-alive`
/// waits for under `run --only`).
pub fn supervised_file(domain: &str) -> PathBuf {
    runtime_dir(domain).join("supervised")
}

/// The daemons a running supervisor of `domain` supervises, when one runs and says so.
pub fn supervised_daemons(domain: &str) -> Option<Vec<String>> {
    let pid: i32 = std::fs::read_to_string(supervisor_pid_file(domain))
        .ok()?
        .trim()
        .parse()
        .ok()?;
    // A stale file of a supervisor that was killed says nothing.
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), None).ok()?;
    let text = std::fs::read_to_string(supervised_file(domain)).ok()?;
    let names: Vec<String> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(str::to_string)
        .collect();
    (!names.is_empty()).then_some(names)
}
