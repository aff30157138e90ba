//! Logging set-up: tracing to the systemd journal when the daemon runs under systemd and the
//! journal is reachable, else to stderr (where `evsbox run` prefixes and aggregates it).
//!
//! Owns: the global tracing subscriber. Never: called twice in one process (the second call
//! is ignored).

use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::EnvFilter;

use crate::config::{LogOutput, LoggingSection};

/// Where logs ended up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogSink {
    /// systemd journal.
    Journal,
    /// Standard error.
    Stderr,
}

/// Installs the global subscriber for daemon `name`. `RUST_LOG` overrides the configured level.
pub fn init(name: &str, section: &LoggingSection) -> LogSink {
    let filter = std::env::var("RUST_LOG")
        .ok()
        .and_then(|v| EnvFilter::try_new(v).ok())
        .unwrap_or_else(|| EnvFilter::new(&section.level));
    // systemd sets JOURNAL_STREAM when stdout/stderr are connected to the journal.
    let under_systemd = std::env::var_os("JOURNAL_STREAM").is_some();
    let want_journal = match section.output {
        LogOutput::Journal => true,
        LogOutput::Stderr => false,
        LogOutput::Auto => under_systemd,
    };
    if want_journal {
        if let Ok(journal) = tracing_journald::layer() {
            let journal = journal.with_syslog_identifier(format!("evsbox-{name}"));
            // A second init in one process is ignored: the first subscriber stays.
            let _ = tracing_subscriber::registry()
                .with(filter)
                .with(journal)
                .try_init();
            return LogSink::Journal;
        }
    }
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
    if want_journal {
        tracing::warn!("journal not reachable; logging to stderr");
    }
    LogSink::Stderr
}
