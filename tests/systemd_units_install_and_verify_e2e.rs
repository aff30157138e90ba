//! Promise: `deploy/install.sh --destdir` stages one systemd unit per daemon (Type=notify,
//! watchdog, restart limits, part of evsbox.target, run as the evsbox user, hardened) plus the
//! target, the user, directories, udev rules and configuration; `systemd-analyze verify`
//! accepts every unit without a single warning; the udev rules cover every event camera the
//! capture daemon knows; `deploy/uninstall.sh --destdir` removes every installed file.

use std::path::{Path, PathBuf};
use std::process::Command;

use evsbox_e2e::{bin, text};
use evsbox_schemas::services::{DAEMONS, OPTIONAL_DAEMONS};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

fn stage(dir: &Path) -> PathBuf {
    let bindir = bin("evsbox")
        .parent()
        .expect("binary directory")
        .to_path_buf();
    let out = Command::new("bash")
        .arg(repo().join("deploy/install.sh"))
        .arg("--destdir")
        .arg(dir)
        .arg("--bindir")
        .arg(&bindir)
        .arg("--skip-binaries")
        .output()
        .expect("bash runs");
    assert!(out.status.success(), "install.sh failed: {}", text(&out));
    bindir
}

#[test]
fn every_unit_is_staged_and_verifies_without_a_warning() {
    let dir = tempfile::tempdir().expect("temp dir");
    let bindir = stage(dir.path());
    let units_dir = dir.path().join("etc/systemd/system");
    let mut units = vec![units_dir.join("evsbox.target")];
    // The bridge too: installed beside the others, enabled only where a venue has several
    // boxes.
    for daemon in DAEMONS.iter().chain(&OPTIONAL_DAEMONS) {
        let unit = units_dir.join(format!("evsbox-{daemon}.service"));
        let body =
            std::fs::read_to_string(&unit).unwrap_or_else(|e| panic!("{}: {e}", unit.display()));
        for line in [
            "Type=notify".to_string(),
            "WatchdogSec=10".to_string(),
            "Restart=on-failure".to_string(),
            "StartLimitBurst=5".to_string(),
            "PartOf=evsbox.target".to_string(),
            "User=evsbox".to_string(),
            "ProtectSystem=strict".to_string(),
            "NoNewPrivileges=yes".to_string(),
            "StateDirectory=evsbox".to_string(),
            format!(
                "ExecStart={}/evsbox-{daemon} --config /etc/evsbox/evsbox.toml",
                bindir.display()
            ),
        ] {
            assert!(
                body.lines().any(|l| l == line),
                "{}: no line `{line}`",
                unit.display()
            );
        }
        // The one daemon on the LAN has its descriptors and memory bounded.
        if *daemon == "gateway" {
            for line in ["LimitNOFILE=4096", "MemoryMax=512M"] {
                assert!(body.lines().any(|l| l == line), "gateway: no line `{line}`");
            }
        }
        for placeholder in ["@DAEMON@", "@ROLE@", "@BINDIR@", "@EXTRA@"] {
            assert!(
                !body.contains(placeholder),
                "{}: {placeholder} left",
                unit.display()
            );
        }
        units.push(unit);
    }
    let target = std::fs::read_to_string(&units[0]).expect("target");
    for daemon in DAEMONS {
        assert!(
            target.contains(&format!("evsbox-{daemon}.service")),
            "{target}"
        );
    }
    // The lifelong map's nightly refresh: a oneshot of the CLI as the evsbox user, and its
    // timer.
    let refresh = units_dir.join("evsbox-map-refresh.service");
    let body = std::fs::read_to_string(&refresh).expect("evsbox-map-refresh.service");
    for line in [
        "Type=oneshot".to_string(),
        "User=evsbox".to_string(),
        "ProtectSystem=strict".to_string(),
        format!(
            "ExecStart={}/evsbox --config /etc/evsbox/evsbox.toml map refresh --store /var/lib/evsbox/maps --observations /var/lib/evsbox/observations",
            bindir.display()
        ),
    ] {
        assert!(body.lines().any(|l| l == line), "refresh unit: no line `{line}`");
    }
    assert!(!body.contains("@BINDIR@"));
    units.push(refresh);
    units.push(units_dir.join("evsbox-map-refresh.timer"));
    let analyze = which("systemd-analyze")
        .expect("systemd-analyze not found: install systemd (deploy/test-prereqs.sh installs it)");
    let out = Command::new(analyze)
        .arg("verify")
        .args(&units)
        .env("SYSTEMD_LOG_COLOR", "0")
        .output()
        .expect("systemd-analyze runs");
    assert!(
        out.status.success() && out.stderr.is_empty() && out.stdout.is_empty(),
        "systemd-analyze verify: {}",
        text(&out)
    );

    // iceoryx2's files leave /tmp, which PrivateTmp makes private per unit.
    let iceoryx2 = std::fs::read_to_string(dir.path().join("etc/evsbox/iceoryx2.toml"))
        .expect("staged iceoryx2.toml");
    assert!(iceoryx2.contains("root-path = \"/run/evsbox/iceoryx2/\""));
    let tmpfiles =
        std::fs::read_to_string(dir.path().join("etc/tmpfiles.d/evsbox.conf")).expect("tmpfiles");
    assert!(tmpfiles.contains("d /run/evsbox/iceoryx2 "));
    let config =
        std::fs::read_to_string(dir.path().join("etc/evsbox/evsbox.toml")).expect("staged config");
    assert!(config.contains("iceoryx2_config = \"/etc/evsbox/iceoryx2.toml\""));

    let out = Command::new("bash")
        .arg(repo().join("deploy/uninstall.sh"))
        .arg("--destdir")
        .arg(dir.path())
        .output()
        .expect("bash runs");
    assert!(out.status.success(), "uninstall.sh: {}", text(&out));
    for unit in &units {
        assert!(!unit.exists(), "{} left behind", unit.display());
    }
    assert!(!dir.path().join("etc/udev/rules.d/70-evsbox.rules").exists());
    assert!(
        bin("evsbox").is_file(),
        "the binaries it did not install are left alone"
    );
}

