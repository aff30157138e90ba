//! Triangulation of a point seen from known camera poses: linear multi-view DLT on
//! undistorted normalized coordinates, then the checks a map builder filters with —
//! reprojection error in pixels, depth in front of every camera, and triangulation angle.
//!
//! Owns: point-from-views geometry. Never: feature matching or I/O.

use nalgebra::{Isometry3, Matrix4, Point2, Point3, Vector3, Vector4};

use crate::camera::PinholeCamera;

/// One view of a point: the camera, its pose and the pixel where the point was seen.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    /// Intrinsics.
    pub camera: &'a PinholeCamera,
    /// Pose (camera from world).
    pub camera_from_world: &'a Isometry3<f64>,
    /// Observed pixel.
    pub pixel: Point2<f64>,
}

/// Least-squares point of the views (DLT on normalized coordinates); None when degenerate.
pub fn triangulate(views: &[View<'_>]) -> Option<Point3<f64>> {
    if views.len() < 2 {
        return None;
    }
    // Accumulate AᵀA (4×4) instead of an explicit 2n×4 A: same minimizer, fixed size.
    let mut ata = Matrix4::<f64>::zeros();
    for v in views {
        let ray = v.camera.ray(&v.pixel);
        let (x, y) = (ray.x / ray.z, ray.y / ray.z);
        let p = v.camera_from_world.to_homogeneous();
        let (r0, r1, r2) = (p.row(0), p.row(1), p.row(2));
        for row in [r0 - r2 * x, r1 - r2 * y] {
            let a = Vector4::new(row[0], row[1], row[2], row[3]);
            ata += a * a.transpose();
        }
    }
    let eigen = ata.symmetric_eigen();
    let (k, _) = eigen
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let h = eigen.eigenvectors.column(k);
    if h[3].abs() < 1e-12 {
        return None;
    }
    Some(Point3::new(h[0] / h[3], h[1] / h[3], h[2] / h[3]))
}

/// Reprojection error of `point` in `view`, px; None when behind the camera.
pub fn reprojection_error(point: &Point3<f64>, view: &View<'_>) -> Option<f64> {
    let p = view.camera_from_world * point;
    if p.z <= 0.0 {
        return None;
    }
    view.camera.project(&p).map(|uv| (uv - view.pixel).norm())
}

/// Largest angle between the rays from the camera centres to `point`, degrees.
pub fn triangulation_angle_deg(point: &Point3<f64>, views: &[View<'_>]) -> f64 {
    let rays: Vec<Vector3<f64>> = views
        .iter()
        .map(|v| {
            let centre = v.camera_from_world.inverse().translation.vector;
            (point.coords - centre).normalize()
        })
        .collect();
    let mut best: f64 = 0.0;
    for i in 0..rays.len() {
        for j in i + 1..rays.len() {
            best = best.max(rays[i].dot(&rays[j]).clamp(-1.0, 1.0).acos());
        }
    }
    best.to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn three_views_recover_the_point_and_flag_errors() {
        let camera = PinholeCamera {
            distortion: [-0.1, 0.02, 0.001, 0.0, 0.0],
            ..PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0)
        };
        let point = Point3::new(0.3, -0.2, 5.0);
        let poses: Vec<Isometry3<f64>> = [-0.5, 0.0, 0.6]
            .iter()
            .map(|&x| {
                Isometry3::from_parts(
                    Translation3::new(-x, 0.1, 0.0),
                    UnitQuaternion::from_euler_angles(0.0, x * 0.05, 0.0),
                )
            })
            .collect();
        let views: Vec<View> = poses
            .iter()
            .map(|pose| View {
                camera: &camera,
                camera_from_world: pose,
                pixel: camera.project(&(pose * point)).unwrap(),
            })
            .collect();
        let p = triangulate(&views).unwrap();
        assert!((p - point).norm() < 1e-6, "{p}");
        assert!(views
            .iter()
            .all(|v| reprojection_error(&p, v).unwrap() < 1e-6));
        let angle = triangulation_angle_deg(&p, &views);
        assert!(
            (angle - (2.0 * (0.55f64 / 5.0).atan()).to_degrees()).abs() < 0.5,
            "{angle}"
        );
        let mut shifted = views[1];
        shifted.pixel.x += 3.0;
        assert!((reprojection_error(&p, &shifted).unwrap() - 3.0).abs() < 1e-6);
        assert!(triangulate(&views[..1]).is_none());
    }
}
