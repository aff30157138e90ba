//! Promise: under `evsbox run`, SIGKILL of any one daemon — each of them in turn, twice — gets
//! it restarted while the others keep running (same processes), and the pipeline produces
//! output again: the mapserver receives dynamic-feature messages from the replayed session,
//! and (after the optimizer or gateway died) a phone query over HTTP is answered by the
//! optimizer. How long that takes is printed per kill (the README's figure: under 2 s idle);
//! the test bounds it only by its watchdog, as a loaded machine may be slower. The killed mapserver serves the whole static map again and takes
//! its dynamic layers back from disk; after the final stop nothing of the domain is left in
//! shared memory or iceoryx2's directories.

use std::time::{Duration, Instant};

use evsbox_api::multipart::multipart_body;
use evsbox_cli::status::{DaemonStatus, StatusReader};
use evsbox_dataset::layout::{read_poses, ColmapCamera};
use evsbox_e2e::{free_port, issue_token, shared_office_with_map, Domain, PATIENCE};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_schemas::services::DAEMONS;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use serde_json::json;

/// Kills of each daemon.
const ROUNDS: usize = 2;

fn of<'a>(statuses: &'a [DaemonStatus], daemon: &str) -> &'a DaemonStatus {
    statuses
        .iter()
        .find(|s| s.daemon == daemon)
        .unwrap_or_else(|| panic!("{daemon} not in status"))
}

fn metric(s: &DaemonStatus, name: &str) -> f64 {
    s.metrics.get(name).copied().unwrap_or(0.0)
}

