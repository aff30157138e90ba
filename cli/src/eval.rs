//! `evsbox eval perception --dataset DIR [--json]`: runs the daemons' own stage code over every
//! session of a dataset — preprocess' event image and frame-pair payload (window and blur from
//! `[preprocess]`), the tracker's classical backend — and scores it against the ground truth:
//! precision and recall at IoU ≥ 0.5 on the event-camera boxes of people who show at least
//! 200 pixels (smaller ones are "don't care"), and identity switches — then the depth stage
//! on the published tracks: each dynamic feature's 3D error against the ground truth, where
//! the RGB ray through the feature meets the person's true box (median, p90), and the share
//! of features that lie on no person at all.
//!
//! Owns: the perception evaluation. Never: tracking logic (evsbox-tracker).

use std::cell::RefCell;
use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::rc::Rc;

use serde::Serialize;

use evsbox_capture::chunker::ChunkPolicy;
use evsbox_capture::pump::{ChunkSink, EventSource, FrameSink, Pump};
use evsbox_capture::rgb::folder::FolderSource;
use evsbox_capture::rgb::RgbFrame;
use evsbox_capture::sources::raw_replay::{Pacing, RawReplay};
use evsbox_dataset::layout::read_manifest;
use evsbox_dataset::{EVENTS_FILE, RGB_DIR};
use evsbox_depth::geometric::{GeometricDepth, GeometricSettings};
use evsbox_depth::stage::{DepthStage, StageSettings};
use evsbox_preprocess::event_window::EventWindow;
use evsbox_preprocess::step::{Preprocessor, RgbIn};
use evsbox_preprocess::PreprocessConfig;
use evsbox_runtime::health::Health;
use evsbox_schemas::capture_to_preprocess::EventChunkHeader;
use evsbox_schemas::capture_to_preprocess::PackedEvent;
use evsbox_schemas::preprocess_to_tracker::FramePairHeader;
use evsbox_sim::solid::{Solid, SolidKind};
use evsbox_sim::texture::Texture;
use evsbox_tracker::classical::ClassicalTracker;
use evsbox_tracker::detect::{BoundingBox, DetectorConfig};
use evsbox_tracker::rgb_confirm::{BoxMapping, ConfirmSettings, RgbConfirm};
use evsbox_tracker::tracking::TrackingConfig;
use evsbox_vision::calibration::CalibrationSet;
use nalgebra::{Point3, Vector3};

/// Smallest visible size of a person that must be found, px.
pub const MIN_PIXELS: u32 = 200;
/// Chunk length of `[capture] chunk_us` in the shipped config, µs.
const CHUNK_US: u64 = 1000;
/// Frames a track needs before it is scored.
const WARM_UP_FRAMES: u64 = 5;

/// Scores of one session.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SessionScore {
    /// Session name.
    pub name: String,
    /// Frames scored.
    pub frames: u64,
    /// Ground-truth boxes matched at IoU ≥ 0.5.
    pub true_positives: u64,
    /// Published tracks matching nothing.
    pub false_positives: u64,
    /// Ground-truth boxes missed.
    pub false_negatives: u64,
    /// A ground-truth person matched by another track id than before.
    pub id_switches: u64,
    /// tp / (tp + fn).
    pub recall: f64,
    /// tp / (tp + fp).
    pub precision: f64,
    /// Dynamic features published.
    pub dynamic_features: u64,
    /// Their 3D errors against the ground truth, m (features on a person).
    #[serde(skip)]
    pub dynamic_errors_m: Vec<f64>,
    /// Features whose ray meets no person (background inside a box).
    pub off_object: u64,
    /// Median 3D error, m.
    pub dynamic_median_m: Option<f64>,
    /// 90th percentile 3D error, m.
    pub dynamic_p90_m: Option<f64>,
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct PerceptionReport {
    /// Per session.
    pub sessions: Vec<SessionScore>,
    /// Over all sessions.
    pub recall: f64,
    /// Over all sessions.
    pub precision: f64,
    /// Over all sessions.
    pub id_switches: u64,
    /// Dynamic features over all sessions.
    pub dynamic_features: u64,
    /// Median 3D error of dynamic points, m.
    pub dynamic_median_m: Option<f64>,
    /// 90th percentile, m.
    pub dynamic_p90_m: Option<f64>,
    /// Share of dynamic features on no person.
    pub off_object_share: f64,
}

