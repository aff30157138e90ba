//! View normalization (issue #21 item 2): an image region of one camera redrawn as a second
//! camera would see it, through a plane in the world. A box's crop of a person, warped so,
//! shows the person at the phone's scale and from the phone's side of the plane, so that a
//! detector and a descriptor meet on the phone's image something it would have drawn itself.
//!
//! Each output pixel's ray meets the plane, and the meeting point is looked up in the source
//! image through its camera, distortion included: no homography is formed, so lens
//! distortion on either side is exact. The same mapping takes a keypoint found in the warped
//! image back to the source pixel it came from.
//!
//! Owns: the warp and its inverse for keypoints. Never: choosing the plane (the caller knows
//! what the region shows), detecting or matching.

use nalgebra::{Isometry3, Point2, Point3, Vector3};

use crate::camera::PinholeCamera;

/// A plane in the world: the points `x` with `normal · (x − point) = 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    /// A point on it, world frame.
    pub point: Point3<f64>,
    /// Its normal (any length but zero).
    pub normal: Vector3<f64>,
}

/// A camera placed in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlacedCamera<'a> {
    /// Its intrinsics.
    pub camera: &'a PinholeCamera,
    /// Its pose.
    pub world_from_camera: Isometry3<f64>,
}

impl PlacedCamera<'_> {
    /// Where the ray of pixel `uv` meets `plane`, in front of the camera; None when it runs
    /// parallel to it or meets it behind.
    pub fn onto_plane(&self, uv: &Point2<f64>, plane: &Plane) -> Option<Point3<f64>> {
        let origin = Point3::from(self.world_from_camera.translation.vector);
        let direction = self.world_from_camera.rotation * self.camera.ray(uv);
        let denominator = plane.normal.dot(&direction);
        if denominator.abs() < 1e-9 {
            return None;
        }
        let t = plane.normal.dot(&(plane.point - origin)) / denominator;
        (t > 1e-3).then(|| origin + direction * t)
    }

    /// The pixel of a world point; None behind the camera.
    pub fn pixel(&self, world: &Point3<f64>) -> Option<Point2<f64>> {
        self.camera
            .project(&(self.world_from_camera.inverse_transform_point(world)))
    }
}

/// An inclusive pixel rectangle [x0, y0, x1, y1].
pub type PixelRect = [u32; 4];

/// A source region redrawn in the target camera's pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct WarpedView {
    /// The target pixel of the warped image's top-left pixel.
    pub origin: (u32, u32),
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// Gray pixels, row-major; pixels that fall outside the source region hold the region's
    /// mean, so that the border of the valid area draws no strong edge.
    pub pixels: Vec<u8>,
    /// True where the pixel came from the source region.
    pub valid: Vec<bool>,
}

impl WarpedView {
    /// Share of valid pixels.
    pub fn coverage(&self) -> f64 {
        self.valid.iter().filter(|&&v| v).count() as f64 / self.valid.len().max(1) as f64
    }

    /// True when the warped pixel (x, y) and its neighbourhood of `margin` pixels all came
    /// from the source: a keypoint there saw no fill.
    pub fn inside(&self, x: f64, y: f64, margin: usize) -> bool {
        let (xi, yi) = (x.round() as i64, y.round() as i64);
        let m = margin as i64;
        for yy in yi - m..=yi + m {
            for xx in xi - m..=xi + m {
                if xx < 0 || yy < 0 || xx >= self.width as i64 || yy >= self.height as i64 {
                    return false;
                }
                if !self.valid[yy as usize * self.width + xx as usize] {
                    return false;
                }
            }
        }
        true
    }
}

