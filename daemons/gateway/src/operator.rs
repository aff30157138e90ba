//! The operator's page on the admin listener (`[gateway] admin_listen`): what the box sees and
//! does, live, in a browser, beside `GET /metrics` for Prometheus.
//!
//! - `GET /` the page (`web/`: HTML, script and style embedded in the binary; no build step,
//!   no CDN), `GET /api/state` its data as JSON, `GET /api/events` the same as Server-Sent
//!   Events once a second, `GET /api/frame/event.png` and `/api/frame/rgb.jpg` the latest
//!   frame pair, `GET /api/map/static` the static map from above, `GET /metrics`.
//! - Shown: every daemon's heartbeat, the latest event image with the tracker's boxes and its
//!   RGB frame, a top-down view (static map, dynamic points and their tracks now, the last
//!   phone fixes with their accuracy), recent queries with status and reason, the calibration
//!   files and the last `calibrate sync-check`, the map versions.
//! - On loopback the listener is open, as before. On a LAN address it takes an admin token
//!   (`evsbox token issue NAME --admin`): `Authorization: Bearer` (Prometheus'
//!   `authorization` setting) or the cookie that `POST /login` sets for a browser.
//!
//! Owns: the page's data model, its encoding (PNG/JPEG, JSON) and its routes. Never: IPC
//! (`main.rs` feeds [`OperatorView`] from the heartbeats, frame pairs, tracks and map
//! snapshots), and never an image of a phone's query (only its outcome is kept).

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};

use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use evsbox_api::tokens::{bearer, Role, TokenCache};
use evsbox_schemas::capture_to_preprocess::PixelFormat;
use evsbox_schemas::daemons_to_monitor::{DaemonState, Heartbeat};
use evsbox_schemas::message_header::wall_clock_ns;
use evsbox_schemas::optimizer_to_mapserver::{MapLayer, MapPoint, MapSnapshotDescriptor};
use evsbox_schemas::preprocess_to_tracker::{ElementType, FramePairHeader, PlaneKind};
use evsbox_schemas::tracker_to_depth::Tracks;
use serde::Serialize;

use crate::metrics::{exposition, is_fresh, Heartbeats, CONTENT_TYPE};

/// Queries the page lists (the newest first).
pub const RECENT_QUERIES: usize = 32;
/// Static-map points drawn from above; a larger map is thinned evenly.
pub const TOP_DOWN_STATIC_POINTS: usize = 6000;
/// Dynamic points asked of the mapserver each refresh.
pub const TOP_DOWN_DYNAMIC_POINTS: u32 = 3000;
/// Tracks messages kept, to find the boxes of the frame shown.
const TRACK_HISTORY: usize = 16;
/// The admin cookie's name.
const COOKIE: &str = "evsbox_admin";

/// The outcome of one phone query, as the page lists it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct QueryRecord {
    /// When it was answered, ms since the Unix epoch.
    pub unix_ms: u64,
    /// The device's token id (empty when it had none).
    pub device: String,
    /// The HTTP status of the answer.
    pub status: u16,
    /// `localized`, or the error code of the contract.
    pub code: String,
    /// The optimizer's note, or the error's message.
    pub reason: String,
    /// The pose, map frame, when localized.
    pub position: Option<[f64; 3]>,
    /// Claimed position accuracy, m.
    pub accuracy_m: Option<f64>,
    /// Static and dynamic inliers.
    pub inliers: Option<[u32; 2]>,
    /// Time from the request to the answer, ms.
    pub total_ms: f64,
}

/// The last [`RECENT_QUERIES`] outcomes, shared between the phone API and the page.
#[derive(Debug, Default)]
pub struct RecentQueries {
    queries: Mutex<VecDeque<QueryRecord>>,
    total: AtomicU64,
}

impl RecentQueries {
    /// Keeps `record`, dropping the oldest beyond [`RECENT_QUERIES`].
    pub fn push(&self, record: QueryRecord) {
        self.total.fetch_add(1, Ordering::Relaxed);
        if let Ok(mut q) = self.queries.lock() {
            if q.len() == RECENT_QUERIES {
                q.pop_back();
            }
            q.push_front(record);
        }
    }

    /// Newest first.
    pub fn list(&self) -> Vec<QueryRecord> {
        self.queries
            .lock()
            .map(|q| q.iter().cloned().collect())
            .unwrap_or_default()
    }

    /// Queries recorded since start.
    pub fn total(&self) -> u64 {
        self.total.load(Ordering::Relaxed)
    }
}