#[test]
fn udev_rules_cover_every_known_event_camera() {
    let rules =
        std::fs::read_to_string(repo().join("deploy/udev/70-evsbox.rules")).expect("udev rules");
    for (vendor, product, name) in evsbox_capture::usb::KNOWN_DEVICES {
        let line = format!(
            "ATTR{{idVendor}}==\"{vendor:04x}\", ATTR{{idProduct}}==\"{product:04x}\", GROUP=\"evsbox\""
        );
        assert!(
            rules.contains(&line),
            "{name} ({vendor:04x}:{product:04x}) has no rule"
        );
    }
    assert!(
        rules.contains("ID_USB_INTERFACES}==\"*:ef0500:*\""),
        "USB3 Vision class rule"
    );
}

#[test]
fn install_refuses_missing_binaries_and_a_relative_bindir() {
    let dir = tempfile::tempdir().expect("temp dir");
    let empty = tempfile::tempdir().expect("temp dir");
    let run = |args: &[&std::ffi::OsStr]| {
        Command::new("bash")
            .arg(repo().join("deploy/install.sh"))
            .args(args)
            .output()
            .expect("bash runs")
    };
    let out = run(&[
        "--destdir".as_ref(),
        dir.path().as_os_str(),
        "--from".as_ref(),
        empty.path().as_os_str(),
    ]);
    assert!(!out.status.success());
    assert!(
        text(&out).contains("cargo build --release --workspace --bins"),
        "{}",
        text(&out)
    );
    let out = run(&[
        "--destdir".as_ref(),
        dir.path().as_os_str(),
        "--bindir".as_ref(),
        "bin".as_ref(),
    ]);
    assert!(!out.status.success());
    assert!(text(&out).contains("absolute path"), "{}", text(&out));
}

fn which(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH")?
        .to_str()?
        .split(':')
        .map(|d| Path::new(d).join(name))
        .find(|p| p.is_file())
}
