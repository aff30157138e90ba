//! Which person that the box tracks holds a querying phone (issue #22), from motion alone.
//!
//! The phone sends its recent VIO trajectory in its own odometry frame, gravity-aligned as
//! ARKit and ARCore give it (y up). Projected on the floor, that path differs from the
//! holder's floor trajectory (as the box sees it) by a 2D rigid transform only: gravity is
//! shared, so yaw and a translation are all that is unknown. Each track's trajectory is
//! sampled at the phone's times and fitted by the closed-form 2D Procrustes solution; the
//! query belongs to the best-fitting track only when
//! - the fit's residual is within the track's σ (normalized by the fit's degrees of freedom),
//! - enough motion was seen for the yaw to be known (its σ below a bound), and
//! - no second track fits as well (best against second-best ratio, and the second outside
//!   the gate): two people walking side by side are told apart by nothing but noise, and the
//!   rule refuses them rather than guess.
//!
//! A refusal names its reason, for the answer and the heartbeat.
//!
//! Owns: the fit and the accept/refuse rule. Never: images of people (motion only), IPC, or
//! the pose fusion that uses the result.

use nalgebra::{Isometry2, Rotation2, UnitQuaternion, Vector2, Vector3};

/// A phone's VIO position projected on the floor, in its odometry frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhoneSample {
    /// Time on the box clock, µs.
    pub t_us: u64,
    /// Floor-plane position in the odometry frame, m (see [`floor_of_odometry`]).
    pub floor: Vector2<f64>,
}

/// Where a tracked person stood on the floor, in the map frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackSample {
    /// Time on the box clock, µs.
    pub t_us: u64,
    /// Floor position (map x, y), m.
    pub floor: Vector2<f64>,
}

/// One track's recent floor trajectory, oldest first.
#[derive(Debug, Clone, Copy)]
pub struct TrackHistory<'a> {
    /// The tracker's id.
    pub id: u64,
    /// Samples in time order.
    pub samples: &'a [TrackSample],
    /// One σ of a floor position per axis, m (the depth stage's error).
    pub sigma_m: f64,
}

/// The floor-plane coordinates of an ARKit / ARCore odometry position (x right, y up, z
/// toward the viewer at session start): (x, −z), so that with z up the frame stays
/// right-handed, as the map's is.
pub fn floor_of_odometry(position: [f64; 3]) -> Vector2<f64> {
    Vector2::new(position[0], -position[2])
}

/// ARKit / ARCore odometry axes (x right, y up, z toward the viewer) to floor-aligned axes
/// with z up, (x, −z, y): a quarter turn about x, the turn [`floor_of_odometry`] makes.
pub fn z_up_from_odometry() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2)
}

/// An ARKit / ARCore camera's axes (x right, y up, looking along −z) from OpenCV's (x right,
/// y down, looking along +z): a half turn about x, its own inverse.
pub fn arkit_from_opencv_camera() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
}

/// Knobs of the association.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AssociationSettings {
    /// A fit is good when its normalized residual (χ per degree of freedom, square-rooted)
    /// is at most this.
    pub residual_gate: f64,
    /// A fit's RMS residual must be at most this, m, whatever the track's σ: a track far from
    /// the box, with a σ of a metre, fits anyone's path within its σ (`evsbox eval --motion`
    /// found one 2.2 m from the phone associated so), and places nobody usefully.
    pub max_residual_m: f64,
    /// The best fit's normalized residual must be this many times below the second's.
    pub ambiguity_ratio: f64,
    /// Largest σ of the fitted yaw, degrees: less motion than that fixes no orientation.
    pub max_yaw_sigma_deg: f64,
    /// Share of the phone's samples a track must cover to be compared.
    pub min_coverage: f64,
    /// Fewest samples a fit is made from.
    pub min_samples: usize,
    /// Track samples further apart than this are not interpolated across, µs.
    pub max_gap_us: u64,
    /// 1-σ of the phone against its holder's floor position, m, beside the track's own σ:
    /// the phone is held ahead of the body, whose floor position the box measures.
    pub hand_sigma_m: f64,
    /// The phone's path must leave a straight line at constant speed by at least this many
    /// σ (RMS): anyone walking straight at that pace fits a straight path, whatever their
    /// direction, as the yaw and offset are free (`evsbox eval --motion` found such walkers
    /// associated in the simulator).
    pub min_shape_sigma: f64,
}

