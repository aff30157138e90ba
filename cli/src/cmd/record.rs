//! `evsbox record`: what capture publishes, into a recording directory.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Args;
use evsbox_cli::supervisor;

use super::Context;

/// Records what capture publishes (events as EVT 3.0 RAW, RGB frames as PNG with their
/// index) into a session directory of the dataset layout; reports anything lost.
#[derive(Args)]
pub struct RecordArgs {
    /// Directory to create (refused when it exists).
    #[arg(long)]
    out: PathBuf,
    /// Seconds to record (default: until Ctrl-C / SIGTERM).
    #[arg(long, value_parser = super::number_within(0.0, 86_400.0, true))]
    duration: Option<f64>,
    /// Print the manifest as JSON at the end.
    #[arg(long)]
    json: bool,
}

impl RecordArgs {
    /// Records until the duration passes or a stop signal comes.
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        let stop = supervisor::install_stop_flag()?;
        let manifest = evsbox_cli::record::record(
            &ctx.config,
            &self.out,
            self.duration.map(Duration::from_secs_f64),
            &stop,
        )?;
        if self.json {
            println!("{}", serde_json::to_string_pretty(&manifest)?);
        } else {
            println!(
                "recorded {} events, {} trigger edges, {} RGB frames in {:.1} s into {}; lost: {} chunks and {} frames on the way, {} frames dropped, {} of unsupported format",
                manifest.cd_events,
                manifest.triggers,
                manifest.rgb_frames,
                manifest.duration_s,
                self.out.display(),
                manifest.missed_chunks,
                manifest.missed_frames,
                manifest.dropped_frames,
                manifest.unsupported_frames
            );
        }
        if manifest.lost() > 0 {
            eprintln!("evsbox record: {} items lost (see above)", manifest.lost());
        }
        Ok(ExitCode::SUCCESS)
    }
}
