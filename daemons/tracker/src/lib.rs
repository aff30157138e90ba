//! Tracker stage (a *task*): cross-modal RGB+event tracking of moving objects (paper §5.2).
//! The classical backend: detection on the event count image (`detect.rs`: density cells,
//! gap-tolerant grouping, valley splitting, pixel-tight boxes), confirmation on the RGB frame
//! against a running background (`rgb_confirm.rs`), Kalman/Hungarian multi-object tracking
//! (`tracking.rs`), one step per frame pair (`classical.rs`). The ONNX backend (`onnx.rs`)
//! follows confirmed tracks with a learned RGB+event tracker on top of it.
//!
//! Owns: the `[tracker]` section. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod classical;
pub mod detect;
pub mod onnx;
pub mod rgb_confirm;
pub mod scale;
pub mod tracking;

use evsbox_runtime::config::{ConfigError, Validate};
use serde::Deserialize;

/// Tracking backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrackerBackend {
    /// Event-density blobs + Kalman/Hungarian multi-object tracking (always available).
    Classical,
    /// An ONNX model through ONNX Runtime.
    Onnx,
}

/// `[tracker]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackerConfig {
    /// Backend.
    pub backend: TrackerBackend,
    /// See [`detect::DetectorConfig`].
    pub cell_fraction: f32,
    /// See [`detect::DetectorConfig`].
    pub min_cell_events: u32,
    /// See [`detect::DetectorConfig`].
    pub density_factor: f32,
    /// See [`detect::DetectorConfig`].
    pub min_cells: usize,
    /// See [`detect::DetectorConfig`].
    pub join_cells: usize,
    /// See [`detect::DetectorConfig`].
    pub valley_ratio: f32,
    /// See [`detect::DetectorConfig`].
    pub trim_fraction: f32,
    /// Height of a standing person, m: a blob much taller than one standing where its bottom
    /// is (on the floor of `[depth] floor_z_m`) gets cut above that person's head
    /// ([`scale`]); 0 turns it off. Needs the calibration (the box↔map registration).
    pub person_height_m: f64,
    /// Confirm event detections on the RGB frame.
    pub rgb_confirm: bool,
    /// See [`rgb_confirm::ConfirmSettings`].
    pub min_foreground: f32,
    /// Grow each detection to the RGB foreground it is part of (needs `rgb_confirm`; see
    /// [`rgb_confirm::ConfirmSettings`]).
    pub rgb_complete: bool,
    /// Measure each detection's colours in the RGB frame, by which a track that ended comes
    /// back under its id when its person reappears (needs `rgb_confirm`).
    pub rgb_appearance: bool,
    /// Calibration directory for the event-box → RGB-box mapping ("" = assume both cameras
    /// share their field of view).
    pub calibration_dir: String,
    /// ONNX tracker model (backend "onnx").
    pub model: String,
    /// Lowest score of the learned tracker whose box is taken.
    pub min_score: f32,
    /// See [`tracking::TrackingConfig`].
    pub min_iou: f32,
    /// See [`tracking::TrackingConfig`].
    pub confirm_hits: u32,
    /// See [`tracking::TrackingConfig`].
    pub max_missed: u32,
}

impl TrackerConfig {
    /// The detector part.
    pub fn detector(&self) -> detect::DetectorConfig {
        detect::DetectorConfig {
            cell_fraction: self.cell_fraction,
            min_cell_events: self.min_cell_events,
            density_factor: self.density_factor,
            min_cells: self.min_cells,
            join_cells: self.join_cells,
            valley_ratio: self.valley_ratio,
            trim_fraction: self.trim_fraction,
        }
    }

    /// The RGB check's settings.
    pub fn confirm(&self) -> rgb_confirm::ConfirmSettings {
        rgb_confirm::ConfirmSettings {
            min_foreground: self.min_foreground,
            complete_boxes: self.rgb_complete,
            appearance: self.rgb_appearance,
            ..Default::default()
        }
    }

    /// The multi-object tracking part.
    pub fn tracking(&self) -> tracking::TrackingConfig {
        tracking::TrackingConfig {
            min_iou: self.min_iou,
            confirm_hits: self.confirm_hits,
            max_missed: self.max_missed,
        }
    }
}

impl Validate for TrackerConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        use evsbox_runtime::config::invalid;
        if !(self.cell_fraction > 0.0 && self.cell_fraction <= 0.1) {
            return Err(invalid(
                "tracker.cell_fraction",
                self.cell_fraction,
                "within (0, 0.1]",
            ));
        }
        if !(self.density_factor >= 1.0 && self.density_factor.is_finite()) {
            return Err(invalid(
                "tracker.density_factor",
                self.density_factor,
                "≥ 1",
            ));
        }
        if self.min_cells == 0 {
            return Err(invalid("tracker.min_cells", self.min_cells, "≥ 1"));
        }
        if !(self.person_height_m == 0.0 || (0.5..=3.0).contains(&self.person_height_m)) {
            return Err(invalid(
                "tracker.person_height_m",
                self.person_height_m,
                "0 (off) or within [0.5, 3] m",
            ));
        }
        if !(0.0..=1.0).contains(&self.min_foreground) {
            return Err(invalid(
                "tracker.min_foreground",
                self.min_foreground,
                "within [0, 1]",
            ));
        }
        if !(0.0..=1.0).contains(&self.min_score) {
            return Err(invalid(
                "tracker.min_score",
                self.min_score,
                "within [0, 1]",
            ));
        }
        if !(self.min_iou > 0.0 && self.min_iou < 1.0) {
            return Err(invalid("tracker.min_iou", self.min_iou, "within (0, 1)"));
        }
        if self.confirm_hits == 0 || self.max_missed > 1000 {
            return Err(invalid(
                "tracker.confirm_hits",
                self.confirm_hits,
                "≥ 1, with max_missed ≤ 1000",
            ));
        }
        Ok(())
    }
}
