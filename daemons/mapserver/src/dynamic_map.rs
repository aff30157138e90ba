//! The dynamic layers of the global map (paper §5.3, §6.4–6.5): a time-indexed store of the
//! dynamic features the depth stage publishes (short-term changes, alive for a configured time
//! after they were seen), a scene-update layer of features whose track stayed put long enough
//! to count as a long-term change, and per-point weights of the static map that go down where
//! long-term changes stand (the static points behind them are occluded or gone). Memory is
//! bounded (oldest entries are evicted first) and the layers persist across restarts in one
//! versioned, checksummed file written atomically.
//!
//! Owns: the dynamic and scene-update layers and static weights. Never: IPC or the static file.

use std::collections::{HashMap, VecDeque};
use std::path::Path;

use bytemuck::{Pod, Zeroable};
use serde::Deserialize;

use evsbox_schemas::depth_to_mapserver::{DynamicFeature, MAX_DESCRIPTOR_BYTES};
use evsbox_schemas::optimizer_to_mapserver::{MapLayer, MapPoint, TrackFloor};

/// Knobs of the dynamic layers (`[mapserver]` keys).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DynamicMapConfig {
    /// A dynamic feature is part of the global map for this long after it was seen, s.
    pub short_term_s: f64,
    /// A track whose features stay within `stationary_radius_m` for this long is a long-term
    /// change, s.
    pub long_term_s: f64,
    /// How far a track's centre may wander and still count as staying put, m.
    pub stationary_radius_m: f64,
    /// Most dynamic features kept (oldest evicted first).
    pub max_dynamic_features: usize,
    /// Most scene-update points kept (oldest evicted first).
    pub max_scene_update_points: usize,
    /// Static points within this distance of a long-term change are down-weighted, m.
    pub downweight_radius_m: f64,
    /// Factor applied to their weight (0..1).
    pub downweight_factor: f32,
}

impl Default for DynamicMapConfig {
    fn default() -> Self {
        Self {
            short_term_s: 2.0,
            long_term_s: 600.0,
            stationary_radius_m: 0.25,
            max_dynamic_features: 200_000,
            max_scene_update_points: 100_000,
            downweight_radius_m: 0.3,
            downweight_factor: 0.2,
        }
    }
}

/// A `[mapserver]` layer setting outside its range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("mapserver.{key} = {value}: {allowed}")]
pub struct OutOfRange {
    /// The key in `[mapserver]`.
    pub key: &'static str,
    /// The value found.
    pub value: f64,
    /// What is allowed.
    pub allowed: &'static str,
}

/// Why a saved state file was not restored. The layers stay as they were.
#[derive(Debug, thiserror::Error)]
pub enum StateError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Read {
        /// File.
        path: std::path::PathBuf,
        /// The OS's reason.
        #[source]
        source: std::io::Error,
    },
    /// Not a state file, damaged, cut short, or of another format.
    #[error("{path}: {why}")]
    Unusable {
        /// File.
        path: std::path::PathBuf,
        /// What is wrong with it.
        why: Unusable,
    },
}

/// What is wrong with a state file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Unusable {
    /// No magic.
    #[error("not a map-state file")]
    NotState,
    /// The CRC does not match.
    #[error("checksum mismatch")]
    Checksum,
    /// Written by another format version.
    #[error("state format {0}, this evsbox writes {STATE_VERSION}")]
    Format(u32),
    /// Shorter than its counts say.
    #[error("truncated")]
    Truncated,
}

/// What [`DynamicMap::load`] restored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Restored {
    /// Dynamic features.
    pub dynamic: usize,
    /// Scene-update points.
    pub scene_update: usize,
    /// Whether the static weights were kept (same static map).
    pub static_weights: bool,
}

impl std::fmt::Display for Restored {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} dynamic features, {} scene-update points{}",
            self.dynamic,
            self.scene_update,
            if self.static_weights {
                ", static weights"
            } else {
                " (static weights reset: another static map)"
            }
        )
    }
}

