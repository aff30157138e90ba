//! The lifelong refresh (issue #23): a new version of the static map from what localized
//! phone queries and the box's own frames saw since the last one. Each observation is a
//! posed camera with its keypoints and descriptors (never an image). From them:
//! - **association**: every map point in an observation's view (in front, inside the image,
//!   looked at from within 70° of the way the map saw it and from within half to twice its
//!   distance) is looked for among the keypoints
//!   near its projection; it is *matched* when the nearest one's descriptor agrees with the
//!   point's under the observation's lighting, *seen otherwise* when a keypoint lies there
//!   but looks different, *missed* when none does;
//! - **re-description**: a point seen otherwise under a condition by at least two
//!   contributors whose descriptors agree with each other gets that condition's descriptor
//!   (a night query then matches the night descriptor);
//! - every change needs two contributors whose observations lie at least `min_span_s` apart
//!   (an hour): what two phones see at one moment may be a person walking past, what is
//!   there an hour later is the venue;
//! - **new points**: keypoints that belong to no map point are matched between observations
//!   that look at the same place, checked against their poses, chained into tracks and
//!   triangulated with the poses fixed; a track counts only when at least two contributors
//!   saw it;
//! - **retirement**: a point looked at often, by at least two contributors, under a lighting
//!   it has a descriptor for, and matched by none, is gone from the venue;
//! - **the bound**: with `max_points`, the least matched points go first.
//!
//! Poisoning: nothing changes on one contributor's word (the box is a contributor like any
//! phone, one that never lies about its pose). A phone whose observations agree with the map
//! far less than the others' do is flagged and left out of the refresh; the box never is.
//!
//! Owns: the refresh of one map version into the next. Never: gathering observations
//! (the optimizer and mapserver), the store (store.rs), or files.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use nalgebra::{Isometry3, Point2, Point3, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{
    normalized_distance, DescriptorKind, DescriptorMatcher, Descriptors, HammingMatcher,
};
use evsbox_vision::triangulation::{
    reprojection_error, triangulate, triangulation_angle_deg, View,
};
use evsbox_vision::xfeat::CosineMatcher;

use crate::build::{image_world_from_camera, representative, Union};
use crate::model::{
    Appearance, AppearanceSet, Camera, Image, Observation, Point, StaticMap, TrackElement,
};

/// The contributor name of the box's own RGB camera.
pub const BOX_CONTRIBUTOR: &str = "box";

/// What one localized query (or one box frame) saw: enough to refresh the map, never the
/// image.
#[derive(Debug, Clone)]
pub struct MapObservation {
    /// Who saw it: a device id, or [`BOX_CONTRIBUTOR`].
    pub contributor: String,
    /// The lighting it was taken under.
    pub condition: Appearance,
    /// Its camera.
    pub camera: PinholeCamera,
    /// Where it was (the localized pose, or the box's calibrated pose).
    pub world_from_camera: Isometry3<f64>,
    /// Keypoints, px (evsbox convention: pixel centres at integers).
    pub keypoints: Vec<Point2<f64>>,
    /// One descriptor per keypoint, of the map's kind.
    pub descriptors: Descriptors,
    /// When it was taken, seconds since the Unix epoch.
    pub taken_unix_s: u64,
}

/// Knobs of the refresh.
#[derive(Debug, Clone)]
pub struct RefreshSettings {
    /// A keypoint this close to a point's projection is that point's, px.
    pub associate_radius_px: f64,
    /// A descriptor this close (normalized: ORB bits / 256, XFeat 1 − cos) is the same look.
    pub same_look: f32,
    /// A new point's observations reproject within this, px.
    pub max_reprojection_px: f64,
    /// Smallest triangulation angle of a new point, degrees.
    pub min_angle_deg: f64,
    /// Fewest observations of a new point (the map build's `min_track`).
    pub min_track: usize,
    /// Contributors that must agree before anything changes.
    pub min_contributors: usize,
    /// …and their observations must lie at least this far apart in time, s: what stays is
    /// the venue, what two phones saw at the same moment may be a person walking past.
    pub min_span_s: u64,
    /// Looks without a match before a point is retired.
    pub retire_min_looks: usize,
    /// A view counts towards retiring a point only when it matched at least this share of
    /// the map points it looked at.
    pub retire_min_view_share: f64,
    /// Points the map may hold; 0: no bound.
    pub max_points: usize,
    /// Observations whose cameras are further apart than this are not matched for new
    /// points, m.
    pub pair_max_distance_m: f64,
    /// Each observation is matched with at most this many others for new points.
    pub pair_neighbours: usize,
    /// Points further than this from a camera are not looked for, m.
    pub max_range_m: f64,
    /// A contributor with at least `flag_min_observations` whose share of matched looks is
    /// below this fraction of everyone else's (pooled) is flagged and left out.
    pub flag_ratio: f64,
    /// Observations a contributor needs before it can be judged.
    pub flag_min_observations: usize,
}

impl Default for RefreshSettings {
    fn default() -> Self {
        Self {
            associate_radius_px: 3.0,
            same_look: 0.25,
            max_reprojection_px: 2.0,
            min_angle_deg: 2.0,
            min_track: 3,
            min_contributors: 2,
            min_span_s: 3600,
            retire_min_looks: 10,
            retire_min_view_share: 0.3,
            max_points: 0,
            pair_max_distance_m: 4.0,
            pair_neighbours: 8,
            max_range_m: 30.0,
            flag_ratio: 0.25,
            flag_min_observations: 10,
        }
    }
}

/// Why a refresh could not run.
#[derive(Debug, thiserror::Error)]
pub enum RefreshError {
    /// The map has no descriptors to compare with.
    #[error("the map has no descriptors: refresh needs a map built with features")]
    NoDescriptors,
    /// The map's descriptors do not fit its points.
    #[error("the map is inconsistent: {0}")]
    BadMap(String),
    /// An observation does not fit the map.
    #[error("observation {index} ({contributor}): {what}")]
    BadObservation {
        /// Its index.
        index: usize,
        /// Who sent it.
        contributor: String,
        /// What is wrong.
        what: String,
    },
}

/// How one contributor's observations agreed with the map.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ContributorReport {
    /// Device id or `box`.
    pub contributor: String,
    /// Observations it sent.
    pub observations: usize,
    /// Map points looked for in its views.
    pub looks: usize,
    /// Of those, matched.
    pub matched: usize,
    /// Left out of this refresh: its views agree with the map far less than the others'.
    pub flagged: bool,
}

/// What a refresh did.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct RefreshReport {
    /// Observations given.
    pub observations: usize,
    /// Of them, used (their contributor not flagged).
    pub used: usize,
    /// Points triangulated anew.
    pub added: usize,
    /// New tracks left out because fewer than `min_contributors` saw them.
    pub unconfirmed: usize,
    /// Points given a new descriptor for some lighting.
    pub redescribed: usize,
    /// Points retired (looked at, never matched).
    pub retired: usize,
    /// Points dropped to stay within `max_points`.
    pub evicted: usize,
    /// Points in the new map.
    pub points: usize,
    /// Per contributor, by name.
    pub contributors: Vec<ContributorReport>,
}

