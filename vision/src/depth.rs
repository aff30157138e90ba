//! Depth of a moving object seen by the box, and its features in the map frame (paper §5.3,
//! equations 4–5). Three geometric sources, each with an uncertainty, fused by inverse
//! variance:
//! - **ground contact**: the ray through the bottom centre of the object's box meets the floor
//!   plane of the calibrated box↔map registration;
//! - **cross-modal stereo**: the event camera and the RGB camera are a calibrated stereo pair
//!   (a few cm apart). Events fire where the image changes, so the event counts of the box
//!   correlate with the RGB frame's change |I_t − I_{t−1}| once both are brought into one view:
//!   a plane sweep over depths (fronto-parallel planes of the event camera) scores that
//!   correlation (NCC) and keeps the best plane;
//! - **static map**: map points that project at the object's foot line give the depth of the
//!   surface it stands on (stairs, a platform, a floor that is not at z = 0).
//!
//! Owns: the math. Never: images as files, IPC, or a choice of which frame is processed.

use nalgebra::{Isometry3, Matrix3, Point2, Point3, Vector3};

use crate::camera::PinholeCamera;

/// Where a depth came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum DepthSource {
    /// Ray through the box's bottom centre meets the floor.
    GroundContact = 1,
    /// Event↔RGB plane sweep.
    Stereo = 2,
    /// Static map points at the foot line.
    StaticMap = 3,
    /// A depth network.
    Network = 4,
    /// Inverse-variance fusion of several.
    Fused = 5,
}

/// A depth along the event camera's optical axis (z), m, with its standard deviation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthEstimate {
    /// z of the object's visible surface in the event camera frame, m.
    pub depth_m: f64,
    /// One standard deviation, m.
    pub sigma_m: f64,
    /// Source.
    pub source: DepthSource,
}

/// Relative error of treating a person as a plane at the depth of their feet, on top of the
/// pixel error: half a body depth (≈ 0.15 m) at 5 m.
const PLANE_MODEL_RELATIVE_SIGMA: f64 = 0.03;

/// How far along `camera`'s ray through `pixel` (in camera units, `ray()`'s length) the world
/// plane z = `floor_z` lies; None when the ray does not reach it in front of the camera.
pub fn floor_along_ray(
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
    pixel: Point2<f64>,
    floor_z: f64,
) -> Option<f64> {
    let ray_world = world_from_camera.rotation * camera.ray(&pixel);
    let origin = world_from_camera.translation.vector;
    if ray_world.z.abs() < 1e-9 {
        return None;
    }
    let s = (floor_z - origin.z) / ray_world.z;
    (s > 0.0).then_some(s)
}

/// The image row of the point `height_m` above `point_world` (world z up), when it projects
/// above `below_row` (a camera looking down at an angle, as a box is installed; one looking
/// straight down has no such row).
pub fn row_above(
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
    point_world: Point3<f64>,
    height_m: f64,
    below_row: f64,
) -> Option<f64> {
    let head = point_world + Vector3::z() * height_m;
    camera
        .project(&(world_from_camera.inverse() * head))
        .map(|p| p.y)
        .filter(|&v| v < below_row)
}

/// Depth of the floor point under `pixel` (the bottom centre of an object's box): the ray meets
/// the world plane z = `floor_z`. `pixel_sigma` is the uncertainty of the box's bottom edge, px.
/// None when the ray does not reach the floor in front of the camera.
pub fn ground_contact(
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
    pixel: Point2<f64>,
    floor_z: f64,
    pixel_sigma: f64,
) -> Option<DepthEstimate> {
    let depth_at = |v: f64| -> Option<f64> {
        let at = Point2::new(pixel.x, v);
        floor_along_ray(camera, world_from_camera, at, floor_z).map(|s| s * camera.ray(&at).z)
    };
    let depth = depth_at(pixel.y)?;
    let lower = depth_at(pixel.y + pixel_sigma).unwrap_or(depth);
    let upper = depth_at(pixel.y - pixel_sigma).unwrap_or(depth * 4.0);
    let from_pixels = (upper - lower).abs() / 2.0;
    let sigma = from_pixels.hypot(PLANE_MODEL_RELATIVE_SIGMA * depth);
    Some(DepthEstimate {
        depth_m: depth,
        sigma_m: sigma,
        source: DepthSource::GroundContact,
    })
}

/// A single-channel f32 image borrowed for sampling.
#[derive(Debug, Clone, Copy)]
pub struct FloatImage<'a> {
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// Row-major values.
    pub values: &'a [f32],
}

