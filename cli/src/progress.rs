//! Progress on stderr for work that takes more than a second: percentage, amount and rate,
//! redrawn at most twice a second, nothing at all for quick jobs or when stderr is not a
//! terminal (indicatif's draw target decides), and one "done" line at the end of a job that
//! showed progress.
//!
//! Owns: the progress line. Never: writes to stdout (which may carry JSON or CSV).

use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Jobs shorter than this show nothing.
const QUIET_FOR: Duration = Duration::from_secs(1);

/// A progress line for one job.
pub struct Progress {
    bar: ProgressBar,
    label: String,
    started: Instant,
    shown: bool,
    stages: bool,
}

impl Progress {
    /// Starts timing `label`.
    pub fn new(label: &str) -> Self {
        let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::hidden());
        bar.set_prefix(label.to_string());
        Self {
            bar,
            label: label.to_string(),
            started: Instant::now(),
            shown: false,
            stages: false,
        }
    }

    /// Reports `done` of `total` bytes.
    pub fn update(&mut self, done: u64, total: u64) {
        if self.bar.length().is_none() {
            self.bar.set_style(
                ProgressStyle::with_template(
                    "{prefix}: {percent:>3}% ({binary_bytes} of {binary_total_bytes}, {binary_bytes_per_sec}, {eta} left)",
                )
                .expect("a valid template"),
            );
        }
        self.bar.set_length(total);
        self.bar.set_position(done);
        self.show_when_due();
    }

    /// Reports `done` of `total` items of `stage` (a job of several stages).
    pub fn update_stage(&mut self, stage: &str, done: u64, total: u64) {
        if !self.stages {
            self.stages = true;
            self.bar.set_style(
                ProgressStyle::with_template("{prefix}: {msg} {percent:>3}%, {elapsed} elapsed")
                    .expect("a valid template"),
            );
        }
        self.bar.set_message(stage.to_string());
        self.bar.set_length(total.max(1));
        self.bar.set_position(done);
        self.show_when_due();
    }

    /// Starts drawing once the job has run for [`QUIET_FOR`].
    fn show_when_due(&mut self) {
        if !self.shown && self.started.elapsed() >= QUIET_FOR {
            self.shown = true;
            self.bar
                .set_draw_target(ProgressDrawTarget::stderr_with_hz(2));
        }
    }

    /// Ends the line if one was drawn.
    pub fn finish(&mut self) {
        if self.shown {
            self.bar.finish_and_clear();
            if !self.bar.is_hidden() {
                eprintln!(
                    "{}: done in {:.1} s",
                    self.label,
                    self.started.elapsed().as_secs_f64()
                );
            }
            self.shown = false;
        }
    }
}
