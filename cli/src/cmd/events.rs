//! `evsbox events`: event files — stats, CSV export, conversion, rendering.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Subcommand, ValueEnum};
use evsbox_cli::events;
use evsbox_evt::codec::{EventFormat, Evt21Endianness};

use super::{print_json_or, Context};

/// An event format to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// EVT 2.0.
    Evt2,
    /// EVT 2.1 in the legacy byte order (as IMX636 boards write it).
    Evt21,
    /// EVT 2.1 little-endian.
    Evt21Little,
    /// EVT 3.0.
    Evt3,
}

impl From<FormatArg> for EventFormat {
    fn from(format: FormatArg) -> Self {
        match format {
            FormatArg::Evt2 => EventFormat::Evt2,
            FormatArg::Evt21 => EventFormat::Evt21(Evt21Endianness::Legacy),
            FormatArg::Evt21Little => EventFormat::Evt21(Evt21Endianness::Little),
            FormatArg::Evt3 => EventFormat::Evt3,
        }
    }
}

/// Event files (RAW EVT 2.0/2.1/3.0, DAT): stats, CSV export, conversion, rendering.
#[derive(Subcommand)]
pub enum EventsCommand {
    /// Counts events, triggers and decode errors.
    Stats {
        /// RAW or DAT file.
        file: PathBuf,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Writes CD events (t,x,y,p) and trigger edges (t,id,edge) as CSV, in stream order.
    Export {
        /// RAW or DAT file.
        file: PathBuf,
        /// CSV of CD events.
        #[arg(long)]
        cd: PathBuf,
        /// CSV of trigger edges.
        #[arg(long)]
        triggers: PathBuf,
    },
    /// Re-encodes a file in another event format.
    Convert {
        /// Input RAW or DAT file.
        input: PathBuf,
        /// Output RAW file.
        output: PathBuf,
        /// Event format of the output.
        #[arg(long, value_enum)]
        format: FormatArg,
    },
    /// Renders the events of a time window as a PNG (blue ON, red OFF).
    Render {
        /// RAW or DAT file.
        file: PathBuf,
        /// Window start, µs.
        #[arg(long)]
        at: u64,
        /// Window length, µs.
        #[arg(long)]
        window_us: u64,
        /// Output PNG.
        #[arg(short = 'o', long)]
        output: PathBuf,
    },
}

impl EventsCommand {
    /// Runs the file operation.
    pub fn run(self, _ctx: &Context) -> anyhow::Result<ExitCode> {
        match self {
            EventsCommand::Stats { file, json } => {
                let stats = events::stats(&file)?;
                print_json_or(json, &stats, || events::render_stats(&stats))?;
            }
            EventsCommand::Export { file, cd, triggers } => {
                let errors = events::export(&file, &cd, &triggers)?;
                if errors > 0 {
                    eprintln!(
                        "warning: {errors} decode errors; the events around them were skipped"
                    );
                }
            }
            EventsCommand::Convert {
                input,
                output,
                format,
            } => {
                let errors = events::convert(&input, &output, format.into())?;
                if errors > 0 {
                    eprintln!("warning: {errors} decode errors in the input; the events around them were skipped");
                }
            }
            EventsCommand::Render {
                file,
                at,
                window_us,
                output,
            } => {
                let n = events::render(&file, at, window_us, &output)?;
                println!("{n} events rendered into {}", output.display());
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
