//! A daemon's health: state, counters, rates, gauges, a note and the last error, turned into
//! a [`Heartbeat`] at every tick.
//!
//! Owns: the numbers a daemon reports and rate-limited error logging. Never: publishes by
//! itself (the event loop does), or panics when a daemon registers more metrics than fit
//! (the extra ones are left out of the heartbeat and a warning is logged once).

use std::time::{Duration, Instant};

use evsbox_schemas::daemons_to_monitor::{DaemonState, Heartbeat, Metric, MetricKind, MAX_METRICS};
use evsbox_schemas::fixed_str::FixedStr;
use evsbox_schemas::message_header::wall_clock_ns;

#[derive(Debug, Clone)]
struct Entry {
    name: &'static str,
    kind: MetricKind,
    value: f64,
    /// For counters with a rate: value at the previous heartbeat.
    previous: f64,
    with_rate: bool,
}

/// What an error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Subject {
    /// The daemon as a whole.
    Daemon,
    /// One frame (its `frame_id`).
    Frame(u64),
    /// One phone query (its `query_id`).
    Query(u64),
}

/// The numbers and words a daemon reports.
#[derive(Debug)]
pub struct Health {
    daemon: &'static str,
    started: Instant,
    state: DaemonState,
    entries: Vec<Entry>,
    note: String,
    last_error: String,
    last_error_time_ns: u64,
    errors_total: u64,
    last_error_log: Option<Instant>,
    suppressed_errors: u64,
    last_heartbeat: Instant,
    overflow_warned: bool,
}

/// At most one error line per this period; the rest are counted and summarized.
const ERROR_LOG_PERIOD: Duration = Duration::from_secs(1);

impl Health {
    /// A fresh record for `daemon`, in state Starting.
    pub fn new(daemon: &'static str) -> Self {
        let now = Instant::now();
        Self {
            daemon,
            started: now,
            state: DaemonState::Starting,
            entries: Vec::new(),
            note: String::new(),
            last_error: String::new(),
            last_error_time_ns: 0,
            errors_total: 0,
            last_error_log: None,
            suppressed_errors: 0,
            last_heartbeat: now,
            overflow_warned: false,
        }
    }

    /// Sets the life-cycle state.
    pub fn set_state(&mut self, state: DaemonState) {
        self.state = state;
    }

    /// Current state.
    pub fn state(&self) -> DaemonState {
        self.state
    }

    /// Sets the note (which backend, what is not built yet, …); logged when it changes.
    pub fn note(&mut self, note: &str) {
        if self.note != note {
            tracing::info!(daemon = self.daemon, note, "status");
            self.note = note.to_string();
        }
    }

    fn entry(&mut self, name: &'static str, kind: MetricKind) -> &mut Entry {
        if let Some(i) = self.entries.iter().position(|e| e.name == name) {
            return &mut self.entries[i];
        }
        self.entries.push(Entry {
            name,
            kind,
            value: 0.0,
            previous: 0.0,
            with_rate: false,
        });
        let last = self.entries.len() - 1;
        &mut self.entries[last]
    }

    /// Adds `n` to counter `name`.
    pub fn add(&mut self, name: &'static str, n: u64) {
        self.entry(name, MetricKind::Counter).value += n as f64;
    }

    /// Adds `n` to counter `name` and also reports its per-second rate as `<name>_per_s`.
    pub fn add_with_rate(&mut self, name: &'static str, n: u64) {
        let entry = self.entry(name, MetricKind::Counter);
        entry.value += n as f64;
        entry.with_rate = true;
    }

    /// Sets counter `name` to an absolute cumulative value (for counts kept elsewhere).
    pub fn set_counter(&mut self, name: &'static str, value: u64) {
        self.entry(name, MetricKind::Counter).value = value as f64;
    }

    /// Sets gauge `name`.
    pub fn gauge(&mut self, name: &'static str, value: f64) {
        self.entry(name, MetricKind::Gauge).value = value;
    }

    /// Current value of counter or gauge `name`.
    pub fn value(&self, name: &str) -> Option<f64> {
        self.entries
            .iter()
            .find(|e| e.name == name)
            .map(|e| e.value)
    }

