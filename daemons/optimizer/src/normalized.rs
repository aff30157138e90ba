//! View-normalized matching of the box's objects (issue #21 item 2): the box's crop of a
//! tracked object, warped into the phone's estimated view through an upright plane through the
//! object, described there, and matched against the query's own features where the object
//! projects. Each match pairs a query keypoint (the phone's measurement) with the 3D point
//! where the box's ray of the matched crop pixel meets the object's plane (the box's).
//!
//! Why: the box sees a person at a quarter to a half of the phone's pixels per metre and from
//! another direction, and descriptors do not survive either: on the raw crops 0–2 % of the
//! matches are right. Warped into the phone's view first, 59–75 % are, within 40° of the
//! box's view (`evsbox eval appearance`, README "Cross-view matching").
//!
//! Owns: the warp of each crop into the phone, the matching inside the object's region and the
//! 3D points of the matches. Never: solving poses, and never the phone's image — it matches
//! the query features already extracted, so a pixel of a correspondence is always measured.

use nalgebra::{Isometry3, Matrix3, Point2, Point3, Vector3};

use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{
    DescriptorKind, DescriptorMatcher, Descriptors, FeatureError, FeatureExtractor, GrayImage,
    HammingMatcher, Keypoint, Match, MatchError,
};
use evsbox_vision::lighterglue::{GlueSide, LighterGlueMatcher, MAX_KEYPOINTS};
use evsbox_vision::view_warp::{
    cut, grow, shrink, shrink_camera, source_pixel, warp_through_plane, PlacedCamera, Plane,
};
use evsbox_vision::xfeat::CosineMatcher;

pub use evsbox_vision::object_crop::{crop_camera, ObjectCrop};

/// Knobs of the normalized search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalizedSettings {
    /// A match's query keypoint must lie within this of where the warp put the crop's
    /// keypoint once the object's common offset is taken off, px (the body's relief off the
    /// plane).
    pub max_shift_px: f64,
    /// The common offset itself may be at most this share of the image's larger side (the
    /// guess's error and the object's depth error).
    pub max_shift_fraction: f64,
    /// An object with fewer matches gives none (its common offset cannot be told).
    pub min_matches: usize,
    /// Crops whose warped region is smaller than this on a side are skipped, px.
    pub min_region_px: u32,
    /// Half the depth of a person along the box's ray, m: the plane stands at the object's
    /// middle, the surface the box sees is up to this in front of it (added to each point's
    /// variance along the ray).
    pub body_half_depth_m: f64,
    /// LighterGlue's smallest match probability.
    pub min_probability: f32,
    /// Half the width of the region searched on the object's plane, m (a person's
    /// shoulders, with the arms).
    pub object_half_width_m: f64,
    /// Half its height, m (a person stands about 1.75 m, the centre at half that).
    pub object_half_height_m: f64,
    /// The strongest this many keypoints of each side of an object go to the matcher
    /// (LighterGlue's cost grows with the square of it).
    pub max_keypoints: usize,
    /// An object whose region in the phone is longer than this on a side, px, is matched a
    /// whole factor smaller, the warped crop and the query's region alike (0: always at the
    /// phone's resolution). The box's crop holds a quarter to a half of the phone's pixels per
    /// metre, so at the phone's full resolution the warp only interpolates, while XFeat's and
    /// the warp's cost grow with the pixels.
    pub max_region_side_px: u32,
}

impl Default for NormalizedSettings {
    fn default() -> Self {
        Self {
            max_shift_px: 12.0,
            max_shift_fraction: 0.15,
            min_matches: 6,
            min_region_px: 24,
            body_half_depth_m: 0.15,
            min_probability: 0.2,
            object_half_width_m: 0.45,
            object_half_height_m: 1.0,
            max_keypoints: MAX_KEYPOINTS,
            max_region_side_px: 0,
        }
    }
}

/// One correspondence: a keypoint of the query image ↔ a 3D point with its covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalizedMatch {
    /// The query keypoint, px of the query image.
    pub pixel: Point2<f64>,
    /// The box's 3D point, world frame.
    pub point: Point3<f64>,
    /// Its covariance, m².
    pub covariance: Matrix3<f64>,
    /// The track it lies on.
    pub track_id: u64,
    /// The object's own position uncertainty, which all its points share, m².
    pub shared: Matrix3<f64>,
}

