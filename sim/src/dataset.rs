//! `evsbox sim`: options, session names, quality levels, and the dataset writer that puts the
//! calibration, the reference images and every session into the layout of docs/dataset.md.
//! The dataset is assembled in a sibling `.partial` directory and renamed into place at the
//! end, so an interrupted run never leaves a dataset that looks complete.
//!
//! Owns: the order of generation and the manifests. Never: rendering details.

use std::path::{Path, PathBuf};

use crate::rig::BoxRig;
use crate::session::{write_reference, write_session, SessionInputs};
pub use crate::spec::{Quality, QualitySettings, SessionSpec, SimError};
use crate::venue::{ScenePreset, Venue};
use evsbox_dataset::layout::{
    write_json, DatasetManifest, SessionEntry, StoredPose, DATASET_FORMAT, DATASET_VERSION,
};
use evsbox_vision::calibration::{ExtrinsicsFile, IntrinsicsFile};

/// Options of `evsbox sim`.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// Venue.
    pub scene: ScenePreset,
    /// Sessions in order; the first one provides the reference images.
    pub sessions: Vec<SessionSpec>,
    /// Output directory.
    pub out: PathBuf,
    /// Seed.
    pub seed: u64,
    /// Quality.
    pub quality: Quality,
    /// Session length override, s.
    pub duration_s: Option<f64>,
    /// Number of reference images override.
    pub reference_images: Option<usize>,
    /// Replace an existing output.
    pub force: bool,
    /// Render the phone's holder as one of the people the box sees (issue #22).
    pub holder: bool,
    /// Extra phone users per session (issue #23).
    pub visitors: usize,
    /// Render the box's RGB frame nearest each query at the sensor's resolution too.
    pub sensor_frames: bool,
    /// Which of the venue's box mounts this dataset's box hangs at
    /// ([`crate::venue::Venue::box_mount`]; 0 = the venue's own; issue #25).
    pub box_index: usize,
}

impl SimOptions {
    /// `sessions` of `scene` into `out` for `seed`, at fast quality with every other option as
    /// `evsbox sim` leaves it: the sessions' own lengths and reference images, no holder, no
    /// visitors, the venue's own box mount, an existing output kept. Set the rest by field.
    pub fn new(scene: ScenePreset, sessions: Vec<SessionSpec>, out: PathBuf, seed: u64) -> Self {
        Self {
            scene,
            sessions,
            out,
            seed,
            quality: Quality::Fast,
            duration_s: None,
            reference_images: None,
            force: false,
            holder: false,
            visitors: 0,
            sensor_frames: false,
            box_index: 0,
        }
    }
}

/// Parses a comma-separated session list.
pub fn parse_sessions(list: &str) -> Result<Vec<SessionSpec>, SimError> {
    let mut out: Vec<SessionSpec> = Vec::new();
    for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let spec = SessionSpec::parse(item)?;
        if out.iter().any(|s| s.name == spec.name) {
            return Err(SimError::DuplicateSession(spec.name));
        }
        out.push(spec);
    }
    if out.is_empty() {
        return Err(SimError::NoSessions);
    }
    Ok(out)
}

/// What was generated.
#[derive(Debug, Clone)]
pub struct SimReport {
    /// The manifest written.
    pub manifest: DatasetManifest,
    /// Reference images.
    pub reference_images: usize,
    /// Per session: CD events, RGB frames, phone queries.
    pub sessions: Vec<(String, u64, u64, u64)>,
}

fn write_error(path: &Path, e: impl std::fmt::Display) -> SimError {
    SimError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Generates the dataset; `progress(stage, done, total)` is called as work advances.
pub fn generate(
    options: &SimOptions,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<SimReport, SimError> {
    if options.sessions.is_empty() {
        return Err(SimError::NoSessions);
    }
    if options.box_index >= crate::venue::MAX_BOXES {
        return Err(SimError::BadOption(format!(
            "box {}: a venue has {} box mounts",
            options.box_index + 1,
            crate::venue::MAX_BOXES
        )));
    }
    let mut settings = options.quality.settings();
    settings.holder = options.holder;
    settings.visitors = options.visitors;
    settings.sensor_frames = options.sensor_frames;
    if let Some(d) = options.duration_s {
        if !(0.2..=3600.0).contains(&d) {
            return Err(SimError::BadOption(format!(
                "--duration {d}: give 0.2 to 3600 seconds"
            )));
        }
        settings.duration_s = d;
    }
    if let Some(n) = options.reference_images {
        if !(1..=100_000).contains(&n) {
            return Err(SimError::BadOption(format!(
                "--reference-images {n}: give 1 to 100000"
            )));
        }
        settings.reference_images = n;
    }
    let out = &options.out;
    let non_empty = std::fs::read_dir(out)
        .map(|mut d| d.next().is_some())
        .unwrap_or(false);
    if non_empty && !options.force {
        return Err(SimError::OutputExists(out.clone()));
    }
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| write_error(parent, e))?;
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let partial = parent.join(format!(".{name}.partial-{}", std::process::id()));
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| write_error(&partial, e))?;
    }
    let result = generate_into(options, &settings, &partial, progress);
    match result {
        Ok(report) => {
            if out.exists() {
                std::fs::remove_dir_all(out).map_err(|e| write_error(out, e))?;
            }
            evsbox_dataset::durable::commit_rename(&partial, out)
                .map_err(|e| write_error(out, e))?;
            Ok(report)
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&partial);
            Err(e)
        }
    }
}