impl RefreshReport {
    /// One line for logs and the version store's note.
    pub fn summary(&self) -> String {
        let flagged: Vec<&str> = self
            .contributors
            .iter()
            .filter(|c| c.flagged)
            .map(|c| c.contributor.as_str())
            .collect();
        format!(
            "{} observations ({} used): {} points added, {} re-described, {} retired, {} evicted, {} now{}",
            self.observations,
            self.used,
            self.added,
            self.redescribed,
            self.retired,
            self.evicted,
            self.points,
            if flagged.is_empty() {
                String::new()
            } else {
                format!("; flagged: {}", flagged.join(", "))
            }
        )
    }
}

/// How one map point fared in one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Look {
    /// The nearest keypoint looks as the point does under that lighting.
    Matched(usize),
    /// A keypoint lies there but looks different.
    SeenOtherwise(usize),
    /// No keypoint near the projection.
    Missed,
}

/// Where one observation's camera is and looks.
struct Pose {
    camera_from_world: Isometry3<f64>,
    centre: Vector3<f64>,
    axis: Vector3<f64>,
}

impl Pose {
    fn of(world_from_camera: &Isometry3<f64>) -> Self {
        Self {
            camera_from_world: world_from_camera.inverse(),
            centre: world_from_camera.translation.vector,
            axis: world_from_camera.rotation * Vector3::z(),
        }
    }
}

/// How the map saw a point: the mean direction from its track's cameras to it, and their
/// mean distance. A point is not looked for from behind the wall it lies on, nor from much
/// farther or nearer than the map saw it (its features would be of another scale: a miss
/// there says nothing).
#[derive(Debug, Clone, Copy)]
struct SeenFrom {
    direction: Vector3<f64>,
    distance_m: f64,
}

/// The farthest and nearest an observation may be, as a ratio of the map's distance, for a
/// look to count.
const SCALE_RATIO: f64 = 2.0;

fn viewing_directions(map: &StaticMap) -> Vec<Option<SeenFrom>> {
    let centres: HashMap<u32, Vector3<f64>> = map
        .images
        .iter()
        .map(|im| (im.id, image_world_from_camera(im).translation.vector))
        .collect();
    map.points
        .iter()
        .map(|p| {
            let at = Vector3::from(p.xyz);
            let rays: Vec<Vector3<f64>> = p
                .track
                .iter()
                .filter_map(|t| centres.get(&t.image_id))
                .map(|c| at - c)
                .collect();
            let sum: Vector3<f64> = rays.iter().map(|r| r.normalize()).sum();
            (sum.norm() > 1e-9).then(|| SeenFrom {
                direction: sum.normalize(),
                distance_m: rays.iter().map(|r| r.norm()).sum::<f64>() / rays.len() as f64,
            })
        })
        .collect()
}

/// Keypoints of one observation by grid cell.
struct KeypointGrid {
    cell: f64,
    columns: usize,
    rows: usize,
    cells: Vec<Vec<usize>>,
}

impl KeypointGrid {
    fn new(camera: &PinholeCamera, keypoints: &[Point2<f64>], cell: f64) -> Self {
        let cell = cell.max(1.0);
        let columns = (camera.width as f64 / cell).ceil().max(1.0) as usize;
        let rows = (camera.height as f64 / cell).ceil().max(1.0) as usize;
        let mut grid = Self {
            cell,
            columns,
            rows,
            cells: vec![Vec::new(); columns * rows],
        };
        for (k, p) in keypoints.iter().enumerate() {
            let (c, r) = grid.cell_of(p);
            grid.cells[r * columns + c].push(k);
        }
        grid
    }

    fn cell_of(&self, p: &Point2<f64>) -> (usize, usize) {
        let at = |v: f64, n: usize| ((v / self.cell).floor().max(0.0) as usize).min(n - 1);
        (at(p.x, self.columns), at(p.y, self.rows))
    }

    /// The keypoint nearest `p` within `radius`, with its distance.
    fn nearest(&self, keypoints: &[Point2<f64>], p: &Point2<f64>, radius: f64) -> Option<usize> {
        let (c, r) = self.cell_of(p);
        let mut best: Option<(f64, usize)> = None;
        for rr in r.saturating_sub(1)..=(r + 1).min(self.rows - 1) {
            for cc in c.saturating_sub(1)..=(c + 1).min(self.columns - 1) {
                for &k in &self.cells[rr * self.columns + cc] {
                    let d = (keypoints[k] - p).norm();
                    if d <= radius && best.is_none_or(|(b, _)| d < b) {
                        best = Some((d, k));
                    }
                }
            }
        }
        best.map(|(_, k)| k)
    }
}

/// The map points of `observation`'s view and how each fared (point index, look).
fn associate(
    map: &StaticMap,
    directions: &[Option<SeenFrom>],
    observation: &MapObservation,
    pose: &Pose,
    settings: &RefreshSettings,
) -> Vec<(usize, Look)> {
    let camera = &observation.camera;
    let grid = KeypointGrid::new(camera, &observation.keypoints, settings.associate_radius_px);
    let kind = observation.descriptors.kind;
    let (w, h) = (camera.width as f64, camera.height as f64);
    let mut looks: Vec<(usize, Look)> = Vec::new();
    // One point per keypoint: the nearest projection claims it (keypoint → its distance
    // and the index of the claiming look).
    let mut claimed: HashMap<usize, (f64, usize)> = HashMap::new();
    for (i, p) in map.points.iter().enumerate() {
        let world = Point3::from(p.xyz);
        let in_camera = pose.camera_from_world * world;
        if in_camera.z <= 0.1 || in_camera.coords.norm() > settings.max_range_m {
            continue;
        }
        if let Some(seen) = directions[i] {
            let ray = world.coords - pose.centre;
            let distance = ray.norm();
            if ray.dot(&seen.direction) < 70f64.to_radians().cos() * distance
                || distance > SCALE_RATIO * seen.distance_m
                || distance * SCALE_RATIO < seen.distance_m
            {
                continue;
            }
        }
        let Some(uv) = camera.project(&in_camera) else {
            continue;
        };
        let margin = settings.associate_radius_px;
        if uv.x < margin || uv.y < margin || uv.x > w - 1.0 - margin || uv.y > h - 1.0 - margin {
            continue;
        }
        let look = match grid.nearest(&observation.keypoints, &uv, settings.associate_radius_px) {
            None => Look::Missed,
            Some(k) => {
                let d = (observation.keypoints[k] - uv).norm();
                if claimed.get(&k).is_some_and(|&(other, _)| other <= d) {
                    Look::Missed
                } else {
                    // The point that held the keypoint loses it (its look is `looks[at]`).
                    if let Some((_, at)) = claimed.insert(k, (d, looks.len())) {
                        looks[at].1 = Look::Missed;
                    }
                    let stored = map.descriptor_under(observation.condition, i);
                    let here = observation.descriptors.get(k);
                    // A point matches under any of its looks: a night view of a lamp-lit
                    // sign may look as it does by day.
                    let same = normalized_distance(kind, stored, here) <= settings.same_look
                        || normalized_distance(
                            kind,
                            map.descriptor_under(Appearance::Day, i),
                            here,
                        ) <= settings.same_look;
                    if same {
                        Look::Matched(k)
                    } else {
                        Look::SeenOtherwise(k)
                    }
                }
            }
        };
        looks.push((i, look));
    }
    looks
}