impl Default for AssociationSettings {
    fn default() -> Self {
        Self {
            residual_gate: 2.0,
            max_residual_m: 0.5,
            ambiguity_ratio: 1.5,
            max_yaw_sigma_deg: 10.0,
            min_coverage: 0.8,
            min_samples: 10,
            max_gap_us: 500_000,
            hand_sigma_m: 0.0,
            min_shape_sigma: 2.0,
        }
    }
}

/// One track's fit to the phone's path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackFit {
    /// The track.
    pub track_id: u64,
    /// Yaw of the phone's odometry frame in the map, rad.
    pub yaw_rad: f64,
    /// Translation of the phone's odometry frame in the map (floor plane), m.
    pub translation: Vector2<f64>,
    /// RMS of the 2D residuals, m.
    pub rms_m: f64,
    /// Residual normalized by the track's σ and the fit's degrees of freedom (≈ 1 when the
    /// track is the holder and σ is right).
    pub normalized: f64,
    /// σ of the fitted yaw, rad.
    pub yaw_sigma_rad: f64,
    /// Phone samples the fit used.
    pub samples: usize,
    /// 1-σ of one floor position in the fit (the track's and the hand's), m.
    pub sigma_m: f64,
}

impl TrackFit {
    /// The map-from-odometry transform on the floor plane.
    pub fn map_from_odometry(&self) -> Isometry2<f64> {
        Isometry2::new(self.translation, self.yaw_rad)
    }
}

/// Why a query belongs to no track.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// No track covers the phone's trajectory in time (none in view, or the holder is
    /// occluded and nobody else was there).
    #[error("no track covers the phone's trajectory ({tracks} tracks in view)")]
    NoTrackOverlaps {
        /// Tracks considered.
        tracks: usize,
    },
    /// The phone moved too little for the yaw to be known.
    #[error("too little motion to fix the yaw (±{yaw_sigma_deg:.1}° from {extent_m:.2} m of motion; walk a few steps)")]
    TooLittleMotion {
        /// RMS distance of the phone's floor positions from their mean, m.
        extent_m: f64,
        /// σ of the yaw the best fit would give, degrees.
        yaw_sigma_deg: f64,
    },
    /// The phone walked straight at an even pace: every straight walker fits that.
    #[error("the phone walked too straight to tell its holder ({deviation_m:.2} m from a straight line at an even pace, {needed_m:.2} m needed; the next turn will tell)")]
    TooStraight {
        /// RMS distance of the phone's floor path from its best constant-velocity line, m.
        deviation_m: f64,
        /// What would tell people apart, m.
        needed_m: f64,
    },
    /// No track moved as the phone did.
    #[error("no track moved as the phone did (best: track {track_id}, residual {rms_m:.2} m, {normalized:.1}σ)")]
    NoFit {
        /// The best track.
        track_id: u64,
        /// Its residual, m.
        rms_m: f64,
        /// Its normalized residual.
        normalized: f64,
    },
    /// Two tracks fit about as well.
    #[error("ambiguous: tracks {best} and {second} both move as the phone did ({best_normalized:.1}σ and {second_normalized:.1}σ)")]
    Ambiguous {
        /// The best track.
        best: u64,
        /// The runner-up.
        second: u64,
        /// The best normalized residual.
        best_normalized: f64,
        /// The runner-up's.
        second_normalized: f64,
    },
}

/// The track holding the phone, or why there is none.
pub type Association = Result<TrackFit, Refusal>;

/// The floor position of `samples` at `t_us`, linearly interpolated between the two samples
/// around it when they are at most `max_gap_us` apart; None outside or across a gap.
pub fn position_at(samples: &[TrackSample], t_us: u64, max_gap_us: u64) -> Option<Vector2<f64>> {
    let after = samples.partition_point(|s| s.t_us < t_us);
    let next = samples.get(after)?;
    if next.t_us == t_us {
        return Some(next.floor);
    }
    let previous = samples.get(after.checked_sub(1)?)?;
    let span = next.t_us - previous.t_us;
    if span > max_gap_us {
        return None;
    }
    let w = (t_us - previous.t_us) as f64 / span as f64;
    Some(previous.floor * (1.0 - w) + next.floor * w)
}

