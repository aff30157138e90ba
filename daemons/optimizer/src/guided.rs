//! Guided matching of the dynamic layer: with a pose for the query (P_s, or the phone's own
//! VIO prior), a dynamic point can only match a query feature near where it projects. Matching
//! every dynamic point against the whole image instead finds "matches" to people the phone
//! does not even face (measured on the synthetic concourse: none of the dynamic matches was
//! within 8 px of its true projection, most lay behind the camera), which then poison P_d.
//!
//! The search radius of a point is 3 σ of its 3D covariance seen from the guess, plus a margin
//! for the guess's own error, capped; the best descriptor inside the radius must pass the
//! matcher's threshold and be clearly better than the second best (ratio test within the
//! window).
//!
//! With LighterGlue installed and `[optimizer] dynamic_matcher = "lighterglue"`, the points in
//! view are matched as one set by the learned matcher instead (`glued_matches`), still only
//! inside their windows.
//!
//! Owns: the guided search. Never: solves poses.

use nalgebra::{Isometry3, Point2};

use evsbox_vision::camera::PinholeCamera;
// Descriptor distance in 0..1 (ORB: Hamming bits / 256; XFeat: 1 − cosine similarity).
use evsbox_vision::features::normalized_distance as distance;
use evsbox_vision::features::{DescriptorKind, Descriptors, FeatureError, Keypoint};
use evsbox_vision::lighterglue::{GlueSide, LighterGlueMatcher};

use crate::layer::LayerPoints;

/// Knobs of the guided search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuidedSettings {
    /// Added to every radius for the guess's own error, px.
    pub margin_px: f64,
    /// Largest radius, px.
    pub max_radius_px: f64,
    /// Best / second-best distance inside the window must be below this.
    pub ratio: f32,
    /// 1-σ position error of the guess itself, m (a phone's prior; 0 for P_s, whose error
    /// the margin covers): widens each window by 3 σ seen at the point's depth.
    pub pose_sigma_m: f64,
    /// 1-σ orientation error of the guess, rad: widens each window by 3 σ · f.
    pub pose_sigma_rad: f64,
}

impl Default for GuidedSettings {
    fn default() -> Self {
        Self {
            margin_px: 12.0,
            max_radius_px: 80.0,
            ratio: 0.9,
            pose_sigma_m: 0.0,
            pose_sigma_rad: 0.0,
        }
    }
}

/// Largest accepted distance (the brute-force matchers' thresholds: 64 bits, similarity 0.82).
pub fn max_distance(kind: DescriptorKind) -> f32 {
    match kind {
        DescriptorKind::Orb => 64.0 / 256.0,
        DescriptorKind::XFeat | DescriptorKind::Sift => 1.0 - 0.82,
    }
}

/// Where point `t` of `layer` projects in the guessed camera and the radius of its search
/// window, px; None when it is behind the camera or outside the image.
fn search_window(
    camera: &PinholeCamera,
    camera_from_world: &Isometry3<f64>,
    layer: &LayerPoints,
    t: usize,
    settings: &GuidedSettings,
) -> Option<(Point2<f64>, f64)> {
    let in_camera = camera_from_world * layer.positions[t];
    if in_camera.z <= 0.1 {
        return None;
    }
    let u = camera.project(&in_camera)?;
    if u.x < 0.0 || u.y < 0.0 || u.x >= camera.width as f64 || u.y >= camera.height as f64 {
        return None;
    }
    let spread_m = layer.covariances[t]
        .symmetric_eigenvalues()
        .max()
        .max(0.0)
        .sqrt();
    let guess_px = camera.fx * (settings.pose_sigma_m / in_camera.z + settings.pose_sigma_rad);
    let radius = (3.0 * (camera.fx * spread_m / in_camera.z + guess_px) + settings.margin_px)
        .min(settings.max_radius_px);
    Some((u, radius))
}

