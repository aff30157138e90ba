//! The holder association as the optimizer runs it (issue #22): the tracked people's floor
//! positions that the mapserver publishes, kept over the last seconds, and a query's motion
//! turned into a [`HolderReply`] by `evsbox_vision::holder`'s rule.
//!
//! An associated holder becomes a pose prior ([`holder_prior`]): the track's floor position
//! at the query time at a phone's height, and the orientation of the phone's VIO turned by the
//! fitted yaw of its odometry frame. `lib.rs` gates the map's answer with it, matches near it,
//! and places by it a query the map cannot place.
//!
//! Owns: the bounded per-track history, the reply and the prior it makes. Never: IPC, images
//! of people, the fit itself (`evsbox_vision::holder`).

use std::collections::{BTreeMap, VecDeque};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector2, Vector3};
use serde::Deserialize;

use crate::prior::{Prior, PriorSource};
use evsbox_schemas::fixed_str::FixedStr;
use evsbox_schemas::gateway_to_optimizer::{HolderReply, HolderStatus, PhoneMotion};
use evsbox_schemas::optimizer_to_mapserver::TrackFloor;
use evsbox_vision::holder::{
    arkit_from_opencv_camera, associate, floor_of_odometry, position_at, z_up_from_odometry,
    AssociationSettings, PhoneSample, TrackHistory, TrackSample,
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

    /// The track nearest `floor` at `t_us` (its newest sample at most 0.5 s older), with the
    /// distance: where the evaluation checks whether the holder was tracked at all.
    pub fn nearest(&self, floor: [f64; 2], t_us: u64) -> Option<(u64, f64)> {
        let floor = Vector2::new(floor[0], floor[1]);
        self.tracks
            .iter()
            .filter_map(|(&id, path)| {
                let newest = path.samples.back()?;
                (t_us.saturating_sub(newest.t_us) <= 500_000)
                    .then(|| (id, (newest.floor - floor).norm()))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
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
    /// the motion's last sample). With an `anchor` (the phone's own prior), only the tracks
    /// that stand where the prior allows at that time are compared.
    pub fn associate(
        &mut self,
        motion: &PhoneMotion,
        t_us: u64,
        settings: &AssociationSettings,
        anchor: Option<&FloorAnchor>,
    ) -> HolderReply {
        let mut reply = HolderReply::default();
        let samples = motion.samples();
        if samples.is_empty() {
            return reply;
        }
        let at = if t_us == 0 {
            samples.last().map_or(0, |s| s.t_us)
        } else {
            t_us
        };
        let phone: Vec<PhoneSample> = samples
            .iter()
            .map(|s| PhoneSample {
                t_us: s.t_us,
                floor: floor_of_odometry(s.position),
            })
            .collect();
        let mut histories: Vec<TrackHistory> = self
            .tracks
            .iter_mut()
            .map(|(&id, path)| TrackHistory {
                id,
                sigma_m: path.sigma_m,
                samples: path.samples.make_contiguous(),
            })
            .collect();
        // The fit leaves the translation free, so any walker whose path has the phone's shape
        // fits, however far away (issue #22's hazard: one 6 m off was associated in a
        // simulated session). The phone's prior says where it can be.
        if let Some(anchor) = anchor {
            let compared = histories.len();
            let mut nearest = f64::INFINITY;
            histories.retain(|h| {
                let Some(floor) = position_at(h.samples, at, settings.max_gap_us)
                    .or_else(|| h.samples.last().map(|s| s.floor))
                else {
                    return false;
                };
                let distance = (floor - Vector2::from(anchor.floor)).norm();
                nearest = nearest.min(distance);
                let sigma = (anchor.sigma_m.powi(2) + h.sigma_m.powi(2)).sqrt();
                distance <= anchor.gate_sigma * sigma
            });
            if histories.is_empty() && compared > 0 {
                reply.status = HolderStatus::Refused as u32;
                reply.reason = FixedStr::new(&format!(
                    "no tracked person within {:.0} σ of the phone's prior (nearest {nearest:.1} m)",
                    anchor.gate_sigma
                ));
                return reply;
            }
        }
        match associate(&phone, &histories, settings) {
            Ok(fit) => {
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

/// Where the phone's own prior puts it on the floor: the association compares only the
/// tracks within `gate_sigma` combined σ of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloorAnchor {
    /// Map x, y, m.
    pub floor: [f64; 2],
    /// The prior's 1-σ position, m.
    pub sigma_m: f64,
    /// How many combined σ (the prior's and the track's) a track may stand from it.
    pub gate_sigma: f64,
}

impl FloorAnchor {
    /// The anchor of a request's prior, under `[optimizer] prior_gate_sigma` and the σ a
    /// prior without one gets; None without a prior, or with priors turned off.
    pub fn of_request(
        prior: &evsbox_schemas::gateway_to_optimizer::PosePrior,
        settings: &crate::prior::PriorSettings,
    ) -> Option<Self> {
        if prior.valid != 1 || settings.gate_sigma <= 0.0 {
            return None;
        }
        let [x, y, _] = prior.position;
        let sigma_m = if prior.sigma_position_m > 0.0 {
            prior.sigma_position_m
        } else {
            settings.default_sigma_position_m
        };
        (x.is_finite() && y.is_finite() && sigma_m.is_finite()).then_some(Self {
            floor: [x, y],
            sigma_m,
            gate_sigma: settings.gate_sigma,
        })
    }
}

/// What the optimizer does with an associated holder (`[optimizer] holder_use`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HolderUse {
    /// Reported in the answer only.
    Off,
    /// A prior like the phone's: the map's answer must agree with it, and a query the map
    /// alone cannot place is matched again near it.
    Gate,
    /// As `gate`, and a query the map cannot place at all is placed by the track, with the
    /// track's larger accuracy.
    #[default]
    Place,
}

/// How a holder's track becomes a prior (`[optimizer] holder_*` keys).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HolderPriorSettings {
    /// What the track is used for.
    pub use_track: HolderUse,
    /// Height of a held phone above the floor (map z = 0), m: VIO knows heights only from
    /// where its session started.
    pub phone_height_m: f64,
    /// 1-σ of where the phone is against the track's floor position, m: a hand is up to an
    /// arm's length from the body's middle and 1.0–1.6 m above the floor.
    pub hand_sigma_m: f64,
    /// 1-σ of the VIO's tilt (its gravity), degrees; the yaw's σ comes from the fit.
    pub tilt_sigma_deg: f64,
}

impl Default for HolderPriorSettings {
    fn default() -> Self {
        Self {
            use_track: HolderUse::Place,
            phone_height_m: 1.3,
            hand_sigma_m: 0.4,
            tilt_sigma_deg: 3.0,
        }
    }
}

/// The phone's pose prior from its associated holder: camera (OpenCV axes: x right, y down,
/// z forward) to map. None unless `holder` is associated, the settings use the track, and the
/// motion has an orientation near the query time.
pub fn holder_prior(
    holder: &HolderReply,
    motion: &PhoneMotion,
    t_us: u64,
    settings: &HolderPriorSettings,
) -> Option<Prior> {
    if holder.status != HolderStatus::Associated as u32 || settings.use_track == HolderUse::Off {
        return None;
    }
    let samples = motion.samples();
    let at = if t_us == 0 {
        samples.last()?.t_us
    } else {
        t_us
    };
    // The VIO sample nearest the query: a phone turns less in 50 ms than the yaw's σ.
    let nearest = samples.iter().min_by_key(|s| s.t_us.abs_diff(at))?;
    let [w, x, y, z] = nearest.orientation;
    let q = Quaternion::new(w, x, y, z);
    if !(q.norm() > 1e-6 && q.coords.iter().all(|v| v.is_finite())) {
        return None;
    }
    let odometry_from_phone_camera = UnitQuaternion::from_quaternion(q);
    // ARKit's camera looks along its −z with y up; the map's cameras look along +z, y down.
    // ARKit's camera looks along its −z with y up; the map's cameras look along +z, y down.
    let map_from_odometry =
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), holder.yaw_rad) * z_up_from_odometry();
    let rotation = map_from_odometry * odometry_from_phone_camera * arkit_from_opencv_camera();
    let position = Vector3::new(holder.floor[0], holder.floor[1], settings.phone_height_m);
    if !position.iter().all(|v| v.is_finite()) || !holder.yaw_sigma_rad.is_finite() {
        return None;
    }
    Some(Prior {
        source: PriorSource::HolderTrack(holder.track_id),
        world_from_camera: Isometry3::from_parts(Translation3::from(position), rotation),
        sigma_position_m: settings.hand_sigma_m.hypot(holder.residual_m.max(0.0)),
        sigma_orientation_deg: settings
            .tilt_sigma_deg
            .hypot(holder.yaw_sigma_rad.to_degrees()),
    })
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
            history.associate(&motion, 0, &settings, None).status,
            HolderStatus::NotAsked as u32
        );
        motion.count = 95;
        let reply = history.associate(&motion, 9_900_000, &settings, None);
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
        // The phone's own prior says where it can be: at walker 2, the same answer; at walker
        // 0, six metres off, walker 2 is not compared and walker 0 does not fit; where nobody
        // walks, refused with the reason.
        let anchor = |(x, y): (f64, f64)| FloorAnchor {
            floor: [x, y],
            sigma_m: 0.3,
            gate_sigma: 3.0,
        };
        let near = history.associate(&motion, 9_900_000, &settings, Some(&anchor((x, y))));
        assert_eq!(
            (near.status, near.track_id),
            (HolderStatus::Associated as u32, 12)
        );
        let far = history.associate(&motion, 9_900_000, &settings, Some(&anchor(walker(0, 9.9))));
        assert_eq!(
            far.status,
            HolderStatus::Refused as u32,
            "{}",
            far.reason.as_str()
        );
        let nobody = history.associate(&motion, 9_900_000, &settings, Some(&anchor((-50.0, 0.0))));
        assert_eq!(nobody.status, HolderStatus::Refused as u32);
        assert!(
            nobody.reason.as_str().contains("prior"),
            "{}",
            nobody.reason.as_str()
        );
        let prior = |valid: u32, sigma: f64| evsbox_schemas::gateway_to_optimizer::PosePrior {
            valid,
            reserved: 0,
            position: [1.0, 2.0, 1.4],
            orientation: [1.0, 0.0, 0.0, 0.0],
            sigma_position_m: sigma,
            sigma_orientation_deg: 5.0,
        };
        let priors = crate::prior::PriorSettings {
            gate_sigma: 3.0,
            default_sigma_position_m: 0.5,
            default_sigma_orientation_deg: 10.0,
        };
        let from_request = FloorAnchor::of_request(&prior(1, 0.0), &priors).unwrap();
        assert_eq!(
            (from_request.floor, from_request.sigma_m),
            ([1.0, 2.0], 0.5)
        );
        assert!(FloorAnchor::of_request(&prior(0, 0.2), &priors).is_none());
        let off = crate::prior::PriorSettings {
            gate_sigma: 0.0,
            ..priors
        };
        assert!(FloorAnchor::of_request(&prior(1, 0.2), &off).is_none());
        // Nobody walks like a phone that stands still: refused, with the reason.
        for s in motion.samples.iter_mut() {
            s.position = [0.0, 1.5, 0.0];
        }
        let reply = history.associate(&motion, 0, &settings, None);
        assert_eq!(reply.status, HolderStatus::Refused as u32);
        assert!(
            reply.reason.as_str().contains("motion"),
            "{}",
            reply.reason.as_str()
        );
    }

    #[test]
    fn an_associated_holder_is_a_prior_at_the_tracks_floor_facing_as_the_vio_turned_by_the_yaw() {
        let mut motion = PhoneMotion {
            count: 2,
            reserved: 0,
            samples: [MotionSample::default(); MAX_MOTION_SAMPLES],
        };
        // ARKit's identity: the camera looks along the odometry's −z, the floor's +v.
        motion.samples[0].t_us = 1_000_000;
        motion.samples[0].orientation = [0.0, 0.0, 1.0, 0.0]; // turned away: not the nearest
        motion.samples[1].t_us = 2_000_000;
        motion.samples[1].orientation = [1.0, 0.0, 0.0, 0.0];
        let mut holder = HolderReply {
            status: HolderStatus::Associated as u32,
            track_id: 7,
            yaw_rad: std::f64::consts::FRAC_PI_2,
            yaw_sigma_rad: 4f64.to_radians(),
            residual_m: 0.3,
            floor: [2.0, -1.0],
            ..HolderReply::default()
        };
        let settings = HolderPriorSettings::default();
        let prior = holder_prior(&holder, &motion, 1_900_000, &settings).unwrap();
        assert_eq!(prior.source, PriorSource::HolderTrack(7));
        assert_eq!(
            prior.world_from_camera.translation.vector,
            Vector3::new(2.0, -1.0, 1.3)
        );
        // Odometry floor +v is map +y before the yaw; turned 90° it is map −x. The camera's
        // forward (+z) points there, level, and its down (+y) is the map's −z.
        let forward = prior.world_from_camera.rotation * Vector3::z();
        let down = prior.world_from_camera.rotation * Vector3::y();
        assert!(
            (forward - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-9,
            "{forward}"
        );
        assert!(
            (down - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-9,
            "{down}"
        );
        assert!((prior.sigma_position_m - 0.5).abs() < 1e-9);
        assert!((prior.sigma_orientation_deg - 5.0).abs() < 1e-9);
        // Not associated, not used, or no orientation: no prior.
        let off = HolderPriorSettings {
            use_track: HolderUse::Off,
            ..settings
        };
        assert!(holder_prior(&holder, &motion, 0, &off).is_none());
        motion.samples[1].orientation = [0.0; 4];
        assert!(holder_prior(&holder, &motion, 0, &settings).is_none());
        holder.status = HolderStatus::Refused as u32;
        assert!(holder_prior(&holder, &motion, 1_000_000, &settings).is_none());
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
