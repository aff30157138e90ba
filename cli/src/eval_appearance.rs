//! `evsbox eval appearance`: can what the box sees be found in the phone's image at all?
//! (issue #21 items 2–3). The physical envelope of cross-view matching, measured on the box's
//! own RGB frames and the phone's images with the survey's geometry as the judge, before any
//! claim about the optimizer.
//!
//! For every phone query and every person the box sees in its frame nearest the query time,
//! the box's crop of the person is matched against the phone's image where the person's
//! ground-truth box projects: ORB, XFeat by mutual nearest neighbours and XFeat by
//! LighterGlue, each on the raw crop and on the crop warped into the phone's view through a
//! vertical plane through the person facing the box (`view_warp`, the view normalization).
//! A match is *right* when the phone's keypoint lies within the tolerance of where the box
//! keypoint's ray, between where it enters and leaves the person's box, projects in the phone
//! (the person carried rigidly from the frame's time to the query's). The same test on a
//! random pixel of the same region gives the rate that chance reaches. Static surfaces (both
//! whole images, people left out) are judged by the epipolar curve of the ray between 0.3 and
//! 25 m.
//!
//! This needs the dataset's ground truth (`gt/objects.csv`, true phone poses): a synthetic
//! world. It does not touch the dynamic map, the depth stage or the optimizer: a pair not
//! found here cannot be found in service, and one found here still needs the depth of the
//! box's point to be any use.
//!
//! Owns: the judging, the binning and the table. Never: detecting, describing, matching or
//! warping (evsbox-vision does).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use evsbox_dataset::layout::{read_manifest, read_poses, ColmapCamera};
use evsbox_dataset::objects::{read_objects, ObjectRow};
use evsbox_static_map::build::load_rgb;
use evsbox_vision::backend::{choose_extractor, open_lighterglue, Preference};
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{
    rgb_to_gray, DescriptorMatcher, Descriptors, FeatureExtractor, Features, GrayImage,
    HammingMatcher, Keypoint, Match, OrbExtractor,
};
use evsbox_vision::lighterglue::{GlueSide, LighterGlueMatcher, MAX_KEYPOINTS};
use evsbox_vision::view_warp::{
    cut, grow, source_pixel, warp_through_plane, PixelRect, PlacedCamera, Plane, WarpedView,
};
use evsbox_vision::xfeat::CosineMatcher;

use crate::eval_crossview::{ray_angle_deg, ANGLE_EDGES_DEG, SCALE_EDGES};

/// How many ways of matching are measured.
pub const METHOD_COUNT: usize = 9;

/// The ways of matching measured, in the report's order: each detector on the raw crops,
/// with the box's crop warped into the phone's view (`+warp`), and with the phone's region
/// warped into the box's view (`+warp-to-box`: what the optimizer can do with the box's
/// descriptors as the mapserver holds them, without the box's image).
pub const METHODS: [&str; METHOD_COUNT] = [
    "orb",
    "orb+warp",
    "orb+warp-to-box",
    "xfeat",
    "xfeat+warp",
    "xfeat+warp-to-box",
    "xfeat+lighterglue",
    "xfeat+lighterglue+warp",
    "xfeat+lighterglue+warp-to-box",
];

/// Correspondences a query needs for a pose from the box's points (P_d).
pub const MIN_CORRESPONDENCES: usize = 12;

/// Knobs of the measurement.
#[derive(Debug, Clone)]
pub struct AppearanceSettings {
    /// A match is right within this distance in the phone's image, px.
    pub tolerance_px: f64,
    /// Where XFeat and LighterGlue are installed (`[features] models_dir`).
    pub models_dir: PathBuf,
    /// ONNX Runtime threads.
    pub intra_threads: usize,
    /// People covering fewer box pixels are left out (too small to describe).
    pub min_box_pixels: u32,
}

/// Matches found and how many were right, for one way of matching.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    /// Matches the matcher accepted.
    pub matches: usize,
    /// … of which right (the geometry agrees within the tolerance).
    pub right: usize,
    /// As many random phone pixels of the same regions, right by chance.
    pub chance: usize,
}

impl Counts {
    fn add(&mut self, other: Counts) {
        self.matches += other.matches;
        self.right += other.right;
        self.chance += other.chance;
    }
}

/// One bin of people seen by both: how many (person, query) views, and per method (in
/// [`METHODS`] order; None where the method could not run) what was matched.
#[derive(Debug, Clone, Serialize)]
pub struct Bin {
    /// E.g. "20–40°".
    pub label: String,
    /// (person, query) pairs in it.
    pub views: usize,
    /// Per method.
    pub methods: Vec<Option<Counts>>,
}

