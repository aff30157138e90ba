//! The holder association as the optimizer runs it (issue #22): the tracked people's floor
//! positions that the mapserver publishes, kept over the last seconds, and a query's motion
//! turned into a [`HolderReply`] by `evsbox_vision::holder`'s rule.
//!
//! This stage reports which person holds the phone; the pose fusion does not use it yet.
//!
//! Owns: the bounded per-track history and the reply. Never: IPC, images of people, the fit
//! itself (`evsbox_vision::holder`).

use std::collections::{BTreeMap, VecDeque};

use nalgebra::Vector2;

use evsbox_schemas::fixed_str::FixedStr;
use evsbox_schemas::gateway_to_optimizer::{HolderReply, HolderStatus, PhoneMotion};
use evsbox_schemas::optimizer_to_mapserver::TrackFloor;
use evsbox_vision::holder::{
    associate, floor_of_odometry, position_at, AssociationSettings, PhoneSample, TrackHistory,
    TrackSample,
};

/// Samples kept per track at most, whatever the rate (12 s at 30 Hz is 360).
const MAX_SAMPLES_PER_TRACK: usize = 1024;

struct TrackPath {
    samples: VecDeque<TrackSample>,
    sigma_m: f64,
}

/// The recent floor paths of the tracked people, bounded in time, tracks and samples.
pub struct TrackFloorHistory {
    window_us: u64,
    max_tracks: usize,
    tracks: BTreeMap<u64, TrackPath>,
    /// Samples refused: non-finite, or not after the track's newest.
    pub refused: u64,
}

impl TrackFloorHistory {
    /// A history of the last `window_us` of at most `max_tracks` tracks.
    pub fn new(window_us: u64, max_tracks: usize) -> Self {
        Self {
            window_us,
            max_tracks,
            tracks: BTreeMap::new(),
            refused: 0,
        }
    }

    /// Tracks held.
    pub fn tracks(&self) -> usize {
        self.tracks.len()
    }

    /// Samples held over all tracks.
    pub fn samples(&self) -> usize {
        self.tracks.values().map(|t| t.samples.len()).sum()
    }

    /// Takes one frame's floor positions.
    pub fn push(&mut self, t_us: u64, floors: &[TrackFloor]) {
        for f in floors {
            if !(f.floor.iter().all(|v| v.is_finite()) && f.sigma_m.is_finite() && f.sigma_m > 0.0)
            {
                self.refused += 1;
                continue;
            }
            if !self.tracks.contains_key(&f.track_id) && self.tracks.len() >= self.max_tracks {
                // Room for a new track: the one seen longest ago goes.
                let stalest = self
                    .tracks
                    .iter()
                    .min_by_key(|(_, p)| p.samples.back().map_or(0, |s| s.t_us))
                    .map(|(&id, _)| id);
                if let Some(id) = stalest {
                    self.tracks.remove(&id);
                }
            }
            let path = self.tracks.entry(f.track_id).or_insert(TrackPath {
                samples: VecDeque::new(),
                sigma_m: f.sigma_m,
            });
            if path.samples.back().is_some_and(|s| s.t_us >= t_us) {
                self.refused += 1;
                continue;
            }
            path.samples.push_back(TrackSample {
                t_us,
                floor: Vector2::new(f.floor[0], f.floor[1]),
            });
            // The latest σ: the depth's error changes with distance as the person walks.
            path.sigma_m = f.sigma_m;
            if path.samples.len() > MAX_SAMPLES_PER_TRACK {
                path.samples.pop_front();
            }
        }
        let oldest = t_us.saturating_sub(self.window_us);
        self.tracks.retain(|_, path| {
            while path.samples.front().is_some_and(|s| s.t_us < oldest) {
                path.samples.pop_front();
            }
            !path.samples.is_empty()
        });
    }