/// An image the plane sweep can sample bilinearly.
pub trait Sampler {
    /// Value at pixel-centre coordinates; None outside.
    fn sample(&self, p: Point2<f64>) -> Option<f32>;
}

/// |current − previous| of two 8-bit frames, computed only where it is sampled (the sweep
/// reads a few thousand points of a megapixel frame).
#[derive(Debug, Clone, Copy)]
pub struct AbsDifference<'a> {
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// This frame.
    pub current: &'a [u8],
    /// The frame before.
    pub previous: &'a [u8],
}

fn bilinear(width: usize, height: usize, p: Point2<f64>, at: impl Fn(usize) -> f32) -> Option<f32> {
    let (x, y) = (p.x, p.y);
    if !(x >= 0.0 && y >= 0.0 && x <= (width - 1) as f64 && y <= (height - 1) as f64) {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let (ax, ay) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let top = at(y0 * width + x0) * (1.0 - ax) + at(y0 * width + x1) * ax;
    let bottom = at(y1 * width + x0) * (1.0 - ax) + at(y1 * width + x1) * ax;
    Some(top * (1.0 - ay) + bottom * ay)
}

impl Sampler for AbsDifference<'_> {
    fn sample(&self, p: Point2<f64>) -> Option<f32> {
        bilinear(self.width, self.height, p, |i| {
            (self.current[i] as f32 - self.previous[i] as f32).abs()
        })
    }
}

impl Sampler for FloatImage<'_> {
    fn sample(&self, p: Point2<f64>) -> Option<f32> {
        bilinear(self.width, self.height, p, |i| self.values[i])
    }
}

impl FloatImage<'_> {
    /// Bilinear sample at pixel-centre coordinates; None outside.
    pub fn sample(&self, p: Point2<f64>) -> Option<f32> {
        Sampler::sample(self, p)
    }
}

/// Settings of the plane sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepSettings {
    /// Nearest plane, m.
    pub min_depth_m: f64,
    /// Farthest plane, m.
    pub max_depth_m: f64,
    /// Planes, spaced evenly in inverse depth (even in disparity).
    pub planes: usize,
    /// Lowest correlation accepted.
    pub min_ncc: f64,
    /// Disparity uncertainty, px: the floor of the sweep's depth uncertainty.
    pub disparity_sigma_px: f64,
}

impl Default for SweepSettings {
    fn default() -> Self {
        Self {
            min_depth_m: 0.5,
            max_depth_m: 40.0,
            planes: 64,
            min_ncc: 0.3,
            disparity_sigma_px: 1.0,
        }
    }
}

fn ncc(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        ab += (x - ma) * (y - mb);
        aa += (x - ma) * (x - ma);
        bb += (y - mb) * (y - mb);
    }
    if aa <= 1e-12 || bb <= 1e-12 {
        0.0
    } else {
        ab / (aa * bb).sqrt()
    }
}

/// Cross-modal plane sweep: `samples` are event-camera pixels of the object with their event
/// counts (include empty pixels of the box: the contrast is what correlates), `rgb_change` the
/// RGB camera's |I_t − I_{t−1}|. Returns the depth of the best plane, its uncertainty from
/// the width of the correlation peak, or None when no plane correlates well enough.
pub fn stereo_sweep(
    event_camera: &PinholeCamera,
    rgb_camera: &PinholeCamera,
    rgb_from_event: &Isometry3<f64>,
    samples: &[(Point2<f64>, f32)],
    rgb_change: &dyn Sampler,
    settings: &SweepSettings,
) -> Option<DepthEstimate> {
    if samples.len() < 16 || settings.planes < 3 {
        return None;
    }
    // Rays scaled to z = 1, computed once (undistortion iterates).
    let rays: Vec<Vector3<f64>> = samples
        .iter()
        .map(|(p, _)| {
            let r = event_camera.ray(p);
            r / r.z
        })
        .collect();
    let events: Vec<f64> = samples.iter().map(|(_, c)| *c as f64).collect();
    let (near, far) = (1.0 / settings.min_depth_m, 1.0 / settings.max_depth_m);
    let mut scores = Vec::with_capacity(settings.planes);
    let mut picked_events = Vec::with_capacity(samples.len());
    let mut picked_change = Vec::with_capacity(samples.len());
    for k in 0..settings.planes {
        let inverse = near + (far - near) * k as f64 / (settings.planes - 1) as f64;
        let depth = 1.0 / inverse;
        picked_events.clear();
        picked_change.clear();
        for (ray, e) in rays.iter().zip(&events) {
            let in_rgb = rgb_from_event * Point3::from(ray * depth);
            if let Some(v) = rgb_camera
                .project(&in_rgb)
                .and_then(|q| rgb_change.sample(q))
            {
                picked_events.push(*e);
                picked_change.push(v as f64);
            }
        }
        let score = if picked_events.len() * 2 >= samples.len() {
            ncc(&picked_events, &picked_change)
        } else {
            f64::NEG_INFINITY
        };
        scores.push((depth, score));
    }
    let (best, &(depth, score)) = scores
        .iter()
        .enumerate()
        .max_by(|a, b| a.1 .1.total_cmp(&b.1 .1))?;
    // A peak on the first or last plane is the edge of the search, not a match.
    if score < settings.min_ncc || best == 0 || best + 1 == scores.len() {
        return None;
    }
    // The peak's half width: planes within 0.05 of the best score on either side.
    let within = |i: usize| scores[i].1 >= score - 0.05;
    let (mut low, mut high) = (best, best);
    while low > 0 && within(low - 1) {
        low -= 1;
    }
    while high + 1 < scores.len() && within(high + 1) {
        high += 1;
    }
    let step = |i: usize| {
        let j = if i + 1 < scores.len() { i + 1 } else { i - 1 };
        (scores[i].0 - scores[j].0).abs()
    };
    let spread = (scores[low].0 - scores[high].0).abs() / 2.0;
    // Never more certain than one pixel of disparity: σ_z = z² σ_d / (f b).
    let baseline = rgb_from_event.translation.vector.norm().max(1e-6);
    let disparity_floor =
        depth * depth * settings.disparity_sigma_px / (event_camera.fx * baseline);
    Some(DepthEstimate {
        depth_m: depth,
        sigma_m: spread.max(step(best) / 2.0).max(disparity_floor),
        source: DepthSource::Stereo,
    })
}

