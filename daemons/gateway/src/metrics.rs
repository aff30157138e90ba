//! Prometheus metrics of the whole box, on the gateway's admin listener (`GET /metrics`,
//! `[gateway] admin_listen`, loopback): every counter, rate and gauge of every daemon's
//! heartbeat as `evsbox_<name>{daemon="…"}`, with `evsbox_up` (1 while the heartbeat is
//! fresh), `evsbox_uptime_seconds` and `evsbox_state{state="…"}` per daemon, in the text
//! exposition format 0.0.4 that Prometheus scrapes.
//!
//! Owns: the exposition. Never: IPC (`main.rs` hands in the latest heartbeats) or routes
//! (`operator.rs` serves it beside the operator's page).

use std::collections::BTreeMap;
use std::fmt::Write;

use evsbox_schemas::daemons_to_monitor::{DaemonState, Heartbeat, MetricKind};

/// The `Content-Type` of the exposition.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// A metric name as Prometheus allows it: `[a-zA-Z_:][a-zA-Z0-9_:]*`, anything else `_`.
fn metric_name(name: &str) -> String {
    let mut out = String::with_capacity(name.len() + 7);
    out.push_str("evsbox_");
    out.extend(name.chars().map(|c| {
        if c.is_ascii_alphanumeric() || c == '_' || c == ':' {
            c
        } else {
            '_'
        }
    }));
    out
}

/// A label value with `\`, `"` and newlines escaped.
fn label(value: &str) -> String {
    value
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// A number as the format writes it (`+Inf`, `-Inf`, `NaN` for the odd ones).
fn number(v: f64) -> String {
    if v.is_nan() {
        "NaN".into()
    } else if v.is_infinite() {
        if v > 0.0 { "+Inf" } else { "-Inf" }.into()
    } else {
        format!("{v}")
    }
}

/// One family: its type, help and samples (labels, value), in daemon order.
#[derive(Default)]
struct Family {
    kind: &'static str,
    help: String,
    samples: Vec<(String, f64)>,
}

/// The exposition of `heartbeats` (the latest of each daemon); `alive(daemon, heartbeat)`
/// says whether it is fresh.
pub fn exposition(
    heartbeats: &BTreeMap<String, Heartbeat>,
    alive: impl Fn(&Heartbeat) -> bool,
) -> String {
    let mut families: BTreeMap<String, Family> = BTreeMap::new();
    let mut add = |name: String, kind: &'static str, help: &str, labels: String, value: f64| {
        let family = families.entry(name).or_insert_with(|| Family {
            kind,
            help: help.to_string(),
            samples: Vec::new(),
        });
        family.samples.push((labels, value));
    };
    for (daemon, beat) in heartbeats {
        let who = format!("daemon=\"{}\"", label(daemon));
        add(
            "evsbox_up".into(),
            "gauge",
            "1 while the daemon's heartbeat is fresh",
            who.clone(),
            if alive(beat) { 1.0 } else { 0.0 },
        );
        add(
            "evsbox_uptime_seconds".into(),
            "gauge",
            "seconds since the daemon started, at its last heartbeat",
            who.clone(),
            beat.uptime_ms as f64 / 1e3,
        );
        if let Some(state) = DaemonState::from_u32(beat.state) {
            add(
                "evsbox_state".into(),
                "gauge",
                "the daemon's state (1 for the one it is in)",
                format!("{who},state=\"{}\"", state.as_str()),
                1.0,
            );
        }
        for (name, kind, value) in beat.metrics() {
            let (kind, help) = match kind {
                k if k == MetricKind::Counter as u32 => ("counter", "cumulative since start"),
                k if k == MetricKind::Rate as u32 => ("gauge", "per second, last heartbeat"),
                _ => ("gauge", "current value"),
            };
            add(metric_name(name), kind, help, who.clone(), value);
        }
    }
    let mut text = String::new();
    for (name, family) in &families {
        let _ = writeln!(text, "# HELP {name} {}", family.help);
        let _ = writeln!(text, "# TYPE {name} {}", family.kind);
        for (labels, value) in &family.samples {
            let _ = writeln!(text, "{name}{{{labels}}} {}", number(*value));
        }
    }
    text
}