/// The next version of `map` from `observations` (see the module doc). The new map's
/// version is `map.version + 1`; the store renumbers it when it adds it.
pub fn refresh(
    map: &StaticMap,
    observations: &[MapObservation],
    settings: &RefreshSettings,
) -> Result<(StaticMap, RefreshReport), RefreshError> {
    refresh_with(map, observations, settings, &mut |_, _, _| {})
}

/// [`refresh`], telling `progress` (stage, done, total) how far it is: a refresh of a busy
/// venue's month takes minutes.
pub fn refresh_with(
    map: &StaticMap,
    observations: &[MapObservation],
    settings: &RefreshSettings,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<(StaticMap, RefreshReport), RefreshError> {
    let kind = map.descriptor_kind.ok_or(RefreshError::NoDescriptors)?;
    let n = kind.bytes();
    if map.descriptors.len() != map.points.len() * n
        || map
            .appearances
            .iter()
            .any(|a| a.descriptors.len() != map.descriptors.len())
    {
        return Err(RefreshError::BadMap(format!(
            "{} descriptor bytes (and appearance sets) for {} points of {n} bytes",
            map.descriptors.len(),
            map.points.len()
        )));
    }
    for (index, o) in observations.iter().enumerate() {
        let bad = |what: String| RefreshError::BadObservation {
            index,
            contributor: o.contributor.clone(),
            what,
        };
        if o.descriptors.kind != kind {
            return Err(bad(format!(
                "{} descriptors for a {} map",
                o.descriptors.kind.name(),
                kind.name()
            )));
        }
        if o.descriptors.len() != o.keypoints.len() {
            return Err(bad(format!(
                "{} descriptors for {} keypoints",
                o.descriptors.len(),
                o.keypoints.len()
            )));
        }
        if o.keypoints
            .iter()
            .any(|k| !k.x.is_finite() || !k.y.is_finite())
            || !o
                .world_from_camera
                .translation
                .vector
                .iter()
                .all(|v| v.is_finite())
        {
            return Err(bad("a keypoint or the pose is not finite".into()));
        }
    }
    let directions = viewing_directions(map);
    let poses: Vec<Pose> = observations
        .iter()
        .map(|o| Pose::of(&o.world_from_camera))
        .collect();
    progress(
        "looking for the map in each view",
        0,
        observations.len() as u64,
    );
    let looks: Vec<Vec<(usize, Look)>> = observations
        .par_iter()
        .zip(&poses)
        .map(|(o, pose)| associate(map, &directions, o, pose, settings))
        .collect();
    progress(
        "looking for the map in each view",
        observations.len() as u64,
        observations.len() as u64,
    );

    // Judge the contributors first: a flagged one's observations are left out of all that
    // follows.
    let mut by_contributor: BTreeMap<&str, ContributorReport> = BTreeMap::new();
    for (o, l) in observations.iter().zip(&looks) {
        let entry = by_contributor
            .entry(&o.contributor)
            .or_insert_with(|| ContributorReport {
                contributor: o.contributor.clone(),
                observations: 0,
                looks: 0,
                matched: 0,
                flagged: false,
            });
        entry.observations += 1;
        entry.looks += l.len();
        entry.matched += l
            .iter()
            .filter(|(_, look)| matches!(look, Look::Matched(_)))
            .count();
    }
    // Each contributor against everyone else pooled: one that looks at the map's places and
    // finds them far less often than the others do is not seeing this venue from there.
    let (all_looks, all_matched) = by_contributor
        .values()
        .fold((0, 0), |(l, m), c| (l + c.looks, m + c.matched));
    for c in by_contributor.values_mut() {
        let (others_looks, others_matched) = (all_looks - c.looks, all_matched - c.matched);
        // The box is the operator's own camera on a calibrated pose: it is never left out
        // (a box whose view no longer fits the map is a calibration matter, which
        // `evsbox calibrate sync-check` and the registration's σ report).
        if c.contributor == BOX_CONTRIBUTOR
            || c.observations < settings.flag_min_observations
            || others_looks == 0
        {
            continue;
        }
        let others = others_matched as f64 / others_looks as f64;
        let mine = c.matched as f64 / c.looks.max(1) as f64;
        c.flagged = mine < settings.flag_ratio * others;
    }
    let flagged: BTreeSet<String> = by_contributor
        .values()
        .filter(|c| c.flagged)
        .map(|c| c.contributor.clone())
        .collect();
    let used: Vec<usize> = (0..observations.len())
        .filter(|&k| !flagged.contains(&observations[k].contributor))
        .collect();
    let mut report = RefreshReport {
        observations: observations.len(),
        used: used.len(),
        contributors: by_contributor.into_values().collect(),
        ..RefreshReport::default()
    };

    let mut next = map.clone();
    next.version = map.version + 1;

    // Re-description: per point and lighting, the looks seen otherwise, by contributor.
    let mut seen_otherwise: BTreeMap<(usize, Appearance), Vec<(usize, usize)>> = BTreeMap::new();
    let mut matched_under: HashMap<(usize, Appearance), usize> = HashMap::new();
    let mut taken: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); observations.len()];
    for &k in &used {
        let condition = observations[k].condition;
        for &(i, look) in &looks[k] {
            match look {
                Look::Matched(kp) => {
                    *matched_under.entry((i, condition)).or_default() += 1;
                    taken[k].insert(kp);
                }
                Look::SeenOtherwise(kp) => {
                    seen_otherwise
                        .entry((i, condition))
                        .or_default()
                        .push((k, kp));
                }
                Look::Missed => {}
            }
        }
    }
    let mut redescribed = BTreeSet::new();
    for (&(i, condition), seen) in &seen_otherwise {
        // Only where the stored look fails more often than it works under this lighting.
        if matched_under.get(&(i, condition)).copied().unwrap_or(0) >= seen.len() {
            continue;
        }
        let agreeing = agreeing_looks(observations, seen, kind, settings);
        if !confirmed(observations, &agreeing, settings) {
            continue;
        }
        let descriptors: Vec<&[u8]> = agreeing
            .iter()
            .map(|&(k, kp)| observations[k].descriptors.get(kp))
            .collect();
        let look = representative(kind, &descriptors);
        let set = appearance_set_mut(&mut next, condition);
        set[i * n..(i + 1) * n].copy_from_slice(&look);
        for &(k, kp) in &agreeing {
            taken[k].insert(kp);
        }
        redescribed.insert(i);
    }
    report.redescribed = redescribed.len();

    // Retirement: looked at under a lighting the point has a look for, by enough
    // contributors, never matched nor seen otherwise in agreement.
    let has_look = |i: usize, condition: Appearance| {
        condition == Appearance::Day
            || map.appearances.iter().any(|a| {
                a.condition == condition
                    && a.descriptors[i * n..(i + 1) * n] != map.descriptors[i * n..(i + 1) * n]
            })
    };
    // Per point: misses, who missed it, whether anyone matched it, and the span of the misses.
    let mut looked: Vec<(usize, BTreeSet<&str>, bool, u64, u64)> =
        vec![(0, BTreeSet::new(), false, u64::MAX, 0); map.points.len()];
    for &k in &used {
        let o = &observations[k];
        // A view that matches little of the map where it looks (a crowd in front, motion
        // blur, another lighting) is no evidence that a point is gone.
        let matched = looks[k]
            .iter()
            .filter(|(_, l)| matches!(l, Look::Matched(_)))
            .count();
        let evidence = matched as f64 >= settings.retire_min_view_share * looks[k].len() as f64;
        for &(i, look) in &looks[k] {
            if !evidence && !matches!(look, Look::Matched(_)) {
                continue;
            }
            match look {
                Look::Matched(_) => looked[i].2 = true,
                _ if has_look(i, o.condition) => {
                    let entry = &mut looked[i];
                    entry.0 += 1;
                    entry.1.insert(o.contributor.as_str());
                    entry.3 = entry.3.min(o.taken_unix_s);
                    entry.4 = entry.4.max(o.taken_unix_s);
                }
                _ => {}
            }
        }
    }
    let retire: BTreeSet<usize> = looked
        .iter()
        .enumerate()
        .filter(|(i, (count, who, matched, first, last))| {
            !matched
                && !redescribed.contains(i)
                && *count >= settings.retire_min_looks
                && who.len() >= settings.min_contributors
                && last.saturating_sub(*first) >= settings.min_span_s
        })
        .map(|(i, _)| i)
        .collect();

    // New points from what no map point explains.
    let mut added = triangulate_new(
        observations,
        &poses,
        &used,
        &taken,
        kind,
        settings,
        &mut report,
        progress,
    );

    // Assemble: drop the retired, then append the new, then keep within the bound.
    let mut keep: Vec<bool> = (0..map.points.len())
        .map(|i| !retire.contains(&i))
        .collect();
    report.retired = retire.len();
    if settings.max_points > 0 {
        let total = keep.iter().filter(|k| **k).count() + added.len();
        if total > settings.max_points {
            let mut order: Vec<usize> = (0..map.points.len()).filter(|&i| keep[i]).collect();
            // Least useful first: never matched, then fewest matches.
            order.sort_by_key(|&i| {
                let matched: usize = Appearance::ALL
                    .iter()
                    .map(|&c| matched_under.get(&(i, c)).copied().unwrap_or(0))
                    .sum();
                (matched, map.points[i].track.len())
            });
            for &i in order.iter().take(total - settings.max_points) {
                keep[i] = false;
                report.evicted += 1;
            }
            // New points beyond a bound that even an empty old map would not leave room for.
            let kept_old = keep.iter().filter(|k| **k).count();
            let room = settings.max_points.saturating_sub(kept_old);
            if added.len() > room {
                report.evicted += added.len() - room;
                added.truncate(room);
                report.added = added.len();
            }
        }
    }
    let mut out = StaticMap {
        points: Vec::new(),
        descriptors: Vec::new(),
        appearances: next
            .appearances
            .iter()
            .map(|a| AppearanceSet {
                condition: a.condition,
                descriptors: Vec::new(),
            })
            .collect(),
        ..next.clone()
    };
    let mut dropped_ids = BTreeSet::new();
    for (i, p) in next.points.iter().enumerate() {
        if !keep[i] {
            dropped_ids.insert(p.id);
            continue;
        }
        out.points.push(p.clone());
        out.descriptors
            .extend_from_slice(&next.descriptors[i * n..(i + 1) * n]);
        for (set, from) in out.appearances.iter_mut().zip(&next.appearances) {
            set.descriptors
                .extend_from_slice(&from.descriptors[i * n..(i + 1) * n]);
        }
    }
    for image in &mut out.images {
        for o in &mut image.observations {
            if o.point3d_id.is_some_and(|id| dropped_ids.contains(&id)) {
                o.point3d_id = None;
            }
        }
    }
    append_new_points(&mut out, observations, added, kind);
    report.points = out.points.len();
    Ok((out, report))
}

