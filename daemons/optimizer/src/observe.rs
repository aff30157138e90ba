//! Which localized queries the lifelong map may learn from (issue #23), and what of them it
//! keeps: the query's keypoints, descriptors, camera and pose — never its image.
//!
//! A query is kept only when all of these hold: its device may contribute (a per-token flag,
//! off unless an operator turned it on), it was placed from the static map (not by the box's
//! track of its holder, which is the box's knowledge, not the map's), with a claimed position
//! σ at most `max_sigma_m` and at least `min_inliers` static inliers, and — where it sent a
//! prior or the box tracks its holder — that prior admitted it (`localize` refuses the rest).
//! Per-device quotas and the retention limit are the observation store's (`[optimizer]
//! observations_per_device`, `evsbox map refresh --retention-days`).
//!
//! Owns: the gate and the conversion. Never: files (the daemon writes them with
//! `evsbox_static_map::observation::store`) or the refresh itself.

use evsbox_static_map::model::Appearance;
use evsbox_static_map::refresh::MapObservation;
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::Features;
use nalgebra::Point2;

use crate::localize::Localization;

/// The gate's thresholds (`[optimizer] observe_*`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObserveSettings {
    /// Largest claimed position σ of a kept query, m.
    pub max_sigma_m: f64,
    /// Fewest static inliers of a kept query.
    pub min_inliers: usize,
}

impl Default for ObserveSettings {
    fn default() -> Self {
        Self {
            max_sigma_m: 0.02,
            min_inliers: 30,
        }
    }
}

/// Why a localized query was not kept (for the heartbeat's counters).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NotKept {
    /// Its device is not allowed to contribute.
    DeviceNotAllowed,
    /// Placed by the box's track, not the map.
    NotFromTheMap,
    /// Its claimed σ is too large.
    TooUncertain,
    /// Too few static inliers.
    TooFewInliers,
}

impl NotKept {
    /// The counter's name.
    pub fn counter(self) -> &'static str {
        match self {
            Self::DeviceNotAllowed => "observe_device_not_allowed",
            Self::NotFromTheMap => "observe_not_from_map",
            Self::TooUncertain => "observe_too_uncertain",
            Self::TooFewInliers => "observe_too_few_inliers",
        }
    }
}

/// Who sent a query, and when and under which light it was taken.
#[derive(Debug, Clone, Copy)]
pub struct QueryContext<'a> {
    /// The device's token id.
    pub device: &'a str,
    /// Whether its token may contribute (`evsbox token contribute`).
    pub allowed: bool,
    /// The lighting it was taken under.
    pub condition: Appearance,
    /// When, seconds since the Unix epoch.
    pub taken_unix_s: u64,
    /// The static map's claim scale (`LayerPoints::claim_scale`): the gate takes the solver's
    /// own σ, the answer's over this, which is what `max_sigma_m` was measured against (the
    /// lifelong figures in the README were measured before the claims were widened).
    pub claim_scale: f64,
}