/// The latest frame pair, encoded for the browser.
#[derive(Debug, Clone)]
pub struct FrameImages {
    /// RGB frame id.
    pub frame_id: u64,
    /// Window end on the event clock, µs.
    pub t_us: u64,
    /// Events in the window.
    pub events: u64,
    /// The event-count plane as a PNG (brighter = more events), and its size.
    pub event_png: Vec<u8>,
    /// Event image size, px.
    pub event_size: [u32; 2],
    /// The RGB plane as a JPEG, when the pair has one in a displayable format.
    pub rgb_jpeg: Option<Vec<u8>>,
    /// RGB size, px.
    pub rgb_size: [u32; 2],
}

/// Why a frame pair could not be shown.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// A plane is missing or out of bounds.
    #[error(transparent)]
    Plane(#[from] evsbox_schemas::preprocess_to_tracker::PlaneError),
    /// Encoding failed.
    #[error("encoding the {what} image: {source}")]
    Encode {
        /// Which image.
        what: &'static str,
        /// The encoder's reason.
        #[source]
        source: image::ImageError,
    },
}

/// Encodes a frame pair's event-count plane (PNG) and RGB plane (JPEG).
pub fn encode_frame(header: &FramePairHeader, payload: &[u8]) -> Result<FrameImages, FrameError> {
    let counts = header.plane(PlaneKind::EventCount, ElementType::U16, payload)?;
    let (w, h) = (counts.width() as u32, counts.height() as u32);
    // 0 events black, one event dim, five or more white: a venue's motion reads at a glance.
    let gray: Vec<u8> = counts
        .to_u16()
        .into_iter()
        .map(|n| {
            if n == 0 {
                0
            } else {
                (60 + 40 * n as u32).min(255) as u8
            }
        })
        .collect();
    use image::ImageEncoder;
    let mut event_png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut event_png)
        .write_image(&gray, w, h, image::ExtendedColorType::L8)
        .map_err(|source| FrameError::Encode {
            what: "event",
            source,
        })?;
    let (mut rgb_jpeg, mut rgb_size) = (None, [0, 0]);
    if let Ok(rgb) = header.plane(PlaneKind::Rgb, ElementType::U8, payload) {
        let (rw, rh) = (rgb.width(), rgb.height());
        let format = PixelFormat::from_u32(rgb.desc.pixel_format);
        let pixels: Option<Vec<u8>> = match (format, rgb.desc.channels) {
            (Some(PixelFormat::Rgb8), 3) => {
                Some((0..rh).flat_map(|y| rgb.row(y).to_vec()).collect())
            }
            (Some(PixelFormat::Bgr8), 3) => Some(
                (0..rh)
                    .flat_map(|y| {
                        rgb.row(y)
                            .chunks_exact(3)
                            .flat_map(|p| [p[2], p[1], p[0]])
                            .collect::<Vec<_>>()
                    })
                    .collect(),
            ),
            (Some(PixelFormat::Mono8), 1) => rgb
                .to_gray()
                .map(|g| g.into_iter().flat_map(|v| [v, v, v]).collect()),
            _ => None,
        };
        if let Some(pixels) = pixels {
            let mut jpeg = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 80)
                .write_image(
                    &pixels,
                    rw as u32,
                    rh as u32,
                    image::ExtendedColorType::Rgb8,
                )
                .map_err(|source| FrameError::Encode {
                    what: "RGB",
                    source,
                })?;
            rgb_jpeg = Some(jpeg);
            rgb_size = [rw as u32, rh as u32];
        }
    }
    Ok(FrameImages {
        frame_id: header.frame_id,
        t_us: header.window_end_us,
        events: header.event_count,
        event_png,
        event_size: [w, h],
        rgb_jpeg,
        rgb_size,
    })
}

/// One tracked box, event-image pixels.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TrackBox {
    /// Track id.
    pub id: u64,
    /// Left, top, width, height, px.
    pub bbox: [f32; 4],
    /// Confidence 0..1.
    pub score: f32,
    /// Class id (0 = generic moving object).
    pub class_id: u32,
    /// Frames since it was last matched (0 = this frame).
    pub missed_frames: u32,
}

/// The tracker's boxes of one frame.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FrameTracks {
    /// Frame.
    pub frame_id: u64,
    /// Its time on the event clock, µs.
    pub t_us: u64,
    /// `classical` or `onnx`.
    pub backend: &'static str,
    /// The boxes.
    pub tracks: Vec<TrackBox>,
}

impl From<&Tracks> for FrameTracks {
    fn from(t: &Tracks) -> Self {
        Self {
            frame_id: t.frame_id,
            t_us: t.t_us,
            backend: if t.backend == 2 { "onnx" } else { "classical" },
            tracks: t.tracks[..(t.count as usize).min(t.tracks.len())]
                .iter()
                .map(|k| TrackBox {
                    id: k.id,
                    bbox: k.bbox,
                    score: k.score,
                    class_id: k.class_id,
                    missed_frames: k.missed_frames,
                })
                .collect(),
        }
    }
}