/// Redraws `source` (gray, `source_size` = (width, height)) inside `source_rect` as the
/// `target` camera would see it through `plane`, over the target's `target_rect`.
///
/// Returns None when the rectangles are empty or nothing of the source lands in the target.
pub fn warp_through_plane(
    source: &[u8],
    source_size: (usize, usize),
    source_rect: PixelRect,
    from: &PlacedCamera<'_>,
    target: &PlacedCamera<'_>,
    target_rect: PixelRect,
    plane: &Plane,
) -> Option<WarpedView> {
    let (sw, sh) = source_size;
    if source.len() != sw * sh || sw == 0 || sh == 0 {
        return None;
    }
    let [sx0, sy0, sx1, sy1] = source_rect;
    let (sx1, sy1) = (sx1.min(sw as u32 - 1), sy1.min(sh as u32 - 1));
    let [tx0, ty0, tx1, ty1] = target_rect;
    if sx1 < sx0 || sy1 < sy0 || tx1 < tx0 || ty1 < ty0 {
        return None;
    }
    let mut sum = 0u64;
    for y in sy0..=sy1 {
        for x in sx0..=sx1 {
            sum += u64::from(source[y as usize * sw + x as usize]);
        }
    }
    let mean = (sum / (u64::from(sx1 - sx0 + 1) * u64::from(sy1 - sy0 + 1))) as u8;
    let (width, height) = ((tx1 - tx0 + 1) as usize, (ty1 - ty0 + 1) as usize);
    let mut pixels = vec![mean; width * height];
    let mut valid = vec![false; width * height];
    let sample = |x: f64, y: f64| -> f64 {
        // Bilinear; the caller keeps (x, y) within the source rectangle.
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(sw - 1), (y0 + 1).min(sh - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let at = |xx: usize, yy: usize| f64::from(source[yy * sw + xx]);
        (at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx) * (1.0 - fy)
            + (at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx) * fy
    };
    let mut any = false;
    for row in 0..height {
        for col in 0..width {
            let uv = Point2::new((tx0 as usize + col) as f64, (ty0 as usize + row) as f64);
            let Some(s) = target
                .onto_plane(&uv, plane)
                .and_then(|world| from.pixel(&world))
            else {
                continue;
            };
            if s.x < sx0 as f64 || s.y < sy0 as f64 || s.x > sx1 as f64 || s.y > sy1 as f64 {
                continue;
            }
            let k = row * width + col;
            pixels[k] = sample(s.x, s.y).round().clamp(0.0, 255.0) as u8;
            valid[k] = true;
            any = true;
        }
    }
    any.then_some(WarpedView {
        origin: (tx0, ty0),
        width,
        height,
        pixels,
        valid,
    })
}

/// The source pixel that the warped image's pixel (x, y) was drawn from (the inverse of the
/// warp for a keypoint): through `plane`, from `target` back into `from`.
pub fn source_pixel(
    view: &WarpedView,
    x: f64,
    y: f64,
    from: &PlacedCamera<'_>,
    target: &PlacedCamera<'_>,
    plane: &Plane,
) -> Option<Point2<f64>> {
    let uv = Point2::new(view.origin.0 as f64 + x, view.origin.1 as f64 + y);
    target
        .onto_plane(&uv, plane)
        .and_then(|world| from.pixel(&world))
}

/// The pixels of `rect` (inclusive, inside the image) of a gray image `width` wide, row by
/// row, with the rectangle's width and height.
pub fn cut(gray: &[u8], width: usize, rect: PixelRect) -> (Vec<u8>, usize, usize) {
    let [x0, y0, x1, y1] = rect.map(|v| v as usize);
    let (w, h) = (x1 - x0 + 1, y1 - y0 + 1);
    let mut out = Vec::with_capacity(w * h);
    for y in y0..=y1 {
        out.extend_from_slice(&gray[y * width + x0..=y * width + x1]);
    }
    (out, w, h)
}

/// A gray image `width` × `height` shrunk by a whole `factor`: each pixel the rounded mean of a
/// `factor × factor` block (pixel i covers pixels i·factor … i·factor + factor − 1), with the
/// new width and height; a border narrower than a block is left out. Factor 1 copies.
pub fn shrink(gray: &[u8], width: usize, height: usize, factor: usize) -> (Vec<u8>, usize, usize) {
    let f = factor.max(1);
    let (sw, sh) = (width / f, height / f);
    if f == 1 {
        return (gray[..width * height].to_vec(), width, height);
    }
    let mut small = Vec::with_capacity(sw * sh);
    let area = (f * f) as u32;
    for y in 0..sh {
        for x in 0..sw {
            let mut sum = 0u32;
            for dy in 0..f {
                let row = &gray[(y * f + dy) * width + x * f..][..f];
                sum += row.iter().map(|&v| u32::from(v)).sum::<u32>();
            }
            small.push(((sum + area / 2) / area) as u8);
        }
    }
    (small, sw, sh)
}

/// `camera` as [`shrink`] by `factor` sees it: the same rays through block-mean pixels.
pub fn shrink_camera(camera: &PinholeCamera, factor: u32) -> PinholeCamera {
    let f = f64::from(factor.max(1));
    PinholeCamera {
        width: camera.width / factor.max(1),
        height: camera.height / factor.max(1),
        fx: camera.fx / f,
        fy: camera.fy / f,
        cx: (camera.cx + 0.5) / f - 0.5,
        cy: (camera.cy + 0.5) / f - 0.5,
        ..*camera
    }
}

/// `rect` grown by `margin` on every side, within an image of `width` × `height`.
pub fn grow(rect: PixelRect, margin: u32, width: u32, height: u32) -> PixelRect {
    [
        rect[0].saturating_sub(margin),
        rect[1].saturating_sub(margin),
        (rect[2] + margin).min(width - 1),
        (rect[3] + margin).min(height - 1),
    ]
}

/// A textured plane as `camera` sees it: each pixel's ray meets `plane` and `look` gives the
/// grey there (0 where the ray misses it). The synthetic scene of the warp's own checks, the
/// optimizer's tests and its bench.
pub fn render_plane(
    camera: &PlacedCamera<'_>,
    plane: &Plane,
    look: &dyn Fn(&Point3<f64>) -> u8,
) -> Vec<u8> {
    let (w, h) = (camera.camera.width as usize, camera.camera.height as usize);
    let mut out = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            if let Some(p) = camera.onto_plane(&Point2::new(x as f64, y as f64), plane) {
                out[y * w + x] = look(&p);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::level_camera;

    /// A wall at y = 4 with a pattern that is a function of the wall's (x, z).
    fn wall_value(p: &Point3<f64>) -> u8 {
        let v = ((p.x * 7.0).sin() * (p.z * 5.0).cos() * 0.5 + 0.5) * 255.0;
        v.clamp(0.0, 255.0) as u8
    }

    fn render(camera: &PlacedCamera<'_>, plane: &Plane) -> Vec<u8> {
        render_plane(camera, plane, &wall_value)
    }

    #[test]
    fn a_warped_wall_looks_as_the_other_camera_sees_it_and_keypoints_map_back() {
        let mut box_camera = PinholeCamera::ideal(320, 240, 300.0, 300.0, 159.5, 119.5);
        box_camera.distortion = [-0.1, 0.02, 0.0, 0.0, 0.0];
        let phone_camera = PinholeCamera::ideal(240, 180, 250.0, 250.0, 119.5, 89.5);
        let wall = Plane {
            point: Point3::new(0.0, 4.0, 0.0),
            normal: Vector3::new(0.0, -1.0, 0.0),
        };
        let from = PlacedCamera {
            camera: &box_camera,
            world_from_camera: level_camera(Vector3::new(-1.0, 0.0, 1.5), -0.2),
        };
        let target = PlacedCamera {
            camera: &phone_camera,
            world_from_camera: level_camera(Vector3::new(1.0, 1.5, 1.2), 0.35),
        };
        let source = render(&from, &wall);
        let truth = render(&target, &wall);
        let view = warp_through_plane(
            &source,
            (320, 240),
            [0, 0, 319, 239],
            &from,
            &target,
            [10, 10, 229, 169],
            &wall,
        )
        .expect("the wall is seen by both");
        assert!(view.coverage() > 0.5, "coverage {}", view.coverage());
        let mut errors = Vec::new();
        for row in 0..view.height {
            for col in 0..view.width {
                if view.valid[row * view.width + col] {
                    let t = truth[(row + 10) * 240 + col + 10];
                    errors.push(
                        (f64::from(view.pixels[row * view.width + col]) - f64::from(t)).abs(),
                    );
                }
            }
        }
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        assert!(mean < 4.0, "mean grey difference {mean}");
        // A warped pixel goes back to the source pixel that sees the same wall point.
        let (x, y) = (100.0, 70.0);
        let s = source_pixel(&view, x, y, &from, &target, &wall).unwrap();
        let a = from.onto_plane(&s, &wall).unwrap();
        let b = target.onto_plane(&Point2::new(110.0, 80.0), &wall).unwrap();
        assert!((a - b).norm() < 1e-6, "{a} vs {b}");
        // Fill pixels are not "inside".
        assert!(!view.inside(-1.0, 5.0, 0));
    }

    #[test]
    fn a_shrunk_image_is_seen_by_the_shrunk_camera() {
        // A bright 3 × 3 block at full pixels 6–8: at a third it is the one pixel 2, and the
        // shrunk camera puts the block's centre ray there.
        let camera = PinholeCamera::ideal(20, 10, 50.0, 50.0, 9.5, 4.5);
        let mut gray = vec![10u8; 200];
        for y in 3..6 {
            for x in 6..9 {
                gray[y * 20 + x] = 250;
            }
        }
        let (small, w, h) = shrink(&gray, 20, 10, 3);
        assert_eq!((w, h), (6, 3));
        assert_eq!(small[w + 2], 250);
        assert_eq!(small.iter().filter(|&&v| v == 250).count(), 1);
        let shrunk = shrink_camera(&camera, 3);
        let ray = camera.ray(&Point2::new(7.0, 4.0));
        let seen = shrunk.project(&Point3::from(ray)).unwrap();
        assert!((seen - Point2::new(2.0, 1.0)).norm() < 1e-9, "{seen}");
        assert_eq!((shrunk.width, shrunk.height), (6, 3));
    }

    #[test]
    fn nothing_behind_or_outside_is_drawn() {
        let camera = PinholeCamera::ideal(64, 48, 60.0, 60.0, 31.5, 23.5);
        let wall = Plane {
            point: Point3::new(0.0, 4.0, 0.0),
            normal: Vector3::new(0.0, -1.0, 0.0),
        };
        let from = PlacedCamera {
            camera: &camera,
            world_from_camera: level_camera(Vector3::new(0.0, 0.0, 1.0), 0.0),
        };
        // The target looks away from the wall: its rays meet the plane behind it.
        let away = PlacedCamera {
            camera: &camera,
            world_from_camera: level_camera(Vector3::new(0.0, 0.0, 1.0), std::f64::consts::PI),
        };
        let source = vec![128u8; 64 * 48];
        assert!(warp_through_plane(
            &source,
            (64, 48),
            [0, 0, 63, 47],
            &from,
            &away,
            [0, 0, 63, 47],
            &wall
        )
        .is_none());
        assert!(warp_through_plane(
            &source,
            (64, 48),
            [10, 0, 5, 47],
            &from,
            &from,
            [0, 0, 63, 47],
            &wall
        )
        .is_none());
    }
}
