//! Map server stage: owns the static map (verified, copied once into shared memory, where
//! readers map it read-only and zero-copy) and the time-indexed dynamic layers, and answers
//! "global map at time t" (paper §5.3, §6.4–6.5).
//!
//! Owns: the `[mapserver]` section, the layers and snapshot replies. Never: IPC (`main.rs`).
#![warn(missing_docs)]

pub mod dynamic_map;
/// The static map lives in its own library crate (depth and the optimizer read it too); it is
/// re-exported here under its old path.
pub use evsbox_static_map as static_map;

use std::path::{Path, PathBuf};

use evsbox_runtime::config::{invalid, ConfigError, Validate};
use evsbox_schemas::bridge_to_mapserver::{valid_box_name, venue_track_id, RemoteFeaturesHeader};
use evsbox_schemas::depth_to_mapserver::{DynamicFeature, DynamicFeaturesHeader};
use evsbox_schemas::fixed_str::FixedStr;
use evsbox_schemas::optimizer_to_mapserver::{
    MapPoint, MapSnapshotDescriptor, MapSnapshotRequest, TrackFloor,
};
use serde::Deserialize;

use dynamic_map::{DynamicMap, DynamicMapConfig};
use static_map::{MapFileError, MappedMap};

/// Snapshot status: served.
pub const STATUS_OK: u32 = 0;
/// Snapshot status: no static map is loaded (the dynamic layers are still served).
pub const STATUS_NO_STATIC_MAP: u32 = 1;

/// `[mapserver]` section. The dynamic-layer keys repeat [`DynamicMapConfig`]'s fields
/// because serde cannot combine `flatten` with `deny_unknown_fields`, and refusing unknown
/// keys matters more to an operator than one list of fields.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapServerConfig {
    /// Static map file, or a lifelong map store directory (`evsbox map versions --store`):
    /// its current version is served, and a new current version is switched to within
    /// `store_poll_s` (absent = none).
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub static_map: Option<PathBuf>,
    /// Seconds between looks at a map store's current version.
    pub store_poll_s: f64,
    /// Lifelong map: observations older than this are deleted and not used by a refresh,
    /// days (`evsbox map refresh` reads it).
    pub observations_retention_days: f64,
    /// Lifelong map: the most points a refresh leaves in the map; the least matched go
    /// first (`evsbox map refresh` reads it).
    pub lifelong_max_points: usize,
    /// Directory for the shared-memory copy of the static map.
    pub shared_dir: String,
    /// Directory for the persisted dynamic layers (absent = not persisted).
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub state_dir: Option<PathBuf>,
    /// Seconds between saves of the dynamic layers.
    pub persist_interval_s: f64,
    /// See [`DynamicMapConfig`].
    pub short_term_s: f64,
    /// See [`DynamicMapConfig`].
    pub long_term_s: f64,
    /// See [`DynamicMapConfig`].
    pub stationary_radius_m: f64,
    /// See [`DynamicMapConfig`].
    pub max_dynamic_features: usize,
    /// See [`DynamicMapConfig`].
    pub max_scene_update_points: usize,
    /// See [`DynamicMapConfig`].
    pub downweight_radius_m: f64,
    /// See [`DynamicMapConfig`].
    pub downweight_factor: f32,
    /// Most other boxes of the venue whose layers are kept (issue #25); each gets a quarter
    /// of this box's memory bounds.
    pub max_remote_boxes: usize,
}

impl MapServerConfig {
    /// The dynamic-layer part.
    pub fn dynamic(&self) -> DynamicMapConfig {
        DynamicMapConfig {
            short_term_s: self.short_term_s,
            long_term_s: self.long_term_s,
            stationary_radius_m: self.stationary_radius_m,
            max_dynamic_features: self.max_dynamic_features,
            max_scene_update_points: self.max_scene_update_points,
            downweight_radius_m: self.downweight_radius_m,
            downweight_factor: self.downweight_factor,
        }
    }
}

