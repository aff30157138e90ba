//! The dataset layout (docs/dataset.md): manifests, camera files and the pose tables, with
//! the writers the simulator uses and the one reader of each for every tool that consumes a
//! dataset (map build, evaluation, replay). `evsbox record` writes the same layout.
//!
//! Owns: file names, column names and their conventions. Never: generation.

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

pub use crate::pose::StoredPose;

/// `format` value of dataset.json.
pub const DATASET_FORMAT: &str = "evsbox-dataset";
/// Layout version; readers refuse newer ones.
pub const DATASET_VERSION: u32 = 1;

/// Top-level manifest, `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetManifest {
    /// Always [`DATASET_FORMAT`].
    pub format: String,
    /// Layout version.
    pub version: u32,
    /// Who wrote it (`evsbox-sim 0.1.0`, `evsbox record 0.1.0`, a converter).
    pub generator: String,
    /// Scene preset or venue name.
    pub scene: String,
    /// Seed of a synthetic dataset.
    pub seed: Option<u64>,
    /// `fast` or `full` for synthetic data.
    pub quality: Option<String>,
    /// Directory of the reference images, relative; absent when there are none.
    pub reference: Option<String>,
    /// Directory of the box calibration, relative.
    pub calibration: String,
    /// Sessions in time order.
    pub sessions: Vec<SessionEntry>,
}

/// A session as listed in dataset.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionEntry {
    /// Name (`week1`, `month3`, …).
    pub name: String,
    /// Directory, relative (`sessions/<name>`).
    pub dir: String,
    /// Days since the first session.
    pub day: f64,
    /// `day` or `night`.
    pub lighting: String,
}

/// Per-session manifest, `sessions/<name>/session.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionManifest {
    /// Name.
    pub name: String,
    /// Days since the first session.
    pub day: f64,
    /// `day` or `night`.
    pub lighting: String,
    /// Local date and time of the session start (ISO 8601, no zone).
    pub start_local: String,
    /// Length, µs of the box clock.
    pub duration_us: u64,
    /// Event file, relative (EVT 3.0 RAW).
    pub events: String,
    /// CD events in it.
    pub cd_events: u64,
    /// Background-activity rate of the event sensor, Hz per pixel (synthetic data).
    pub event_noise_rate_hz: Option<f64>,
    /// Trigger edge pairs in it (one per RGB frame).
    pub trigger_pairs: u64,
    /// RGB folder, relative (frames.csv + PNG).
    pub rgb: String,
    /// RGB frames.
    pub rgb_frames: u64,
    /// Exposure of every RGB frame, µs.
    pub rgb_exposure_us: u32,
    /// Analog gain of the RGB camera.
    pub rgb_gain: f32,
    /// Phone query table, relative.
    pub queries: String,
    /// Phone queries.
    pub query_count: u64,
    /// People walking.
    pub people: u64,
    /// Ground-truth object table, relative (empty for recordings).
    pub objects: Option<String>,
    /// Ground-truth changes since the first session, relative.
    pub changes: Option<String>,
    /// Extra phone users' folders, relative (`visitors/1`, …: camera.json, queries.csv,
    /// images/), as the main phone's `phone/` (issue #23); absent when there are none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub visitors: Vec<String>,
    /// The box's RGB frames nearest the queries at the sensor's resolution, relative
    /// (`rgb-sensor`: frames.csv + PNG named as in `rgb`); absent when not rendered.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rgb_sensor: Option<String>,
}

/// Camera of the phone or reference images in COLMAP's terms (`model` = OPENCV with params
/// fx, fy, cx, cy, k1, k2, p1, p2), as the gateway's requests carry it. Converting it to a
/// camera model is `evsbox_vision::colmap_camera`'s (`From<&PinholeCamera>` and back).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ColmapCamera {
    /// COLMAP model name.
    pub model: String,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Model parameters in COLMAP's order.
    pub params: Vec<f64>,
}

/// Header of the reference and query pose tables. `wfc_*`: world_from_camera (camera centre
/// = translation); `cfw_*`: camera_from_world (COLMAP images.txt convention); `prior_*`: a
/// VIO-like world_from_camera prior with drift, empty when there is none.
pub const POSES_HEADER: &str = "name,timestamp_us,\
wfc_qw,wfc_qx,wfc_qy,wfc_qz,wfc_tx,wfc_ty,wfc_tz,\
cfw_qw,cfw_qx,cfw_qy,cfw_qz,cfw_tx,cfw_ty,cfw_tz,\
prior_qw,prior_qx,prior_qy,prior_qz,prior_tx,prior_ty,prior_tz";