/// Why a dataset could not be evaluated.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The dataset.
    #[error(transparent)]
    Layout(#[from] evsbox_dataset::layout::LayoutError),
    /// A CSV table of the session (frames.csv, gt/objects.csv).
    #[error(transparent)]
    Table(#[from] evsbox_dataset::table::TableError),
    /// A file.
    #[error("{path}: {message}")]
    File {
        /// File.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// Where `eval --view-normalization` takes the box's crops of its objects from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ViewNormalizationMode {
    /// Not used: cvpo and joint match the dynamic layer's descriptors.
    #[default]
    Off,
    /// The tracker's tracks and the depth stage's points, as the mapserver would hold them.
    Tracked,
    /// The ground truth's people (synthetic only): where each person is and how far — the
    /// upper bound of the method with a perfect tracker and depth, to tell what the matching
    /// can do from what the tracking and the depth let it do.
    Truth,
}

/// How the stages are set up (the daemons' config sections).
#[derive(Debug, Clone)]
pub struct EvalSettings {
    /// `[preprocess]`, whole: window, blur, resize and the event camera's calibration shape
    /// the pairs exactly as the daemon's.
    pub preprocess: PreprocessConfig,
    /// The tracker's detector.
    pub detector: DetectorConfig,
    /// The tracker's multi-object tracking.
    pub tracking: TrackingConfig,
    /// The tracker's RGB check (None = off).
    pub rgb_confirm: Option<ConfirmSettings>,
    /// The tracker's person scale: `[depth] floor_z_m` and `[tracker] person_height_m`
    /// (None = off).
    pub person_scale: Option<(f64, f64)>,
    /// The depth stage's geometric backend.
    pub depth: GeometricSettings,
    /// The depth stage's feature settings.
    pub stage: StageSettings,
    /// `[features] backend`, `models_dir`, `max_features`, `intra_threads`.
    pub features: (String, String, usize, usize),
    /// A static map whose points feed the depth's foot-line source.
    pub static_map: Option<std::path::PathBuf>,
    /// Localization eval: one line per query and method on stderr (inliers per layer, the
    /// dynamic points the phone could see from its true pose, which estimate was kept).
    pub per_query: bool,
    /// Localization eval: send each query's prior with these 1-σ uncertainties (m, degrees).
    pub prior: Option<(f64, f64)>,
    /// Localization eval: add `joint+box`, each query sent with its VIO motion
    /// (`phone/motion/<image>.csv`) and answered with its holder's track as the optimizer
    /// answers it.
    pub motion: bool,
    /// `[optimizer] dynamic_matcher`: how cvpo and joint search the dynamic layer.
    pub dynamic_matcher: evsbox_optimizer::DynamicMatcher,
    /// Localization eval: measure the cross-view envelope (`eval_crossview`) and print it on
    /// stderr.
    pub crossview: bool,
    /// Localization eval: cvpo and joint match the box's crop of each tracked object, warped
    /// into the phone's view (`evsbox_optimizer::normalized`), instead of the dynamic layer's
    /// descriptors. The crops are cut here from the session's RGB frames around the depth
    /// stage's points of each track, as the mapserver would hold them.
    pub view_normalization: ViewNormalizationMode,
    /// Localization eval: run every method on the frozen map and on a living one, refreshed
    /// after each session from that session's localized queries and box frames (issue #23).
    pub lifelong: bool,
    /// `[optimizer] observe_*`: which localized queries the living map keeps.
    pub observe: evsbox_optimizer::observe::ObserveSettings,
    /// `[mapserver] lifelong_max_points`: the living map's bound.
    pub lifelong_max_points: usize,
    /// Localization eval: the dynamic layers each query's snapshot holds
    /// (`evsbox_schemas::optimizer_to_mapserver::layers`: DYNAMIC, SCENE_UPDATE or both, as
    /// the optimizer asks; `--layers`, the paper's Table 6).
    pub layers: u32,
}

impl Default for EvalSettings {
    /// The shipped defaults of `config/evsbox.toml`.
    fn default() -> Self {
        Self {
            preprocess: PreprocessConfig::default(),
            detector: DetectorConfig::default(),
            tracking: TrackingConfig::default(),
            rgb_confirm: Some(ConfirmSettings::default()),
            person_scale: Some((0.0, 1.75)),
            depth: GeometricSettings::default(),
            stage: StageSettings::default(),
            features: ("orb".into(), String::new(), 2000, 1),
            static_map: None,
            per_query: false,
            prior: None,
            motion: false,
            dynamic_matcher: evsbox_optimizer::DynamicMatcher::Window,
            crossview: false,
            view_normalization: ViewNormalizationMode::Off,
            lifelong: false,
            observe: Default::default(),
            lifelong_max_points: 2_000_000,
            layers: evsbox_schemas::optimizer_to_mapserver::layers::DYNAMIC
                | evsbox_schemas::optimizer_to_mapserver::layers::SCENE_UPDATE,
        }
    }
}

fn file_error(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::File {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Ground truth per frame: people to find (object id, box), don't-care boxes, and every
/// person's 3D box (visible or not).
type Truth = (
    HashMap<u64, Vec<(u32, BoundingBox)>>,
    HashMap<u64, Vec<BoundingBox>>,
    HashMap<u64, Vec<Solid>>,
);

fn read_truth(path: &Path) -> Result<Truth, EvalError> {
    let rows = evsbox_dataset::objects::read_objects(path)?;
    let (mut find, mut dont_care, mut solids) = (HashMap::new(), HashMap::new(), HashMap::new());
    for row in rows {
        solids
            .entry(row.frame_id)
            .or_insert_with(Vec::new)
            .push(Solid {
                id: row.object_id,
                kind: SolidKind::Person,
                center: row.center,
                half_extents: row.half,
                yaw_rad: row.yaw_rad,
                texture: Texture::plain([0.5; 3]),
            });
        // Detection is scored in the event camera, where the tracker looks.
        let Some([x0, y0, x1, y1]) = row.event.bounds.filter(|_| row.event.pixels > 0) else {
            continue;
        };
        let b = BoundingBox {
            x: x0 as f32,
            y: y0 as f32,
            w: (x1 - x0) as f32 + 1.0,
            h: (y1 - y0) as f32 + 1.0,
        };
        if row.event.pixels < MIN_PIXELS {
            dont_care
                .entry(row.frame_id)
                .or_insert_with(Vec::new)
                .push(b);
        } else {
            find.entry(row.frame_id)
                .or_insert_with(Vec::new)
                .push((row.object_id, b));
        }
    }
    Ok((find, dont_care, solids))
}

/// What [`frame_pairs`] hands each pair to: its header and payload.
pub type PairVisitor<'a> = dyn FnMut(&FramePairHeader, &[u8]) -> Result<(), EvalError> + 'a;

/// What capture's pump put out, in its order.
enum Captured {
    Chunk(EventChunkHeader, Vec<PackedEvent>),
    Frame(RgbFrame),
}

/// Both of the pump's sinks: a queue in the order of output, as one subscriber of both
/// services would see it.
#[derive(Clone, Default)]
struct CaptureQueue(Rc<RefCell<VecDeque<Captured>>>);

impl ChunkSink for CaptureQueue {
    type Error = std::convert::Infallible;
    fn send(
        &mut self,
        header: EventChunkHeader,
        events: &[PackedEvent],
    ) -> Result<(), Self::Error> {
        let chunk = Captured::Chunk(header, events.to_vec());
        self.0.borrow_mut().push_back(chunk);
        Ok(())
    }
}

impl FrameSink for CaptureQueue {
    type Error = std::convert::Infallible;
    fn send(&mut self, frame: &RgbFrame) -> Result<(), Self::Error> {
        self.0
            .borrow_mut()
            .push_back(Captured::Frame(frame.clone()));
        Ok(())
    }
}

/// The FramePairs of a recorded session (`events.raw` and `rgb/`), in frame order: the
/// session goes through the capture daemon's own pump (a fast replay, chunks of
/// `[capture] chunk_us` = 1 ms, frames released by the event clock) and the preprocess
/// daemon's own step ([`Preprocessor`]) with `preprocess` — what the daemons publish for it,
/// byte for byte, given every event in time.
pub fn frame_pairs(
    dir: &Path,
    preprocess: &PreprocessConfig,
    visit: &mut PairVisitor<'_>,
) -> Result<(), EvalError> {
    let raw = dir.join(EVENTS_FILE);
    let rgb_dir = dir.join(RGB_DIR);
    let replay =
        RawReplay::open(&raw, Pacing::AsFastAsPossible, false).map_err(|e| file_error(&raw, e))?;
    let (w, h) = replay.geometry();
    let frames = FolderSource::open(&rgb_dir).map_err(|e| file_error(&rgb_dir, e))?;
    let mut preprocessor = Preprocessor::new(preprocess).map_err(|e| {
        let file = preprocess.calibration_file.as_deref();
        file_error(file.unwrap_or(Path::new("preprocess.calibration_file")), e)
    })?;
    let queue = CaptureQueue::default();
    let mut pump = Pump::new(
        EventSource::Replay {
            replay: Box::new(replay),
            finished: false,
        },
        (w, h),
        ChunkPolicy::Time { slice_us: CHUNK_US },
        std::time::Duration::from_millis(3),
        CHUNK_US,
        queue.clone(),
        queue.clone(),
        Some(frames),
        None,
    );
    let mut health = Health::new("eval");
    // The daemon's history bound only drops what no later frame needs: keep everything.
    let mut window = EventWindow::new(u64::MAX / 4);
    let mut header = FramePairHeader::zeroed();
    let mut payload = Vec::new();
    loop {
        let finished = pump.finished();
        pump.tick(&mut health);
        while let Some(out) = queue.0.borrow_mut().pop_front() {
            match out {
                Captured::Chunk(h, events) => {
                    window.push_owned(h.base_t_us, h.last_t_us.max(h.base_t_us), events)
                }
                Captured::Frame(frame) => {
                    let Some(exposure_start_us) = frame.event_t_us else {
                        return Err(file_error(
                            &rgb_dir,
                            format!("frame {} has no event time (never paired)", frame.frame_id),
                        ));
                    };
                    let span = preprocessor.window_of(exposure_start_us, frame.exposure_us as u64);
                    let rgb = RgbIn {
                        frame_id: frame.frame_id,
                        width: frame.width as usize,
                        height: frame.height as usize,
                        format: frame.format,
                        pixels: &frame.data,
                    };
                    preprocessor
                        .pair(
                            rgb,
                            span,
                            true,
                            (w as usize, h as usize),
                            &window,
                            &mut header,
                            &mut payload,
                        )
                        .map_err(|e| file_error(&rgb_dir, e))?;
                    visit(&header, &payload)?;
                }
            }
        }
        // One tick after the end releases the frames the clock had not passed yet.
        if finished {
            break;
        }
    }
    if health.errors_total() > 0 {
        return Err(file_error(
            &raw,
            "capture reported errors replaying the session",
        ));
    }
    Ok(())
}

/// One frame's correspondences between true objects and published tracks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameMatch {
    /// Objects matched to a track.
    pub true_positives: u64,
    /// Objects matched to none.
    pub false_negatives: u64,
    /// Objects matched to another track than the last time they were matched.
    pub id_switches: u64,
    /// Per track: matched to an object.
    pub matched_tracks: Vec<bool>,
}

/// The CLEAR MOT matching of one frame (Bernardin and Stiefelhagen 2008, as py-motmetrics
/// and the MOTChallenge tools do it), at IoU ≥ 0.5: an object keeps the track it was last
/// matched to while their IoU stays above the threshold; the rest are matched by the
/// Hungarian method on IoU; an object matched to another track than its last is an id
/// switch. (A greedy match per frame, as before, swapped two overlapping people's tracks back
/// and forth and counted switches the tracker never made.)
pub fn clear_mot_frame(
    objects: &[(u32, BoundingBox)],
    tracks: &[(u64, BoundingBox)],
    last_id: &mut HashMap<u32, u64>,
) -> FrameMatch {
    const MIN_IOU: f32 = 0.5;
    let mut object_track: Vec<Option<usize>> = vec![None; objects.len()];
    let mut matched_tracks = vec![false; tracks.len()];
    for (o, (object, b)) in objects.iter().enumerate() {
        let Some(&previous) = last_id.get(object) else {
            continue;
        };
        if let Some(t) = tracks.iter().position(|t| t.0 == previous) {
            if !matched_tracks[t] && tracks[t].1.iou(b) >= MIN_IOU {
                object_track[o] = Some(t);
                matched_tracks[t] = true;
            }
        }
    }
    let free_objects: Vec<usize> = (0..objects.len())
        .filter(|&o| object_track[o].is_none())
        .collect();
    let free_tracks: Vec<usize> = (0..tracks.len()).filter(|&t| !matched_tracks[t]).collect();
    if !free_objects.is_empty() && !free_tracks.is_empty() {
        // Rows ≤ columns for kuhn_munkres: objects against tracks, or the transpose.
        let iou = |o: usize, t: usize| objects[o].1.iou(&tracks[t].1);
        let weight = |o: usize, t: usize| (iou(o, t) * 10_000.0) as i64;
        let transpose = free_objects.len() > free_tracks.len();
        let rows: Vec<Vec<i64>> = if transpose {
            free_tracks
                .iter()
                .map(|&t| free_objects.iter().map(|&o| weight(o, t)).collect())
                .collect()
        } else {
            free_objects
                .iter()
                .map(|&o| free_tracks.iter().map(|&t| weight(o, t)).collect())
                .collect()
        };
        if let Ok(weights) = pathfinding::matrix::Matrix::from_rows(rows) {
            let (_, assignment) = pathfinding::kuhn_munkres::kuhn_munkres(&weights);
            for (r, &c) in assignment.iter().enumerate() {
                let (o, t) = if transpose {
                    (free_objects[c], free_tracks[r])
                } else {
                    (free_objects[r], free_tracks[c])
                };
                if iou(o, t) >= MIN_IOU {
                    object_track[o] = Some(t);
                    matched_tracks[t] = true;
                }
            }
        }
    }
    let mut frame = FrameMatch {
        true_positives: 0,
        false_negatives: 0,
        id_switches: 0,
        matched_tracks,
    };
    for ((object, _), track) in objects.iter().zip(&object_track) {
        match track {
            Some(t) => {
                frame.true_positives += 1;
                if let Some(previous) = last_id.insert(*object, tracks[*t].0) {
                    frame.id_switches += u64::from(previous != tracks[*t].0);
                }
            }
            None => frame.false_negatives += 1,
        }
    }
    frame
}

/// Scores one session directory.
pub fn evaluate_session(
    name: &str,
    dir: &Path,
    calibration: &CalibrationSet,
    settings: &EvalSettings,
) -> Result<SessionScore, EvalError> {
    evaluate_session_collecting(name, dir, calibration, settings, &mut |_, _| {})
}

/// As [`evaluate_session`], handing every frame's dynamic features (with the frame's event
/// time) to `collect`.
pub fn evaluate_session_collecting(
    name: &str,
    dir: &Path,
    calibration: &CalibrationSet,
    settings: &EvalSettings,
    collect: &mut dyn FnMut(u64, &[evsbox_schemas::depth_to_mapserver::DynamicFeature]),
) -> Result<SessionScore, EvalError> {
    let (truth, dont_care, solids) = read_truth(&dir.join(evsbox_dataset::objects::OBJECTS_FILE))?;
    let mut tracker = ClassicalTracker::new(settings.detector, settings.tracking);
    if let Some((floor_z_m, height_m)) = settings.person_scale {
        tracker = tracker.with_person_scale(calibration.clone(), floor_z_m, height_m);
    }
    if let Some(confirm) = settings.rgb_confirm {
        let mapping = BoxMapping::Calibrated {
            calibration: Box::new(calibration.clone()),
            depth_m: 5.0,
        };
        tracker = tracker.with_rgb_confirmation(RgbConfirm::new(confirm, mapping));
    }
    let mut depth = depth_stage(calibration, settings)?;
    let world_from_rgb = calibration.world_from_rgb();
    let mut score = SessionScore {
        name: name.into(),
        ..SessionScore::default()
    };
    let mut last_id: HashMap<u32, u64> = HashMap::new();
    frame_pairs(dir, &settings.preprocess, &mut |header, payload| {
        let frame_id = header.frame_id;
        let in_frame = |e: String| EvalError::File {
            path: dir.display().to_string(),
            message: format!("frame {frame_id}: {e}"),
        };
        let published = tracker
            .process(header, payload)
            .map_err(|e| in_frame(e.to_string()))?;
        depth
            .on_pair(header, payload)
            .map_err(|e| in_frame(e.to_string()))?;
        let dynamic = depth
            .on_tracks(&published)
            .map_err(|e| in_frame(e.to_string()))?;
        collect(dynamic.header.t_us, &dynamic.features);
        if frame_id < WARM_UP_FRAMES {
            return Ok(());
        }
        score.frames += 1;
        let people = solids.get(&frame_id).map(Vec::as_slice).unwrap_or(&[]);
        let centre = Point3::from(world_from_rgb.translation.vector);
        for f in &dynamic.features {
            score.dynamic_features += 1;
            let p = Point3::new(f.position[0], f.position[1], f.position[2]);
            let direction: Vector3<f64> = (p - centre).normalize();
            let hit = people
                .iter()
                .filter_map(|s| s.intersect(&centre, &direction, 1e-3, 1e3))
                .min_by(|a, b| a.t.total_cmp(&b.t));
            match hit {
                Some(h) => score
                    .dynamic_errors_m
                    .push((centre + direction * h.t - p).norm()),
                None => score.off_object += 1,
            }
        }
        let tracks: Vec<(u64, BoundingBox)> = published.tracks[..published.count as usize]
            .iter()
            .map(|t| {
                let [x, y, w, h] = t.bbox;
                (t.id, BoundingBox { x, y, w, h })
            })
            .collect();
        let objects = truth.get(&frame_id).map(Vec::as_slice).unwrap_or(&[]);
        let frame = clear_mot_frame(objects, &tracks, &mut last_id);
        score.true_positives += frame.true_positives;
        score.false_negatives += frame.false_negatives;
        score.id_switches += frame.id_switches;
        let matched = frame.matched_tracks;
        let small = dont_care.get(&frame_id).map(Vec::as_slice).unwrap_or(&[]);
        score.false_positives += tracks
            .iter()
            .zip(&matched)
            .filter(|(t, m)| !**m && !on_dont_care(&t.1, small))
            .count() as u64;
        Ok(())
    })?;
    let (tp, fp, fn_) = (
        score.true_positives as f64,
        score.false_positives as f64,
        score.false_negatives as f64,
    );
    score.recall = tp / (tp + fn_).max(1.0);
    score.precision = tp / (tp + fp).max(1.0);
    score.dynamic_median_m = percentile(&score.dynamic_errors_m, 0.5);
    score.dynamic_p90_m = percentile(&score.dynamic_errors_m, 0.9);
    Ok(score)
}

/// Whether an unmatched track lies on people too small to score (fewer than [`MIN_PIXELS`]),
/// and so is neither found nor false: at least half of its box inside the union of their
/// boxes, or IoU ≥ 0.5 with one of them. This is KITTI's don't-care rule, with the region
/// the union of the small people's boxes as KITTI's annotators draw one region around a
/// group of far objects. The rule before (IoU ≥ 0.5 with one small person) counted a box
/// around two far people, or a far person's box with a few pixels of motion trail, as a
/// false track; people drawn with limbs cover fewer pixels than one box did, so many more
/// of them are too small to score, and precision then measured mostly that.
fn on_dont_care(track: &BoundingBox, small: &[BoundingBox]) -> bool {
    if small.iter().any(|b| track.iou(b) >= 0.5) {
        return true;
    }
    let near: Vec<&BoundingBox> = small
        .iter()
        .filter(|b| track.intersection(b) > 0.0)
        .collect();
    if near.is_empty() {
        return false;
    }
    // The union's share of the box, exactly: the small boxes clipped to the track's cut the
    // plane into cells along their edges; a cell is inside or not as a whole.
    let clipped: Vec<[f32; 4]> = near
        .iter()
        .map(|b| {
            [
                b.x.max(track.x),
                b.y.max(track.y),
                (b.x + b.w).min(track.x + track.w),
                (b.y + b.h).min(track.y + track.h),
            ]
        })
        .collect();
    let edges = |lo: usize, hi: usize| {
        let mut e: Vec<f32> = clipped.iter().flat_map(|c| [c[lo], c[hi]]).collect();
        e.sort_by(f32::total_cmp);
        e.dedup();
        e
    };
    let (xs, ys) = (edges(0, 2), edges(1, 3));
    let mut covered = 0.0f64;
    for x in xs.windows(2) {
        for y in ys.windows(2) {
            let (cx, cy) = ((x[0] + x[1]) / 2.0, (y[0] + y[1]) / 2.0);
            if clipped
                .iter()
                .any(|c| cx >= c[0] && cx < c[2] && cy >= c[1] && cy < c[3])
            {
                covered += f64::from(x[1] - x[0]) * f64::from(y[1] - y[0]);
            }
        }
    }
    2.0 * covered >= f64::from(track.w) * f64::from(track.h)
}

fn percentile(values: &[f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    Some(sorted[((sorted.len() - 1) as f64 * q).round() as usize])
}

fn depth_stage(
    calibration: &CalibrationSet,
    settings: &EvalSettings,
) -> Result<DepthStage, EvalError> {
    let static_points = match &settings.static_map {
        Some(map) => {
            evsbox_depth::load_static_points(map)
                .map_err(|e| file_error(map, e))?
                .0
        }
        None => Vec::new(),
    };
    let (backend, models_dir, max_features, threads) = &settings.features;
    let chosen =
        evsbox_vision::backend::choose_configured(backend, models_dir, *max_features, *threads)
            .map_err(|e| EvalError::File {
                path: models_dir.clone(),
                message: e.to_string(),
            })?;
    let geometric = GeometricDepth::new(calibration, static_points, settings.depth);
    Ok(DepthStage::new(
        calibration.clone(),
        geometric,
        None,
        chosen.extractor,
        settings.stage,
    ))
}

/// Scores every session of the dataset at `dir`.
pub fn evaluate(dir: &Path, settings: &EvalSettings) -> Result<PerceptionReport, EvalError> {
    let manifest = read_manifest(dir)?;
    let calibration_dir = dir.join(&manifest.calibration);
    let calibration = evsbox_depth::load_calibration(&calibration_dir)
        .map_err(|e| file_error(&calibration_dir, e))?;
    let mut sessions = Vec::new();
    for s in &manifest.sessions {
        sessions.push(evaluate_session(
            &s.name,
            &dir.join(&s.dir),
            &calibration,
            settings,
        )?);
    }
    let errors: Vec<f64> = sessions
        .iter()
        .flat_map(|s| s.dynamic_errors_m.iter().copied())
        .collect();
    let dynamic_features: u64 = sessions.iter().map(|s| s.dynamic_features).sum();
    let off_object: u64 = sessions.iter().map(|s| s.off_object).sum();
    let tp: u64 = sessions.iter().map(|s| s.true_positives).sum();
    let fp: u64 = sessions.iter().map(|s| s.false_positives).sum();
    let fn_: u64 = sessions.iter().map(|s| s.false_negatives).sum();
    Ok(PerceptionReport {
        recall: tp as f64 / (tp + fn_).max(1) as f64,
        precision: tp as f64 / (tp + fp).max(1) as f64,
        id_switches: sessions.iter().map(|s| s.id_switches).sum(),
        sessions,
        dynamic_features,
        dynamic_median_m: percentile(&errors, 0.5),
        dynamic_p90_m: percentile(&errors, 0.9),
        off_object_share: off_object as f64 / dynamic_features.max(1) as f64,
    })
}

/// Human text.
pub fn render(report: &PerceptionReport) -> String {
    let metres = |v: Option<f64>| v.map(|m| format!("{m:.3}")).unwrap_or_else(|| "-".into());
    let mut s = String::from(
        "session   frames  recall  precision  id switches  dynamic points  median m  p90 m  off-object\n",
    );
    for x in &report.sessions {
        s.push_str(&format!(
            "{:<9} {:>6}  {:>6.3}  {:>9.3}  {:>11}  {:>14}  {:>8}  {:>5}  {:>10.3}\n",
            x.name,
            x.frames,
            x.recall,
            x.precision,
            x.id_switches,
            x.dynamic_features,
            metres(x.dynamic_median_m),
            metres(x.dynamic_p90_m),
            x.off_object as f64 / x.dynamic_features.max(1) as f64
        ));
    }
    s.push_str(&format!(
        "all                {:>6.3}  {:>9.3}  {:>11}  {:>14}  {:>8}  {:>5}  {:>10.3}\n",
        report.recall,
        report.precision,
        report.id_switches,
        report.dynamic_features,
        metres(report.dynamic_median_m),
        metres(report.dynamic_p90_m),
        report.off_object_share
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(x: f32, w: f32) -> BoundingBox {
        BoundingBox {
            x,
            y: 0.0,
            w,
            h: 40.0,
        }
    }

    #[test]
    fn a_track_on_far_people_is_not_false_and_one_on_the_floor_is() {
        // Two far people 6 px wide, side by side, too small to score.
        let far = [b(100.0, 6.0), b(107.0, 6.0)];
        // A box around both: IoU with each below 0.5, 12 of its 14 columns on them.
        let both = b(99.0, 14.0);
        assert!(far.iter().all(|p| both.iou(p) < 0.5));
        assert!(on_dont_care(&both, &far));
        // One person's box with their motion trail: 6 of 10 columns on them.
        assert!(on_dont_care(&b(100.0, 10.0), &far[..1]));
        // Mostly beside them: 3 of 10 columns.
        assert!(!on_dont_care(&b(103.0, 10.0), &far[..1]));
        // On nobody at all.
        assert!(!on_dont_care(&b(10.0, 10.0), &far));
        assert!(!on_dont_care(&b(10.0, 10.0), &[]));
        // Overlapping far people count once: 4.5 of 10 columns, not 8.
        assert!(!on_dont_care(&b(0.0, 10.0), &[b(0.0, 4.0), b(0.5, 4.0)]));
        assert!(on_dont_care(&b(0.0, 10.0), &[b(0.0, 4.0), b(1.0, 4.0)]));
    }

    #[test]
    fn an_object_keeps_its_track_while_it_still_overlaps_and_a_real_switch_counts() {
        let mut last = HashMap::new();
        // Two people side by side, each with its own track.
        let first = clear_mot_frame(
            &[(1, b(0.0, 20.0)), (2, b(12.0, 20.0))],
            &[(10, b(0.0, 20.0)), (20, b(12.0, 20.0))],
            &mut last,
        );
        assert_eq!((first.true_positives, first.id_switches), (2, 0));
        // They drift so that a greedy match in object order would give person 1 track 20
        // (IoU 0.74 against 0.67); both still overlap their own tracks at ≥ 0.5: no switch.
        let objects = [(1, b(4.0, 20.0)), (2, b(10.0, 20.0))];
        let tracks = [(10, b(0.0, 20.0)), (20, b(7.0, 20.0))];
        assert!(objects[0].1.iou(&tracks[1].1) > objects[0].1.iou(&tracks[0].1));
        let second = clear_mot_frame(&objects, &tracks, &mut last);
        assert_eq!((second.true_positives, second.id_switches), (2, 0));
        // Person 1's track ends and a new one takes it: one switch; an unmatched object is a
        // miss, an unmatched track stays unmatched.
        let third = clear_mot_frame(
            &[(1, b(0.0, 20.0)), (2, b(60.0, 20.0))],
            &[(30, b(0.0, 20.0)), (20, b(12.0, 20.0))],
            &mut last,
        );
        assert_eq!(
            (
                third.true_positives,
                third.false_negatives,
                third.id_switches
            ),
            (1, 1, 1)
        );
        assert_eq!(third.matched_tracks, vec![true, false]);
    }
}
