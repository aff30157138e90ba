//! The stationary box (event camera, RGB camera beside it, hardware-synchronized) and the
//! phone camera: intrinsics per quality level, the event↔RGB extrinsics and the box's pose in
//! the venue.
//!
//! Owns: camera models and poses of the rig. Never: rendering.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use evsbox_vision::camera::PinholeCamera;

use crate::venue::BoxMount;

/// Pose of a camera at `eye` looking along `forward` with the world's z up (OpenCV camera
/// axes: x right, y down, z forward).
pub fn camera_looking(eye: &Point3<f64>, forward: &Vector3<f64>) -> Isometry3<f64> {
    let f = forward.normalize();
    let mut x = f.cross(&Vector3::z());
    if x.norm() < 1e-9 {
        x = Vector3::x();
    }
    let x = x.normalize();
    let y = f.cross(&x);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, f]));
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// Image scale of a dataset: `fast` for CI, `full` for the paper's resolutions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resolution {
    /// A quarter of the sensor resolutions.
    Quarter,
    /// Full sensor resolutions (event camera 1280×720, as the EVK4's IMX636).
    Full,
}

/// Width of the box's RGB sensor, px (a USB3 Vision camera of 2048×1536).
pub const RGB_SENSOR_WIDTH: u32 = 2048;

/// The box's two cameras and their poses.
#[derive(Debug, Clone)]
pub struct BoxRig {
    /// Event camera.
    pub event_camera: PinholeCamera,
    /// RGB camera.
    pub rgb_camera: PinholeCamera,
    /// Event camera in the venue (the box frame is the event camera frame).
    pub world_from_event: Isometry3<f64>,
    /// RGB camera in the event camera frame.
    pub event_from_rgb: Isometry3<f64>,
}

fn scaled(camera: PinholeCamera, k: f64) -> PinholeCamera {
    PinholeCamera {
        width: (camera.width as f64 * k).round() as u32,
        height: (camera.height as f64 * k).round() as u32,
        fx: camera.fx * k,
        fy: camera.fy * k,
        // Pixel centres are at integer coordinates, so the centre scales about −0.5.
        cx: (camera.cx + 0.5) * k - 0.5,
        cy: (camera.cy + 0.5) * k - 0.5,
        distortion: camera.distortion,
        model: camera.model,
    }
}

fn scale_of(resolution: Resolution) -> f64 {
    match resolution {
        Resolution::Quarter => 0.25,
        Resolution::Full => 1.0,
    }
}

impl BoxRig {
    /// The rig hung at `mount`.
    pub fn new(mount: &BoxMount, resolution: Resolution) -> Self {
        let k = scale_of(resolution);
        let event_camera = scaled(
            PinholeCamera {
                distortion: [-0.09, 0.03, 0.0004, -0.0002, 0.0],
                ..PinholeCamera::ideal(1280, 720, 820.0, 818.0, 642.3, 357.1)
            },
            k,
        );
        let rgb_camera = scaled(
            PinholeCamera {
                distortion: [-0.11, 0.05, -0.0003, 0.0005, 0.0],
                ..PinholeCamera::ideal(1280, 960, 880.0, 879.0, 637.8, 482.4)
            },
            k,
        );
        let eye = Point3::from(mount.eye);
        let world_from_event = camera_looking(&eye, &(Point3::from(mount.target) - eye));
        // The RGB camera 6 cm to the right of the event camera, turned by a fraction of a
        // degree: a realistic assembly error the calibration must find.
        let event_from_rgb = Isometry3::from_parts(
            Translation3::new(0.06, 0.002, -0.001),
            UnitQuaternion::from_euler_angles(0.004, -0.006, 0.003),
        );
        Self {
            event_camera,
            rgb_camera,
            world_from_event,
            event_from_rgb,
        }
    }

    /// The RGB camera at its sensor's own 2048×1536 (the same lens: every quality level
    /// renders the same field of view, at a fraction of these pixels).
    pub fn rgb_sensor_camera(&self) -> PinholeCamera {
        scaled(
            self.rgb_camera,
            RGB_SENSOR_WIDTH as f64 / self.rgb_camera.width as f64,
        )
    }

    /// RGB camera in the venue.
    pub fn world_from_rgb(&self) -> Isometry3<f64> {
        self.world_from_event * self.event_from_rgb
    }
}

/// The phone camera (a mid-range handset at 4:3, mild distortion).
pub fn phone_camera(resolution: Resolution) -> PinholeCamera {
    let k = match resolution {
        Resolution::Quarter => 0.375,
        Resolution::Full => 0.75,
    };
    scaled(
        PinholeCamera {
            distortion: [0.06, -0.08, 0.0, 0.0, 0.0],
            ..PinholeCamera::ideal(1280, 960, 1040.0, 1040.0, 639.5, 479.5)
        },
        k,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_looking_points_z_at_the_target_with_y_down() {
        let pose = camera_looking(&Point3::new(0.0, 0.0, 2.0), &Vector3::new(1.0, 1.0, -0.5));
        let z = pose.rotation * Vector3::z();
        assert!((z - Vector3::new(1.0, 1.0, -0.5).normalize()).norm() < 1e-12);
        assert!((pose.rotation * Vector3::y()).z < 0.0);
        assert!((pose.rotation * Vector3::x()).z.abs() < 1e-12);
    }

    #[test]
    fn quarter_resolution_keeps_the_field_of_view() {
        let mount = BoxMount {
            eye: [0.0, 0.0, 3.0],
            target: [5.0, 5.0, 0.0],
        };
        let (full, quarter) = (
            BoxRig::new(&mount, Resolution::Full),
            BoxRig::new(&mount, Resolution::Quarter),
        );
        assert_eq!(
            (quarter.event_camera.width, quarter.event_camera.height),
            (320, 180)
        );
        let fov = |c: &PinholeCamera| (c.width as f64 / (2.0 * c.fx)).atan();
        assert!((fov(&full.event_camera) - fov(&quarter.event_camera)).abs() < 1e-12);
    }
}