/// A posed image of a pose table.
#[derive(Debug, Clone, PartialEq)]
pub struct PosedImage {
    /// Image file, relative to the table's directory.
    pub name: String,
    /// Box-clock time, µs (None for reference images).
    pub timestamp_us: Option<u64>,
    /// Ground truth.
    pub world_from_camera: Isometry3<f64>,
    /// Prior, when given.
    pub prior: Option<Isometry3<f64>>,
}

fn pose_fields(pose: &Isometry3<f64>) -> String {
    let p = StoredPose::from_isometry(pose);
    let [w, x, y, z] = p.rotation_wxyz;
    let [tx, ty, tz] = p.translation;
    format!("{w:.12},{x:.12},{y:.12},{z:.12},{tx:.9},{ty:.9},{tz:.9}")
}

/// Why a dataset file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// A line does not parse.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// File.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A manifest is of another format or a newer version.
    #[error("{path}: {message}")]
    Unsupported {
        /// File.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// Writes a pose table.
pub fn write_poses(path: &Path, images: &[PosedImage]) -> std::io::Result<()> {
    let mut text = String::with_capacity(images.len() * 256);
    text.push_str(POSES_HEADER);
    text.push('\n');
    for image in images {
        let ts = image
            .timestamp_us
            .map(|t| t.to_string())
            .unwrap_or_default();
        let prior = image
            .prior
            .as_ref()
            .map(pose_fields)
            .unwrap_or_else(|| ",,,,,,".to_string());
        text.push_str(&format!(
            "{},{ts},{},{},{prior}\n",
            image.name,
            pose_fields(&image.world_from_camera),
            pose_fields(&image.world_from_camera.inverse()),
        ));
    }
    write_atomic(path, text.as_bytes())
}

/// Reads a pose table by its column names: `name` and either the `wfc_*` or the `cfw_*`
/// columns are required; `timestamp_us` and `prior_*` are optional.
pub fn read_poses(path: &Path) -> Result<Vec<PosedImage>, LayoutError> {
    let file = std::fs::File::open(path).map_err(|source| LayoutError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let parse_error = |line: u64, message: String| LayoutError::Parse {
        path: path.to_path_buf(),
        line: line as usize,
        message,
    };
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(std::io::BufReader::new(file));
    let header = reader
        .headers()
        .map_err(|e| parse_error(1, e.to_string()))?
        .clone();
    if header.is_empty() {
        return Err(parse_error(1, "empty file: expected a header line".into()));
    }
    let column = |name: &str| header.iter().position(|h| h == name);
    let name_col = column("name")
        .ok_or_else(|| parse_error(1, "no `name` column (see docs/dataset.md)".into()))?;
    let group = |prefix: &str| -> Option<[usize; 7]> {
        let mut cols = [0; 7];
        for (k, suffix) in ["qw", "qx", "qy", "qz", "tx", "ty", "tz"]
            .iter()
            .enumerate()
        {
            cols[k] = column(&format!("{prefix}_{suffix}"))?;
        }
        Some(cols)
    };
    let (wfc, cfw, prior) = (group("wfc"), group("cfw"), group("prior"));
    if wfc.is_none() && cfw.is_none() {
        return Err(parse_error(
            1,
            "needs the wfc_qw..wfc_tz or cfw_qw..cfw_tz columns".into(),
        ));
    }
    let ts_col = column("timestamp_us");
    let mut out = Vec::new();
    for record in reader.records() {
        // A row of another width is the csv reader's error, with its line.
        let fields = record.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line());
            parse_error(line, e.to_string())
        })?;
        let line_no = fields.position().map_or(0, |p| p.line());
        let pose_at = |cols: [usize; 7]| -> Result<Option<Isometry3<f64>>, LayoutError> {
            if cols.iter().all(|&c| fields[c].is_empty()) {
                return Ok(None);
            }
            let mut v = [0.0f64; 7];
            for (k, &c) in cols.iter().enumerate() {
                v[k] = fields[c].parse().map_err(|_| {
                    parse_error(
                        line_no,
                        format!("{}: `{}` is not a number", &header[c], &fields[c]),
                    )
                })?;
            }
            let norm = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]).sqrt();
            if (norm - 1.0).abs() > 1e-3 {
                return Err(parse_error(
                    line_no,
                    format!("quaternion norm {norm:.4}, expected 1"),
                ));
            }
            Ok(Some(
                StoredPose {
                    rotation_wxyz: [v[0], v[1], v[2], v[3]],
                    translation: [v[4], v[5], v[6]],
                }
                .to_isometry(),
            ))
        };
        let world_from_camera = match (wfc, cfw) {
            (Some(cols), _) => pose_at(cols)?,
            (None, Some(cols)) => pose_at(cols)?.map(|p| p.inverse()),
            (None, None) => None,
        }
        .ok_or_else(|| parse_error(line_no, "the pose columns are empty".into()))?;
        let timestamp_us =
            match ts_col.map(|c| &fields[c]) {
                None | Some("") => None,
                Some(s) => Some(s.parse().map_err(|_| {
                    parse_error(line_no, format!("timestamp `{s}` is not an integer"))
                })?),
            };
        out.push(PosedImage {
            name: fields[name_col].to_string(),
            timestamp_us,
            world_from_camera,
            prior: match prior {
                Some(cols) => pose_at(cols)?,
                None => None,
            },
        });
    }
    Ok(out)
}

