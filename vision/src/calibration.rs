//! The box's calibration files (`calibration/` of a dataset, `/var/lib/evsbox/calibration` on
//! the box): intrinsics of each camera, the event↔RGB extrinsics and the box↔map
//! registration, as typed values, and [`CalibrationSet`], the parsed and checked set that the
//! depth stage and the tracker's RGB check use.
//!
//! Owns: the file formats (JSON, versioned) and their checks. Never: I/O beyond reading the
//! three files of a directory it is handed (`read_dir`); `load_with` takes the texts from the
//! caller, for tests and other stores.

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use crate::camera::PinholeCamera;

/// Newest calibration file version this build reads.
pub const CALIBRATION_VERSION: u32 = 1;
/// File name of the event camera's intrinsics.
pub const EVENT_INTRINSICS: &str = "event_intrinsics.json";
/// File name of the RGB camera's intrinsics.
pub const RGB_INTRINSICS: &str = "rgb_intrinsics.json";
/// File name of the extrinsics.
pub const EXTRINSICS: &str = "extrinsics.json";

/// Intrinsics file of one camera (`calibration/event_intrinsics.json`, …): the
/// [`PinholeCamera`] fields plus provenance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IntrinsicsFile {
    /// File version.
    pub version: u32,
    /// Intrinsics and distortion (k1, k2, p1, p2, k3).
    #[serde(flatten)]
    pub camera: PinholeCamera,
    /// Reprojection RMS of the calibration, px (0 for ground truth).
    pub rms_px: f64,
    /// Where it comes from.
    pub source: String,
}

pub use evsbox_dataset::pose::StoredPose;

/// `calibration/extrinsics.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExtrinsicsFile {
    /// File version.
    pub version: u32,
    /// RGB camera in the event camera frame.
    pub event_from_rgb: StoredPose,
    /// Event camera (the box frame) in the map/world frame: the box↔map registration.
    pub world_from_event: StoredPose,
    /// RGB camera in the world frame (the composition of the two above).
    pub world_from_rgb: StoredPose,
    /// RMS reprojection error of the event↔RGB solve, px (0: ground truth or not recorded;
    /// files before it was added read as 0).
    #[serde(default)]
    pub rms_px: f64,
    /// RMS reprojection error of the box↔world registration, px (0: ground truth, not
    /// recorded, or not registered yet).
    #[serde(default)]
    pub registration_rms_px: f64,
    /// Position standard deviation of the box↔world registration, m (0: ground truth, not
    /// recorded, or not registered yet).
    #[serde(default)]
    pub registration_sigma_m: f64,
    /// Where it comes from.
    pub source: String,
}

/// Why a calibration set could not be used.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// A file could not be read.
    #[error("{file}: {source} (calibrate the box with `evsbox calibrate`, or point the config at a calibration directory)")]
    Unreadable {
        /// File name.
        file: String,
        /// The OS's reason.
        #[source]
        source: std::io::Error,
    },
    /// A file is not valid JSON of its format.
    #[error("{file}: not a calibration file: {message}")]
    Malformed {
        /// File name.
        file: String,
        /// Parser message.
        message: String,
    },
    /// A file is newer than this build.
    #[error("{file}: version {version} is newer than {CALIBRATION_VERSION}, which this build reads; update evsbox")]
    TooNew {
        /// File name.
        file: String,
        /// Its version.
        version: u32,
    },
    /// Values out of range.
    #[error("{file}: {message}")]
    Invalid {
        /// File name.
        file: String,
        /// What is wrong.
        message: String,
    },
}

/// The box's calibration, parsed and checked.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationSet {
    /// Event camera.
    pub event: PinholeCamera,
    /// RGB camera.
    pub rgb: PinholeCamera,
    /// RGB camera frame → event camera frame.
    pub event_from_rgb: Isometry3<f64>,
    /// Event camera frame → map (world) frame: the box↔map registration.
    pub world_from_event: Isometry3<f64>,
}