/// (query index, layer index) pairs of `layer`'s points seen from `world_from_camera` by
/// `camera`, each matched only with query keypoints inside its search window.
pub fn guided_matches(
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
    keypoints: &[Point2<f64>],
    query: &Descriptors,
    layer: &LayerPoints,
    settings: &GuidedSettings,
) -> Vec<(u32, u32)> {
    let kind = query.kind;
    if layer.descriptors.kind != kind || query.len() != keypoints.len() {
        return Vec::new();
    }
    let camera_from_world = world_from_camera.inverse();
    let (w, h) = (camera.width as f64, camera.height as f64);
    // Keypoints by grid cell, so that a window visits only the cells it overlaps rather
    // than every keypoint of the query (this runs per dynamic point, per query).
    let cell = settings.max_radius_px.max(1.0);
    let columns = (w / cell).ceil().max(1.0) as usize;
    let rows = (h / cell).ceil().max(1.0) as usize;
    let cell_of = |v: f64, n: usize| ((v / cell).floor().max(0.0) as usize).min(n - 1);
    let mut grid: Vec<Vec<usize>> = vec![Vec::new(); columns * rows];
    for (q, k) in keypoints.iter().enumerate() {
        grid[cell_of(k.y, rows) * columns + cell_of(k.x, columns)].push(q);
    }
    let mut nearby: Vec<usize> = Vec::new();
    let mut best_for_query: Vec<Option<(f32, u32)>> = vec![None; keypoints.len()];
    for t in 0..layer.positions.len() {
        let Some((u, radius)) = search_window(camera, &camera_from_world, layer, t, settings)
        else {
            continue;
        };
        nearby.clear();
        for r in cell_of(u.y - radius, rows)..=cell_of(u.y + radius, rows) {
            for c in cell_of(u.x - radius, columns)..=cell_of(u.x + radius, columns) {
                nearby.extend_from_slice(&grid[r * columns + c]);
            }
        }
        // Query order, as a scan of all keypoints would visit them (ties keep the first).
        nearby.sort_unstable();
        let (mut best, mut second) = ((f32::MAX, usize::MAX), f32::MAX);
        for &q in &nearby {
            if (keypoints[q] - u).norm_squared() > radius * radius {
                continue;
            }
            // A lifelong map's point is as close as its nearest appearance.
            let d = layer
                .descriptor_sets()
                .map(|set| distance(kind, query.get(q), set.get(t)))
                .fold(f32::MAX, f32::min);
            if d < best.0 {
                second = best.0;
                best = (d, q);
            } else if d < second {
                second = d;
            }
        }
        if best.1 == usize::MAX || best.0 > max_distance(kind) {
            continue;
        }
        if second < f32::MAX && best.0 >= settings.ratio * second {
            continue;
        }
        // One point per query feature: the closest descriptor wins.
        let slot = &mut best_for_query[best.1];
        if slot.is_none_or(|(d, _)| best.0 < d) {
            *slot = Some((best.0, t as u32));
        }
    }
    best_for_query
        .iter()
        .enumerate()
        .filter_map(|(q, m)| m.map(|(_, t)| (q as u32, t)))
        .collect()
}

/// Most dynamic points handed to LighterGlue per query, the most certain first. Its cost grows
/// with M × N (about 0.2 s for 1024 × 1024 on two cores), but it needs the whole set around a
/// point as context: cut to 384 points and 768 keypoints, a turned view's right matches fell
/// from 225 to 99 (`tests/lighterglue_e2e.rs`).
pub const GLUE_MAX_POINTS: usize = 1024;
/// Most query keypoints handed to it: those inside some point's search window, strongest
/// first (the extractor's order).
pub const GLUE_MAX_KEYPOINTS: usize = 1024;