/// The static map from above (z up, docs/dataset.md): x, y of its points, thinned.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct StaticTopDown {
    /// Map file version.
    pub version: u64,
    /// The map file.
    pub path: String,
    /// Points in the map.
    pub points_total: u64,
    /// min x, min y, max x, max y of all its points, m.
    pub bounds: [f64; 4],
    /// x, y of at most [`TOP_DOWN_STATIC_POINTS`], m.
    pub points: Vec<[f32; 2]>,
}

impl StaticTopDown {
    /// The map file at `path` (mapped read-only, as the optimizer maps it), from above.
    pub fn open(path: &Path, version: u64) -> Result<Self, evsbox_static_map::MapFileError> {
        let map = evsbox_static_map::format::MappedMap::open(path, false)?;
        let xyz: Vec<[f64; 3]> = map.points().iter().map(|p| p.xyz).collect();
        Ok(Self::from_points(
            version,
            &path.display().to_string(),
            &xyz,
        ))
    }

    /// From the positions of a map's points, thinned evenly to [`TOP_DOWN_STATIC_POINTS`].
    pub fn from_points(version: u64, path: &str, xyz: &[[f64; 3]]) -> Self {
        let mut bounds = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for p in xyz.iter().filter(|p| p.iter().all(|v| v.is_finite())) {
            bounds = [
                bounds[0].min(p[0]),
                bounds[1].min(p[1]),
                bounds[2].max(p[0]),
                bounds[3].max(p[1]),
            ];
        }
        if !bounds[0].is_finite() {
            bounds = [0.0; 4];
        }
        let step = xyz.len().div_ceil(TOP_DOWN_STATIC_POINTS).max(1);
        Self {
            version,
            path: path.to_string(),
            points_total: xyz.len() as u64,
            bounds,
            points: xyz
                .iter()
                .step_by(step)
                .filter(|p| p[0].is_finite() && p[1].is_finite())
                .map(|p| [p[0] as f32, p[1] as f32])
                .collect(),
        }
    }
}

/// One dynamic or scene-update point from above.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TopDownPoint {
    /// x, y, m.
    pub xy: [f32; 2],
    /// Its track (0 for scene-update points).
    pub track: u64,
    /// `dynamic` or `scene_update`.
    pub layer: &'static str,
}

/// What the mapserver holds now, besides the static map.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct LiveLayers {
    /// When the mapserver answered, ms since the Unix epoch (0 = never).
    pub unix_ms: u64,
    /// The snapshot's time on the box clock, µs.
    pub t_us: u64,
    /// Static map version served.
    pub static_version: u64,
    /// Dynamic layers' version.
    pub dynamic_version: u64,
    /// Points in the static map.
    pub static_points: u64,
    /// Dynamic points alive now.
    pub dynamic_points: u32,
    /// Scene-update points.
    pub scene_update_points: u32,
    /// The mapserver's status (0 ok, 1 no static map).
    pub status: u32,
    /// The points, at most [`TOP_DOWN_DYNAMIC_POINTS`].
    pub points: Vec<TopDownPoint>,
}

impl LiveLayers {
    /// From a snapshot reply.
    pub fn from_snapshot(descriptor: &MapSnapshotDescriptor, points: &[MapPoint]) -> Self {
        Self {
            unix_ms: wall_clock_ns() / 1_000_000,
            t_us: descriptor.t_us,
            static_version: descriptor.static_map_version,
            dynamic_version: descriptor.dynamic_version,
            static_points: descriptor.static_points,
            dynamic_points: descriptor.dynamic_points,
            scene_update_points: descriptor.scene_update_points,
            status: descriptor.status,
            points: points
                .iter()
                .filter(|p| p.position[0].is_finite() && p.position[1].is_finite())
                .map(|p| TopDownPoint {
                    xy: [p.position[0] as f32, p.position[1] as f32],
                    track: p.track_id,
                    layer: if p.layer == MapLayer::SceneUpdate as u32 {
                        "scene_update"
                    } else {
                        "dynamic"
                    },
                })
                .collect(),
        }
    }
}

/// One calibration file's presence and version.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CalibrationFile {
    /// File name.
    pub name: &'static str,
    /// Whether it exists.
    pub present: bool,
    /// Its `version` field, when it has one.
    pub version: Option<u64>,
    /// Last change, s since the Unix epoch.
    pub modified_unix_s: Option<u64>,
}