fn parse<T: for<'de> Deserialize<'de>>(file: &str, text: &str) -> Result<T, CalibrationError> {
    serde_json::from_str(text).map_err(|e| CalibrationError::Malformed {
        file: file.into(),
        message: e.to_string(),
    })
}

fn check_camera(file: &str, intrinsics: &IntrinsicsFile) -> Result<(), CalibrationError> {
    if intrinsics.version > CALIBRATION_VERSION {
        return Err(CalibrationError::TooNew {
            file: file.into(),
            version: intrinsics.version,
        });
    }
    let k = &intrinsics.camera;
    let finite = [k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite())
        && k.distortion.iter().all(|d| d.is_finite());
    if k.width == 0 || k.height == 0 || !(k.fx > 0.0 && k.fy > 0.0) || !finite {
        return Err(CalibrationError::Invalid {
            file: file.into(),
            message: "image size must be non-zero, focal lengths positive, all values finite"
                .into(),
        });
    }
    Ok(())
}

fn check_pose(file: &str, name: &str, pose: &StoredPose) -> Result<(), CalibrationError> {
    let norm = pose.rotation_wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(norm - 1.0).abs().lt(&1e-3) || pose.translation.iter().any(|v| !v.is_finite()) {
        return Err(CalibrationError::Invalid {
            file: file.into(),
            message: format!("{name}: the rotation must be a unit quaternion (norm {norm:.6}) and the translation finite"),
        });
    }
    Ok(())
}

impl CalibrationSet {
    /// Parses the three files, read through `read(file name)`.
    pub fn load_with(
        mut read: impl FnMut(&str) -> std::io::Result<String>,
    ) -> Result<Self, CalibrationError> {
        let mut text = |file: &str| {
            read(file).map_err(|source| CalibrationError::Unreadable {
                file: file.into(),
                source,
            })
        };
        let event: IntrinsicsFile = parse(EVENT_INTRINSICS, &text(EVENT_INTRINSICS)?)?;
        let rgb: IntrinsicsFile = parse(RGB_INTRINSICS, &text(RGB_INTRINSICS)?)?;
        let extrinsics: ExtrinsicsFile = parse(EXTRINSICS, &text(EXTRINSICS)?)?;
        check_camera(EVENT_INTRINSICS, &event)?;
        check_camera(RGB_INTRINSICS, &rgb)?;
        if extrinsics.version > CALIBRATION_VERSION {
            return Err(CalibrationError::TooNew {
                file: EXTRINSICS.into(),
                version: extrinsics.version,
            });
        }
        check_pose(EXTRINSICS, "event_from_rgb", &extrinsics.event_from_rgb)?;
        check_pose(EXTRINSICS, "world_from_event", &extrinsics.world_from_event)?;
        Ok(Self {
            event: event.camera,
            rgb: rgb.camera,
            event_from_rgb: extrinsics.event_from_rgb.to_isometry(),
            world_from_event: extrinsics.world_from_event.to_isometry(),
        })
    }

    /// Reads the three files in `dir`.
    pub fn read_dir(dir: &std::path::Path) -> Result<Self, CalibrationError> {
        Self::load_with(|name| {
            let path = dir.join(name);
            std::fs::read_to_string(&path)
                .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display())))
        })
    }

    /// The RGB camera in the world frame.
    pub fn world_from_rgb(&self) -> Isometry3<f64> {
        self.world_from_event * self.event_from_rgb
    }

    /// The same set for images scaled to `event_size` and `rgb_size` (preprocess may resize
    /// the RGB plane; intrinsics scale with the image, distortion does not).
    pub fn scaled_to(&self, event_size: (u32, u32), rgb_size: (u32, u32)) -> Self {
        Self {
            event: scale_camera(&self.event, event_size),
            rgb: scale_camera(&self.rgb, rgb_size),
            ..self.clone()
        }
    }
}

