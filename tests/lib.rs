//! Helpers for the end-to-end tests: locate the built binaries, give each test its own
//! iceoryx2 domain, start daemons as real processes, read `evsbox status --json`, and wait
//! for conditions with a watchdog timeout (never forever).
//!
//! The binaries must be built first: `cargo build --workspace --bins` (`make test` does).

use std::path::PathBuf;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

/// Path of a workspace binary next to the test executable's target directory.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("target directory");
    let path = dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: build the binaries first with `cargo build --workspace --bins` (make test does)",
        path.display()
    );
    path
}

/// A TCP port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free local port")
        .port()
}

/// Issues a gateway token for device `name` into `tokens_file` and returns the secret.
pub fn issue_token(tokens_file: &std::path::Path, name: &str) -> String {
    evsbox_ok(&[
        "token",
        "issue",
        name,
        "--tokens-file",
        tokens_file.to_str().unwrap_or_default(),
    ])
    .trim()
    .to_string()
}

/// Runs `evsbox ARGS…` and returns its stdout; panics with its output when it fails.
pub fn evsbox_ok<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> String {
    let output = Command::new(bin("evsbox"))
        .args(args)
        .output()
        .expect("run evsbox");
    assert!(
        output.status.success(),
        "evsbox {:?} failed: {}",
        args.iter()
            .map(|a| a.as_ref().to_string_lossy().into_owned())
            .collect::<Vec<_>>(),
        text(&output)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

/// A synthetic dataset of `scene` with one session week1 of `duration_s` in `dir/<scene>`,
/// made by the `evsbox` binary (`reference_images`: None = the preset's number).
pub fn synthetic_week(
    dir: &std::path::Path,
    scene: &str,
    duration_s: f64,
    reference_images: Option<usize>,
) -> PathBuf {
    let dataset = dir.join(scene);
    let duration = duration_s.to_string();
    let mut args = vec![
        "sim".to_string(),
        "--scene".into(),
        scene.into(),
        "--sessions".into(),
        "week1".into(),
        "--duration".into(),
        duration,
        "--out".into(),
        dataset.to_string_lossy().into_owned(),
    ];
    if let Some(n) = reference_images {
        args.extend(["--reference-images".into(), n.to_string()]);
    }
    evsbox_ok(&args);
    dataset
}

/// A synthetic office (session week1 of `duration_s`) in `dir/office` and the static map built
/// from its reference images in `dir/office.evsmap`, both by the `evsbox` binary.
pub fn office_with_map(dir: &std::path::Path, duration_s: f64) -> (PathBuf, PathBuf) {
    let dataset = synthetic_week(dir, "office", duration_s, None);
    let map = dir.join("office.evsmap");
    build_map(&dataset.join("reference"), &map, &[]);
    (dataset, map)
}

/// `evsbox map build` of a dataset's `reference` directory into `map`, with `extra` arguments.
pub fn build_map(reference: &std::path::Path, map: &std::path::Path, extra: &[&str]) {
    let mut args = vec![
        "map".to_string(),
        "build".into(),
        "--images".into(),
        reference.display().to_string(),
        "--poses".into(),
        reference.join("poses.csv").display().to_string(),
        "--out".into(),
        map.display().to_string(),
    ];
    args.extend(extra.iter().map(|a| a.to_string()));
    evsbox_ok(&args);
}

/// The Python interpreter with the independent decoders (installed by
/// `deploy/test-prereqs.sh`; `EVSBOX_TEST_PYTHON` overrides it).
pub fn python() -> PathBuf {
    let path = std::env::var_os("EVSBOX_TEST_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../.evsbox/pyenv/bin/python")
        });
    assert!(
        path.is_file(),
        "{} is missing: run `bash deploy/test-prereqs.sh` (make test does) to install the independent decoders",
        path.display()
    );
    path
}

/// The overlay every daemon of a [`Domain`] reads unless given `--config`.
const HERMETIC_CONFIG: &str = "hermetic.toml";

/// An isolated iceoryx2 domain for one test, with an optional config file.
pub struct Domain {
    /// Domain name (EVSBOX_DOMAIN).
    pub name: String,
    dir: tempfile::TempDir,
    children: Vec<Child>,
}