    /// Records an error: counted, kept as the last error, logged at most once per second.
    pub fn error(&mut self, message: impl std::fmt::Display) {
        self.error_about(Subject::Daemon, message);
    }

    /// [`Health::error`] about one frame or query: the log line carries its id as a field
    /// (`frame_id`, `query_id`; in the journal `F_FRAME_ID`, `F_QUERY_ID`), so that
    /// `journalctl F_FRAME_ID=83` finds everything said about frame 83.
    pub fn error_about(&mut self, subject: Subject, message: impl std::fmt::Display) {
        self.errors_total += 1;
        self.last_error = message.to_string();
        self.last_error_time_ns = wall_clock_ns();
        let now = Instant::now();
        let due = self
            .last_error_log
            .is_none_or(|t| now.duration_since(t) >= ERROR_LOG_PERIOD);
        if due {
            if self.suppressed_errors > 0 {
                tracing::warn!(
                    daemon = self.daemon,
                    suppressed = self.suppressed_errors,
                    "similar errors suppressed in the last second"
                );
            }
            let error = &self.last_error;
            match subject {
                Subject::Daemon => tracing::error!(daemon = self.daemon, %error, "error"),
                Subject::Frame(frame_id) => {
                    tracing::error!(daemon = self.daemon, frame_id, %error, "error")
                }
                Subject::Query(query_id) => {
                    tracing::error!(daemon = self.daemon, query_id, %error, "error")
                }
            }
            self.last_error_log = Some(now);
            self.suppressed_errors = 0;
        } else {
            self.suppressed_errors += 1;
        }
    }

    /// Errors recorded since start.
    pub fn errors_total(&self) -> u64 {
        self.errors_total
    }