/// What `evsbox eval appearance` measured.
#[derive(Debug, Clone, Serialize)]
pub struct AppearanceReport {
    /// [`METHODS`].
    pub methods: Vec<String>,
    /// The right-match tolerance, px in the phone's image.
    pub tolerance_px: f64,
    /// Queries evaluated.
    pub queries: usize,
    /// (person, query) pairs: a person the box sees whose box projects into the phone.
    pub views: usize,
    /// By the angle between the box's and the phone's rays to the person's centre.
    pub by_angle: Vec<Bin>,
    /// By the phone's pixels per metre at the person over the box's.
    pub by_scale: Vec<Bin>,
    /// Per method: queries with at least [`MIN_CORRESPONDENCES`] right matches on people.
    pub queries_with_enough: Vec<Option<usize>>,
    /// Static surfaces, whole images with people left out, per raw method ("orb", "xfeat",
    /// "xfeat+lighterglue"; None where it could not run).
    pub static_surfaces: Vec<(String, Option<Counts>)>,
}

/// A person's upright box at one instant (gt/objects.csv).
#[derive(Debug, Clone, Copy)]
struct PersonBox {
    centre: Point3<f64>,
    half: Vector3<f64>,
    yaw: f64,
}

impl PersonBox {
    fn of(row: &ObjectRow) -> Self {
        Self {
            centre: Point3::from(row.center),
            half: Vector3::from(row.half),
            yaw: row.yaw_rad,
        }
    }

    fn world_from_local(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(self.centre.coords),
            UnitQuaternion::from_euler_angles(0.0, 0.0, self.yaw),
        )
    }

    fn corners(&self) -> Vec<Point3<f64>> {
        let pose = self.world_from_local();
        let mut out = Vec::with_capacity(8);
        for sx in [-1.0, 1.0] {
            for sy in [-1.0, 1.0] {
                for sz in [-1.0, 1.0] {
                    let local = Point3::new(sx * self.half.x, sy * self.half.y, sz * self.half.z);
                    out.push(pose * local);
                }
            }
        }
        out
    }

    /// Where the ray `origin + t·direction` enters and leaves the box (slabs, in the box's
    /// frame); None when it misses or the box is behind.
    fn ray_interval(&self, origin: &Point3<f64>, direction: &Vector3<f64>) -> Option<(f64, f64)> {
        let local_from_world = self.world_from_local().inverse();
        let o = local_from_world * origin;
        let d = local_from_world * direction;
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for axis in 0..3 {
            let (oa, da, h) = (o[axis], d[axis], self.half[axis]);
            if da.abs() < 1e-12 {
                if oa.abs() > h {
                    return None;
                }
                continue;
            }
            let (a, b) = ((-h - oa) / da, (h - oa) / da);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        (t0 < t1).then_some((t0, t1))
    }
}

/// Distance from `p` to the polyline through `points`.
fn polyline_distance(p: &Point2<f64>, points: &[Point2<f64>]) -> f64 {
    if points.len() == 1 {
        return (p - points[0]).norm();
    }
    points
        .windows(2)
        .map(|w| {
            let (a, b) = (w[0], w[1]);
            let ab = b - a;
            let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-12)).clamp(0.0, 1.0);
            (p - (a + ab * t)).norm()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Where the ray of box pixel `b` may land in the phone: the projections of its points at
/// `depths` (metres along the ray; those behind the phone dropped).
fn ray_in_phone(
    box_camera: &PlacedCamera<'_>,
    phone: &PlacedCamera<'_>,
    b: &Point2<f64>,
    depths: impl Iterator<Item = f64>,
) -> Vec<Point2<f64>> {
    let origin = Point3::from(box_camera.world_from_camera.translation.vector);
    let direction = box_camera.world_from_camera.rotation * box_camera.camera.ray(b);
    depths
        .filter_map(|t| phone.pixel(&(origin + direction * t)))
        .collect()
}

/// The judge of one person: a match (box pixel, phone pixel) is right when the phone pixel
/// lies within `tolerance` of the box ray's stretch inside the person's box.
fn right_on_person(
    box_camera: &PlacedCamera<'_>,
    phone: &PlacedCamera<'_>,
    person: &PersonBox,
    b: &Point2<f64>,
    p: &Point2<f64>,
    tolerance: f64,
) -> bool {
    let origin = Point3::from(box_camera.world_from_camera.translation.vector);
    let direction = box_camera.world_from_camera.rotation * box_camera.camera.ray(b);
    let Some((t0, t1)) = person.ray_interval(&origin, &direction) else {
        return false;
    };
    let line = ray_in_phone(
        box_camera,
        phone,
        b,
        (0..=24).map(|k| t0 + (t1 - t0) * k as f64 / 24.0),
    );
    !line.is_empty() && polyline_distance(p, &line) <= tolerance
}

/// The judge of a static match: the phone pixel within `tolerance` of the box ray's
/// epipolar curve between 0.3 and 25 m.
fn right_on_static(
    box_camera: &PlacedCamera<'_>,
    phone: &PlacedCamera<'_>,
    b: &Point2<f64>,
    p: &Point2<f64>,
    tolerance: f64,
) -> bool {
    let (near, far) = (0.3f64, 25.0f64);
    let line = ray_in_phone(
        box_camera,
        phone,
        b,
        (0..=96).map(|k| near * (far / near).powf(k as f64 / 96.0)),
    );
    !line.is_empty() && polyline_distance(p, &line) <= tolerance
}

/// Features of a region, with each keypoint's position in the full image.
struct RegionFeatures {
    /// Positions in the full image (source pixels for a warped region).
    full: Vec<Point2<f64>>,
    /// Keypoints in the region's own pixels (what LighterGlue reads).
    local: Vec<Keypoint>,
    descriptors: Descriptors,
    /// The region's size, px.
    size: (u32, u32),
}

impl RegionFeatures {
    fn keep(
        features: Features,
        size: (u32, u32),
        mut place: impl FnMut(&Keypoint) -> Option<Point2<f64>>,
    ) -> Self {
        let mut out = Self {
            full: Vec::new(),
            local: Vec::new(),
            descriptors: Descriptors::empty(features.descriptors.kind),
            size,
        };
        for (i, k) in features.keypoints.iter().enumerate() {
            if let Some(full) = place(k) {
                out.full.push(full);
                out.local.push(*k);
                out.descriptors.push(features.descriptors.get(i));
            }
            if out.local.len() >= MAX_KEYPOINTS {
                break;
            }
        }
        out
    }

    fn side(&self) -> GlueSide<'_> {
        GlueSide {
            keypoints: &self.local,
            descriptors: &self.descriptors,
            width: self.size.0,
            height: self.size.1,
        }
    }
}

