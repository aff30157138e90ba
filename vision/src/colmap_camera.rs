//! COLMAP's camera models, and the one conversion between them and [`PinholeCamera`].
//!
//! Owns: COLMAP's model table (ids, names, parameter counts, from `src/colmap/sensor/models.h`),
//! which models have an exact evsbox equivalent, and the conversion both ways. Every place
//! that reads or writes a COLMAP camera — map files, COLMAP import and export, the phone
//! API's query camera, the dataset's `camera.json` — goes through here, so that the models
//! accepted cannot drift apart. Never: shifts the principal point between pixel-centre
//! conventions (COLMAP files put pixel centres at +0.5; the caller that reads or writes such a
//! file shifts), or approximates a model that has no exact equivalent.

use crate::camera::{LensModel, PinholeCamera};

/// A COLMAP camera model: id, name, number of parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraModel {
    /// COLMAP model id (the number in cameras.bin).
    pub id: u32,
    /// COLMAP model name (the word in cameras.txt).
    pub name: &'static str,
    /// Parameters.
    pub params: usize,
}

const fn model(id: u32, name: &'static str, params: usize) -> CameraModel {
    CameraModel { id, name, params }
}

/// Every model COLMAP defines, by id.
pub const CAMERA_MODELS: [CameraModel; 12] = [
    model(0, "SIMPLE_PINHOLE", 3),
    model(1, "PINHOLE", 4),
    model(2, "SIMPLE_RADIAL", 4),
    model(3, "RADIAL", 5),
    model(4, "OPENCV", 8),
    model(5, "OPENCV_FISHEYE", 8),
    model(6, "FULL_OPENCV", 12),
    model(7, "FOV", 5),
    model(8, "SIMPLE_RADIAL_FISHEYE", 4),
    model(9, "RADIAL_FISHEYE", 5),
    model(10, "THIN_PRISM_FISHEYE", 12),
    model(11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
];

/// Largest parameter count of any model.
pub const MAX_CAMERA_PARAMS: usize = 16;

/// The models [`camera_from_colmap`] converts (FULL_OPENCV only with k4 = k5 = k6 = 0).
pub const CONVERTIBLE: [&str; 7] = [
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "OPENCV_FISHEYE",
    "FULL_OPENCV",
];

/// The model with `id`.
pub fn model_by_id(id: u32) -> Option<CameraModel> {
    CAMERA_MODELS.iter().copied().find(|m| m.id == id)
}

/// The model named `name`.
pub fn model_by_name(name: &str) -> Option<CameraModel> {
    CAMERA_MODELS.iter().copied().find(|m| m.name == name)
}

/// Why a COLMAP camera has no [`PinholeCamera`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ColmapCameraError {
    /// The parameter count is not the model's.
    #[error("camera model {model} takes {expected} parameters, got {got}")]
    ParameterCount {
        /// Model name.
        model: &'static str,
        /// Its count.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// A model evsbox has no exact equivalent for.
    #[error("camera model {model} is not supported; use one of {}", CONVERTIBLE.join(", "))]
    Unsupported {
        /// Model name.
        model: &'static str,
    },
    /// FULL_OPENCV with rational terms, which Brown–Conrady with five terms cannot express.
    #[error("camera model FULL_OPENCV with k4, k5 or k6 other than 0 is not supported")]
    RationalTerms,
    /// A focal length is zero, negative or not finite, or a parameter is not finite.
    #[error("focal lengths must be positive and every parameter finite")]
    NotFinite,
}

/// The camera of COLMAP model `model` with `params` in COLMAP's order, for an image of
/// `width` × `height`.
pub fn camera_from_colmap(
    model: CameraModel,
    width: u32,
    height: u32,
    params: &[f64],
) -> Result<PinholeCamera, ColmapCameraError> {
    if params.len() != model.params {
        return Err(ColmapCameraError::ParameterCount {
            model: model.name,
            expected: model.params,
            got: params.len(),
        });
    }
    let p = params;
    let with =
        |fx: f64, fy: f64, cx: f64, cy: f64, distortion: [f64; 5], lens: LensModel| PinholeCamera {
            distortion,
            model: lens,
            ..PinholeCamera::ideal(width, height, fx, fy, cx, cy)
        };
    let brown = LensModel::BrownConrady;
    let camera = match model.name {
        "SIMPLE_PINHOLE" => with(p[0], p[0], p[1], p[2], [0.0; 5], brown),
        "PINHOLE" => with(p[0], p[1], p[2], p[3], [0.0; 5], brown),
        "SIMPLE_RADIAL" => with(p[0], p[0], p[1], p[2], [p[3], 0.0, 0.0, 0.0, 0.0], brown),
        "RADIAL" => with(p[0], p[0], p[1], p[2], [p[3], p[4], 0.0, 0.0, 0.0], brown),
        "OPENCV" => with(p[0], p[1], p[2], p[3], [p[4], p[5], p[6], p[7], 0.0], brown),
        "OPENCV_FISHEYE" => with(
            p[0],
            p[1],
            p[2],
            p[3],
            [p[4], p[5], p[6], p[7], 0.0],
            LensModel::KannalaBrandt,
        ),
        "FULL_OPENCV" => {
            if p[9..12].iter().any(|&k| k != 0.0) {
                return Err(ColmapCameraError::RationalTerms);
            }
            with(
                p[0],
                p[1],
                p[2],
                p[3],
                [p[4], p[5], p[6], p[7], p[8]],
                brown,
            )
        }
        name => return Err(ColmapCameraError::Unsupported { model: name }),
    };
    if !(camera.fx > 0.0 && camera.fy > 0.0 && params.iter().all(|v| v.is_finite())) {
        return Err(ColmapCameraError::NotFinite);
    }
    Ok(camera)
}

/// A dataset's camera file (`camera.json`) in COLMAP's terms, from a camera model.
impl From<&PinholeCamera> for evsbox_dataset::layout::ColmapCamera {
    fn from(camera: &PinholeCamera) -> Self {
        let (model, params) = colmap_from_camera(camera);
        Self {
            model: model.name.to_string(),
            width: camera.width,
            height: camera.height,
            params,
        }
    }
}

/// The COLMAP model and parameters of `camera`: OPENCV_FISHEYE for Kannala–Brandt, OPENCV for
/// Brown–Conrady without k3, FULL_OPENCV (k4..k6 = 0) with it.
pub fn colmap_from_camera(camera: &PinholeCamera) -> (CameraModel, Vec<f64>) {
    let c = camera;
    // Brown–Conrady: [k1, k2, p1, p2, k3]; Kannala–Brandt: [k1, k2, k3, k4, 0].
    let d = c.distortion;
    let (name, params) = match c.model {
        LensModel::KannalaBrandt => (
            "OPENCV_FISHEYE",
            vec![c.fx, c.fy, c.cx, c.cy, d[0], d[1], d[2], d[3]],
        ),
        LensModel::BrownConrady if d[4] == 0.0 => (
            "OPENCV",
            vec![c.fx, c.fy, c.cx, c.cy, d[0], d[1], d[2], d[3]],
        ),
        LensModel::BrownConrady => (
            "FULL_OPENCV",
            vec![
                c.fx, c.fy, c.cx, c.cy, d[0], d[1], d[2], d[3], d[4], 0.0, 0.0, 0.0,
            ],
        ),
    };
    let model = model_by_name(name).expect("the table holds the models written here");
    (model, params)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_convertible_model_round_trips_through_colmap() {
        let cameras = [
            PinholeCamera::ideal(640, 480, 500.0, 501.0, 320.0, 240.0),
            PinholeCamera {
                distortion: [-0.2, 0.05, 0.001, -0.002, 0.0],
                ..PinholeCamera::ideal(640, 480, 500.0, 501.0, 320.0, 240.0)
            },
            PinholeCamera {
                distortion: [-0.2, 0.05, 0.001, -0.002, 0.01],
                ..PinholeCamera::ideal(640, 480, 500.0, 501.0, 320.0, 240.0)
            },
            PinholeCamera {
                distortion: [0.1, -0.01, 0.002, -0.0005, 0.0],
                model: LensModel::KannalaBrandt,
                ..PinholeCamera::ideal(1280, 960, 400.0, 400.0, 640.0, 480.0)
            },
        ];
        let names: Vec<&str> = cameras
            .iter()
            .map(|c| {
                let (model, params) = colmap_from_camera(c);
                let back = camera_from_colmap(model, c.width, c.height, &params).unwrap();
                assert_eq!(&back, c, "{}", model.name);
                model.name
            })
            .collect();
        assert_eq!(names, ["OPENCV", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE"]);
        for name in CONVERTIBLE {
            assert!(model_by_name(name).is_some(), "{name}");
        }
    }

    #[test]
    fn the_simple_models_share_one_focal_length() {
        let simple = model_by_name("SIMPLE_RADIAL").unwrap();
        let c = camera_from_colmap(simple, 100, 80, &[90.0, 50.0, 40.0, -0.1]).unwrap();
        assert_eq!((c.fx, c.fy, c.cx, c.cy), (90.0, 90.0, 50.0, 40.0));
        assert_eq!(c.distortion, [-0.1, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn wrong_counts_unknown_models_and_rational_terms_are_refused() {
        let pinhole = model_by_name("PINHOLE").unwrap();
        assert_eq!(
            camera_from_colmap(pinhole, 10, 10, &[1.0, 1.0, 5.0]),
            Err(ColmapCameraError::ParameterCount {
                model: "PINHOLE",
                expected: 4,
                got: 3
            })
        );
        let fov = model_by_name("FOV").unwrap();
        assert_eq!(
            camera_from_colmap(fov, 10, 10, &[1.0; 5]),
            Err(ColmapCameraError::Unsupported { model: "FOV" })
        );
        let full = model_by_name("FULL_OPENCV").unwrap();
        let mut p = vec![
            100.0, 100.0, 5.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ];
        assert!(camera_from_colmap(full, 10, 10, &p).is_ok());
        p[10] = 0.3;
        assert_eq!(
            camera_from_colmap(full, 10, 10, &p),
            Err(ColmapCameraError::RationalTerms)
        );
        assert_eq!(
            camera_from_colmap(pinhole, 10, 10, &[0.0, 1.0, 5.0, 5.0]),
            Err(ColmapCameraError::NotFinite)
        );
        assert_eq!(model_by_id(5).unwrap().name, "OPENCV_FISHEYE");
    }
}