/// Depth of the surface an object stands on from static map points: `points` are the map
/// points in the event camera frame with their pixels; those within the box's columns and
/// within `band_px` of its bottom edge vote (median, spread from the median absolute
/// deviation). None with fewer than 3 points.
pub fn static_map_contact(
    points: &[(Point2<f64>, f64)],
    box_left: f64,
    box_right: f64,
    box_bottom: f64,
    band_px: f64,
) -> Option<DepthEstimate> {
    let mut depths: Vec<f64> = points
        .iter()
        .filter(|(p, z)| {
            *z > 0.0 && p.x >= box_left && p.x <= box_right && (p.y - box_bottom).abs() <= band_px
        })
        .map(|(_, z)| *z)
        .collect();
    if depths.len() < 3 {
        return None;
    }
    depths.sort_by(f64::total_cmp);
    let median = depths[depths.len() / 2];
    let mut deviations: Vec<f64> = depths.iter().map(|d| (d - median).abs()).collect();
    deviations.sort_by(f64::total_cmp);
    let mad = deviations[deviations.len() / 2] * 1.4826;
    Some(DepthEstimate {
        depth_m: median,
        sigma_m: (mad / (depths.len() as f64).sqrt()).hypot(PLANE_MODEL_RELATIVE_SIGMA * median),
        source: DepthSource::StaticMap,
    })
}

/// Inverse-variance fusion; estimates more than 3 σ (combined) from the most certain one are
/// left out as outliers. None for no input.
pub fn fuse(estimates: &[DepthEstimate]) -> Option<DepthEstimate> {
    let anchor = estimates
        .iter()
        .filter(|e| e.sigma_m > 0.0 && e.depth_m.is_finite())
        .min_by(|a, b| a.sigma_m.total_cmp(&b.sigma_m))?;
    let kept: Vec<&DepthEstimate> = estimates
        .iter()
        .filter(|e| {
            e.sigma_m > 0.0
                && (e.depth_m - anchor.depth_m).abs() <= 3.0 * e.sigma_m.hypot(anchor.sigma_m)
        })
        .collect();
    if kept.len() == 1 {
        return Some(*kept[0]);
    }
    let weight: f64 = kept.iter().map(|e| 1.0 / (e.sigma_m * e.sigma_m)).sum();
    let depth = kept
        .iter()
        .map(|e| e.depth_m / (e.sigma_m * e.sigma_m))
        .sum::<f64>()
        / weight;
    Some(DepthEstimate {
        depth_m: depth,
        sigma_m: (1.0 / weight).sqrt(),
        source: DepthSource::Fused,
    })
}