/// The 2D rigid fit of `phone` onto `track` at the phone's times; None where the track does
/// not cover enough of them or its σ is unusable.
pub fn fit_track(
    phone: &[PhoneSample],
    track: &TrackHistory<'_>,
    settings: &AssociationSettings,
) -> Option<TrackFit> {
    if !(track.sigma_m.is_finite() && track.sigma_m > 0.0) {
        return None;
    }
    let sigma_m = track.sigma_m.hypot(settings.hand_sigma_m.max(0.0));
    let pairs: Vec<(Vector2<f64>, Vector2<f64>)> = phone
        .iter()
        .filter(|p| p.floor.iter().all(|v| v.is_finite()))
        .filter_map(|p| {
            position_at(track.samples, p.t_us, settings.max_gap_us)
                .filter(|b| b.iter().all(|v| v.is_finite()))
                .map(|b| (p.floor, b))
        })
        .collect();
    let n = pairs.len();
    if n < settings.min_samples.max(3) || (n as f64) < settings.min_coverage * phone.len() as f64 {
        return None;
    }
    let mean_a = pairs.iter().map(|p| p.0).sum::<Vector2<f64>>() / n as f64;
    let mean_b = pairs.iter().map(|p| p.1).sum::<Vector2<f64>>() / n as f64;
    let (mut dot, mut cross, mut spread) = (0.0, 0.0, 0.0);
    for (a, b) in &pairs {
        let (a, b) = (a - mean_a, b - mean_b);
        dot += a.dot(&b);
        cross += a.x * b.y - a.y * b.x;
        spread += a.norm_squared();
    }
    let yaw = cross.atan2(dot);
    let rotation = Rotation2::new(yaw);
    let translation = mean_b - rotation * mean_a;
    let squared: f64 = pairs
        .iter()
        .map(|(a, b)| (rotation * a + translation - b).norm_squared())
        .sum();
    // 2n residual components, 3 parameters fitted.
    let dof = (2 * n - 3) as f64;
    Some(TrackFit {
        track_id: track.id,
        yaw_rad: yaw,
        translation,
        rms_m: (squared / n as f64).sqrt(),
        normalized: (squared / dof).sqrt() / sigma_m,
        // The yaw's information is Σ|a'|²/σ² (the phone's path is far more precise over
        // seconds than the box's floor positions, so σ is the track's and the hand's).
        yaw_sigma_rad: sigma_m / spread.sqrt().max(1e-12),
        sigma_m,
        samples: n,
    })
}

/// RMS distance of the floor path from its least-squares constant-velocity line p₀ + v·t, m.
fn straight_line_deviation(phone: &[PhoneSample]) -> f64 {
    let n = phone.len();
    if n < 3 {
        return 0.0;
    }
    let t0 = phone[0].t_us;
    let ts: Vec<f64> = phone
        .iter()
        .map(|p| p.t_us.saturating_sub(t0) as f64 * 1e-6)
        .collect();
    let mean_t = ts.iter().sum::<f64>() / n as f64;
    let mean_p = phone.iter().map(|p| p.floor).sum::<Vector2<f64>>() / n as f64;
    let var_t: f64 = ts.iter().map(|t| (t - mean_t).powi(2)).sum();
    let velocity = if var_t > 0.0 {
        phone
            .iter()
            .zip(&ts)
            .map(|(p, t)| (p.floor - mean_p) * (t - mean_t))
            .sum::<Vector2<f64>>()
            / var_t
    } else {
        Vector2::zeros()
    };
    let squared: f64 = phone
        .iter()
        .zip(&ts)
        .map(|(p, t)| (p.floor - (mean_p + velocity * (t - mean_t))).norm_squared())
        .sum();
    (squared / n as f64).sqrt()
}

