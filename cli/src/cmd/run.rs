//! `evsbox run`, `evsbox replay` and `evsbox stop`: the development supervisor.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use clap::Args;
use evsbox_cli::paths;
use evsbox_cli::supervisor::{self, SupervisorOptions};

use super::{bin_dir_or_here, daemons_of, Context};

/// Start every daemon as a child process and supervise it (restart with backoff, forward
/// SIGTERM, aggregate logs). For development and single boxes; systemd on a deployed box.
#[derive(Args)]
pub struct RunArgs {
    /// Daemons to run, comma-separated (default: all).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Run the bridge too: this box is one of several in a venue (`[bridge]`, issue #25).
    #[arg(long)]
    bridge: bool,
    /// Directory with the evsbox-<daemon> binaries (default: next to this executable).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Run in the background; logs go to --log-file.
    #[arg(long)]
    detach: bool,
    /// Log file of a detached run (default: /tmp/evsbox-<domain>/run.log).
    #[arg(long)]
    log_file: Option<PathBuf>,
}

impl RunArgs {
    /// Runs the supervisor (in the foreground, or detached).
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        let bin_dir = bin_dir_or_here(self.bin_dir)?;
        let daemons = daemons_of(self.only, self.bridge)?;
        if self.detach {
            detach_self(ctx, self.log_file, &daemons, &bin_dir)?;
            return Ok(ExitCode::SUCCESS);
        }
        let options = SupervisorOptions {
            daemons,
            bin_dir,
            config: ctx.config_path.clone(),
            domain: ctx.domain.clone(),
            stop_timeout: Duration::from_secs(ctx.config.runtime.stop_timeout_s + 1),
        };
        supervisor::run(&options, supervisor::install_stop_flag()?)?;
        remove_leftovers(ctx, false);
        Ok(ExitCode::SUCCESS)
    }
}

/// [`Context::domain_leftovers`], saying what was removed, or why not (unless `quiet_if_running`:
/// daemons that something else runs, systemd for one, are no news).
fn remove_leftovers(ctx: &Context, quiet_if_running: bool) {
    match ctx.domain_leftovers() {
        Ok(removed) if removed.files.is_empty() && removed.dead_nodes == 0 => {}
        Ok(removed) => eprintln!(
            "evsbox: removed {} file(s) of domain {:?} from shared memory ({} dead node(s) cleaned)",
            removed.files.len(),
            ctx.domain,
            removed.dead_nodes
        ),
        Err(evsbox_runtime::leftovers::LeftoverError::Busy { .. }) if quiet_if_running => {}
        Err(e) => eprintln!("evsbox: the domain's shared-memory files stay: {e}"),
    }
}

/// Feeds a recording (`evsbox record`) back through capture: runs the daemons (as `evsbox
/// run` does) with capture replaying it.
#[derive(Args)]
pub struct ReplayArgs {
    /// Recording directory.
    dir: PathBuf,
    /// As fast as possible instead of in real time.
    #[arg(long)]
    fast: bool,
    /// Start again at the end.
    #[arg(long = "loop")]
    looping: bool,
    /// Daemons to run, comma-separated (default: all).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Run the bridge too: this box is one of several in a venue (`[bridge]`, issue #25).
    #[arg(long)]
    bridge: bool,
    /// Directory with the evsbox-<daemon> binaries (default: next to this executable).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
}

impl ReplayArgs {
    /// Writes the replay overlay and supervises the daemons with it.
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        let overlay =
            evsbox_cli::record::replay_overlay(&ctx.config, &self.dir, self.fast, self.looping)?;
        let runtime_dir = paths::runtime_dir(&ctx.domain);
        std::fs::create_dir_all(&runtime_dir)?;
        let overlay_path = runtime_dir.join("replay.toml");
        std::fs::write(&overlay_path, overlay)
            .with_context(|| format!("writing {}", overlay_path.display()))?;
        eprintln!(
            "evsbox replay: {} through capture (config {})",
            self.dir.display(),
            overlay_path.display()
        );
        let options = SupervisorOptions {
            daemons: daemons_of(self.only, self.bridge)?,
            bin_dir: bin_dir_or_here(self.bin_dir)?,
            config: Some(overlay_path),
            domain: ctx.domain.clone(),
            stop_timeout: Duration::from_secs(ctx.config.runtime.stop_timeout_s + 1),
        };
        supervisor::run(&options, supervisor::install_stop_flag()?)?;
        remove_leftovers(ctx, false);
        Ok(ExitCode::SUCCESS)
    }
}

/// Stop a supervisor started with `evsbox run` (for example with --detach), then remove what
/// the domain left in shared memory once none of its daemons runs.
#[derive(Args)]
pub struct StopArgs {}

impl StopArgs {
    /// Stops the domain's supervisor, if one runs.
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        let domain = &ctx.domain;
        let stopped = supervisor::stop_running(domain, Duration::from_secs(15))?;
        if stopped {
            println!("evsbox supervisor of domain {domain:?} stopped");
        } else {
            println!("no evsbox supervisor runs for domain {domain:?}");
        }
        // Whatever stopped the daemons (the supervisor, systemd, a kill), nothing of the
        // domain stays in shared memory once none runs.
        remove_leftovers(ctx, !stopped);
        Ok(ExitCode::SUCCESS)
    }
}

/// The command that stops this domain's supervisor, from any shell: the domain and the
/// configuration spelled out where they are not the defaults.
fn stop_command(ctx: &Context) -> String {
    let mut command = String::new();
    if std::env::var_os(evsbox_runtime::config::DOMAIN_ENV).is_some() {
        command.push_str(&format!(
            "{}={} ",
            evsbox_runtime::config::DOMAIN_ENV,
            ctx.domain
        ));
    }
    command.push_str("evsbox ");
    if let Some(config) = &ctx.config_path {
        let absolute = std::path::absolute(config).unwrap_or_else(|_| config.clone());
        command.push_str(&format!("--config {} ", absolute.display()));
    }
    command.push_str("stop");
    command
}

/// Re-runs `evsbox run` in the background with its output in a log file, and returns once
/// its pid file exists.
fn detach_self(
    ctx: &Context,
    log_file: Option<PathBuf>,
    daemons: &[String],
    bin_dir: &Path,
) -> anyhow::Result<()> {
    let log_file = log_file.unwrap_or_else(|| paths::default_log_file(&ctx.domain));
    if let Some(dir) = log_file.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let log = std::fs::File::create(&log_file)
        .with_context(|| format!("creating {}", log_file.display()))?;
    let mut command = std::process::Command::new(std::env::current_exe()?);
    if let Some(config) = &ctx.config_path {
        command.arg("--config").arg(config);
    }
    command
        .arg("run")
        .arg("--only")
        .arg(daemons.join(","))
        .arg("--bin-dir")
        .arg(bin_dir)
        .stdin(std::process::Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    std::os::unix::process::CommandExt::process_group(&mut command, 0);
    let child = command
        .spawn()
        .context("starting the background supervisor")?;
    let pid_file = paths::supervisor_pid_file(&ctx.domain);
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        if std::fs::read_to_string(&pid_file).is_ok_and(|p| p.trim() == child.id().to_string()) {
            println!(
                "evsbox supervisor running in the background (pid {}), logs in {}; stop it with `{}`",
                child.id(),
                log_file.display(),
                stop_command(ctx)
            );
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    bail!(
        "background supervisor did not start; see {}",
        log_file.display()
    )
}
