//! Multi-object tracking of the detections (SORT-style): a constant-velocity Kalman filter per
//! track on the box centre (size smoothed), optimal assignment of detections to predicted
//! tracks by the Hungarian method on IoU, then by distance for tracks whose small box jumped
//! past any IoU, tracks born tentative and confirmed after a few hits, ended after a few
//! misses, and brought back for 2 s by a detection with their colours. Ids are never reused.
//!
//! Owns: track state and ids. Never: detection or IPC.

use nalgebra::{Matrix2x4, Matrix4, Vector2, Vector4};
use pathfinding::kuhn_munkres::kuhn_munkres;
use pathfinding::matrix::Matrix;
use serde::Deserialize;

use crate::detect::{Appearance, BoundingBox, Detection};

/// Knobs of the tracker (`[tracker]` keys).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackingConfig {
    /// Smallest IoU of an accepted assignment.
    pub min_iou: f32,
    /// Hits before a track is reported.
    pub confirm_hits: u32,
    /// Misses after which a track ends.
    pub max_missed: u32,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        Self {
            min_iou: 0.2,
            confirm_hits: 2,
            max_missed: 5,
        }
    }
}

/// One track's state.
#[derive(Debug, Clone)]
pub struct TrackState {
    /// Id.
    pub id: u64,
    /// (cx, cy, vx, vy) in px and px/s.
    state: Vector4<f64>,
    covariance: Matrix4<f64>,
    size: (f32, f32),
    /// Frames seen.
    pub hits: u32,
    /// Frames since born.
    pub age: u32,
    /// Frames since the last match.
    pub missed: u32,
    /// Last detection score.
    pub score: f32,
    /// The detection matched this frame: what is published (the filtered box lags behind a
    /// person who turns or stops; the filter is for association).
    observed: BoundingBox,
    /// Consecutive frames matched only to pieces of split blobs.
    split_streak: u32,
    /// What the tracked person looks like, from the RGB frames of the detections it took.
    appearance: Option<Appearance>,
    /// Event time of the last detection it took, µs.
    seen_us: u64,
}

impl TrackState {
    /// Predicted or updated box.
    pub fn bbox(&self) -> BoundingBox {
        BoundingBox {
            x: self.state[0] as f32 - self.size.0 / 2.0,
            y: self.state[1] as f32 - self.size.1 / 2.0,
            w: self.size.0,
            h: self.size.1,
        }
    }

    /// Kalman update of the centre with a measured box.
    fn measure(&mut self, bbox: &BoundingBox) {
        let h = Matrix2x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0);
        let (cx, cy) = bbox.centre();
        let z = Vector2::new(cx as f64, cy as f64);
        let s =
            h * self.covariance * h.transpose() + nalgebra::Matrix2::identity() * MEASUREMENT_NOISE;
        if let Some(s_inv) = s.try_inverse() {
            let k = self.covariance * h.transpose() * s_inv;
            self.state += k * (z - h * self.state);
            self.covariance = (Matrix4::identity() - k * h) * self.covariance;
        }
    }

    /// The box to publish: this frame's matched detection.
    pub fn observed(&self) -> BoundingBox {
        self.observed
    }

    /// Velocity, px/s.
    pub fn velocity(&self) -> (f32, f32) {
        (self.state[2] as f32, self.state[3] as f32)
    }
}

/// The multi-object tracker.
pub struct MultiTracker {
    config: TrackingConfig,
    tracks: Vec<TrackState>,
    next_id: u64,
    last_t_us: Option<u64>,
    /// Confirmed tracks last seen within `REID_WINDOW_US` that ended: a person who comes back
    /// looking the same takes their id again.
    lost: Vec<TrackState>,
    /// Lost tracks brought back so far.
    returned: u64,
}

