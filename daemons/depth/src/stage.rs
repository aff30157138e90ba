//! The depth stage as two steps: a frame pair arrives (kept for a few frames, the RGB change
//! against the previous frame computed, the network stepped), then the Tracks of that frame
//! arrive and become DynamicFeatures: a depth per box, features of the map's kind on the RGB
//! frame inside the box, each back-projected with equations 4–5 into the map frame with a
//! covariance elongated along its viewing ray.
//!
//! Pairing is bounded and honest about load: a pair is held until its tracks come (at most
//! [`HELD_PAIRS`]), and a frame whose pair this stage lost to its own backlog, either shed by
//! the subscriber queue while the stage was busy or pushed out of the held set while the
//! tracker lagged, is reported as shed ([`StageError::Shed`], counted), not as a fault. Only
//! tracks of a frame the stage never saw and never lost are an error.
//!
//! With `object_crops`, each placed person's RGB crop goes with the features (the optimizer's
//! view normalization, issue #21), as the message [`object_crops_message`] lays out.
//!
//! Owns: pairing frames with their tracks, the DynamicFeature records and the object crops.
//! Never: IPC, and never a crop written anywhere.

use std::collections::VecDeque;
use std::ops::Range;

use nalgebra::Point2;

use evsbox_schemas::capture_to_preprocess::PixelFormat;
use evsbox_schemas::depth_to_mapserver::{
    DynamicFeature, DynamicFeaturesHeader, MAX_DESCRIPTOR_BYTES,
};
use evsbox_schemas::depth_to_optimizer::{
    ObjectCropEntry, ObjectCropsHeader, MAX_CROPS_PER_FRAME, MAX_CROP_PIXELS,
};
use evsbox_schemas::preprocess_to_tracker::{ElementType, FramePairHeader, PlaneError, PlaneKind};
use evsbox_schemas::tracker_to_depth::{Tracks, MAX_TRACKS};
use evsbox_vision::calibration::{scale_camera, CalibrationSet};
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::depth::{point_on_depth_plane, ray_covariance, upper_triangle, AbsDifference};
use evsbox_vision::features::{FeatureError, FeatureExtractor, GrayImage};
use evsbox_vision::object_crop::{CropFrame, CropLimits, ObjectCrop, TrackPoint};

use crate::geometric::{BoxDepth, FrameView, GeometricDepth};
use crate::recurrent::{RecurrentDepth, RecurrentError};

/// Why a message could not be turned into features.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// A plane of the pair is missing or malformed.
    #[error(transparent)]
    Plane(#[from] PlaneError),
    /// The RGB plane's pixel format is not one the stage reads.
    #[error("frame pair {frame}: RGB pixel format {format} is not Mono8, Rgb8 or Bgr8 (set the RGB camera's pixel format, or let preprocess convert)")]
    PixelFormat {
        /// Frame.
        frame: u64,
        /// Wire value.
        format: u32,
    },
    /// Tracks of a frame whose pair is not (or no longer) held.
    #[error("tracks of frame {0} arrived without its frame pair (dropped or too late)")]
    NoPair(u64),
    /// Tracks without their pair during the warm-up ([`WARMUP_TRACKS`]): the pair went out
    /// before this daemon had subscribed (the tracker started first), or while the first
    /// frames' model runs were slow. A start-up transient, counted, not an error.
    #[error("tracks of frame {0} arrived without its frame pair during start-up")]
    StartupDrop(u64),
    /// Tracks of a frame whose pair this stage lost to its own backlog: the pair was skipped
    /// in the pair stream (the subscriber queue overflowed while the stage was busy) or pushed
    /// out of the held set while the tracker lagged. Load shedding, counted, not a fault.
    #[error("tracks of frame {0}: its frame pair was shed while depth was behind")]
    Shed(u64),
    /// The calibration is for another camera shape.
    #[error("calibration is for a {calibrated_w}×{calibrated_h} event camera, the pair's event plane is {width}×{height}; recalibrate or fix preprocess' resize")]
    Geometry {
        /// Calibrated size.
        calibrated_w: u32,
        /// Calibrated size.
        calibrated_h: u32,
        /// Plane size.
        width: usize,
        /// Plane size.
        height: usize,
    },
    /// Feature extraction failed.
    #[error(transparent)]
    Features(#[from] FeatureError),
    /// The network failed.
    #[error(transparent)]
    Network(#[from] RecurrentError),
}

/// Knobs of the stage (`[depth]` keys).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageSettings {
    /// Features kept per tracked box (strongest first).
    pub features_per_track: usize,
    /// Pixel uncertainty of a feature, px (lateral part of its covariance).
    pub feature_sigma_px: f64,
    /// A feature needs events within this many event-image pixels (it lies on what moved).
    pub event_support_px: usize,
    /// The RGB crop of each track placed, within these limits (None: no crops).
    pub object_crops: Option<CropLimits>,
}

impl Default for StageSettings {
    fn default() -> Self {
        Self {
            features_per_track: 64,
            feature_sigma_px: 1.0,
            event_support_px: 2,
            object_crops: None,
        }
    }
}

/// Counters for the heartbeat.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageStats {
    /// Boxes that got a depth.
    pub boxes_with_depth: u64,
    /// Boxes without any depth source.
    pub boxes_without_depth: u64,
    /// Features published.
    pub features: u64,
    /// Tracks without their pair during the warm-up (see [`StageError::StartupDrop`]).
    pub startup_drops: u64,
    /// Tracks messages handled.
    pub tracks_seen: u64,
    /// Tracks whose pair was shed under load (see [`StageError::Shed`]).
    pub shed_frames: u64,
    /// Object crops cut.
    pub crops: u64,
}