impl DynamicMapConfig {
    /// Checks ranges; the error names the key (`mapserver.<key>`).
    pub fn check(&self) -> Result<(), OutOfRange> {
        let fail = |key: &'static str, value: f64, allowed: &'static str| {
            Err(OutOfRange {
                key,
                value,
                allowed,
            })
        };
        if !self.short_term_s.is_finite() || self.short_term_s <= 0.0 {
            return fail("short_term_s", self.short_term_s, "> 0");
        }
        if !self.long_term_s.is_finite() || self.long_term_s < self.short_term_s {
            return fail("long_term_s", self.long_term_s, "≥ short_term_s");
        }
        if !self.stationary_radius_m.is_finite() || self.stationary_radius_m <= 0.0 {
            return fail("stationary_radius_m", self.stationary_radius_m, "> 0");
        }
        if !self.downweight_radius_m.is_finite() || self.downweight_radius_m < 0.0 {
            return fail("downweight_radius_m", self.downweight_radius_m, "≥ 0");
        }
        if !(0.0..=1.0).contains(&self.downweight_factor) {
            return fail(
                "downweight_factor",
                self.downweight_factor as f64,
                "within 0..=1",
            );
        }
        if self.max_dynamic_features == 0 || self.max_dynamic_features > 10_000_000 {
            return fail(
                "max_dynamic_features",
                self.max_dynamic_features as f64,
                "within 1..=10000000",
            );
        }
        if self.max_scene_update_points > 10_000_000 {
            return fail(
                "max_scene_update_points",
                self.max_scene_update_points as f64,
                "at most 10000000",
            );
        }
        Ok(())
    }
}

/// A stored feature (dynamic or scene update).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct StoredFeature {
    /// When it was seen (dynamic) or promoted (scene update), µs on the box clock.
    pub t_us: u64,
    /// Track id.
    pub track_id: u64,
    /// Map-frame position, m.
    pub position: [f64; 3],
    /// Covariance upper triangle, m².
    pub covariance: [f32; 6],
    /// Descriptor kind (wire value).
    pub descriptor_kind: u32,
    /// Descriptor bytes used.
    pub descriptor_len: u32,
    /// Descriptor.
    pub descriptor: [u8; MAX_DESCRIPTOR_BYTES],
}

impl StoredFeature {
    fn from_wire(t_us: u64, f: &DynamicFeature) -> Self {
        Self {
            t_us,
            track_id: f.track_id,
            position: f.position,
            covariance: f.covariance,
            descriptor_kind: f.descriptor_kind,
            descriptor_len: f.descriptor_len.min(MAX_DESCRIPTOR_BYTES as u32),
            descriptor: f.descriptor,
        }
    }

    fn to_point(self, layer: MapLayer) -> MapPoint {
        MapPoint {
            position: self.position,
            covariance: self.covariance,
            weight: 1.0,
            layer: layer as u32,
            track_id: self.track_id,
            descriptor_kind: self.descriptor_kind,
            descriptor_len: self.descriptor_len,
            descriptor: self.descriptor,
        }
    }
}

/// Where a track has been standing.
#[derive(Debug, Clone, Copy)]
struct TrackState {
    anchor: [f64; 3],
    still_since_us: u64,
    last_us: u64,
    promoted: bool,
}

/// Layer sizes, for the heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerCounts {
    /// Dynamic features stored.
    pub dynamic: usize,
    /// Scene-update points.
    pub scene_update: usize,
    /// Static points with weight below 1.
    pub downweighted: usize,
    /// Features evicted because of the memory bound.
    pub evicted: u64,
}

/// The dynamic layers.
pub struct DynamicMap {
    config: DynamicMapConfig,
    dynamic: VecDeque<StoredFeature>,
    scene_update: VecDeque<StoredFeature>,
    tracks: HashMap<u64, TrackState>,
    /// Weight per static point (index in the map file); 1 for most.
    static_weights: Vec<f32>,
    /// Indices whose weight is below 1, ascending (a snapshot lists them without scanning
    /// every static point).
    downweighted: std::collections::BTreeSet<u32>,
    static_positions: Vec<[f64; 3]>,
    version: u64,
    evicted: u64,
}

fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

impl DynamicMap {
    /// Empty layers over a static map with these point positions.
    pub fn new(config: DynamicMapConfig, static_positions: Vec<[f64; 3]>) -> Self {
        Self {
            config,
            dynamic: VecDeque::new(),
            scene_update: VecDeque::new(),
            tracks: HashMap::new(),
            static_weights: vec![1.0; static_positions.len()],
            downweighted: Default::default(),
            static_positions,
            version: 0,
            evicted: 0,
        }
    }

