//! `evsbox run`: a development and single-box supervisor. Starts every daemon as a child
//! process, prefixes and aggregates their logs, restarts a crashed daemon with exponential
//! backoff, forwards SIGTERM/SIGINT, and stops them all cleanly. On a deployed box systemd
//! does this job instead (deploy/).
//!
//! Owns: child processes and the supervisor pid file. Never: kills a child without first
//! asking it to stop (SIGTERM, then SIGKILL after the stop timeout).

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

/// First restart delay; doubles per crash up to [`MAX_BACKOFF`].
pub const INITIAL_BACKOFF: Duration = Duration::from_millis(200);
/// Longest restart delay.
pub const MAX_BACKOFF: Duration = Duration::from_secs(5);
/// A daemon that ran this long before crashing restarts with the initial delay again.
pub const STABLE_RUN: Duration = Duration::from_secs(30);

/// Why the supervisor could not run.
#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
    /// A daemon binary is missing.
    #[error("daemon binary {0} not found; build it with `cargo build --workspace --bins` or pass --bin-dir")]
    MissingBinary(PathBuf),
    /// Another supervisor runs for the same domain.
    #[error("another evsbox supervisor (pid {pid}) already runs domain {domain:?}; stop it with `evsbox stop` or use another EVSBOX_DOMAIN")]
    AlreadyRunning {
        /// its pid
        pid: i32,
        /// the domain
        domain: String,
    },
    /// An operating-system call failed.
    #[error("{what}: {source}")]
    Io {
        /// what was attempted
        what: String,
        /// cause
        source: std::io::Error,
    },
}

fn io_error(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> SupervisorError {
    let what = what.into();
    move |source| SupervisorError::Io { what, source }
}

/// Backoff schedule of one daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    next: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            next: INITIAL_BACKOFF,
        }
    }
}

impl Backoff {
    /// Delay before the next restart after a run of `ran`; advances the schedule.
    pub fn after_exit(&mut self, ran: Duration) -> Duration {
        if ran >= STABLE_RUN {
            self.next = INITIAL_BACKOFF;
        }
        let delay = self.next;
        self.next = (self.next * 2).min(MAX_BACKOFF);
        delay
    }
}

/// What to supervise.
#[derive(Debug, Clone)]
pub struct SupervisorOptions {
    /// Daemons to run, by name.
    pub daemons: Vec<String>,
    /// Directory holding `evsbox-<name>` binaries.
    pub bin_dir: PathBuf,
    /// Config file passed to every daemon.
    pub config: Option<PathBuf>,
    /// Domain (for the pid file).
    pub domain: String,
    /// Grace period after SIGTERM before SIGKILL.
    pub stop_timeout: Duration,
}

struct Supervised {
    name: String,
    binary: PathBuf,
    child: Option<Child>,
    started: Instant,
    restart_at: Option<Instant>,
    backoff: Backoff,
    restarts: u64,
}

/// Set by SIGTERM/SIGINT.
pub fn install_stop_flag() -> Result<Arc<AtomicBool>, SupervisorError> {
    let flag = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(signal, Arc::clone(&flag))
            .map_err(io_error("installing signal handlers"))?;
    }
    Ok(flag)
}

fn log_line(line: &str) {
    let stderr = std::io::stderr();
    let mut lock = stderr.lock();
    let _ = writeln!(lock, "{line}");
}

fn forward_output(name: &str, stream: impl std::io::Read + Send + 'static) {
    let prefix = format!("{name:>10} | ");
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines().map_while(Result::ok) {
            log_line(&format!("{prefix}{line}"));
        }
    });
}

impl Supervised {
    fn spawn(&mut self, config: Option<&Path>) -> Result<(), SupervisorError> {
        let mut command = Command::new(&self.binary);
        if let Some(config) = config {
            command.arg("--config").arg(config);
        }
        // Own process group: a Ctrl-C in the terminal reaches only the supervisor, which then
        // stops the daemons in order instead of all of them racing.
        std::os::unix::process::CommandExt::process_group(&mut command, 0);
        // And if the supervisor itself dies (SIGKILL, OOM), its daemons get SIGTERM from the
        // kernel and stop cleanly, rather than running on as orphans that nothing supervises
        // (a looping replay would replay forever).
        let supervisor = std::process::id();
        // SAFETY: the closure runs in the child between fork and exec and only makes two
        // async-signal-safe system calls (prctl, getppid).
        unsafe {
            std::os::unix::process::CommandExt::pre_exec(&mut command, move || {
                nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM)
                    .map_err(std::io::Error::from)?;
                // The supervisor may have died before the line above took effect.
                if nix::unistd::getppid().as_raw() as u32 != supervisor {
                    return Err(std::io::Error::other("the supervisor is gone"));
                }
                Ok(())
            });
        }
        command
            .env("EVSBOX_SUPERVISED", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = command
            .spawn()
            .map_err(io_error(format!("starting {}", self.binary.display())))?;
        if let Some(out) = child.stdout.take() {
            forward_output(&self.name, out);
        }
        if let Some(err) = child.stderr.take() {
            forward_output(&self.name, err);
        }
        log_line(&format!(
            "supervisor | started {} (pid {}, restarts {})",
            self.name,
            child.id(),
            self.restarts
        ));
        self.child = Some(child);
        self.started = Instant::now();
        self.restart_at = None;
        Ok(())
    }
}

fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit code {code}"),
        (None, Some(signal)) => format!("signal {signal}"),
        _ => "unknown status".into(),
    }
}

