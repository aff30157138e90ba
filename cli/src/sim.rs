//! `evsbox sim`: turns command-line values into simulator options, shows progress, and
//! summarizes what was written.
//!
//! Owns: argument validation and the summary. Never: generation itself (evsbox-sim).

use std::path::PathBuf;

use evsbox_sim::dataset::{generate, parse_sessions, Quality, SimError, SimOptions, SimReport};
use evsbox_sim::venue::ScenePreset;

use crate::progress::Progress;

/// Arguments of `evsbox sim`.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// office (small, objects moved), concourse (large, crowds, featureless walls) or atrium
    /// (large, repetitive textures, big changes over months).
    #[arg(long, default_value = "office")]
    pub scene: String,
    /// Sessions in order: week<N>, month<N> or day<N>, optionally :day or :night (even N
    /// defaults to night). The first provides the reference images.
    #[arg(long, default_value = "week1,week2,week3,week4,month2,month3,month4")]
    pub sessions: String,
    /// Output directory (assembled beside it and renamed into place when complete).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed; the same seed gives the same dataset, byte for byte.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// fast (quarter resolution, 3 s sessions: for CI) or full (sensor resolution, 30 s).
    #[arg(long, default_value = "fast")]
    pub quality: String,
    /// Session length in seconds (overrides the quality's).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Number of reference images (overrides the quality's).
    #[arg(long)]
    pub reference_images: Option<usize>,
    /// Replace an existing dataset at --out.
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Render the phone's holder as one of the people the box sees, walking the phone's path
    /// (issue #22; `evsbox eval --motion` associates queries with their holder's track).
    #[arg(long)]
    pub holder: bool,
    /// Extra phone users per session, each with a walk and queries of its own in
    /// sessions/<name>/visitors/<k>/ (issue #23: `evsbox eval --lifelong` refreshes the living
    /// map from their localized queries too; they are not scored, nor seen by the box).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=8))]
    pub visitors: u32,
    /// Also render the box's RGB frame nearest each query at the sensor's 2048×1536, in
    /// sessions/<name>/rgb-sensor/ (issue #21: the crops that view normalization warps into
    /// the phone come from these; the tracker keeps the cheap frames).
    #[arg(long)]
    pub sensor_frames: bool,
    /// Boxes in the venue (issue #25), one dataset each in --out/box<k>/: the same venue,
    /// people and phones, each box in its own corner with its own calibration and
    /// registration. Each replays in its own EVSBOX_DOMAIN, the bridges joining them.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=4))]
    pub boxes: u32,
}

/// Validated options from the command-line values: one dataset per box (`--boxes`).
pub fn options(args: &SimArgs) -> Result<Vec<SimOptions>, SimError> {
    let scene = ScenePreset::parse(&args.scene).ok_or_else(|| {
        SimError::BadOption(format!(
            "--scene {}: choose office, concourse or atrium",
            args.scene
        ))
    })?;
    let quality = Quality::parse(&args.quality).ok_or_else(|| {
        SimError::BadOption(format!("--quality {}: choose fast or full", args.quality))
    })?;
    let one = SimOptions {
        scene,
        sessions: parse_sessions(&args.sessions)?,
        out: args.out.clone(),
        seed: args.seed,
        quality,
        duration_s: args.duration,
        reference_images: args.reference_images,
        force: args.force,
        holder: args.holder,
        visitors: args.visitors as usize,
        sensor_frames: args.sensor_frames,
        box_index: 0,
    };
    if args.boxes == 1 {
        return Ok(vec![one]);
    }
    Ok((0..args.boxes as usize)
        .map(|k| SimOptions {
            out: args.out.join(format!("box{}", k + 1)),
            box_index: k,
            ..one.clone()
        })
        .collect())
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
    for ((name, cd, frames, queries), entry) in
        report.sessions.iter().zip(&report.manifest.sessions)
    {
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