    /// Version of the layers (bumped on every change).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Sizes.
    pub fn counts(&self) -> LayerCounts {
        LayerCounts {
            dynamic: self.dynamic.len(),
            scene_update: self.scene_update.len(),
            downweighted: self.downweighted.len(),
            evicted: self.evicted,
        }
    }

    /// Bytes held by the layers.
    pub fn memory_bytes(&self) -> usize {
        (self.dynamic.len() + self.scene_update.len()) * std::mem::size_of::<StoredFeature>()
            + self.tracks.len() * (std::mem::size_of::<TrackState>() + 16)
            + self.static_weights.len() * 4
    }

    /// Adds the features of one frame seen at `t_us` (time order is expected; late frames
    /// are stored all the same).
    pub fn insert(&mut self, t_us: u64, features: &[DynamicFeature]) {
        if features.is_empty() {
            return;
        }
        let mut centres: HashMap<u64, ([f64; 3], usize)> = HashMap::new();
        // Kept in time order (a late frame is inserted in place), so that a snapshot finds its
        // window by binary search and expiry pops from the front.
        let late = self.dynamic.back().is_some_and(|b| b.t_us > t_us);
        let mut at = if late {
            self.dynamic.partition_point(|f| f.t_us <= t_us)
        } else {
            self.dynamic.len()
        };
        for f in features {
            let stored = StoredFeature::from_wire(t_us, f);
            if late {
                self.dynamic.insert(at, stored);
                at += 1;
            } else {
                self.dynamic.push_back(stored);
            }
            let c = centres.entry(f.track_id).or_insert(([0.0; 3], 0));
            for k in 0..3 {
                c.0[k] += f.position[k];
            }
            c.1 += 1;
        }
        while self.dynamic.len() > self.config.max_dynamic_features {
            self.dynamic.pop_front();
            self.evicted += 1;
        }
        let long_term_us = (self.config.long_term_s * 1e6) as u64;
        for (track, (sum, n)) in centres {
            let centre = [sum[0] / n as f64, sum[1] / n as f64, sum[2] / n as f64];
            let state = self.tracks.entry(track).or_insert(TrackState {
                anchor: centre,
                still_since_us: t_us,
                last_us: t_us,
                promoted: false,
            });
            if distance(&state.anchor, &centre) > self.config.stationary_radius_m {
                *state = TrackState {
                    anchor: centre,
                    still_since_us: t_us,
                    last_us: t_us,
                    promoted: false,
                };
            } else {
                state.last_us = t_us;
            }
            if !state.promoted && t_us.saturating_sub(state.still_since_us) >= long_term_us {
                state.promoted = true;
                self.promote(track, t_us, features);
            }
        }
        self.version += 1;
    }

    fn promote(&mut self, track: u64, t_us: u64, features: &[DynamicFeature]) {
        for f in features.iter().filter(|f| f.track_id == track) {
            self.scene_update
                .push_back(StoredFeature::from_wire(t_us, f));
            self.downweight_near(&f.position);
        }
        while self.scene_update.len() > self.config.max_scene_update_points {
            self.scene_update.pop_front();
            self.evicted += 1;
        }
    }

    /// Static points where a long-term change now stands are occluded or gone: their weight
    /// drops to `downweight_factor`.
    fn downweight_near(&mut self, position: &[f64; 3]) {
        let r = self.config.downweight_radius_m;
        for (i, p) in self.static_positions.iter().enumerate() {
            if distance(p, position) <= r {
                self.static_weights[i] = self.static_weights[i].min(self.config.downweight_factor);
                if self.static_weights[i] < 1.0 {
                    self.downweighted.insert(i as u32);
                }
            }
        }
    }

    /// The static map changed version (a lifelong refresh, a rollback): the weights start
    /// again over its points, and the scene-update layer downweights the new points it
    /// stands on. The dynamic and scene-update layers themselves are kept: they are the
    /// box's, not the map's.
    pub fn set_static_positions(&mut self, static_positions: Vec<[f64; 3]>) {
        self.static_weights = vec![1.0; static_positions.len()];
        self.downweighted.clear();
        self.static_positions = static_positions;
        let changes: Vec<[f64; 3]> = self.scene_update.iter().map(|f| f.position).collect();
        for position in &changes {
            self.downweight_near(position);
        }
        self.version += 1;
    }

