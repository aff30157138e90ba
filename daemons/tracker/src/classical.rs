//! The classical backend as one step per frame pair: read the event count plane, detect,
//! track, and fill a Tracks message. Malformed pairs are refused with a reason, never trusted.
//!
//! Owns: the frame-pair → Tracks step. Never: IPC.

use evsbox_schemas::preprocess_to_tracker::{ElementType, FramePairHeader, PlaneKind};
use evsbox_schemas::tracker_to_depth::{Track, Tracks, MAX_TRACKS};
use evsbox_vision::calibration::CalibrationSet;

use crate::detect::{detect_with_scale, BoundingBox, Detection, DetectorConfig, PersonHeight};
use crate::onnx::{FrameImages, OnnxTracker};
use crate::rgb_confirm::RgbConfirm;
use crate::scale::PersonScale;
use crate::tracking::{MultiTracker, TrackingConfig};

pub use evsbox_schemas::preprocess_to_tracker::PlaneError as PairError;

/// Detection + tracking state over frames.
pub struct ClassicalTracker {
    detector: DetectorConfig,
    tracker: MultiTracker,
    confirm: Option<RgbConfirm>,
    learned: Option<OnnxTracker>,
    /// Inference failures of the learned tracker since last taken (the frame is still
    /// tracked classically).
    pub learned_errors: Vec<String>,
    counts: Vec<u16>,
    /// The calibration, floor height and person height a [`PersonScale`] is made from, and
    /// the one for the current image size.
    scale_source: Option<(Box<CalibrationSet>, f64, f64)>,
    scale: Option<PersonScale>,
    /// Detections of the last frame (for the heartbeat).
    pub last_detections: usize,
    /// Detections grown to their RGB foreground so far.
    grown: u64,
}

impl ClassicalTracker {
    /// A tracker with these settings.
    pub fn new(detector: DetectorConfig, tracking: TrackingConfig) -> Self {
        Self {
            detector,
            tracker: MultiTracker::new(tracking),
            confirm: None,
            learned: None,
            learned_errors: Vec::new(),
            counts: Vec::new(),
            scale_source: None,
            scale: None,
            last_detections: 0,
            grown: 0,
        }
    }

    /// Cuts blobs taller than a person of `height_m` standing on the floor (`floor_z_m` in
    /// the map frame) where the blob's bottom is, through the box↔map registration of
    /// `calibration` (see [`crate::scale`]).
    pub fn with_person_scale(
        mut self,
        calibration: CalibrationSet,
        floor_z_m: f64,
        height_m: f64,
    ) -> Self {
        self.scale_source = Some((Box::new(calibration), floor_z_m, height_m));
        self
    }

    /// Confirms detections on the RGB plane (see `rgb_confirm.rs`).
    pub fn with_rgb_confirmation(mut self, confirm: RgbConfirm) -> Self {
        self.confirm = Some(confirm);
        self
    }

    /// Follows confirmed tracks with a learned RGB+event tracker (see `onnx.rs`); the
    /// classical part still starts and ends tracks.
    pub fn with_learned_tracker(mut self, learned: OnnxTracker) -> Self {
        self.learned = Some(learned);
        self
    }

    /// Detections dropped by the RGB check so far.
    pub fn rgb_rejected(&self) -> u64 {
        self.confirm.as_ref().map(|c| c.rejected).unwrap_or(0)
    }

    /// Detections grown to the RGB foreground they are part of so far.
    pub fn rgb_grown(&self) -> u64 {
        self.grown
    }

    /// Tracks that ended and came back under their id so far (their person reappeared).
    pub fn tracks_returned(&self) -> u64 {
        self.tracker.returned()
    }

