//! The box's extrinsics from AprilTag 36h11 detections (paper §4.1.3): the RGB camera in the
//! event camera's frame from tags both cameras saw at the same moments (OpenCV's
//! `stereoCalibrate` with both intrinsics fixed, views that disagree with the others
//! rejected), and a camera's pose in the world from tags at known world poses (all frames of
//! a stationary box in one PnP).
//!
//! Owns: the solves and their residuals. Never: reads or writes files, detects tags.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point2, Point3};
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;

use crate::apriltag::{
    camera_from_tag, camera_matrices, isometry_of, reprojection_rms, tag_corners, TagDetection,
    TagError,
};
use crate::camera::PinholeCamera;
use crate::pnp::{solve_pnp, PnpSettings};

/// Why extrinsics could not be solved.
#[derive(Debug, thiserror::Error)]
pub enum ExtrinsicsError {
    /// Too few moments in which both cameras saw the same tag.
    #[error("both cameras saw a common tag in {found} view(s), at least {need} are needed: hold the blinking tag still at several places and angles in front of the box")]
    TooFewViews {
        /// Views with a common tag.
        found: usize,
        /// Needed.
        need: usize,
    },
    /// No tag of known world pose was seen.
    #[error("none of the tags of known world pose ({known:?}) was seen by the RGB camera: check the ids and that the tags are in view")]
    NoKnownTag {
        /// Tag ids whose world pose was given.
        known: Vec<u32>,
    },
    /// The world pose did not solve.
    #[error("the box's pose in the world did not solve: {0}")]
    Registration(String),
    /// Tag geometry failed.
    #[error(transparent)]
    Tag(#[from] TagError),
    /// OpenCV failed.
    #[error("OpenCV: {0}")]
    OpenCv(String),
}

fn cv(e: opencv::Error) -> ExtrinsicsError {
    ExtrinsicsError::OpenCv(e.to_string())
}

/// What each camera saw at one moment.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StereoTagView {
    /// Tags found by the event camera (in its blinking-pixel frame).
    pub event: Vec<TagDetection>,
    /// Tags found by the RGB camera.
    pub rgb: Vec<TagDetection>,
}

/// The event↔RGB extrinsics and how well they fit.
#[derive(Debug, Clone, PartialEq)]
pub struct EventRgbExtrinsics {
    /// RGB camera frame → event camera frame.
    pub event_from_rgb: Isometry3<f64>,
    /// RMS reprojection error over both cameras and the views used, px.
    pub rms_px: f64,
    /// Per input view: RMS of its tag corners in (event, RGB), None without a common tag.
    pub view_rms_px: Vec<Option<(f64, f64)>>,
    /// Views used.
    pub used: Vec<usize>,
    /// Views with a common tag rejected as outliers.
    pub rejected: Vec<usize>,
}

/// Knobs of the event↔RGB solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExtrinsicsSettings {
    /// Fewest views with a tag seen by both cameras.
    pub min_views: usize,
    /// A view whose worse camera's RMS exceeds this many times the median (and 1 px) is dropped.
    pub reject_factor: f64,
}

impl Default for ExtrinsicsSettings {
    fn default() -> Self {
        Self {
            min_views: 4,
            reject_factor: 3.0,
        }
    }
}

/// One (view, tag) both cameras saw.
struct Pair {
    view: usize,
    event: [Point2<f64>; 4],
    rgb: [Point2<f64>; 4],
}

fn pairs_of(views: &[StereoTagView]) -> Vec<Pair> {
    let mut pairs = Vec::new();
    for (view, v) in views.iter().enumerate() {
        for e in &v.event {
            if let Some(r) = v.rgb.iter().find(|r| r.id == e.id) {
                pairs.push(Pair {
                    view,
                    event: e.corners,
                    rgb: r.corners,
                });
            }
        }
    }
    pairs
}

fn points_f(points: &[Point2<f64>]) -> Vector<Point2f> {
    points
        .iter()
        .map(|p| Point2f::new(p.x as f32, p.y as f32))
        .collect()
}