    /// Drops dynamic features older than the short-term window before `now_us` and tracks not
    /// seen within the long-term window.
    pub fn expire(&mut self, now_us: u64) {
        let horizon = now_us.saturating_sub((self.config.short_term_s * 1e6) as u64);
        let before = self.dynamic.len();
        while self.dynamic.front().is_some_and(|f| f.t_us < horizon) {
            self.dynamic.pop_front();
        }
        let long = (self.config.long_term_s * 1e6) as u64;
        self.tracks
            .retain(|_, s| s.last_us + long >= now_us || s.promoted);
        if self.dynamic.len() != before {
            self.version += 1;
        }
    }

    /// The global map's dynamic part at `t_us`: scene-update points (added by then), the
    /// dynamic features of each track's newest frame within the short-term window before
    /// `t_us`, and the static points whose
    /// weight is below 1 (layer Static, `track_id` = index in the map file), at most `max`.
    /// Returns the points and whether the list was cut.
    pub fn snapshot(&self, t_us: u64, layers: u32, max: usize, out: &mut Vec<MapPoint>) -> bool {
        use evsbox_schemas::optimizer_to_mapserver::layers as bits;
        out.clear();
        let window = (self.config.short_term_s * 1e6) as u64;
        let mut truncated = false;
        let mut push = |p: MapPoint, out: &mut Vec<MapPoint>| {
            if out.len() < max {
                out.push(p);
            } else {
                truncated = true;
            }
        };
        if layers & bits::SCENE_UPDATE != 0 {
            for f in self.scene_update.iter().filter(|f| f.t_us <= t_us) {
                push(f.to_point(MapLayer::SceneUpdate), out);
            }
        }
        if layers & bits::DYNAMIC != 0 {
            // The window [t − short_term, t] by binary search; newest first, so a cut keeps the
            // freshest features.
            // Only each track's newest frame: a walking person's older frames put the same
            // surface points where it no longer is, and their near-identical descriptors would
            // make every match ambiguous (the ratio test drops them all).
            let start = self.dynamic.partition_point(|f| f.t_us + window < t_us);
            let end = self.dynamic.partition_point(|f| f.t_us <= t_us);
            let mut newest: HashMap<u64, u64> = HashMap::new();
            for f in self.dynamic.range(start..end.max(start)).rev() {
                if *newest.entry(f.track_id).or_insert(f.t_us) == f.t_us {
                    push(f.to_point(MapLayer::Dynamic), out);
                }
            }
        }
        if layers & bits::STATIC != 0 {
            for &i in &self.downweighted {
                let i = i as usize;
                let p = MapPoint {
                    position: self.static_positions[i],
                    weight: self.static_weights[i],
                    layer: MapLayer::Static as u32,
                    track_id: i as u64,
                    ..MapPoint::default()
                };
                push(p, out);
            }
        }
        truncated
    }

    /// Writes the layers to `path` atomically (format: magic, version, static map version,
    /// counts, records, CRC-32).
    pub fn save(&self, path: &Path, static_map_version: u64) -> std::io::Result<()> {
        let mut bytes = Vec::new();
        bytes.extend_from_slice(STATE_MAGIC);
        bytes.extend_from_slice(&STATE_VERSION.to_le_bytes());
        bytes.extend_from_slice(&static_map_version.to_le_bytes());
        bytes.extend_from_slice(&self.version.to_le_bytes());
        for layer in [&self.dynamic, &self.scene_update] {
            bytes.extend_from_slice(&(layer.len() as u64).to_le_bytes());
            for f in layer {
                bytes.extend_from_slice(bytemuck::bytes_of(f));
            }
        }
        bytes.extend_from_slice(&(self.static_weights.len() as u64).to_le_bytes());
        for w in &self.static_weights {
            bytes.extend_from_slice(&w.to_le_bytes());
        }
        let crc = crc32fast::hash(&bytes);
        bytes.extend_from_slice(&crc.to_le_bytes());
        evsbox_dataset::durable::write_atomic(path, &bytes)
    }

