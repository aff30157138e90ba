//! `evsbox sim`: options, session names, quality levels, and the dataset writer that puts the
//! calibration, the reference images and every session into the layout of docs/dataset.md.
//! The dataset is assembled in a sibling `.partial` directory and renamed into place at the
//! end, so an interrupted run never leaves a dataset that looks complete.
//!
//! Owns: the order of generation and the manifests. Never: rendering details.

use std::path::{Path, PathBuf};

use crate::layout::{
    write_json, DatasetManifest, ExtrinsicsFile, IntrinsicsFile, SessionEntry, StoredPose,
    DATASET_FORMAT, DATASET_VERSION,
};
use crate::lighting::LightingKind;
use crate::rig::{BoxRig, Resolution};
use crate::session::{write_reference, write_session, SessionInputs};
use crate::venue::{ScenePreset, Venue};

/// Why a dataset could not be generated.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A session name is not `week<N>`, `month<N>` or `day<N>` (optionally `:day`/`:night`).
    #[error("session `{0}`: expected week<N>, month<N> or day<N>, optionally with :day or :night (e.g. week2, month3:night)")]
    BadSession(String),
    /// Two sessions have the same name.
    #[error("session `{0}` is listed twice")]
    DuplicateSession(String),
    /// No sessions.
    #[error("no sessions given: pass --sessions week1,week2,…")]
    NoSessions,
    /// The output exists.
    #[error("{0} exists and is not empty: choose another --out or pass --force to replace it")]
    OutputExists(PathBuf),
    /// A bad option value.
    #[error("{0}")]
    BadOption(String),
    /// A file could not be written.
    #[error("cannot write {path}: {message}")]
    Write {
        /// File.
        path: PathBuf,
        /// Cause.
        message: String,
    },
    /// A broken invariant inside the simulator (a bug).
    #[error("internal error: {0}")]
    Internal(String),
}

/// `--quality`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quality {
    /// Quarter resolution, short sessions: a small scene in seconds, for CI.
    Fast,
    /// Sensor resolution, minute-long sessions, motion blur.
    Full,
}

impl Quality {
    /// Parses `fast` / `full`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "fast" => Some(Self::Fast),
            "full" => Some(Self::Full),
            _ => None,
        }
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Fast => "fast",
            Self::Full => "full",
        }
    }

    /// Its settings.
    pub fn settings(self) -> QualitySettings {
        match self {
            Self::Fast => QualitySettings {
                resolution: Resolution::Quarter,
                duration_s: 3.0,
                phone_rate_hz: 2.0,
                reference_images: 36,
                rgb_blur_samples: 1,
                phone_supersample: 2,
            },
            Self::Full => QualitySettings {
                resolution: Resolution::Full,
                duration_s: 30.0,
                phone_rate_hz: 1.0,
                reference_images: 200,
                rgb_blur_samples: 4,
                phone_supersample: 2,
            },
        }
    }
}

/// What a quality level sets.
#[derive(Debug, Clone, PartialEq)]
pub struct QualitySettings {
    /// Camera resolutions.
    pub resolution: Resolution,
    /// Session length, s.
    pub duration_s: f64,
    /// Phone query rate, Hz.
    pub phone_rate_hz: f64,
    /// Reference images for the static map.
    pub reference_images: usize,
    /// Time samples per RGB exposure (motion blur).
    pub rgb_blur_samples: usize,
    /// Samples per pixel along each axis of phone and reference images (anti-aliasing).
    pub phone_supersample: usize,
}

/// One session to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    /// Name as given (without the lighting suffix).
    pub name: String,
    /// Days since the first session.
    pub day: f64,
    /// Light.
    pub lighting: LightingKind,
}

impl SessionSpec {
    /// Parses `week<N>` (day 7·(N−1)), `month<N>` (day 30·(N−1)) or `day<N>`, with an optional
    /// `:day` / `:night`. Without a suffix, sessions with an even N are at night, so the default
    /// list (week1…month4) alternates.
    pub fn parse(text: &str) -> Result<Self, SimError> {
        let bad = || SimError::BadSession(text.to_string());
        let (name, light) = match text.split_once(':') {
            Some((n, l)) => (n, Some(l)),
            None => (text, None),
        };
        let (unit, number) = ["week", "month", "day"]
            .iter()
            .find_map(|u| name.strip_prefix(u).map(|rest| (*u, rest)))
            .ok_or_else(bad)?;
        let n: u32 = number.parse().map_err(|_| bad())?;
        let day = match unit {
            "week" if n >= 1 => 7.0 * (n - 1) as f64,
            "month" if n >= 1 => 30.0 * (n - 1) as f64,
            "day" => n as f64,
            _ => return Err(bad()),
        };
        let lighting = match light {
            Some("day") => LightingKind::Day,
            Some("night") => LightingKind::Night,
            Some(_) => return Err(bad()),
            None if n.is_multiple_of(2) => LightingKind::Night,
            None => LightingKind::Day,
        };
        Ok(Self {
            name: name.to_string(),
            day,
            lighting,
        })
    }

    /// `day` or `night`.
    pub fn lighting_name(&self) -> &'static str {
        match self.lighting {
            LightingKind::Day => "day",
            LightingKind::Night => "night",
        }
    }

    /// Local start time: the reference Monday 2026-01-05 plus `day`, at 14:00 by day and 22:00
    /// at night.
    pub fn start_local(&self) -> String {
        let days = self.day.floor() as i64;
        let (y, m, d) = civil_from_days(days_from_civil(2026, 1, 5) + days);
        let hour = match self.lighting {
            LightingKind::Day => 14,
            LightingKind::Night => 22,
        };
        format!("{y:04}-{m:02}-{d:02}T{hour:02}:00:00")
    }
}

// Howard Hinnant's civil-date algorithms (days since 1970-01-01).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

fn civil_from_days(z: i64) -> (i64, i64, i64) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    (if m <= 2 { y + 1 } else { y }, m, d)
}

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
    let mut settings = options.quality.settings();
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
            std::fs::rename(&partial, out).map_err(|e| write_error(out, e))?;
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
    let venue = Venue::new(options.scene, options.seed);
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