/// A track kept alive only by split pieces for this long (0.5 s at 30 Hz) has merged for good
/// (or was a fragment): it stops claiming a share of the blob.
const MAX_SPLIT_FRAMES: u32 = 15;
/// How far the second stage of the assignment reaches: centre to centre, in body heights.
const RECOVER_DISTANCE: f32 = 0.5;
/// How fast a track's look follows its detections' (a tenth a frame: a third of a second).
const APPEARANCE_RATE: f32 = 0.1;
/// Least colour similarity (Bhattacharyya) of a detection that brings a lost track back.
/// Measured on the concourse (seeds 4 and 11, 4 400 frame-to-frame pairs of one track and
/// 12 000 of a track and a neighbour's detection): the same person is above 0.90 in 90 % of the
/// frames (median 0.98), a neighbour in under 10 %; the distance gate does the rest.
const REID_SIMILARITY: f32 = 0.9;
/// How long a lost track can come back, µs.
const REID_WINDOW_US: u64 = 2_000_000;
const MEASUREMENT_NOISE: f64 = 4.0; // px², box centre
const ACCELERATION_NOISE: f64 = 4.0e4; // (px/s²)², people turning and stopping

impl MultiTracker {
    /// No tracks.
    pub fn new(config: TrackingConfig) -> Self {
        Self {
            config,
            tracks: Vec::new(),
            next_id: 1,
            last_t_us: None,
            lost: Vec::new(),
            returned: 0,
        }
    }

    /// Tracks that ended and were brought back under their id so far.
    pub fn returned(&self) -> u64 {
        self.returned
    }

    /// Tracks now (confirmed and tentative).
    pub fn tracks(&self) -> &[TrackState] {
        &self.tracks
    }

    /// Confirmed tracks, the ones to publish.
    pub fn confirmed(&self) -> impl Iterator<Item = &TrackState> {
        let hits = self.config.confirm_hits;
        self.tracks
            .iter()
            .filter(move |t| t.hits >= hits && t.missed == 0)
    }

    fn predict(&mut self, dt: f64) {
        let f = Matrix4::new(
            1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        );
        let (dt2, dt3, dt4) = (dt * dt, dt * dt * dt, dt * dt * dt * dt);
        let q = ACCELERATION_NOISE
            * Matrix4::new(
                dt4 / 4.0,
                0.0,
                dt3 / 2.0,
                0.0,
                0.0,
                dt4 / 4.0,
                0.0,
                dt3 / 2.0,
                dt3 / 2.0,
                0.0,
                dt2,
                0.0,
                0.0,
                dt3 / 2.0,
                0.0,
                dt2,
            );
        for t in &mut self.tracks {
            t.state = f * t.state;
            t.covariance = f * t.covariance * f.transpose() + q;
        }
    }

    /// Where people overlap in the image their events form one blob: a detection that holds the
    /// predicted centres of two or more confirmed tracks is replaced by those tracks' predicted
    /// boxes, clipped to it, so that each track keeps its own detection through the overlap.
    fn split_merged(&self, detections: &[Detection]) -> Vec<Detection> {
        let mut out = Vec::with_capacity(detections.len());
        for d in detections {
            let b = d.bbox;
            let inside: Vec<BoundingBox> = self
                .tracks
                .iter()
                .filter(|t| t.hits >= self.config.confirm_hits && t.split_streak < MAX_SPLIT_FRAMES)
                .map(|t| t.bbox())
                .filter(|p| {
                    let (cx, cy) = p.centre();
                    cx >= b.x && cx <= b.x + b.w && cy >= b.y && cy <= b.y + b.h
                })
                .collect();
            // Only blobs clearly larger than each person in them, holding people that were
            // apart (fragments of one person would otherwise keep each other alive).
            let largest = inside.iter().map(|p| p.w * p.h).fold(0.0f32, f32::max);
            let apart = inside
                .iter()
                .enumerate()
                .all(|(i, a)| inside[i + 1..].iter().all(|b| a.iou(b) < 0.2));
            if inside.len() < 2 || !apart || b.w * b.h < 1.3 * largest {
                out.push(*d);
                continue;
            }
            for p in inside {
                let x0 = p.x.max(b.x);
                let y0 = p.y.max(b.y);
                let x1 = (p.x + p.w).min(b.x + b.w);
                let y1 = (p.y + p.h).min(b.y + b.h);
                if x1 > x0 && y1 > y0 {
                    out.push(Detection {
                        bbox: BoundingBox {
                            x: x0,
                            y: y0,
                            w: x1 - x0,
                            h: y1 - y0,
                        },
                        events: d.events,
                        score: d.score,
                        split: true,
                        appearance: None,
                    });
                }
            }
        }
        out
    }