impl Domain {
    /// A fresh domain named after the test. Its daemons read a hermetic overlay through
    /// `$EVSBOX_CONFIG` (a test's own `--config` replaces it): the gateway listens on a port
    /// the OS picks, announces nothing on the LAN and keeps its tokens in the domain's
    /// directory, so that a test never collides with a box running on the same machine.
    pub fn new(test: &str) -> Self {
        let mut name = format!("t{}_{}", std::process::id(), test);
        name.truncate(32);
        let dir = tempfile::tempdir().expect("temp dir");
        let overlay = format!(
            "[gateway]\nlisten = \"127.0.0.1:0\"\nmdns_instance = \"\"\ntokens_file = {:?}\n",
            dir.path().join("tokens.json").display().to_string()
        );
        std::fs::write(dir.path().join(HERMETIC_CONFIG), overlay).expect("write config");
        Self {
            name,
            dir,
            children: Vec::new(),
        }
    }

    /// Writes a config overlay and returns its path.
    pub fn config_file(&self, file: &str, toml: &str) -> PathBuf {
        let path = self.dir.path().join(file);
        std::fs::write(&path, toml).expect("write config");
        path
    }

    /// A command for `binary` in this domain, output captured.
    pub fn command(&self, binary: &str) -> Command {
        let mut command = Command::new(bin(binary));
        command
            .env("EVSBOX_DOMAIN", &self.name)
            .env("XDG_RUNTIME_DIR", self.dir.path())
            .env("EVSBOX_CONFIG", self.dir.path().join(HERMETIC_CONFIG))
            .env_remove("NOTIFY_SOCKET")
            .env("RUST_LOG", "info")
            .stdin(Stdio::null());
        command
    }

    /// Starts daemon `name` (binary `evsbox-<name>`) with `args`; it is killed when the domain
    /// is dropped if the test has not stopped it.
    pub fn spawn_daemon(&mut self, name: &str, args: &[&str]) -> u32 {
        let child = self
            .command(&format!("evsbox-{name}"))
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn daemon");
        let pid = child.id();
        self.children.push(child);
        pid
    }

    /// Starts `evsbox run` with `args`.
    pub fn spawn_supervisor(&mut self, args: &[&str]) -> u32 {
        let child = self
            .command("evsbox")
            .arg("run")
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn supervisor");
        let pid = child.id();
        self.children.push(child);
        pid
    }

    /// Sends `signal` to child `pid` and waits (up to `timeout`) for its exit code.
    pub fn signal_and_wait(&mut self, pid: u32, signal: Signal, timeout: Duration) -> Option<i32> {
        kill(Pid::from_raw(pid as i32), signal).expect("signal child");
        let index = self.children.iter().position(|c| c.id() == pid)?;
        let mut child = self.children.remove(index);
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(status)) = child.try_wait() {
                return status.code();
            }
            if Instant::now() >= deadline {
                let _ = child.kill();
                let _ = child.wait();
                panic!("process {pid} did not exit within {timeout:?} after {signal:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Runs `evsbox status --json` and returns the per-daemon objects.
    pub fn status(&self) -> Vec<serde_json::Value> {
        let output = self
            .command("evsbox")
            .args(["status", "--json"])
            .output()
            .expect("run evsbox status");
        assert!(output.status.success(), "status failed: {}", text(&output));
        serde_json::from_slice(&output.stdout).expect("status JSON")
    }

    /// Status entry of `daemon`.
    pub fn status_of(&self, daemon: &str) -> serde_json::Value {
        self.status()
            .into_iter()
            .find(|s| s["daemon"] == daemon)
            .unwrap_or_else(|| panic!("{daemon} not in status"))
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        for child in &mut self.children {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Metric `name` of a status entry (0 when absent).
pub fn metric(status: &serde_json::Value, name: &str) -> f64 {
    status["metrics"][name].as_f64().unwrap_or(0.0)
}

/// How long a test waits for something that must happen: long enough that only a hang reaches
/// it, however slow this machine is or however busy its cores (a debug build, a real-time
/// replay, a test running beside the others); a wait returns as soon as its condition holds.
/// Timing that is itself a promise of the product (a restart within 2 s) is asserted apart.
pub const PATIENCE: Duration = Duration::from_secs(120);

/// Polls `condition` every 50 ms until it holds or `timeout` passes; returns whether it held.
pub fn wait_until(timeout: Duration, mut condition: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        if condition() {
            return true;
        }
        if Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// stdout and stderr of a finished command.
pub fn text(output: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    )
}