    /// Builds the heartbeat for now and starts the next rate period.
    pub fn heartbeat(&mut self, version: &str) -> Heartbeat {
        let now = Instant::now();
        let dt = now.duration_since(self.last_heartbeat).as_secs_f64();
        self.last_heartbeat = now;
        let mut hb = Heartbeat::zeroed();
        hb.daemon = FixedStr::new(self.daemon);
        hb.version = FixedStr::new(version);
        hb.pid = std::process::id();
        hb.state = self.state as u32;
        hb.uptime_ms = now.duration_since(self.started).as_millis() as u64;
        hb.note = FixedStr::new(&self.note);
        hb.last_error = FixedStr::new(&self.last_error);
        hb.last_error_time_ns = self.last_error_time_ns;

        let mut metrics: Vec<Metric> = Vec::with_capacity(MAX_METRICS);
        let mut push = |name: &str, kind: MetricKind, value: f64| {
            metrics.push(Metric {
                name: FixedStr::new(name),
                kind: kind as u32,
                value,
            })
        };
        push("errors", MetricKind::Counter, self.errors_total as f64);
        for entry in &mut self.entries {
            push(entry.name, entry.kind, entry.value);
            if entry.with_rate {
                let rate = if dt > 0.0 {
                    (entry.value - entry.previous) / dt
                } else {
                    0.0
                };
                push(&format!("{}_per_s", entry.name), MetricKind::Rate, rate);
                entry.previous = entry.value;
            }
        }
        if metrics.len() > MAX_METRICS && !self.overflow_warned {
            tracing::warn!(
                daemon = self.daemon,
                metrics = metrics.len(),
                max = MAX_METRICS,
                "more metrics than a heartbeat carries; the last ones are left out"
            );
            self.overflow_warned = true;
        }
        metrics.truncate(MAX_METRICS);
        hb.metric_count = metrics.len() as u32;
        hb.metrics[..metrics.len()].copy_from_slice(&metrics);
        hb
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Collects `name=value` of every field of every event.
    #[derive(Clone, Default)]
    struct Fields(std::sync::Arc<std::sync::Mutex<Vec<String>>>);

    impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for Fields {
        fn on_event(
            &self,
            event: &tracing::Event<'_>,
            _: tracing_subscriber::layer::Context<'_, S>,
        ) {
            struct Visit<'a>(&'a mut Vec<String>);
            impl tracing::field::Visit for Visit<'_> {
                fn record_debug(&mut self, f: &tracing::field::Field, v: &dyn std::fmt::Debug) {
                    self.0.push(format!("{}={v:?}", f.name()));
                }
                fn record_u64(&mut self, f: &tracing::field::Field, v: u64) {
                    self.0.push(format!("{}={v}", f.name()));
                }
                fn record_str(&mut self, f: &tracing::field::Field, v: &str) {
                    self.0.push(format!("{}={v}", f.name()));
                }
            }
            let mut fields = Vec::new();
            event.record(&mut Visit(&mut fields));
            if let Ok(mut all) = self.0.lock() {
                all.push(fields.join(" "));
            }
        }
    }

    #[test]
    fn errors_about_a_frame_or_query_carry_its_id_as_a_field() {
        use tracing_subscriber::layer::SubscriberExt;
        let fields = Fields::default();
        // Global, not scoped: a scoped subscriber misses call sites that another test thread
        // hit first with none (tracing caches "never interested" per call site). Other tests'
        // lines are told apart by their daemon name.
        tracing::subscriber::set_global_default(
            tracing_subscriber::registry().with(fields.clone()),
        )
        .expect("only this test installs a subscriber");
        let mut health = Health::new("fields-test");
        health.error_about(Subject::Frame(83), "tracks without their pair");
        std::thread::sleep(ERROR_LOG_PERIOD + Duration::from_millis(10));
        health.error_about(Subject::Query(17), "reply lost");
        std::thread::sleep(ERROR_LOG_PERIOD + Duration::from_millis(10));
        health.error("whole daemon");
        assert_eq!(health.errors_total(), 3);
        let lines: Vec<String> = fields
            .0
            .lock()
            .unwrap()
            .iter()
            .filter(|l| l.contains("daemon=fields-test"))
            .cloned()
            .collect();
        assert_eq!(
            lines,
            vec![
                "message=error daemon=fields-test frame_id=83 error=tracks without their pair",
                "message=error daemon=fields-test query_id=17 error=reply lost",
                "message=error daemon=fields-test error=whole daemon",
            ]
        );
    }

    #[test]
    fn heartbeat_carries_counters_rates_and_errors() {
        let mut health = Health::new("unit");
        health.add_with_rate("events", 1000);
        health.gauge("queue", 3.0);
        health.error("bad word");
        health.note("classical backend");
        health.set_state(DaemonState::Degraded);
        std::thread::sleep(Duration::from_millis(20));
        let hb = health.heartbeat("0.1.0");
        let metrics: Vec<(String, u32, f64)> = hb
            .metrics()
            .map(|(n, k, v)| (n.to_string(), k, v))
            .collect();
        assert_eq!(
            metrics[0],
            ("errors".into(), MetricKind::Counter as u32, 1.0)
        );
        assert_eq!(
            metrics[1],
            ("events".into(), MetricKind::Counter as u32, 1000.0)
        );
        assert_eq!(metrics[2].0, "events_per_s");
        assert!(metrics[2].2 > 0.0 && metrics[2].2 <= 50_000.0);
        assert_eq!(metrics[3], ("queue".into(), MetricKind::Gauge as u32, 3.0));
        assert_eq!(hb.last_error.as_str(), "bad word");
        assert_eq!(hb.note.as_str(), "classical backend");
        assert_eq!(hb.state, DaemonState::Degraded as u32);
        assert_eq!(hb.daemon.as_str(), "unit");
        // the next period starts from the current value: no new events, zero rate
        let hb = health.heartbeat("0.1.0");
        assert_eq!(hb.metrics().nth(2).unwrap().2, 0.0);
    }

    #[test]
    fn too_many_metrics_are_truncated_not_fatal() {
        let mut health = Health::new("unit");
        const NAMES: [&str; 26] = [
            "a", "b", "c", "d", "e", "f", "g", "h", "i", "j", "k", "l", "m", "n", "o", "p", "q",
            "r", "s", "t", "u", "v", "w", "x", "y", "z",
        ];
        assert!(NAMES.len() > MAX_METRICS);
        for name in NAMES {
            health.add(name, 1);
        }
        assert_eq!(health.heartbeat("v").metric_count as usize, MAX_METRICS);
    }
}