fn generate_into(
    options: &SimOptions,
    settings: &QualitySettings,
    dir: &Path,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<SimReport, SimError> {
    let mut venue = Venue::new(options.scene, options.seed);
    venue.mount = venue.box_mount(options.box_index);
    let rig = BoxRig::new(&venue.mount, settings.resolution);
    let calibration = dir.join("calibration");
    std::fs::create_dir_all(&calibration).map_err(|e| write_error(&calibration, e))?;
    let source = format!("evsbox-sim {} ground truth", env!("CARGO_PKG_VERSION"));
    for (file, camera) in [
        ("event_intrinsics.json", rig.event_camera),
        ("rgb_intrinsics.json", rig.rgb_camera),
    ] {
        let path = calibration.join(file);
        write_json(
            &path,
            &IntrinsicsFile {
                version: 1,
                camera,
                rms_px: 0.0,
                source: source.clone(),
            },
        )
        .map_err(|e| write_error(&path, e))?;
    }
    let path = calibration.join("extrinsics.json");
    write_json(
        &path,
        &ExtrinsicsFile {
            version: 1,
            event_from_rgb: StoredPose::from_isometry(&rig.event_from_rgb),
            world_from_event: StoredPose::from_isometry(&rig.world_from_event),
            world_from_rgb: StoredPose::from_isometry(&rig.world_from_rgb()),
            rms_px: 0.0,
            registration_rms_px: 0.0,
            registration_sigma_m: 0.0,
            source: source.clone(),
        },
    )
    .map_err(|e| write_error(&path, e))?;
    let path = dir.join("venue.json");
    write_json(
        &path,
        &serde_json::json!({
            "preset": venue.preset.name(),
            "size_m": venue.size,
            "poster": venue.poster,
            "structure": venue.structure,
            "furniture": venue.furniture,
            "changes": venue.changes,
        }),
    )
    .map_err(|e| write_error(&path, e))?;

    let reference_images = write_reference(
        &venue,
        settings,
        options.seed,
        &dir.join("reference"),
        progress,
    )?;
    let mut entries = Vec::new();
    let mut sessions = Vec::new();
    for spec in &options.sessions {
        let rel = format!("sessions/{}", spec.name);
        let session_dir = dir.join(&rel);
        std::fs::create_dir_all(&session_dir).map_err(|e| write_error(&session_dir, e))?;
        let manifest = write_session(
            &SessionInputs {
                venue: &venue,
                rig: &rig,
                spec,
                settings,
                seed: options.seed,
            },
            &session_dir,
            progress,
        )?;
        let path = session_dir.join("session.json");
        write_json(&path, &manifest).map_err(|e| write_error(&path, e))?;
        sessions.push((
            spec.name.clone(),
            manifest.cd_events,
            manifest.rgb_frames,
            manifest.query_count,
        ));
        entries.push(SessionEntry {
            name: spec.name.clone(),
            dir: rel,
            day: spec.day,
            lighting: spec.lighting_name().into(),
        });
    }
    let manifest = DatasetManifest {
        format: DATASET_FORMAT.into(),
        version: DATASET_VERSION,
        generator: format!("evsbox-sim {}", env!("CARGO_PKG_VERSION")),
        scene: venue.preset.name().into(),
        seed: Some(options.seed),
        quality: Some(options.quality.name().into()),
        reference: Some("reference".into()),
        calibration: "calibration".into(),
        sessions: entries,
    };
    let path = dir.join("dataset.json");
    write_json(&path, &manifest).map_err(|e| write_error(&path, e))?;
    Ok(SimReport {
        manifest,
        reference_images,
        sessions,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lighting::LightingKind;

    #[test]
    fn session_names_map_to_days_and_light() {
        let s = parse_sessions("week1,week2,month3:night,day10:day").unwrap();
        let got: Vec<(f64, LightingKind)> = s.iter().map(|s| (s.day, s.lighting)).collect();
        assert_eq!(
            got,
            vec![
                (0.0, LightingKind::Day),
                (7.0, LightingKind::Night),
                (60.0, LightingKind::Night),
                (10.0, LightingKind::Day)
            ]
        );
        for bad in ["week0", "year1", "week2:dusk", "weekx"] {
            assert!(
                matches!(parse_sessions(bad), Err(SimError::BadSession(_))),
                "{bad}"
            );
        }
        assert!(matches!(
            parse_sessions("week1,week1"),
            Err(SimError::DuplicateSession(_))
        ));
        assert!(matches!(parse_sessions(" , "), Err(SimError::NoSessions)));
    }

    #[test]
    fn start_dates_follow_the_calendar() {
        let s = SessionSpec::parse("month3").unwrap();
        assert_eq!(s.start_local(), "2026-03-06T14:00:00");
        let s = SessionSpec::parse("week2").unwrap();
        assert_eq!(s.start_local(), "2026-01-12T22:00:00");
    }
}
