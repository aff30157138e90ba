//! The phone's own idea of where it is (a pose prior: its VIO carried on from its last fix),
//! and what the optimizer does with it: an answer that disagrees with the prior by more than
//! the gate allows is refused rather than returned (RANSAC can agree on a wrong pose when few
//! features match, at night above all), and when the map alone gives no acceptable pose the
//! static layer is matched again near where the prior says each point should appear.
//!
//! A prior comes from the phone, or from the box: the tracked person found to hold the phone
//! (`holder.rs`). Both are gated the same way; the answer's words name which it was.
//!
//! Owns: the prior's type, its reading off the wire and the gate. Never: solves poses.

use nalgebra::{Isometry3, Matrix6, Quaternion, Translation3, UnitQuaternion};

use evsbox_schemas::gateway_to_optimizer::PosePrior;

/// Where a prior comes from, as the answer's reason names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PriorSource {
    /// The phone's own (its VIO carried on from its last fix).
    Phone,
    /// The box's track of the person holding the phone (issue #22), by track id.
    HolderTrack(u64),
}

impl std::fmt::Display for PriorSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PriorSource::Phone => f.write_str("the prior"),
            PriorSource::HolderTrack(id) => write!(f, "the box's track {id} of the phone's holder"),
        }
    }
}

/// A pose prior, camera-to-world in the map frame, with 1-σ uncertainties.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prior {
    /// Who says so.
    pub source: PriorSource,
    /// Where the phone believes it is.
    pub world_from_camera: Isometry3<f64>,
    /// 1-σ position uncertainty, m (> 0).
    pub sigma_position_m: f64,
    /// 1-σ orientation uncertainty, degrees (> 0).
    pub sigma_orientation_deg: f64,
}

/// How priors are used (`[optimizer] prior_*` keys).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PriorSettings {
    /// An answer farther from the prior than this many combined σ (the prior's and the
    /// answer's own) in position or orientation is refused; 0 turns the gate off.
    pub gate_sigma: f64,
    /// σ assumed for a prior sent without one, m.
    pub default_sigma_position_m: f64,
    /// σ assumed for a prior sent without one, degrees.
    pub default_sigma_orientation_deg: f64,
}

impl Default for PriorSettings {
    fn default() -> Self {
        Self {
            gate_sigma: 3.0,
            default_sigma_position_m: 0.5,
            default_sigma_orientation_deg: 10.0,
        }
    }
}

impl PriorSettings {
    /// `prior` when these settings use priors at all (a gate of 0 turns them off: no refusal
    /// and no retry near them).
    pub fn in_use<'a>(&self, prior: Option<&'a Prior>) -> Option<&'a Prior> {
        prior.filter(|_| self.gate_sigma > 0.0)
    }
}

impl Prior {
    /// The prior of a request, None when it carries none or a non-finite or zero-length
    /// orientation (the gateway checks requests; this keeps the optimizer safe on its own).
    pub fn from_wire(prior: &PosePrior, settings: &PriorSettings) -> Option<Self> {
        if prior.valid != 1 {
            return None;
        }
        let [w, x, y, z] = prior.orientation;
        let q = Quaternion::new(w, x, y, z);
        let finite = prior
            .position
            .iter()
            .chain(&prior.orientation)
            .all(|v| v.is_finite());
        if !finite || q.norm() < 1e-6 {
            return None;
        }
        let or_default = |v: f64, default: f64| if v.is_finite() && v > 0.0 { v } else { default };
        Some(Self {
            source: PriorSource::Phone,
            world_from_camera: Isometry3::from_parts(
                Translation3::from(prior.position),
                UnitQuaternion::from_quaternion(q),
            ),
            sigma_position_m: or_default(prior.sigma_position_m, settings.default_sigma_position_m),
            sigma_orientation_deg: or_default(
                prior.sigma_orientation_deg,
                settings.default_sigma_orientation_deg,
            ),
        })
    }