/// Solves the RGB camera's pose in the event camera's frame from `views` of tags of side
/// `tag_size_m`, both cameras' intrinsics fixed.
pub fn solve_event_from_rgb(
    views: &[StereoTagView],
    tag_size_m: f64,
    event: &PinholeCamera,
    rgb: &PinholeCamera,
    settings: &ExtrinsicsSettings,
) -> Result<EventRgbExtrinsics, ExtrinsicsError> {
    let pairs = pairs_of(views);
    let mut views_with_pair: Vec<usize> = pairs.iter().map(|p| p.view).collect();
    views_with_pair.dedup();
    if views_with_pair.len() < settings.min_views {
        return Err(ExtrinsicsError::TooFewViews {
            found: views_with_pair.len(),
            need: settings.min_views,
        });
    }
    let mut used = views_with_pair.clone();
    let mut rejected = Vec::new();
    loop {
        let (pose, rms, per_pair) = stereo_solve(&pairs, &used, tag_size_m, event, rgb)?;
        // A view's error: the worse camera of its worst tag.
        let view_error = |v: usize| {
            per_pair
                .iter()
                .filter(|(i, _)| pairs[*i].view == v)
                .map(|(_, (e, r))| e.max(*r))
                .fold(0.0f64, f64::max)
        };
        let errors: Vec<f64> = used.iter().map(|&v| view_error(v)).collect();
        let mut sorted = errors.clone();
        sorted.sort_by(f64::total_cmp);
        let limit = (settings.reject_factor * sorted[sorted.len() / 2]).max(1.0);
        let worst = errors
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map(|(k, &e)| (k, e));
        match worst {
            Some((k, e)) if e > limit && used.len() > settings.min_views => {
                rejected.push(used.remove(k));
            }
            _ => {
                let mut view_rms_px = vec![None; views.len()];
                for &v in views_with_pair.iter() {
                    view_rms_px[v] =
                        Some(view_transfer_rms(&pairs, v, &pose, tag_size_m, event, rgb)?);
                }
                for &v in &used {
                    let own: Vec<(f64, f64)> = per_pair
                        .iter()
                        .filter(|(i, _)| pairs[*i].view == v)
                        .map(|(_, e)| *e)
                        .collect();
                    if !own.is_empty() {
                        let n = own.len() as f64;
                        view_rms_px[v] = Some((
                            (own.iter().map(|e| e.0 * e.0).sum::<f64>() / n).sqrt(),
                            (own.iter().map(|e| e.1 * e.1).sum::<f64>() / n).sqrt(),
                        ));
                    }
                }
                return Ok(EventRgbExtrinsics {
                    event_from_rgb: pose,
                    rms_px: rms,
                    view_rms_px,
                    used,
                    rejected,
                });
            }
        }
    }
}

/// One stereoCalibrate over the pairs of the views `used`: event_from_rgb, RMS, and per pair
/// (index into `pairs`) the RMS in (event, RGB).
#[allow(clippy::type_complexity)]
fn stereo_solve(
    pairs: &[Pair],
    used: &[usize],
    tag_size_m: f64,
    event: &PinholeCamera,
    rgb: &PinholeCamera,
) -> Result<(Isometry3<f64>, f64, Vec<(usize, (f64, f64))>), ExtrinsicsError> {
    let corners: Vector<Point3f> = tag_corners(tag_size_m)
        .iter()
        .map(|p| Point3f::new(p.x as f32, p.y as f32, p.z as f32))
        .collect();
    let chosen: Vec<usize> = (0..pairs.len())
        .filter(|&i| used.contains(&pairs[i].view))
        .collect();
    let mut object: Vector<Vector<Point3f>> = Vector::new();
    let mut event_points: Vector<Vector<Point2f>> = Vector::new();
    let mut rgb_points: Vector<Vector<Point2f>> = Vector::new();
    for &i in &chosen {
        object.push(corners.clone());
        event_points.push(points_f(&pairs[i].event));
        rgb_points.push(points_f(&pairs[i].rgb));
    }
    let (mut k1, mut d1) = camera_matrices(event)?;
    let (mut k2, mut d2) = camera_matrices(rgb)?;
    let mut r = Mat::default();
    let mut t = Mat::default();
    let mut e = Mat::default();
    let mut f = Mat::default();
    let mut per_view = Mat::default();
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        100,
        1e-9,
    )
    .map_err(cv)?;
    let rms = opencv::calib3d::stereo_calibrate_extended(
        &object,
        &event_points,
        &rgb_points,
        &mut k1,
        &mut d1,
        &mut k2,
        &mut d2,
        Size::new(event.width as i32, event.height as i32),
        &mut r,
        &mut t,
        &mut e,
        &mut f,
        &mut per_view,
        opencv::calib3d::CALIB_FIX_INTRINSIC,
        criteria,
    )
    .map_err(cv)?;
    // stereoCalibrate's R, T map the first camera's points into the second's.
    let rgb_from_event = isometry_of(&r, &t)?;
    let mut per_pair = Vec::with_capacity(chosen.len());
    for (k, &i) in chosen.iter().enumerate() {
        let at = |c: i32| per_view.at_2d::<f64>(k as i32, c).copied().map_err(cv);
        per_pair.push((i, (at(0)?, at(1)?)));
    }
    Ok((rgb_from_event.inverse(), rms, per_pair))
}