/// The warm-up: the first this many tracks messages (5 s at 30 Hz). A pipeline whose tracks
/// still miss their pairs after it is reported as an error, whatever the reason.
pub const WARMUP_TRACKS: u64 = 150;

struct StoredPair {
    frame_id: u64,
    t_us: u64,
    event_camera: PinholeCamera,
    rgb_camera: PinholeCamera,
    counts: Vec<u16>,
    gray: Vec<u8>,
}

/// Frames kept waiting for their tracks: one second at 30 Hz, so that a tracker that falls
/// behind for a moment (a busy two-core box) still finds its pairs. Pairs are let go as soon
/// as their tracks are handled, so in steady state two or three are held.
pub const HELD_PAIRS: usize = 30;

/// Lost frame ranges remembered to classify late tracks (older ones are long past).
const REMEMBERED_LOSSES: usize = 64;

/// The stage.
pub struct DepthStage {
    calibration: CalibrationSet,
    geometric: GeometricDepth,
    network: Option<RecurrentDepth>,
    extractor: Box<dyn FeatureExtractor + Send>,
    settings: StageSettings,
    pairs: VecDeque<StoredPair>,
    /// The newest pair's frame id, to see gaps in the pair stream.
    last_pair: Option<u64>,
    /// Frame ids whose pairs were lost to load (skipped in the stream, or pushed out).
    lost: VecDeque<Range<u64>>,
    /// Counters.
    pub stats: StageStats,
}

/// One frame's output.
#[derive(Debug)]
pub struct DynamicFrame {
    /// Header to publish.
    pub header: DynamicFeaturesHeader,
    /// Features to publish.
    pub features: Vec<DynamicFeature>,
    /// Depth per track id.
    pub depths: Vec<(u64, BoxDepth)>,
    /// The RGB crop of each track with features (when the settings ask for them), at most
    /// [`MAX_CROPS_PER_FRAME`], the tracks with the most features first.
    pub crops: Vec<ObjectCrop>,
}

fn to_gray(
    header: &FramePairHeader,
    payload: &[u8],
) -> Result<(usize, usize, Vec<u8>), StageError> {
    let plane = header.plane(PlaneKind::Rgb, ElementType::U8, payload)?;
    let gray = plane.to_gray().ok_or(StageError::PixelFormat {
        frame: header.frame_id,
        format: plane.desc.pixel_format,
    })?;
    Ok((plane.width(), plane.height(), gray))
}

impl DepthStage {
    /// A stage for `calibration` (of the full-size cameras).
    pub fn new(
        calibration: CalibrationSet,
        geometric: GeometricDepth,
        network: Option<RecurrentDepth>,
        extractor: Box<dyn FeatureExtractor + Send>,
        settings: StageSettings,
    ) -> Self {
        Self {
            calibration,
            geometric,
            network,
            extractor,
            settings,
            pairs: VecDeque::new(),
            last_pair: None,
            lost: VecDeque::new(),
            stats: StageStats::default(),
        }
    }

    /// The newest frame whose pair was taken.
    pub fn newest_pair(&self) -> Option<u64> {
        self.last_pair
    }

    /// Pairs held now (bounded by [`HELD_PAIRS`]).
    pub fn held_pairs(&self) -> usize {
        self.pairs.len()
    }

    fn remember_lost(&mut self, ids: Range<u64>) {
        if ids.is_empty() {
            return;
        }
        match self.lost.back_mut() {
            Some(last) if last.end == ids.start => last.end = ids.end,
            _ => self.lost.push_back(ids),
        }
        while self.lost.len() > REMEMBERED_LOSSES {
            self.lost.pop_front();
        }
    }

    fn was_lost(&self, frame_id: u64) -> bool {
        self.lost.iter().any(|r| r.contains(&frame_id))
    }

