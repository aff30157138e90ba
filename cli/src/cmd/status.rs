//! `evsbox status`: the daemons' heartbeats as a table, JSON, or one health verdict.

use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::Args;
use evsbox_cli::status::{default_window, render_table, StatusReader};

use super::{print_json_or, verdict, Context};

/// One line per daemon from its heartbeat: alive/dead, uptime, rates, counters, last error.
#[derive(Args)]
pub struct StatusArgs {
    /// Machine-readable output.
    #[arg(long)]
    json: bool,
    /// Keep polling until every daemon is alive or this many seconds pass (exit 1 then);
    /// under a supervisor started with `run --only`, the daemons it runs.
    #[arg(long, value_parser = super::number_within(0.0, 86_400.0, false))]
    wait_alive: Option<f64>,
    /// One JSON health summary for monitoring (healthy, degraded and dead daemons with
    /// what is known, systemd unit states included); exit 1 when not healthy.
    #[arg(long)]
    health: bool,
}

impl StatusArgs {
    /// Prints the statuses; the exit code says whether what was asked for holds.
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        let mut reader = StatusReader::new(&ctx.config)?;
        let mut statuses = reader.poll(default_window())?;
        let expected = evsbox_cli::paths::supervised_daemons(&ctx.domain);
        let all_alive = |statuses: &[evsbox_cli::status::DaemonStatus]| {
            statuses
                .iter()
                .filter(|s| expected.as_ref().is_none_or(|e| e.contains(&s.daemon)))
                .all(|s| s.alive)
        };
        if let Some(limit) = self.wait_alive {
            let deadline = Instant::now() + Duration::from_secs_f64(limit);
            while !all_alive(&statuses) && Instant::now() < deadline {
                statuses = reader.poll(Duration::from_millis(200))?;
            }
        }
        // A lifelong map store, when [mapserver] static_map names one: its version and the
        // devices its last refresh flagged.
        let store = ctx
            .config
            .value::<Option<std::path::PathBuf>>("mapserver.static_map")
            .ok()
            .flatten()
            .and_then(|p| evsbox_cli::lifelong::store_of(&p))
            .and_then(|dir| evsbox_cli::lifelong::summary(&dir).ok());
        if self.health {
            let mut summary =
                evsbox_cli::status::summarize(&statuses, evsbox_cli::status::systemd_unit_state);
            if let Some(store) = &store {
                summary.flagged_devices = store
                    .flagged
                    .iter()
                    .map(|f| f.contributor.clone())
                    .collect();
            }
            println!("{}", serde_json::to_string_pretty(&summary)?);
            forget_this_reader(reader, ctx);
            return Ok(verdict(summary.healthy));
        }
        print_json_or(self.json, &statuses, || {
            let mut text = render_table(&statuses);
            if let Some(store) = &store {
                text.push_str(&evsbox_cli::lifelong::render_summary(store));
            }
            text
        })?;
        forget_this_reader(reader, ctx);
        Ok(verdict(self.wait_alive.is_none() || all_alive(&statuses)))
    }
}

/// Ends the reader's iceoryx2 node and, when no node of the domain runs, removes what opening
/// it created (iceoryx2's per-domain node counter and the reader's own files): looking at a
/// stopped domain must not leave it in /dev/shm. A domain that runs keeps everything, and
/// nothing is said either way.
fn forget_this_reader(reader: StatusReader, ctx: &Context) {
    drop(reader);
    let _ = ctx.domain_leftovers();
}
