//! Pinhole camera with Brown–Conrady distortion (OpenCV's k1, k2, p1, p2, k3), the model of
//! both box cameras and of most phone queries, or with Kannala–Brandt equidistant fisheye
//! distortion (OpenCV's `cv::fisheye`, COLMAP's OPENCV_FISHEYE) for wide-angle lenses.
//!
//! Owns: projection and back-projection. Never: image I/O.

use nalgebra::{Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Which distortion model the five `distortion` terms are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LensModel {
    /// Brown–Conrady: k1 k2 p1 p2 k3 (OpenCV's default model; COLMAP's OPENCV).
    #[default]
    BrownConrady,
    /// Kannala–Brandt equidistant fisheye: θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸), the
    /// terms k1 k2 k3 k4 and a fifth of 0 (OpenCV's `cv::fisheye`; COLMAP's OPENCV_FISHEYE).
    KannalaBrandt,
}

impl LensModel {
    /// Its number where a message carries it (`evsbox_schemas::depth_to_optimizer`).
    pub fn as_u32(self) -> u32 {
        match self {
            Self::BrownConrady => 0,
            Self::KannalaBrandt => 1,
        }
    }

    /// The model of [`LensModel::as_u32`]'s number; None for any other.
    pub fn from_u32(value: u32) -> Option<Self> {
        match value {
            0 => Some(Self::BrownConrady),
            1 => Some(Self::KannalaBrandt),
            _ => None,
        }
    }
}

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
    /// What `distortion` means (files without it are Brown–Conrady).
    #[serde(default)]
    pub model: LensModel,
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
            model: LensModel::BrownConrady,
        }
    }

    /// Projects a point in the camera frame (z forward); None behind the camera.
    pub fn project(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        if p.z <= 1e-9 {
            return None;
        }
        let (x, y) = (p.x / p.z, p.y / p.z);
        if self.model == LensModel::KannalaBrandt {
            let [k1, k2, k3, k4, _] = self.distortion;
            let r = (x * x + y * y).sqrt();
            let theta = r.atan();
            let t2 = theta * theta;
            let theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))));
            let scale = if r > 1e-12 { theta_d / r } else { 1.0 };
            return Some(Point2::new(
                self.fx * x * scale + self.cx,
                self.fy * y * scale + self.cy,
            ));
        }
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
        if self.model == LensModel::KannalaBrandt {
            let [k1, k2, k3, k4, _] = self.distortion;
            let rd = (xd * xd + yd * yd).sqrt();
            if rd < 1e-12 {
                return Vector3::new(0.0, 0.0, 1.0);
            }
            // Newton on θ (1 + k1 θ² + …) = r_d, from θ = r_d; kept within the forward
            // hemisphere.
            let mut theta = rd.min(1.5);
            for _ in 0..20 {
                let t2 = theta * theta;
                let f = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - rd;
                let df = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)));
                if df.abs() < 1e-12 {
                    break;
                }
                theta = (theta - f / df).clamp(0.0, std::f64::consts::FRAC_PI_2 - 1e-6);
            }
            let s = theta.sin() / rd;
            return Vector3::new(xd * s, yd * s, theta.cos());
        }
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
    fn fisheye_ray_inverts_projection_out_to_wide_angles() {
        let camera = PinholeCamera {
            distortion: [-0.02, 0.004, -0.001, 0.0002, 0.0],
            model: LensModel::KannalaBrandt,
            ..PinholeCamera::ideal(1280, 960, 400.0, 401.0, 640.2, 479.6)
        };
        for (x, y) in [(0.0, 0.0), (0.1, -0.2), (1.5, 0.7), (-2.5, 2.0)] {
            let p = Point3::new(x, y, 1.0);
            let uv = camera.project(&p).unwrap();
            let ray = camera.ray(&uv);
            assert!(
                (ray - p.coords.normalize()).norm() < 1e-9,
                "{x} {y}: {ray:?}"
            );
        }
        // Equidistant: at 60° off-axis (no distortion terms) the image radius is f·π/3.
        let plain = PinholeCamera {
            model: LensModel::KannalaBrandt,
            ..PinholeCamera::ideal(1000, 1000, 300.0, 300.0, 500.0, 500.0)
        };
        let uv = plain.project(&Point3::new(3f64.sqrt(), 0.0, 1.0)).unwrap();
        assert!((uv.x - 500.0 - 300.0 * std::f64::consts::FRAC_PI_3).abs() < 1e-9);
    }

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
