//! Every injected fault of the simulated camera pair is detected and counted within 1 %:
//! dropped edges, double edges, a late start of the event camera, clock drift, jitter.

use std::process::Command;

use evsbox_hwtest::report;
use evsbox_hwtest::simulation::{run, SimulationConfig};

fn within_one_percent(measured: u64, injected: u64) -> bool {
    (measured as f64 - injected as f64).abs() <= (injected as f64 * 0.01).max(1.0)
}

#[test]
fn injected_faults_are_counted() {
    for (seed, drift_ppm) in [(1u64, 80.0), (2, -35.0), (3, 0.0)] {
        let config = SimulationConfig {
            minutes: 5.0,
            jitter_us: 5.0,
            drift_ppm,
            drop_rate: 0.01,
            double_rate: 0.005,
            late_start_s: 2.0,
            seed,
            ..SimulationConfig::default()
        };
        let m = run(&config);
        let r = report::build(&m, "simulate", config.minutes, 0);
        let t = m.truth;
        assert!(t.dropped_edges > 50 && t.double_edges > 20, "{t:?}");
        assert_eq!(r.frames, t.frames);
        assert!(
            within_one_percent(r.missing_edges, t.dropped_edges),
            "{r:?} {t:?}"
        );
        assert!(
            within_one_percent(r.double_edges, t.double_edges),
            "{r:?} {t:?}"
        );
        assert!(
            within_one_percent(r.unmatched_frames, t.dropped_edges + t.frames_before_start),
            "{r:?} {t:?}"
        );
        assert_eq!(r.paired + r.unmatched_frames, r.frames);
        assert!(
            (r.clock_drift_ppm - drift_ppm).abs() < 1.0,
            "drift {}",
            r.clock_drift_ppm
        );
        // latency 15 µs ± 5 µs: the median within 1.5 µs (edges are whole µs), p99 about 2.33 σ above
        assert!((r.latency_us.p50 - 15.0).abs() <= 1.5, "{:?}", r.latency_us);
        assert!(
            (r.latency_us.p99 - 15.0 - 2.33 * 5.0).abs() <= 3.0,
            "{:?}",
            r.latency_us
        );
        // jitter = difference of two latencies: σ√2 ≈ 7.1 µs, |.| median ≈ 0.674 σ√2 ≈ 4.8 µs
        assert!((r.jitter_us.p50 - 4.8).abs() <= 1.0, "{:?}", r.jitter_us);
    }
}

#[test]
fn a_clean_run_pairs_every_frame() {
    let m = run(&SimulationConfig {
        minutes: 2.0,
        ..SimulationConfig::default()
    });
    let r = report::build(&m, "simulate", 2.0, 0);
    assert_eq!(
        (
            r.paired,
            r.unmatched_frames,
            r.missing_edges,
            r.double_edges
        ),
        (3600, 0, 0, 0)
    );
}

#[test]
fn cli_writes_the_report_keys_and_a_plot() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("r.json");
    let png = dir.path().join("j.png");
    let out = Command::new(env!("CARGO_BIN_EXE_evsbox-hwtest"))
        .args([
            "trigger-timing",
            "--simulate",
            "--minutes",
            "1",
            "--drop-rate",
            "0.02",
            "--cpu-load",
            "1",
            "--json",
        ])
        .arg(&json)
        .arg("--plot")
        .arg(&png)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in [
        "frames",
        "paired",
        "unmatched_frames",
        "missing_edges",
        "double_edges",
        "latency_us",
        "jitter_us",
        "clock_drift_ppm",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    for key in ["p50", "p99", "max"] {
        assert!(v["latency_us"][key].is_number() && v["jitter_us"][key].is_number());
    }
    assert_eq!(v["frames"], 1800);
    assert_eq!(v["cpu_load_threads"], 1);
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).unwrap()));
    assert_eq!(decoder.read_info().unwrap().info().width, 1200);

    // no cameras on this machine: --device says which one gave no data, and why
    let out = Command::new(env!("CARGO_BIN_EXE_evsbox-hwtest"))
        .args(["trigger-timing", "--device", "--minutes", "0.01", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("no data from the event camera"), "{stderr}");
}
