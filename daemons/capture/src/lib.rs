//! Capture stage (a *source* in copper-rs terms): owns the event camera and the RGB camera and
//! turns what they deliver into EventChunks and RgbFrames.
//!
//! This release has one event source, the test pattern (a synthetic moving bar with a 30 Hz
//! trigger, for bring-up and tests); RAW replay, the live USB camera and the RGB side follow
//! (issues #3 and #4). Owns: source selection and chunking. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod chunker;
pub mod pairing;
pub mod pump;
pub mod release;
pub mod rgb;
pub mod sources;
pub mod test_pattern;
pub mod usb;
pub mod worker;

// The codecs and event files live in their own crate; `crate::codec` etc. name them here.
use evsbox_evt::{codec, raw_file};
use evsbox_runtime::config::{invalid, ConfigError, Validate};
use serde::Deserialize;
use std::path::PathBuf;

/// Which event source feeds the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EventSourceKind {
    /// Publish nothing.
    None,
    /// [`test_pattern::TestPattern`].
    TestPattern,
    /// [`sources::raw_replay::RawReplay`] of `replay_file`.
    RawReplay,
    /// The live USB camera.
    Usb,
}

/// Which RGB source feeds the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RgbSourceKind {
    /// None.
    None,
    /// [`rgb::folder::FolderSource`] of `rgb_folder`.
    Folder,
    /// [`rgb::u3v::U3vSource`]: the first USB3 Vision camera.
    U3v,
    /// [`rgb::v4l2::V4l2Source`] of `rgb_device`.
    V4l2,
}

/// How chunks are cut.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ChunkMode {
    /// By event time.
    Time,
    /// By event count.
    Count,
}

/// Replay speed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReplayPacing {
    /// Event clock follows the wall clock.
    Realtime,
    /// As fast as possible.
    Fast,
}

/// `[capture]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureConfig {
    /// Event source.
    pub event_source: EventSourceKind,
    /// Chunk policy.
    pub chunk_mode: ChunkMode,
    /// Chunk length, µs.
    pub chunk_us: u32,
    /// Events per chunk.
    pub chunk_events: u32,
    /// RAW file to replay (source `replay`).
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub replay_file: Option<PathBuf>,
    /// Replay speed.
    pub replay_pacing: ReplayPacing,
    /// Replay in a loop.
    pub replay_loop: bool,
    /// ERC limit, events/s (0 = off).
    pub usb_erc_rate_eps: u64,
    /// Bulk transfers in flight.
    pub usb_transfers: u32,
    /// Bulk transfer size, KiB.
    pub usb_transfer_kib: u32,
    /// RGB source.
    pub rgb_source: RgbSourceKind,
    /// Folder of the folder source.
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub rgb_folder: Option<PathBuf>,
    /// V4L2 device node.
    pub rgb_device: String,
    /// V4L2 FourCC.
    pub rgb_fourcc: String,
    /// Requested width.
    pub rgb_width: u32,
    /// Requested height.
    pub rgb_height: u32,
    /// USB3 Vision pixel format.
    pub rgb_pixel_format: String,
    /// Exposure, µs.
    pub rgb_exposure_us: u32,
    /// Frame rate, Hz.
    pub rgb_frame_rate_hz: f64,
    /// VSync output line (absent = leave as is).
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub rgb_vsync_line: Option<String>,
    /// Pairing bootstrap latency, µs.
    pub rgb_expected_latency_us: i64,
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
        if self.chunk_events == 0
            || self.chunk_events as usize > evsbox_schemas::services::MAX_EVENTS_PER_CHUNK
        {
            return Err(invalid(
                "capture.chunk_events",
                self.chunk_events,
                "must be 1..=65536",
            ));
        }
        if self.event_source == EventSourceKind::RawReplay && self.replay_file.is_none() {
            return Err(invalid(
                "capture.replay_file",
                "\"\"",
                "must name a RAW file when event_source = \"raw-replay\"",
            ));
        }
        if self.usb_erc_rate_eps > 3_200_000_000 {
            return Err(invalid(
                "capture.usb_erc_rate_eps",
                self.usb_erc_rate_eps,
                "must be at most 3200000000 (the ERC's maximum)",
            ));
        }
        if !(1..=64).contains(&self.usb_transfers) || !(16..=4096).contains(&self.usb_transfer_kib)
        {
            return Err(invalid(
                "capture.usb_transfers/usb_transfer_kib",
                format!("{}/{}", self.usb_transfers, self.usb_transfer_kib),
                "transfers 1..=64, size 16..=4096 KiB",
            ));
        }
        if self.rgb_source == RgbSourceKind::Folder && self.rgb_folder.is_none() {
            return Err(invalid(
                "capture.rgb_folder",
                "\"\"",
                "must name a folder with frames.csv when rgb_source = \"folder\"",
            ));
        }
        if self.rgb_fourcc.len() != 4 {
            return Err(invalid(
                "capture.rgb_fourcc",
                &self.rgb_fourcc,
                "must be four characters, e.g. YUYV",
            ));
        }
        if !(1.0..=1000.0).contains(&self.rgb_frame_rate_hz)
            || self.rgb_width == 0
            || self.rgb_height == 0
        {
            return Err(invalid(
                "capture.rgb_frame_rate_hz/rgb_width/rgb_height",
                format!(
                    "{} Hz, {}x{}",
                    self.rgb_frame_rate_hz, self.rgb_width, self.rgb_height
                ),
                "rate 1..=1000 Hz and a non-zero size",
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
