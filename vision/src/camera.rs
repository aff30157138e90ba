//! Pinhole camera with Brown–Conrady distortion (OpenCV's k1, k2, p1, p2, k3), the model of
//! both box cameras and of most phone queries.
//!
//! Owns: projection and back-projection. Never: image I/O.

use nalgebra::{Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Intrinsics and distortion of a pinhole camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PinholeCamera {
    /// Image size, px.
    pub width: u32,
    /// Image size, px.
    pub height: u32,
    /// Focal length x, px.
    pub fx: f64,
    /// Focal length y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// k1, k2, p1, p2, k3 (`dist` in calibration files).
    #[serde(alias = "dist")]
    pub distortion: [f64; 5],
}

impl PinholeCamera {
    /// An undistorted camera.
    pub fn ideal(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            distortion: [0.0; 5],
        }
    }

    /// Projects a point in the camera frame (z forward); None behind the camera.
    pub fn project(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        if p.z <= 1e-9 {
            return None;
        }
        let (x, y) = (p.x / p.z, p.y / p.z);
        let [k1, k2, p1, p2, k3] = self.distortion;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        Some(Point2::new(self.fx * xd + self.cx, self.fy * yd + self.cy))
    }

    /// Unit viewing ray of pixel `uv` in the camera frame (distortion removed iteratively).
    pub fn ray(&self, uv: &Point2<f64>) -> Vector3<f64> {
        let xd = (uv.x - self.cx) / self.fx;
        let yd = (uv.y - self.cy) / self.fy;
        let (mut x, mut y) = (xd, yd);
        let [k1, k2, p1, p2, k3] = self.distortion;
        // Fixed-point iteration converges in a few steps for the mild distortion of these lenses.
        for _ in 0..20 {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
            let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
            let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
            x = (xd - dx) / radial;
            y = (yd - dy) / radial;
        }
        Vector3::new(x, y, 1.0).normalize()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_inverts_projection_with_distortion() {
        let mut camera = PinholeCamera::ideal(1280, 720, 900.0, 905.0, 640.0, 360.0);
        camera.distortion = [-0.12, 0.03, 0.001, -0.0005, 0.0];
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.35)] {
            let p = Point3::new(x, y, 1.0);
            let uv = camera.project(&p).unwrap();
            let ray = camera.ray(&uv);
            let expected = p.coords.normalize();
            assert!((ray - expected).norm() < 1e-9, "{ray} vs {expected}");
        }
        assert!(camera.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }
}