/// Equations 4–5 for a feature seen by the RGB camera on an object at depth `depth_m` of the
/// event camera: the RGB ray through `rgb_pixel` meets the plane z = depth of the event camera
/// frame; returns that point in the event camera frame. None when the ray is parallel to the
/// plane or meets it behind the camera.
pub fn point_on_depth_plane(
    rgb_camera: &PinholeCamera,
    event_from_rgb: &Isometry3<f64>,
    rgb_pixel: Point2<f64>,
    depth_m: f64,
) -> Option<Point3<f64>> {
    let origin = event_from_rgb.translation.vector;
    let direction = event_from_rgb.rotation * rgb_camera.ray(&rgb_pixel);
    if direction.z.abs() < 1e-9 {
        return None;
    }
    let s = (depth_m - origin.z) / direction.z;
    (s > 0.0).then(|| Point3::from(origin + direction * s))
}

/// Covariance (m², world frame) of a point at `point_camera` (camera frame) whose depth has
/// standard deviation `sigma_depth_m` and whose pixel has `sigma_px`: elongated along the
/// viewing ray, σ_ray = σ_depth / cos θ, and σ_lateral = range · σ_px / f across it — the
/// ellipse the cross-view optimizer weighs dynamic points with.
pub fn ray_covariance(
    world_from_camera: &Isometry3<f64>,
    point_camera: &Point3<f64>,
    sigma_depth_m: f64,
    sigma_px: f64,
    focal_px: f64,
) -> Matrix3<f64> {
    let range = point_camera.coords.norm().max(1e-9);
    let ray = point_camera.coords / range;
    let along = sigma_depth_m / ray.z.abs().max(1e-3);
    let across = range * sigma_px / focal_px.max(1e-9);
    let outer = ray * ray.transpose();
    let camera = outer * (along * along) + (Matrix3::identity() - outer) * (across * across);
    let r = world_from_camera.rotation.to_rotation_matrix();
    r.matrix() * camera * r.matrix().transpose()
}

/// The upper triangle (xx, xy, xz, yy, yz, zz) of a symmetric matrix, as DynamicFeature
/// carries it.
pub fn upper_triangle(m: &Matrix3<f64>) -> [f32; 6] {
    [
        m[(0, 0)] as f32,
        m[(0, 1)] as f32,
        m[(0, 2)] as f32,
        m[(1, 1)] as f32,
        m[(1, 2)] as f32,
        m[(2, 2)] as f32,
    ]
}