fn read_pid_file(path: &Path) -> Option<i32> {
    std::fs::read_to_string(path).ok()?.trim().parse().ok()
}

fn process_alive(pid: i32) -> bool {
    kill(Pid::from_raw(pid), None).is_ok()
}

/// Runs until `stop` is set, then stops all daemons; returns when they are gone.
pub fn run(options: &SupervisorOptions, stop: Arc<AtomicBool>) -> Result<(), SupervisorError> {
    let pid_file = crate::paths::supervisor_pid_file(&options.domain);
    if let Some(pid) = read_pid_file(&pid_file) {
        if process_alive(pid) && pid != std::process::id() as i32 {
            return Err(SupervisorError::AlreadyRunning {
                pid,
                domain: options.domain.clone(),
            });
        }
    }
    let mut daemons = Vec::new();
    for name in &options.daemons {
        let binary = options.bin_dir.join(format!("evsbox-{name}"));
        if !binary.is_file() {
            return Err(SupervisorError::MissingBinary(binary));
        }
        daemons.push(Supervised {
            name: name.clone(),
            binary,
            child: None,
            started: Instant::now(),
            restart_at: None,
            backoff: Backoff::default(),
            restarts: 0,
        });
    }
    if let Some(dir) = pid_file.parent() {
        std::fs::create_dir_all(dir).map_err(io_error(format!("creating {}", dir.display())))?;
    }
    std::fs::write(&pid_file, std::process::id().to_string())
        .map_err(io_error(format!("writing {}", pid_file.display())))?;
    let supervised = crate::paths::supervised_file(&options.domain);
    std::fs::write(&supervised, options.daemons.join("\n") + "\n")
        .map_err(io_error(format!("writing {}", supervised.display())))?;

    for daemon in &mut daemons {
        daemon.spawn(options.config.as_deref())?;
    }
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        for daemon in &mut daemons {
            if let Some(child) = daemon.child.as_mut() {
                if let Ok(Some(status)) = child.try_wait() {
                    let ran = now.duration_since(daemon.started);
                    let delay = daemon.backoff.after_exit(ran);
                    log_line(&format!(
                        "supervisor | {} ended ({}) after {:.1}s; restarting in {:.1}s",
                        daemon.name,
                        describe(status),
                        ran.as_secs_f64(),
                        delay.as_secs_f64()
                    ));
                    daemon.child = None;
                    daemon.restart_at = Some(now + delay);
                }
            } else if daemon.restart_at.is_some_and(|at| now >= at) {
                daemon.restarts += 1;
                if let Err(e) = daemon.spawn(options.config.as_deref()) {
                    log_line(&format!("supervisor | {e}"));
                    daemon.restart_at = Some(now + daemon.backoff.after_exit(Duration::ZERO));
                }
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    log_line("supervisor | stopping all daemons");
    shutdown(&mut daemons, options.stop_timeout);
    let _ = std::fs::remove_file(&pid_file);
    let _ = std::fs::remove_file(&supervised);
    log_line("supervisor | stopped");
    Ok(())
}

fn shutdown(daemons: &mut [Supervised], timeout: Duration) {
    // Stop in reverse pipeline order so consumers go before producers.
    for daemon in daemons.iter().rev() {
        if let Some(child) = &daemon.child {
            let _ = kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM);
        }
    }
    let deadline = Instant::now() + timeout;
    loop {
        let mut running = 0;
        for daemon in daemons.iter_mut() {
            if let Some(child) = daemon.child.as_mut() {
                match child.try_wait() {
                    Ok(Some(status)) => {
                        log_line(&format!(
                            "supervisor | {} stopped ({})",
                            daemon.name,
                            describe(status)
                        ));
                        daemon.child = None;
                    }
                    _ => running += 1,
                }
            }
        }
        if running == 0 {
            return;
        }
        if Instant::now() >= deadline {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    for daemon in daemons.iter_mut() {
        if let Some(mut child) = daemon.child.take() {
            log_line(&format!(
                "supervisor | {} did not stop in {:.0}s; killing it",
                daemon.name,
                timeout.as_secs_f64()
            ));
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Sends SIGTERM to the supervisor of `domain` and waits up to `timeout` for it to exit.
/// Returns false when none was running.
pub fn stop_running(domain: &str, timeout: Duration) -> Result<bool, SupervisorError> {
    let pid_file = crate::paths::supervisor_pid_file(domain);
    let Some(pid) = read_pid_file(&pid_file) else {
        return Ok(false);
    };
    if !process_alive(pid) {
        let _ = std::fs::remove_file(&pid_file);
        return Ok(false);
    }
    let _ = kill(Pid::from_raw(pid), Signal::SIGTERM);
    let deadline = Instant::now() + timeout;
    while process_alive(pid) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    if process_alive(pid) {
        return Err(SupervisorError::Io {
            what: format!("supervisor pid {pid} did not stop"),
            source: std::io::Error::from(std::io::ErrorKind::TimedOut),
        });
    }
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_caps_and_resets_after_a_stable_run() {
        let mut b = Backoff::default();
        let short = Duration::from_secs(1);
        let delays: Vec<u128> = (0..7).map(|_| b.after_exit(short).as_millis()).collect();
        assert_eq!(delays, vec![200, 400, 800, 1600, 3200, 5000, 5000]);
        assert_eq!(b.after_exit(STABLE_RUN).as_millis(), 200);
    }
}
