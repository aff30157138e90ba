//! `evsbox status`: one line per daemon from the heartbeats — alive or dead, uptime, rates,
//! counters, last error. A daemon whose last heartbeat is older than
//! [`HEARTBEAT_DEAD_AFTER_MS`] is dead (well inside the 2 s promise).
//!
//! Owns: reading and interpreting heartbeats. Never: changes anything in the daemons.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, FixedInbox};
use evsbox_schemas::daemons_to_monitor::{
    DaemonState, Heartbeat, HEARTBEAT_DEAD_AFTER_MS, HEARTBEAT_PERIOD_MS,
};
use evsbox_schemas::message_header::wall_clock_ns;
use evsbox_schemas::services::{DAEMONS, HEARTBEATS};
use serde::Serialize;

/// What `evsbox status` knows about one daemon.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DaemonStatus {
    /// Daemon name.
    pub daemon: String,
    /// Fresh heartbeat and not stopping.
    pub alive: bool,
    /// Last reported state (`none` when never heard from).
    pub state: String,
    /// Process id of the last heartbeat.
    pub pid: Option<u32>,
    /// Uptime at the last heartbeat, s.
    pub uptime_s: Option<f64>,
    /// Age of the last heartbeat, ms.
    pub heartbeat_age_ms: Option<u64>,
    /// Metrics by name.
    pub metrics: BTreeMap<String, f64>,
    /// Daemon's note.
    pub note: String,
    /// Last error.
    pub last_error: String,
    /// Build version.
    pub version: String,
}