    /// Tracks of the frame pair `header` + `payload`.
    pub fn process(
        &mut self,
        header: &FramePairHeader,
        payload: &[u8],
    ) -> Result<Tracks, PairError> {
        let plane = header.plane(PlaneKind::EventCount, ElementType::U16, payload)?;
        let (w, h) = (plane.width(), plane.height());
        plane.read_u16_into(&mut self.counts);
        if let Some((calibration, floor_z_m, height_m)) = &self.scale_source {
            if self.scale.as_ref().is_none_or(|s| s.size() != (w, h)) {
                self.scale = Some(PersonScale::new(calibration, (w, h), *floor_z_m, *height_m));
            }
        }
        let scale = self.scale.as_ref().map(|s| s as &dyn PersonHeight);
        let mut detections = detect_with_scale(&self.counts, w, h, &self.detector, scale);
        // The RGB frame as interleaved RGB, made once for whoever reads colours: the
        // appearances and the learned tracker.
        let wants_colours = self.learned.is_some()
            || self
                .confirm
                .as_ref()
                .is_some_and(|c| c.settings().appearance);
        let rgb_pixels = if wants_colours {
            header
                .plane(PlaneKind::Rgb, ElementType::U8, payload)
                .ok()
                .and_then(|plane| Some(((plane.width(), plane.height()), rgb_interleaved(&plane)?)))
        } else {
            None
        };
        if let Some(confirm) = &mut self.confirm {
            // A pair without a readable RGB plane is tracked on events alone.
            if let Ok(rgb) = header.plane(PlaneKind::Rgb, ElementType::U8, payload) {
                if let Some(gray) = rgb.to_gray() {
                    confirm.update(&gray, rgb.width(), rgb.height());
                    detections.retain(|d| confirm.confirms(&d.bbox, (w, h)));
                    if confirm.settings().complete_boxes {
                        let (grown, n) = complete_on_rgb(confirm, detections, (w, h), scale);
                        detections = grown;
                        self.grown += n;
                    }
                    if confirm.settings().appearance {
                        if let Some((_, pixels)) = &rgb_pixels {
                            for d in &mut detections {
                                d.appearance = confirm.appearance(pixels, &d.bbox, (w, h));
                            }
                        }
                    }
                }
            }
        }
        self.last_detections = detections.len();
        self.tracker.update(header.window_end_us, &detections);
        let mut backend = 1;
        if let Some(learned) = &mut self.learned {
            // Without a readable RGB plane the frame is tracked classically, and said.
            match &rgb_pixels {
                None => self.learned_errors.push(format!(
                    "frame pair {}: no Mono8/Rgb8/Bgr8 RGB plane for the learned tracker; tracked classically",
                    header.frame_id
                )),
                Some((rgb_size, pixels)) => {
                    let rgb_size = *rgb_size;
                    let confirmed: Vec<(u64, BoundingBox)> =
                        self.tracker.confirmed().map(|t| (t.id, t.observed())).collect();
                    let frame = FrameImages {
                        counts: &self.counts,
                        event_size: (w, h),
                        rgb: pixels,
                        rgb_size,
                    };
                    match learned.follow(&frame, &confirmed) {
                        Ok(followed) => {
                            for (id, bbox, score) in followed {
                                if score >= learned.min_score {
                                    self.tracker.correct(id, bbox, score);
                                }
                            }
                            backend = 2;
                        }
                        Err(e) => self.learned_errors.push(e.to_string()),
                    }
                }
            }
        }
        let mut out = Tracks::zeroed();
        out.frame_id = header.frame_id;
        out.t_us = header.window_end_us;
        out.backend = backend;
        for (slot, t) in out
            .tracks
            .iter_mut()
            .zip(self.tracker.confirmed().take(MAX_TRACKS))
        {
            let b = t.observed();
            let (vx, vy) = t.velocity();
            *slot = Track {
                id: t.id,
                bbox: [b.x, b.y, b.w, b.h],
                score: t.score,
                velocity_px_s: [vx, vy],
                age_frames: t.age,
                missed_frames: t.missed,
                class_id: 0,
            };
            out.count += 1;
        }
        Ok(out)
    }
}

/// An 8-bit image plane as interleaved RGB; None for formats other than Mono8, Rgb8, Bgr8.
fn rgb_interleaved(
    plane: &evsbox_schemas::preprocess_to_tracker::PlaneView<'_>,
) -> Option<Vec<u8>> {
    use evsbox_schemas::capture_to_preprocess::PixelFormat;
    let format = PixelFormat::from_u32(plane.desc.pixel_format)?;
    let mut out = Vec::with_capacity(plane.width() * plane.height() * 3);
    for y in 0..plane.height() {
        let row = plane.row(y);
        match (format, plane.desc.channels) {
            (PixelFormat::Rgb8, 3) => out.extend_from_slice(row),
            (PixelFormat::Bgr8, 3) => {
                out.extend(row.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]]))
            }
            (PixelFormat::Mono8, 1) => out.extend(row.iter().flat_map(|&v| [v, v, v])),
            _ => return None,
        }
    }
    Some(out)
}

