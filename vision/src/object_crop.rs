//! The box's view of one tracked object at one frame: its RGB crop, the camera of the crop
//! itself, and where the object stands (issue #21 item 2).
//!
//! The depth stage cuts these from the frames it places people in, the optimizer warps them
//! into the phone's view (`evsbox_optimizer::normalized`), and `evsbox eval
//! --view-normalization tracked` cuts them the same way from a recorded session.
//!
//! Owns: where a crop is cut, its size bound and the camera that goes with it. Never: keeping
//! crops (they are pictures of people: held in memory, briefly, never written) or matching.

use nalgebra::{Isometry3, Matrix3, Point2, Point3};

use crate::camera::PinholeCamera;
use crate::view_warp::{cut, shrink, shrink_camera};

/// The box's view of one tracked object at one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectCrop {
    /// The track.
    pub track_id: u64,
    /// The frame's time on the box clock, µs.
    pub t_us: u64,
    /// The box RGB camera of the crop itself: the frame's camera with its principal point moved
    /// by the crop's origin and the crop's size ([`crop_camera`]), scaled where the crop was
    /// shrunk to its pixel bound.
    pub camera: PinholeCamera,
    /// The box RGB camera's pose.
    pub world_from_camera: Isometry3<f64>,
    /// Gray pixels, `camera.width × camera.height`, row-major.
    pub pixels: Vec<u8>,
    /// Where the object stands: the median of its dynamic points, world frame.
    pub centre: Point3<f64>,
    /// The uncertainty of `centre` (the depth stage's, elongated along the box's ray), m².
    pub covariance: Matrix3<f64>,
}

/// `camera` cut to the pixel rectangle `[x0, y0, x1, y1]` (inclusive).
pub fn crop_camera(camera: &PinholeCamera, rect: [u32; 4]) -> PinholeCamera {
    PinholeCamera {
        width: rect[2] - rect[0] + 1,
        height: rect[3] - rect[1] + 1,
        cx: camera.cx - rect[0] as f64,
        cy: camera.cy - rect[1] as f64,
        ..*camera
    }
}

/// One RGB frame of the box, as crops are cut from it.
#[derive(Debug, Clone, Copy)]
pub struct CropFrame<'a> {
    /// Gray pixels, `camera.width × camera.height`, row-major.
    pub gray: &'a [u8],
    /// The box RGB camera at the frame's resolution.
    pub camera: &'a PinholeCamera,
    /// Its pose.
    pub world_from_camera: Isometry3<f64>,
    /// The frame's time on the box clock, µs.
    pub t_us: u64,
}

/// What a crop must have, and may take.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropLimits {
    /// Fewer dynamic points give no crop (the object's extent and centre are not known).
    pub min_points: usize,
    /// A larger crop is shrunk by a whole factor (block means) until it fits: a person near a
    /// sensor-resolution box would otherwise carry half a megapixel, and the phone, at a few
    /// hundred pixels a person, cannot use more.
    pub max_pixels: usize,
}

impl Default for CropLimits {
    fn default() -> Self {
        Self {
            min_points: 8,
            max_pixels: 256 * 256,
        }
    }
}

/// One dynamic point of a track: world position and its covariance's upper triangle (xx, xy,
/// xz, yy, yz, zz), as the depth stage publishes them.
pub type TrackPoint = ([f64; 3], [f32; 6]);