/// The calibration directory as a technician checks it.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct CalibrationStatus {
    /// The directory (`[depth] calibration_dir`), empty when none is configured.
    pub dir: String,
    /// Intrinsics, extrinsics, registration report.
    pub files: Vec<CalibrationFile>,
    /// Box↔map registration σ, m (from extrinsics.json), when registered.
    pub registration_sigma_m: Option<f64>,
    /// The last `evsbox calibrate sync-check`: pass, its summary, mode, when.
    pub sync_check: Option<SyncCheckStatus>,
}

/// The verdict of the last sync check.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SyncCheckStatus {
    /// Whether it passed.
    pub pass: bool,
    /// Its summary in words.
    pub summary: String,
    /// `device` or `simulate`.
    pub mode: String,
    /// When it was written, s since the Unix epoch.
    pub modified_unix_s: Option<u64>,
}

fn modified_unix_s(path: &Path) -> Option<u64> {
    std::fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(SystemTime::UNIX_EPOCH).ok())
        .map(|d| d.as_secs())
}

impl CalibrationStatus {
    /// Reads what `dir` holds (missing or unreadable files are shown as such, never fatal).
    pub fn read(dir: Option<&Path>) -> Self {
        let Some(dir) = dir else {
            return Self::default();
        };
        let json = |name: &str| -> Option<serde_json::Value> {
            serde_json::from_str(&std::fs::read_to_string(dir.join(name)).ok()?).ok()
        };
        let files = [
            evsbox_vision::calibration::EVENT_INTRINSICS,
            evsbox_vision::calibration::RGB_INTRINSICS,
            evsbox_vision::calibration::EXTRINSICS,
            "registration.report.json",
        ]
        .into_iter()
        .map(|name| {
            let path = dir.join(name);
            CalibrationFile {
                name,
                present: path.is_file(),
                version: json(name).and_then(|v| v["version"].as_u64()),
                modified_unix_s: modified_unix_s(&path),
            }
        })
        .collect();
        let registration_sigma_m = json(evsbox_vision::calibration::EXTRINSICS)
            .and_then(|v| v["registration_sigma_m"].as_f64())
            .filter(|s| *s > 0.0);
        let sync_check = json("sync_check.json").map(|v| SyncCheckStatus {
            pass: v["verdict"]["pass"].as_bool().unwrap_or(false),
            summary: v["verdict"]["summary"].as_str().unwrap_or("").to_string(),
            mode: v["mode"].as_str().unwrap_or("").to_string(),
            modified_unix_s: modified_unix_s(&dir.join("sync_check.json")),
        });
        Self {
            dir: dir.display().to_string(),
            files,
            registration_sigma_m,
            sync_check,
        }
    }
}

/// One daemon as the page shows it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DaemonView {
    /// Name.
    pub daemon: String,
    /// Its state (`running`, `degraded`, …), `down` when the heartbeat is stale.
    pub state: String,
    /// Whether its heartbeat is fresh.
    pub alive: bool,
    /// Uptime at its last heartbeat, s.
    pub uptime_s: f64,
    /// Its note.
    pub note: String,
    /// Its last error.
    pub last_error: String,
    /// Counters, rates and gauges by name.
    pub metrics: BTreeMap<String, f64>,
}

/// Everything the page shows but the images and the static map.
#[derive(Debug, Clone, Serialize)]
pub struct PageState {
    /// The box's software version.
    pub version: &'static str,
    /// Wall clock, ms since the Unix epoch.
    pub unix_ms: u64,
    /// Every daemon that has sent a heartbeat, in pipeline order.
    pub daemons: Vec<DaemonView>,
    /// The frame shown (id, time, sizes), when one came.
    pub frame: Option<FrameInfo>,
    /// The tracker's boxes for that frame (or the nearest earlier).
    pub tracks: Option<FrameTracks>,
    /// Dynamic and scene-update points now.
    pub live: LiveLayers,
    /// Recent queries, newest first.
    pub queries: Vec<QueryRecord>,
    /// Queries since start.
    pub queries_total: u64,
    /// Calibration files and the last sync check.
    pub calibration: CalibrationStatus,
}

/// What the page needs to know about the images it fetches.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FrameInfo {
    /// Frame id (the image URLs carry it, so the browser fetches each once).
    pub frame_id: u64,
    /// Window end, event clock, µs.
    pub t_us: u64,
    /// Events in the window.
    pub events: u64,
    /// Event image size.
    pub event_size: [u32; 2],
    /// RGB size ([0, 0] when there is none).
    pub rgb_size: [u32; 2],
}