/// Whether `beat` is fresh at wall-clock `now_ns` (younger than the dead-after bound).
pub fn is_fresh(beat: &Heartbeat, now_ns: u64) -> bool {
    let dead_after_ns = evsbox_schemas::daemons_to_monitor::HEARTBEAT_DEAD_AFTER_MS * 1_000_000;
    now_ns.saturating_sub(beat.header.publish_time_ns) < dead_after_ns
}

/// The latest heartbeat of each daemon, as the monitor thread keeps it.
pub type Heartbeats = std::sync::Arc<std::sync::Mutex<BTreeMap<String, Heartbeat>>>;

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::fixed_str::FixedStr;

    fn beat(daemon: &str, metrics: &[(&str, MetricKind, f64)]) -> Heartbeat {
        let mut b: Heartbeat = unsafe { std::mem::zeroed() };
        b.daemon = FixedStr::new(daemon);
        b.state = DaemonState::Running as u32;
        b.uptime_ms = 1500;
        for (i, (name, kind, value)) in metrics.iter().enumerate() {
            b.metrics[i].name = FixedStr::new(name);
            b.metrics[i].kind = *kind as u32;
            b.metrics[i].value = *value;
        }
        b.metric_count = metrics.len() as u32;
        b
    }

    #[test]
    fn every_daemon_counter_is_one_family_with_a_daemon_label() {
        let mut beats = BTreeMap::new();
        beats.insert(
            "capture".to_string(),
            beat(
                "capture",
                &[
                    ("events", MetricKind::Counter, 1200.0),
                    ("events_per_s", MetricKind::Rate, 40.5),
                ],
            ),
        );
        beats.insert(
            "gateway".to_string(),
            beat(
                "gateway",
                &[
                    ("events", MetricKind::Counter, 3.0),
                    ("queue-free", MetricKind::Gauge, f64::NAN),
                ],
            ),
        );
        let text = exposition(&beats, |b| b.daemon.as_str() == "capture");
        let lines: Vec<&str> = text.lines().collect();
        // One TYPE per family, its samples right after it, every daemon labelled.
        let typed = lines
            .iter()
            .position(|l| *l == "# TYPE evsbox_events counter")
            .unwrap();
        assert_eq!(lines[typed + 1], "evsbox_events{daemon=\"capture\"} 1200");
        assert_eq!(lines[typed + 2], "evsbox_events{daemon=\"gateway\"} 3");
        assert_eq!(text.matches("# TYPE evsbox_events ").count(), 1);
        assert!(text.contains("# TYPE evsbox_events_per_s gauge\n"));
        assert!(
            text.contains("evsbox_queue_free{daemon=\"gateway\"} NaN\n"),
            "names sanitized"
        );
        assert!(text.contains("evsbox_up{daemon=\"capture\"} 1\n"));
        assert!(text.contains("evsbox_up{daemon=\"gateway\"} 0\n"));
        assert!(text.contains("evsbox_uptime_seconds{daemon=\"capture\"} 1.5\n"));
        assert!(text.contains("evsbox_state{daemon=\"gateway\",state=\"running\"} 1\n"));
        // Every sample line has the shape the format requires.
        for line in lines.iter().filter(|l| !l.starts_with('#')) {
            let (series, value) = line.rsplit_once(' ').unwrap();
            assert!(
                series.starts_with("evsbox_") && series.ends_with('}'),
                "{line}"
            );
            assert!(value.parse::<f64>().is_ok() || value == "NaN", "{line}");
        }
        assert_eq!(label("a\"b\\c\nd"), "a\\\"b\\\\c\\nd");
    }
}
