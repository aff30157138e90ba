//! Rigid transforms as every durable file of evsbox stores them (calibration, pose tables,
//! maps): a unit quaternion (w, x, y, z) and a translation in metres.
//!
//! Owns: the stored form and its conversion to and from an isometry. Never: composes poses
//! (that is `evsbox-vision`'s geometry).

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

/// A rigid transform as stored: unit quaternion (w, x, y, z) and translation (m).
/// `a_from_b` maps points of frame b into frame a: p_a = R p_b + t.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StoredPose {
    /// Rotation, w x y z.
    pub rotation_wxyz: [f64; 4],
    /// Translation, m.
    pub translation: [f64; 3],
}

impl StoredPose {
    /// From an isometry.
    pub fn from_isometry(pose: &Isometry3<f64>) -> Self {
        let q = pose.rotation.quaternion();
        let t = pose.translation.vector;
        Self {
            rotation_wxyz: [q.w, q.i, q.j, q.k],
            translation: [t.x, t.y, t.z],
        }
    }

    /// To an isometry (the quaternion renormalized).
    pub fn to_isometry(&self) -> Isometry3<f64> {
        let [w, x, y, z] = self.rotation_wxyz;
        Isometry3::from_parts(
            Translation3::new(
                self.translation[0],
                self.translation[1],
                self.translation[2],
            ),
            UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
        )
    }
}
