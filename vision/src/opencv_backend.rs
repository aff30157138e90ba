//! The OpenCV binding: the classical backend of every image operation that OpenCV does well
//! (features, blur, calibration). This release checks the binding and offers the blur that
//! preprocess compares itself with.
//!
//! Owns: conversions between evsbox buffers and OpenCV `Mat`s. Never: keeps Mats across calls.

use nalgebra::Point2;
use opencv::core::{Mat, Point2d, Size, Vector, BORDER_DEFAULT};
use opencv::prelude::*;

use crate::camera::{LensModel, PinholeCamera};

/// An OpenCV call failed.
#[derive(Debug, thiserror::Error)]
#[error("OpenCV: {0}")]
pub struct OpencvError(String);

impl From<opencv::Error> for OpencvError {
    fn from(e: opencv::Error) -> Self {
        Self(e.to_string())
    }
}

/// Version of the linked OpenCV library, e.g. "4.6.0".
pub fn opencv_version() -> String {
    format!(
        "{}.{}.{}",
        opencv::core::CV_VERSION_MAJOR,
        opencv::core::CV_VERSION_MINOR,
        opencv::core::CV_VERSION_REVISION
    )
}

/// Gaussian blur of a `width`×`height` f32 image with a `kernel`×`kernel` kernel (σ from the
/// kernel size, as OpenCV derives it), through OpenCV.
pub fn gaussian_blur_f32(
    image: &[f32],
    width: usize,
    height: usize,
    kernel: i32,
) -> Result<Vec<f32>, OpencvError> {
    if image.len() != width * height {
        return Err(OpencvError(format!(
            "image has {} values, {width}x{height} needs {}",
            image.len(),
            width * height
        )));
    }
    let flat = Mat::from_slice(image)?;
    let src = flat.reshape(1, height as i32)?;
    let mut dst = Mat::default();
    opencv::imgproc::gaussian_blur(
        &src,
        &mut dst,
        Size::new(kernel, kernel),
        0.0,
        0.0,
        BORDER_DEFAULT,
    )?;
    Ok(dst.data_typed::<f32>()?.to_vec())
}

/// OpenCV's camera matrix and distortion vector of `camera` (Brown–Conrady terms; see
/// [`pnp_inputs`] for a fisheye camera).
pub fn camera_matrices(camera: &PinholeCamera) -> opencv::Result<(Mat, Mat)> {
    let k = Mat::from_slice_2d(&[
        [camera.fx, 0.0, camera.cx],
        [0.0, camera.fy, camera.cy],
        [0.0, 0.0, 1.0],
    ])?;
    let d = Mat::from_slice(&camera.distortion)?.try_clone()?;
    Ok((k, d))
}

/// What OpenCV's PnP takes for `camera`'s pixels: the pixels, camera matrix and distortion
/// as they are for Brown–Conrady, or for a fisheye camera (a model OpenCV's PnP does not
/// know) the undistorted normalized coordinates with an identity matrix and no distortion.
pub fn pnp_inputs(
    camera: &PinholeCamera,
    pixels: Vector<Point2d>,
) -> opencv::Result<(Vector<Point2d>, Mat, Mat)> {
    if camera.model != LensModel::KannalaBrandt {
        let (k, d) = camera_matrices(camera)?;
        return Ok((pixels, k, d));
    }
    let normalized = pixels
        .iter()
        .map(|p| {
            let r = camera.ray(&Point2::new(p.x, p.y));
            Point2d::new(r.x / r.z.max(1e-9), r.y / r.z.max(1e-9))
        })
        .collect();
    let identity = PinholeCamera::ideal(camera.width, camera.height, 1.0, 1.0, 0.0, 0.0);
    let (k, d) = camera_matrices(&identity)?;
    Ok((normalized, k, d))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_of_an_impulse_is_the_binomial_kernel() {
        let mut image = vec![0.0f32; 7 * 7];
        image[3 * 7 + 3] = 16.0;
        let out = gaussian_blur_f32(&image, 7, 7, 3).unwrap();
        // 3×3 Gaussian with OpenCV's σ for ksize 3 is [1 2 1]ᵀ[1 2 1] / 16
        let expected = [
            (2, 2, 1.0),
            (2, 3, 2.0),
            (3, 3, 4.0),
            (4, 4, 1.0),
            (3, 4, 2.0),
        ];
        for (y, x, v) in expected {
            assert!(
                (out[y * 7 + x] - v).abs() < 1e-5,
                "({y},{x}) = {}",
                out[y * 7 + x]
            );
        }
        assert!(out[0].abs() < 1e-6);
        assert!(opencv_version().starts_with('4'));
        assert!(gaussian_blur_f32(&image, 6, 7, 3).is_err());
    }
}