/// The page's data, fed by `main.rs` and read by the routes.
#[derive(Debug, Default)]
pub struct OperatorView {
    /// The latest heartbeat of each daemon (also `/metrics`).
    pub heartbeats: Heartbeats,
    frame: Mutex<Option<Arc<FrameImages>>>,
    tracks: Mutex<VecDeque<FrameTracks>>,
    live: Mutex<LiveLayers>,
    static_map: Mutex<Arc<StaticTopDown>>,
    calibration: Mutex<CalibrationStatus>,
    /// Recent queries (the phone API writes them).
    pub queries: Arc<RecentQueries>,
    /// When a browser last asked for the page's data, ms since the Unix epoch.
    viewed_ms: AtomicU64,
}

impl OperatorView {
    /// An empty view sharing `queries` with the phone API.
    pub fn new(queries: Arc<RecentQueries>) -> Arc<Self> {
        Arc::new(Self {
            queries,
            ..Default::default()
        })
    }

    /// Notes that a browser asked for the page's data now.
    pub fn touch(&self) {
        self.viewed_ms
            .store(wall_clock_ns() / 1_000_000, Ordering::Relaxed);
    }

    /// Whether a browser asked within `window`: the monitor encodes frames and asks the
    /// mapserver only then, so a box that nobody watches spends nothing on its page.
    pub fn watched(&self, window: Duration) -> bool {
        let now = wall_clock_ns() / 1_000_000;
        now.saturating_sub(self.viewed_ms.load(Ordering::Relaxed)) <= window.as_millis() as u64
    }

    /// Keeps a new frame pair's images.
    pub fn set_frame(&self, images: FrameImages) {
        if let Ok(mut f) = self.frame.lock() {
            *f = Some(Arc::new(images));
        }
    }

    /// Keeps a tracks message (the last [`TRACK_HISTORY`]).
    pub fn push_tracks(&self, tracks: FrameTracks) {
        if let Ok(mut t) = self.tracks.lock() {
            if t.len() == TRACK_HISTORY {
                t.pop_front();
            }
            t.push_back(tracks);
        }
    }

    /// Keeps the mapserver's latest answer.
    pub fn set_live(&self, live: LiveLayers) {
        if let Ok(mut l) = self.live.lock() {
            *l = live;
        }
    }

    /// The static map version shown from above.
    pub fn static_version(&self) -> Option<(u64, String)> {
        let map = self.static_map.lock().ok()?;
        (!map.path.is_empty()).then(|| (map.version, map.path.clone()))
    }

    /// Keeps a new static map from above.
    pub fn set_static_map(&self, map: StaticTopDown) {
        if let Ok(mut m) = self.static_map.lock() {
            *m = Arc::new(map);
        }
    }

    /// Keeps the calibration status.
    pub fn set_calibration(&self, status: CalibrationStatus) {
        if let Ok(mut c) = self.calibration.lock() {
            *c = status;
        }
    }

    /// The frame's time on the event clock, for the mapserver's "now".
    pub fn latest_t_us(&self) -> Option<u64> {
        let from_tracks = self.tracks.lock().ok()?.back().map(|t| t.t_us);
        from_tracks.or_else(|| self.frame.lock().ok()?.as_ref().map(|f| f.t_us))
    }

    fn images(&self) -> Option<Arc<FrameImages>> {
        self.frame.lock().ok()?.clone()
    }

    /// The page's data now.
    pub fn state(&self) -> PageState {
        let now = wall_clock_ns();
        let mut daemons: Vec<DaemonView> = self
            .heartbeats
            .lock()
            .map(|beats| {
                beats
                    .values()
                    .map(|b| daemon_view(b, is_fresh(b, now)))
                    .collect()
            })
            .unwrap_or_default();
        let order = |name: &str| {
            evsbox_schemas::services::DAEMONS
                .iter()
                .position(|d| *d == name)
                .unwrap_or(usize::MAX)
        };
        daemons.sort_by(|a, b| (order(&a.daemon), &a.daemon).cmp(&(order(&b.daemon), &b.daemon)));
        let frame = self.images().map(|f| FrameInfo {
            frame_id: f.frame_id,
            t_us: f.t_us,
            events: f.events,
            event_size: f.event_size,
            rgb_size: f.rgb_size,
        });
        let tracks = self.tracks.lock().ok().and_then(|t| {
            let shown = frame.as_ref().map(|f| f.frame_id);
            match shown {
                // The frame's own boxes, else the latest before it (the tracker lags the pair).
                Some(id) => t
                    .iter()
                    .rev()
                    .find(|k| k.frame_id <= id)
                    .or_else(|| t.front())
                    .cloned(),
                None => t.back().cloned(),
            }
        });
        PageState {
            version: env!("CARGO_PKG_VERSION"),
            unix_ms: now / 1_000_000,
            daemons,
            frame,
            tracks,
            live: self.live.lock().map(|l| l.clone()).unwrap_or_default(),
            queries: self.queries.list(),
            queries_total: self.queries.total(),
            calibration: self
                .calibration
                .lock()
                .map(|c| c.clone())
                .unwrap_or_default(),
        }
    }
}