impl Validate for MapServerConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if !self.persist_interval_s.is_finite() || self.persist_interval_s < 1.0 {
            return Err(invalid(
                "mapserver.persist_interval_s",
                self.persist_interval_s,
                "≥ 1",
            ));
        }
        if !self.store_poll_s.is_finite() || self.store_poll_s < 0.2 {
            return Err(invalid(
                "mapserver.store_poll_s",
                self.store_poll_s,
                "≥ 0.2",
            ));
        }
        if self.shared_dir.is_empty() {
            return Err(invalid(
                "mapserver.shared_dir",
                "\"\"",
                "a directory on a shared-memory file system (/dev/shm)",
            ));
        }
        if self.max_remote_boxes > u16::MAX as usize - 1 {
            return Err(invalid(
                "mapserver.max_remote_boxes",
                self.max_remote_boxes,
                "0–65534",
            ));
        }
        self.dynamic()
            .check()
            .map_err(|e| invalid(&format!("mapserver.{}", e.key), e.value, e.allowed))
    }
}

/// Why the static map could not be served.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file.
    #[error(transparent)]
    File(#[from] MapFileError),
    /// The shared copy.
    #[error("cannot copy the static map into {dir}: {source}; check mapserver.shared_dir")]
    Share {
        /// Directory.
        dir: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
}

/// The file `[mapserver] static_map` names now: the file itself, or a store's current
/// version (with the store, to watch).
pub fn resolve_static_map(
    configured: &Path,
) -> Result<(PathBuf, Option<static_map::store::MapStore>), static_map::store::StoreError> {
    if configured.is_dir() {
        let store = static_map::store::MapStore::at(configured);
        return Ok((store.current_path()?, Some(store)));
    }
    Ok((configured.to_path_buf(), None))
}

/// The static map as served: a verified copy in shared memory, mapped.
pub struct SharedStaticMap {
    /// The mapped shared copy.
    pub map: MappedMap,
}

impl SharedStaticMap {
    /// Verifies `source`, copies it into `shared_dir` under a name of `domain` and its version
    /// (once; a copy of the same version is reused), removes older copies of this domain, and
    /// maps the copy.
    pub fn load(source: &Path, shared_dir: &Path, domain: &str) -> Result<Self, LoadError> {
        let original = MappedMap::open(source, true)?;
        let prefix = format!("evsbox_{domain}_static_map_v");
        let name = format!("{prefix}{}.evsmap", original.version());
        let shared = shared_dir.join(&name);
        let share_err = |source| LoadError::Share {
            dir: shared_dir.to_path_buf(),
            source,
        };
        let reusable = MappedMap::open(&shared, true)
            .map(|m| m.version() == original.version() && m.file_bytes() == original.file_bytes())
            .unwrap_or(false);
        if !reusable {
            let tmp = evsbox_dataset::durable::temporary_beside(&shared);
            std::fs::copy(source, &tmp).map_err(share_err)?;
            evsbox_dataset::durable::commit_rename(&tmp, &shared).map_err(share_err)?;
        }
        if let Ok(entries) = std::fs::read_dir(shared_dir) {
            for e in entries.flatten() {
                let n = e.file_name().to_string_lossy().into_owned();
                if n.starts_with(&prefix) && n != name {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        Ok(Self {
            map: MappedMap::open(&shared, false)?,
        })
    }
}

/// What a look at the map store found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StorePoll {
    /// The version served is the store's current one (or one already refused).
    Unchanged,
    /// Another version is served now.
    Switched {
        /// The version served before (0: none).
        from: u64,
        /// The version served now.
        to: u64,
    },
    /// The current version does not load; the one served stays.
    Refused {
        /// The version.
        version: u64,
        /// Why.
        why: String,
    },
    /// The store itself cannot be read.
    StoreError(String),
}

/// Another box's layers, as its bridge hands them on (issue #25).
struct RemoteBox {
    /// Its venue slot: its tracks reach the optimizer as `venue_track_id(slot, id)`.
    slot: u16,
    layers: DynamicMap,
    /// This box's wall clock when its bridge was last heard, ns.
    last_heard_ns: u64,
    /// Its wall clock minus ours, as its bridge measured, µs.
    clock_offset_us: i64,
    /// Its newest observation time, on this box's clock.
    latest_t_us: u64,
    /// Frames taken from it.
    frames_in: u64,
    /// Whether it went silent (its layers were dropped) and has not been heard since.
    silent: bool,
}

/// What one other box of the venue looks like from here, for the heartbeat and status.
#[derive(Debug, Clone, PartialEq)]
pub struct RemoteBoxStatus {
    /// Its name.
    pub name: String,
    /// Its venue slot.
    pub slot: u16,
    /// Seconds since its bridge was heard.
    pub age_s: f64,
    /// Silent for longer than `short_term_s`: its layers were dropped.
    pub silent: bool,
    /// Dynamic plus scene-update points held for it.
    pub points: usize,
    /// Its clock's offset from ours, ms.
    pub clock_offset_ms: f64,
    /// Frames taken from it.
    pub frames_in: u64,
}

/// One line of status for the venue's other boxes: each one's points and frames taken, or
/// that it is silent ("venue: b2 1520 points of 61 frames, b3 SILENT 4.2s").
pub fn venue_summary(boxes: &[RemoteBoxStatus]) -> String {
    let each: Vec<String> = boxes
        .iter()
        .map(|b| {
            if b.silent {
                format!("{} SILENT {:.1}s", b.name, b.age_s)
            } else {
                format!("{} {} points of {} frames", b.name, b.points, b.frames_in)
            }
        })
        .collect();
    format!("venue: {}", each.join(", "))
}

/// Why another box's message was not taken.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RemoteRefused {
    /// The message names no valid box.
    #[error("remote features without a valid source box ({0:?})")]
    NoSource(String),
    /// More boxes than `max_remote_boxes`.
    #[error("box {0}: already {1} other boxes kept (mapserver.max_remote_boxes)")]
    TooManyBoxes(String, usize),
}

/// The map server's state: static map, dynamic layers and the latest box time seen.
pub struct MapServer {
    static_map: Option<SharedStaticMap>,
    dynamic: DynamicMap,
    latest_t_us: u64,
    scratch: Vec<MapPoint>,
    /// The venue's other boxes, by name (issue #25).
    remote: std::collections::BTreeMap<String, RemoteBox>,
    remote_config: DynamicMapConfig,
    max_remote_boxes: usize,
    silent_after_ns: u64,
    remote_scratch: Vec<MapPoint>,
    state_file: Option<PathBuf>,
    /// A store version that did not load (not tried again until the store changes).
    refused_version: Option<u64>,
}

impl MapServer {
    /// A server over `static_map` (None when none is configured or it failed to load).
    pub fn new(config: &MapServerConfig, static_map: Option<SharedStaticMap>) -> Self {
        let positions = static_map
            .as_ref()
            .map(|s| s.map.points().iter().map(|p| p.xyz).collect())
            .unwrap_or_default();
        let state_file = config
            .state_dir
            .as_ref()
            .map(|dir| dir.join("dynamic_layers.bin"));
        let mut remote_config = config.dynamic();
        remote_config.max_dynamic_features = (remote_config.max_dynamic_features / 4).max(1);
        remote_config.max_scene_update_points = (remote_config.max_scene_update_points / 4).max(1);
        Self {
            static_map,
            dynamic: DynamicMap::new(config.dynamic(), positions),
            latest_t_us: 0,
            scratch: Vec::new(),
            remote: Default::default(),
            remote_config,
            max_remote_boxes: config.max_remote_boxes,
            silent_after_ns: (config.short_term_s * 1e9) as u64,
            remote_scratch: Vec::new(),
            state_file,
            refused_version: None,
        }
    }

    /// Follows a lifelong map store: when its current version is not the one served, loads
    /// and serves it. A version that does not load is refused once (the one served stays)
    /// and not tried again until the store's current version changes.
    pub fn follow_store(
        &mut self,
        store: &static_map::store::MapStore,
        shared_dir: &Path,
        domain: &str,
    ) -> StorePoll {
        let current = match store.current() {
            Ok(v) => v,
            Err(e) => return StorePoll::StoreError(e.to_string()),
        };
        if current == self.static_version() || self.refused_version == Some(current) {
            return StorePoll::Unchanged;
        }
        match SharedStaticMap::load(&store.path_of(current), shared_dir, domain) {
            Ok(map) => {
                let from = self.static_version();
                self.switch_static(map);
                self.refused_version = None;
                StorePoll::Switched { from, to: current }
            }
            Err(e) => {
                self.refused_version = Some(current);
                StorePoll::Refused {
                    version: current,
                    why: e.to_string(),
                }
            }
        }
    }

    /// Serves `static_map` from now on (a new version of a lifelong map, or a rollback).
    pub fn switch_static(&mut self, static_map: SharedStaticMap) {
        self.dynamic
            .set_static_positions(static_map.map.points().iter().map(|p| p.xyz).collect());
        self.static_map = Some(static_map);
    }

    /// Restores persisted layers; Ok(None) when there is no state file yet. The other
    /// boxes' layers come back too, each in its old venue slot, as heard now: a box that
    /// does not speak within `short_term_s` of the restart is dropped as any silent one. A
    /// damaged file of another box is skipped and named in the log, never fatal.
    pub fn restore(&mut self) -> Result<Option<dynamic_map::Restored>, dynamic_map::StateError> {
        self.restore_remote();
        let Some(path) = &self.state_file else {
            return Ok(None);
        };
        if !path.exists() {
            return Ok(None);
        }
        let version = self.static_version();
        self.dynamic.load(path, version).map(Some)
    }

    /// Where another box's layers persist: `<state_dir>/remote/<slot>-<box>.bin`.
    fn remote_dir(&self) -> Option<PathBuf> {
        Some(self.state_file.as_ref()?.parent()?.join("remote"))
    }

    fn restore_remote(&mut self) {
        let Some(dir) = self.remote_dir() else { return };
        let Ok(entries) = std::fs::read_dir(&dir) else {
            return;
        };
        let version = self.static_version();
        let now = evsbox_schemas::message_header::wall_clock_ns();
        for entry in entries.flatten() {
            let path = entry.path();
            let Some((slot, name)) = path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_suffix(".bin"))
                .and_then(|n| n.split_once('-'))
                .and_then(|(slot, name)| Some((slot.parse::<u16>().ok()?, name.to_string())))
                .filter(|(slot, name)| *slot > 0 && valid_box_name(name))
            else {
                continue;
            };
            if self.remote.len() >= self.max_remote_boxes
                || self.remote.values().any(|r| r.slot == slot)
            {
                continue;
            }
            let mut layers = DynamicMap::new(self.remote_config.clone(), Vec::new());
            match layers.load(&path, version) {
                Ok(restored) => {
                    tracing::info!(r#box = %name, slot, %restored, "layers of a box of the venue restored");
                    self.remote.insert(
                        name,
                        RemoteBox {
                            slot,
                            layers,
                            last_heard_ns: now,
                            clock_offset_us: 0,
                            latest_t_us: 0,
                            frames_in: 0,
                            silent: false,
                        },
                    );
                }
                Err(e) => tracing::warn!(error = %e, "layers of a box of the venue not restored"),
            }
        }
    }

    /// Saves the layers (when a state directory is configured), this box's and each other
    /// box's that is heard; a silent box's file goes, as its layers went.
    pub fn persist(&self) -> std::io::Result<()> {
        let Some(path) = &self.state_file else {
            return Ok(());
        };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        self.dynamic.save(path, self.static_version())?;
        let Some(dir) = self.remote_dir() else {
            return Ok(());
        };
        if self.remote.is_empty() && !dir.exists() {
            return Ok(());
        }
        std::fs::create_dir_all(&dir)?;
        for (name, remote) in &self.remote {
            let file = dir.join(format!("{}-{name}.bin", remote.slot));
            if remote.silent {
                match std::fs::remove_file(&file) {
                    Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
                    _ => {}
                }
            } else {
                remote.layers.save(&file, self.static_version())?;
            }
        }
        Ok(())
    }

    /// Version of the static map served (0 = none).
    pub fn static_version(&self) -> u64 {
        self.static_map
            .as_ref()
            .map(|s| s.map.version())
            .unwrap_or(0)
    }

    /// Version of the dynamic layers.
    pub fn dynamic_version(&self) -> u64 {
        self.dynamic.version()
    }

    /// The status note's words for the static map served: version, size and how far its
    /// claims are widened (or that they were never checked, and how to check them).
    pub fn static_note(&self) -> String {
        let Some(s) = self.static_map.as_ref() else {
            return String::new();
        };
        let claims = match s.map.measured_claim_scale() {
            Some(scale) => format!("claims widened ×{scale:.2}"),
            None => "claims not checked (`evsbox map claims MAP --out NEW`)".to_string(),
        };
        format!(
            "static map v{} with {} points, {claims}",
            s.map.version(),
            s.map.points().len()
        )
    }

    /// Points of the static map.
    pub fn static_points(&self) -> usize {
        self.static_map
            .as_ref()
            .map(|s| s.map.points().len())
            .unwrap_or(0)
    }

    /// Layer sizes and memory for the heartbeat.
    pub fn layers(&self) -> (dynamic_map::LayerCounts, usize) {
        let remote: usize = self.remote.values().map(|r| r.layers.memory_bytes()).sum();
        (self.dynamic.counts(), self.dynamic.memory_bytes() + remote)
    }

    /// A frame of dynamic features from the depth stage.
    pub fn on_features(&mut self, header: &DynamicFeaturesHeader, features: &[DynamicFeature]) {
        self.latest_t_us = self.latest_t_us.max(header.t_us);
        self.dynamic.insert(header.t_us, features);
    }

    /// Expires short-term features relative to the newest box time seen, and drops the
    /// layers of every other box not heard for `short_term_s` at `now_ns` (wall clock): what
    /// a silent box saw can no longer be told from what is gone.
    pub fn expire(&mut self, now_ns: u64) {
        self.dynamic.expire(self.latest_t_us);
        let local = self.latest_t_us;
        for remote in self.remote.values_mut() {
            if now_ns.saturating_sub(remote.last_heard_ns) > self.silent_after_ns {
                if !remote.silent {
                    tracing::warn!(
                        slot = remote.slot,
                        "a box of the venue went silent: its layers are dropped"
                    );
                    remote.layers = DynamicMap::new(self.remote_config.clone(), Vec::new());
                    remote.silent = true;
                }
            } else {
                remote.layers.expire(remote.latest_t_us.max(local));
            }
        }
    }

    /// A message of another box's bridge at `now_ns` (wall clock): its features join that
    /// box's layers (track ids in its venue slot), a keep-alive only says it is heard.
    /// Returns the floor positions of its tracks in the frame (for the holder association).
    pub fn on_remote(
        &mut self,
        header: &RemoteFeaturesHeader,
        features: &[DynamicFeature],
        now_ns: u64,
    ) -> Result<Vec<TrackFloor>, RemoteRefused> {
        let name = header.source_box.as_str();
        if !valid_box_name(name) {
            return Err(RemoteRefused::NoSource(name.to_string()));
        }
        if !self.remote.contains_key(name) {
            if self.remote.len() >= self.max_remote_boxes {
                return Err(RemoteRefused::TooManyBoxes(
                    name.to_string(),
                    self.max_remote_boxes,
                ));
            }
            // The lowest slot no box holds (restored boxes keep theirs).
            let slot = (1..=u16::MAX)
                .find(|s| self.remote.values().all(|r| r.slot != *s))
                .expect("fewer boxes than slots");
            tracing::info!(r#box = name, slot, "a box of the venue is heard");
            self.remote.insert(
                name.to_string(),
                RemoteBox {
                    slot,
                    layers: DynamicMap::new(self.remote_config.clone(), Vec::new()),
                    last_heard_ns: now_ns,
                    clock_offset_us: 0,
                    latest_t_us: 0,
                    frames_in: 0,
                    silent: false,
                },
            );
        }
        let remote = self.remote.get_mut(name).expect("inserted above");
        if remote.silent {
            tracing::info!(
                r#box = name,
                slot = remote.slot,
                "a silent box of the venue is heard again"
            );
            remote.silent = false;
        }
        remote.last_heard_ns = now_ns;
        remote.clock_offset_us = header.clock_offset_us;
        let n = (header.count as usize).min(features.len());
        if n == 0 {
            return Ok(Vec::new());
        }
        let slot = remote.slot;
        let named: Vec<DynamicFeature> = features[..n]
            .iter()
            .map(|f| DynamicFeature {
                track_id: venue_track_id(slot, f.track_id),
                ..*f
            })
            .collect();
        remote.latest_t_us = remote.latest_t_us.max(header.t_us);
        remote.frames_in += 1;
        remote.layers.insert(header.t_us, &named);
        Ok(dynamic_map::track_floors(&named))
    }

    /// The venue's other boxes as seen from here at `now_ns`, by slot.
    pub fn remote_boxes(&self, now_ns: u64) -> Vec<RemoteBoxStatus> {
        let mut out: Vec<RemoteBoxStatus> = self
            .remote
            .iter()
            .map(|(name, r)| {
                let counts = r.layers.counts();
                RemoteBoxStatus {
                    name: name.clone(),
                    slot: r.slot,
                    age_s: now_ns.saturating_sub(r.last_heard_ns) as f64 / 1e9,
                    silent: r.silent,
                    points: counts.dynamic + counts.scene_update,
                    clock_offset_ms: r.clock_offset_us as f64 / 1e3,
                    frames_in: r.frames_in,
                }
            })
            .collect();
        out.sort_by_key(|r| r.slot);
        out
    }

    /// The reply to `request` and the points of its slice.
    pub fn answer(&mut self, request: &MapSnapshotRequest) -> (MapSnapshotDescriptor, &[MapPoint]) {
        let max = (request.max_points as usize).min(evsbox_schemas::services::MAX_SNAPSHOT_POINTS);
        let mut truncated =
            self.dynamic
                .snapshot(request.t_us, request.layers, max, &mut self.scratch);
        // Every other box's layers after this box's own: a cut keeps our own first.
        for remote in self.remote.values().filter(|r| !r.silent) {
            let room = max - self.scratch.len();
            truncated |= remote.layers.snapshot(
                request.t_us,
                request.layers,
                room,
                &mut self.remote_scratch,
            );
            self.scratch.extend_from_slice(&self.remote_scratch);
        }
        let mut reply = MapSnapshotDescriptor::zeroed();
        reply.query_id = request.query_id;
        reply.t_us = request.t_us;
        reply.static_map_version = self.static_version();
        reply.dynamic_version = self.dynamic.version();
        reply.static_points = self.static_points() as u64;
        use evsbox_schemas::optimizer_to_mapserver::MapLayer;
        reply.scene_update_points = self
            .scratch
            .iter()
            .filter(|p| p.layer == MapLayer::SceneUpdate as u32)
            .count() as u32;
        reply.dynamic_points = self
            .scratch
            .iter()
            .filter(|p| p.layer == MapLayer::Dynamic as u32)
            .count() as u32;
        reply.truncated = truncated as u32;
        match &self.static_map {
            Some(s) => {
                reply.status = STATUS_OK;
                reply.static_map_path = FixedStr::new(&s.map.path().to_string_lossy());
            }
            None => {
                reply.status = STATUS_NO_STATIC_MAP;
                reply.static_map_path = FixedStr::empty();
            }
        }
        (reply, &self.scratch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_runtime::config::EvsboxConfig;

    fn config(dir: &Path) -> MapServerConfig {
        let mut c: MapServerConfig = EvsboxConfig::load(None)
            .unwrap()
            .section("mapserver")
            .unwrap();
        c.shared_dir = dir.join("shm").display().to_string();
        c.state_dir = Some(dir.join("state"));
        std::fs::create_dir_all(&c.shared_dir).unwrap();
        c
    }

    fn request(t_us: u64) -> MapSnapshotRequest {
        let mut r = MapSnapshotRequest::zeroed();
        r.query_id = 42;
        r.t_us = t_us;
        r.layers = 7;
        r.max_points = 100;
        r
    }

    #[test]
    fn without_a_static_map_the_dynamic_layers_are_still_served() {
        let dir = tempfile::tempdir().unwrap();
        let mut server = MapServer::new(&config(dir.path()), None);
        let mut header = DynamicFeaturesHeader::zeroed();
        header.t_us = 1_000_000;
        let mut f: DynamicFeature = unsafe { core::mem::zeroed() };
        f.track_id = 3;
        server.on_features(&header, &[f]);
        let (reply, points) = server.answer(&request(1_100_000));
        assert_eq!(
            (reply.query_id, reply.status, reply.dynamic_points),
            (42, STATUS_NO_STATIC_MAP, 1)
        );
        assert_eq!(points.len(), 1);
        assert!(reply.static_map_path.is_empty());
    }

    #[test]
    fn a_store_is_followed_and_a_damaged_version_refused_once() {
        use static_map::store::{MapStore, Origin};
        let dir = tempfile::tempdir().unwrap();
        let config = config(dir.path());
        let store = MapStore::at(&dir.path().join("store"));
        let map =
            |n: usize| static_map::StaticMap::from_positions((0..n).map(|i| [i as f64, 0.0, 0.0]));
        store.add(&map(2), None, Origin::Added, "").unwrap();
        let (file, found) = resolve_static_map(store.dir()).unwrap();
        assert!(found.is_some());
        let shared = Path::new(&config.shared_dir);
        let first = SharedStaticMap::load(&file, shared, "t").unwrap();
        let mut server = MapServer::new(&config, Some(first));
        assert_eq!(
            server.follow_store(&store, shared, "t"),
            StorePoll::Unchanged
        );
        store.add(&map(3), Some(1), Origin::Refresh, "").unwrap();
        assert_eq!(
            server.follow_store(&store, shared, "t"),
            StorePoll::Switched { from: 1, to: 2 }
        );
        assert_eq!(server.static_points(), 3);
        store.rollback(1).unwrap();
        assert_eq!(
            server.follow_store(&store, shared, "t"),
            StorePoll::Switched { from: 2, to: 1 }
        );
        assert_eq!(server.static_points(), 2);
        // Version 3 damaged on disk: refused once, the served version stays, no retry.
        store.add(&map(4), Some(1), Origin::Refresh, "").unwrap();
        std::fs::write(store.path_of(3), b"EVSMAP\r\ntruncated").unwrap();
        assert!(matches!(
            server.follow_store(&store, shared, "t"),
            StorePoll::Refused { version: 3, .. }
        ));
        assert_eq!(
            server.follow_store(&store, shared, "t"),
            StorePoll::Unchanged
        );
        assert_eq!((server.static_version(), server.static_points()), (1, 2));
    }

    #[test]
    fn static_map_is_shared_once_and_named_in_replies() {
        let dir = tempfile::tempdir().unwrap();
        let c = config(dir.path());
        let source = dir.path().join("venue.evsmap");
        let mut map = static_map::StaticMap::empty();
        map.version = 5;
        map.points.push(static_map::model::Point {
            id: 1,
            xyz: [1.0, 2.0, 3.0],
            rgb: [0; 3],
            error: 0.1,
            track: vec![],
        });
        static_map::format::write(&map, &source).unwrap();
        let shared = SharedStaticMap::load(&source, Path::new(&c.shared_dir), "t").unwrap();
        let path = shared.map.path().to_path_buf();
        assert_eq!(path.file_name().unwrap(), "evsbox_t_static_map_v5.evsmap");
        let mut server = MapServer::new(&c, Some(shared));
        assert_eq!(
            server.static_note(),
            "static map v5 with 1 points, claims not checked (`evsbox map claims MAP --out NEW`)"
        );
        let (reply, _) = server.answer(&request(0));
        assert_eq!(
            (reply.status, reply.static_map_version, reply.static_points),
            (STATUS_OK, 5, 1)
        );
        assert_eq!(reply.static_map_path.as_str(), path.to_str().unwrap());
        // A corrupt source is refused with its reason; the shared copy is not replaced.
        let mut bytes = std::fs::read(&source).unwrap();
        let n = bytes.len();
        bytes[n - 1] ^= 1;
        std::fs::write(&source, bytes).unwrap();
        let e = SharedStaticMap::load(&source, Path::new(&c.shared_dir), "t")
            .err()
            .unwrap();
        assert!(e.to_string().contains("checksum"), "{e}");
        assert!(MappedMap::open(&path, true).is_ok());
    }

    /// Issue #25: another box's features are served beside ours with its tracks in its venue
    /// slot, dropped when its bridge goes silent (ours stay), and taken again when it is
    /// heard again, in the same slot.
    #[test]
    fn other_boxes_layers_are_kept_apart_and_dropped_when_silent() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = config(dir.path());
        c.max_remote_boxes = 1;
        let mut server = MapServer::new(&c, None);
        let mut own = DynamicFeaturesHeader::zeroed();
        own.t_us = 1_000_000;
        let mut f: DynamicFeature = unsafe { core::mem::zeroed() };
        f.track_id = 3;
        f.position = [1.0, 2.0, 1.5];
        server.on_features(&own, &[f]);
        let mut theirs = RemoteFeaturesHeader::zeroed();
        theirs.source_box = FixedStr::new("box3");
        theirs.t_us = 1_000_000;
        theirs.count = 2;
        theirs.clock_offset_us = -1_500;
        let now = 1_700_000_000_000_000_000u64;
        let floors = server.on_remote(&theirs, &[f, f], now).unwrap();
        assert_eq!(floors.len(), 1);
        assert_eq!(floors[0].track_id, venue_track_id(1, 3));
        let tracks = |server: &mut MapServer| {
            let mut ids: Vec<u64> = server
                .answer(&request(1_100_000))
                .1
                .iter()
                .map(|p| p.track_id)
                .collect();
            ids.sort();
            ids
        };
        assert_eq!(
            tracks(&mut server),
            vec![3, venue_track_id(1, 3), venue_track_id(1, 3)]
        );
        let status = &server.remote_boxes(now)[0];
        assert_eq!(
            (
                status.name.as_str(),
                status.slot,
                status.points,
                status.silent
            ),
            ("box3", 1, 2, false)
        );
        assert_eq!(status.clock_offset_ms, -1.5);
        assert_eq!(
            venue_summary(&server.remote_boxes(now)),
            "venue: box3 2 points of 1 frames"
        );
        // Not heard for longer than short_term_s (2 s): its layers go, ours stay.
        server.expire(now + 2_100_000_000);
        assert!(server.remote_boxes(now + 2_100_000_000)[0].silent);
        assert_eq!(
            venue_summary(&server.remote_boxes(now + 2_100_000_000)),
            "venue: box3 SILENT 2.1s"
        );
        assert_eq!(tracks(&mut server), vec![3]);
        // A keep-alive: heard again, same slot, nothing to serve until it sends a frame.
        let mut alive = RemoteFeaturesHeader::zeroed();
        alive.source_box = FixedStr::new("box3");
        assert!(server
            .on_remote(&alive, &[], now + 3_000_000_000)
            .unwrap()
            .is_empty());
        assert!(!server.remote_boxes(now + 3_000_000_000)[0].silent);
        server
            .on_remote(&theirs, &[f], now + 3_000_000_000)
            .unwrap();
        assert_eq!(tracks(&mut server), vec![3, venue_track_id(1, 3)]);
        // A second box beyond max_remote_boxes, and a message naming none, are refused.
        let mut other = theirs;
        other.source_box = FixedStr::new("box4");
        assert_eq!(
            server.on_remote(&other, &[f], now).unwrap_err(),
            RemoteRefused::TooManyBoxes("box4".into(), 1)
        );
        other.source_box = FixedStr::new("");
        assert!(matches!(
            server.on_remote(&other, &[f], now),
            Err(RemoteRefused::NoSource(_))
        ));
    }

    /// Another box's layers survive a restart of this mapserver, in their old slot; a
    /// damaged file of another box is skipped, and this box's own layers still load.
    #[test]
    fn other_boxes_layers_survive_a_restart_in_their_slots() {
        let dir = tempfile::tempdir().unwrap();
        let c = config(dir.path());
        let mut server = MapServer::new(&c, None);
        let mut f: DynamicFeature = unsafe { core::mem::zeroed() };
        f.track_id = 9;
        let now = evsbox_schemas::message_header::wall_clock_ns();
        for name in ["box2", "box3"] {
            let mut theirs = RemoteFeaturesHeader::zeroed();
            theirs.source_box = FixedStr::new(name);
            theirs.t_us = 500;
            theirs.count = 1;
            server.on_remote(&theirs, &[f], now).unwrap();
        }
        server.persist().unwrap();
        std::fs::write(dir.path().join("state/remote/7-box9.bin"), b"not layers").unwrap();
        let mut again = MapServer::new(&c, None);
        again.restore().unwrap();
        let boxes = again.remote_boxes(now);
        let seen: Vec<(&str, u16, usize)> = boxes
            .iter()
            .map(|b| (b.name.as_str(), b.slot, b.points))
            .collect();
        assert_eq!(seen, vec![("box2", 1, 1), ("box3", 2, 1)]);
        let (_, points) = again.answer(&request(600));
        assert!(points.iter().any(|p| p.track_id == venue_track_id(2, 9)));
        // A new box takes the lowest free slot.
        let mut new = RemoteFeaturesHeader::zeroed();
        new.source_box = FixedStr::new("box4");
        again.on_remote(&new, &[], now).unwrap();
        assert_eq!(again.remote_boxes(now)[2].slot, 3);
        // Silent: its file goes with its layers.
        again.expire(now + 10_000_000_000);
        again.persist().unwrap();
        assert!(!dir.path().join("state/remote/1-box2.bin").exists());
    }

    #[test]
    fn layers_survive_a_restart() {
        let dir = tempfile::tempdir().unwrap();
        let c = config(dir.path());
        let mut server = MapServer::new(&c, None);
        let mut header = DynamicFeaturesHeader::zeroed();
        header.t_us = 500;
        let f: DynamicFeature = unsafe { core::mem::zeroed() };
        server.on_features(&header, &[f, f]);
        server.persist().unwrap();
        let mut again = MapServer::new(&c, None);
        let said = again.restore().unwrap().unwrap();
        assert_eq!(said.dynamic, 2, "{said}");
        assert_eq!(again.answer(&request(600)).1.len(), 2);
    }
}
