//! Capture stage (a *source* in copper-rs terms): owns the event camera and the RGB camera and
//! turns what they deliver into EventChunks and RgbFrames.
//!
//! This release has one event source, the test pattern (a synthetic moving bar with a 30 Hz
//! trigger, for bring-up and tests); RAW replay, the live USB camera and the RGB side follow
//! (issues #3 and #4). Owns: source selection and chunking. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod codec;
pub mod dat_file;
pub mod event_file;
pub mod raw_file;
pub mod test_pattern;

use evsbox_runtime::config::{invalid, ConfigError, Validate};
use serde::Deserialize;

/// Which event source feeds the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EventSourceKind {
    /// Publish nothing.
    None,
    /// [`test_pattern::TestPattern`].
    TestPattern,
}

/// `[capture]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureConfig {
    /// Event source.
    pub event_source: EventSourceKind,
    /// Chunk length, µs.
    pub chunk_us: u32,
    /// Test-pattern rate, events/s.
    pub test_pattern_rate_eps: u64,
    /// Sensor width.
    pub width: u16,
    /// Sensor height.
    pub height: u16,
}

impl Validate for CaptureConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if !(100..=100_000).contains(&self.chunk_us) {
            return Err(invalid(
                "capture.chunk_us",
                self.chunk_us,
                "must be 100..=100000 µs",
            ));
        }
        if self.test_pattern_rate_eps > 100_000_000 {
            return Err(invalid(
                "capture.test_pattern_rate_eps",
                self.test_pattern_rate_eps,
                "must be at most 100000000 events/s",
            ));
        }
        if self.width == 0 || self.width > 2048 || self.height == 0 || self.height > 2048 {
            return Err(invalid(
                "capture.width/height",
                format!("{}x{}", self.width, self.height),
                "each must be 1..=2048",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_runtime::config::EvsboxConfig;

    #[test]
    fn default_section_is_valid() {
        let config = EvsboxConfig::defaults().unwrap();
        let capture: CaptureConfig = config.section("capture").unwrap();
        assert_eq!(capture.event_source, EventSourceKind::TestPattern);
        assert_eq!(capture.chunk_us, 1000);
    }

    #[test]
    fn bad_values_name_their_key() {
        let config = EvsboxConfig::from_overlay("t", Some("[capture]\nchunk_us = 5\n")).unwrap();
        let err = config.section::<CaptureConfig>("capture").unwrap_err();
        assert!(err.to_string().contains("capture.chunk_us"), "{err}");
        let config =
            EvsboxConfig::from_overlay("t", Some("[capture]\nevent_source = \"usb3\"\n")).unwrap();
        let err = config.section::<CaptureConfig>("capture").unwrap_err();
        assert!(
            err.to_string().contains("[capture]") && err.to_string().contains("usb3"),
            "{err}"
        );
    }
}