    /// Takes a frame pair.
    pub fn on_pair(&mut self, header: &FramePairHeader, payload: &[u8]) -> Result<(), StageError> {
        let counts_plane = header.plane(PlaneKind::EventCount, ElementType::U16, payload)?;
        let (ew, eh) = (counts_plane.width(), counts_plane.height());
        let event = &self.calibration.event;
        if (ew as u64) * (event.height as u64) != (eh as u64) * (event.width as u64) {
            return Err(StageError::Geometry {
                calibrated_w: event.width,
                calibrated_h: event.height,
                width: ew,
                height: eh,
            });
        }
        let mut event_camera = scale_camera(event, (ew as u32, eh as u32));
        if header.undistorted == 1 {
            event_camera.distortion = [0.0; 5];
        }
        let counts = counts_plane.to_u16();
        let (rw, rh, gray) = to_gray(header, payload)?;
        let rgb_camera = scale_camera(&self.calibration.rgb, (rw as u32, rh as u32));
        if let Some(network) = &mut self.network {
            let (nw, nh) = network.size();
            let events = resample(
                &counts.iter().map(|&c| c as f32).collect::<Vec<_>>(),
                ew,
                eh,
                1,
                nw,
                nh,
            );
            let rgb_plane = header.plane(PlaneKind::Rgb, ElementType::U8, payload)?;
            let channels = rgb_plane.desc.channels as usize;
            let mut rgb = Vec::with_capacity(rw * rh * 3);
            for y in 0..rh {
                for px in rgb_plane.row(y).chunks_exact(channels) {
                    let (r, g, b) = if channels == 1 {
                        (px[0], px[0], px[0])
                    } else if plane_is_bgr(rgb_plane.desc.pixel_format) {
                        (px[2], px[1], px[0])
                    } else {
                        (px[0], px[1], px[2])
                    };
                    rgb.extend([r as f32 / 255.0, g as f32 / 255.0, b as f32 / 255.0]);
                }
            }
            let rgb = resample(&rgb, rw, rh, 3, nw, nh);
            network.step(header.window_end_us, &events, &rgb)?;
        }
        match self.last_pair {
            // The stream went on past frames this stage never got: shed by the queue.
            // (Frame ids come from another process: saturating, never an overflow.)
            Some(last) if header.frame_id > last.saturating_add(1) => {
                self.remember_lost(last + 1..header.frame_id)
            }
            // The source restarted (a replay from frame 0, a capture restart): old ids mean
            // nothing any more.
            Some(last) if header.frame_id <= last => {
                self.lost.clear();
                self.pairs.clear();
            }
            _ => {}
        }
        self.last_pair = Some(header.frame_id);
        self.pairs.push_back(StoredPair {
            frame_id: header.frame_id,
            t_us: header.window_end_us,
            event_camera,
            rgb_camera,
            counts,
            gray,
        });
        while self.pairs.len() > HELD_PAIRS {
            if let Some(old) = self.pairs.pop_front() {
                self.remember_lost(old.frame_id..old.frame_id.saturating_add(1));
            }
        }
        Ok(())
    }

    /// The lifelong map's observation of the newest held frame (issue #23): the box's RGB
    /// camera at its calibrated pose, with the frame's features — what the static points look
    /// like now, under the current lighting. None before any pair arrived.
    pub fn box_observation(
        &mut self,
        condition: evsbox_static_map::model::Appearance,
        taken_unix_s: u64,
    ) -> Option<Result<evsbox_static_map::refresh::MapObservation, StageError>> {
        let pair = self.pairs.back()?;
        let image = match GrayImage::new(
            pair.rgb_camera.width as usize,
            pair.rgb_camera.height as usize,
            &pair.gray,
        ) {
            Ok(image) => image,
            Err(e) => return Some(Err(e.into())),
        };
        let features = match self.extractor.extract(&image) {
            Ok(f) => f,
            Err(e) => return Some(Err(e.into())),
        };
        Some(Ok(evsbox_static_map::refresh::MapObservation {
            contributor: evsbox_static_map::refresh::BOX_CONTRIBUTOR.into(),
            condition,
            camera: pair.rgb_camera,
            world_from_camera: self.calibration.world_from_rgb(),
            keypoints: features
                .keypoints
                .iter()
                .map(|k| Point2::new(k.x as f64, k.y as f64))
                .collect(),
            descriptors: features.descriptors,
            taken_unix_s,
        }))
    }

