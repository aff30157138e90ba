//! How tall a person looks at each row of the event image, from the box↔floor registration:
//! the ray through a blob's bottom meets the floor, a person of `height_m` stands there, and
//! their head projects some rows up. The detector cuts blobs far taller than that.
//!
//! Owns: that projection. Never: guesses a scale without a calibration (no registration, no
//! cut: the detector then works on event density alone).

use nalgebra::{Isometry3, Point2, Point3};

use evsbox_vision::calibration::{scale_camera, CalibrationSet};
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::depth::{floor_along_ray, row_above};

use crate::detect::PersonHeight;

/// A person's height on the event image, for one image size.
#[derive(Debug, Clone)]
pub struct PersonScale {
    camera: PinholeCamera,
    world_from_camera: Isometry3<f64>,
    floor_z_m: f64,
    height_m: f64,
}

impl PersonScale {
    /// For event images of `size` (the calibration's camera scaled to it), a floor at
    /// `floor_z_m` in the map frame and people `height_m` tall.
    pub fn new(
        calibration: &CalibrationSet,
        size: (usize, usize),
        floor_z_m: f64,
        height_m: f64,
    ) -> Self {
        Self {
            camera: scale_camera(&calibration.event, (size.0 as u32, size.1 as u32)),
            world_from_camera: calibration.world_from_event,
            floor_z_m,
            height_m,
        }
    }

    /// The image size this scale is for.
    pub fn size(&self) -> (usize, usize) {
        (self.camera.width as usize, self.camera.height as usize)
    }
}

impl PersonHeight for PersonScale {
    fn height_px(&self, x: f32, y: f32) -> Option<f32> {
        let (camera, world_from_camera) = (&self.camera, &self.world_from_camera);
        let foot = Point2::new(x as f64, y as f64);
        let s = floor_along_ray(camera, world_from_camera, foot, self.floor_z_m)?;
        let feet = world_from_camera * Point3::from(camera.ray(&foot) * s);
        let head = row_above(camera, world_from_camera, feet, self.height_m, foot.y)?;
        Some((foot.y - head) as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn a_person_farther_away_is_shorter_and_higher_in_the_image() {
        // A box 3 m up, level, looking along world +y (camera z = world y, camera y = world
        // −z), f = 250 px on 320 × 240.
        let camera = PinholeCamera::ideal(320, 240, 250.0, 250.0, 160.0, 120.0);
        let look =
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -std::f64::consts::FRAC_PI_2);
        let calibration = CalibrationSet {
            event: camera,
            rgb: camera,
            event_from_rgb: Isometry3::identity(),
            world_from_event: Isometry3::from_parts(Translation3::new(0.0, 0.0, 3.0), look),
        };
        let scale = PersonScale::new(&calibration, (320, 240), 0.0, 1.75);
        // Feet 10 m away: 3 m below the optical axis, 75 px under the centre row; the head
        // 1.25 m below it, 31.25 px under: 43.75 px tall.
        let near = scale.height_px(160.0, 120.0 + 75.0).unwrap();
        assert!((near - 43.75).abs() < 0.01, "{near}");
        // 20 m away: half as tall.
        let far = scale.height_px(160.0, 120.0 + 37.5).unwrap();
        assert!((far - 21.875).abs() < 0.01, "{far}");
        // Above the horizon the ray never meets the floor.
        assert_eq!(scale.height_px(160.0, 100.0), None);
        // Half the image size, half the pixels (the centre row moves to 59.75: pixel centres
        // scale about the image's corner, not its first pixel).
        let small = PersonScale::new(&calibration, (160, 120), 0.0, 1.75);
        let half = small.height_px(80.0, 59.75 + 37.5).unwrap();
        assert!((half - 21.875).abs() < 0.01, "{half}");
    }
}
