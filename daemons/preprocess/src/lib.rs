//! Preprocess stage (a *task*): for each paired RGB frame, the events of its exposure become
//! the 1280×720 event image (signed and unsigned counts), blurred as paper §4.3 prescribes,
//! and go out with the (resized) RGB frame as one FramePair.
//!
//! Owns: the `[preprocess]` section, input accounting, event history, event image, payload
//! layout. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod event_image;
pub mod event_window;
pub mod frame_pair;
pub mod step;

use evsbox_runtime::config::{invalid, ConfigError, Validate};
use evsbox_schemas::capture_to_preprocess::{
    EventChunkHeader, EventKind, PackedEvent, TriggerEdge,
};
use serde::Deserialize;
use std::path::PathBuf;

/// Which events belong to a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WindowMode {
    /// The exposure interval.
    Exposure,
    /// `window_us` from the exposure start.
    Fixed,
    /// The `window_us` before the exposure ends: with window_us = the frame period every event
    /// belongs to exactly one frame, and none arrives later than the frame's own.
    Trailing,
}

impl WindowMode {
    /// The event-clock window `[begin, end)` of a frame whose exposure starts at
    /// `exposure_start_us` and lasts `exposure_us`.
    pub fn window(self, exposure_start_us: u64, exposure_us: u64, window_us: u64) -> (u64, u64) {
        match self {
            WindowMode::Exposure => (exposure_start_us, exposure_start_us + exposure_us.max(1)),
            WindowMode::Fixed => (exposure_start_us, exposure_start_us + window_us),
            WindowMode::Trailing => {
                let end = exposure_start_us + exposure_us.max(1);
                (end.saturating_sub(window_us), end)
            }
        }
    }
}

/// `[preprocess]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessConfig {
    /// Gaussian blur kernel: 0, 3, 5, 7 or 9.
    pub blur_kernel: u32,
    /// Window mode.
    pub window: WindowMode,
    /// Fixed window length, µs.
    pub window_us: u64,
    /// Wait bound for late events, ms.
    pub wait_bound_ms: u64,
    /// RGB plane width for the tracker (0 = keep).
    pub resize_width: u32,
    /// RGB plane height for the tracker (0 = keep).
    pub resize_height: u32,
    /// Event history, ms.
    pub history_ms: u64,
    /// Event camera intrinsics JSON (absent = no undistortion).
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub calibration_file: Option<PathBuf>,
}

impl Default for PreprocessConfig {
    /// The shipped defaults of `config/evsbox.toml`.
    fn default() -> Self {
        Self {
            blur_kernel: 5,
            window: WindowMode::Trailing,
            window_us: 33_333,
            wait_bound_ms: 50,
            resize_width: 0,
            resize_height: 0,
            history_ms: 500,
            calibration_file: None,
        }
    }
}

/// Why the calibration could not be used.
#[derive(Debug, thiserror::Error)]
#[error("preprocess.calibration_file {path}: {message}")]
pub struct CalibrationError {
    /// file
    pub path: String,
    /// what is wrong
    pub message: String,
}

/// Loads the event camera model for undistortion.
pub fn load_event_camera(
    path: &std::path::Path,
) -> Result<evsbox_vision::camera::PinholeCamera, CalibrationError> {
    let err = |message: String| CalibrationError {
        path: path.display().to_string(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let k: evsbox_vision::camera::PinholeCamera =
        serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
    if k.width == 0
        || k.height == 0
        || !(k.fx > 0.0 && k.fy > 0.0)
        || k.distortion.iter().any(|d| !d.is_finite())
    {
        return Err(err(
            "size must be non-zero, focal lengths positive, distortion finite".into(),
        ));
    }
    Ok(k)
}

impl Validate for PreprocessConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if (self.resize_width == 0) != (self.resize_height == 0)
            || self.resize_width > 4096
            || self.resize_height > 4096
        {
            return Err(invalid(
                "preprocess.resize_width/resize_height",
                format!("{}x{}", self.resize_width, self.resize_height),
                "both 0 (keep) or both 1..=4096",
            ));
        }
        if !(1..=10_000).contains(&self.wait_bound_ms) || !(10..=60_000).contains(&self.history_ms)
        {
            return Err(invalid(
                "preprocess.wait_bound_ms/history_ms",
                format!("{}/{}", self.wait_bound_ms, self.history_ms),
                "wait 1..=10000 ms, history 10..=60000 ms",
            ));
        }
        if ![0, 3, 5, 7, 9].contains(&self.blur_kernel) {
            return Err(invalid(
                "preprocess.blur_kernel",
                self.blur_kernel,
                "must be 0 (none), 3, 5, 7 or 9",
            ));
        }
        Ok(())
    }
}