/// The RMS of view `v` under a given `event_from_rgb`: each tag posed in the event camera
/// and carried into the RGB camera (event RMS of the PnP, RGB RMS of the transfer).
fn view_transfer_rms(
    pairs: &[Pair],
    v: usize,
    event_from_rgb: &Isometry3<f64>,
    tag_size_m: f64,
    event: &PinholeCamera,
    rgb: &PinholeCamera,
) -> Result<(f64, f64), ExtrinsicsError> {
    let corners = tag_corners(tag_size_m);
    let (mut se, mut sr, mut n) = (0.0, 0.0, 0.0);
    for p in pairs.iter().filter(|p| p.view == v) {
        let detection = TagDetection {
            id: 0,
            corners: p.event,
        };
        let (event_from_tag, e_rms) = camera_from_tag(&detection, tag_size_m, event)?;
        let rgb_from_tag = event_from_rgb.inverse() * event_from_tag;
        let r_rms = reprojection_rms(rgb, &rgb_from_tag, &corners, &p.rgb);
        se += e_rms * e_rms;
        sr += r_rms * r_rms;
        n += 1.0;
    }
    Ok(((se / n).sqrt(), (sr / n).sqrt()))
}

/// A camera's pose in the world from tags at known world poses.
#[derive(Debug, Clone, PartialEq)]
pub struct TagRegistration {
    /// The camera in the world frame.
    pub world_from_camera: Isometry3<f64>,
    /// RMS reprojection error of the corners used, px.
    pub rms_px: f64,
    /// Tag ids used.
    pub tags: Vec<u32>,
    /// Corner observations used (4 per tag per frame).
    pub corners: usize,
    /// Position and orientation standard deviations of the pose (m, deg).
    pub accuracy: (f64, f64),
}

/// Solves a stationary camera's pose in the world from its `frames` of detections and
/// `world_from_tag` of tags of side `tag_size_m`: every known tag's corners of every frame go
/// into one PnP (RANSAC, then Levenberg–Marquardt), so frames average the corner noise.
pub fn register_with_tags(
    frames: &[Vec<TagDetection>],
    world_from_tag: &BTreeMap<u32, Isometry3<f64>>,
    tag_size_m: f64,
    camera: &PinholeCamera,
) -> Result<TagRegistration, ExtrinsicsError> {
    let corners = tag_corners(tag_size_m);
    let mut points: Vec<Point3<f64>> = Vec::new();
    let mut pixels: Vec<Point2<f64>> = Vec::new();
    let mut tags: Vec<u32> = Vec::new();
    for detection in frames.iter().flatten() {
        if let Some(pose) = world_from_tag.get(&detection.id) {
            for (c, uv) in corners.iter().zip(&detection.corners) {
                points.push(pose * c);
                pixels.push(*uv);
            }
            tags.push(detection.id);
        }
    }
    tags.sort_unstable();
    tags.dedup();
    if tags.is_empty() {
        return Err(ExtrinsicsError::NoKnownTag {
            known: world_from_tag.keys().copied().collect(),
        });
    }
    let settings = PnpSettings {
        min_inliers: 6,
        reprojection_px: 3.0,
        min_spread_px: 5.0,
        ..PnpSettings::default()
    };
    let solution = solve_pnp(camera, &points, &pixels, &settings)
        .map_err(|e| ExtrinsicsError::Registration(e.to_string()))?;
    Ok(TagRegistration {
        world_from_camera: solution.world_from_camera,
        rms_px: solution.rms_px,
        tags,
        corners: solution.inliers.len(),
        accuracy: crate::pnp::accuracy(&solution.covariance),
    })
}
