//! The static map as owned data: COLMAP's cameras, images (pose + 2D observations) and 3D
//! points (position, colour, error, track), plus one descriptor per point. Import, build and
//! export work on this; the daemon and the optimizer read the file form (`format.rs`) mapped.
//!
//! Owns: the in-memory model and COLMAP's camera-model table. Never: file layout.

use evsbox_vision::features::DescriptorKind;

/// A COLMAP camera model: id, name, number of parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraModel {
    /// COLMAP model id.
    pub id: u32,
    /// COLMAP model name.
    pub name: &'static str,
    /// Parameters.
    pub params: usize,
}

/// Every model COLMAP defines (src/colmap/sensor/models.h), by id.
pub const CAMERA_MODELS: [CameraModel; 12] = [
    CameraModel {
        id: 0,
        name: "SIMPLE_PINHOLE",
        params: 3,
    },
    CameraModel {
        id: 1,
        name: "PINHOLE",
        params: 4,
    },
    CameraModel {
        id: 2,
        name: "SIMPLE_RADIAL",
        params: 4,
    },
    CameraModel {
        id: 3,
        name: "RADIAL",
        params: 5,
    },
    CameraModel {
        id: 4,
        name: "OPENCV",
        params: 8,
    },
    CameraModel {
        id: 5,
        name: "OPENCV_FISHEYE",
        params: 8,
    },
    CameraModel {
        id: 6,
        name: "FULL_OPENCV",
        params: 12,
    },
    CameraModel {
        id: 7,
        name: "FOV",
        params: 5,
    },
    CameraModel {
        id: 8,
        name: "SIMPLE_RADIAL_FISHEYE",
        params: 4,
    },
    CameraModel {
        id: 9,
        name: "RADIAL_FISHEYE",
        params: 5,
    },
    CameraModel {
        id: 10,
        name: "THIN_PRISM_FISHEYE",
        params: 12,
    },
    CameraModel {
        id: 11,
        name: "RAD_TAN_THIN_PRISM_FISHEYE",
        params: 16,
    },
];

/// Largest parameter count of any model.
pub const MAX_CAMERA_PARAMS: usize = 16;

/// The model with `id`.
pub fn model_by_id(id: u32) -> Option<CameraModel> {
    CAMERA_MODELS.iter().copied().find(|m| m.id == id)
}

/// The model named `name`.
pub fn model_by_name(name: &str) -> Option<CameraModel> {
    CAMERA_MODELS.iter().copied().find(|m| m.name == name)
}

/// A camera (COLMAP's cameras.txt line).
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Id.
    pub id: u32,
    /// Model.
    pub model: CameraModel,
    /// Width, px.
    pub width: u64,
    /// Height, px.
    pub height: u64,
    /// `model.params` parameters in COLMAP's order.
    pub params: Vec<f64>,
}

impl Camera {
    /// The evsbox pinhole model of this camera, for the models that map onto it exactly.
    pub fn pinhole(&self) -> Option<evsbox_vision::camera::PinholeCamera> {
        use evsbox_vision::camera::PinholeCamera;
        let p = &self.params;
        let (w, h) = (self.width as u32, self.height as u32);
        let cam = match self.model.name {
            "SIMPLE_PINHOLE" => PinholeCamera::ideal(w, h, p[0], p[0], p[1], p[2]),
            "PINHOLE" => PinholeCamera::ideal(w, h, p[0], p[1], p[2], p[3]),
            "SIMPLE_RADIAL" => PinholeCamera {
                distortion: [p[3], 0.0, 0.0, 0.0, 0.0],
                ..PinholeCamera::ideal(w, h, p[0], p[0], p[1], p[2])
            },
            "RADIAL" => PinholeCamera {
                distortion: [p[3], p[4], 0.0, 0.0, 0.0],
                ..PinholeCamera::ideal(w, h, p[0], p[0], p[1], p[2])
            },
            "OPENCV" => PinholeCamera {
                distortion: [p[4], p[5], p[6], p[7], 0.0],
                ..PinholeCamera::ideal(w, h, p[0], p[1], p[2], p[3])
            },
            "OPENCV_FISHEYE" => PinholeCamera {
                distortion: [p[4], p[5], p[6], p[7], 0.0],
                model: evsbox_vision::camera::LensModel::KannalaBrandt,
                ..PinholeCamera::ideal(w, h, p[0], p[1], p[2], p[3])
            },
            "FULL_OPENCV" if p[9..12].iter().all(|&k| k == 0.0) => PinholeCamera {
                distortion: [p[4], p[5], p[6], p[7], p[8]],
                ..PinholeCamera::ideal(w, h, p[0], p[1], p[2], p[3])
            },
            _ => return None,
        };
        Some(cam)
    }
}

/// A 2D observation of an image; `point3d_id` is None when it has no 3D point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Column, px (COLMAP: pixel centres at +0.5).
    pub x: f64,
    /// Row, px.
    pub y: f64,
    /// The 3D point it observes.
    pub point3d_id: Option<u64>,
}

/// A registered image (COLMAP's images.txt pair of lines).
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Id.
    pub id: u32,
    /// camera_from_world rotation, w x y z.
    pub qvec: [f64; 4],
    /// camera_from_world translation.
    pub tvec: [f64; 3],
    /// Camera id.
    pub camera_id: u32,
    /// File name.
    pub name: String,
    /// 2D points.
    pub observations: Vec<Observation>,
}

/// One element of a track: the image and the index of the observation in it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrackElement {
    /// Image id.
    pub image_id: u32,
    /// Index into the image's observations.
    pub point2d_idx: u32,
}

/// A 3D point.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// Id.
    pub id: u64,
    /// Position, map frame.
    pub xyz: [f64; 3],
    /// Colour.
    pub rgb: [u8; 3],
    /// Mean reprojection error, px.
    pub error: f64,
    /// Observations.
    pub track: Vec<TrackElement>,
}

/// The whole static map.
#[derive(Debug, Clone, PartialEq)]
pub struct StaticMap {
    /// Content version (bumped whenever the map is rebuilt or re-imported).
    pub version: u64,
    /// Cameras.
    pub cameras: Vec<Camera>,
    /// Images.
    pub images: Vec<Image>,
    /// Points.
    pub points: Vec<Point>,
    /// Kind of the per-point descriptors; None when the map has none.
    pub descriptor_kind: Option<DescriptorKind>,
    /// `points.len() * kind.bytes()` bytes (point i's descriptor at i), or empty.
    pub descriptors: Vec<u8>,
}

impl StaticMap {
    /// A map with nothing in it (version 1).
    pub fn empty() -> Self {
        Self {
            version: 1,
            cameras: Vec::new(),
            images: Vec::new(),
            points: Vec::new(),
            descriptor_kind: None,
            descriptors: Vec::new(),
        }
    }

    /// Axis-aligned bounds of the points (zeros when there are none).
    pub fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        bounds_of(self.points.iter().map(|p| p.xyz))
    }
}

/// Bounds of a point set.
pub fn bounds_of(points: impl Iterator<Item = [f64; 3]>) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut any = false;
    for p in points {
        any = true;
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    if any {
        (lo, hi)
    } else {
        ([0.0; 3], [0.0; 3])
    }
}