/// Why status could not be read.
#[derive(Debug, thiserror::Error)]
pub enum StatusError {
    /// iceoryx2 node.
    #[error(transparent)]
    Node(#[from] evsbox_runtime::ipc::NodeError),
    /// heartbeat subscription.
    #[error(transparent)]
    Port(#[from] evsbox_runtime::ipc::OpenPortError),
    /// receiving.
    #[error(transparent)]
    Receive(#[from] evsbox_runtime::ipc::PortError),
}

/// Turns the latest heartbeat per daemon into statuses, for every known daemon plus any other
/// that reported. `now_ns` is wall-clock time; `pid_alive` tells whether a process exists
/// (daemons run on this host, so a killed one is seen dead at once, before its heartbeat ages).
pub fn interpret(
    latest: &BTreeMap<String, Heartbeat>,
    now_ns: u64,
    pid_alive: impl Fn(u32) -> bool,
) -> Vec<DaemonStatus> {
    let mut names: Vec<String> = DAEMONS.iter().map(|s| s.to_string()).collect();
    for name in latest.keys() {
        if !names.contains(name) {
            names.push(name.clone());
        }
    }
    names
        .into_iter()
        .map(|daemon| match latest.get(&daemon) {
            None => DaemonStatus {
                daemon,
                alive: false,
                state: "none".into(),
                pid: None,
                uptime_s: None,
                heartbeat_age_ms: None,
                metrics: BTreeMap::new(),
                note: String::new(),
                last_error: String::new(),
                version: String::new(),
            },
            Some(hb) => {
                let age_ms = now_ns.saturating_sub(hb.header.publish_time_ns) / 1_000_000;
                let state = DaemonState::from_u32(hb.state);
                let alive = age_ms <= HEARTBEAT_DEAD_AFTER_MS
                    && state != Some(DaemonState::Stopping)
                    && pid_alive(hb.pid);
                DaemonStatus {
                    daemon,
                    alive,
                    state: state.map_or("unknown", DaemonState::as_str).to_string(),
                    pid: Some(hb.pid),
                    uptime_s: Some(hb.uptime_ms as f64 / 1000.0),
                    heartbeat_age_ms: Some(age_ms),
                    metrics: hb.metrics().map(|(n, _, v)| (n.to_string(), v)).collect(),
                    note: hb.note.as_str().to_string(),
                    last_error: hb.last_error.as_str().to_string(),
                    version: hb.version.as_str().to_string(),
                }
            }
        })
        .collect()
}

/// A heartbeat listener that can be polled repeatedly.
pub struct StatusReader {
    _node: iceoryx2::node::Node<iceoryx2::service::ipc::Service>,
    inbox: FixedInbox<Heartbeat>,
    latest: BTreeMap<String, Heartbeat>,
}

impl StatusReader {
    /// Subscribes to the heartbeats of `config`'s domain.
    pub fn new(config: &EvsboxConfig) -> Result<Self, StatusError> {
        let node = create_node(config, &format!("evsbox-status-{}", std::process::id()))?;
        let inbox = FixedInbox::<Heartbeat>::open(&node, &HEARTBEATS, 1)?;
        Ok(Self {
            _node: node,
            inbox,
            latest: BTreeMap::new(),
        })
    }

    /// Listens for `window` (at least one heartbeat period is wise) and returns the statuses.
    pub fn poll(&mut self, window: Duration) -> Result<Vec<DaemonStatus>, StatusError> {
        let until = Instant::now() + window;
        loop {
            let latest = &mut self.latest;
            self.inbox.drain(|hb| {
                let name = hb.daemon.as_str().to_string();
                let newer = latest
                    .get(&name)
                    .is_none_or(|old| old.header.publish_time_ns <= hb.header.publish_time_ns);
                if newer {
                    latest.insert(name, *hb);
                }
            })?;
            if Instant::now() >= until {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(interpret(&self.latest, wall_clock_ns(), process_exists))
    }
}

/// Whether process `pid` exists on this host (signal 0 probes without sending anything).
pub fn process_exists(pid: u32) -> bool {
    match nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), None) {
        Ok(()) => true,
        // exists but belongs to another user
        Err(nix::errno::Errno::EPERM) => true,
        Err(_) => false,
    }
}

/// The listening window of a one-shot `evsbox status`.
pub fn default_window() -> Duration {
    Duration::from_millis(HEARTBEAT_PERIOD_MS + 150)
}

fn human_number(value: f64) -> String {
    let abs = value.abs();
    if abs >= 1e9 {
        format!("{:.2}G", value / 1e9)
    } else if abs >= 1e6 {
        format!("{:.2}M", value / 1e6)
    } else if abs >= 1e4 {
        format!("{:.1}k", value / 1e3)
    } else if value.fract() == 0.0 {
        format!("{value:.0}")
    } else {
        format!("{value:.2}")
    }
}

/// One human line per daemon.
pub fn render_table(statuses: &[DaemonStatus]) -> String {
    let mut out = String::new();
    for s in statuses {
        let liveness = if s.alive { "alive" } else { "DEAD" };
        let uptime = s.uptime_s.map_or("-".to_string(), |u| format!("{u:.1}s"));
        let pid = s.pid.map_or("-".to_string(), |p| p.to_string());
        let metrics: Vec<String> = s
            .metrics
            .iter()
            .filter(|(_, v)| **v != 0.0)
            .map(|(k, v)| format!("{k}={}", human_number(*v)))
            .collect();
        out.push_str(&format!(
            "{:<11} {:<5} {:<9} pid {:<8} up {:<8} {}",
            s.daemon,
            liveness,
            s.state,
            pid,
            uptime,
            metrics.join(" ")
        ));
        if !s.note.is_empty() {
            out.push_str(&format!("  [{}]", s.note));
        }
        if !s.last_error.is_empty() {
            out.push_str(&format!("  last error: {}", s.last_error));
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::fixed_str::FixedStr;

    fn heartbeat(name: &str, age_ms: u64, now_ns: u64, state: DaemonState) -> Heartbeat {
        let mut hb = Heartbeat::zeroed();
        hb.daemon = FixedStr::new(name);
        hb.state = state as u32;
        hb.header.publish_time_ns = now_ns - age_ms * 1_000_000;
        hb
    }

    #[test]
    fn stale_stopping_and_missing_daemons_are_not_alive() {
        let now = 10_000_000_000_000u64;
        let mut latest = BTreeMap::new();
        latest.insert(
            "capture".into(),
            heartbeat("capture", 100, now, DaemonState::Running),
        );
        latest.insert(
            "tracker".into(),
            heartbeat("tracker", 1500, now, DaemonState::Running),
        );
        latest.insert(
            "depth".into(),
            heartbeat("depth", 10, now, DaemonState::Stopping),
        );
        latest.insert(
            "extra".into(),
            heartbeat("extra", 10, now, DaemonState::Degraded),
        );
        let mut killed = heartbeat("optimizer", 10, now, DaemonState::Running);
        killed.pid = 4242;
        latest.insert("optimizer".into(), killed);
        let statuses = interpret(&latest, now, |pid| pid != 4242);
        let alive: BTreeMap<&str, bool> = statuses
            .iter()
            .map(|s| (s.daemon.as_str(), s.alive))
            .collect();
        assert!(alive["capture"]);
        assert!(!alive["tracker"]);
        assert!(!alive["depth"]);
        assert!(!alive["gateway"]);
        assert!(alive["extra"]);
        assert!(!alive["optimizer"]);
        assert_eq!(statuses.len(), 8);
        let table = render_table(&statuses);
        assert!(table.contains("tracker     DEAD"), "{table}");
    }
}
