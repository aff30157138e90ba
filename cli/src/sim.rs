//! `evsbox sim`: turns command-line values into simulator options, shows progress, and
//! summarizes what was written.
//!
//! Owns: argument validation and the summary. Never: generation itself (evsbox-sim).

use std::path::PathBuf;

use evsbox_sim::dataset::{generate, parse_sessions, Quality, SimError, SimOptions, SimReport};
use evsbox_sim::venue::ScenePreset;

use crate::progress::Progress;

/// Validated options from the command-line values.
pub fn options(
    scene: &str,
    sessions: &str,
    out: PathBuf,
    seed: u64,
    quality: &str,
    duration_s: Option<f64>,
    force: bool,
) -> Result<SimOptions, SimError> {
    let scene = ScenePreset::parse(scene).ok_or_else(|| {
        SimError::BadOption(format!(
            "--scene {scene}: choose office, concourse or atrium"
        ))
    })?;
    let quality = Quality::parse(quality)
        .ok_or_else(|| SimError::BadOption(format!("--quality {quality}: choose fast or full")))?;
    Ok(SimOptions {
        scene,
        sessions: parse_sessions(sessions)?,
        out,
        seed,
        quality,
        duration_s,
        force,
    })
}

/// Generates the dataset with a progress line on stderr.
pub fn run(options: &SimOptions) -> Result<SimReport, SimError> {
    let mut progress = Progress::new(&format!("evsbox sim {}", options.scene.name()));
    let report = generate(options, &mut |stage, done, total| {
        progress.update_stage(stage, done, total)
    });
    progress.finish();
    report
}

/// Human summary.
pub fn summary_text(report: &SimReport, options: &SimOptions) -> String {
    let mut s = format!(
        "{} ({} quality, seed {}) written to {}\n  reference: {} posed images\n",
        options.scene.name(),
        options.quality.name(),
        options.seed,
        options.out.display(),
        report.reference_images
    );
    for ((name, cd, frames, queries), entry) in report.sessions.iter().zip(&report.manifest.sessions) {
        s.push_str(&format!(
            "  {name:<8} day {:>5.1} {:<5}: {cd} CD events, {frames} RGB frames with trigger pairs, {queries} phone queries\n",
            entry.day, entry.lighting
        ));
    }
    s
}

/// Machine-readable summary.
pub fn summary_json(report: &SimReport, options: &SimOptions) -> serde_json::Value {
    serde_json::json!({
        "out": options.out,
        "scene": options.scene.name(),
        "quality": options.quality.name(),
        "seed": options.seed,
        "reference_images": report.reference_images,
        "sessions": report.sessions.iter().zip(&report.manifest.sessions).map(|((name, cd, frames, queries), e)| serde_json::json!({
            "name": name, "day": e.day, "lighting": e.lighting,
            "cd_events": cd, "rgb_frames": frames, "queries": queries,
        })).collect::<Vec<_>>(),
    })
}