/// A versioned JSON manifest (`dataset.json`, `recording.json`): one reader checks its
/// `format` and refuses a version newer than this evsbox reads.
pub trait Manifest: serde::de::DeserializeOwned {
    /// The `format` value it must carry.
    const FORMAT: &'static str;
    /// The newest version this evsbox reads.
    const VERSION: u32;
    /// Its `format` value.
    fn format(&self) -> &str;
    /// Its `version` value.
    fn version(&self) -> u32;
}

/// Reads and checks the manifest at `path`.
pub fn read_versioned<T: Manifest>(path: &Path) -> Result<T, LayoutError> {
    let text = std::fs::read_to_string(path).map_err(|source| LayoutError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let manifest: T = serde_json::from_str(&text).map_err(|e| LayoutError::Parse {
        path: path.to_path_buf(),
        line: e.line(),
        message: format!("not a {} manifest: {e}", T::FORMAT),
    })?;
    if manifest.format() != T::FORMAT {
        return Err(LayoutError::Unsupported {
            path: path.to_path_buf(),
            message: format!("format `{}`, expected `{}`", manifest.format(), T::FORMAT),
        });
    }
    if manifest.version() > T::VERSION {
        return Err(LayoutError::Unsupported {
            path: path.to_path_buf(),
            message: format!(
                "version {} is newer than this evsbox reads ({}): upgrade evsbox",
                manifest.version(),
                T::VERSION
            ),
        });
    }
    Ok(manifest)
}

impl Manifest for DatasetManifest {
    const FORMAT: &'static str = DATASET_FORMAT;
    const VERSION: u32 = DATASET_VERSION;
    fn format(&self) -> &str {
        &self.format
    }
    fn version(&self) -> u32 {
        self.version
    }
}

/// Reads and checks `dataset.json` in `dir`.
pub fn read_manifest(dir: &Path) -> Result<DatasetManifest, LayoutError> {
    read_versioned(&dir.join("dataset.json"))
}

/// Manifest file of a recording (`evsbox record`).
pub const RECORDING_MANIFEST: &str = "recording.json";
/// `format` value of a recording's manifest.
pub const RECORDING_FORMAT: &str = "evsbox-recording";
/// Recording manifest version written; readers refuse newer ones.
pub const RECORDING_VERSION: u32 = 1;

/// What a recording holds (`recording.json`).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct RecordingManifest {
    /// Always [`RECORDING_FORMAT`].
    pub format: String,
    /// [`RECORDING_VERSION`].
    pub version: u32,
    /// Event file, relative to the recording.
    pub events: String,
    /// RGB folder, relative to the recording ("" when no frame came).
    pub rgb: String,
    /// Sensor geometry of the events.
    pub width: u16,
    /// Sensor geometry of the events.
    pub height: u16,
    /// CD events recorded.
    pub cd_events: u64,
    /// Trigger edges recorded.
    pub triggers: u64,
    /// Event chunks recorded.
    pub chunks: u64,
    /// RGB frames recorded.
    pub rgb_frames: u64,
    /// Event chunks lost before they reached the recorder (sequence gaps).
    pub missed_chunks: u64,
    /// RGB frames lost before they reached the recorder (sequence gaps).
    pub missed_frames: u64,
    /// RGB frames dropped because the PNG writers fell behind, or that could not be written.
    pub dropped_frames: u64,
    /// RGB frames not recorded because their pixel format has no PNG form here.
    pub unsupported_frames: u64,
    /// Decode errors capture reported while this was recorded.
    pub decode_errors: u64,
    /// Event time of the first and last event, µs.
    pub first_t_us: u64,
    /// Event time of the last event, µs.
    pub last_t_us: u64,
    /// Wall-clock seconds recorded.
    pub duration_s: f64,
}