fn inside(rect: PixelRect, p: &Point2<f64>) -> bool {
    p.x >= rect[0] as f64 && p.y >= rect[1] as f64 && p.x <= rect[2] as f64 && p.y <= rect[3] as f64
}

/// Extracts on `rect` of a gray image and keeps the keypoints inside `keep`.
fn region_features(
    extractor: &mut dyn FeatureExtractor,
    gray: &[u8],
    width: usize,
    rect: PixelRect,
    keep: PixelRect,
) -> anyhow::Result<RegionFeatures> {
    let (pixels, w, h) = cut(gray, width, rect);
    let features = extractor.extract(&GrayImage::new(w, h, &pixels)?)?;
    Ok(RegionFeatures::keep(features, (w as u32, h as u32), |k| {
        let full = Point2::new(rect[0] as f64 + k.x as f64, rect[1] as f64 + k.y as f64);
        inside(keep, &full).then_some(full)
    }))
}

/// The ways of matching that could be opened.
struct Matchers {
    orb: OrbExtractor,
    orb_whole: OrbExtractor,
    xfeat: Option<Box<dyn FeatureExtractor + Send>>,
    xfeat_whole: Option<Box<dyn FeatureExtractor + Send>>,
    glue: Option<LighterGlueMatcher>,
}

/// Features of a warped region: those whose neighbourhood came from the source and that lie
/// in `keep` (target pixels), each placed at `source(x, y)`, the source pixel it was drawn
/// from.
fn warped_features(
    extractor: &mut dyn FeatureExtractor,
    view: &WarpedView,
    keep: PixelRect,
    source: impl Fn(f64, f64) -> Option<Point2<f64>>,
) -> anyhow::Result<RegionFeatures> {
    let features = extractor.extract(&GrayImage::new(view.width, view.height, &view.pixels)?)?;
    Ok(RegionFeatures::keep(
        features,
        (view.width as u32, view.height as u32),
        |k| {
            let (x, y) = (k.x as f64, k.y as f64);
            let target = Point2::new(view.origin.0 as f64 + x, view.origin.1 as f64 + y);
            if !view.inside(x, y, 3) || !inside(keep, &target) {
                return None;
            }
            source(x, y)
        },
    ))
}

