//! Promise: the configuration `make demo` runs (config/demo.toml, its paths moved to a
//! temporary directory: a synthetic office session, its static map built with XFeat, the XFeat
//! model that `make test` installs into .evsbox/models) brings every daemon up `running` —
//! none `degraded` — and after 20 s of the session every daemon still runs with no error
//! reported, no error counted, while the pipeline did its work: dynamic features reached the
//! mapserver. Start-up transients (tracks of a frame pair published before depth subscribed)
//! are counted as start-up drops, not as errors.

use std::path::Path;
use std::time::{Duration, Instant};

use evsbox_e2e::{build_map, free_port, metric, synthetic_week, wait_until, Domain, PATIENCE};
use evsbox_schemas::services::DAEMONS;

fn repo() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

#[test]
fn the_demo_configuration_runs_every_daemon_healthy() {
    let models = repo().join(".evsbox/models");
    assert!(
        models.join("xfeat/xfeat.onnx").is_file(),
        "{} has no XFeat model: run `evsbox models install xfeat --models-dir .evsbox/models` (make test does)",
        models.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let demo = dir.path();
    let dataset = synthetic_week(demo, "office", 8.0, None);
    assert_eq!(dataset, demo.join("office"));
    let map = demo.join("office-xfeat.evsmap");
    build_map(
        &dataset.join("reference"),
        &map,
        &[
            "--features",
            "xfeat",
            "--models-dir",
            models.to_str().unwrap(),
        ],
    );

    // The demo's own file, with only what must differ on a test machine changed: where its
    // files are, the port, no mDNS announcement, shared memory apart, and a looping replay so
    // that the session lasts the 20 s.
    let shipped = std::fs::read_to_string(repo().join("config/demo.toml")).unwrap();
    let port = free_port();
    let moved = shipped
        .replace("\".evsbox/demo/", &format!("\"{}/", demo.display()))
        .replace(
            "\".evsbox/models\"",
            &format!("{:?}", models.display().to_string()),
        )
        .replace("127.0.0.1:8870", &format!("127.0.0.1:{port}"))
        .replace("127.0.0.1:8871", &format!("127.0.0.1:{}", free_port()))
        .replace("mdns_instance = \"evsbox-demo\"", "mdns_instance = \"\"")
        .replace(
            "[mapserver]\n",
            &format!(
                "[mapserver]\nshared_dir = {:?}\n",
                demo.join("shm").display().to_string()
            ),
        )
        .replace(
            "replay_pacing = \"realtime\"\n",
            "replay_pacing = \"realtime\"\nreplay_loop = true\n",
        );
    let unmoved: Vec<&str> = moved
        .lines()
        .filter(|l| !l.trim_start().starts_with('#') && l.contains("\".evsbox/"))
        .collect();
    assert!(unmoved.is_empty(), "demo paths not moved: {unmoved:?}");
    std::fs::create_dir_all(demo.join("shm")).unwrap();
    let mut domain = Domain::new("demo");
    let config = domain.config_file("demo.toml", &moved);
    let supervisor = domain.spawn_supervisor(&["--config", config.to_str().unwrap()]);

    let everyone_running = |statuses: &[serde_json::Value]| {
        DAEMONS.iter().all(|d| {
            statuses
                .iter()
                .any(|s| s["daemon"] == *d && s["alive"] == true && s["state"] == "running")
        })
    };
    assert!(
        wait_until(PATIENCE, || everyone_running(&domain.status())),
        "not every daemon came up running: {:#?}",
        domain.status()
    );
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_secs(1));
        let statuses = domain.status();
        assert!(everyone_running(&statuses), "{statuses:#?}");
    }
    let statuses = domain.status();
    for s in &statuses {
        let daemon = s["daemon"].as_str().unwrap();
        assert_eq!(s["last_error"], "", "{daemon}: {s}");
        assert_eq!(metric(s, "errors"), 0.0, "{daemon}: {s}");
        assert!(
            !s["note"].as_str().unwrap_or("").contains("fallback"),
            "{daemon}: {s}"
        );
    }
    let mapserver = statuses
        .iter()
        .find(|s| s["daemon"] == "mapserver")
        .unwrap();
    assert!(metric(mapserver, "feature_msgs_in") > 0.0, "{mapserver}");
    let depth = statuses.iter().find(|s| s["daemon"] == "depth").unwrap();
    assert!(
        depth["note"].as_str().unwrap().contains("XFeat"),
        "the demo runs XFeat: {depth}"
    );
    // Stopped as an operator stops it: every daemon with it.
    assert_eq!(
        domain.signal_and_wait(supervisor, nix::sys::signal::Signal::SIGTERM, PATIENCE),
        Some(0)
    );
}