/// Each detection grown to the RGB foreground it is part of ([`RgbConfirm::complete`]), as
/// far as one person reaches: no taller than 1.35 × (as the cut in `detect.rs`) and no wider
/// than 0.6 × a person standing at its new bottom row (a stride seen from the side is 0.4 ×).
/// Without the registration's scale a box grows by at
/// most its own height and width. Two grown boxes of which the smaller lies mostly inside the
/// other are one person and become one detection.
fn complete_on_rgb(
    confirm: &RgbConfirm,
    detections: Vec<Detection>,
    event_size: (usize, usize),
    scale: Option<&dyn PersonHeight>,
) -> (Vec<Detection>, u64) {
    let mut grown_count = 0;
    let person_at = |b: &BoundingBox| scale.and_then(|s| s.height_px(b.x + b.w / 2.0, b.y + b.h));
    let mut out: Vec<Detection> = Vec::with_capacity(detections.len());
    for d in detections {
        let b = d.bbox;
        let person = person_at(&b);
        let fits = |g: &BoundingBox| match person_at(g) {
            Some(p) => g.h <= 1.35 * p && g.w <= 0.6 * p,
            None if scale.is_some() => false,
            None => g.h <= 2.0 * b.h && g.w <= 2.0 * b.w,
        };
        let reach_y = person.unwrap_or(b.h).max(b.h);
        let reach_x = 0.5 * person.map(|p| 0.4 * p).unwrap_or(b.w).max(b.w);
        let window = |y0: f32, y1: f32| BoundingBox {
            x: b.x - reach_x,
            y: y0,
            w: b.w + 2.0 * reach_x,
            h: y1 - y0,
        };
        let grown = if d.split {
            None
        } else {
            confirm.complete(&b, event_size, &window(b.y - reach_y, b.y + b.h + reach_y))
        };
        let grown = grown.filter(|g| fits(g) && *g != b);
        grown_count += u64::from(grown.is_some());
        let bbox = grown.unwrap_or(b);
        let detection = Detection { bbox, ..d };
        let area = bbox.w * bbox.h;
        let same = out.iter_mut().find(|o| {
            let smaller = area.min(o.bbox.w * o.bbox.h).max(1e-3);
            o.bbox.intersection(&bbox) / smaller >= 0.6
        });
        match same {
            Some(o) if !o.split && !d.split && fits(&o.bbox.enclosing(&bbox)) => {
                o.bbox = o.bbox.enclosing(&bbox);
                o.events += d.events;
                o.score = o.score.max(d.score);
            }
            _ => out.push(detection),
        }
    }
    (out, grown_count)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair(frame: u64, blob_x: usize) -> (FramePairHeader, Vec<u8>) {
        let (w, h) = (160usize, 90usize);
        let mut counts = vec![0u16; w * h];
        for y in 20..60 {
            for x in blob_x..blob_x + 16 {
                counts[y * w + x] = 3;
            }
        }
        let bytes: Vec<u8> = counts.iter().flat_map(|c| c.to_le_bytes()).collect();
        let mut payload = vec![0u8; 64];
        let mut header = FramePairHeader::zeroed();
        header.frame_id = frame;
        header.window_end_us = frame * 33_333;
        let (w, h) = (w as u32, h as u32);
        assert!(header.push_plane(
            &mut payload,
            PlaneKind::EventCount,
            ElementType::U16,
            1,
            0,
            w,
            h,
            &bytes
        ));
        (header, payload)
    }

    #[test]
    fn a_moving_blob_becomes_one_track_with_a_stable_id() {
        let mut tracker =
            ClassicalTracker::new(DetectorConfig::default(), TrackingConfig::default());
        let mut ids = Vec::new();
        for k in 0..6u64 {
            let (h, p) = pair(k, 20 + 2 * k as usize);
            let tracks = tracker.process(&h, &p).unwrap();
            assert_eq!(tracks.frame_id, k);
            if k >= 1 {
                assert_eq!(tracks.count, 1, "frame {k}");
                ids.push(tracks.tracks[0].id);
                assert!(tracks.tracks[0].bbox[2] > 10.0);
            }
        }
        assert!(ids.windows(2).all(|w| w[0] == w[1]), "{ids:?}");
    }

    #[test]
    fn malformed_pairs_are_refused_not_trusted() {
        let mut tracker =
            ClassicalTracker::new(DetectorConfig::default(), TrackingConfig::default());
        let (mut h, p) = pair(1, 20);
        h.planes[0].offset = p.len() as u64 - 10;
        assert!(matches!(
            tracker.process(&h, &p),
            Err(PairError::OutOfBounds { .. })
        ));
        h.planes[0].offset = u64::MAX;
        assert!(matches!(
            tracker.process(&h, &p),
            Err(PairError::OutOfBounds { .. })
        ));
        let (mut h, p) = pair(1, 20);
        h.planes[0].stride = 4;
        assert!(tracker.process(&h, &p).is_err());
        h.plane_count = 0;
        assert!(matches!(
            tracker.process(&h, &p),
            Err(PairError::Missing { frame: 1, .. })
        ));
    }
}