impl CropFrame<'_> {
    /// The crop of `track_id` from its dynamic points of this frame: the pixels around where
    /// they project, grown by a fifth of their extent on each side (the features lie inside the
    /// tracker's box, a little inside the person's outline). None for fewer than
    /// `limits.min_points` points in view, an extent under 8 px, or a frame whose pixels are
    /// not the camera's size.
    pub fn crop_of(
        &self,
        track_id: u64,
        points: &[TrackPoint],
        limits: &CropLimits,
    ) -> Option<ObjectCrop> {
        let (width, height) = (self.camera.width, self.camera.height);
        if width == 0
            || height == 0
            || self.gray.len() != width as usize * height as usize
            || points.len() < limits.min_points.max(1)
        {
            return None;
        }
        let camera_from_world = self.world_from_camera.inverse();
        let pixels: Vec<Point2<f64>> = points
            .iter()
            .filter_map(|(p, _)| self.camera.project(&(camera_from_world * Point3::from(*p))))
            .collect();
        if pixels.len() < limits.min_points {
            return None;
        }
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in &pixels {
            (x0, y0, x1, y1) = (x0.min(p.x), y0.min(p.y), x1.max(p.x), y1.max(p.y));
        }
        if x1 - x0 < 8.0 || y1 - y0 < 8.0 {
            return None;
        }
        let (gx, gy) = ((x1 - x0) / 5.0, (y1 - y0) / 5.0);
        let mut rect = [
            (x0 - gx).max(0.0) as u32,
            (y0 - gy).max(0.0) as u32,
            ((x1 + gx).max(0.0) as u32).min(width - 1),
            ((y1 + gy).max(0.0) as u32).min(height - 1),
        ];
        if rect[0] >= rect[2] || rect[1] >= rect[3] {
            return None;
        }
        // The smallest whole factor that brings the crop within its bound; the rectangle is
        // trimmed to a multiple of it so that the shrunk camera is exact.
        let area = |r: &[u32; 4]| ((r[2] - r[0] + 1) as usize) * ((r[3] - r[1] + 1) as usize);
        let mut factor = 1u32;
        while area(&rect) / (factor as usize * factor as usize) > limits.max_pixels.max(64) {
            factor += 1;
        }
        rect[2] -= (rect[2] - rect[0] + 1) % factor;
        rect[3] -= (rect[3] - rect[1] + 1) % factor;
        let (full, w, h) = cut(self.gray, width as usize, rect);
        let camera = crop_camera(self.camera, rect);
        let (pixels, _, _) = shrink(&full, w, h, factor as usize);
        let camera = shrink_camera(&camera, factor);
        let median = |axis: usize| {
            let mut v: Vec<f64> = points.iter().map(|(p, _)| p[axis]).collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let mut covariance = Matrix3::zeros();
        for (_, c) in points {
            covariance += crate::depth::from_upper_triangle(c);
        }
        covariance /= points.len() as f64;
        Some(ObjectCrop {
            track_id,
            t_us: self.t_us,
            camera,
            world_from_camera: self.world_from_camera,
            pixels,
            centre: Point3::new(median(0), median(1), median(2)),
            covariance,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::level_camera;
    use nalgebra::Vector3;

    fn points(n: usize, spread: f64) -> Vec<TrackPoint> {
        (0..n)
            .map(|k| {
                let s = -spread + 2.0 * spread * k as f64 / (n - 1) as f64;
                ([s, 4.0, s], [0.01, 0.0, 0.0, 0.01, 0.0, 0.01])
            })
            .collect()
    }

    #[test]
    fn a_crop_is_cut_around_its_tracks_points() {
        let camera = PinholeCamera::ideal(64, 48, 60.0, 60.0, 31.5, 23.5);
        let pose = level_camera(Vector3::zeros(), 0.0);
        let gray: Vec<u8> = (0..64 * 48).map(|i| (i % 251) as u8).collect();
        let frame = CropFrame {
            gray: &gray,
            camera: &camera,
            world_from_camera: pose,
            t_us: 5,
        };
        let crop = frame
            .crop_of(3, &points(10, 0.5), &CropLimits::default())
            .unwrap();
        assert_eq!((crop.track_id, crop.t_us), (3, 5));
        assert_eq!(
            crop.pixels.len(),
            (crop.camera.width * crop.camera.height) as usize
        );
        // The crop's camera sees its points where the frame's camera does, shifted, and its
        // pixels are the frame's there.
        let p = Point3::new(0.0, 4.0, 0.0);
        let in_frame = camera.project(&(pose.inverse() * p)).unwrap();
        let in_crop = crop.camera.project(&(pose.inverse() * p)).unwrap();
        let (dx, dy) = (in_frame.x - in_crop.x, in_frame.y - in_crop.y);
        assert!(
            dx > 0.0 && dy > 0.0 && (dx - dx.round()).abs() < 1e-9,
            "{dx} {dy}"
        );
        let (cx, cy) = (in_crop.x.round() as usize, in_crop.y.round() as usize);
        let (fx, fy) = (in_frame.x.round() as usize, in_frame.y.round() as usize);
        assert_eq!(
            crop.pixels[cy * crop.camera.width as usize + cx],
            gray[fy * 64 + fx]
        );
        assert!((crop.centre.x).abs() < 0.11 && (crop.centre.y - 4.0).abs() < 1e-9);
        // One point is too few.
        assert!(frame
            .crop_of(4, &points(10, 0.5)[..1], &CropLimits::default())
            .is_none());
    }

    #[test]
    fn a_large_crop_is_shrunk_and_its_camera_follows() {
        // A vertical gradient: a block mean of it is the value at the block's centre.
        let (w, h) = (400u32, 300u32);
        let camera = PinholeCamera::ideal(w, h, 200.0, 200.0, 199.5, 149.5);
        let pose = level_camera(Vector3::zeros(), 0.0);
        let gray: Vec<u8> = (0..w * h).map(|i| ((i / w) * 255 / h) as u8).collect();
        let frame = CropFrame {
            gray: &gray,
            camera: &camera,
            world_from_camera: pose,
            t_us: 0,
        };
        let limits = CropLimits {
            min_points: 8,
            max_pixels: 4000,
        };
        let crop = frame.crop_of(1, &points(12, 2.5), &limits).unwrap();
        let (cw, ch) = (crop.camera.width as usize, crop.camera.height as usize);
        assert!(cw * ch <= 4000, "{cw} × {ch}");
        assert!(cw * ch > 1000, "{cw} × {ch}: shrunk more than needed");
        assert_eq!(crop.pixels.len(), cw * ch);
        // A world point sits in the shrunk crop on the row whose grey is the frame's there.
        for z in [-0.8, 0.0, 0.9] {
            let p = pose.inverse() * Point3::new(0.3, 4.0, z);
            let (in_frame, in_crop) = (
                camera.project(&p).unwrap(),
                crop.camera.project(&p).unwrap(),
            );
            let frame_grey = gray[in_frame.y.round() as usize * w as usize];
            let crop_grey = crop.pixels[in_crop.y.round() as usize * cw];
            assert!(
                (frame_grey as i32 - crop_grey as i32).abs() <= 2,
                "z {z}: {frame_grey} in the frame, {crop_grey} in the crop"
            );
        }
    }

    #[test]
    fn a_frame_of_the_wrong_size_gives_no_crop() {
        let camera = PinholeCamera::ideal(64, 48, 60.0, 60.0, 31.5, 23.5);
        let gray = vec![0u8; 64 * 47];
        let frame = CropFrame {
            gray: &gray,
            camera: &camera,
            world_from_camera: level_camera(Vector3::zeros(), 0.0),
            t_us: 0,
        };
        assert!(frame
            .crop_of(1, &points(10, 0.5), &CropLimits::default())
            .is_none());
    }
}
