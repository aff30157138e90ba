//! Depth stage (a *task*): depth of tracked objects and their world-frame features
//! (paper §5.3, eq. 4–5). This release wires the stage (FramePairs and Tracks in,
//! DynamicFeatures out) and publishes nothing: the backends come with issue #8.
//!
//! Owns: the `[depth]` section. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

use evsbox_runtime::config::{ConfigError, Validate};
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

/// `[depth]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthConfig {
    /// Backend.
    pub backend: DepthBackend,
}

impl Validate for DepthConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        Ok(())
    }
}