    /// Turns the tracks of a held frame into dynamic features.
    pub fn on_tracks(&mut self, tracks: &Tracks) -> Result<DynamicFrame, StageError> {
        self.stats.tracks_seen += 1;
        let Some(index) = self
            .pairs
            .iter()
            .position(|p| p.frame_id == tracks.frame_id)
        else {
            if self.was_lost(tracks.frame_id) {
                self.stats.shed_frames += 1;
                return Err(StageError::Shed(tracks.frame_id));
            }
            if self.stats.tracks_seen <= WARMUP_TRACKS {
                self.stats.startup_drops += 1;
                return Err(StageError::StartupDrop(tracks.frame_id));
            }
            return Err(StageError::NoPair(tracks.frame_id));
        };
        // Tracks come in frame order: older pairs will get none (the tracker skipped them),
        // except the one before, kept for the RGB change.
        let older = index.saturating_sub(1);
        self.pairs.drain(..older);
        let index = index - older;
        let pair = &self.pairs[index];
        // The RGB change against the frame before, when it is still held at the same size.
        let previous = index.checked_sub(1).map(|i| &self.pairs[i]).filter(|p| {
            p.frame_id.checked_add(1) == Some(pair.frame_id) && p.gray.len() == pair.gray.len()
        });
        let (ew, eh) = (
            pair.event_camera.width as usize,
            pair.event_camera.height as usize,
        );
        let (rw, rh) = (
            pair.rgb_camera.width as usize,
            pair.rgb_camera.height as usize,
        );
        let boxes: Vec<[f32; 4]> = tracks.tracks[..(tracks.count as usize).min(MAX_TRACKS)]
            .iter()
            .map(|t| t.bbox)
            .collect();
        let view = FrameView {
            boxes: &boxes,
            event_camera: &pair.event_camera,
            rgb_camera: &pair.rgb_camera,
            counts: &pair.counts,
            rgb_change: previous.map(|p| AbsDifference {
                width: rw,
                height: rh,
                current: &pair.gray,
                previous: &p.gray,
            }),
        };
        let world_from_event = self.calibration.world_from_event;
        let event_from_rgb = self.calibration.event_from_rgb;
        let world_from_rgb = world_from_event * event_from_rgb;
        let mut features = Vec::new();
        let mut depths = Vec::new();
        let mut kind = None;
        for track in &tracks.tracks[..(tracks.count as usize).min(MAX_TRACKS)] {
            let network = self
                .network
                .as_ref()
                .and_then(|n| n.box_depth(track.bbox, (ew, eh)));
            let depth = match network {
                Some(e) => Some(BoxDepth {
                    fused: e,
                    parts: vec![e],
                    top_row: None,
                }),
                None => self.geometric.estimate(track.bbox, &view),
            };
            let Some(depth) = depth else {
                self.stats.boxes_without_depth += 1;
                continue;
            };
            self.stats.boxes_with_depth += 1;
            let Some(rect) = rgb_rect(
                &pair.event_camera,
                &pair.rgb_camera,
                &event_from_rgb,
                track.bbox,
                depth.fused.depth_m,
            ) else {
                depths.push((track.id, depth));
                continue;
            };
            let found = extract_in(&mut *self.extractor, &pair.gray, rw, rh, rect)?;
            kind = Some(found.descriptors.kind);
            let mut kept = 0;
            for (i, k) in found.keypoints.iter().enumerate() {
                if kept >= self.settings.features_per_track {
                    break;
                }
                let pixel = Point2::new(k.x as f64, k.y as f64);
                if !(pixel.x >= rect.0 && pixel.x < rect.2 && pixel.y >= rect.1 && pixel.y < rect.3)
                {
                    continue;
                }
                let Some(in_event) = point_on_depth_plane(
                    &pair.rgb_camera,
                    &event_from_rgb,
                    pixel,
                    depth.fused.depth_m,
                ) else {
                    continue;
                };
                let Some(event_pixel) = pair.event_camera.project(&in_event) else {
                    continue;
                };
                if !has_events(
                    &pair.counts,
                    ew,
                    eh,
                    event_pixel,
                    self.settings.event_support_px,
                ) || depth.top_row.is_some_and(|top| event_pixel.y < top)
                {
                    continue;
                }
                let in_rgb = event_from_rgb.inverse() * in_event;
                let sigma = depth.fused.sigma_m;
                let covariance = ray_covariance(
                    &world_from_rgb,
                    &in_rgb,
                    sigma,
                    self.settings.feature_sigma_px,
                    pair.rgb_camera.fx,
                );
                let world = world_from_event * in_event;
                let bytes = found.descriptors.get(i);
                let mut descriptor = [0u8; MAX_DESCRIPTOR_BYTES];
                let len = bytes.len().min(MAX_DESCRIPTOR_BYTES);
                descriptor[..len].copy_from_slice(&bytes[..len]);
                features.push(DynamicFeature {
                    track_id: track.id,
                    position: [world.x, world.y, world.z],
                    covariance: upper_triangle(&covariance),
                    pixel: [event_pixel.x as f32, event_pixel.y as f32],
                    descriptor_len: len as u32,
                    descriptor_kind: found.descriptors.kind as u32,
                    descriptor,
                });
                kept += 1;
            }
            depths.push((track.id, depth));
        }
        self.stats.features += features.len() as u64;
        let crops = match &self.settings.object_crops {
            None => Vec::new(),
            Some(limits) => crops_of(
                &CropFrame {
                    gray: &pair.gray,
                    camera: &pair.rgb_camera,
                    world_from_camera: world_from_rgb,
                    t_us: pair.t_us,
                },
                &features,
                limits,
            ),
        };
        self.stats.crops += crops.len() as u64;
        let mut header = DynamicFeaturesHeader::zeroed();
        header.frame_id = tracks.frame_id;
        header.t_us = pair.t_us;
        header.count = features.len() as u32;
        header.descriptor_kind = kind.map(|k| k as u32).unwrap_or(0);
        Ok(DynamicFrame {
            header,
            features,
            depths,
            crops,
        })
    }

    /// Network state resets so far (0 without a network).
    pub fn network_resets(&self) -> u64 {
        self.network.as_ref().map(|n| n.resets).unwrap_or(0)
    }
}