/// `camera` for an image of `size` (pixel centres kept: c' = (c + 0.5) s − 0.5).
pub fn scale_camera(camera: &PinholeCamera, size: (u32, u32)) -> PinholeCamera {
    if (camera.width, camera.height) == size {
        return *camera;
    }
    let sx = size.0 as f64 / camera.width as f64;
    let sy = size.1 as f64 / camera.height as f64;
    PinholeCamera {
        width: size.0,
        height: size.1,
        fx: camera.fx * sx,
        fy: camera.fy * sy,
        cx: (camera.cx + 0.5) * sx - 0.5,
        cy: (camera.cy + 0.5) * sy - 0.5,
        distortion: camera.distortion,
        model: camera.model,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn files() -> std::collections::HashMap<&'static str, String> {
        let camera = |w: u32, h: u32, f: f64| {
            serde_json::to_string(&IntrinsicsFile {
                version: 1,
                camera: PinholeCamera::ideal(w, h, f, f, w as f64 / 2.0, h as f64 / 2.0),
                rms_px: 0.2,
                source: "test".into(),
            })
            .unwrap()
        };
        let pose = StoredPose {
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            translation: [0.06, 0.0, 0.0],
        };
        let extrinsics = ExtrinsicsFile {
            version: 1,
            event_from_rgb: pose,
            world_from_event: StoredPose {
                rotation_wxyz: [0.0, 1.0, 0.0, 0.0],
                translation: [1.0, 2.0, 3.0],
            },
            world_from_rgb: pose,
            rms_px: 0.0,
            registration_rms_px: 0.0,
            registration_sigma_m: 0.0,
            source: "test".into(),
        };
        [
            (EVENT_INTRINSICS, camera(1280, 720, 900.0)),
            (RGB_INTRINSICS, camera(2048, 1536, 1500.0)),
            (EXTRINSICS, serde_json::to_string(&extrinsics).unwrap()),
        ]
        .into_iter()
        .collect()
    }

    #[test]
    fn a_complete_set_loads_and_composes() {
        let files = files();
        let set = CalibrationSet::load_with(|f| Ok(files[f].clone())).unwrap();
        assert_eq!(set.event.width, 1280);
        let origin_of_rgb = set.world_from_rgb() * nalgebra::Point3::origin();
        // world_from_event is a 180° turn about x: (0.06, 0, 0) stays on x.
        assert!((origin_of_rgb.coords - nalgebra::Vector3::new(1.06, 2.0, 3.0)).norm() < 1e-12);
        let half = set.scaled_to((640, 360), (1024, 768));
        assert_eq!(half.event.fx, 450.0);
        assert_eq!(half.event.cx, 319.75);
    }

    #[test]
    fn bad_sets_are_refused_with_the_file_and_the_reason() {
        let mut files = files();
        let missing = CalibrationSet::load_with(|f| {
            if f == RGB_INTRINSICS {
                Err(std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "no such file",
                ))
            } else {
                Ok(files[f].clone())
            }
        })
        .unwrap_err();
        assert!(
            missing
                .to_string()
                .contains("rgb_intrinsics.json: no such file"),
            "{missing}"
        );
        assert!(missing.to_string().contains("evsbox calibrate"));
        files.insert(
            EVENT_INTRINSICS,
            files[EVENT_INTRINSICS].replace("\"version\":1", "\"version\":7"),
        );
        let newer = CalibrationSet::load_with(|f| Ok(files[f].clone())).unwrap_err();
        assert!(
            matches!(newer, CalibrationError::TooNew { version: 7, .. }),
            "{newer}"
        );
        files.insert(EVENT_INTRINSICS, "{".into());
        assert!(matches!(
            CalibrationSet::load_with(|f| Ok(files[f].clone())),
            Err(CalibrationError::Malformed { .. })
        ));
        let mut files = self::tests::files();
        files.insert(
            EXTRINSICS,
            files[EXTRINSICS].replacen("[1.0,0.0,0.0,0.0]", "[2.0,0.0,0.0,0.0]", 1),
        );
        let bad = CalibrationSet::load_with(|f| Ok(files[f].clone())).unwrap_err();
        assert!(bad.to_string().contains("unit quaternion"), "{bad}");
    }
}
