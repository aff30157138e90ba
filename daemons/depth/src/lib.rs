//! Depth stage (a *task*): depth of tracked objects and their world-frame features (paper
//! §5.3, equations 4–5). Frame pairs and Tracks in, DynamicFeatures out (`stage.rs`); the
//! depth per box from the geometric backend (`geometric.rs`: ground contact, event↔RGB plane
//! sweep, static-map foot line) or a recurrent ONNX network (`recurrent.rs`), which falls back
//! to the geometric one where it has no estimate.
//!
//! Owns: the `[depth]` section and building the stage from it. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod geometric;
pub mod recurrent;
pub mod stage;

use std::path::Path;
use std::path::PathBuf;

use evsbox_runtime::config::{invalid, ConfigError, Validate};
use evsbox_vision::calibration::{CalibrationError, CalibrationSet};
use nalgebra::Point3;
use serde::Deserialize;

/// Depth backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthBackend {
    /// Stereo triangulation, ground-plane contact and static-map overlap (always available).
    Geometric,
    /// A recurrent event+RGB network through ONNX Runtime.
    Onnx,
}

/// The box's observations kept for the lifelong map (a week at the default interval of ten
/// minutes; the oldest go first, and a refresh's retention limit deletes them after that).
pub const BOX_OBSERVATIONS_KEPT: usize = 7 * 144;

/// `[depth]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthConfig {
    /// Backend.
    pub backend: DepthBackend,
    /// Directory of the calibration files (`evsbox calibrate` writes them).
    pub calibration_dir: String,
    /// Static map file whose points give the surface people stand on (absent = none).
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub static_map: Option<PathBuf>,
    /// Floor height in the map frame, m.
    pub floor_z_m: f64,
    /// Uncertainty of a box's bottom edge, px.
    pub box_edge_sigma_px: f64,
    /// Run the event↔RGB plane sweep.
    pub stereo: bool,
    /// Features kept per tracked box.
    pub features_per_track: usize,
    /// Pixel uncertainty of a feature, px.
    pub feature_sigma_px: f64,
    /// ONNX depth network (backend "onnx").
    pub model: String,
    /// Frames further apart than this reset the network's state, ms.
    pub reset_gap_ms: u64,
    /// Lifelong map: where the box's own frames are kept as observations (their features at
    /// the calibrated pose; the optimizer's `observations_dir`); absent = none kept.
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub observations_dir: Option<PathBuf>,
    /// Seconds between two of the box's observations.
    pub box_observation_interval_s: f64,
}

impl Validate for DepthConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if !(self.box_edge_sigma_px > 0.0 && self.box_edge_sigma_px < 100.0) {
            return Err(invalid(
                "depth.box_edge_sigma_px",
                self.box_edge_sigma_px,
                "within (0, 100)",
            ));
        }
        if !(self.box_observation_interval_s >= 1.0 && self.box_observation_interval_s <= 86_400.0)
        {
            return Err(invalid(
                "depth.box_observation_interval_s",
                self.box_observation_interval_s,
                "within [1, 86400]",
            ));
        }
        if !(self.feature_sigma_px > 0.0 && self.feature_sigma_px < 100.0) {
            return Err(invalid(
                "depth.feature_sigma_px",
                self.feature_sigma_px,
                "within (0, 100)",
            ));
        }
        if !self.floor_z_m.is_finite() {
            return Err(invalid(
                "depth.floor_z_m",
                self.floor_z_m,
                "a finite height",
            ));
        }
        if self.features_per_track == 0 || self.features_per_track > 4096 {
            return Err(invalid(
                "depth.features_per_track",
                self.features_per_track,
                "1..=4096",
            ));
        }
        if !(1..=60_000).contains(&self.reset_gap_ms) {
            return Err(invalid(
                "depth.reset_gap_ms",
                self.reset_gap_ms,
                "1..=60000",
            ));
        }
        Ok(())
    }
}

impl DepthConfig {
    /// The geometric backend's settings.
    pub fn geometric(&self) -> geometric::GeometricSettings {
        geometric::GeometricSettings {
            floor_z_m: self.floor_z_m,
            box_edge_sigma_px: self.box_edge_sigma_px,
            stereo: self.stereo,
            ..Default::default()
        }
    }

    /// The stage's settings.
    pub fn stage(&self) -> stage::StageSettings {
        stage::StageSettings {
            features_per_track: self.features_per_track,
            feature_sigma_px: self.feature_sigma_px,
            ..Default::default()
        }
    }
}

/// Reads the calibration set in `dir`.
pub fn load_calibration(dir: &Path) -> Result<CalibrationSet, CalibrationError> {
    CalibrationSet::read_dir(dir)
}

/// Why the static map's points could not be read.
#[derive(Debug, thiserror::Error)]
#[error("depth.static_map {path}: {message}")]
pub struct StaticPointsError {
    /// File.
    pub path: String,
    /// Why.
    pub message: String,
}

/// The points of a static map file (world frame) and its descriptor kind.
pub fn load_static_points(
    path: &Path,
) -> Result<
    (
        Vec<Point3<f64>>,
        Option<evsbox_vision::features::DescriptorKind>,
    ),
    StaticPointsError,
> {
    let map =
        evsbox_static_map::format::MappedMap::open(path, false).map_err(|e| StaticPointsError {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
    let points = map
        .points()
        .iter()
        .map(|p| Point3::new(p.xyz[0], p.xyz[1], p.xyz[2]))
        .collect();
    Ok((points, map.descriptor_kind()))
}