/// The limits of the crops the daemon sends: the message's size bound, and a track's crop
/// only from at least 8 of its points.
pub fn object_crop_limits() -> CropLimits {
    CropLimits {
        max_pixels: MAX_CROP_PIXELS,
        ..Default::default()
    }
}

/// The crop of each track among `features` (one frame's), the tracks with the most features
/// first, at most [`MAX_CROPS_PER_FRAME`]. `evsbox eval --view-normalization tracked` cuts a
/// recorded session's crops with it.
pub fn crops_of(
    frame: &CropFrame<'_>,
    features: &[DynamicFeature],
    limits: &CropLimits,
) -> Vec<ObjectCrop> {
    let mut tracks: Vec<(u64, Vec<TrackPoint>)> = Vec::new();
    for f in features {
        let point = (f.position, f.covariance);
        match tracks.iter_mut().find(|(id, _)| *id == f.track_id) {
            Some((_, points)) => points.push(point),
            None => tracks.push((f.track_id, vec![point])),
        }
    }
    tracks.sort_by_key(|(id, points)| (std::cmp::Reverse(points.len()), *id));
    tracks
        .iter()
        .filter_map(|(id, points)| frame.crop_of(*id, points, limits))
        .take(MAX_CROPS_PER_FRAME)
        .collect()
}

/// The message of one frame's crops: the header with an entry per crop (at most
/// [`MAX_CROPS_PER_FRAME`]) and their pixels one after another.
pub fn object_crops_message(
    frame_id: u64,
    t_us: u64,
    crops: &[ObjectCrop],
) -> (ObjectCropsHeader, Vec<u8>) {
    let mut header = ObjectCropsHeader::zeroed();
    header.frame_id = frame_id;
    header.t_us = t_us;
    let mut pixels = Vec::new();
    for (entry, crop) in header.crops.iter_mut().zip(crops) {
        let (q, t) = (
            crop.world_from_camera.rotation,
            crop.world_from_camera.translation.vector,
        );
        *entry = ObjectCropEntry {
            track_id: crop.track_id,
            width: crop.camera.width,
            height: crop.camera.height,
            offset: pixels.len() as u32,
            lens_model: crop.camera.model.as_u32(),
            fx: crop.camera.fx,
            fy: crop.camera.fy,
            cx: crop.camera.cx,
            cy: crop.camera.cy,
            distortion: crop.camera.distortion,
            rotation: [q.w, q.i, q.j, q.k],
            translation: [t.x, t.y, t.z],
            centre: [crop.centre.x, crop.centre.y, crop.centre.z],
            covariance: upper_triangle(&crop.covariance),
        };
        pixels.extend_from_slice(&crop.pixels);
        header.count += 1;
    }
    (header, pixels)
}

fn plane_is_bgr(format: u32) -> bool {
    PixelFormat::from_u32(format) == Some(PixelFormat::Bgr8)
}

/// The event box at `depth_m` as seen by the RGB camera: (x0, y0, x1, y1), clamped.
fn rgb_rect(
    event: &PinholeCamera,
    rgb: &PinholeCamera,
    event_from_rgb: &nalgebra::Isometry3<f64>,
    bbox: [f32; 4],
    depth_m: f64,
) -> Option<(f64, f64, f64, f64)> {
    let [x, y, w, h] = bbox.map(|v| v as f64);
    let rgb_from_event = event_from_rgb.inverse();
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for (u, v) in [(x, y), (x + w, y), (x, y + h), (x + w, y + h)] {
        let r = event.ray(&Point2::new(u, v));
        let p = rgb.project(&(rgb_from_event * nalgebra::Point3::from(r / r.z * depth_m)))?;
        x0 = x0.min(p.x);
        y0 = y0.min(p.y);
        x1 = x1.max(p.x);
        y1 = y1.max(p.y);
    }
    let (x0, y0) = (x0.max(0.0), y0.max(0.0));
    let (x1, y1) = (x1.min(rgb.width as f64), y1.min(rgb.height as f64));
    (x1 - x0 >= 2.0 && y1 - y0 >= 2.0).then_some((x0, y0, x1, y1))
}

/// Smallest crop handed to the extractor (XFeat needs 32-px multiples, ORB a border).
const MIN_CROP: usize = 64;

/// Features of the crop around `rect` (grown to at least [`MIN_CROP`]), in full-image pixels.
fn extract_in(
    extractor: &mut dyn FeatureExtractor,
    gray: &[u8],
    width: usize,
    height: usize,
    rect: (f64, f64, f64, f64),
) -> Result<evsbox_vision::features::Features, FeatureError> {
    let grow = |lo: f64, hi: f64, size: usize| -> (usize, usize) {
        let (lo, hi) = (lo.floor().max(0.0) as usize, (hi.ceil() as usize).min(size));
        let want = (hi - lo + 16).max(MIN_CROP).min(size);
        let start = (lo + (hi - lo) / 2)
            .saturating_sub(want / 2)
            .min(size - want);
        (start, start + want)
    };
    let (cx0, cx1) = grow(rect.0, rect.2, width);
    let (cy0, cy1) = grow(rect.1, rect.3, height);
    let (cw, ch) = (cx1 - cx0, cy1 - cy0);
    let mut crop = Vec::with_capacity(cw * ch);
    for y in cy0..cy1 {
        crop.extend_from_slice(&gray[y * width + cx0..y * width + cx1]);
    }
    let mut found = extractor.extract(&GrayImage::new(cw, ch, &crop)?)?;
    for k in &mut found.keypoints {
        k.x += cx0 as f32;
        k.y += cy0 as f32;
    }
    Ok(found)
}

