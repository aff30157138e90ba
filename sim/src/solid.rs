//! The one primitive of the world: a textured box standing upright, turned about the vertical
//! axis. Walls, floors, furniture, pillars and people are all boxes; that keeps ray casting
//! exact and cheap and gives every object sharp corners for features.
//!
//! Owns: ray–box intersection and surface coordinates. Never: shading.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::texture::Texture;

/// What an object is, for ground truth and for the perception evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SolidKind {
    /// Floor, walls, ceiling, pillars: never change.
    Structure,
    /// Furniture that long-term changes may move, add or remove.
    Furniture,
    /// A walking person (a short-term change).
    Person,
}

/// An upright box: `center` and `half_extents` in metres, turned by `yaw_rad` about world z.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Solid {
    /// Stable id across sessions (ground truth refers to it).
    pub id: u32,
    /// Role.
    pub kind: SolidKind,
    /// Centre, world frame, m.
    pub center: [f64; 3],
    /// Half sizes along the box's own x, y, z, m.
    pub half_extents: [f64; 3],
    /// Rotation about world z, rad.
    pub yaw_rad: f64,
    /// Surface texture.
    pub texture: Texture,
}

/// Where a ray meets a solid.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    /// Ray parameter (distance for a unit direction), m.
    pub t: f64,
    /// Outward unit normal, world frame.
    pub normal: Vector3<f64>,
    /// Surface coordinates on the face, m.
    pub uv: [f32; 2],
}

impl Solid {
    /// Its 8 corners in the world frame; bit 0 of the index is +x, bit 1 +y, bit 2 +z (local).
    pub fn corners(&self) -> [Point3<f64>; 8] {
        let (s, c) = self.yaw_rad.sin_cos();
        let [hx, hy, hz] = self.half_extents;
        let mut out = [Point3::origin(); 8];
        for (i, corner) in out.iter_mut().enumerate() {
            let lx = if i & 1 == 0 { -hx } else { hx };
            let ly = if i & 2 == 0 { -hy } else { hy };
            let lz = if i & 4 == 0 { -hz } else { hz };
            *corner = Point3::new(
                self.center[0] + c * lx - s * ly,
                self.center[1] + s * lx + c * ly,
                self.center[2] + lz,
            );
        }
        out
    }