impl RecordingManifest {
    /// Everything that did not make it into the recording.
    pub fn lost(&self) -> u64 {
        self.missed_chunks + self.missed_frames + self.dropped_frames + self.unsupported_frames
    }
}

impl Manifest for RecordingManifest {
    const FORMAT: &'static str = RECORDING_FORMAT;
    const VERSION: u32 = RECORDING_VERSION;
    fn format(&self) -> &str {
        &self.format
    }
    fn version(&self) -> u32 {
        self.version
    }
}

/// Reads and checks a recording's `recording.json` in `dir`.
pub fn read_recording_manifest(dir: &Path) -> Result<RecordingManifest, LayoutError> {
    read_versioned(&dir.join(RECORDING_MANIFEST))
}

pub use crate::durable::write_atomic;

/// Writes `value` as pretty JSON, atomically.
pub fn write_json(path: &Path, value: &impl Serialize) -> std::io::Result<()> {
    let mut text = serde_json::to_string_pretty(value).map_err(std::io::Error::other)?;
    text.push('\n');
    write_atomic(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn pose_table_round_trips_both_conventions() {
        let dir = tempfile::tempdir().unwrap();
        let pose = Isometry3::new(Vector3::new(1.0, 2.0, 1.5), Vector3::new(0.1, -0.7, 0.3));
        let images = vec![
            PosedImage {
                name: "a.png".into(),
                timestamp_us: Some(12),
                world_from_camera: pose,
                prior: Some(pose * Isometry3::translation(0.1, 0.0, 0.0)),
            },
            PosedImage {
                name: "b.png".into(),
                timestamp_us: None,
                world_from_camera: pose.inverse(),
                prior: None,
            },
        ];
        let path = dir.path().join("poses.csv");
        write_poses(&path, &images).unwrap();
        let back = read_poses(&path).unwrap();
        assert_eq!(back.len(), 2);
        for (a, b) in images.iter().zip(&back) {
            assert_eq!((&a.name, a.timestamp_us), (&b.name, b.timestamp_us));
            assert!(
                (a.world_from_camera.to_matrix() - b.world_from_camera.to_matrix()).norm() < 1e-8
            );
            assert_eq!(a.prior.is_some(), b.prior.is_some());
        }
        // A table with camera_from_world only (COLMAP's convention) gives the same poses.
        let text = std::fs::read_to_string(&path).unwrap();
        let cfw_only: String = text
            .lines()
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                let mut keep = vec![f[0]];
                keep.extend(&f[9..16]);
                keep.join(",") + "\n"
            })
            .collect();
        std::fs::write(&path, cfw_only).unwrap();
        let back = read_poses(&path).unwrap();
        assert!((back[0].world_from_camera.to_matrix() - pose.to_matrix()).norm() < 1e-8);
    }

    #[test]
    fn bad_tables_say_where() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.csv");
        std::fs::write(
            &path,
            "name,wfc_qw,wfc_qx,wfc_qy,wfc_qz,wfc_tx,wfc_ty,wfc_tz\na,2,0,0,0,1,2,3\n",
        )
        .unwrap();
        let e = read_poses(&path).unwrap_err().to_string();
        assert!(e.contains(":2:") && e.contains("quaternion norm"), "{e}");
        std::fs::write(&path, "image,x\n").unwrap();
        assert!(read_poses(&path)
            .unwrap_err()
            .to_string()
            .contains("`name`"));
    }
}