/// Whether `members` (observation, keypoint) come from enough contributors, far enough
/// apart in time, for the map to take what they agree on.
fn confirmed(
    observations: &[MapObservation],
    members: &[(usize, usize)],
    settings: &RefreshSettings,
) -> bool {
    let contributors: BTreeSet<&str> = members
        .iter()
        .map(|&(k, _)| observations[k].contributor.as_str())
        .collect();
    let times = members.iter().map(|&(k, _)| observations[k].taken_unix_s);
    let span = times.clone().max().unwrap_or(0) - times.min().unwrap_or(0);
    contributors.len() >= settings.min_contributors && span >= settings.min_span_s
}

/// The looks of `seen` whose descriptors agree with at least one look from another
/// contributor.
fn agreeing_looks(
    observations: &[MapObservation],
    seen: &[(usize, usize)],
    kind: DescriptorKind,
    settings: &RefreshSettings,
) -> Vec<(usize, usize)> {
    seen.iter()
        .copied()
        .filter(|&(k, kp)| {
            let mine = observations[k].descriptors.get(kp);
            seen.iter().any(|&(k2, kp2)| {
                observations[k2].contributor != observations[k].contributor
                    && normalized_distance(kind, mine, observations[k2].descriptors.get(kp2))
                        <= settings.same_look
            })
        })
        .collect()
}

/// The descriptors of `condition` in `map`, made (as copies of the built ones) when missing.
fn appearance_set_mut(map: &mut StaticMap, condition: Appearance) -> &mut [u8] {
    if condition == Appearance::Day {
        return &mut map.descriptors;
    }
    let k = match map
        .appearances
        .iter()
        .position(|a| a.condition == condition)
    {
        Some(k) => k,
        None => {
            map.appearances.push(AppearanceSet {
                condition,
                descriptors: map.descriptors.clone(),
            });
            map.appearances.sort_by_key(|a| a.condition);
            map.appearances
                .iter()
                .position(|a| a.condition == condition)
                .unwrap_or(0)
        }
    };
    &mut map.appearances[k].descriptors
}

