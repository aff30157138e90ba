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

/// The box's health in one object, for monitoring (`evsbox status --health`): healthy when
/// every daemon is alive and none is degraded.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct HealthSummary {
    /// Every daemon alive and running (not degraded).
    pub healthy: bool,
    /// Daemons alive.
    pub alive: usize,
    /// Daemons expected.
    pub expected: usize,
    /// Alive but degraded (a fallback runs, a source is missing), with their notes.
    pub degraded: BTreeMap<String, String>,
    /// Not alive, with what is known: the last error, or the systemd unit's state.
    pub dead: BTreeMap<String, String>,
    /// Last error of each daemon that reported one.
    pub last_errors: BTreeMap<String, String>,
    /// Errors counted by the daemons since they started.
    pub errors_total: f64,
    /// Devices the lifelong map's last refresh left out (their views do not fit the map):
    /// not a daemon's health, but for the operator to look at.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub flagged_devices: Vec<String>,
}

/// Summarizes `statuses`; `unit_state(daemon)` says what systemd knows of a dead daemon's
/// unit (None without systemd).
pub fn summarize(
    statuses: &[DaemonStatus],
    unit_state: impl Fn(&str) -> Option<String>,
) -> HealthSummary {
    let mut summary = HealthSummary {
        healthy: true,
        alive: 0,
        expected: statuses.len(),
        degraded: BTreeMap::new(),
        dead: BTreeMap::new(),
        last_errors: BTreeMap::new(),
        errors_total: 0.0,
        flagged_devices: Vec::new(),
    };
    for s in statuses {
        summary.errors_total += s.metrics.get("errors").copied().unwrap_or(0.0);
        if !s.last_error.is_empty() {
            summary
                .last_errors
                .insert(s.daemon.clone(), s.last_error.clone());
        }
        if s.alive {
            summary.alive += 1;
            if s.state == DaemonState::Degraded.as_str() {
                summary.healthy = false;
                summary.degraded.insert(s.daemon.clone(), s.note.clone());
            }
        } else {
            summary.healthy = false;
            let known = unit_state(&s.daemon).unwrap_or_else(|| match s.state.as_str() {
                "none" => "never heard from".to_string(),
                _ if s.last_error.is_empty() => "no heartbeat".to_string(),
                _ => format!("no heartbeat; last error: {}", s.last_error),
            });
            summary.dead.insert(s.daemon.clone(), known);
        }
    }
    summary
}

/// What systemd says of `evsbox-<daemon>.service` (active state, sub-state, restarts), when
/// systemd runs this host and knows the unit.
pub fn systemd_unit_state(daemon: &str) -> Option<String> {
    if !std::path::Path::new("/run/systemd/system").is_dir() {
        return None;
    }
    let output = std::process::Command::new("systemctl")
        .args([
            "show",
            "--property=LoadState,ActiveState,SubState,NRestarts,Result",
            &format!("evsbox-{daemon}.service"),
        ])
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&output.stdout);
    let field = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(&format!("{name}=")))
            .unwrap_or("")
            .to_string()
    };
    if field("LoadState") != "loaded" {
        return None;
    }
    Some(format!(
        "unit {} ({}), result {}, {} restarts",
        field("ActiveState"),
        field("SubState"),
        field("Result"),
        field("NRestarts")
    ))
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
            self.inbox
                .drain(|hb| evsbox_schemas::daemons_to_monitor::keep_latest(latest, hb))?;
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

    fn status(daemon: &str, alive: bool, state: &str, error: &str, errors: f64) -> DaemonStatus {
        DaemonStatus {
            daemon: daemon.into(),
            alive,
            state: state.into(),
            pid: Some(1),
            uptime_s: Some(1.0),
            heartbeat_age_ms: Some(10),
            metrics: [("errors".to_string(), errors)].into_iter().collect(),
            note: format!("{daemon} note"),
            last_error: error.into(),
            version: "0.1.0".into(),
        }
    }

    #[test]
    fn the_summary_names_degraded_and_dead_daemons_with_what_is_known() {
        let all = vec![
            status("capture", true, "running", "", 0.0),
            status("tracker", true, "degraded", "model missing", 2.0),
            status("depth", false, "running", "boom", 5.0),
            status("gateway", false, "none", "", 0.0),
        ];
        let summary = summarize(&all, |d| {
            (d == "gateway").then(|| "unit failed".to_string())
        });
        assert!(!summary.healthy);
        assert_eq!((summary.alive, summary.expected), (2, 4));
        assert_eq!(summary.degraded["tracker"], "tracker note");
        assert_eq!(summary.dead["depth"], "no heartbeat; last error: boom");
        assert_eq!(summary.dead["gateway"], "unit failed");
        assert_eq!(summary.errors_total, 7.0);
        assert_eq!(summary.last_errors.len(), 2);
        let fine = summarize(&all[..1], |_| None);
        assert!(fine.healthy && fine.dead.is_empty() && fine.degraded.is_empty());
    }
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