/// ORB and, where installed, XFeat, each with the first of its methods' slots.
fn slots<'a>(
    orb: (usize, &'a mut OrbExtractor),
    xfeat: (usize, &'a mut Option<Box<dyn FeatureExtractor + Send>>),
) -> [(usize, Option<&'a mut dyn FeatureExtractor>); 2] {
    [
        (orb.0, Some(orb.1 as &mut dyn FeatureExtractor)),
        (
            xfeat.0,
            xfeat
                .1
                .as_deref_mut()
                .map(|x| x as &mut dyn FeatureExtractor),
        ),
    ]
}

fn descriptor_matches(a: &RegionFeatures, b: &RegionFeatures) -> anyhow::Result<Vec<Match>> {
    if a.local.is_empty() || b.local.is_empty() {
        return Ok(Vec::new());
    }
    Ok(match a.descriptors.kind {
        evsbox_vision::features::DescriptorKind::Orb => {
            HammingMatcher::default().match_sets(&a.descriptors, &b.descriptors)?
        }
        kind => CosineMatcher::for_kind(kind).match_sets(&a.descriptors, &b.descriptors)?,
    })
}

fn glue_matches(
    glue: &mut LighterGlueMatcher,
    a: &RegionFeatures,
    b: &RegionFeatures,
) -> anyhow::Result<Vec<Match>> {
    if a.local.is_empty() || b.local.is_empty() {
        return Ok(Vec::new());
    }
    Ok(glue.match_sides(a.side(), b.side())?)
}

/// Judges `matches` of box features `a` into phone features `b`, and as many random pixels of
/// `phone_rect`.
fn judge(
    matches: &[Match],
    a: &RegionFeatures,
    b: &RegionFeatures,
    phone_rect: PixelRect,
    rng: &mut ChaCha8Rng,
    right: &dyn Fn(&Point2<f64>, &Point2<f64>) -> bool,
) -> Counts {
    let mut counts = Counts::default();
    for m in matches {
        let (pb, pp) = (a.full[m.query as usize], b.full[m.train as usize]);
        counts.matches += 1;
        counts.right += usize::from(right(&pb, &pp));
        let random = Point2::new(
            rng.random_range(phone_rect[0] as f64..=phone_rect[2] as f64),
            rng.random_range(phone_rect[1] as f64..=phone_rect[3] as f64),
        );
        counts.chance += usize::from(right(&pb, &random));
    }
    counts
}

/// Binned (person, query) views.
struct Bins {
    views: Vec<usize>,
    counts: Vec<[Option<Counts>; METHOD_COUNT]>,
}

impl Bins {
    fn new() -> Self {
        Self {
            views: vec![0; 5],
            counts: vec![[None; METHOD_COUNT]; 5],
        }
    }

    fn add(&mut self, bin: usize, per_method: &[Option<Counts>; METHOD_COUNT]) {
        self.views[bin] += 1;
        for (slot, counts) in self.counts[bin].iter_mut().zip(per_method) {
            if let Some(c) = counts {
                slot.get_or_insert_with(Counts::default).add(*c);
            }
        }
    }

    fn into_bins(self, label: impl Fn(usize) -> String) -> Vec<Bin> {
        (0..5)
            .map(|i| Bin {
                label: label(i),
                views: self.views[i],
                methods: self.counts[i].to_vec(),
            })
            .collect()
    }
}

fn bin_of(edges: &[f64; 6], value: f64) -> usize {
    (0..5)
        .find(|&i| value >= edges[i] && value < edges[i + 1])
        .unwrap_or(4)
}

/// One person in the box's frame nearest a query, and the phone as it stands relative to
/// them at the frame's time.
struct PersonView<'a> {
    person: PersonBox,
    box_rect: PixelRect,
    phone: PlacedCamera<'a>,
    phone_rect: PixelRect,
}

/// The person's envelope at `t_us`, interpolated between the rows that bracket it.
fn envelope_at(track: &[(u64, PersonBox)], t_us: u64) -> Option<PersonBox> {
    let after = track.iter().position(|(t, _)| *t >= t_us)?;
    if after == 0 {
        return (track[0].0 == t_us).then_some(track[0].1);
    }
    let ((ta, a), (tb, b)) = (track[after - 1], track[after]);
    let f = (t_us - ta) as f64 / (tb - ta).max(1) as f64;
    let mut dyaw = b.yaw - a.yaw;
    while dyaw > std::f64::consts::PI {
        dyaw -= std::f64::consts::TAU;
    }
    while dyaw < -std::f64::consts::PI {
        dyaw += std::f64::consts::TAU;
    }
    Some(PersonBox {
        centre: a.centre + (b.centre - a.centre) * f,
        half: a.half,
        yaw: a.yaw + dyaw * f,
    })
}

/// Measures the envelope over every session of `dataset` that has ground truth.
pub fn evaluate(dataset: &Path, settings: &AppearanceSettings) -> anyhow::Result<AppearanceReport> {
    let manifest = read_manifest(dataset)?;
    let calibration = evsbox_depth::load_calibration(&dataset.join(&manifest.calibration))?;
    let box_camera = PlacedCamera {
        camera: &calibration.rgb,
        world_from_camera: calibration.world_from_rgb(),
    };
    let box_centre = Point3::from(box_camera.world_from_camera.translation.vector);
    let open_xfeat = |budget: usize| {
        choose_extractor(
            Preference::XFeat,
            &settings.models_dir,
            budget,
            settings.intra_threads,
        )
        .ok()
        .map(|c| c.extractor)
    };
    let mut matchers = Matchers {
        orb: OrbExtractor::new(500)?,
        orb_whole: OrbExtractor::new(2000)?,
        xfeat: open_xfeat(1024),
        xfeat_whole: open_xfeat(2048),
        glue: open_lighterglue(&settings.models_dir, settings.intra_threads).ok(),
    };
    if matchers.xfeat.is_none() {
        eprintln!(
            "evsbox eval appearance: XFeat is not installed in {} (`evsbox models install xfeat`): its rows are left empty",
            settings.models_dir.display()
        );
    }
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let tolerance = settings.tolerance_px;
    let (mut by_angle, mut by_scale) = (Bins::new(), Bins::new());
    let mut queries_with_enough = [None::<usize>; METHOD_COUNT];
    let mut static_counts: [Option<Counts>; 3] = [None; 3];
    let (mut queries_done, mut views) = (0, 0);
    for session in &manifest.sessions {
        let dir = dataset.join(&session.dir);
        let objects_path = dir.join("gt").join("objects.csv");
        if !objects_path.is_file() {
            eprintln!(
                "evsbox eval appearance: {}: no gt/objects.csv, skipped",
                session.name
            );
            continue;
        }
        let rows = read_objects(&objects_path)?;
        let frames = evsbox_dataset::frames::read_index(&dir.join("rgb").join("frames.csv"))?;
        let mut by_frame: HashMap<u64, Vec<&ObjectRow>> = HashMap::new();
        let mut tracks: HashMap<u32, Vec<(u64, PersonBox)>> = HashMap::new();
        for row in &rows {
            by_frame.entry(row.frame_id).or_default().push(row);
            tracks
                .entry(row.object_id)
                .or_default()
                .push((row.t_us, PersonBox::of(row)));
        }
        for track in tracks.values_mut() {
            track.sort_by_key(|(t, _)| *t);
        }
        let phone_dir = dir.join("phone");
        let camera_path = phone_dir.join("camera.json");
        let colmap: ColmapCamera = serde_json::from_str(&std::fs::read_to_string(&camera_path)?)
            .with_context(|| format!("parsing {}", camera_path.display()))?;
        let phone_camera: PinholeCamera = crate::map::pinhole_of(&colmap, &camera_path)?;
        let queries = read_poses(&phone_dir.join("queries.csv"))?;
        for query in &queries {
            let Some(t_query) = query.timestamp_us else {
                continue;
            };
            // The box frame whose mid-exposure is nearest the query.
            let Some(frame) = frames
                .iter()
                .filter_map(|f| Some((f, f.event_t_us? + u64::from(f.exposure_us) / 2)))
                .min_by_key(|(_, t)| t.abs_diff(t_query))
                .map(|(f, _)| f)
            else {
                continue;
            };
            queries_done += 1;
            let (bw, bh, box_rgb) = load_rgb(&dir.join("rgb").join(&frame.file))?;
            let box_gray = rgb_to_gray(&box_rgb);
            let (pw, ph, phone_rgb) = load_rgb(&phone_dir.join(&query.name))?;
            let phone_gray = rgb_to_gray(&phone_rgb);
            let phone_at_query = PlacedCamera {
                camera: &phone_camera,
                world_from_camera: query.world_from_camera,
            };
            let people = by_frame.get(&frame.frame_id).cloned().unwrap_or_default();
            let mut person_views = Vec::new();
            for row in &people {
                let Some(bounds) = row.rgb.bounds else {
                    continue;
                };
                if row.rgb.pixels < settings.min_box_pixels {
                    continue;
                }
                let at_frame = PersonBox::of(row);
                // The phone relative to the person at the frame's time: the person's motion
                // from the frame to the query undone on the phone.
                let at_query = tracks
                    .get(&row.object_id)
                    .and_then(|t| envelope_at(t, t_query))
                    .unwrap_or(at_frame);
                let motion = at_query.world_from_local() * at_frame.world_from_local().inverse();
                let phone = PlacedCamera {
                    camera: &phone_camera,
                    world_from_camera: motion.inverse() * query.world_from_camera,
                };
                let corners: Option<Vec<Point2<f64>>> =
                    at_frame.corners().iter().map(|c| phone.pixel(c)).collect();
                let Some(corners) = corners else {
                    continue;
                };
                let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
                for c in &corners {
                    (x0, y0, x1, y1) = (x0.min(c.x), y0.min(c.y), x1.max(c.x), y1.max(c.y));
                }
                let (x0, y0) = (x0.max(0.0), y0.max(0.0));
                let (x1, y1) = (x1.min(pw as f64 - 1.0), y1.min(ph as f64 - 1.0));
                if x1 - x0 < 24.0 || y1 - y0 < 24.0 {
                    continue;
                }
                person_views.push(PersonView {
                    person: at_frame,
                    box_rect: bounds,
                    phone,
                    phone_rect: [x0 as u32, y0 as u32, x1 as u32, y1 as u32],
                });
            }
            let mut query_right = [None::<usize>; METHOD_COUNT];
            for view in &person_views {
                views += 1;
                let per_method = measure_person(
                    &mut matchers,
                    view,
                    &box_camera,
                    (&box_gray, bw, bh),
                    (&phone_gray, pw, ph),
                    tolerance,
                    &mut rng,
                )?;
                for (slot, c) in query_right.iter_mut().zip(&per_method) {
                    if let Some(c) = c {
                        *slot.get_or_insert(0) += c.right;
                    }
                }
                let phone_centre = Point3::from(view.phone.world_from_camera.translation.vector);
                let angle = ray_angle_deg(&box_centre, &phone_centre, &view.person.centre);
                let phone_px =
                    phone_camera.fx / (view.person.centre - phone_centre).norm().max(1e-3);
                let box_px =
                    calibration.rgb.fx / (view.person.centre - box_centre).norm().max(1e-3);
                by_angle.add(bin_of(&ANGLE_EDGES_DEG, angle), &per_method);
                by_scale.add(bin_of(&SCALE_EDGES, phone_px / box_px), &per_method);
            }
            for (slot, right) in queries_with_enough.iter_mut().zip(query_right) {
                if let Some(right) = right {
                    *slot.get_or_insert(0) += usize::from(right >= MIN_CORRESPONDENCES);
                }
            }
            let people_box: Vec<PixelRect> = people.iter().filter_map(|r| r.rgb.bounds).collect();
            let people_phone: Vec<PixelRect> = person_views.iter().map(|v| v.phone_rect).collect();
            let whole = measure_static(
                &mut matchers,
                &box_camera,
                &phone_at_query,
                (&box_gray, bw, bh, &people_box),
                (&phone_gray, pw, ph, &people_phone),
                tolerance,
                &mut rng,
            )?;
            for (slot, c) in static_counts.iter_mut().zip(whole) {
                if let Some(c) = c {
                    slot.get_or_insert_with(Counts::default).add(c);
                }
            }
        }
        eprintln!(
            "evsbox eval appearance: {}: {} queries, {views} people seen by both so far",
            session.name,
            queries.len()
        );
    }
    let angle_label = |i: usize| {
        format!(
            "{:.0}–{:.0}°",
            ANGLE_EDGES_DEG[i],
            ANGLE_EDGES_DEG[i + 1].min(180.0)
        )
    };
    let scale_label = |i: usize| {
        if SCALE_EDGES[i + 1].is_finite() {
            format!("{}–{}×", SCALE_EDGES[i], SCALE_EDGES[i + 1])
        } else {
            format!("≥ {}×", SCALE_EDGES[i])
        }
    };
    Ok(AppearanceReport {
        methods: METHODS.iter().map(|m| m.to_string()).collect(),
        tolerance_px: tolerance,
        queries: queries_done,
        views,
        by_angle: by_angle.into_bins(angle_label),
        by_scale: by_scale.into_bins(scale_label),
        queries_with_enough: queries_with_enough.to_vec(),
        static_surfaces: ["orb", "xfeat", "xfeat+lighterglue"]
            .iter()
            .map(|s| s.to_string())
            .zip(static_counts)
            .collect(),
    })
}

type Image<'a> = (&'a [u8], u32, u32);