fn daemon_view(b: &Heartbeat, alive: bool) -> DaemonView {
    DaemonView {
        daemon: b.daemon.as_str().to_string(),
        state: if alive {
            DaemonState::from_u32(b.state)
                .map(|s| s.as_str())
                .unwrap_or("unknown")
                .to_string()
        } else {
            "down".to_string()
        },
        alive,
        uptime_s: b.uptime_ms as f64 / 1e3,
        note: b.note.as_str().to_string(),
        last_error: b.last_error.as_str().to_string(),
        metrics: b
            .metrics()
            .filter(|(_, _, v)| v.is_finite())
            .map(|(n, _, v)| (n.to_string(), v))
            .collect(),
    }
}

/// Who may use the admin listener.
#[derive(Debug, Clone)]
pub enum AdminAccess {
    /// Anyone who reaches it (loopback: the box's own users).
    Open,
    /// Holders of an admin token from this token file (a LAN address).
    Token {
        /// The token file.
        tokens_file: PathBuf,
        /// Whether the listener serves TLS (the cookie is then `Secure`).
        tls: bool,
    },
}

#[derive(Clone)]
struct AdminState {
    view: Arc<OperatorView>,
    access: AdminAccess,
    /// The token file, when access takes tokens.
    tokens: Option<Arc<TokenCache>>,
}

impl AdminState {
    /// Whether `headers` carry a live admin token (bearer or cookie).
    fn admitted(&self, headers: &HeaderMap) -> bool {
        let Some(tokens) = &self.tokens else {
            return true;
        };
        let Some(token) = presented_token(headers) else {
            return false;
        };
        tokens
            .with(|store| store.verify_role(&token, Role::Admin).is_some())
            .unwrap_or(false)
    }
}

/// The token a request presents: `Authorization: Bearer …`, else the admin cookie.
fn presented_token(headers: &HeaderMap) -> Option<String> {
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(bearer)
        .map(str::to_string);
    bearer.or_else(|| {
        headers
            .get_all(header::COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(';'))
            .filter_map(|c| c.trim().split_once('='))
            .find(|(name, _)| *name == COOKIE)
            .map(|(_, value)| value.to_string())
    })
}

const INDEX_HTML: &str = include_str!("../web/index.html");
const APP_JS: &str = include_str!("../web/app.js");
const STYLE_CSS: &str = include_str!("../web/style.css");
const LOGIN_HTML: &str = include_str!("../web/login.html");

/// A JSON error in the contract's shape (`{"error": {code, message}}`).
fn refusal(status: StatusCode, code: &str, message: &str) -> Response {
    let answer = evsbox_api::answer::ErrorAnswer {
        error: evsbox_api::answer::ErrorBody {
            code: code.to_string(),
            message: message.to_string(),
        },
    };
    (status, Json(answer)).into_response()
}

