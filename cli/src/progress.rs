//! Progress on stderr for work that takes more than a second: percentage, amount and rate,
//! redrawn at most twice a second, nothing at all for quick jobs.
//!
//! Owns: the progress line. Never: writes to stdout (which may carry JSON or CSV).

use std::io::Write;
use std::time::{Duration, Instant};

/// A progress line for one job.
pub struct Progress {
    label: String,
    started: Instant,
    last_draw: Option<Instant>,
    drew: bool,
}

fn human_bytes(b: u64) -> String {
    let b = b as f64;
    if b >= 1e9 {
        format!("{:.2} GB", b / 1e9)
    } else if b >= 1e6 {
        format!("{:.1} MB", b / 1e6)
    } else {
        format!("{:.0} kB", b / 1e3)
    }
}

fn percent(done: u64, total: u64) -> f64 {
    if total > 0 {
        100.0 * done as f64 / total as f64
    } else {
        100.0
    }
}

impl Progress {
    /// Starts timing `label`.
    pub fn new(label: &str) -> Self {
        Self {
            label: label.to_string(),
            started: Instant::now(),
            last_draw: None,
            drew: false,
        }
    }

    /// Reports `done` of `total` bytes.
    pub fn update(&mut self, done: u64, total: u64) {
        let Some(secs) = self.due() else { return };
        let percent = percent(done, total);
        let _ = write!(
            std::io::stderr(),
            "\r{}: {percent:5.1}% ({} of {}, {}/s)   ",
            self.label,
            human_bytes(done),
            human_bytes(total),
            human_bytes((done as f64 / secs) as u64)
        );
    }

    /// Reports `done` of `total` items of `stage` (a job of several stages).
    pub fn update_stage(&mut self, stage: &str, done: u64, total: u64) {
        let Some(secs) = self.due() else { return };
        let percent = percent(done, total);
        let _ = write!(
            std::io::stderr(),
            "\r{}: {stage} {percent:5.1}%, {secs:.0} s elapsed{}",
            self.label,
            " ".repeat(10)
        );
    }

    /// Seconds since the start when a line is due (after the first second, at most twice a
    /// second), marking it drawn; None otherwise.
    fn due(&mut self) -> Option<f64> {
        let now = Instant::now();
        let elapsed = now.duration_since(self.started);
        if elapsed < Duration::from_secs(1)
            || self
                .last_draw
                .is_some_and(|t| now.duration_since(t) < Duration::from_millis(500))
        {
            return None;
        }
        self.last_draw = Some(now);
        self.drew = true;
        Some(elapsed.as_secs_f64())
    }

    /// Ends the line if one was drawn.
    pub fn finish(&mut self) {
        if self.drew {
            let _ = writeln!(
                std::io::stderr(),
                "\r{}: done in {:.1} s{}",
                self.label,
                self.started.elapsed().as_secs_f64(),
                " ".repeat(30)
            );
            self.drew = false;
        }
    }
}