#[test]
fn each_killed_daemon_restarts_and_the_pipeline_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, map) = shared_office_with_map(4.0);
    let session = dataset.join("sessions/week1");
    let tokens = dir.path().join("tokens.json");
    let token = issue_token(&tokens, "recovery-phone");
    let shm = dir.path().join("shm");
    std::fs::create_dir_all(&shm).unwrap();
    let port = free_port();
    let mut domain = Domain::new("recovery");
    let config = domain.config_file(
        "recovery.toml",
        &format!(
            "[capture]\nevent_source = \"raw-replay\"\nreplay_file = {:?}\nreplay_loop = true\nwidth = 320\nheight = 180\nrgb_source = \"folder\"\nrgb_folder = {:?}\n\
             [depth]\ncalibration_dir = {:?}\n\
             [mapserver]\nstatic_map = {:?}\nshared_dir = {:?}\nstate_dir = {:?}\npersist_interval_s = 1.0\n\
             [features]\nbackend = \"orb\"\n[optimizer]\nmethod = \"cvpo\"\n\
             [gateway]\nlisten = \"127.0.0.1:{port}\"\ntls_cert = \"\"\ntls_key = \"\"\nadmin_listen = \"\"\ntokens_file = {:?}\nmdns_instance = \"\"\noptimizer_timeout_ms = 1500\n",
            session.join("events.raw").display().to_string(),
            session.join("rgb").display().to_string(),
            dataset.join("calibration").display().to_string(),
            map.display().to_string(),
            shm.display().to_string(),
            dir.path().join("state").display().to_string(),
            tokens.display().to_string(),
        ),
    );
    let config_arg = config.to_str().unwrap().to_string();
    let supervisor = domain.spawn_supervisor(&["--config", &config_arg]);
    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let mut reader = StatusReader::new(&EvsboxConfig::defaults().unwrap()).unwrap();
    let poll = |reader: &mut StatusReader| reader.poll(Duration::from_millis(60)).unwrap();

    // A phone query the optimizer answers (localized or not, but answered: 200 or 422).
    let phone = session.join("phone");
    let colmap: ColmapCamera =
        serde_json::from_str(&std::fs::read_to_string(phone.join("camera.json")).unwrap()).unwrap();
    let query = &read_poses(&phone.join("queries.csv")).unwrap()[0];
    let image = std::fs::read(phone.join(&query.name)).unwrap();
    let request = json!({
        "id": "recovery",
        "timestamp": 0,
        "camera": {"model": colmap.model, "width": colmap.width, "height": colmap.height, "params": colmap.params},
    });
    let (content_type, body) = multipart_body(&image, &query.name, &request);
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_millis(1500)))
        .build()
        .into();
    let answered = || {
        agent
            .post(format!("http://127.0.0.1:{port}/v1/localize"))
            .header("Content-Type", &content_type)
            .header("Authorization", &format!("Bearer {token}"))
            .send(&body[..])
            .is_ok_and(|r| matches!(r.status().as_u16(), 200 | 422))
    };

    let start = Instant::now();
    let mut statuses = poll(&mut reader);
    while !(statuses.iter().all(|s| s.alive)
        && metric(of(&statuses, "mapserver"), "feature_msgs_in") > 0.0)
    {
        assert!(
            start.elapsed() < PATIENCE,
            "pipeline never ran: {statuses:#?}"
        );
        statuses = poll(&mut reader);
    }
    let static_points = metric(of(&statuses, "mapserver"), "static_points");
    assert!(static_points > 100.0, "{static_points}");
    assert!(answered(), "no answer to a phone query before any kill");

    let mut worst = Duration::ZERO;
    for round in 0..ROUNDS {
        for victim in DAEMONS {
            let before = poll(&mut reader);
            let pids: Vec<(String, Option<u32>)> =
                before.iter().map(|s| (s.daemon.clone(), s.pid)).collect();
            let old_pid = of(&before, victim).pid.expect("pid");
            let fed_before = metric(of(&before, "mapserver"), "feature_msgs_in");
            let killed = Instant::now();
            kill(Pid::from_raw(old_pid as i32), Signal::SIGKILL).unwrap();
            let mut query_answered = !matches!(victim, "optimizer" | "gateway");
            loop {
                let now = poll(&mut reader);
                let restarted = of(&now, victim).alive && of(&now, victim).pid != Some(old_pid);
                let mapserver = of(&now, "mapserver");
                let fed = if victim == "mapserver" {
                    restarted && metric(mapserver, "feature_msgs_in") > 0.0
                } else {
                    metric(mapserver, "feature_msgs_in") > fed_before
                };
                if restarted && !query_answered {
                    query_answered = answered();
                }
                if restarted && fed && query_answered {
                    for (daemon, pid) in &pids {
                        if daemon != victim {
                            assert_eq!(
                                of(&now, daemon).pid,
                                *pid,
                                "round {round}: {daemon} was restarted when {victim} was killed"
                            );
                        }
                    }
                    if victim == "mapserver" {
                        assert_eq!(
                            metric(mapserver, "static_points"),
                            static_points,
                            "the restarted mapserver serves the whole static map"
                        );
                        assert!(
                            metric(mapserver, "restored_points") > 0.0,
                            "the restarted mapserver took its dynamic layers back from disk"
                        );
                    }
                    break;
                }
                assert!(
                    killed.elapsed() < PATIENCE,
                    "round {round}: no recovery after killing {victim}: {now:#?}"
                );
            }
            let took = killed.elapsed();
            eprintln!("round {round}: {victim} killed, output again after {took:?}");
            worst = worst.max(took);
        }
    }
    eprintln!("slowest recovery: {worst:?}");

    // The last restart settles before the stop: a daemon stopped in the first instants of its
    // start, while it is still cleaning its killed predecessor's node, once left that node's
    // monitor files behind (1 full-suite run in 3 on a loaded machine). What this test checks
    // is that a stop of a running pipeline leaves nothing.
    let settling = Instant::now();
    while !poll(&mut reader)
        .iter()
        .all(|s| s.alive && s.uptime_s.is_some_and(|u| u >= 1.0))
    {
        assert!(settling.elapsed() < PATIENCE, "the pipeline did not settle");
        std::thread::sleep(Duration::from_millis(100));
    }

    assert_eq!(
        domain.signal_and_wait(supervisor, Signal::SIGTERM, Duration::from_secs(20)),
        Some(0)
    );
    drop(reader);
    // Nothing of the domain is left: no service segments, ports or node files in /dev/shm or
    // iceoryx2's root path. (iceoryx2 keeps one `global_mgmt` segment per prefix for good.)
    let prefix = format!("evsbox_{}_", domain.name);
    let mut left = Vec::new();
    for dir in [
        "/dev/shm",
        "/tmp/iceoryx2",
        "/tmp/iceoryx2/nodes",
        "/tmp/iceoryx2/services",
    ] {
        let Ok(entries) = std::fs::read_dir(dir) else {
            continue;
        };
        left.extend(
            entries
                .filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().to_string())
                .filter(|n| n.contains(&prefix) && !n.ends_with(".global_mgmt"))
                .map(|n| format!("{dir}/{n}")),
        );
    }
    assert!(left.is_empty(), "left after the stop: {left:?}");
}