    /// Which track holds the phone that moved as `motion` says, for a query at `t_us` (0:
    /// the motion's last sample).
    pub fn associate(
        &mut self,
        motion: &PhoneMotion,
        t_us: u64,
        settings: &AssociationSettings,
    ) -> HolderReply {
        let mut reply = HolderReply::default();
        let samples = motion.samples();
        if samples.is_empty() {
            return reply;
        }
        let phone: Vec<PhoneSample> = samples
            .iter()
            .map(|s| PhoneSample {
                t_us: s.t_us,
                floor: floor_of_odometry(s.position),
            })
            .collect();
        let histories: Vec<TrackHistory> = self
            .tracks
            .iter_mut()
            .map(|(&id, path)| TrackHistory {
                id,
                sigma_m: path.sigma_m,
                samples: path.samples.make_contiguous(),
            })
            .collect();
        match associate(&phone, &histories, settings) {
            Ok(fit) => {
                let at = if t_us == 0 {
                    phone.last().map_or(0, |p| p.t_us)
                } else {
                    t_us
                };
                let track = histories
                    .iter()
                    .find(|h| h.id == fit.track_id)
                    .map(|h| h.samples)
                    .unwrap_or_default();
                // The track at the query time, else its newest position.
                let floor = position_at(track, at, settings.max_gap_us)
                    .or_else(|| track.last().map(|s| s.floor))
                    .unwrap_or_default();
                reply.status = HolderStatus::Associated as u32;
                reply.track_id = fit.track_id;
                reply.yaw_rad = fit.yaw_rad;
                reply.yaw_sigma_rad = fit.yaw_sigma_rad;
                reply.residual_m = fit.rms_m;
                reply.floor = [floor.x, floor.y];
            }
            Err(refusal) => {
                reply.status = HolderStatus::Refused as u32;
                reply.reason = FixedStr::new(&refusal.to_string());
            }
        }
        reply
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::gateway_to_optimizer::{MotionSample, MAX_MOTION_SAMPLES};

    fn floor(track_id: u64, x: f64, y: f64) -> TrackFloor {
        TrackFloor {
            track_id,
            floor: [x, y],
            sigma_m: 0.1,
        }
    }

    /// A walker's map position at time `t` s: a curve no other walker follows.
    fn walker(k: u64, t: f64) -> (f64, f64) {
        let k = k as f64;
        (
            k * 3.0 + t * 0.8,
            (t * (0.5 + 0.3 * k)).sin() * (1.0 + k) + t * 0.2 * k,
        )
    }

    #[test]
    fn the_phone_walking_a_tracks_path_is_associated_with_that_track() {
        let mut history = TrackFloorHistory::new(12_000_000, 16);
        for frame in 0..300u64 {
            let t = frame as f64 / 30.0;
            let floors: Vec<TrackFloor> = (0..4)
                .map(|k| {
                    let (x, y) = walker(k, t);
                    floor(10 + k, x, y)
                })
                .collect();
            history.push(frame * 33_333, &floors);
        }
        assert_eq!(history.tracks(), 4);
        // The phone held by walker 2, in an odometry frame turned by 90° (map x → odometry
        // −z, map y → odometry x) and offset: floor_of_odometry gives (x, −z).
        let mut motion = PhoneMotion {
            count: 0,
            reserved: 0,
            samples: [MotionSample::default(); MAX_MOTION_SAMPLES],
        };
        for (i, s) in motion.samples.iter_mut().take(95).enumerate() {
            let t_us = 500_000 + i as u64 * 100_000;
            let (x, y) = walker(2, t_us as f64 / 1e6);
            // Odometry floor (u, v) = R(−90°)·(x, y) + (5, 1): (y + 5, −x + 1) = (x_o, −z_o).
            s.t_us = t_us;
            s.position = [y + 5.0, 1.5, -(-x + 1.0)];
            s.orientation = [1.0, 0.0, 0.0, 0.0];
        }
        let settings = AssociationSettings::default();
        assert_eq!(
            history.associate(&motion, 0, &settings).status,
            HolderStatus::NotAsked as u32
        );
        motion.count = 95;
        let reply = history.associate(&motion, 9_900_000, &settings);
        assert_eq!(
            reply.status,
            HolderStatus::Associated as u32,
            "{}",
            reply.reason.as_str()
        );
        assert_eq!(reply.track_id, 12);
        // Exact but for the linear interpolation of the 30 Hz track at the phone's times.
        let yaw_error = (reply.yaw_rad - std::f64::consts::FRAC_PI_2).abs();
        assert!(
            yaw_error < 0.2f64.to_radians(),
            "{}°",
            yaw_error.to_degrees()
        );
        let (x, y) = walker(2, 9.9);
        assert!((reply.floor[0] - x).abs() < 0.05 && (reply.floor[1] - y).abs() < 0.05);
        // Nobody walks like a phone that stands still: refused, with the reason.
        for s in motion.samples.iter_mut() {
            s.position = [0.0, 1.5, 0.0];
        }
        let reply = history.associate(&motion, 0, &settings);
        assert_eq!(reply.status, HolderStatus::Refused as u32);
        assert!(
            reply.reason.as_str().contains("motion"),
            "{}",
            reply.reason.as_str()
        );
    }

    #[test]
    fn the_history_stays_bounded_and_refuses_bad_samples() {
        let mut history = TrackFloorHistory::new(1_000_000, 3);
        for frame in 0..100u64 {
            let floors: Vec<TrackFloor> = (0..5).map(|k| floor(frame % 7 + k, 0.0, 0.0)).collect();
            history.push(frame * 33_333, &floors);
        }
        assert!(history.tracks() <= 3);
        assert!(history.samples() <= 3 * 31, "{}", history.samples());
        let refused = history.refused;
        history.push(
            5_000_000,
            &[
                floor(1, f64::NAN, 0.0),
                TrackFloor {
                    sigma_m: 0.0,
                    ..floor(1, 0.0, 0.0)
                },
            ],
        );
        assert_eq!(history.refused, refused + 2);
        // A sample not after the track's newest is refused, and the window moves on.
        history.push(6_000_000, &[floor(9, 1.0, 1.0)]);
        history.push(6_000_000, &[floor(9, 2.0, 2.0)]);
        assert_eq!(history.refused, refused + 3);
        assert_eq!((history.tracks(), history.samples()), (1, 1));
    }
}
