//! `evsbox calibrate sync-check [--device | --simulate] [--seconds S]`: a short check that the
//! RGB camera's VSync reaches the event camera's trigger input and that capture pairs every
//! frame with its edge, through the hardware-in-loop harness's own measurement and pairing
//! code (`evsbox-hwtest`), with a pass/fail verdict in words. Writes `sync_check.json`
//! (version, the measurement's report, the verdict) into the calibration directory.
//!
//! Owns: the verdict's presentation and the file. Never: the measurement (evsbox-hwtest).

use std::path::Path;

use anyhow::{bail, Context};
use serde::Serialize;

use evsbox_hwtest::report::{build, verdict, SyncLimits, SyncVerdict, TriggerTimingReport};
use evsbox_hwtest::simulation::{self, SimulationConfig};
use evsbox_vision::calibration::CALIBRATION_VERSION;

use super::write_atomic;

/// Where the measurement comes from.
#[derive(Debug, Clone)]
pub enum SyncSource {
    /// The box's cameras (`rgb`: "u3v" or a V4L2 node), at `fps`, with the frame-after-edge
    /// host latency expected for pairing.
    Device(evsbox_hwtest::args::DeviceArgs),
    /// The harness's simulated pair, with injected faults (a technician's rehearsal, tests).
    Simulated(SimulationConfig),
}

/// What `--json` prints and `sync_check.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct SyncCheckResult {
    /// File version.
    pub version: u32,
    /// "device" or "simulate".
    pub mode: String,
    /// The verdict.
    pub verdict: SyncVerdict,
    /// The measurement.
    pub report: TriggerTimingReport,
    /// Files written.
    pub written: Vec<String>,
}

/// Runs the check for `seconds` and writes `sync_check.json` into `out`.
pub fn sync_check(
    source: &SyncSource,
    seconds: f64,
    out: &Path,
) -> anyhow::Result<SyncCheckResult> {
    if !(2.0..=3600.0).contains(&seconds) {
        bail!(
            "--seconds must be within 2..=3600 (a check needs a few dozen frames), not {seconds}"
        );
    }
    let minutes = seconds / 60.0;
    let (measurement, mode) = match source {
        SyncSource::Device(rgb) => (
            evsbox_hwtest::device::run(minutes, rgb.camera(), rgb.fps, rgb.expected_latency_us)
                .context(
                    "measuring the box's cameras (is capture stopped? it holds the cameras)",
                )?,
            "device",
        ),
        SyncSource::Simulated(config) => (
            simulation::run(&SimulationConfig { minutes, ..*config }),
            "simulate",
        ),
    };
    let report = build(&measurement, mode, minutes, 0);
    let mut result = SyncCheckResult {
        version: CALIBRATION_VERSION,
        mode: mode.into(),
        verdict: verdict(&report, &SyncLimits::default()),
        report,
        written: Vec::new(),
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join("sync_check.json");
    write_atomic(&path, serde_json::to_string_pretty(&result)?.as_bytes())?;
    result.written.push(path.display().to_string());
    Ok(result)
}

/// The technician's summary.
pub fn render(result: &SyncCheckResult) -> String {
    let mut s = format!("{}\n", result.verdict.summary);
    for problem in &result.verdict.problems {
        s.push_str(&format!("  - {problem}\n"));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn simulated(config: SimulationConfig) -> SyncCheckResult {
        let dir = tempfile::tempdir().unwrap();
        sync_check(&SyncSource::Simulated(config), 20.0, dir.path()).unwrap()
    }

    #[test]
    fn a_clean_pair_passes_and_says_so() {
        let r = simulated(SimulationConfig::default());
        assert!(r.verdict.pass, "{r:?}");
        assert!(
            r.verdict
                .summary
                .starts_with("PASS: 600 of 600 frames paired"),
            "{}",
            r.verdict.summary
        );
        assert!(r.verdict.problems.is_empty());
    }

    #[test]
    fn lost_doubled_and_drifting_edges_fail_with_what_to_check() {
        let lost = simulated(SimulationConfig {
            drop_rate: 0.02,
            ..SimulationConfig::default()
        });
        assert!(!lost.verdict.pass);
        assert!(lost.verdict.summary.starts_with("FAIL"));
        assert!(
            lost.verdict.problems[0].contains("trigger edges lost mid-stream"),
            "{:?}",
            lost.verdict
        );
        let doubled = simulated(SimulationConfig {
            double_rate: 0.02,
            ..SimulationConfig::default()
        });
        assert!(!doubled.verdict.pass);
        assert!(
            doubled
                .verdict
                .problems
                .iter()
                .any(|p| p.contains("doubled trigger edges")),
            "{:?}",
            doubled.verdict
        );
        let drifting = simulated(SimulationConfig {
            drift_ppm: 500.0,
            ..SimulationConfig::default()
        });
        assert!(
            drifting
                .verdict
                .problems
                .iter()
                .any(|p| p.contains("drifts")),
            "{:?}",
            drifting.verdict
        );
    }

    #[test]
    fn too_short_a_check_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let e = sync_check(
            &SyncSource::Simulated(SimulationConfig::default()),
            0.5,
            dir.path(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("--seconds"), "{e}");
    }
}
