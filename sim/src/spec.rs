//! What a dataset is asked to hold: the sessions (name, day, lighting, start time), the
//! quality levels and their settings, and why generating one can fail.
//!
//! Owns: those types and their parsing. Never: generation (`dataset.rs` orders it,
//! `session.rs` renders a session; both use these types, neither the other's).

use std::path::PathBuf;

use crate::lighting::LightingKind;
use crate::rig::Resolution;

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
                holder: false,
                visitors: 0,
                sensor_frames: false,
            },
            Self::Full => QualitySettings {
                resolution: Resolution::Full,
                duration_s: 30.0,
                phone_rate_hz: 1.0,
                reference_images: 200,
                rgb_blur_samples: 4,
                phone_supersample: 2,
                holder: false,
                visitors: 0,
                sensor_frames: false,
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
    /// The phone's holder walks among the people the box sees (off: nobody holds the phone,
    /// as in every figure measured before issue #22).
    pub holder: bool,
    /// Extra phone users per session, each walking a path of its own and sending its own
    /// queries (issue #23: a busy venue's other visitors, whose localized queries refresh a
    /// lifelong map). They are not rendered among the people the box sees.
    pub visitors: usize,
    /// The box's RGB frame nearest each query time is rendered a second time at the RGB
    /// sensor's own 2048×1536 into `rgb-sensor/` (issue #21 item 4): the box's crops of people
    /// at the resolution a real box has, at a cost in proportion to the queries rather than to
    /// the session's length.
    pub sensor_frames: bool,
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