/// As [`guided_matches`], with LighterGlue in place of the descriptor distance: the dynamic
/// points in view, placed where the guess projects them, are matched as one set against the
/// query keypoints inside their windows, so the matcher sees both the descriptors and how the
/// points lie relative to each other; a match counts only inside its point's window. Both
/// layers must hold XFeat descriptors (otherwise nothing matches, as in `guided_matches`).
pub fn glued_matches(
    camera: &PinholeCamera,
    world_from_camera: &Isometry3<f64>,
    keypoints: &[Point2<f64>],
    query: &Descriptors,
    layer: &LayerPoints,
    settings: &GuidedSettings,
    glue: &mut LighterGlueMatcher,
) -> Result<Vec<(u32, u32)>, FeatureError> {
    if layer.descriptors.kind != DescriptorKind::XFeat
        || query.kind != DescriptorKind::XFeat
        || query.len() != keypoints.len()
    {
        return Ok(Vec::new());
    }
    let camera_from_world = world_from_camera.inverse();
    let mut windows: Vec<(usize, Point2<f64>, f64)> = (0..layer.positions.len())
        .filter_map(|t| {
            search_window(camera, &camera_from_world, layer, t, settings).map(|(u, r)| (t, u, r))
        })
        .collect();
    windows.sort_by(|a, b| a.2.total_cmp(&b.2));
    windows.truncate(GLUE_MAX_POINTS);
    let inside =
        |k: &Point2<f64>, (_, u, r): &(usize, Point2<f64>, f64)| (k - u).norm_squared() <= r * r;
    let near: Vec<usize> = (0..keypoints.len())
        .filter(|&q| windows.iter().any(|w| inside(&keypoints[q], w)))
        .take(GLUE_MAX_KEYPOINTS)
        .collect();
    if windows.is_empty() || near.is_empty() {
        return Ok(Vec::new());
    }
    let at = |p: &Point2<f64>| Keypoint {
        x: p.x as f32,
        y: p.y as f32,
        size: 1.0,
        angle: -1.0,
        response: 1.0,
        octave: 0,
    };
    let mut box_descriptors = Descriptors::empty(DescriptorKind::XFeat);
    let box_keypoints: Vec<Keypoint> = windows
        .iter()
        .map(|(t, u, _)| {
            box_descriptors.push(layer.descriptors.get(*t));
            at(u)
        })
        .collect();
    let mut query_descriptors = Descriptors::empty(DescriptorKind::XFeat);
    let query_keypoints: Vec<Keypoint> = near
        .iter()
        .map(|&q| {
            query_descriptors.push(query.get(q));
            at(&keypoints[q])
        })
        .collect();
    let side = |keypoints, descriptors| GlueSide {
        keypoints,
        descriptors,
        width: camera.width,
        height: camera.height,
    };
    let found = glue.match_sides(
        side(&box_keypoints, &box_descriptors),
        side(&query_keypoints, &query_descriptors),
    )?;
    Ok(found
        .iter()
        .filter_map(|m| {
            let window = &windows[m.query as usize];
            let q = near[m.train as usize];
            inside(&keypoints[q], window).then_some((q as u32, window.0 as u32))
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Point3};

    fn descriptor(seed: u8) -> [u8; 32] {
        let mut d = [0u8; 32];
        for (i, b) in d.iter_mut().enumerate() {
            *b = seed
                .wrapping_mul(37)
                .wrapping_add((i as u8).wrapping_mul(11))
                ^ (seed >> 1);
        }
        d
    }

    #[test]
    fn only_points_in_view_match_and_only_near_their_projection() {
        let camera = PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0);
        let pose = Isometry3::identity();
        let mut layer = LayerPoints::empty(DescriptorKind::Orb);
        let mut query = Descriptors::empty(DescriptorKind::Orb);
        let mut keypoints = Vec::new();
        // Point 0 in view at (320, 240); point 1 behind the camera with the same look as a
        // query feature; point 2 in view but its twin feature is 200 px away.
        for (i, (p, sigma)) in [
            (Point3::new(0.0, 0.0, 5.0), 0.1),
            (Point3::new(0.0, 0.0, -5.0), 0.1),
            (Point3::new(1.0, 0.0, 5.0), 0.05),
        ]
        .into_iter()
        .enumerate()
        {
            layer.positions.push(p);
            layer.covariances.push(Matrix3::identity() * sigma * sigma);
            layer.descriptors.push(&descriptor(i as u8 * 50));
        }
        for (d, k) in [
            (0u8, (325.0, 238.0)),
            (50, (100.0, 100.0)),
            (100, (420.0, 440.0)),
        ] {
            query.push(&descriptor(d));
            keypoints.push(Point2::new(k.0, k.1));
        }
        let pairs = guided_matches(
            &camera,
            &pose,
            &keypoints,
            &query,
            &layer,
            &GuidedSettings::default(),
        );
        assert_eq!(pairs, vec![(0, 0)]);
    }

    #[test]
    fn a_guess_with_its_own_uncertainty_searches_wider() {
        let camera = PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0);
        let mut layer = LayerPoints::empty(DescriptorKind::Orb);
        layer.positions.push(Point3::new(0.0, 0.0, 5.0));
        layer.covariances.push(Matrix3::zeros());
        layer.descriptors.push(&descriptor(7));
        let mut query = Descriptors::empty(DescriptorKind::Orb);
        query.push(&descriptor(7));
        // Its twin 60 px from where the guess projects it (the guess is 0.12 rad off).
        let keypoints = vec![Point2::new(380.0, 240.0)];
        let exact = GuidedSettings::default();
        let pairs = |settings: &GuidedSettings| {
            guided_matches(
                &camera,
                &Isometry3::identity(),
                &keypoints,
                &query,
                &layer,
                settings,
            )
        };
        assert!(pairs(&exact).is_empty(), "12 px margin only");
        let uncertain = GuidedSettings {
            pose_sigma_rad: 0.04,
            max_radius_px: 160.0,
            ..exact
        };
        assert_eq!(pairs(&uncertain), vec![(0, 0)], "3 σ · f = 60 px more");
    }
}