/// The symmetric matrix of an [`upper_triangle`] (xx, xy, xz, yy, yz, zz).
pub fn from_upper_triangle(t: &[f32; 6]) -> Matrix3<f64> {
    let [xx, xy, xz, yy, yz, zz] = t.map(f64::from);
    Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    /// A camera 3 m above the floor looking down at 30°, x right, y down, z forward.
    fn box_camera() -> (PinholeCamera, Isometry3<f64>) {
        let camera = PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0);
        // Camera axes in the world: x = world x, z = forward tilted down, y = down-ish.
        let pitch = 30f64.to_radians();
        let forward = Vector3::new(0.0, pitch.cos(), -pitch.sin());
        let right = Vector3::x();
        let down = forward.cross(&right);
        let rotation = nalgebra::Rotation3::from_basis_unchecked(&[right, down, forward]);
        let pose = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 3.0),
            UnitQuaternion::from_rotation_matrix(&rotation),
        );
        (camera, pose)
    }

    #[test]
    fn ground_contact_finds_the_floor_point_of_a_pixel() {
        let (camera, pose) = box_camera();
        let floor_point = Point3::new(0.7, 6.0, 0.0);
        let in_camera = pose.inverse() * floor_point;
        let pixel = camera.project(&in_camera).unwrap();
        let e = ground_contact(&camera, &pose, pixel, 0.0, 1.0).unwrap();
        assert!(
            (e.depth_m - in_camera.z).abs() < 1e-9,
            "{e:?} vs {}",
            in_camera.z
        );
        assert!(e.sigma_m > 0.03 * in_camera.z && e.sigma_m < 0.3, "{e:?}");
        // Above the horizon the ray never meets the floor.
        assert!(ground_contact(&camera, &pose, Point2::new(320.0, -400.0), 0.0, 1.0).is_none());
    }

    #[test]
    fn the_plane_sweep_recovers_the_depth_of_a_textured_object() {
        // Event and RGB cameras 0.2 m apart; an object at 3 m whose change pattern is a
        // pseudo-random texture seen by both.
        let event = PinholeCamera::ideal(320, 240, 250.0, 250.0, 160.0, 120.0);
        let rgb = PinholeCamera::ideal(320, 240, 260.0, 260.0, 158.0, 121.0);
        let rgb_from_event = Isometry3::translation(-0.2, 0.0, 0.0);
        let depth = 3.0;
        let texture = |x: f64, y: f64| {
            let v = ((x * 41.3).sin() * (y * 37.1).cos() + (x * 23.0 + y * 29.0).sin()) as f32;
            v.max(0.0)
        };
        let mut change = vec![0f32; 320 * 240];
        for v in 0..240 {
            for u in 0..320 {
                let r = rgb.ray(&Point2::new(u as f64, v as f64));
                // The RGB ray meets the plane z = 3 of the event frame (translation is along x).
                let p = r / r.z * depth + Vector3::new(0.2, 0.0, 0.0);
                change[v * 320 + u] = texture(p.x, p.y);
            }
        }
        let image = FloatImage {
            width: 320,
            height: 240,
            values: &change,
        };
        let mut samples = Vec::new();
        for v in (90..150).step_by(2) {
            for u in (130..190).step_by(2) {
                let r = event.ray(&Point2::new(u as f64, v as f64));
                let p = r / r.z * depth;
                samples.push((Point2::new(u as f64, v as f64), texture(p.x, p.y)));
            }
        }
        let e = stereo_sweep(
            &event,
            &rgb,
            &rgb_from_event,
            &samples,
            &image,
            &SweepSettings::default(),
        )
        .unwrap();
        assert!((e.depth_m - depth).abs() < 0.15, "{e:?}");
        assert!(e.sigma_m < 0.3, "{e:?}");
        // Unrelated change: no plane correlates.
        let noise: Vec<f32> = (0..320 * 240).map(|i| ((i * 7919) % 13) as f32).collect();
        let noise = FloatImage {
            values: &noise,
            ..image
        };
        assert!(stereo_sweep(
            &event,
            &rgb,
            &rgb_from_event,
            &samples,
            &noise,
            &SweepSettings::default()
        )
        .is_none());
    }

    #[test]
    fn static_map_points_at_the_foot_line_vote() {
        let points = vec![
            (Point2::new(100.0, 200.0), 5.0),
            (Point2::new(105.0, 203.0), 5.2),
            (Point2::new(110.0, 198.0), 4.9),
            (Point2::new(110.0, 120.0), 2.0), // on the body, not the foot line
            (Point2::new(300.0, 200.0), 9.0), // another column
        ];
        let e = static_map_contact(&points, 95.0, 115.0, 200.0, 5.0).unwrap();
        assert_eq!(e.depth_m, 5.0);
        assert!(static_map_contact(&points[..2], 95.0, 115.0, 200.0, 5.0).is_none());
    }

    #[test]
    fn fusion_weighs_by_inverse_variance_and_drops_outliers() {
        let a = DepthEstimate {
            depth_m: 4.0,
            sigma_m: 0.1,
            source: DepthSource::GroundContact,
        };
        let b = DepthEstimate {
            depth_m: 4.3,
            sigma_m: 0.3,
            source: DepthSource::Stereo,
        };
        let f = fuse(&[a, b]).unwrap();
        assert!((f.depth_m - 4.03).abs() < 1e-9, "{f:?}");
        assert!((f.sigma_m - (1.0f64 / (100.0 + 1.0 / 0.09)).sqrt()).abs() < 1e-12);
        let outlier = DepthEstimate {
            depth_m: 9.0,
            sigma_m: 0.2,
            source: DepthSource::StaticMap,
        };
        assert_eq!(fuse(&[a, outlier]).unwrap(), a);
        assert!(fuse(&[]).is_none());
    }

    #[test]
    fn back_projection_and_its_ray_shaped_covariance() {
        let rgb = PinholeCamera::ideal(320, 240, 250.0, 250.0, 160.0, 120.0);
        let event_from_rgb = Isometry3::translation(0.06, 0.0, 0.0);
        let truth = Point3::new(0.5, -0.2, 4.0); // event frame
        let pixel = rgb.project(&(event_from_rgb.inverse() * truth)).unwrap();
        let p = point_on_depth_plane(&rgb, &event_from_rgb, pixel, 4.0).unwrap();
        assert!((p - truth).norm() < 1e-9, "{p}");
        let cov = ray_covariance(&Isometry3::identity(), &truth, 0.4, 1.0, 250.0);
        let ray = truth.coords.normalize();
        let along = (ray.transpose() * cov * ray)[0];
        let across_dir = ray.cross(&Vector3::y()).normalize();
        let across = (across_dir.transpose() * cov * across_dir)[0];
        let expected_along = 0.4 / ray.z;
        assert!((along - expected_along * expected_along).abs() < 1e-9);
        let expected_across = truth.coords.norm() / 250.0;
        assert!((across - expected_across * expected_across).abs() < 1e-9);
        assert!(along > 100.0 * across, "elongated along the ray");
    }
}