/// A new point before it joins the map.
struct NewPoint {
    xyz: Point3<f64>,
    error: f64,
    /// (observation, keypoint).
    members: Vec<(usize, usize)>,
}

/// Tracks of keypoints no map point explains, across observations that look at the same
/// place, triangulated with the poses fixed; those seen by enough contributors.
#[allow(clippy::too_many_arguments)] // the refresh's state so far, passed down once
fn triangulate_new(
    observations: &[MapObservation],
    poses: &[Pose],
    used: &[usize],
    taken: &[BTreeSet<usize>],
    kind: DescriptorKind,
    settings: &RefreshSettings,
    report: &mut RefreshReport,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Vec<NewPoint> {
    // The free keypoints of each used observation.
    let free: Vec<Vec<usize>> = (0..observations.len())
        .map(|k| {
            (0..observations[k].keypoints.len())
                .filter(|kp| !taken[k].contains(kp))
                .collect()
        })
        .collect();
    let mut pairs = BTreeSet::new();
    for &a in used {
        let mut near: Vec<(f64, usize)> = used
            .iter()
            .copied()
            .filter(|&b| b != a && poses[a].axis.dot(&poses[b].axis) > 0.5)
            .map(|b| ((poses[a].centre - poses[b].centre).norm(), b))
            .filter(|(d, _)| *d <= settings.pair_max_distance_m)
            .collect();
        near.sort_by(|x, y| x.0.total_cmp(&y.0));
        for &(_, b) in near.iter().take(settings.pair_neighbours) {
            pairs.insert((a.min(b), a.max(b)));
        }
    }
    let offsets: Vec<usize> = observations
        .iter()
        .scan(0, |acc, o| {
            let start = *acc;
            *acc += o.keypoints.len();
            Some(start)
        })
        .collect();
    let nodes: usize = observations.iter().map(|o| o.keypoints.len()).sum();
    let mut union = Union {
        parent: (0..nodes).collect(),
    };
    let view = |k: usize, kp: usize| View {
        camera: &observations[k].camera,
        camera_from_world: &poses[k].camera_from_world,
        pixel: observations[k].keypoints[kp],
    };
    let pairs: Vec<(usize, usize)> = pairs.into_iter().collect();
    progress(
        "matching what the map does not explain",
        0,
        pairs.len() as u64,
    );
    // Each pair on its own core; the tracks are joined after, in pair order (deterministic).
    let verified: Vec<Vec<(usize, usize)>> = pairs
        .par_iter()
        .map(|&(a, b)| {
            let subset = |k: usize| {
                let mut d = Descriptors::empty(kind);
                for &kp in &free[k] {
                    d.push(observations[k].descriptors.get(kp));
                }
                d
            };
            let (da, db) = (subset(a), subset(b));
            if da.is_empty() || db.is_empty() {
                return Vec::new();
            }
            let found = match kind {
                DescriptorKind::Orb => HammingMatcher::default().match_sets(&da, &db),
                DescriptorKind::XFeat | DescriptorKind::Sift => {
                    CosineMatcher::for_kind(kind).match_sets(&da, &db)
                }
            }
            .unwrap_or_default();
            found
                .iter()
                .map(|m| (free[a][m.query as usize], free[b][m.train as usize]))
                .filter(|&(ka, kb)| {
                    let views = [view(a, ka), view(b, kb)];
                    triangulate(&views).is_some_and(|p| {
                        views.iter().all(|v| {
                            reprojection_error(&p, v)
                                .is_some_and(|e| e <= settings.max_reprojection_px)
                        })
                    })
                })
                .collect()
        })
        .collect();
    for (&(a, b), kept) in pairs.iter().zip(&verified) {
        for &(ka, kb) in kept {
            union.join(offsets[a] + ka, offsets[b] + kb);
        }
    }
    progress(
        "matching what the map does not explain",
        pairs.len() as u64,
        pairs.len() as u64,
    );
    let mut groups: BTreeMap<usize, Vec<(usize, usize)>> = BTreeMap::new();
    for &k in used {
        for &kp in &free[k] {
            groups
                .entry(union.find(offsets[k] + kp))
                .or_default()
                .push((k, kp));
        }
    }
    let mut added = Vec::new();
    for members in groups
        .into_values()
        .filter(|m| m.len() >= settings.min_track.max(2))
    {
        // One keypoint per observation: a track that reaches one twice is ambiguous.
        let distinct: BTreeSet<usize> = members.iter().map(|&(k, _)| k).collect();
        if distinct.len() != members.len() {
            continue;
        }
        let views: Vec<View> = members.iter().map(|&(k, kp)| view(k, kp)).collect();
        let Some(xyz) = triangulate(&views) else {
            continue;
        };
        let errors: Vec<f64> = views
            .iter()
            .map(|v| reprojection_error(&xyz, v).unwrap_or(f64::INFINITY))
            .collect();
        if errors.iter().any(|&e| e > settings.max_reprojection_px)
            || triangulation_angle_deg(&xyz, &views) < settings.min_angle_deg
            || poses
                .iter()
                .zip(0..)
                .filter(|(_, k)| distinct.contains(k))
                .any(|(p, _)| (xyz.coords - p.centre).norm() > settings.max_range_m)
        {
            continue;
        }
        if !confirmed(observations, &members, settings) {
            report.unconfirmed += 1;
            continue;
        }
        added.push(NewPoint {
            xyz,
            error: errors.iter().sum::<f64>() / errors.len() as f64,
            members,
        });
    }
    report.added = added.len();
    added
}

/// Appends `added` to `map`: each point with its descriptor per lighting, and each
/// observation that saw one as a new image (its camera added once), so that retrieval and
/// COLMAP export see the new points' tracks.
fn append_new_points(
    map: &mut StaticMap,
    observations: &[MapObservation],
    added: Vec<NewPoint>,
    kind: DescriptorKind,
) {
    if added.is_empty() {
        return;
    }
    // Every lighting a new point was seen under gets a set.
    let conditions: BTreeSet<Appearance> = added
        .iter()
        .flat_map(|p| p.members.iter().map(|&(k, _)| observations[k].condition))
        .filter(|c| *c != Appearance::Day)
        .collect();
    for c in conditions {
        appearance_set_mut(map, c);
    }
    let first_point = map.points.iter().map(|p| p.id).max().unwrap_or(0) + 1;
    let mut next_image = map.images.iter().map(|i| i.id).max().unwrap_or(0) + 1;
    let mut next_camera = map.cameras.iter().map(|c| c.id).max().unwrap_or(0) + 1;
    let version = map.version;
    let mut image_of: BTreeMap<usize, usize> = BTreeMap::new(); // observation → map.images index
    let mut per_contributor: BTreeMap<String, usize> = BTreeMap::new();
    for (id, point) in (first_point..).zip(added) {
        let mut track = Vec::new();
        for &(k, kp) in &point.members {
            let index = *image_of.entry(k).or_insert_with(|| {
                let o = &observations[k];
                let camera_id = camera_id_for(map, &o.camera, &mut next_camera);
                let cfw = o.world_from_camera.inverse();
                let q = cfw.rotation.quaternion();
                let t = cfw.translation.vector;
                let name = file_safe(&o.contributor);
                // Numbered per contributor, so that the names do not depend on who else sent
                // observations.
                let n = {
                    let seen = per_contributor.entry(name.clone()).or_insert(0);
                    *seen += 1;
                    *seen
                };
                map.images.push(Image {
                    id: next_image,
                    qvec: [q.w, q.i, q.j, q.k],
                    tvec: [t.x, t.y, t.z],
                    camera_id,
                    name: format!("refresh-v{version}/{name}/{n:05}"),
                    observations: Vec::new(),
                });
                next_image += 1;
                map.images.len() - 1
            });
            let image = &mut map.images[index];
            let uv = observations[k].keypoints[kp];
            track.push(TrackElement {
                image_id: image.id,
                point2d_idx: image.observations.len() as u32,
            });
            // COLMAP puts pixel centres at +0.5; evsbox (OpenCV) at integers.
            image.observations.push(Observation {
                x: uv.x + 0.5,
                y: uv.y + 0.5,
                point3d_id: Some(id),
            });
        }
        let look_of = |filter: &dyn Fn(Appearance) -> bool| -> Option<Vec<u8>> {
            let d: Vec<&[u8]> = point
                .members
                .iter()
                .filter(|&&(k, _)| filter(observations[k].condition))
                .map(|&(k, kp)| observations[k].descriptors.get(kp))
                .collect();
            (!d.is_empty()).then(|| representative(kind, &d))
        };
        let all = look_of(&|_| true).unwrap_or_default();
        let day = look_of(&|c| c == Appearance::Day).unwrap_or_else(|| all.clone());
        map.points.push(Point {
            id,
            xyz: [point.xyz.x, point.xyz.y, point.xyz.z],
            rgb: [128, 128, 128],
            error: point.error,
            track,
        });
        map.descriptors.extend_from_slice(&day);
        for set in &mut map.appearances {
            let c = set.condition;
            let look = look_of(&|x| x == c).unwrap_or_else(|| day.clone());
            set.descriptors.extend_from_slice(&look);
        }
    }
}

/// `contributor` as a file or image name: ASCII letters, digits and '-', anything else '_'
/// (never empty).
pub fn file_safe(contributor: &str) -> String {
    let name: String = contributor
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if name.is_empty() {
        "_".into()
    } else {
        name
    }
}

/// The id of `camera` among the map's cameras, added when new.
fn camera_id_for(map: &mut StaticMap, camera: &PinholeCamera, next: &mut u32) -> u32 {
    let (model, mut params) = evsbox_vision::colmap_camera::colmap_from_camera(camera);
    params[2] += 0.5;
    params[3] += 0.5;
    if let Some(c) = map.cameras.iter().find(|c| {
        c.model.id == model.id
            && c.width == camera.width as u64
            && c.height == camera.height as u64
            && c.params == params
    }) {
        return c.id;
    }
    let id = *next;
    *next += 1;
    map.cameras.push(Camera {
        id,
        model,
        width: camera.width as u64,
        height: camera.height as u64,
        params,
    });
    id
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn camera() -> PinholeCamera {
        PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0)
    }

    fn at(x: f64, y: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, y, 0.0), Default::default())
    }

    /// A wall of points at z = 5 with random ORB looks.
    struct World {
        points: Vec<Point3<f64>>,
        day: Vec<[u8; 32]>,
        night: Vec<[u8; 32]>,
    }

    fn look(rng: &mut ChaCha8Rng) -> [u8; 32] {
        let mut d = [0u8; 32];
        rng.fill(&mut d);
        d
    }

    fn noisy(d: &[u8; 32], rng: &mut ChaCha8Rng) -> [u8; 32] {
        let mut out = *d;
        for _ in 0..6 {
            let bit = rng.random_range(0..256);
            out[bit / 8] ^= 1 << (bit % 8);
        }
        out
    }

    fn world(n: usize, x0: f64, rng: &mut ChaCha8Rng) -> World {
        let points = (0..n)
            .map(|_| {
                Point3::new(
                    x0 + rng.random_range(-2.5..2.5),
                    rng.random_range(-1.8..1.8),
                    5.0 + rng.random_range(-0.3..0.3),
                )
            })
            .collect();
        World {
            points,
            day: (0..n).map(|_| look(rng)).collect(),
            night: (0..n).map(|_| look(rng)).collect(),
        }
    }

    /// The map of `w`, seen by two reference images.
    fn map_of(w: &World) -> StaticMap {
        let mut map = StaticMap {
            descriptor_kind: Some(DescriptorKind::Orb),
            ..StaticMap::empty()
        };
        let mut next = 1;
        camera_id_for(&mut map, &camera(), &mut next);
        for (k, x) in [-0.5, 0.5].into_iter().enumerate() {
            let cfw = at(x, 0.0).inverse();
            let t = cfw.translation.vector;
            map.images.push(Image {
                id: k as u32 + 1,
                qvec: [1.0, 0.0, 0.0, 0.0],
                tvec: [t.x, t.y, t.z],
                camera_id: 1,
                name: format!("ref{k}"),
                observations: Vec::new(),
            });
        }
        for (i, p) in w.points.iter().enumerate() {
            map.points.push(Point {
                id: i as u64 + 1,
                xyz: [p.x, p.y, p.z],
                rgb: [0; 3],
                error: 0.5,
                track: vec![
                    TrackElement {
                        image_id: 1,
                        point2d_idx: i as u32,
                    },
                    TrackElement {
                        image_id: 2,
                        point2d_idx: i as u32,
                    },
                ],
            });
            map.descriptors.extend_from_slice(&w.day[i]);
        }
        map
    }

    /// What `contributor` at `pose` sees of `w` (all but `hidden`), under `condition`.
    fn observe(
        w: &World,
        hidden: &BTreeSet<usize>,
        contributor: &str,
        condition: Appearance,
        pose: Isometry3<f64>,
        rng: &mut ChaCha8Rng,
    ) -> MapObservation {
        let cfw = pose.inverse();
        let mut keypoints = Vec::new();
        let mut descriptors = Descriptors::empty(DescriptorKind::Orb);
        for (i, p) in w.points.iter().enumerate() {
            if hidden.contains(&i) {
                continue;
            }
            let Some(uv) = camera().project(&(cfw * p)) else {
                continue;
            };
            if uv.x < 0.0 || uv.y < 0.0 || uv.x > 639.0 || uv.y > 479.0 {
                continue;
            }
            keypoints.push(
                uv + nalgebra::Vector2::new(
                    rng.random_range(-0.3..0.3),
                    rng.random_range(-0.3..0.3),
                ),
            );
            let base = match condition {
                Appearance::Day => &w.day[i],
                Appearance::Night => &w.night[i],
            };
            descriptors.push(&noisy(base, rng));
        }
        MapObservation {
            contributor: contributor.into(),
            condition,
            camera: camera(),
            world_from_camera: pose,
            keypoints,
            descriptors,
            // Each view an hour after the one before (changes need views an hour apart).
            taken_unix_s: 1_800_000_000 + 3600 * rng.random_range(0..1000),
        }
    }

    fn rng() -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(23)
    }

    /// The points of `a` and then `b`, as one world.
    fn joined(a: &World, b: &World) -> World {
        World {
            points: [a.points.clone(), b.points.clone()].concat(),
            day: [a.day.clone(), b.day.clone()].concat(),
            night: [a.night.clone(), b.night.clone()].concat(),
        }
    }

    /// Views of `w` from (x, y) for each x, the contributors taking turns.
    fn views_along(
        w: &World,
        who: &[&str],
        condition: Appearance,
        xs: impl Iterator<Item = f64>,
        y: f64,
        rng: &mut ChaCha8Rng,
    ) -> Vec<MapObservation> {
        xs.enumerate()
            .map(|(k, x)| {
                observe(
                    w,
                    &BTreeSet::new(),
                    who[k % who.len()],
                    condition,
                    at(x, y),
                    rng,
                )
            })
            .collect()
    }

    #[test]
    fn new_points_need_two_contributors_and_land_where_they_are() {
        let mut rng = rng();
        let old = world(150, 0.0, &mut rng);
        let new = world(60, 0.0, &mut rng);
        let map = map_of(&old);
        let everything = World {
            points: [old.points.clone(), new.points.clone()].concat(),
            day: [old.day.clone(), new.day.clone()].concat(),
            night: [old.night.clone(), new.night.clone()].concat(),
        };
        let none = BTreeSet::new();
        let views = |who: &[&str], rng: &mut ChaCha8Rng| -> Vec<MapObservation> {
            (0..6)
                .map(|k| {
                    let who = who[k % who.len()];
                    observe(
                        &everything,
                        &none,
                        who,
                        Appearance::Day,
                        at(-0.6 + 0.25 * k as f64, 0.1),
                        rng,
                    )
                })
                .collect()
        };
        let alone = views(&["phone-a"], &mut rng);
        let (same, report) = refresh(&map, &alone, &RefreshSettings::default()).unwrap();
        assert_eq!(report.added, 0, "{report:?}");
        assert!(report.unconfirmed >= 50, "{report:?}");
        assert_eq!(same.points.len(), 150);

        // Two phones at one moment: perhaps a person walking past; nothing is taken.
        let mut at_once = views(&["phone-a", "phone-b"], &mut rng);
        for o in &mut at_once {
            o.taken_unix_s = 1_800_000_000;
        }
        let (_, report) = refresh(&map, &at_once, &RefreshSettings::default()).unwrap();
        assert_eq!(report.added, 0, "{report:?}");
        let two = views(&["phone-a", "phone-b"], &mut rng);
        let (next, report) = refresh(&map, &two, &RefreshSettings::default()).unwrap();
        assert!(report.added >= 54 && report.added <= 60, "{report:?}");
        assert_eq!((report.retired, report.redescribed), (0, 0), "{report:?}");
        assert_eq!(next.points.len(), 150 + report.added);
        assert_eq!(next.version, map.version + 1);
        // Each new point within 3 cm of a true one, and every old point kept as it was.
        for p in &next.points[150..] {
            let p = Point3::from(p.xyz);
            let nearest = new
                .points
                .iter()
                .map(|q| (q - p).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(
                nearest < 0.03,
                "a new point {nearest:.3} m from any true one"
            );
        }
        assert_eq!(next.points[..150], map.points[..]);
        assert_eq!(next.descriptors[..150 * 32], map.descriptors[..]);
        // The new points' tracks are images of the map, as a COLMAP model needs.
        let ids: BTreeSet<u32> = next.images.iter().map(|i| i.id).collect();
        assert!(next.points[150..]
            .iter()
            .all(|p| p.track.len() >= 2 && p.track.iter().all(|t| ids.contains(&t.image_id))));
        // Refreshed again from the same observations (a refresh reads everything within the
        // retention limit, not only what came since the last version): nothing is added
        // twice, the keypoints are the new points' now.
        let (again, report) = refresh(&next, &two, &RefreshSettings::default()).unwrap();
        assert_eq!((report.added, report.retired), (0, 0), "{report:?}");
        assert_eq!(again.points.len(), next.points.len());
        // It writes and reads back.
        let bytes = crate::format::encode(&next).unwrap();
        let read = crate::format::MappedMap::from_bytes(std::path::Path::new("m"), bytes, true)
            .unwrap()
            .to_model()
            .unwrap();
        assert_eq!(read, next);
    }

    #[test]
    fn night_looks_confirmed_by_two_contributors_become_the_night_descriptors() {
        let mut rng = rng();
        let w = world(150, 0.0, &mut rng);
        let map = map_of(&w);
        let none = BTreeSet::new();
        let night: Vec<MapObservation> = (0..4)
            .map(|k| {
                let who = if k % 2 == 0 {
                    "phone-a"
                } else {
                    BOX_CONTRIBUTOR
                };
                observe(
                    &w,
                    &none,
                    who,
                    Appearance::Night,
                    at(-0.3 + 0.2 * k as f64, 0.0),
                    &mut rng,
                )
            })
            .collect();
        let (next, report) = refresh(&map, &night, &RefreshSettings::default()).unwrap();
        assert!(report.redescribed >= 140, "{report:?}");
        assert_eq!((report.added, report.retired), (0, 0), "{report:?}");
        assert_eq!(next.descriptors, map.descriptors, "the day looks stay");
        assert_eq!(next.appearances.len(), 1);
        let close = (0..150)
            .filter(|&i| {
                normalized_distance(
                    DescriptorKind::Orb,
                    next.descriptor_under(Appearance::Night, i),
                    &w.night[i],
                ) <= 0.1
            })
            .count();
        assert!(
            close >= 140,
            "{close} of 150 night descriptors near the truth"
        );
        // One contributor's night views change nothing.
        let alone: Vec<MapObservation> = night
            .iter()
            .filter(|o| o.contributor == "phone-a")
            .cloned()
            .collect();
        let (same, report) = refresh(&map, &alone, &RefreshSettings::default()).unwrap();
        assert_eq!(report.redescribed, 0);
        assert!(same.appearances.is_empty());
    }

    #[test]
    fn points_gone_from_the_venue_are_retired_only_on_two_contributors_looks() {
        let mut rng = rng();
        let w = world(150, 0.0, &mut rng);
        let map = map_of(&w);
        let gone: BTreeSet<usize> = (0..20).collect();
        let looks = |who: &[&str], rng: &mut ChaCha8Rng| -> Vec<MapObservation> {
            (0..12)
                .map(|k| {
                    observe(
                        &w,
                        &gone,
                        who[k % who.len()],
                        Appearance::Day,
                        at(-0.4 + 0.07 * k as f64, 0.0),
                        rng,
                    )
                })
                .collect()
        };
        let (next, report) = refresh(
            &map,
            &looks(&["a", "b"], &mut rng),
            &RefreshSettings::default(),
        )
        .unwrap();
        assert_eq!(report.retired, 20, "{report:?}");
        let ids: BTreeSet<u64> = next.points.iter().map(|p| p.id).collect();
        assert!((1..=20).all(|id| !ids.contains(&id)));
        assert_eq!(next.points.len(), 130);
        let (_, report) =
            refresh(&map, &looks(&["a"], &mut rng), &RefreshSettings::default()).unwrap();
        assert_eq!(report.retired, 0, "one contributor retires nothing");
        // Night looks never retire a point that has no night descriptor.
        let night: Vec<MapObservation> = (0..8)
            .map(|k| {
                observe(
                    &w,
                    &gone,
                    ["a", "b"][k % 2],
                    Appearance::Night,
                    at(0.0, 0.0),
                    &mut rng,
                )
            })
            .collect();
        let (_, report) = refresh(&map, &night, &RefreshSettings::default()).unwrap();
        assert_eq!(report.retired, 0, "{report:?}");
    }

    #[test]
    fn a_device_sending_another_place_under_a_false_pose_is_flagged_and_moves_nothing() {
        let mut rng = rng();
        let w = world(150, 0.0, &mut rng);
        let new = world(60, 0.0, &mut rng);
        let elsewhere = world(400, 0.0, &mut rng); // another venue's wall, same false place
        let map = map_of(&w);
        let everything = World {
            points: [w.points.clone(), new.points.clone()].concat(),
            day: [w.day.clone(), new.day.clone()].concat(),
            night: [w.night.clone(), new.night.clone()].concat(),
        };
        let none = BTreeSet::new();
        let mut observations: Vec<MapObservation> = (0..10)
            .map(|k| {
                observe(
                    &everything,
                    &none,
                    ["a", "b"][k % 2],
                    Appearance::Day,
                    at(-0.5 + 0.1 * k as f64, 0.0),
                    &mut rng,
                )
            })
            .collect();
        let (honest, honest_report) =
            refresh(&map, &observations, &RefreshSettings::default()).unwrap();
        // 200 queries of the other place, all claiming to stand 1 m right of the wall's
        // middle, where the map is.
        for k in 0..200 {
            observations.push(observe(
                &elsewhere,
                &none,
                "liar",
                Appearance::Day,
                at(1.0 + 0.001 * k as f64, 0.0),
                &mut rng,
            ));
        }
        let (next, report) = refresh(&map, &observations, &RefreshSettings::default()).unwrap();
        let liar = report
            .contributors
            .iter()
            .find(|c| c.contributor == "liar")
            .unwrap();
        assert!(liar.flagged, "{report:?}");
        assert!(report.contributors.iter().filter(|c| c.flagged).count() == 1);
        assert_eq!(report.used, 10);
        // Points added near the false pose: none; the map is what the honest views made.
        assert_eq!(report.added, honest_report.added);
        assert_eq!(next, honest);
        assert_eq!(report.retired, 0);
    }

    #[test]
    fn the_bound_drops_the_least_matched_points_first() {
        let mut rng = rng();
        let w = world(150, 0.0, &mut rng);
        let map = map_of(&w);
        // Views of the left half only: the right half is never matched.
        let xs = (0..4).map(|k| -3.5 + 0.1 * k as f64);
        let left = views_along(&w, &["a", "b"], Appearance::Day, xs, 0.0, &mut rng);
        let settings = RefreshSettings {
            max_points: 100,
            ..RefreshSettings::default()
        };
        let (next, report) = refresh(&map, &left, &settings).unwrap();
        assert_eq!(next.points.len(), 100);
        assert_eq!(report.evicted, 50);
        // Every point the left views matched is still there.
        let kept: BTreeSet<u64> = next.points.iter().map(|p| p.id).collect();
        let cfw = at(-3.5, 0.0).inverse();
        let seen = w
            .points
            .iter()
            .enumerate()
            .filter(|(_, p)| {
                camera()
                    .project(&(cfw * *p))
                    .is_some_and(|uv| uv.x > 5.0 && uv.x < 634.0 && uv.y > 5.0 && uv.y < 474.0)
            })
            .filter(|(i, _)| !kept.contains(&(*i as u64 + 1)))
            .count();
        assert_eq!(seen, 0);
    }

    #[test]
    fn the_bound_holds_even_against_more_new_points_than_it_allows() {
        let mut rng = rng();
        let old = world(150, 0.0, &mut rng);
        let new = world(60, 0.0, &mut rng);
        let map = map_of(&old);
        let xs = (0..6).map(|k| -0.6 + 0.25 * k as f64);
        let views = views_along(
            &joined(&old, &new),
            &["a", "b"],
            Appearance::Day,
            xs,
            0.1,
            &mut rng,
        );
        let settings = RefreshSettings {
            max_points: 1000,
            ..RefreshSettings::default()
        };
        // 1000 leaves room: everything stays. 20 does not: the map holds 20.
        let (_, roomy) = refresh(&map, &views, &settings).unwrap();
        assert_eq!(roomy.evicted, 0);
        let tight = RefreshSettings {
            max_points: 20,
            ..settings
        };
        let (next, report) = refresh(&map, &views, &tight).unwrap();
        assert_eq!(next.points.len(), 20, "{report:?}");
        assert_eq!(report.points, 20);
        assert_eq!(report.evicted, 150 + roomy.added - 20, "{report:?}");
    }

    #[test]
    fn observations_that_do_not_fit_the_map_are_refused_by_index() {
        let mut rng = rng();
        let w = world(10, 0.0, &mut rng);
        let map = map_of(&w);
        let mut o = observe(
            &w,
            &BTreeSet::new(),
            "a",
            Appearance::Day,
            at(0.0, 0.0),
            &mut rng,
        );
        o.keypoints.pop();
        let e = refresh(&map, &[o], &RefreshSettings::default()).unwrap_err();
        assert!(e.to_string().starts_with("observation 0 (a):"), "{e}");
    }
}