    /// Restores layers saved by [`DynamicMap::save`]. Static weights are kept only when the
    /// file was saved over the same static map version and size. Returns a description of
    /// what was restored.
    pub fn load(&mut self, path: &Path, static_map_version: u64) -> Result<Restored, StateError> {
        let bytes = std::fs::read(path).map_err(|source| StateError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let bad = |why: Unusable| StateError::Unusable {
            path: path.to_path_buf(),
            why,
        };
        if bytes.len() < 36 || &bytes[..8] != STATE_MAGIC {
            return Err(bad(Unusable::NotState));
        }
        let (body, crc) = bytes.split_at(bytes.len() - 4);
        if crc32fast::hash(body) != u32::from_le_bytes(crc.try_into().unwrap_or([0; 4])) {
            return Err(bad(Unusable::Checksum));
        }
        let mut at = 8;
        let u64_at = |at: &mut usize| -> Option<u64> {
            let v = u64::from_le_bytes(body.get(*at..*at + 8)?.try_into().ok()?);
            *at += 8;
            Some(v)
        };
        let version = u32::from_le_bytes(body[8..12].try_into().unwrap_or([0; 4]));
        if version != STATE_VERSION {
            return Err(bad(Unusable::Format(version)));
        }
        at += 4;
        let saved_static = u64_at(&mut at).ok_or_else(|| bad(Unusable::Truncated))?;
        let layers_version = u64_at(&mut at).ok_or_else(|| bad(Unusable::Truncated))?;
        let record = std::mem::size_of::<StoredFeature>();
        let mut layers = [VecDeque::new(), VecDeque::new()];
        for layer in &mut layers {
            let n = u64_at(&mut at).ok_or_else(|| bad(Unusable::Truncated))? as usize;
            let bytes = body
                .get(at..at.saturating_add(n.saturating_mul(record)))
                .ok_or_else(|| bad(Unusable::Truncated))?;
            for chunk in bytes.chunks_exact(record) {
                layer.push_back(bytemuck::pod_read_unaligned::<StoredFeature>(chunk));
            }
            at += n * record;
        }
        let n = u64_at(&mut at).ok_or_else(|| bad(Unusable::Truncated))? as usize;
        let weights: Vec<f32> = body
            .get(at..at.saturating_add(n.saturating_mul(4)))
            .ok_or_else(|| bad(Unusable::Truncated))?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap_or([0; 4])))
            .collect();
        let [dynamic, scene_update] = layers;
        self.dynamic = dynamic;
        self.scene_update = scene_update;
        self.version = layers_version + 1;
        let weights_kept =
            saved_static == static_map_version && weights.len() == self.static_weights.len();
        if weights_kept {
            self.static_weights = weights;
            self.downweighted = (0..self.static_weights.len() as u32)
                .filter(|&i| self.static_weights[i as usize] < 1.0)
                .collect();
        }
        Ok(Restored {
            dynamic: self.dynamic.len(),
            scene_update: self.scene_update.len(),
            static_weights: weights_kept,
        })
    }
}

const STATE_MAGIC: &[u8; 8] = b"EVSDYN\r\n";
const STATE_VERSION: u32 = 1;

