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
        "{} is missing: build the binaries first with `cargo build --workspace --bins` (make test does; benches need `--release`, which make bench does)",
        path.display()
    );
    path
}

/// `evsbox query --camera`'s form of a dataset's camera: `MODEL:w,h,p1,p2,…`.
pub fn camera_arg(camera: &evsbox_dataset::layout::ColmapCamera) -> String {
    let params: Vec<String> = camera.params.iter().map(|p| p.to_string()).collect();
    format!(
        "{}:{},{},{}",
        camera.model,
        camera.width,
        camera.height,
        params.join(",")
    )
}

/// A TCP port on 127.0.0.1 that was free a moment ago, and that no other call in this test
/// process was given: the OS may hand a port it just freed to the next bind, and a test that
/// asks for three (one per box) or two tests running side by side then got the same port
/// twice (a bridge "connected" to itself, CI at stop 36).
pub fn free_port() -> u16 {
    static GIVEN: std::sync::Mutex<Vec<u16>> = std::sync::Mutex::new(Vec::new());
    let mut given = GIVEN.lock().unwrap_or_else(|e| e.into_inner());
    loop {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free local port")
            .port();
        if !given.contains(&port) {
            given.push(port);
            return port;
        }
    }
}

/// The `[bridge]` section of box `box_name` of `venue` in a test: listening on `listen`,
/// connecting to `connect` (Zenoh endpoints) or finding the others by `scouting`, with a
/// heartbeat every 0.2 s so that a silent box shows quickly.
pub fn bridge_section(
    venue: &str,
    box_name: &str,
    scouting: bool,
    listen: &str,
    connect: &[String],
) -> String {
    let connect: Vec<String> = connect.iter().map(|c| format!("{c:?}")).collect();
    format!(
        "[bridge]\nvenue = \"{venue}\"\nbox = \"{box_name}\"\nscouting = {scouting}\nlisten = [{listen:?}]\nconnect = [{}]\nheartbeat_interval_s = 0.2\n",
        connect.join(", ")
    )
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

/// [`office_with_map`] made once per build of the `evsbox` binary and shared by every test
/// binary that asks for the same duration (they read it, never write it): generating and
/// mapping the office takes longer than most tests that use it. It lives under
/// `target/tmp/e2e-shared/`, keyed by the binary's modification time, so a rebuilt generator
/// makes a fresh one; a lock file serializes test binaries that start at once.
pub fn shared_office_with_map(duration_s: f64) -> (PathBuf, PathBuf) {
    let evsbox = bin("evsbox");
    let stamp = std::fs::metadata(&evsbox)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    let shared = evsbox
        .parent()
        .and_then(|debug| debug.parent())
        .expect("target directory")
        .join("tmp")
        .join("e2e-shared");
    std::fs::create_dir_all(&shared).expect("shared test data directory");
    let lock = std::fs::File::create(shared.join("lock")).expect("lock file");
    lock.lock().expect("lock on the shared test data");
    let root = shared.join(format!("office-{duration_s}s-{stamp}"));
    let (dataset, map) = (root.join("office"), root.join("office.evsmap"));
    if !map.is_file() {
        let partial = shared.join(format!("partial-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&partial);
        std::fs::create_dir_all(&partial).expect("partial directory");
        office_with_map(&partial, duration_s);
        // Data of older builds is no use to anyone.
        for old in std::fs::read_dir(&shared).into_iter().flatten().flatten() {
            if old
                .file_name()
                .to_string_lossy()
                .starts_with(&format!("office-{duration_s}s-"))
            {
                let _ = std::fs::remove_dir_all(old.path());
            }
        }
        std::fs::rename(&partial, &root).expect("shared office committed");
    }
    drop(lock);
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
            "[gateway]\nlisten = \"127.0.0.1:0\"\nmdns_instance = \"\"\ntls_cert = \"\"\ntls_key = \"\"\nadmin_listen = \"\"\ntokens_file = {:?}\n",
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

    /// Starts `daemons` with the config overlay `config` and waits until each is alive and
    /// something accepts on `port` (the gateway): what a phone-API test starts from.
    pub fn start_phone_api(&mut self, daemons: &[&str], config: &std::path::Path, port: u16) {
        let config = config.to_str().expect("config path");
        for daemon in daemons {
            self.spawn_daemon(daemon, &["--config", config]);
        }
        assert!(
            wait_until(PATIENCE, || {
                daemons.iter().all(|d| self.status_of(d)["alive"] == true)
                    && std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
            }),
            "the daemons did not come up: {:#?}",
            self.status()
        );
    }

    /// Runs `evsbox ARGS…` in this domain and returns its stdout; panics with its stderr when
    /// it fails.
    pub fn evsbox_ok(&self, args: &[&str]) -> String {
        let out = self
            .command("evsbox")
            .args(args)
            .output()
            .expect("evsbox runs");
        assert!(
            out.status.success(),
            "evsbox {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// A command for `binary` in this domain, output captured.
    pub fn command(&self, binary: &str) -> Command {
        self.command_of(Command::new(bin(binary)))
    }

    /// `command` (a program of this workspace, or one that runs it, such as `ip netns exec
    /// NS …`) with this domain's environment.
    pub fn command_of(&self, mut command: Command) -> Command {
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
        let command = self.daemon_command(name, None);
        self.spawn_daemon_as(command, args)
    }

    /// The command of daemon `name` (binary `evsbox-<name>`) in this domain, in network
    /// namespace `netns` when given (`ip netns exec`, which runs it in place: the pid is the
    /// daemon's), for a test to change before [`Domain::spawn_command`].
    pub fn daemon_command(&self, name: &str, netns: Option<&str>) -> Command {
        let binary = bin(&format!("evsbox-{name}"));
        match netns {
            None => self.command_of(Command::new(binary)),
            Some(netns) => {
                let mut ip = Command::new("ip");
                ip.args(["netns", "exec", netns]).arg(binary);
                self.command_of(ip)
            }
        }
    }

    /// Starts `command` (of [`Domain::command`] or [`Domain::daemon_command`], changed by the
    /// test) with `args`, as a daemon of this domain: it is killed when the domain is dropped.
    pub fn spawn_command(&mut self, command: Command, args: &[&str]) -> u32 {
        self.spawn_daemon_as(command, args)
    }

    fn spawn_daemon_as(&mut self, mut command: Command, args: &[&str]) -> u32 {
        let child = command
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
        // SIGTERM first, as systemd does: a supervisor (`evsbox run`, `replay`) stops its
        // daemons and removes the domain's files, a daemon leaves its iceoryx2 node, and
        // libfaketime its /dev/shm file. SIGKILL left a killed supervisor's daemons running
        // past the `evsbox stop` below, and their files in /dev/shm. What still runs after
        // 10 s is killed.
        for child in &self.children {
            let _ = kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM);
        }
        let deadline = Instant::now() + Duration::from_secs(10);
        for child in &mut self.children {
            while Instant::now() < deadline && !matches!(child.try_wait(), Ok(Some(_))) {
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = child.kill();
            let _ = child.wait();
        }
        // What the test's domain left in /dev/shm and /tmp/iceoryx2 goes with it (`evsbox
        // stop` removes a stopped domain's files): a suite run must not leave thousands.
        let _ = self
            .command("evsbox")
            .arg("stop")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
    }
}

/// Starts `domain`'s mapserver (serving `map`, state under `dir`) and optimizer (ORB queries)
/// and waits until both are alive: where the optimizer's own tests start.
pub fn start_mapserver_and_optimizer(
    domain: &mut Domain,
    dir: &std::path::Path,
    map: &std::path::Path,
) {
    start_mapserver_and_optimizer_with(domain, dir, map, "")
}

/// [`start_mapserver_and_optimizer`] with more configuration after its own (whole sections
/// other than `[mapserver]` and `[features]`).
pub fn start_mapserver_and_optimizer_with(
    domain: &mut Domain,
    dir: &std::path::Path,
    map: &std::path::Path,
    more: &str,
) {
    let shm = dir.join("shm");
    std::fs::create_dir_all(&shm).expect("shm dir");
    let config = domain.config_file(
        "optimizer.toml",
        &format!(
            "[mapserver]\nstatic_map = {:?}\nshared_dir = {:?}\nstate_dir = {:?}\n[features]\nbackend = \"orb\"\n{more}",
            map.display().to_string(),
            shm.display().to_string(),
            dir.join("state").display().to_string(),
        ),
    );
    let config = config.to_str().expect("config path");
    domain.spawn_daemon("mapserver", &["--config", config]);
    domain.spawn_daemon("optimizer", &["--config", config]);
    assert!(wait_until(PATIENCE, || {
        domain.status_of("mapserver")["alive"] == true
            && domain.status_of("optimizer")["alive"] == true
    }));
}

/// A client of the optimizer's localize service over iceoryx2, as the gateway is one.
pub struct OptimizerClient {
    client: evsbox_runtime::rpc::LocalizeClient,
    notifier: iceoryx2::port::notifier::Notifier<iceoryx2::service::ipc::Service>,
    _service: evsbox_runtime::rpc::LocalizeService,
}

impl OptimizerClient {
    /// A client on `node` (whose process has `EVSBOX_DOMAIN` set to the daemons' domain).
    pub fn open(node: &iceoryx2::node::Node<iceoryx2::service::ipc::Service>) -> Self {
        let service = evsbox_runtime::rpc::open_localize(node).expect("localize service");
        let client = evsbox_runtime::rpc::localize_client(&service).expect("localize client");
        let notifier = evsbox_runtime::rpc::open_wakeup(node, &evsbox_schemas::services::LOCALIZE)
            .expect("localize wake-up")
            .notifier_builder()
            .create()
            .expect("localize notifier");
        Self {
            client,
            notifier,
            _service: service,
        }
    }

    /// Sends one request and waits for its reply; panics when none comes within
    /// [`PATIENCE`] (the optimizer hung or died: its status says which).
    pub fn ask(
        &self,
        header: evsbox_schemas::gateway_to_optimizer::LocalizeRequestHeader,
        pixels: &[u8],
    ) -> evsbox_schemas::gateway_to_optimizer::LocalizeReply {
        let request = self
            .client
            .loan_slice_uninit(pixels.len())
            .expect("loan a request");
        let mut request = request.write_from_slice(pixels);
        *request.user_header_mut() = header;
        let pending = request.send().expect("send a request");
        let _ = self.notifier.notify();
        let deadline = Instant::now() + PATIENCE;
        while Instant::now() < deadline {
            if let Ok(Some(response)) = pending.receive() {
                return *response.payload();
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        panic!("no reply from the optimizer within {PATIENCE:?}");
    }
}

/// The dozen dynamic features the depth stage would place on a person of track `track_id`
/// standing at floor position (`x`, `y`): spread over the body, their median at (`x`, `y`).
pub fn walker_features(
    track_id: u64,
    x: f64,
    y: f64,
) -> impl Iterator<Item = evsbox_schemas::depth_to_mapserver::DynamicFeature> {
    (0..12).map(move |j| {
        let (dx, dy) = ((j % 3) as f64 * 0.1 - 0.1, (j / 3) as f64 * 0.05 - 0.075);
        evsbox_schemas::depth_to_mapserver::DynamicFeature {
            track_id,
            position: [x + dx, y + dy, 0.3 + 0.1 * j as f64],
            covariance: [0.01, 0.0, 0.0, 0.01, 0.0, 0.04],
            pixel: [100.0, 100.0],
            descriptor_len: 32,
            descriptor_kind: 1,
            ..Default::default()
        }
    })
}

/// Publishes, as the depth stage would, `frames` frames (30 Hz, from frame `first`) of people
/// walking:
/// `people(t_s)` gives each one's track id and floor position, and each gets a dozen dynamic
/// features spread over their body (whose median is their position). Paced for the
/// mapserver's 8-frame queue; then waits until it has published their floor positions.
pub fn publish_walkers(
    domain: &Domain,
    node: &iceoryx2::node::Node<iceoryx2::service::ipc::Service>,
    first: u64,
    frames: u64,
    people: &dyn Fn(f64) -> Vec<(u64, f64, f64)>,
) {
    use evsbox_schemas::prelude::*;
    const FRAME_US: u64 = 33_333;
    let mut out: evsbox_runtime::ipc::Outbox<DynamicFeature, DynamicFeaturesHeader> =
        evsbox_runtime::ipc::Outbox::open(node, &DYNAMIC_FEATURES).expect("features publisher");
    let before = metric(&domain.status_of("mapserver"), "track_floors_out");
    let mut floors = 0;
    for frame in first..first + frames {
        let t = frame as f64 * FRAME_US as f64 / 1e6;
        let mut features = Vec::new();
        let walking = people(t);
        for &(track_id, x, y) in &walking {
            features.extend(walker_features(track_id, x, y));
        }
        floors += walking.len();
        let mut header = DynamicFeaturesHeader::zeroed();
        header.frame_id = frame + 1;
        header.t_us = frame * FRAME_US;
        header.count = features.len() as u32;
        header.descriptor_kind = 1;
        out.send_copy(header, &features).expect("send features");
        // At the camera's pace, faster: the mapserver's queue holds 8 frames.
        std::thread::sleep(Duration::from_millis(4));
    }
    // All but a few frames' worth (a burst may overflow the queue on a loaded box).
    let enough = floors.saturating_sub(20 * floors / frames.max(1) as usize) as f64;
    assert!(
        wait_until(PATIENCE, || metric(
            &domain.status_of("mapserver"),
            "track_floors_out"
        ) >= before + enough),
        "{}",
        domain.status_of("mapserver")
    );
}

/// A domain of its own running the mapserver and the optimizer on the shared office map,
/// with this process's node in it (`EVSBOX_DOMAIN` set): where the holder tests start.
pub struct OfficeOptimizer {
    /// The daemons' state and shared files.
    pub dir: tempfile::TempDir,
    /// The office dataset (4 s sessions).
    pub dataset: PathBuf,
    /// The domain; its daemons stop when it drops.
    pub domain: Domain,
    /// This process's node.
    pub node: iceoryx2::node::Node<iceoryx2::service::ipc::Service>,
}

/// Starts an [`OfficeOptimizer`] for `test`.
pub fn office_optimizer(test: &str) -> OfficeOptimizer {
    let dir = tempfile::tempdir().expect("temporary directory");
    let (dataset, map) = shared_office_with_map(4.0);
    let mut domain = Domain::new(test);
    start_mapserver_and_optimizer(&mut domain, dir.path(), &map);
    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let config = evsbox_runtime::config::EvsboxConfig::defaults().expect("default config");
    let node = evsbox_runtime::ipc::create_node(&config, &format!("e2e-{test}")).expect("node");
    OfficeOptimizer {
        dir,
        dataset,
        domain,
        node,
    }
}

/// Asserts that `reply`'s holder association came to `status`, showing its reason if not.
pub fn assert_holder(
    reply: &evsbox_schemas::gateway_to_optimizer::LocalizeReply,
    status: evsbox_schemas::gateway_to_optimizer::HolderStatus,
) {
    assert_eq!(
        reply.holder.status,
        status as u32,
        "{}",
        reply.holder.reason.as_str()
    );
}

/// Asserts that `with_motion` (a query whose holder was not associated) was answered from
/// the map alone: as `without` (the same photo without motion), which was localized.
pub fn assert_answered_by_the_map_alone(
    with_motion: &evsbox_schemas::gateway_to_optimizer::LocalizeReply,
    without: &evsbox_schemas::gateway_to_optimizer::LocalizeReply,
) {
    use evsbox_schemas::gateway_to_optimizer::{HolderStatus, LocalizeStatus};
    assert_holder(without, HolderStatus::NotAsked);
    assert_eq!(
        without.status,
        LocalizeStatus::Localized as u32,
        "{}",
        without.reason.as_str()
    );
    assert_eq!(
        with_motion.status,
        without.status,
        "{}",
        with_motion.reason.as_str()
    );
    assert_eq!(with_motion.position, without.position);
    assert_eq!(with_motion.winner, without.winner);
}

/// The camera and gray pixels of the first phone query of `dataset`'s session week1.
pub fn first_phone_query(
    dataset: &std::path::Path,
) -> (evsbox_dataset::layout::ColmapCamera, Vec<u8>) {
    let phone = dataset.join("sessions/week1/phone");
    let colmap: evsbox_dataset::layout::ColmapCamera = serde_json::from_str(
        &std::fs::read_to_string(phone.join("camera.json")).expect("camera.json"),
    )
    .expect("a COLMAP camera");
    let query =
        &evsbox_dataset::layout::read_poses(&phone.join("queries.csv")).expect("queries")[0];
    let (w, h, rgb) = evsbox_static_map::build::load_rgb(&phone.join(&query.name)).expect("photo");
    assert_eq!((w, h), (colmap.width, colmap.height));
    (colmap, evsbox_vision::features::rgb_to_gray(&rgb))
}

/// The dynamic features that a box would publish of a thing standing in the view of
/// `dataset`'s first phone query (track `track_id`): the query photo's own strongest ORB
/// features, as the optimizer extracts them, each placed 2.5–3.5 m along its ray from the
/// phone's true pose, at least 16 px apart. They are what a box sees of a surface that the
/// phone sees too, made to match: cross-view matching itself (issue #21) is not what a
/// test of where such points travel is about.
pub fn features_in_view_of_first_query(
    dataset: &std::path::Path,
    track_id: u64,
    count: usize,
) -> Vec<evsbox_schemas::depth_to_mapserver::DynamicFeature> {
    use evsbox_vision::features::FeatureExtractor;
    let (colmap, gray) = first_phone_query(dataset);
    let phone = dataset.join("sessions/week1/phone");
    let truth = evsbox_dataset::layout::read_poses(&phone.join("queries.csv")).expect("queries")[0]
        .world_from_camera;
    let model = evsbox_vision::colmap_camera::model_by_name(&colmap.model).expect("a model");
    let camera = evsbox_vision::colmap_camera::camera_from_colmap(
        model,
        colmap.width,
        colmap.height,
        &colmap.params,
    )
    .expect("the phone's camera");
    let config = evsbox_runtime::config::EvsboxConfig::defaults().expect("default config");
    let max_features: usize = config
        .value("features.max_features")
        .expect("[features] max_features");
    let mut orb = evsbox_vision::features::OrbExtractor::new(max_features).expect("ORB");
    let image = evsbox_vision::features::GrayImage::new(
        colmap.width as usize,
        colmap.height as usize,
        &gray,
    )
    .expect("gray image");
    let features = orb.extract(&image).expect("ORB features");
    let mut kept: Vec<evsbox_schemas::depth_to_mapserver::DynamicFeature> = Vec::new();
    let mut pixels: Vec<(f32, f32)> = Vec::new();
    for (i, k) in features.keypoints.iter().enumerate() {
        if kept.len() == count {
            break;
        }
        if pixels.iter().any(|&(x, y)| (x - k.x).hypot(y - k.y) < 16.0) {
            continue;
        }
        let ray = camera.ray(&nalgebra::Point2::new(k.x as f64, k.y as f64));
        let depth = 2.5 + (kept.len() % 5) as f64 * 0.25;
        let world = truth * nalgebra::Point3::from(ray * depth / ray.z);
        let descriptor = features.descriptors.get(i);
        let mut feature = evsbox_schemas::depth_to_mapserver::DynamicFeature {
            track_id,
            position: [world.x, world.y, world.z],
            covariance: [0.0025, 0.0, 0.0, 0.0025, 0.0, 0.0025],
            pixel: [k.x, k.y],
            descriptor_len: descriptor.len() as u32,
            descriptor_kind: 1,
            ..Default::default()
        };
        feature.descriptor[..descriptor.len()].copy_from_slice(descriptor);
        kept.push(feature);
        pixels.push((k.x, k.y));
    }
    assert_eq!(kept.len(), count, "the photo has too few separate features");
    kept
}

/// A localize request (method static, id `id`, at `t_us`) for a photo of `camera` (an
/// OPENCV camera), carrying 8 s of the phone's VIO at 10 Hz ending at `t_us` when `path` is
/// given: `path(t_s)` is the phone's floor position in its odometry frame (ARKit axes: floor
/// (x, −z), y up, 1.45 m above where it started).
pub fn motion_request(
    id: u64,
    t_us: u64,
    camera: &evsbox_dataset::layout::ColmapCamera,
    path: Option<&dyn Fn(f64) -> (f64, f64)>,
) -> evsbox_schemas::gateway_to_optimizer::LocalizeRequestHeader {
    use evsbox_schemas::prelude::*;
    let mut header = LocalizeRequestHeader::zeroed();
    header.query_id = id;
    header.t_us = t_us;
    header.camera.model = 4;
    header.camera.width = camera.width;
    header.camera.height = camera.height;
    header.camera.param_count = 8;
    header.camera.params[..8].copy_from_slice(&camera.params[..8]);
    header.method = 1;
    let Some(path) = path else {
        return header;
    };
    for i in 0..80u64 {
        let t = t_us - (79 - i) * 100_000;
        let (u, v) = path(t as f64 / 1e6);
        let sample = &mut header.motion.samples[i as usize];
        sample.t_us = t;
        sample.position = [u, 1.45, -v];
        sample.orientation = [1.0, 0.0, 0.0, 0.0];
    }
    header.motion.count = 80;
    header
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

/// A recording in the dataset layout (`events.raw`, `rgb/frames.csv`, 64×48 RGB PNGs) made
/// for checking frame pairs: a 1280×720 EVT3 stream with a rising trigger edge per frame,
/// CD events every 100 µs running on past the last exposure, and the number of events that
/// fall in each frame's exposure.
pub struct PairedRecording {
    /// The RAW file.
    pub raw: PathBuf,
    /// The RGB folder.
    pub rgb: PathBuf,
    /// The first frame's trigger edge (exposure start), µs.
    pub first_edge_us: u64,
    /// CD events in [edge, edge + exposure) of each frame.
    pub events_in_exposure: Vec<u64>,
}

/// Writes a [`PairedRecording`] of `frames` frames, `period_us` apart, exposed `exposure_us`.
pub fn paired_recording(
    dir: &std::path::Path,
    frames: u64,
    period_us: u64,
    exposure_us: u64,
) -> PairedRecording {
    use evsbox_dataset::frames::{write_png_rgb, INDEX_FILE, INDEX_HEADER};
    use evsbox_evt::codec::{CdEvent, Event, EventFormat, Polarity, TriggerEdge, TriggerEvent};
    let first_edge = 100_000u64;
    let mut events = Vec::new();
    let mut in_exposure = vec![0u64; frames as usize];
    for k in 0..(frames * period_us / 100 + 1_000) {
        let t = 50_000 + k * 100;
        let frame = (t.saturating_sub(first_edge)) / period_us;
        let phase = t.saturating_sub(first_edge) % period_us;
        if t >= first_edge && phase < 100 && frame < frames {
            events.push(Event::Trigger(TriggerEvent {
                t_us: first_edge + frame * period_us,
                channel: 0,
                edge: TriggerEdge::Rising,
            }));
        }
        let n = 1 + k % 5;
        for i in 0..n {
            events.push(Event::Cd(CdEvent {
                t_us: t.max(events.last().map_or(0, |e: &Event| e.t_us())),
                x: ((k * 13 + i * 7) % 1280) as u16,
                y: ((k * 3) % 720) as u16,
                polarity: if i % 2 == 0 {
                    Polarity::On
                } else {
                    Polarity::Off
                },
            }));
        }
        if t >= first_edge && frame < frames && phase < exposure_us {
            in_exposure[frame as usize] += n;
        }
    }
    let raw = dir.join(evsbox_dataset::EVENTS_FILE);
    evsbox_evt::raw_file::write_events(&raw, EventFormat::Evt3, 1280, 720, &events)
        .expect("RAW written");
    let rgb = dir.join(evsbox_dataset::RGB_DIR);
    std::fs::create_dir(&rgb).expect("RGB folder");
    let mut index = format!("{INDEX_HEADER}\n");
    for f in 0..frames {
        let pixels: Vec<u8> = (0..64 * 48 * 3)
            .map(|i| ((i as u64 + f) % 251) as u8)
            .collect();
        write_png_rgb(&rgb.join(format!("{f:06}.png")), 64, 48, &pixels).expect("PNG written");
        index.push_str(&format!(
            "{f},{},{},{exposure_us},{f:06}.png\n",
            f * period_us * 1000,
            first_edge + f * period_us
        ));
    }
    std::fs::write(rgb.join(INDEX_FILE), index).expect("index written");
    PairedRecording {
        raw,
        rgb,
        first_edge_us: first_edge,
        events_in_exposure: in_exposure,
    }
}

/// Learned models, real photos and image geometry shared by the feature and matcher tests.
pub mod imagery {
    use std::path::{Path, PathBuf};

    use evsbox_vision::camera::PinholeCamera;
    use evsbox_vision::features::{rgb_to_gray, Features, Match};
    use nalgebra::{Isometry3, Matrix3, Point2};
    use opencv::core::{Mat, Size};
    use opencv::prelude::*;

    /// The models directory `make test` installs into.
    pub fn models_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../.evsbox/models")
    }

    /// A real dataset of `../shared/realdata` (or `$EVSBOX_REALDATA`), when it is present
    /// (`colmap/images.txt` inside).
    pub fn realdata(name: &str) -> Option<PathBuf> {
        let dir = std::env::var_os("EVSBOX_REALDATA")
            .map(PathBuf::from)
            .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/realdata"))
            .join(name);
        dir.join("colmap/images.txt").is_file().then_some(dir)
    }

    /// An image file as gray: (width, height, pixels).
    pub fn load_gray(path: &Path) -> (usize, usize, Vec<u8>) {
        let (w, h, rgb) = evsbox_static_map::build::load_rgb(path).unwrap();
        (w as usize, h as usize, rgb_to_gray(&rgb))
    }

    /// `gray` warped by the homography `hom` with OpenCV (bilinear, `border` outside).
    pub fn warp_gray(gray: &[u8], w: usize, h: usize, hom: &Matrix3<f64>, border: i32) -> Vec<u8> {
        let src = Mat::new_rows_cols_with_data(h as i32, w as i32, gray).unwrap();
        let hm = Mat::from_slice_2d(&[
            [hom[(0, 0)], hom[(0, 1)], hom[(0, 2)]],
            [hom[(1, 0)], hom[(1, 1)], hom[(1, 2)]],
            [hom[(2, 0)], hom[(2, 1)], hom[(2, 2)]],
        ])
        .unwrap();
        let mut warped = Mat::default();
        opencv::imgproc::warp_perspective(
            &src,
            &mut warped,
            &hm,
            Size::new(w as i32, h as i32),
            opencv::imgproc::INTER_LINEAR,
            border,
            opencv::core::Scalar::all(0.0),
        )
        .unwrap();
        warped.data_bytes().unwrap().to_vec()
    }

    /// Matches (query in `a`, train in `b`) within 2 px of their epipolar line under the
    /// cameras' poses (`world_from_camera`).
    pub fn epipolar_inliers(
        camera: &PinholeCamera,
        a: (&Isometry3<f64>, &Features),
        b: (&Isometry3<f64>, &Features),
        matches: &[Match],
    ) -> usize {
        let b_from_a = b.0.inverse() * a.0;
        let t = b_from_a.translation.vector;
        let tx = Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
        let essential = tx * b_from_a.rotation.to_rotation_matrix().matrix();
        matches
            .iter()
            .filter(|m| {
                let (ka, kb) = (
                    a.1.keypoints[m.query as usize],
                    b.1.keypoints[m.train as usize],
                );
                let ra = camera.ray(&Point2::new(ka.x as f64, ka.y as f64));
                let rb = camera.ray(&Point2::new(kb.x as f64, kb.y as f64));
                let (ra, rb) = (ra / ra.z, rb / rb.z);
                let line = essential * ra;
                let distance = rb.dot(&line).abs() / (line.x * line.x + line.y * line.y).sqrt();
                distance * camera.fx < 2.0
            })
            .count()
    }
}