/// The upright plane through `crop`'s object that faces the box.
pub fn object_plane(crop: &ObjectCrop) -> Plane {
    let mut facing = crop.world_from_camera.translation.vector - crop.centre.coords;
    facing.z = 0.0;
    Plane {
        point: crop.centre,
        normal: facing.try_normalize(1e-9).unwrap_or_else(Vector3::x),
    }
}

/// Matches every crop into the query image seen from `world_from_camera` (P_s, or the
/// prior). The query side is described again inside each object's region: a whole image's
/// strongest keypoints go to its walls and furniture, and the person gets few (on the office
/// sessions, the right matches of `evsbox eval appearance` fell from 90 to 11 when the phone
/// side was the whole image's 1024 XFeat keypoints). `glue` matches XFeat sets when given,
/// mutual nearest neighbours otherwise.
#[allow(clippy::too_many_arguments)] // one query's inputs; a struct would only rename them
pub fn normalized_matches(
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
    query: &GrayImage<'_>,
    crops: &[ObjectCrop],
    extractor: &mut dyn FeatureExtractor,
    mut glue: Option<&mut LighterGlueMatcher>,
    settings: &NormalizedSettings,
) -> Result<Vec<NormalizedMatch>, FeatureError> {
    let phone = PlacedCamera {
        camera,
        world_from_camera: *world_from_camera,
    };
    let mut out = Vec::new();
    for crop in crops {
        let (cw, ch) = (crop.camera.width as usize, crop.camera.height as usize);
        // A crop that is not what it says is skipped, never read out of bounds.
        if cw == 0
            || ch == 0
            || crop.pixels.len() != cw * ch
            || !crop.centre.coords.iter().all(|v| v.is_finite())
        {
            continue;
        }
        let plane = object_plane(crop);
        let from = PlacedCamera {
            camera: &crop.camera,
            world_from_camera: crop.world_from_camera,
        };
        // Where the object lands in the phone: a person-sized upright rectangle on the plane
        // around its centre (the crop holds floor, wall and neighbours too, and warped whole
        // it can cover the phone's whole image). Points of it behind the phone are left out.
        let across = plane.normal.cross(&Vector3::z()).normalize();
        let (half_width, half_height) =
            (settings.object_half_width_m, settings.object_half_height_m);
        let corners: Vec<Point2<f64>> = (0..9)
            .filter_map(|k| {
                let (a, b) = ((k % 3) as f64 - 1.0, (k / 3) as f64 - 1.0);
                let p = crop.centre + across * (a * half_width) + Vector3::z() * (b * half_height);
                phone.pixel(&p)
            })
            .collect();
        if corners.len() < 4 {
            continue;
        }
        let margin = 16.0;
        let clamp_x = |v: f64| v.clamp(0.0, camera.width as f64 - 1.0);
        let clamp_y = |v: f64| v.clamp(0.0, camera.height as f64 - 1.0);
        let x0 = clamp_x(corners.iter().map(|c| c.x).fold(f64::MAX, f64::min) - margin);
        let x1 = clamp_x(corners.iter().map(|c| c.x).fold(f64::MIN, f64::max) + margin);
        let y0 = clamp_y(corners.iter().map(|c| c.y).fold(f64::MAX, f64::min) - margin);
        let y1 = clamp_y(corners.iter().map(|c| c.y).fold(f64::MIN, f64::max) + margin);
        let min = settings.min_region_px as f64;
        if x1 - x0 < min || y1 - y0 < min {
            continue;
        }
        // The working resolution: the phone's, or a whole factor below it for a large region.
        let factor = match settings.max_region_side_px {
            0 => 1,
            side => (((x1 - x0).max(y1 - y0) / f64::from(side)).ceil() as u32).max(1),
        };
        let f = f64::from(factor);
        let work_camera = shrink_camera(camera, factor);
        let work = PlacedCamera {
            camera: &work_camera,
            world_from_camera: *world_from_camera,
        };
        let to_work = |v: f64| ((v + 0.5) / f - 0.5).max(0.0) as u32;
        let region = [
            to_work(x0),
            to_work(y0),
            to_work(x1).min(work_camera.width - 1),
            to_work(y1).min(work_camera.height - 1),
        ];
        let Some(view) = warp_through_plane(
            &crop.pixels,
            (crop.camera.width as usize, crop.camera.height as usize),
            [0, 0, crop.camera.width - 1, crop.camera.height - 1],
            &from,
            &work,
            region,
            &plane,
        ) else {
            continue;
        };
        if view.width < 32 || view.height < 32 {
            continue;
        }
        let cap = settings.max_keypoints.min(MAX_KEYPOINTS);
        let warped = extractor.extract(&GrayImage::new(view.width, view.height, &view.pixels)?)?;
        // The crop's keypoints that saw no fill, with the crop pixel each came from.
        let mut crop_side = Side::new(warped.descriptors.kind, (view.width, view.height));
        for i in strongest_first(&warped.keypoints) {
            let k = &warped.keypoints[i];
            let (x, y) = (k.x as f64, k.y as f64);
            if !view.inside(x, y, 3) || crop_side.keypoints.len() >= cap {
                continue;
            }
            if let Some(source) = source_pixel(&view, x, y, &from, &work, &plane) {
                crop_side.push(*k, warped.descriptors.get(i), source);
            }
        }
        // The query's own keypoints inside the region, described on the region at the working
        // resolution (with a margin of real pixels: ORB finds nothing within 31 px of a
        // border).
        if query.width != camera.width as usize || query.height != camera.height as usize {
            return Err(FeatureError::Backend(format!(
                "query image {}×{} is not the camera's {}×{}",
                query.width, query.height, camera.width, camera.height
            )));
        }
        let grown = grow(region, 32, work_camera.width, work_camera.height);
        let full_rect = [
            grown[0] * factor,
            grown[1] * factor,
            (grown[2] + 1) * factor - 1,
            (grown[3] + 1) * factor - 1,
        ];
        let (pixels, gw, gh) = cut(query.pixels, query.width, full_rect);
        let (pixels, gw, gh) = shrink(&pixels, gw, gh, factor as usize);
        let described = extractor.extract(&GrayImage::new(gw, gh, &pixels)?)?;
        let mut query_side = Side::new(described.descriptors.kind, (view.width, view.height));
        let [rx0, ry0, rx1, ry1] = region.map(f64::from);
        for i in strongest_first(&described.keypoints) {
            let k = &described.keypoints[i];
            let (x, y) = (grown[0] as f64 + k.x as f64, grown[1] as f64 + k.y as f64);
            if x < rx0 || y < ry0 || x > rx1 || y > ry1 || query_side.keypoints.len() >= cap {
                continue;
            }
            let local = Keypoint {
                x: (x - rx0) as f32,
                y: (y - ry0) as f32,
                ..*k
            };
            // The pixel of the query image that the working pixel's block is centred on.
            let measured = Point2::new((x + 0.5) * f - 0.5, (y + 0.5) * f - 0.5);
            query_side.push(local, described.descriptors.get(i), measured);
        }
        if crop_side.keypoints.is_empty() || query_side.keypoints.is_empty() {
            continue;
        }
        let matches = match glue.as_deref_mut() {
            Some(glue) if query_side.descriptors.kind == DescriptorKind::XFeat => glue
                .assign(crop_side.glue(), query_side.glue())?
                .mutual_matches(settings.min_probability),
            _ => mutual(&crop_side.descriptors, &query_side.descriptors)
                .map_err(|e| FeatureError::Backend(e.to_string()))?,
        };
        let camera_centre = Point3::from(crop.world_from_camera.translation.vector);
        // The warp puts a right match where the query sees it, up to one offset for the whole
        // object: the guess's error and the object's depth error move every point alike (the
        // body's relief adds a few pixels). The median offset is that shift; a match far
        // from it is a wrong one. Offsets are in working pixels, the bounds in the phone's.
        let shift_of = |m: &Match| {
            let (c, q) = (m.query as usize, m.train as usize);
            nalgebra::Vector2::new(
                query_side.keypoints[q].x as f64 - crop_side.keypoints[c].x as f64,
                query_side.keypoints[q].y as f64 - crop_side.keypoints[c].y as f64,
            )
        };
        let median_of = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(0.0)
        };
        let common = nalgebra::Vector2::new(
            median_of(matches.iter().map(|m| shift_of(m).x).collect()),
            median_of(matches.iter().map(|m| shift_of(m).y).collect()),
        );
        let largest_shift = settings.max_shift_fraction * camera.width.max(camera.height) as f64;
        if matches.len() < settings.min_matches || common.norm() * f > largest_shift {
            continue;
        }
        let agreeing: Vec<&Match> = matches
            .iter()
            .filter(|m| (shift_of(m) - common).norm() * f <= settings.max_shift_px)
            .collect();
        let kept = agreeing.len();
        for m in agreeing {
            let c = m.query as usize;
            let q = m.train as usize;
            let Some(point) = from.onto_plane(&crop_side.source[c], &plane) else {
                continue;
            };
            // The body's depth off the plane along the ray, each point its own; and the
            // object's own uncertainty, which every point of the object shares: counted once
            // for the object, not once per point (n points with one shared error weigh as
            // one).
            let ray = (point - camera_centre).normalize();
            let depth = settings.body_half_depth_m;
            let covariance =
                crop.covariance * kept as f64 + ray * ray.transpose() * (depth * depth);
            out.push(NormalizedMatch {
                pixel: query_side.source[q],
                point,
                covariance,
                track_id: crop.track_id,
                shared: crop.covariance,
            });
        }
    }
    Ok(out)
}