    /// Replaces the box of confirmed track `id` by a better measurement of this frame (the
    /// learned backend's), updating its filter; false when there is no such track.
    pub fn correct(&mut self, id: u64, bbox: BoundingBox, score: f32) -> bool {
        let Some(t) = self.tracks.iter_mut().find(|t| t.id == id) else {
            return false;
        };
        t.measure(&bbox);
        t.size = (bbox.w, bbox.h);
        t.observed = bbox;
        t.score = score;
        true
    }

    /// A track that lies mostly inside an older one is a fragment of the same person (a blob
    /// that fell apart for a frame): it ends, so that one person keeps one id.
    fn absorb_fragments(&mut self) {
        let boxes: Vec<(BoundingBox, u64)> =
            self.tracks.iter().map(|t| (t.observed, t.id)).collect();
        self.tracks.retain(|t| {
            let own = t.observed;
            let area = (own.w * own.h).max(1e-3);
            !boxes
                .iter()
                .any(|(other, id)| *id < t.id && own.intersection(other) / area >= 0.6)
        });
    }

    /// Second stage of the assignment, for what IoU left apart: a confirmed track that took no
    /// detection takes the nearest unassigned detection whose centre lies within half a body
    /// height of the box it last observed.
    fn recover_by_distance(
        &self,
        detections: &[Detection],
        assigned_det: &mut [Option<usize>],
        used: &mut [bool],
    ) {
        let confirm = self.config.confirm_hits;
        let mut candidates: Vec<(f32, usize, usize)> = Vec::new();
        for (ti, t) in self.tracks.iter().enumerate() {
            if assigned_det[ti].is_some() || t.hits < confirm {
                continue;
            }
            let last = t.observed;
            let (lx, ly) = last.centre();
            for (di, d) in detections.iter().enumerate() {
                if used[di] || d.split {
                    continue;
                }
                let (dx, dy) = d.bbox.centre();
                let height = last.h.max(d.bbox.h).max(1.0);
                let distance = ((dx - lx).powi(2) + (dy - ly).powi(2)).sqrt() / height;
                if distance <= RECOVER_DISTANCE {
                    candidates.push((distance, ti, di));
                }
            }
        }
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, ti, di) in candidates {
            if assigned_det[ti].is_none() && !used[di] {
                assigned_det[ti] = Some(di);
                used[di] = true;
            }
        }
    }

    /// The lost track a detection that no track took brings back: one that looks the same
    /// (colour similarity ≥ `REID_SIMILARITY`) and could have walked there since it was last
    /// seen (half a body plus a body height a second: 1.75 m/s for a person of 1.75 m), the
    /// most similar of them.
    fn returning(&self, d: &Detection, t_us: u64) -> Option<usize> {
        let look = d.appearance.as_ref()?;
        let (dx, dy) = d.bbox.centre();
        self.lost
            .iter()
            .enumerate()
            .filter_map(|(k, t)| {
                let similarity = t.appearance.as_ref()?.similarity(look);
                let unseen_s = t_us.saturating_sub(t.seen_us) as f32 * 1e-6;
                let (lx, ly) = t.observed.centre();
                let height = t.observed.h.max(d.bbox.h).max(1.0);
                let distance = ((dx - lx).powi(2) + (dy - ly).powi(2)).sqrt() / height;
                (similarity >= REID_SIMILARITY && distance <= 0.5 + unseen_s)
                    .then_some((k, similarity))
            })
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(k, _)| k)
    }

    /// Advances to the frame at `t_us` with its detections.
    pub fn update(&mut self, t_us: u64, detections: &[Detection]) {
        let dt = match self.last_t_us {
            Some(prev) if t_us > prev => (t_us - prev) as f64 * 1e-6,
            _ => 0.0,
        };
        self.last_t_us = Some(t_us);
        self.predict(dt);
        let split = self.split_merged(detections);
        let detections = &split[..];
        // Hungarian assignment maximizing IoU (scaled to integers); rows ≤ columns.
        let (nt, nd) = (self.tracks.len(), detections.len());
        let mut assigned_det: Vec<Option<usize>> = vec![None; nt];
        if nt > 0 && nd > 0 {
            let iou: Vec<Vec<i64>> = self
                .tracks
                .iter()
                .map(|t| {
                    let b = t.bbox();
                    detections
                        .iter()
                        .map(|d| (b.iou(&d.bbox) * 10_000.0) as i64)
                        .collect()
                })
                .collect();
            let transpose = nt > nd;
            let rows: Vec<Vec<i64>> = if transpose {
                (0..nd)
                    .map(|j| (0..nt).map(|i| iou[i][j]).collect())
                    .collect()
            } else {
                iou.clone()
            };
            if let Ok(weights) = Matrix::from_rows(rows) {
                let (_, assignment) = kuhn_munkres(&weights);
                for (r, &c) in assignment.iter().enumerate() {
                    let (ti, di) = if transpose { (c, r) } else { (r, c) };
                    if iou[ti][di] as f32 / 10_000.0 >= self.config.min_iou {
                        assigned_det[ti] = Some(di);
                    }
                }
            }
        }
        let mut used = vec![false; nd];
        for d in assigned_det.iter().flatten() {
            used[*d] = true;
        }
        self.recover_by_distance(detections, &mut assigned_det, &mut used);
        for (t, assigned) in self.tracks.iter_mut().zip(&assigned_det) {
            t.age += 1;
            match assigned {
                Some(di) => {
                    let d = &detections[*di];
                    t.measure(&d.bbox);
                    t.size = (
                        0.6 * t.size.0 + 0.4 * d.bbox.w,
                        0.6 * t.size.1 + 0.4 * d.bbox.h,
                    );
                    t.hits += 1;
                    t.missed = 0;
                    t.score = d.score;
                    t.observed = d.bbox;
                    t.seen_us = t_us;
                    t.split_streak = if d.split { t.split_streak + 1 } else { 0 };
                    if let Some(seen) = &d.appearance {
                        match &mut t.appearance {
                            Some(a) => a.blend(seen, APPEARANCE_RATE),
                            None => t.appearance = Some(*seen),
                        }
                    }
                }
                None => t.missed += 1,
            }
        }
        let (confirm, max_missed) = (self.config.confirm_hits, self.config.max_missed);
        let (kept, ended): (Vec<TrackState>, Vec<TrackState>) = std::mem::take(&mut self.tracks)
            .into_iter()
            .partition(|t| t.missed <= max_missed && !(t.hits < confirm && t.missed > 0));
        self.tracks = kept;
        self.lost
            .extend(ended.into_iter().filter(|t| t.hits >= confirm));
        self.lost
            .retain(|t| t_us.saturating_sub(t.seen_us) <= REID_WINDOW_US);
        self.absorb_fragments();
        for (d, used) in detections.iter().zip(used) {
            if used || d.split {
                continue;
            }
            let (cx, cy) = d.bbox.centre();
            if let Some(k) = self.returning(d, t_us) {
                let mut t = self.lost.swap_remove(k);
                t.state = Vector4::new(cx as f64, cy as f64, 0.0, 0.0);
                t.covariance = Matrix4::from_diagonal(&Vector4::new(25.0, 25.0, 1.0e4, 1.0e4));
                t.size = (d.bbox.w, d.bbox.h);
                t.missed = 0;
                t.hits += 1;
                t.score = d.score;
                t.observed = d.bbox;
                t.split_streak = 0;
                t.seen_us = t_us;
                self.tracks.push(t);
                self.returned += 1;
                continue;
            }
            self.tracks.push(TrackState {
                id: self.next_id,
                state: Vector4::new(cx as f64, cy as f64, 0.0, 0.0),
                covariance: Matrix4::from_diagonal(&Vector4::new(25.0, 25.0, 1.0e4, 1.0e4)),
                size: (d.bbox.w, d.bbox.h),
                hits: 1,
                age: 0,
                missed: 0,
                score: d.score,
                observed: d.bbox,
                split_streak: 0,
                appearance: d.appearance,
                seen_us: t_us,
            });
            self.next_id += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(x: f32, y: f32) -> Detection {
        Detection {
            bbox: BoundingBox {
                x,
                y,
                w: 20.0,
                h: 40.0,
            },
            events: 100,
            score: 1.0,
            split: false,
            appearance: None,
        }
    }

    #[test]
    fn two_crossing_walkers_keep_their_ids() {
        let mut mot = MultiTracker::new(TrackingConfig::default());
        let mut ids_at_end = Vec::new();
        for k in 0..40u64 {
            let t = k * 33_333;
            // A moves right, B moves left, on rows far enough apart to stay separable.
            let a = det(10.0 + 3.0 * k as f32, 20.0);
            let b = det(130.0 - 3.0 * k as f32, 70.0);
            let dets = if k == 15 { vec![a] } else { vec![a, b] }; // B missed once
            mot.update(t, &dets);
            if k == 39 {
                ids_at_end = mot.confirmed().map(|t| (t.id, t.bbox().y)).collect();
            }
        }
        ids_at_end.sort_by(|a, b| a.1.total_cmp(&b.1));
        assert_eq!(
            ids_at_end.iter().map(|t| t.0).collect::<Vec<_>>(),
            vec![1, 2],
            "ids kept through a miss"
        );
        let a = mot.tracks().iter().find(|t| t.id == 1).unwrap();
        assert!(
            (a.velocity().0 - 90.0).abs() < 10.0,
            "velocity {:?}",
            a.velocity()
        );
    }

    fn looking(mut d: Detection, colour: [u8; 3]) -> Detection {
        d.appearance = Appearance::of(std::iter::repeat_n(colour, 50));
        d
    }

    #[test]
    fn a_small_box_that_jumps_past_any_iou_keeps_its_id() {
        // A standing person 6 px wide whose events come from one swinging arm, then the other:
        // the box moves by its width, no IoU is left, and the centre is 0.3 heights away.
        let mut mot = MultiTracker::new(TrackingConfig::default());
        let narrow = |x: f32| Detection {
            bbox: BoundingBox {
                x,
                y: 50.0,
                w: 6.0,
                h: 20.0,
            },
            ..det(0.0, 0.0)
        };
        for k in 0..6u64 {
            mot.update(k * 33_333, &[narrow(40.0)]);
        }
        mot.update(6 * 33_333, &[narrow(46.0)]);
        let ids: Vec<u64> = mot.confirmed().map(|t| t.id).collect();
        assert_eq!(ids, vec![1]);
        assert_eq!(mot.tracks().len(), 1, "no second track was born");
    }

    #[test]
    fn a_lost_person_who_comes_back_looking_the_same_takes_their_id_again() {
        let red = [200, 40, 40];
        let run = |back_as: [u8; 3]| {
            let mut mot = MultiTracker::new(TrackingConfig::default());
            for k in 0..10u64 {
                mot.update(k * 33_333, &[looking(det(50.0, 50.0), red)]);
            }
            // Hidden for 20 frames (0.67 s): the track ends after 5.
            for k in 10..30u64 {
                mot.update(k * 33_333, &[]);
            }
            assert!(mot.tracks().is_empty());
            // Back 30 px (0.75 of a height) from where they were last seen.
            for k in 30..32u64 {
                mot.update(k * 33_333, &[looking(det(80.0, 50.0), back_as)]);
            }
            mot.confirmed().map(|t| t.id).collect::<Vec<_>>()
        };
        assert_eq!(run(red), vec![1], "the same person");
        assert_eq!(run([40, 40, 200]), vec![2], "someone else");
    }

    #[test]
    fn a_single_spurious_detection_is_never_confirmed() {
        let mut mot = MultiTracker::new(TrackingConfig::default());
        mot.update(0, &[det(50.0, 50.0)]);
        mot.update(33_333, &[]);
        mot.update(66_666, &[]);
        assert_eq!(mot.confirmed().count(), 0);
        assert!(mot.tracks().is_empty());
    }
}