/// Where each tracked person of one frame stands on the floor, from that frame's dynamic
/// features: the median x and y of the track's features (they lie on the person, at the box's
/// depth for it), with the median of their horizontal σ — the features of one box share its
/// depth, so their errors do not average out. Features with non-finite numbers are skipped;
/// at most [`evsbox_schemas::tracker_to_depth::MAX_TRACKS`] tracks, in id order.
pub fn track_floors(features: &[DynamicFeature]) -> Vec<TrackFloor> {
    /// A track's feature x, y and horizontal σ values.
    #[derive(Default)]
    struct Values(Vec<f64>, Vec<f64>, Vec<f64>);
    let mut by_track: std::collections::BTreeMap<u64, Values> = std::collections::BTreeMap::new();
    for f in features {
        let [x, y, _] = f.position;
        let sigma = (((f.covariance[0] + f.covariance[3]) / 2.0) as f64).sqrt();
        if !(x.is_finite() && y.is_finite() && sigma.is_finite()) {
            continue;
        }
        let entry = by_track.entry(f.track_id).or_default();
        entry.0.push(x);
        entry.1.push(y);
        entry.2.push(sigma);
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    by_track
        .into_iter()
        .take(evsbox_schemas::tracker_to_depth::MAX_TRACKS)
        .map(|(track_id, Values(xs, ys, sigmas))| TrackFloor {
            track_id,
            floor: [median(xs), median(ys)],
            // A floor position is never known better than a few centimetres: the person's
            // own width and sway.
            sigma_m: median(sigmas).max(0.05),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_track_stands_at_the_median_of_its_features() {
        let feature = |track_id: u64, x: f64, y: f64, variance: f32| DynamicFeature {
            track_id,
            position: [x, y, 1.0],
            covariance: [variance, 0.0, 0.0, variance, 0.0, 1.0],
            ..DynamicFeature::default()
        };
        let mut features = vec![
            feature(4, 1.0, 2.0, 0.04),
            feature(4, 1.2, 2.1, 0.04),
            feature(4, 9.0, 9.0, 0.04), // an outlier does not move the median
            feature(2, -3.0, 0.5, 0.0001),
            feature(2, f64::NAN, 0.5, 0.0001),
            feature(4, 5.0, 5.0, 0.04),
        ];
        features[5].covariance[0] = f32::INFINITY; // skipped, as the NaN one
        let floors = track_floors(&features);
        assert_eq!(floors.len(), 2);
        assert_eq!((floors[0].track_id, floors[0].floor), (2, [-3.0, 0.5]));
        assert!((floors[0].sigma_m - 0.05).abs() < 1e-12, "floored at 5 cm");
        assert_eq!((floors[1].track_id, floors[1].floor), (4, [1.2, 2.1]));
        assert!((floors[1].sigma_m - 0.2).abs() < 1e-6);
        assert!(track_floors(&[]).is_empty());
    }

    fn feature(track: u64, x: f64) -> DynamicFeature {
        let mut f: DynamicFeature = unsafe { core::mem::zeroed() };
        f.track_id = track;
        f.position = [x, 1.0, 0.5];
        f.descriptor_kind = 1;
        f.descriptor_len = 32;
        f.descriptor[0] = track as u8;
        f
    }

    fn config() -> DynamicMapConfig {
        DynamicMapConfig {
            short_term_s: 1.0,
            long_term_s: 5.0,
            max_dynamic_features: 1000,
            ..DynamicMapConfig::default()
        }
    }

    #[test]
    fn short_term_features_are_alive_only_in_their_window() {
        let mut map = DynamicMap::new(config(), vec![]);
        map.insert(1_000_000, &[feature(1, 2.0), feature(1, 2.1)]);
        map.insert(1_500_000, &[feature(2, 4.0)]);
        let mut out = Vec::new();
        map.snapshot(1_600_000, 7, 100, &mut out);
        assert_eq!(out.len(), 3, "both tracks' newest frames");
        assert!(out.iter().all(|p| p.layer == MapLayer::Dynamic as u32));
        map.snapshot(2_200_000, 7, 100, &mut out);
        assert_eq!(out.iter().map(|p| p.track_id).collect::<Vec<_>>(), vec![2]);
        map.snapshot(900_000, 7, 100, &mut out);
        assert!(out.is_empty(), "nothing was seen before 1 s");
        assert!(map.snapshot(1_600_000, 7, 2, &mut out), "cut at max");
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].track_id, 2, "the newest survive a cut");
        map.expire(2_200_000);
        assert_eq!(map.counts().dynamic, 1);
    }

    #[test]
    fn a_snapshot_holds_only_each_tracks_newest_frame_before_its_time() {
        let mut map = DynamicMap::new(config(), vec![]);
        map.insert(
            1_000_000,
            &[feature(1, 1.0), feature(1, 1.1), feature(2, 5.0)],
        );
        map.insert(1_033_000, &[feature(1, 1.4)]);
        map.insert(1_066_000, &[feature(1, 1.8), feature(1, 1.9)]);
        let mut out = Vec::new();
        map.snapshot(1_070_000, 7, 100, &mut out);
        let mut xs: Vec<(u64, f64)> = out.iter().map(|p| (p.track_id, p.position[0])).collect();
        xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
        assert_eq!(xs, vec![(1, 1.8), (1, 1.9), (2, 5.0)]);
        map.snapshot(1_040_000, 7, 100, &mut out);
        let mut xs: Vec<(u64, f64)> = out.iter().map(|p| (p.track_id, p.position[0])).collect();
        xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
        assert_eq!(
            xs,
            vec![(1, 1.4), (2, 5.0)],
            "a frame after the query time is not used"
        );
    }

    #[test]
    fn a_track_that_stays_put_becomes_a_scene_update_and_downweights_static_points() {
        let statics = vec![[3.0, 1.0, 0.5], [3.2, 1.1, 0.5], [8.0, 1.0, 0.5]];
        let mut map = DynamicMap::new(config(), statics);
        // Track 5 wanders for 3 s, then stands at x = 3 for 6 s; track 6 keeps walking.
        for k in 0..90u64 {
            let t = k * 100_000;
            let x5 = if k < 30 { k as f64 * 0.1 } else { 3.0 };
            map.insert(t, &[feature(5, x5), feature(6, k as f64 * 0.1)]);
        }
        let counts = map.counts();
        assert_eq!(counts.scene_update, 1, "{counts:?}");
        assert_eq!(counts.downweighted, 2);
        let mut out = Vec::new();
        map.snapshot(9_000_000, 7, 1000, &mut out);
        let updates: Vec<&MapPoint> = out
            .iter()
            .filter(|p| p.layer == MapLayer::SceneUpdate as u32)
            .collect();
        assert_eq!(updates.len(), 1);
        assert_eq!(updates[0].track_id, 5);
        let statics: Vec<(u64, f32)> = out
            .iter()
            .filter(|p| p.layer == MapLayer::Static as u32)
            .map(|p| (p.track_id, p.weight))
            .collect();
        assert_eq!(statics, vec![(0, 0.2), (1, 0.2)]);
        // Before the promotion the scene update is not part of the map.
        map.snapshot(7_000_000, 2, 1000, &mut out);
        assert!(out.is_empty());
    }

    #[test]
    fn late_frames_are_stored_in_time_order() {
        let mut map = DynamicMap::new(config(), vec![]);
        map.insert(3_000_000, &[feature(3, 1.0)]);
        map.insert(1_000_000, &[feature(1, 1.0)]);
        map.insert(2_000_000, &[feature(2, 1.0), feature(2, 1.1)]);
        let mut out = Vec::new();
        map.snapshot(2_500_000, 7, 100, &mut out);
        assert_eq!(
            out.iter().map(|p| p.track_id).collect::<Vec<_>>(),
            vec![2, 2]
        );
        map.expire(3_500_000);
        assert_eq!(map.counts().dynamic, 1);
    }

    #[test]
    fn memory_is_bounded_and_layers_persist() {
        let mut map = DynamicMap::new(
            DynamicMapConfig {
                max_dynamic_features: 10,
                ..config()
            },
            vec![[0.0; 3]; 4],
        );
        for k in 0..25u64 {
            map.insert(k * 1000, &[feature(k, 1.0)]);
        }
        assert_eq!(map.counts().dynamic, 10);
        assert_eq!(map.counts().evicted, 15);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.bin");
        map.save(&path, 42).unwrap();
        let mut back = DynamicMap::new(config(), vec![[0.0; 3]; 4]);
        let said = back.load(&path, 42).unwrap();
        assert_eq!((said.dynamic, said.static_weights), (10, true), "{said}");
        let (mut a, mut b) = (Vec::new(), Vec::new());
        map.snapshot(24_000, 7, 100, &mut a);
        back.snapshot(24_000, 7, 100, &mut b);
        assert_eq!(a.len(), b.len());
        assert!(a
            .iter()
            .zip(&b)
            .all(|(x, y)| x.track_id == y.track_id && x.position == y.position));
        // A damaged file is refused with a reason, and the layers stay as they were.
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[20] ^= 1;
        std::fs::write(&path, bytes).unwrap();
        let e = back.load(&path, 42).unwrap_err();
        assert!(
            matches!(
                e,
                StateError::Unusable {
                    why: Unusable::Checksum,
                    ..
                }
            ),
            "{e}"
        );
        assert_eq!(back.counts().dynamic, 10);
    }
}