    /// Ok when `pose` (with `covariance`) lies within the gate around the prior; otherwise
    /// the disagreement in words.
    pub fn admits(
        &self,
        pose: &Isometry3<f64>,
        covariance: &Matrix6<f64>,
        gate_sigma: f64,
    ) -> Result<(), Disagreement> {
        if gate_sigma <= 0.0 {
            return Ok(());
        }
        let (answer_m, answer_deg) = evsbox_vision::pnp::accuracy(covariance);
        let apart_m = (pose.translation.vector - self.world_from_camera.translation.vector).norm();
        let apart_deg = pose
            .rotation
            .angle_to(&self.world_from_camera.rotation)
            .to_degrees();
        let allowed_m = gate_sigma * self.sigma_position_m.hypot(answer_m);
        let allowed_deg = gate_sigma * self.sigma_orientation_deg.hypot(answer_deg);
        if apart_m > allowed_m || apart_deg > allowed_deg {
            return Err(Disagreement {
                prior: self.source,
                apart_m,
                apart_deg,
                gate_sigma,
                allowed_m,
                allowed_deg,
            });
        }
        Ok(())
    }
}

/// How far a pose lies from the prior, against what the gate allows.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error(
    "the pose is {apart_m:.2} m and {apart_deg:.1}° from {prior}, more than {gate_sigma} σ \
     allow ({allowed_m:.2} m, {allowed_deg:.1}°)"
)]
pub struct Disagreement {
    /// Whose prior.
    pub prior: PriorSource,
    /// Distance between the positions, m.
    pub apart_m: f64,
    /// Angle between the orientations, deg.
    pub apart_deg: f64,
    /// The gate, in σ.
    pub gate_sigma: f64,
    /// The distance the gate allows, m.
    pub allowed_m: f64,
    /// The angle the gate allows, deg.
    pub allowed_deg: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn wire(position: [f64; 3], sigma_m: f64, sigma_deg: f64) -> PosePrior {
        PosePrior {
            valid: 1,
            reserved: 0,
            position,
            orientation: [1.0, 0.0, 0.0, 0.0],
            sigma_position_m: sigma_m,
            sigma_orientation_deg: sigma_deg,
        }
    }

    #[test]
    fn a_prior_without_sigmas_takes_the_configured_ones_and_an_unset_one_is_none() {
        let settings = PriorSettings::default();
        let prior = Prior::from_wire(&wire([1.0, 2.0, 3.0], 0.0, -1.0), &settings).unwrap();
        assert_eq!(prior.sigma_position_m, 0.5);
        assert_eq!(prior.sigma_orientation_deg, 10.0);
        assert_eq!(
            prior.world_from_camera.translation.vector,
            Vector3::new(1.0, 2.0, 3.0)
        );
        let mut unset = wire([0.0; 3], 0.1, 1.0);
        unset.valid = 0;
        assert!(Prior::from_wire(&unset, &settings).is_none());
        let mut broken = wire([f64::NAN, 0.0, 0.0], 0.1, 1.0);
        assert!(Prior::from_wire(&broken, &settings).is_none());
        broken = wire([0.0; 3], 0.1, 1.0);
        broken.orientation = [0.0; 4];
        assert!(Prior::from_wire(&broken, &settings).is_none());
    }

    #[test]
    fn the_gate_admits_poses_within_the_combined_sigmas_and_names_the_disagreement() {
        let prior = Prior::from_wire(&wire([0.0; 3], 0.1, 2.0), &PriorSettings::default()).unwrap();
        let tight = Matrix6::identity() * 1e-6;
        let near = Isometry3::translation(0.25, 0.0, 0.0);
        assert!(prior.admits(&near, &tight, 3.0).is_ok());
        let far = Isometry3::translation(0.35, 0.0, 0.0);
        let why = prior.admits(&far, &tight, 3.0).unwrap_err();
        assert!((why.apart_m - 0.35).abs() < 1e-9, "{why}");
        assert!(why.to_string().contains("0.35 m"), "{why}");
        // The answer's own uncertainty widens the gate.
        let loose = Matrix6::identity() * 0.04;
        assert!(prior.admits(&far, &loose, 3.0).is_ok());
        let turned = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 10f64.to_radians()),
        );
        let why = prior.admits(&turned, &tight, 3.0).unwrap_err();
        assert!(why.to_string().contains("10.0°"), "{why}");
        assert!(prior.admits(&turned, &tight, 0.0).is_ok(), "gate off");
    }
}
