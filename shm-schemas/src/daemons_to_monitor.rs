//! every daemon → `evsbox status` and monitors: the heartbeat.
//!
//! One service, one publisher per daemon, history 1 so that a monitor that starts late still
//! sees each daemon's latest record. A heartbeat older than [`HEARTBEAT_DEAD_AFTER_MS`] means
//! the daemon is dead or hung.

use iceoryx2::prelude::ZeroCopySend;

use crate::fixed_str::FixedStr;
use crate::message_header::MessageHeader;

/// A daemon publishes its heartbeat this often.
pub const HEARTBEAT_PERIOD_MS: u64 = 250;
/// A heartbeat older than this marks the daemon dead (well inside the 2 s promise).
pub const HEARTBEAT_DEAD_AFTER_MS: u64 = 1200;
/// Most named metrics one heartbeat carries.
pub const MAX_METRICS: usize = 24;

/// Life-cycle state of a daemon.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum DaemonState {
    /// Setting up.
    Starting = 1,
    /// Serving.
    Running = 2,
    /// Serving with a reduced function (e.g. a fallback backend, or no algorithm yet).
    Degraded = 3,
    /// Shutting down after SIGTERM.
    Stopping = 4,
}

impl DaemonState {
    /// Decodes the wire value.
    pub fn from_u32(value: u32) -> Option<Self> {
        Some(match value {
            1 => Self::Starting,
            2 => Self::Running,
            3 => Self::Degraded,
            4 => Self::Stopping,
            _ => return None,
        })
    }

    /// Lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Starting => "starting",
            Self::Running => "running",
            Self::Degraded => "degraded",
            Self::Stopping => "stopping",
        }
    }
}

/// Whether a metric is a cumulative count, a per-second rate or a current value.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum MetricKind {
    /// Cumulative since start.
    Counter = 1,
    /// Per second over the last heartbeat period.
    Rate = 2,
    /// Current value.
    Gauge = 3,
}

/// One named number.
#[derive(Clone, Copy, Debug, Default, ZeroCopySend)]
#[repr(C)]
pub struct Metric {
    /// Name, e.g. `events_per_s`.
    pub name: FixedStr<28>,
    /// [`MetricKind`] as u32 (0 = unused slot).
    pub kind: u32,
    /// Value.
    pub value: f64,
}

/// A daemon's health record.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct Heartbeat {
    /// Kind [`crate::message_header::MessageKind::Heartbeat`]; `publish_time_ns` is the
    /// freshness that `evsbox status` checks.
    pub header: MessageHeader,
    /// Daemon name (`capture`, `preprocess`, …).
    pub daemon: FixedStr<24>,
    /// Build version of the daemon.
    pub version: FixedStr<24>,
    /// Process id.
    pub pid: u32,
    /// [`DaemonState`] as u32.
    pub state: u32,
    /// Milliseconds since the daemon started.
    pub uptime_ms: u64,
    /// Metrics in use.
    pub metric_count: u32,
    /// Padding; zero.
    pub reserved: u32,
    /// Rates and counters.
    pub metrics: [Metric; MAX_METRICS],
    /// A short note, e.g. which backend runs or what is not implemented yet.
    pub note: FixedStr<96>,
    /// Last error, empty if none.
    pub last_error: FixedStr<160>,
    /// Wall-clock time of the last error, ns (0 = none).
    pub last_error_time_ns: u64,
}

/// Keeps `beat` in `latest` (by daemon name) unless a newer one of that daemon is there:
/// what every reader of the heartbeats does with them (`evsbox status`, `/metrics`).
pub fn keep_latest(latest: &mut std::collections::BTreeMap<String, Heartbeat>, beat: &Heartbeat) {
    let name = beat.daemon.as_str();
    let newer = latest
        .get(name)
        .is_none_or(|old| old.header.publish_time_ns <= beat.header.publish_time_ns);
    if newer {
        latest.insert(name.to_string(), *beat);
    }
}

impl Heartbeat {
    /// Metrics in use as (name, kind, value).
    pub fn metrics(&self) -> impl Iterator<Item = (&str, u32, f64)> + '_ {
        self.metrics[..(self.metric_count as usize).min(MAX_METRICS)]
            .iter()
            .map(|m| (m.name.as_str(), m.kind, m.value))
    }
}
