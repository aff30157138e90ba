//! The command-line arguments that choose and fault the camera pair, shared by
//! `evsbox-hwtest trigger-timing` and `evsbox calibrate sync-check` (flattened into both), so
//! that a technician types the same flags, with the same defaults and ranges, in either tool.
//!
//! Owns: the flags and their checks. Never: runs a measurement.

use clap::Args;

use crate::device::RgbCamera;

/// Which RGB camera `--device` measures, and how it is paired.
#[derive(Args, Debug, Clone, PartialEq)]
pub struct DeviceArgs {
    /// RGB camera for --device: "u3v" or a V4L2 device node such as /dev/video0.
    #[arg(long, default_value = "u3v")]
    pub rgb: String,
    /// RGB frame rate, Hz.
    #[arg(long, default_value_t = 30.0, value_parser = frame_rate)]
    pub fps: f64,
    /// Frame host arrival minus edge host arrival for --device, µs.
    #[arg(long, default_value_t = 15_000)]
    pub expected_latency_us: i64,
}

impl DeviceArgs {
    /// The camera `--rgb` names.
    pub fn camera(&self) -> RgbCamera {
        if self.rgb == "u3v" {
            RgbCamera::U3v
        } else {
            RgbCamera::V4l2(self.rgb.clone())
        }
    }
}

/// Faults the simulated pair injects (`--simulate`).
#[derive(Args, Debug, Clone, PartialEq)]
pub struct FaultArgs {
    /// Simulated share of lost edges.
    #[arg(long, default_value_t = 0.0, value_parser = share)]
    pub drop_rate: f64,
    /// Simulated share of doubled rising edges.
    #[arg(long, default_value_t = 0.0, value_parser = share)]
    pub double_rate: f64,
    /// Simulated RGB clock drift, ppm.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub drift_ppm: f64,
}

/// A share within 0..=1 (clap's value parsers report with a String).
fn share(text: &str) -> Result<f64, String> {
    let v: f64 = text
        .parse()
        .map_err(|_| format!("`{text}` is not a number"))?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is not within 0..=1"))
    }
}

/// A frame rate within (0, 1000] Hz.
fn frame_rate(text: &str) -> Result<f64, String> {
    let v: f64 = text
        .parse()
        .map_err(|_| format!("`{text}` is not a number"))?;
    if v > 0.0 && v <= 1000.0 {
        Ok(v)
    } else {
        Err(format!("{v} Hz is not within (0, 1000]"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Both {
        #[command(flatten)]
        device: DeviceArgs,
        #[command(flatten)]
        faults: FaultArgs,
    }

    #[test]
    fn the_shared_flags_parse_with_their_defaults_and_ranges() {
        let both =
            Both::try_parse_from(["t", "--rgb", "/dev/video2", "--drop-rate", "0.1"]).unwrap();
        assert_eq!(both.device.camera(), RgbCamera::V4l2("/dev/video2".into()));
        assert_eq!((both.device.fps, both.faults.drop_rate), (30.0, 0.1));
        assert_eq!(
            Both::try_parse_from(["t"]).unwrap().device.camera(),
            RgbCamera::U3v
        );
        let e = Both::try_parse_from(["t", "--double-rate", "1.5"])
            .err()
            .unwrap();
        assert!(e.to_string().contains("not within 0..=1"), "{e}");
        assert!(Both::try_parse_from(["t", "--fps", "0"]).is_err());
        let drift = Both::try_parse_from(["t", "--drift-ppm", "-40"]).unwrap();
        assert_eq!(drift.faults.drift_ppm, -40.0);
    }
}
