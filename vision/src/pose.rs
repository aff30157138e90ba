//! Rigid poses with the frame convention spelled out in the type: `world_from_camera` maps
//! camera-frame points into the world (map) frame; its inverse is `camera_from_world`.
//!
//! Owns: the convention. Never: ambiguity about which way a transform goes.

use nalgebra::{Isometry3, Point3};

/// Pose of a camera in the world: maps camera-frame points to world-frame points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldFromCamera(pub Isometry3<f64>);

impl WorldFromCamera {
    /// The inverse: maps world points into the camera frame.
    pub fn camera_from_world(&self) -> Isometry3<f64> {
        self.0.inverse()
    }

    /// Camera centre in the world.
    pub fn position(&self) -> Point3<f64> {
        Point3::from(self.0.translation.vector)
    }
}

/// A level camera (no roll, no pitch) at `position` in a z-up world, looking along world +y
/// turned by `yaw` about z (positive towards −x): camera z forward, x to the right, y down.
pub fn level_camera(position: nalgebra::Vector3<f64>, yaw: f64) -> Isometry3<f64> {
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    let facing_y = UnitQuaternion::from_basis_unchecked(&[
        Vector3::new(1.0, 0.0, 0.0),
        Vector3::new(0.0, 0.0, -1.0),
        Vector3::new(0.0, 1.0, 0.0),
    ]);
    let turn = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
    Isometry3::from_parts(Translation3::from(position), turn * facing_y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn inverse_takes_world_points_into_the_camera() {
        let pose = WorldFromCamera(Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 3.0),
            UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
        ));
        let in_camera = Point3::new(0.5, -0.25, 4.0);
        let in_world = pose.0 * in_camera;
        let back = pose.camera_from_world() * in_world;
        assert!((back - in_camera).norm() < 1e-12);
        assert_eq!(pose.position(), Point3::new(1.0, 2.0, 3.0));
    }
}