fn has_events(counts: &[u16], width: usize, height: usize, at: Point2<f64>, reach: usize) -> bool {
    if !(at.x >= 0.0 && at.y >= 0.0) {
        return false;
    }
    let (x, y) = (at.x.round() as usize, at.y.round() as usize);
    if x >= width || y >= height {
        return false;
    }
    (y.saturating_sub(reach)..=(y + reach).min(height - 1)).any(|yy| {
        (x.saturating_sub(reach)..=(x + reach).min(width - 1)).any(|xx| counts[yy * width + xx] > 0)
    })
}

/// Bilinear resample of an interleaved f32 image.
fn resample(src: &[f32], w: usize, h: usize, channels: usize, dw: usize, dh: usize) -> Vec<f32> {
    if (w, h) == (dw, dh) {
        return src.to_vec();
    }
    let mut out = vec![0f32; dw * dh * channels];
    let (sx, sy) = (w as f32 / dw as f32, h as f32 / dh as f32);
    for y in 0..dh {
        let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (h - 1) as f32);
        let (y0, ay) = (fy as usize, fy.fract());
        let y1 = (y0 + 1).min(h - 1);
        for x in 0..dw {
            let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (w - 1) as f32);
            let (x0, ax) = (fx as usize, fx.fract());
            let x1 = (x0 + 1).min(w - 1);
            for c in 0..channels {
                let p = |xx: usize, yy: usize| src[(yy * w + xx) * channels + c];
                let top = p(x0, y0) * (1.0 - ax) + p(x1, y0) * ax;
                let bottom = p(x0, y1) * (1.0 - ax) + p(x1, y1) * ax;
                out[(y * dw + x) * channels + c] = top * (1.0 - ay) + bottom * ay;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometric::GeometricSettings;
    use evsbox_schemas::tracker_to_depth::Track;
    use evsbox_vision::features::OrbExtractor;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

    /// A box 3 m up looking straight down at the floor (event and RGB cameras alike, 5 cm
    /// apart): every pixel of a box standing on the floor has a known depth.
    fn calibration() -> CalibrationSet {
        let camera = PinholeCamera::ideal(320, 240, 250.0, 250.0, 160.0, 120.0);
        // Camera z = world −z (down), camera x = world x, camera y = world −y.
        let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        CalibrationSet {
            event: camera,
            rgb: camera,
            event_from_rgb: Isometry3::translation(0.05, 0.0, 0.0),
            world_from_event: Isometry3::from_parts(Translation3::new(0.0, 0.0, 3.0), down),
        }
    }

    fn stage() -> DepthStage {
        let calibration = calibration();
        let geometric = GeometricDepth::new(
            &calibration,
            Vec::new(),
            GeometricSettings {
                stereo: false,
                ..Default::default()
            },
        );
        DepthStage::new(
            calibration,
            geometric,
            None,
            Box::new(OrbExtractor::new(500).unwrap()),
            StageSettings::default(),
        )
    }

    /// A pair whose RGB is a checkerboard of 8-px squares and whose events cover `events`.
    fn pair(
        frame: u64,
        format: PixelFormat,
        events: (usize, usize, usize, usize),
    ) -> (FramePairHeader, Vec<u8>) {
        let (w, h) = (320usize, 240usize);
        let (ex, ey, ew, eh) = events;
        let mut rgb = Vec::new();
        let mut counts = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let v = if ((x / 8) + (y / 8)) % 2 == 0 {
                    30u8
                } else {
                    220
                };
                rgb.extend([v, v, v]);
                let inside = x >= ex && x < ex + ew && y >= ey && y < ey + eh;
                counts.extend((inside as u16 * 3).to_le_bytes());
            }
        }
        let mut header = FramePairHeader::zeroed();
        header.frame_id = frame;
        header.window_end_us = frame.wrapping_mul(33_333);
        let mut payload = Vec::new();
        let (w, h) = (w as u32, h as u32);
        assert!(header.push_plane(
            &mut payload,
            PlaneKind::Rgb,
            ElementType::U8,
            3,
            format as u32,
            w,
            h,
            &rgb
        ));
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
        (header, payload)
    }

    fn tracks(frame: u64, bbox: [f32; 4]) -> Tracks {
        let mut t = Tracks::zeroed();
        t.frame_id = frame;
        t.count = 1;
        t.tracks[0] = Track {
            id: 7,
            bbox,
            score: 1.0,
            ..Track::default()
        };
        t
    }

    #[test]
    fn features_on_a_flat_object_land_on_the_floor_with_ray_shaped_covariances() {
        // Looking straight down, the "object" is a patch of floor: the ground contact of its
        // box's bottom edge is the floor at 3 m, and every feature must come back at z = 0.
        let mut stage = stage();
        let (h, p) = pair(1, PixelFormat::Rgb8, (100, 60, 120, 120));
        stage.on_pair(&h, &p).unwrap();
        let frame = stage
            .on_tracks(&tracks(1, [100.0, 60.0, 120.0, 120.0]))
            .unwrap();
        assert_eq!(frame.depths.len(), 1);
        let depth = &frame.depths[0].1;
        assert!((depth.fused.depth_m - 3.0).abs() < 1e-6, "{depth:?}");
        assert!(
            frame.features.len() >= 10,
            "{} features",
            frame.features.len()
        );
        assert_eq!(frame.header.count as usize, frame.features.len());
        for f in &frame.features {
            assert_eq!(f.track_id, 7);
            assert!(f.position[2].abs() < 1e-6, "{:?}", f.position);
            // Inside the box's footprint on the floor (x = (u − 160) · 3 / 250 + shift).
            assert!(f.pixel[0] >= 98.0 && f.pixel[0] <= 222.0, "{:?}", f.pixel);
            // Looking straight down the ray is nearly world z: zz dominates.
            let [xx, _, _, yy, _, zz] = f.covariance;
            assert!(zz > 4.0 * xx.max(yy), "{:?}", f.covariance);
            assert_eq!(f.descriptor_len, 32);
        }
        // Features only where events are: a box with no events gives no features.
        let (h, p) = pair(2, PixelFormat::Rgb8, (0, 0, 0, 0));
        stage.on_pair(&h, &p).unwrap();
        let frame = stage
            .on_tracks(&tracks(2, [100.0, 60.0, 120.0, 120.0]))
            .unwrap();
        assert!(frame.features.is_empty());
    }

    #[test]
    fn the_box_observes_its_newest_frame_from_its_calibrated_pose() {
        use evsbox_static_map::model::Appearance;
        let mut stage = stage();
        assert!(stage.box_observation(Appearance::Day, 1).is_none());
        for frame in 1..=2 {
            let (h, p) = pair(frame, PixelFormat::Rgb8, (0, 0, 10, 10));
            stage.on_pair(&h, &p).unwrap();
        }
        let o = stage
            .box_observation(Appearance::Night, 1_800_000_000)
            .unwrap()
            .unwrap();
        assert_eq!(o.contributor, evsbox_static_map::refresh::BOX_CONTRIBUTOR);
        assert_eq!(
            (o.condition, o.taken_unix_s),
            (Appearance::Night, 1_800_000_000)
        );
        let expected = calibration().world_from_rgb();
        assert!(
            (o.world_from_camera.translation.vector - expected.translation.vector).norm() < 1e-12
        );
        assert_eq!((o.camera.width, o.camera.height), (320, 240));
        // The checkerboard's corners, each with its descriptor.
        assert!(o.keypoints.len() > 50, "{} keypoints", o.keypoints.len());
        assert_eq!(o.descriptors.len(), o.keypoints.len());
    }

    #[test]
    fn tracks_without_a_pair_are_start_up_drops_only_during_the_warm_up() {
        let mut stage = stage();
        let whole = [100.0, 60.0, 120.0, 120.0];
        // The tracker started first: tracks of frames whose pairs went out unseen.
        let err = stage.on_tracks(&tracks(9, whole)).unwrap_err();
        assert!(matches!(err, StageError::StartupDrop(9)), "{err}");
        let (h, p) = pair(10, PixelFormat::Rgb8, (100, 60, 120, 120));
        stage.on_pair(&h, &p).unwrap();
        stage.on_tracks(&tracks(10, whole)).unwrap();
        // Through the warm-up, a missing pair is a start-up drop …
        let mut kinds = Vec::new();
        for k in 0..WARMUP_TRACKS {
            kinds.push(match stage.on_tracks(&tracks(11 + k, whole)) {
                Err(StageError::StartupDrop(_)) => "startup",
                Err(StageError::NoPair(_)) => "error",
                _ => "other",
            });
        }
        assert_eq!(stage.stats.tracks_seen, WARMUP_TRACKS + 2);
        assert_eq!(stage.stats.startup_drops, WARMUP_TRACKS - 1);
        assert!(kinds[..WARMUP_TRACKS as usize - 2]
            .iter()
            .all(|&k| k == "startup"));
        // … and after it a fault, reported.
        assert_eq!(kinds[kinds.len() - 1], "error");
        assert_eq!(kinds.iter().filter(|&&k| k == "error").count(), 2);
    }

    #[test]
    fn pairs_lost_to_a_backlog_are_shed_not_errors_and_held_pairs_stay_bounded() {
        let mut stage = stage();
        let whole = [100.0, 60.0, 120.0, 120.0];
        // Past the warm-up, so that a missing pair could only be a fault or shedding.
        stage.stats.tracks_seen = WARMUP_TRACKS;
        // A tracker that lags: a burst of pairs, more than are held, before any tracks.
        let burst = HELD_PAIRS as u64 + 5;
        for id in 1..=burst {
            let (h, p) = pair(id, PixelFormat::Rgb8, (100, 60, 120, 120));
            stage.on_pair(&h, &p).unwrap();
        }
        assert_eq!(stage.held_pairs(), HELD_PAIRS);
        // The tracks of the five pushed-out frames are shed; the held ones are answered.
        let mut outcome = Vec::new();
        for id in 1..=burst {
            outcome.push(match stage.on_tracks(&tracks(id, whole)) {
                Ok(_) => "ok",
                Err(StageError::Shed(f)) if f == id => "shed",
                Err(_) => "error",
            });
        }
        assert_eq!(outcome[..5], ["shed"; 5]);
        assert!(outcome[5..].iter().all(|&o| o == "ok"), "{outcome:?}");
        assert_eq!(stage.stats.shed_frames, 5);
        // Answered pairs are let go: the newest and the one before it (its RGB change) stay.
        assert_eq!(stage.held_pairs(), 2);
        // A gap in the pair stream (the queue overflowed while the stage was busy): tracks of
        // the skipped frames are shed …
        let (h, p) = pair(burst + 4, PixelFormat::Rgb8, (100, 60, 120, 120));
        stage.on_pair(&h, &p).unwrap();
        for id in burst + 1..burst + 4 {
            assert!(matches!(
                stage.on_tracks(&tracks(id, whole)),
                Err(StageError::Shed(f)) if f == id
            ));
        }
        stage.on_tracks(&tracks(burst + 4, whole)).unwrap();
        assert_eq!(stage.stats.shed_frames, 8);
        // … but tracks of a frame this stage never saw nor lost are still a fault.
        assert!(matches!(
            stage.on_tracks(&tracks(burst + 50, whole)),
            Err(StageError::NoPair(_))
        ));
        // Ids at the very top of the range (another process's numbers) never overflow.
        for id in [u64::MAX - 1, u64::MAX] {
            let (h, p) = pair(id, PixelFormat::Rgb8, (100, 60, 120, 120));
            stage.on_pair(&h, &p).unwrap();
            stage.on_tracks(&tracks(id, whole)).unwrap();
        }
        // A source restarting from frame 0 is not a gap, and nothing old is matched.
        let (h, p) = pair(0, PixelFormat::Rgb8, (100, 60, 120, 120));
        stage.on_pair(&h, &p).unwrap();
        assert_eq!(stage.held_pairs(), 1);
        stage.on_tracks(&tracks(0, whole)).unwrap();
        assert_eq!(stage.stats.shed_frames, 8);
    }

    #[test]
    fn bad_inputs_are_refused_with_a_reason() {
        let mut stage = stage();
        let (h, p) = pair(1, PixelFormat::Yuyv, (0, 0, 10, 10));
        assert!(matches!(
            stage.on_pair(&h, &p),
            Err(StageError::PixelFormat { .. })
        ));
        let (mut h, p) = pair(1, PixelFormat::Rgb8, (0, 0, 10, 10));
        h.planes[1].width = 100; // 100×240 is not the calibrated aspect
        h.planes[1].stride = 200;
        assert!(matches!(
            stage.on_pair(&h, &p),
            Err(StageError::Geometry { .. })
        ));
        let (mut h, p) = pair(1, PixelFormat::Rgb8, (0, 0, 10, 10));
        h.planes[1].offset = p.len() as u64;
        assert!(matches!(stage.on_pair(&h, &p), Err(StageError::Plane(_))));
        // Boxes from another process are not trusted: NaN, infinite or huge boxes are
        // answered without depth or features, never a panic.
        let (h, p) = pair(4, PixelFormat::Rgb8, (100, 60, 120, 120));
        stage.on_pair(&h, &p).unwrap();
        for bbox in [
            [f32::NAN, 10.0, 20.0, 20.0],
            [0.0, 0.0, f32::INFINITY, f32::INFINITY],
            [-1e30, -1e30, 1e30, 1e30],
            [1e9, 1e9, 5.0, 5.0],
        ] {
            let frame = stage.on_tracks(&tracks(4, bbox)).unwrap();
            assert!(frame
                .features
                .iter()
                .all(|f| f.position.iter().all(|v| v.is_finite())));
        }
        // Boxes off the floor (above the horizon) get no depth, counted.
        let (h, p) = pair(3, PixelFormat::Rgb8, (0, 0, 10, 10));
        stage.on_pair(&h, &p).unwrap();
        let frame = stage
            .on_tracks(&tracks(3, [0.0, 0.0, 10.0, 239.0]))
            .unwrap();
        assert!(frame.depths.is_empty());
        assert!(stage.stats.boxes_without_depth >= 1);
    }
}