/// Every method on one person.
fn measure_person(
    matchers: &mut Matchers,
    view: &PersonView<'_>,
    box_camera: &PlacedCamera<'_>,
    (box_gray, bw, bh): Image<'_>,
    (phone_gray, pw, ph): Image<'_>,
    tolerance: f64,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<[Option<Counts>; METHOD_COUNT]> {
    // Margins of real pixels around each region: ORB finds nothing within 31 px of a border.
    let box_region = grow(view.box_rect, 32, bw, bh);
    let phone_region = grow(view.phone_rect, 32, pw, ph);
    // The plane: upright through the person's centre, facing the box.
    let mut facing = box_camera.world_from_camera.translation.vector - view.person.centre.coords;
    facing.z = 0.0;
    let plane = Plane {
        point: view.person.centre,
        normal: facing.try_normalize(1e-9).unwrap_or(Vector3::x()),
    };
    let warped = warp_through_plane(
        box_gray,
        (bw as usize, bh as usize),
        view.box_rect,
        box_camera,
        &view.phone,
        phone_region,
        &plane,
    );
    let right = |b: &Point2<f64>, p: &Point2<f64>| {
        right_on_person(box_camera, &view.phone, &view.person, b, p, tolerance)
    };
    let mut out = [None; METHOD_COUNT];
    let mut glue = matchers.glue.as_mut();
    let extractors = slots((0, &mut matchers.orb), (3, &mut matchers.xfeat));
    for (slot, extractor) in extractors {
        let Some(extractor) = extractor else {
            continue;
        };
        let raw = region_features(extractor, box_gray, bw as usize, box_region, view.box_rect)?;
        let phone = region_features(
            extractor,
            phone_gray,
            pw as usize,
            phone_region,
            view.phone_rect,
        )?;
        // The warped crop's keypoints, kept where their neighbourhood came from the box's
        // crop, and placed at the box pixel they were drawn from.
        let normalized = warped
            .as_ref()
            .map(|w| {
                warped_features(extractor, w, view.phone_rect, |x, y| {
                    source_pixel(w, x, y, box_camera, &view.phone, &plane)
                })
            })
            .transpose()?;
        // The other way: the phone's region drawn as the box would see it, its keypoints
        // placed at the phone pixels they were drawn from.
        let to_box = warp_through_plane(
            phone_gray,
            (pw as usize, ph as usize),
            view.phone_rect,
            &view.phone,
            box_camera,
            box_region,
            &plane,
        );
        let phone_as_box = to_box
            .as_ref()
            .map(|w| {
                warped_features(extractor, w, view.box_rect, |x, y| {
                    source_pixel(w, x, y, &view.phone, box_camera, &plane)
                })
            })
            .transpose()?;
        let empty = || RegionFeatures {
            full: Vec::new(),
            local: Vec::new(),
            descriptors: Descriptors::empty(raw.descriptors.kind),
            size: (1, 1),
        };
        let normalized = normalized.unwrap_or_else(empty);
        let phone_as_box = phone_as_box.unwrap_or_else(empty);
        // Judged always as (box features, phone features): `full` is a box pixel on the
        // first side and a phone pixel on the second.
        let judge_pair =
            |m: &[Match], a: &RegionFeatures, b: &RegionFeatures, rng: &mut ChaCha8Rng| {
                judge(m, a, b, view.phone_rect, rng, &right)
            };
        out[slot] = Some(judge_pair(
            &descriptor_matches(&raw, &phone)?,
            &raw,
            &phone,
            rng,
        ));
        out[slot + 1] = Some(judge_pair(
            &descriptor_matches(&normalized, &phone)?,
            &normalized,
            &phone,
            rng,
        ));
        out[slot + 2] = Some(judge_pair(
            &descriptor_matches(&raw, &phone_as_box)?,
            &raw,
            &phone_as_box,
            rng,
        ));
        if slot == 3 {
            if let Some(glue) = glue.as_deref_mut() {
                out[6] = Some(judge_pair(
                    &glue_matches(glue, &raw, &phone)?,
                    &raw,
                    &phone,
                    rng,
                ));
                out[7] = Some(judge_pair(
                    &glue_matches(glue, &normalized, &phone)?,
                    &normalized,
                    &phone,
                    rng,
                ));
                out[8] = Some(judge_pair(
                    &glue_matches(glue, &raw, &phone_as_box)?,
                    &raw,
                    &phone_as_box,
                    rng,
                ));
            }
        }
    }
    Ok(out)
}

/// The raw methods on both whole images, people left out: static surfaces.
fn measure_static(
    matchers: &mut Matchers,
    box_camera: &PlacedCamera<'_>,
    phone: &PlacedCamera<'_>,
    (box_gray, bw, bh, box_people): (&[u8], u32, u32, &[PixelRect]),
    (phone_gray, pw, ph, phone_people): (&[u8], u32, u32, &[PixelRect]),
    tolerance: f64,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<[Option<Counts>; 3]> {
    let mut out = [None; 3];
    let whole = |extractor: &mut dyn FeatureExtractor,
                 gray: &[u8],
                 w: u32,
                 h: u32,
                 people: &[PixelRect]|
     -> anyhow::Result<RegionFeatures> {
        let features = extractor.extract(&GrayImage::new(w as usize, h as usize, gray)?)?;
        Ok(RegionFeatures::keep(features, (w, h), |k| {
            let p = Point2::new(k.x as f64, k.y as f64);
            (!people.iter().any(|r| inside(*r, &p))).then_some(p)
        }))
    };
    let right =
        |b: &Point2<f64>, p: &Point2<f64>| right_on_static(box_camera, phone, b, p, tolerance);
    let phone_rect = [0, 0, pw - 1, ph - 1];
    let extractors = slots((0, &mut matchers.orb_whole), (1, &mut matchers.xfeat_whole));
    for (slot, extractor) in extractors {
        let Some(extractor) = extractor else {
            continue;
        };
        let a = whole(extractor, box_gray, bw, bh, box_people)?;
        let b = whole(extractor, phone_gray, pw, ph, phone_people)?;
        out[slot] = Some(judge(
            &descriptor_matches(&a, &b)?,
            &a,
            &b,
            phone_rect,
            rng,
            &right,
        ));
        if slot == 1 {
            if let Some(glue) = matchers.glue.as_mut() {
                out[2] = Some(judge(
                    &glue_matches(glue, &a, &b)?,
                    &a,
                    &b,
                    phone_rect,
                    rng,
                    &right,
                ));
            }
        }
    }
    Ok(out)
}

/// The tables, for a terminal: one row per way of matching, one column per bin.
pub fn render(report: &AppearanceReport) -> String {
    let cell = |c: &Option<Counts>| match c {
        None => "—".to_string(),
        Some(c) if c.matches == 0 => "0".to_string(),
        Some(c) => format!(
            "{}/{} {:.0}% ({:.0}%)",
            c.right,
            c.matches,
            100.0 * c.right as f64 / c.matches as f64,
            100.0 * c.chance as f64 / c.matches as f64
        ),
    };
    let mut out = format!(
        "appearance envelope: {} queries, {} views of a person seen by the box and in the phone's view\n\
         each cell: right/matched, share right (share that random phone pixels reach); right = within {} px of where the box pixel's ray through the person projects\n",
        report.queries, report.views, report.tolerance_px
    );
    for (title, bins) in [
        ("ray angle", &report.by_angle),
        ("scale phone/box", &report.by_scale),
    ] {
        out += &format!("{title:<30}");
        for b in bins.iter() {
            out += &format!(" {:>22}", format!("{} ({})", b.label, b.views));
        }
        out += "\n";
        for (k, method) in report.methods.iter().enumerate() {
            out += &format!("{method:<30}");
            for b in bins.iter() {
                let c = if b.views == 0 {
                    "—".into()
                } else {
                    cell(&b.methods[k])
                };
                out += &format!(" {c:>22}");
            }
            out += "\n";
        }
    }
    out += &format!("queries with ≥ {MIN_CORRESPONDENCES} right matches on people:\n");
    for (m, n) in report.methods.iter().zip(&report.queries_with_enough) {
        match n {
            Some(n) => out += &format!("  {m:<30} {n}/{}\n", report.queries),
            None => out += &format!("  {m:<30} —\n"),
        }
    }
    out += "static surfaces (whole images, people left out):\n";
    for (m, c) in &report.static_surfaces {
        out += &format!("  {m:<30} {}\n", cell(c));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ray_through_a_box_enters_and_leaves_it_and_one_beside_it_misses() {
        let person = PersonBox {
            centre: Point3::new(0.0, 5.0, 0.9),
            half: Vector3::new(0.25, 0.16, 0.9),
            yaw: 0.0,
        };
        let origin = Point3::new(0.0, 0.0, 0.9);
        let (t0, t1) = person.ray_interval(&origin, &Vector3::y()).unwrap();
        assert!(
            (t0 - 4.84).abs() < 1e-9 && (t1 - 5.16).abs() < 1e-9,
            "{t0} {t1}"
        );
        assert!(person
            .ray_interval(&Point3::new(1.0, 0.0, 0.9), &Vector3::y())
            .is_none());
        // Turned a quarter: the long side now faces the ray.
        let turned = PersonBox {
            yaw: std::f64::consts::FRAC_PI_2,
            ..person
        };
        let (t0, _) = turned.ray_interval(&origin, &Vector3::y()).unwrap();
        assert!((t0 - 4.75).abs() < 1e-9, "{t0}");
    }

    #[test]
    fn interpolated_envelopes_and_polyline_distances() {
        let at = |x: f64, yaw: f64| PersonBox {
            centre: Point3::new(x, 0.0, 0.9),
            half: Vector3::new(0.25, 0.16, 0.9),
            yaw,
        };
        let track = vec![(100, at(0.0, 3.0)), (200, at(1.0, -3.0))];
        let mid = envelope_at(&track, 150).unwrap();
        assert!((mid.centre.x - 0.5).abs() < 1e-9);
        // The short way round through ±π.
        assert!(
            (mid.yaw.abs() - std::f64::consts::PI).abs() < 1e-2,
            "{}",
            mid.yaw
        );
        assert!(envelope_at(&track, 50).is_none() && envelope_at(&track, 250).is_none());
        let line = [Point2::new(0.0, 0.0), Point2::new(10.0, 0.0)];
        assert!((polyline_distance(&Point2::new(5.0, 3.0), &line) - 3.0).abs() < 1e-12);
        assert!((polyline_distance(&Point2::new(13.0, 4.0), &line) - 5.0).abs() < 1e-12);
    }
}