/// The track that holds the phone whose floor path is `phone`, among `tracks`.
pub fn associate(
    phone: &[PhoneSample],
    tracks: &[TrackHistory<'_>],
    settings: &AssociationSettings,
) -> Association {
    let mut fits: Vec<TrackFit> = tracks
        .iter()
        .filter_map(|t| fit_track(phone, t, settings))
        .collect();
    fits.sort_by(|a, b| a.normalized.total_cmp(&b.normalized));
    let Some(best) = fits.first().copied() else {
        return Err(Refusal::NoTrackOverlaps {
            tracks: tracks.len(),
        });
    };
    let yaw_sigma_deg = best.yaw_sigma_rad.to_degrees();
    // Both are finite: fits are made of finite samples with a σ above 0.
    if yaw_sigma_deg > settings.max_yaw_sigma_deg {
        let floor: Vec<Vector2<f64>> = phone.iter().map(|p| p.floor).collect();
        let mean = floor.iter().sum::<Vector2<f64>>() / floor.len().max(1) as f64;
        let extent_m = (floor.iter().map(|p| (p - mean).norm_squared()).sum::<f64>()
            / floor.len().max(1) as f64)
            .sqrt();
        return Err(Refusal::TooLittleMotion {
            extent_m,
            yaw_sigma_deg,
        });
    }
    if best.normalized > settings.residual_gate || best.rms_m > settings.max_residual_m {
        return Err(Refusal::NoFit {
            track_id: best.track_id,
            rms_m: best.rms_m,
            normalized: best.normalized,
        });
    }
    if let Some(second) = fits.get(1) {
        if second.normalized <= settings.residual_gate
            || second.normalized < settings.ambiguity_ratio * best.normalized
        {
            return Err(Refusal::Ambiguous {
                best: best.track_id,
                second: second.track_id,
                best_normalized: best.normalized,
                second_normalized: second.normalized,
            });
        }
    }
    // One good fit, and no second: still nobody else, unless the path has a shape of its own
    // (the second walker may be untracked for part of the window, or not compared at all).
    let deviation_m = straight_line_deviation(phone);
    let needed_m = settings.min_shape_sigma * best.sigma_m;
    if deviation_m < needed_m {
        return Err(Refusal::TooStraight {
            deviation_m,
            needed_m,
        });
    }
    Ok(best)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const HZ: u64 = 30;
    const STEP_US: u64 = 1_000_000 / HZ;

    /// A walker's floor path over 10 s from `start`: heading wandering at up to `turn` rad/s
    /// (at `turn_hz`), pace varying by ±`pace.0` around `speed` (at `pace.1` Hz): each person
    /// slows down and turns on their own rhythm.
    fn walk_with(
        start: Vector2<f64>,
        heading: f64,
        (turn, turn_hz): (f64, f64),
        speed: f64,
        pace: (f64, f64),
    ) -> Vec<TrackSample> {
        let mut p = start;
        let mut h = heading;
        (0..10 * HZ)
            .map(|k| {
                let s = TrackSample {
                    t_us: 1_000_000 + k * STEP_US,
                    floor: p,
                };
                let t = k as f64 / HZ as f64;
                h += turn * (std::f64::consts::TAU * turn_hz * t).sin() / HZ as f64;
                let v = speed * (1.0 + pace.0 * (std::f64::consts::TAU * pace.1 * t).sin());
                p += Vector2::new(h.cos(), h.sin()) * v / HZ as f64;
                s
            })
            .collect()
    }

    fn walk(start: Vector2<f64>, heading: f64, turn: f64, speed: f64) -> Vec<TrackSample> {
        walk_with(start, heading, (turn, 0.25), speed, (0.0, 0.0))
    }

    /// What the box measures of a true path: each sample off by σ per axis.
    fn observed(truth: &[TrackSample], sigma: f64, rng: &mut ChaCha8Rng) -> Vec<TrackSample> {
        let mut gauss = || {
            // Box–Muller.
            let (u, v): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        truth
            .iter()
            .map(|s| TrackSample {
                t_us: s.t_us,
                floor: s.floor + Vector2::new(gauss(), gauss()) * sigma,
            })
            .collect()
    }

    /// The phone's VIO of the holder's true path: in an odometry frame at `odometry_in_map`,
    /// every third box sample (10 Hz, 100 samples, as an app would send).
    fn vio(truth: &[TrackSample], odometry_in_map: Isometry2<f64>) -> Vec<PhoneSample> {
        let odometry_from_map = odometry_in_map.inverse();
        truth
            .iter()
            .step_by(3)
            .map(|s| PhoneSample {
                t_us: s.t_us + 7_000, // not on the box's sample times
                floor: (odometry_from_map * nalgebra::Point2::from(s.floor)).coords,
            })
            .collect()
    }

    fn histories(tracks: &[Vec<TrackSample>], sigma: f64) -> Vec<TrackHistory<'_>> {
        tracks
            .iter()
            .enumerate()
            .map(|(i, samples)| TrackHistory {
                id: 100 + i as u64,
                samples,
                sigma_m: sigma,
            })
            .collect()
    }

    #[test]
    fn among_walkers_the_holder_is_found_or_refused_never_mistaken() {
        // 100 scenes of six people walking at random, one holding the phone. Two walkers
        // moving alike (straight, at one pace) are the same path up to a rigid transform, so
        // motion alone cannot tell them apart: those scenes must be refused, never guessed.
        let sigma = 0.15;
        let (mut accepted, mut refused, mut wrong) = (0, 0, 0);
        for seed in 0..100u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let truths: Vec<Vec<TrackSample>> = (0..6)
                .map(|_| {
                    walk_with(
                        Vector2::new(rng.random_range(-8.0..8.0), rng.random_range(-5.0..5.0)),
                        rng.random_range(-3.0..3.0),
                        (rng.random_range(-1.5..1.5), rng.random_range(0.05..0.4)),
                        rng.random_range(0.6..1.4),
                        (rng.random_range(0.0..0.5), rng.random_range(0.05..0.4)),
                    )
                })
                .collect();
            let holder = rng.random_range(0..truths.len());
            let yaw = rng.random_range(-3.1..3.1);
            let odometry_in_map = Isometry2::new(Vector2::new(2.0, -1.0), yaw);
            let phone = vio(&truths[holder], odometry_in_map);
            let seen: Vec<Vec<TrackSample>> = truths
                .iter()
                .map(|t| observed(t, sigma, &mut rng))
                .collect();
            let fit = match associate(
                &phone,
                &histories(&seen, sigma),
                &AssociationSettings::default(),
            ) {
                Ok(fit) => fit,
                Err(Refusal::Ambiguous { .. } | Refusal::TooStraight { .. }) => {
                    refused += 1;
                    continue;
                }
                Err(e) => panic!("seed {seed}: {e}"),
            };
            if fit.track_id != 100 + holder as u64 {
                wrong += 1;
                continue;
            }
            accepted += 1;
            assert!(fit.normalized < 1.3, "seed {seed}: {fit:?}");
            let yaw_error = Rotation2::new(fit.yaw_rad - yaw).angle().abs();
            assert!(yaw_error < 4.0 * fit.yaw_sigma_rad, "seed {seed}: {fit:?}");
            // The phone's position now, from the box's track and the fit, within the box's
            // noise (the fit averages it over the path).
            let now = phone.last().unwrap();
            let placed = fit.map_from_odometry() * nalgebra::Point2::from(now.floor);
            let truth = position_at(&truths[holder], now.t_us, 100_000).unwrap();
            assert!((placed.coords - truth).norm() < 2.0 * sigma, "seed {seed}");
        }
        // Measured: 60 associated, 40 refused, 0 wrong (84, 16, 0 before paths too straight
        // to tell were refused: walkers untracked for part of the window are not compared,
        // and any straight one of them would fit a straight path).
        eprintln!("{accepted} associated, {refused} refused, {wrong} wrong");
        assert_eq!(wrong, 0);
        assert!(accepted >= 55, "{accepted} of 100 associated");
    }

    #[test]
    fn two_people_walking_side_by_side_are_refused_as_ambiguous() {
        let sigma = 0.15;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // Curving enough for the shape to tell walkers apart.
        let left = walk(Vector2::new(0.0, 0.0), 0.0, 1.5, 1.1);
        // One metre to the side, in step: the same path shifted, which a rigid fit absorbs.
        let right: Vec<TrackSample> = left
            .iter()
            .map(|s| TrackSample {
                t_us: s.t_us,
                floor: s.floor + Vector2::new(0.0, 1.0),
            })
            .collect();
        let phone = vio(&left, Isometry2::new(Vector2::new(-3.0, 4.0), -0.4));
        let seen = vec![
            observed(&left, sigma, &mut rng),
            observed(&right, sigma, &mut rng),
        ];
        let answer = associate(
            &phone,
            &histories(&seen, sigma),
            &AssociationSettings::default(),
        );
        assert!(
            matches!(answer, Err(Refusal::Ambiguous { .. })),
            "{answer:?}"
        );
        // Once they part (one turns off), the holder is told apart.
        let turning = walk(Vector2::new(0.0, 1.0), 0.0, 2.5, 1.1);
        let seen = vec![
            observed(&left, sigma, &mut rng),
            observed(&turning, sigma, &mut rng),
        ];
        let fit = associate(
            &phone,
            &histories(&seen, sigma),
            &AssociationSettings::default(),
        )
        .unwrap();
        assert_eq!(fit.track_id, 100);
    }

    #[test]
    fn a_phone_that_stands_still_fixes_no_yaw() {
        let sigma = 0.15;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let standing = walk(Vector2::new(1.0, 1.0), 0.0, 0.0, 0.01);
        let phone = vio(&standing, Isometry2::identity());
        let seen = vec![observed(&standing, sigma, &mut rng)];
        let answer = associate(
            &phone,
            &histories(&seen, sigma),
            &AssociationSettings::default(),
        );
        assert!(
            matches!(answer, Err(Refusal::TooLittleMotion { .. })),
            "{answer:?}"
        );
        assert!(answer.unwrap_err().to_string().contains("walk a few steps"));
    }

    #[test]
    fn an_occluded_holder_is_nobody_and_no_overlap_is_said() {
        let sigma = 0.15;
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let holder = walk(Vector2::new(0.0, 0.0), 0.3, 1.0, 1.0);
        let others = [
            walk(Vector2::new(5.0, 0.0), 2.0, -1.0, 0.9),
            walk(Vector2::new(-4.0, 3.0), -1.0, 0.5, 1.2),
        ];
        let phone = vio(&holder, Isometry2::new(Vector2::new(1.0, 1.0), 0.5));
        let seen: Vec<Vec<TrackSample>> = others
            .iter()
            .map(|t| observed(t, sigma, &mut rng))
            .collect();
        let answer = associate(
            &phone,
            &histories(&seen, sigma),
            &AssociationSettings::default(),
        );
        assert!(matches!(answer, Err(Refusal::NoFit { .. })), "{answer:?}");
        // Tracks from another time span (or none) are not compared at all.
        let later: Vec<TrackSample> = holder
            .iter()
            .map(|s| TrackSample {
                t_us: s.t_us + 60_000_000,
                floor: s.floor,
            })
            .collect();
        let histories = [TrackHistory {
            id: 1,
            samples: &later,
            sigma_m: sigma,
        }];
        assert_eq!(
            associate(&phone, &histories, &AssociationSettings::default()),
            Err(Refusal::NoTrackOverlaps { tracks: 1 })
        );
        assert_eq!(
            associate(&phone, &[], &AssociationSettings::default()),
            Err(Refusal::NoTrackOverlaps { tracks: 0 })
        );
    }

    #[test]
    fn untrusted_numbers_are_skipped_never_a_panic() {
        let holder = walk(Vector2::new(0.0, 0.0), 0.3, 1.0, 1.0);
        let mut phone = vio(&holder, Isometry2::identity());
        phone[3].floor.x = f64::NAN;
        let mut broken = holder.clone();
        broken[10].floor.y = f64::INFINITY;
        for sigma in [0.0, f64::NAN, -1.0, 0.1] {
            let histories = [TrackHistory {
                id: 1,
                samples: &broken,
                sigma_m: sigma,
            }];
            let answer = associate(&phone, &histories, &AssociationSettings::default());
            if sigma == 0.1 {
                assert!(answer.is_ok(), "{answer:?}");
            } else {
                assert_eq!(answer, Err(Refusal::NoTrackOverlaps { tracks: 1 }));
            }
        }
        assert!(associate(&[], &[], &AssociationSettings::default()).is_err());
    }

    #[test]
    fn interpolation_stops_at_gaps_and_the_ends() {
        let samples = [
            TrackSample {
                t_us: 100,
                floor: Vector2::new(0.0, 0.0),
            },
            TrackSample {
                t_us: 200,
                floor: Vector2::new(1.0, 2.0),
            },
            TrackSample {
                t_us: 10_000,
                floor: Vector2::new(5.0, 5.0),
            },
        ];
        assert_eq!(
            position_at(&samples, 150, 500),
            Some(Vector2::new(0.5, 1.0))
        );
        assert_eq!(
            position_at(&samples, 200, 500),
            Some(Vector2::new(1.0, 2.0))
        );
        assert_eq!(position_at(&samples, 5_000, 500), None, "across a gap");
        assert_eq!(position_at(&samples, 50, 500), None, "before the first");
        assert_eq!(position_at(&samples, 20_000, 500), None, "after the last");
        assert_eq!(floor_of_odometry([1.0, 1.6, 2.0]), Vector2::new(1.0, -2.0));
    }
}
