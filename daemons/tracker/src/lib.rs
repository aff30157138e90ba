//! Tracker stage (a *task*): cross-modal RGB+event tracking of moving objects (paper §5.2).
//! The classical backend's pieces are here — detection on the event count image
//! (`detect.rs`) and Kalman/Hungarian multi-object tracking (`tracking.rs`); the daemon wiring,
//! the RGB confirmation and the ONNX backend come with the rest of issue #8.
//!
//! Owns: the `[tracker]` section. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod detect;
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
}

impl Validate for TrackerConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        Ok(())
    }
}