async fn require_admin(
    State(state): State<AdminState>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let path = request.uri().path().to_string();
    if path == "/login" || state.admitted(request.headers()) {
        return next.run(request).await;
    }
    if path == "/" {
        // A browser without the cookie gets the login form, not an error.
        return (
            StatusCode::UNAUTHORIZED,
            [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
            LOGIN_HTML,
        )
            .into_response();
    }
    refusal(
        StatusCode::UNAUTHORIZED,
        "unauthorized",
        "send `Authorization: Bearer <admin token>` (issue one with `evsbox token issue NAME --admin`)",
    )
}

#[derive(serde::Deserialize)]
struct Login {
    token: String,
}

async fn login(State(state): State<AdminState>, form: axum::Form<Login>) -> Response {
    let AdminAccess::Token { tls, .. } = &state.access else {
        return Redirect::to("/").into_response();
    };
    let token = form.0.token.trim().to_string();
    let mut headers = HeaderMap::new();
    if let Ok(v) = format!("Bearer {token}").parse() {
        headers.insert(header::AUTHORIZATION, v);
    }
    if token.is_empty() || token.contains([';', ',', ' ']) || !state.admitted(&headers) {
        return (
            StatusCode::UNAUTHORIZED,
            [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
            LOGIN_HTML.replace(
                "<!--error-->",
                "<p class=\"bad\">Not a live admin token.</p>",
            ),
        )
            .into_response();
    }
    let cookie = format!(
        "{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/{}",
        if *tls { "; Secure" } else { "" }
    );
    (
        StatusCode::SEE_OTHER,
        [
            (header::SET_COOKIE, cookie),
            (header::LOCATION, "/".to_string()),
        ],
    )
        .into_response()
}

fn text(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

async fn page_state(State(state): State<AdminState>) -> Json<PageState> {
    state.view.touch();
    Json(state.view.state())
}

async fn static_map(State(state): State<AdminState>) -> Json<StaticTopDown> {
    state.view.touch();
    let map = state
        .view
        .static_map
        .lock()
        .map(|m| (**m).clone())
        .unwrap_or_default();
    Json(map)
}

async fn event_image(State(state): State<AdminState>) -> Response {
    state.view.touch();
    match state.view.images() {
        Some(f) => (
            [
                (header::CONTENT_TYPE, "image/png"),
                (header::CACHE_CONTROL, "no-store"),
            ],
            f.event_png.clone(),
        )
            .into_response(),
        None => refusal(StatusCode::NOT_FOUND, "not_found", "no frame pair yet"),
    }
}

async fn rgb_image(State(state): State<AdminState>) -> Response {
    state.view.touch();
    match state.view.images().and_then(|f| f.rgb_jpeg.clone()) {
        Some(jpeg) => (
            [
                (header::CONTENT_TYPE, "image/jpeg"),
                (header::CACHE_CONTROL, "no-store"),
            ],
            jpeg,
        )
            .into_response(),
        None => refusal(StatusCode::NOT_FOUND, "not_found", "no RGB frame yet"),
    }
}

/// `GET /api/events`: the page's data once a second as `event: state`.
async fn events(
    State(state): State<AdminState>,
) -> axum::response::sse::Sse<
    impl futures_util::Stream<Item = Result<axum::response::sse::Event, std::convert::Infallible>>,
> {
    use axum::response::sse::{Event, KeepAlive, Sse};
    let view = Arc::clone(&state.view);
    let ticks = tokio::time::interval(Duration::from_secs(1));
    let stream = futures_util::stream::unfold((view, ticks), |(view, mut ticks)| async move {
        ticks.tick().await;
        view.touch();
        let event = Event::default()
            .event("state")
            .json_data(view.state())
            .unwrap_or_else(|_| Event::default().comment("state not encodable"));
        Some((Ok(event), (view, ticks)))
    });
    Sse::new(stream).keep_alive(KeepAlive::default())
}

async fn metrics(State(state): State<AdminState>) -> Response {
    let now = wall_clock_ns();
    let text = match state.view.heartbeats.lock() {
        Ok(beats) => exposition(&beats, |b| is_fresh(b, now)),
        Err(_) => String::new(),
    };
    ([(header::CONTENT_TYPE, CONTENT_TYPE)], text).into_response()
}

async fn not_found() -> Response {
    refusal(
        StatusCode::NOT_FOUND,
        "not_found",
        "the admin listener serves /, /api/state, /api/events, /api/frame/event.png, /api/frame/rgb.jpg, /api/map/static and /metrics",
    )
}

/// The admin listener's routes: the page, its data, `/metrics`, behind `access`.
pub fn admin_router(view: Arc<OperatorView>, access: AdminAccess) -> Router {
    let tokens = match &access {
        AdminAccess::Open => None,
        AdminAccess::Token { tokens_file, .. } => {
            Some(Arc::new(TokenCache::new(tokens_file.clone())))
        }
    };
    let state = AdminState {
        view,
        access,
        tokens,
    };
    Router::new()
        .route(
            "/",
            get(|| async { text("text/html; charset=utf-8", INDEX_HTML) }),
        )
        .route(
            "/app.js",
            get(|| async { text("text/javascript; charset=utf-8", APP_JS) }),
        )
        .route(
            "/style.css",
            get(|| async { text("text/css; charset=utf-8", STYLE_CSS) }),
        )
        .route("/login", post(login))
        .route("/api/state", get(page_state))
        .route("/api/events", get(events))
        .route("/api/map/static", get(static_map))
        .route("/api/frame/event.png", get(event_image))
        .route("/api/frame/rgb.jpg", get(rgb_image))
        .route("/metrics", get(metrics))
        .fallback(not_found)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            require_admin,
        ))
        .with_state(state)
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::preprocess_to_tracker::MAX_PLANES;

    fn pair(w: u32, h: u32) -> (FramePairHeader, Vec<u8>) {
        // SAFETY: the header is plain data; zero is valid for every field.
        let mut header: FramePairHeader = unsafe { std::mem::zeroed() };
        header.frame_id = 7;
        header.window_end_us = 1234;
        let mut payload = Vec::new();
        let counts: Vec<u8> = (0..w * h)
            .flat_map(|i| ((i % 7) as u16).to_le_bytes())
            .collect();
        assert!(header.push_plane(
            &mut payload,
            PlaneKind::EventCount,
            ElementType::U16,
            1,
            0,
            w,
            h,
            &counts
        ));
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
        assert!(header.push_plane(
            &mut payload,
            PlaneKind::Rgb,
            ElementType::U8,
            3,
            PixelFormat::Bgr8 as u32,
            w,
            h,
            &rgb
        ));
        assert!(header.plane_count as usize <= MAX_PLANES);
        (header, payload)
    }

    #[test]
    fn a_frame_pair_becomes_a_png_and_a_jpeg_of_its_size() {
        let (header, payload) = pair(64, 36);
        let f = encode_frame(&header, &payload).unwrap();
        assert_eq!((f.frame_id, f.t_us, f.event_size), (7, 1234, [64, 36]));
        let png = image::load_from_memory(&f.event_png).unwrap().to_luma8();
        assert_eq!(png.dimensions(), (64, 36));
        // 0 events black, 1 dim, ≥5 white.
        assert_eq!(png.get_pixel(0, 0).0[0], 0);
        assert_eq!(png.get_pixel(1, 0).0[0], 100);
        assert_eq!(png.get_pixel(5, 0).0[0], 255);
        let jpeg = image::load_from_memory(f.rgb_jpeg.as_ref().unwrap()).unwrap();
        assert_eq!((jpeg.width(), jpeg.height()), (64, 36));
        // A pair without its count plane is refused with the reason, not shown black.
        let mut bare = header;
        bare.plane_count = 0;
        assert!(matches!(
            encode_frame(&bare, &payload),
            Err(FrameError::Plane(_))
        ));
    }

    #[test]
    fn a_large_map_is_thinned_and_bounded_from_above() {
        let xyz: Vec<[f64; 3]> = (0..20_000)
            .map(|i| [(i % 200) as f64 * 0.1, (i / 200) as f64 * 0.2, 1.0])
            .chain([[f64::NAN, 0.0, 0.0]])
            .collect();
        let top = StaticTopDown::from_points(3, "/m.evsmap", &xyz);
        assert_eq!(top.points_total, 20_001);
        assert!(top.points.len() <= TOP_DOWN_STATIC_POINTS && top.points.len() > 4000);
        assert_eq!(top.bounds, [0.0, 0.0, 19.900000000000002, 19.8]);
        assert!(top.points.iter().all(|p| p[0].is_finite()));
    }

    #[test]
    fn recent_queries_keep_the_newest_and_count_all() {
        let q = RecentQueries::default();
        for i in 0..(RECENT_QUERIES as u64 + 5) {
            q.push(QueryRecord {
                unix_ms: i,
                device: "d".into(),
                status: 200,
                code: "localized".into(),
                reason: String::new(),
                position: None,
                accuracy_m: None,
                inliers: None,
                total_ms: 1.0,
            });
        }
        let list = q.list();
        assert_eq!(list.len(), RECENT_QUERIES);
        assert_eq!(list[0].unix_ms, RECENT_QUERIES as u64 + 4, "newest first");
        assert_eq!(q.total(), RECENT_QUERIES as u64 + 5);
    }

    #[test]
    fn the_calibration_directory_is_read_as_a_technician_checks_it() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("extrinsics.json"),
            r#"{"version": 2, "registration_sigma_m": 0.012}"#,
        )
        .unwrap();
        std::fs::write(
            dir.path().join("sync_check.json"),
            r#"{"version": 1, "mode": "simulate", "verdict": {"pass": false, "summary": "3 frames unpaired"}}"#,
        )
        .unwrap();
        let s = CalibrationStatus::read(Some(dir.path()));
        let extrinsics = s
            .files
            .iter()
            .find(|f| f.name == "extrinsics.json")
            .unwrap();
        assert!(extrinsics.present && extrinsics.version == Some(2));
        assert!(
            !s.files
                .iter()
                .find(|f| f.name == "event_intrinsics.json")
                .unwrap()
                .present
        );
        assert_eq!(s.registration_sigma_m, Some(0.012));
        let sync = s.sync_check.unwrap();
        assert!(!sync.pass && sync.summary == "3 frames unpaired" && sync.mode == "simulate");
        assert_eq!(CalibrationStatus::read(None), CalibrationStatus::default());
    }

    #[test]
    fn the_admin_token_comes_from_the_bearer_header_or_the_cookie() {
        let mut h = HeaderMap::new();
        h.insert(
            header::COOKIE,
            "a=1; evsbox_admin=evsbox_x_y; b=2".parse().unwrap(),
        );
        assert_eq!(presented_token(&h).as_deref(), Some("evsbox_x_y"));
        h.insert(header::AUTHORIZATION, "bearer evsbox_b_c".parse().unwrap());
        assert_eq!(presented_token(&h).as_deref(), Some("evsbox_b_c"));
        assert_eq!(presented_token(&HeaderMap::new()), None);
    }
}
