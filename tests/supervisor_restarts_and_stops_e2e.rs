//! Promise: `evsbox run` starts every daemon, `evsbox status` lists them alive, a killed
//! daemon is shown dead and is restarted, and SIGTERM to the supervisor stops everything with
//! exit code 0 and leaves nothing of the domain in /dev/shm or iceoryx2's directory. Under
//! `run --only`, `status --wait-alive` waits for the daemons that run, not for all seven.

use std::time::Duration;

use evsbox_e2e::{wait_until, Domain, PATIENCE};
use evsbox_schemas::services::DAEMONS;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

/// Waits until `evsbox status` lists every daemon alive.
fn wait_all_alive(domain: &Domain) {
    assert!(
        wait_until(PATIENCE, || {
            let s = domain.status();
            DAEMONS
                .iter()
                .all(|d| s.iter().any(|x| x["daemon"] == *d && x["alive"] == true))
        }),
        "not all daemons alive: {:?}",
        domain.status()
    );
}

#[test]
fn all_daemons_alive_killed_one_restarted_then_clean_stop() {
    let mut domain = Domain::new("supervisor");
    let supervisor = domain.spawn_supervisor(&[]);
    wait_all_alive(&domain);

    // The monitoring summary agrees with the per-daemon list, and its exit code with its verdict.
    let output = domain
        .command("evsbox")
        .args(["status", "--health"])
        .output()
        .expect("run evsbox status --health");
    let summary: serde_json::Value = serde_json::from_slice(&output.stdout).expect("summary JSON");
    assert_eq!(summary["expected"], DAEMONS.len(), "{summary}");
    assert_eq!(summary["alive"], DAEMONS.len(), "{summary}");
    assert_eq!(
        output.status.success(),
        summary["healthy"] == true,
        "exit code and verdict disagree: {summary}"
    );
    assert_eq!(
        summary["healthy"] == true,
        summary["degraded"]
            .as_object()
            .is_some_and(|d| d.is_empty()),
        "{summary}"
    );

    let victim = domain.status_of("tracker");
    let old_pid = victim["pid"].as_u64().expect("pid") as i32;
    kill(Pid::from_raw(old_pid), Signal::SIGKILL).expect("kill tracker");
    // seen dead at once (its process is gone) …
    assert!(wait_until(Duration::from_secs(2), || {
        let s = domain.status_of("tracker");
        s["alive"] == false || s["pid"].as_u64() != Some(old_pid as u64)
    }));
    // … and alive again with a new process
    assert!(
        wait_until(PATIENCE, || {
            let s = domain.status_of("tracker");
            s["alive"] == true && s["pid"].as_u64() != Some(old_pid as u64)
        }),
        "tracker not restarted: {:?}",
        domain.status_of("tracker")
    );

    let pids: Vec<i32> = domain
        .status()
        .iter()
        .filter_map(|s| s["pid"].as_u64().map(|p| p as i32))
        .collect();
    assert_eq!(
        domain.signal_and_wait(supervisor, Signal::SIGTERM, Duration::from_secs(15)),
        Some(0)
    );
    for pid in pids {
        assert!(
            kill(Pid::from_raw(pid), None).is_err(),
            "daemon {pid} still runs"
        );
    }
    assert_eq!(
        files_of(&domain),
        Vec::<String>::new(),
        "left after the stop"
    );
}

/// The files of `domain` in /dev/shm and /tmp/iceoryx2 (iceoryx2's root path in the shipped
/// config).
fn files_of(domain: &Domain) -> Vec<String> {
    ["/dev/shm", "/tmp/iceoryx2"]
        .iter()
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flat_map(|entries| entries.flatten())
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .filter(|n| evsbox_runtime::leftovers::is_domain_file(n, &domain.name))
        .collect()
}

#[test]
fn status_waits_for_the_daemons_run_only_starts() {
    let mut domain = Domain::new("only");
    let supervisor = domain.spawn_supervisor(&["--only", "capture"]);
    let started = std::time::Instant::now();
    let output = domain
        .command("evsbox")
        .args(["status", "--wait-alive", "30"])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "status --wait-alive did not see capture alive in 30 s: {}",
        evsbox_e2e::text(&output)
    );
    assert!(started.elapsed() < Duration::from_secs(30));
    assert!(
        !files_of(&domain).is_empty(),
        "a running domain has its files"
    );
    assert_eq!(
        domain.signal_and_wait(supervisor, Signal::SIGTERM, Duration::from_secs(15)),
        Some(0)
    );
    assert_eq!(
        files_of(&domain),
        Vec::<String>::new(),
        "left after the stop"
    );
    // Looking at the stopped domain leaves nothing either (until stop 39, iceoryx2's node
    // counter of the domain stayed in /dev/shm after every `evsbox status`).
    let output = domain.command("evsbox").arg("status").output().unwrap();
    assert!(
        evsbox_e2e::text(&output).contains("DEAD"),
        "{}",
        evsbox_e2e::text(&output)
    );
    assert_eq!(
        files_of(&domain),
        Vec::<String>::new(),
        "left by a status of the stopped domain"
    );
}

/// Promise: a supervisor that dies without stopping its daemons (SIGKILL, the OOM killer)
/// leaves no orphans: the kernel sends each daemon SIGTERM, and they stop.
#[test]
fn a_killed_supervisor_leaves_no_daemon_running() {
    let mut domain = Domain::new("supervisor-killed");
    let supervisor = domain.spawn_supervisor(&[]);
    wait_all_alive(&domain);
    let pids: Vec<i32> = domain
        .status()
        .iter()
        .filter_map(|s| s["pid"].as_u64().map(|p| p as i32))
        .collect();
    assert_eq!(pids.len(), DAEMONS.len());
    assert_eq!(
        domain.signal_and_wait(supervisor, Signal::SIGKILL, Duration::from_secs(15)),
        None
    );
    // Reaped by init once they exit; until then `kill(pid, 0)` still finds a zombie, so look
    // at the process state instead.
    let running = |pid: i32| {
        std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .ok()
            .and_then(|stat| {
                stat.rsplit_once(") ")
                    .and_then(|(_, rest)| rest.chars().next())
            })
            .is_some_and(|state| state != 'Z' && state != 'X')
    };
    assert!(
        wait_until(PATIENCE, || pids.iter().all(|&pid| !running(pid))),
        "orphaned daemons still run: {:?}",
        pids.iter().filter(|&&pid| running(pid)).collect::<Vec<_>>()
    );
}