    /// Nearest intersection with `t` in (`t_min`, `t_max`) of the ray `origin + t·dir`.
    pub fn intersect(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        t_min: f64,
        t_max: f64,
    ) -> Option<Hit> {
        let (s, c) = self.yaw_rad.sin_cos();
        // Into the box frame (rotation by −yaw).
        let o = origin - Point3::from(self.center);
        let lo = [c * o.x + s * o.y, -s * o.x + c * o.y, o.z];
        let ld = [c * dir.x + s * dir.y, -s * dir.x + c * dir.y, dir.z];
        let (mut t_near, mut t_far) = (t_min, t_max);
        let mut axis = usize::MAX;
        let mut sign = 0.0;
        for k in 0..3 {
            let h = self.half_extents[k];
            if ld[k].abs() < 1e-12 {
                if lo[k].abs() > h {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / ld[k];
            let (mut t0, mut t1) = ((-h - lo[k]) * inv, (h - lo[k]) * inv);
            let mut entering_sign = -1.0;
            if t0 > t1 {
                std::mem::swap(&mut t0, &mut t1);
                entering_sign = 1.0;
            }
            if t0 > t_near {
                t_near = t0;
                axis = k;
                sign = entering_sign;
            }
            t_far = t_far.min(t1);
            if t_near > t_far {
                return None;
            }
        }
        if axis == usize::MAX {
            // Origin inside the box: the world is seen from inside only for the venue shell,
            // which is built from separate slabs, so this is no hit.
            return None;
        }
        let p = [
            lo[0] + t_near * ld[0],
            lo[1] + t_near * ld[1],
            lo[2] + t_near * ld[2],
        ];
        let mut local_normal = [0.0; 3];
        local_normal[axis] = sign;
        let normal = Vector3::new(
            c * local_normal[0] - s * local_normal[1],
            s * local_normal[0] + c * local_normal[1],
            local_normal[2],
        );
        // Surface coordinates measured from the face's corner, so a poster texture starts at a
        // known corner: on side faces u runs to the right as seen from outside and v downward
        // from the top edge (text is not mirrored); on top and bottom faces (u, v) = local (x, y).
        let [hx, hy, hz] = self.half_extents;
        let uv = match axis {
            0 => [(sign * p[1] + hy) as f32, (hz - p[2]) as f32],
            1 => [(-sign * p[0] + hx) as f32, (hz - p[2]) as f32],
            _ => [(p[0] + hx) as f32, (p[1] + hy) as f32],
        };
        Some(Hit {
            t: t_near,
            normal,
            uv,
        })
    }

    /// World position of surface coordinates (`u`, `v`) on the side face whose outward normal
    /// is the box's local `axis` with `sign` (the inverse of the uv mapping of [`intersect`]).
    ///
    /// [`intersect`]: Solid::intersect
    pub fn side_point(&self, axis: usize, sign: f64, u: f64, v: f64) -> Point3<f64> {
        let [hx, hy, hz] = self.half_extents;
        let z = hz - v;
        let (lx, ly) = match axis {
            0 => (sign * hx, sign * (u - hy)),
            _ => (-sign * (u - hx), sign * hy),
        };
        let (s, c) = self.yaw_rad.sin_cos();
        Point3::new(
            self.center[0] + c * lx - s * ly,
            self.center[1] + s * lx + c * ly,
            self.center[2] + z,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::texture::Texture;

    fn unit_box(yaw: f64) -> Solid {
        Solid {
            id: 1,
            kind: SolidKind::Furniture,
            center: [2.0, 0.0, 0.5],
            half_extents: [0.5, 0.25, 0.5],
            yaw_rad: yaw,
            texture: Texture::Chessboard {
                squares: [2, 2],
                square_m: 0.1,
            },
        }
    }

    #[test]
    fn ray_hits_the_near_face_at_the_right_distance() {
        let b = unit_box(0.0);
        let hit = b
            .intersect(
                &Point3::new(0.0, 0.0, 0.5),
                &Vector3::new(1.0, 0.0, 0.0),
                0.0,
                100.0,
            )
            .unwrap();
        assert!((hit.t - 1.5).abs() < 1e-12);
        assert!((hit.normal - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-12);
        assert!(b
            .intersect(
                &Point3::new(0.0, 1.0, 0.5),
                &Vector3::new(1.0, 0.0, 0.0),
                0.0,
                100.0
            )
            .is_none());
    }

    #[test]
    fn side_point_inverts_the_surface_coordinates() {
        for yaw in [0.0, 0.7, -2.1] {
            let b = unit_box(yaw);
            for (axis, sign) in [(0usize, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)] {
                let p = b.side_point(axis, sign, 0.13, 0.31);
                let mut n_local = [0.0; 3];
                n_local[axis] = sign;
                let (s, c) = yaw.sin_cos();
                let n = Vector3::new(
                    c * n_local[0] - s * n_local[1],
                    s * n_local[0] + c * n_local[1],
                    0.0,
                );
                let origin = p + n * 2.0;
                let hit = b.intersect(&origin, &(-n), 0.0, 10.0).unwrap();
                assert!((hit.t - 2.0).abs() < 1e-9, "axis {axis} sign {sign}");
                assert!((hit.uv[0] - 0.13).abs() < 1e-5 && (hit.uv[1] - 0.31).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn corners_of_a_turned_box_keep_their_extents() {
        let b = unit_box(0.9);
        let c = b.corners();
        assert!(((c[1] - c[0]).norm() - 1.0).abs() < 1e-12);
        assert!(((c[2] - c[0]).norm() - 0.5).abs() < 1e-12);
        assert!(((c[4] - c[0]).norm() - 1.0).abs() < 1e-12);
    }
}
