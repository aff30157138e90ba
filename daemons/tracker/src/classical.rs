//! The classical backend as one step per frame pair: read the event count plane, detect,
//! track, and fill a Tracks message. Malformed pairs are refused with a reason, never trusted.
//!
//! Owns: the frame-pair → Tracks step. Never: IPC.

use evsbox_schemas::preprocess_to_tracker::{ElementType, FramePairHeader, PlaneKind, MAX_PLANES};
use evsbox_schemas::tracker_to_depth::{Track, Tracks, MAX_TRACKS};

use crate::detect::{detect, DetectorConfig};
use crate::tracking::{MultiTracker, TrackingConfig};

/// Why a frame pair could not be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PairError {
    /// No u16 event count plane.
    #[error("frame pair {0} has no event count plane (preprocess must publish one)")]
    NoCountPlane(u64),
    /// The plane lies outside the payload or is inconsistent.
    #[error("frame pair {frame}: count plane {width}×{height}, stride {stride}, at {offset}+{len} does not fit a {payload}-byte payload")]
    BadPlane {
        /// Frame.
        frame: u64,
        /// Size.
        width: u32,
        /// Size.
        height: u32,
        /// Bytes per row.
        stride: u32,
        /// Offset.
        offset: u64,
        /// Length.
        len: u64,
        /// Payload bytes.
        payload: usize,
    },
}

/// Detection + tracking state over frames.
pub struct ClassicalTracker {
    detector: DetectorConfig,
    tracker: MultiTracker,
    counts: Vec<u16>,
    /// Detections of the last frame (for the heartbeat).
    pub last_detections: usize,
}

impl ClassicalTracker {
    /// A tracker with these settings.
    pub fn new(detector: DetectorConfig, tracking: TrackingConfig) -> Self {
        Self {
            detector,
            tracker: MultiTracker::new(tracking),
            counts: Vec::new(),
            last_detections: 0,
        }
    }

    /// Tracks of the frame pair `header` + `payload`.
    pub fn process(
        &mut self,
        header: &FramePairHeader,
        payload: &[u8],
    ) -> Result<Tracks, PairError> {
        let planes = &header.planes[..(header.plane_count as usize).min(MAX_PLANES)];
        let plane = planes
            .iter()
            .find(|p| {
                p.kind == PlaneKind::EventCount as u32
                    && p.element == ElementType::U16 as u32
                    && p.channels == 1
            })
            .ok_or(PairError::NoCountPlane(header.frame_id))?;
        let (w, h) = (plane.width as usize, plane.height as usize);
        let bad = || PairError::BadPlane {
            frame: header.frame_id,
            width: plane.width,
            height: plane.height,
            stride: plane.stride,
            offset: plane.offset,
            len: plane.len,
            payload: payload.len(),
        };
        let stride = plane.stride as usize;
        let start = usize::try_from(plane.offset).map_err(|_| bad())?;
        let needed = if h == 0 {
            0
        } else {
            stride
                .checked_mul(h - 1)
                .and_then(|b| b.checked_add(w * 2))
                .ok_or_else(bad)?
        };
        if w == 0
            || h == 0
            || stride < w * 2
            || start
                .checked_add(needed)
                .is_none_or(|end| end > payload.len())
            || needed as u64 > plane.len
        {
            return Err(bad());
        }
        self.counts.resize(w * h, 0);
        for y in 0..h {
            let row = &payload[start + y * stride..start + y * stride + w * 2];
            for (x, b) in row.chunks_exact(2).enumerate() {
                self.counts[y * w + x] = u16::from_le_bytes([b[0], b[1]]);
            }
        }
        let detections = detect(&self.counts, w, h, &self.detector);
        self.last_detections = detections.len();
        self.tracker.update(header.window_end_us, &detections);
        let mut out = Tracks::zeroed();
        out.frame_id = header.frame_id;
        out.t_us = header.window_end_us;
        out.backend = 1;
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

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::preprocess_to_tracker::PlaneDesc;

    fn pair(frame: u64, blob_x: usize) -> (FramePairHeader, Vec<u8>) {
        let (w, h) = (160usize, 90usize);
        let mut counts = vec![0u16; w * h];
        for y in 20..60 {
            for x in blob_x..blob_x + 16 {
                counts[y * w + x] = 3;
            }
        }
        let mut payload = vec![0u8; 64];
        let offset = payload.len();
        payload.extend(counts.iter().flat_map(|c| c.to_le_bytes()));
        let mut header = FramePairHeader::zeroed();
        header.frame_id = frame;
        header.window_end_us = frame * 33_333;
        header.plane_count = 1;
        header.planes[0] = PlaneDesc {
            kind: PlaneKind::EventCount as u32,
            element: ElementType::U16 as u32,
            channels: 1,
            pixel_format: 0,
            width: w as u32,
            height: h as u32,
            stride: (w * 2) as u32,
            offset: offset as u64,
            len: (w * h * 2) as u64,
        };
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
            Err(PairError::BadPlane { .. })
        ));
        h.planes[0].offset = u64::MAX;
        assert!(matches!(
            tracker.process(&h, &p),
            Err(PairError::BadPlane { .. })
        ));
        let (mut h, p) = pair(1, 20);
        h.planes[0].stride = 4;
        assert!(tracker.process(&h, &p).is_err());
        h.plane_count = 0;
        assert_eq!(
            tracker.process(&h, &p).err(),
            Some(PairError::NoCountPlane(1))
        );
    }
}