/// What arrived from capture.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct InputStats {
    /// Chunks received.
    pub chunks: u64,
    /// CD events received.
    pub cd_events: u64,
    /// Rising trigger edges (frame starts).
    pub rising_edges: u64,
    /// Falling trigger edges.
    pub falling_edges: u64,
    /// Chunks whose header counts disagree with their payload.
    pub inconsistent_chunks: u64,
    /// Last event time seen, µs.
    pub last_t_us: u64,
}

impl InputStats {
    /// Accounts for one chunk, checking the header against the payload.
    pub fn observe_chunk(&mut self, header: &EventChunkHeader, events: &[PackedEvent]) {
        self.chunks += 1;
        let mut cd = 0u64;
        let mut triggers = 0u64;
        for e in events {
            match e.kind() {
                EventKind::Cd => cd += 1,
                EventKind::ExtTrigger => {
                    triggers += 1;
                    match e.edge() {
                        TriggerEdge::Rising => self.rising_edges += 1,
                        TriggerEdge::Falling => self.falling_edges += 1,
                    }
                }
            }
        }
        self.cd_events += cd;
        if cd != header.cd_count as u64 || triggers != header.trigger_count as u64 {
            self.inconsistent_chunks += 1;
        }
        if let Some(last) = events.last() {
            self.last_t_us = header.base_t_us + last.dt_us as u64;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::capture_to_preprocess::Polarity;

    #[test]
    fn counts_and_checks_chunks() {
        let mut stats = InputStats::default();
        let mut header = EventChunkHeader::zeroed();
        header.base_t_us = 1000;
        header.cd_count = 2;
        header.trigger_count = 1;
        let events = [
            PackedEvent::cd(1, 5, 5, Polarity::On),
            PackedEvent::trigger(2, 0, TriggerEdge::Rising),
            PackedEvent::cd(3, 6, 5, Polarity::Off),
        ];
        stats.observe_chunk(&header, &events);
        assert_eq!(
            (
                stats.cd_events,
                stats.rising_edges,
                stats.inconsistent_chunks
            ),
            (2, 1, 0)
        );
        assert_eq!(stats.last_t_us, 1003);
        header.cd_count = 3;
        stats.observe_chunk(&header, &events);
        assert_eq!(stats.inconsistent_chunks, 1);
    }

    #[test]
    fn blur_kernel_and_sizes_are_checked() {
        let config: PreprocessConfig = evsbox_runtime::config::EvsboxConfig::defaults()
            .unwrap()
            .section("preprocess")
            .unwrap();
        assert!(config.validate().is_ok());
        assert!(PreprocessConfig {
            blur_kernel: 4,
            ..config.clone()
        }
        .validate()
        .is_err());
        assert!(PreprocessConfig {
            resize_width: 640,
            ..config.clone()
        }
        .validate()
        .is_err());
        assert!(PreprocessConfig {
            resize_width: 640,
            resize_height: 360,
            ..config
        }
        .validate()
        .is_ok());
    }

    #[test]
    fn calibration_file_is_read_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("k.json");
        std::fs::write(&good, r#"{"width":1280,"height":720,"fx":900,"fy":900,"cx":640,"cy":360,"dist":[-0.1,0.01,0,0,0]}"#).unwrap();
        let camera = load_event_camera(&good).unwrap();
        assert_eq!((camera.width, camera.distortion[0]), (1280, -0.1));
        let bad = dir.path().join("bad.json");
        std::fs::write(
            &bad,
            r#"{"width":0,"height":720,"fx":900,"fy":900,"cx":640,"cy":360,"dist":[0,0,0,0,0]}"#,
        )
        .unwrap();
        assert!(load_event_camera(&bad)
            .unwrap_err()
            .to_string()
            .contains("non-zero"));
        assert!(load_event_camera(std::path::Path::new("/nonexistent.json")).is_err());
    }
}