/// Indices of `keypoints`, the strongest response first (ties in their order).
fn strongest_first(keypoints: &[Keypoint]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..keypoints.len()).collect();
    order.sort_by(|&a, &b| keypoints[b].response.total_cmp(&keypoints[a].response));
    order
}

/// One side of a match inside a region.
struct Side {
    keypoints: Vec<Keypoint>,
    descriptors: Descriptors,
    /// For the crop side, the crop pixel; for the query side, the query pixel.
    source: Vec<Point2<f64>>,
    size: (usize, usize),
}

impl Side {
    fn new(kind: DescriptorKind, size: (usize, usize)) -> Self {
        Self {
            keypoints: Vec::new(),
            descriptors: Descriptors::empty(kind),
            source: Vec::new(),
            size,
        }
    }

    fn push(&mut self, keypoint: Keypoint, descriptor: &[u8], source: Point2<f64>) {
        self.keypoints.push(keypoint);
        self.descriptors.push(descriptor);
        self.source.push(source);
    }

    fn glue(&self) -> GlueSide<'_> {
        GlueSide {
            keypoints: &self.keypoints,
            descriptors: &self.descriptors,
            width: self.size.0 as u32,
            height: self.size.1 as u32,
        }
    }
}

fn mutual(a: &Descriptors, b: &Descriptors) -> Result<Vec<Match>, MatchError> {
    match a.kind {
        DescriptorKind::Orb => HammingMatcher::default().match_sets(a, b),
        kind => CosineMatcher::for_kind(kind).match_sets(a, b),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_vision::features::OrbExtractor;
    use evsbox_vision::pose::level_camera;
    use nalgebra::{Translation3, UnitQuaternion};

    /// Blocks of random grey on the plane y = 4 within |x| < 0.4, 0 < z < 1.8 (a person's
    /// front, 8 cm blocks); a flat grey elsewhere.
    fn pattern(seed: u64) -> impl Fn(&Point3<f64>) -> u8 {
        move |p: &Point3<f64>| {
            if p.x.abs() > 0.4 || p.z < 0.0 || p.z > 1.8 {
                return 90;
            }
            let (i, j) = ((p.x / 0.08).floor() as i64, (p.z / 0.08).floor() as i64);
            let mut h = (i * 73_856_093) ^ (j * 19_349_663) ^ (seed as i64 * 83_492_791);
            h = h.wrapping_mul(0x5851_F42D_4C95_7F2D);
            ((h >> 40) & 0xff) as u8
        }
    }

    fn render(
        camera: &PinholeCamera,
        pose: &Isometry3<f64>,
        plane: &Plane,
        look: &dyn Fn(&Point3<f64>) -> u8,
    ) -> Vec<u8> {
        let placed = PlacedCamera {
            camera,
            world_from_camera: *pose,
        };
        evsbox_vision::view_warp::render_plane(&placed, plane, look)
    }

    struct Scene {
        box_camera: PinholeCamera,
        box_pose: Isometry3<f64>,
        phone_camera: PinholeCamera,
        phone_pose: Isometry3<f64>,
        wall: Plane,
    }

    /// The box 6 m back and high, the phone 2.5 m from the person and 25° off the box's
    /// direction: the phone sees the person at about twice the box's pixels per metre.
    fn scene() -> Scene {
        let box_camera = PinholeCamera::ideal(640, 480, 600.0, 600.0, 319.5, 239.5);
        let phone_camera = PinholeCamera::ideal(640, 480, 520.0, 520.0, 319.5, 239.5);
        let box_pose = level_camera(Vector3::new(0.3, -2.0, 1.2), 0.05);
        let phone_pose = level_camera(Vector3::new(1.1, 1.6, 0.9), 0.43);
        Scene {
            box_camera,
            box_pose,
            phone_camera,
            phone_pose,
            wall: Plane {
                point: Point3::new(0.0, 4.0, 0.9),
                normal: Vector3::new(0.0, -1.0, 0.0),
            },
        }
    }

    fn crop_from(scene: &Scene, look: &dyn Fn(&Point3<f64>) -> u8) -> ObjectCrop {
        let frame = render(&scene.box_camera, &scene.box_pose, &scene.wall, look);
        // The person's outline in the box, from its corners.
        let placed = PlacedCamera {
            camera: &scene.box_camera,
            world_from_camera: scene.box_pose,
        };
        let corners: Vec<Point2<f64>> = [(-0.4, 0.0), (0.4, 0.0), (-0.4, 1.8), (0.4, 1.8)]
            .iter()
            .filter_map(|&(x, z)| placed.pixel(&Point3::new(x, 4.0, z)))
            .collect();
        let x0 = corners.iter().map(|c| c.x).fold(f64::MAX, f64::min) as u32;
        let x1 = corners.iter().map(|c| c.x).fold(f64::MIN, f64::max) as u32;
        let y0 = corners.iter().map(|c| c.y).fold(f64::MAX, f64::min) as u32;
        let y1 = corners.iter().map(|c| c.y).fold(f64::MIN, f64::max) as u32;
        let rect = [x0, y0, x1, y1];
        let (pixels, _, _) = cut(&frame, 640, rect);
        ObjectCrop {
            track_id: 7,
            t_us: 0,
            camera: crop_camera(&scene.box_camera, rect),
            world_from_camera: scene.box_pose,
            pixels,
            // The depth stage's estimate: 0.2 m too far along the box's ray.
            centre: Point3::new(0.0, 4.2, 0.9),
            covariance: Matrix3::identity() * 0.01,
        }
    }

    fn phone_image(scene: &Scene) -> Vec<u8> {
        render(
            &scene.phone_camera,
            &scene.phone_pose,
            &scene.wall,
            &pattern(1),
        )
    }

    /// The matches of the scene's person from a guess 5 cm and 1° off, and how many of them
    /// are right.
    fn person_matches(settings: &NormalizedSettings) -> (Vec<NormalizedMatch>, usize) {
        let scene = scene();
        let mut orb = OrbExtractor::new(2000).unwrap();
        let image = phone_image(&scene);
        let query = GrayImage::new(640, 480, &image).unwrap();
        let crop = crop_from(&scene, &pattern(1));
        // The guess is 5 cm and 1° off the true pose.
        let guess = Isometry3::from_parts(
            Translation3::new(0.05, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 1f64.to_radians()),
        ) * scene.phone_pose;
        let found = normalized_matches(
            &scene.phone_camera,
            &guess,
            &query,
            std::slice::from_ref(&crop),
            &mut orb,
            None,
            settings,
        )
        .unwrap();
        // Right: the box's point, where the box's ray meets the person, seen from the true
        // pose within 3 px of the query keypoint.
        let truth = PlacedCamera {
            camera: &scene.phone_camera,
            world_from_camera: scene.phone_pose,
        };
        let box_placed = PlacedCamera {
            camera: &scene.box_camera,
            world_from_camera: scene.box_pose,
        };
        let right = found
            .iter()
            .filter(|m| {
                // The depth estimate put the plane 0.2 m too far: the true surface point is on
                // the same box ray, at the wall.
                let Some(box_pixel) = box_placed.pixel(&m.point) else {
                    return false;
                };
                let on_wall = box_placed.onto_plane(&box_pixel, &scene.wall).unwrap();
                truth
                    .pixel(&on_wall)
                    .is_some_and(|u| (u - m.pixel).norm() < 3.0)
            })
            .count();
        (found, right)
    }

    #[test]
    fn a_warped_crop_matches_where_the_phone_sees_the_person() {
        let (found, right) = person_matches(&NormalizedSettings::default());
        let scene = scene();
        assert!(found.len() >= 20, "{} matches", found.len());
        assert!(
            right as f64 >= 0.8 * found.len() as f64,
            "{right} of {} right",
            found.len()
        );
        // Each point carries the object's depth uncertainty once, not once per point.
        let ray = (found[0].point - Point3::from(scene.box_pose.translation.vector)).normalize();
        let along = (ray.transpose() * found[0].covariance * ray)[0];
        assert!(along > 0.01 * found.len() as f64 * 0.9, "{along}");
    }

    #[test]
    fn a_large_region_matched_at_a_lower_resolution_still_lands_on_the_person() {
        let (full, _) = person_matches(&NormalizedSettings::default());
        let (found, right) = person_matches(&NormalizedSettings {
            max_region_side_px: 240,
            ..NormalizedSettings::default()
        });
        // The person's region is 188 × 426 px: matched at half the phone's resolution, with
        // fewer keypoints, each measured pixel is still where the phone sees the point (3 px
        // of the phone's image). (ORB at a third finds 54, at a fifth none: its 31 px patch
        // needs the pixels.)
        assert!(
            found.len() >= 12,
            "{} matches ({} at full size)",
            found.len(),
            full.len()
        );
        assert!(found.len() < full.len(), "{} ≥ {}", found.len(), full.len());
        assert!(
            right as f64 >= 0.8 * found.len() as f64,
            "{right} of {} right",
            found.len()
        );
    }

    #[test]
    fn a_malformed_crop_is_skipped() {
        let scene = scene();
        let mut orb = OrbExtractor::new(2000).unwrap();
        let image = phone_image(&scene);
        let query = GrayImage::new(640, 480, &image).unwrap();
        let mut empty = crop_from(&scene, &pattern(1));
        empty.camera.width = 0;
        let mut short = crop_from(&scene, &pattern(1));
        short.pixels.truncate(10);
        let mut nowhere = crop_from(&scene, &pattern(1));
        nowhere.centre.x = f64::NAN;
        let found = normalized_matches(
            &scene.phone_camera,
            &scene.phone_pose,
            &query,
            &[empty, short, nowhere],
            &mut orb,
            None,
            &NormalizedSettings::default(),
        )
        .unwrap();
        assert!(found.is_empty());
    }

    #[test]
    fn another_persons_look_finds_nothing() {
        let scene = scene();
        let mut orb = OrbExtractor::new(2000).unwrap();
        let image = phone_image(&scene);
        let query = GrayImage::new(640, 480, &image).unwrap();
        // The crop shows a pattern the phone never sees there.
        let crop = crop_from(&scene, &pattern(2));
        let found = normalized_matches(
            &scene.phone_camera,
            &scene.phone_pose,
            &query,
            std::slice::from_ref(&crop),
            &mut orb,
            None,
            &NormalizedSettings::default(),
        )
        .unwrap();
        assert!(found.len() < 12, "{} matches", found.len());
    }
}