/// The observation of a localized query, when the gate keeps it.
pub fn keep(
    answer: &Localization,
    features: &Features,
    camera: &PinholeCamera,
    query: &QueryContext<'_>,
    settings: &ObserveSettings,
) -> Result<MapObservation, NotKept> {
    if !query.allowed {
        return Err(NotKept::DeviceNotAllowed);
    }
    if answer.inliers_static == 0 {
        return Err(NotKept::NotFromTheMap);
    }
    let (claimed_m, _) = evsbox_vision::pnp::accuracy(&answer.covariance);
    let sigma_m = claimed_m / query.claim_scale.max(1.0);
    // A σ that is not a number is not small.
    if sigma_m.is_nan() || sigma_m > settings.max_sigma_m {
        return Err(NotKept::TooUncertain);
    }
    if answer.inliers_static < settings.min_inliers {
        return Err(NotKept::TooFewInliers);
    }
    Ok(MapObservation {
        contributor: query.device.to_string(),
        condition: query.condition,
        camera: *camera,
        world_from_camera: answer.world_from_camera,
        keypoints: features
            .keypoints
            .iter()
            .map(|k| Point2::new(k.x as f64, k.y as f64))
            .collect(),
        descriptors: features.descriptors.clone(),
        taken_unix_s: query.taken_unix_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_vision::features::{DescriptorKind, Descriptors, Keypoint};
    use nalgebra::{Isometry3, Matrix6};

    fn fix(inliers: usize, sigma_m: f64) -> Localization {
        let mut covariance = Matrix6::zeros();
        for i in 0..3 {
            covariance[(i, i)] = sigma_m * sigma_m / 3.0;
            covariance[(i + 3, i + 3)] = 1e-6;
        }
        Localization {
            world_from_camera: Isometry3::identity(),
            covariance,
            inliers_static: inliers,
            inliers_dynamic: 0,
            kept: evsbox_vision::fusion::Kept::Static,
            reason: String::new(),
            near_prior: false,
        }
    }

    fn features() -> Features {
        let mut descriptors = Descriptors::empty(DescriptorKind::Orb);
        descriptors.push(&[1; 32]);
        Features {
            keypoints: vec![Keypoint {
                x: 10.0,
                y: 20.0,
                size: 7.0,
                angle: 0.0,
                response: 1.0,
                octave: 0,
            }],
            descriptors,
        }
    }

    #[test]
    fn the_gate_keeps_only_confident_map_fixes_of_allowed_devices() {
        let camera = PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0);
        let s = ObserveSettings::default();
        let day = Appearance::Day;
        let query = |allowed| QueryContext {
            device: "d1",
            allowed,
            condition: day,
            taken_unix_s: 5,
            claim_scale: 1.0,
        };
        let kept = keep(&fix(80, 0.01), &features(), &camera, &query(true), &s).unwrap();
        assert_eq!(kept.taken_unix_s, 5);
        assert_eq!((kept.contributor.as_str(), kept.keypoints.len()), ("d1", 1));
        let refused = |l: Localization, allowed: bool| {
            keep(&l, &features(), &camera, &query(allowed), &s).unwrap_err()
        };
        assert_eq!(refused(fix(80, 0.01), false), NotKept::DeviceNotAllowed);
        assert_eq!(refused(fix(0, 0.4), true), NotKept::NotFromTheMap);
        assert_eq!(refused(fix(80, 0.2), true), NotKept::TooUncertain);
        assert_eq!(refused(fix(20, 0.02), true), NotKept::TooFewInliers);
        // On a map whose claims are widened ×2 the gate takes the solver's own σ: a claimed
        // ±0.035 m (largest axis) is ±0.017 m of the residuals', within the default 0.02.
        assert_eq!(refused(fix(80, 0.06), true), NotKept::TooUncertain);
        let widened = QueryContext {
            claim_scale: 2.0,
            ..query(true)
        };
        assert!(keep(&fix(80, 0.06), &features(), &camera, &widened, &s).is_ok());
    }

    #[test]
    fn the_store_keeps_a_quota_per_device_oldest_out() {
        let dir = tempfile::tempdir().unwrap();
        let camera = PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0);
        let o = keep(
            &fix(80, 0.01),
            &features(),
            &camera,
            &QueryContext {
                device: "d/1",
                allowed: true,
                condition: Appearance::Night,
                taken_unix_s: 1,
                claim_scale: 1.0,
            },
            &ObserveSettings::default(),
        )
        .unwrap();
        for k in 0..5u64 {
            evsbox_static_map::observation::store(dir.path(), &o, 1_000 + k, k, 3, 0.02, 80, 3)
                .unwrap();
        }
        let device = dir.path().join("d_1");
        let mut names: Vec<String> = std::fs::read_dir(&device)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names.len(), 3);
        assert!(names[0].starts_with("0000000000001002-"), "{names:?}");
        let back = evsbox_static_map::observation::read(&device.join(&names[2])).unwrap();
        assert_eq!(back.header.map_version, 3);
        assert_eq!(back.observation.condition, Appearance::Night);
    }
}
