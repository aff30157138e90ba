//! The `request` part of `POST /v1/localize` (also the JSON of each `/v1/stream` message):
//! what a phone sends beside its image, and the checks a server makes before anything
//! reaches the optimizer.
//!
//! Owns: the request's JSON shape and its value checks. Never: the camera conversion (that
//! is `evsbox_vision::colmap_camera`, which the gateway and the optimizer both call).

use serde::{Deserialize, Serialize};

use evsbox_schemas::gateway_to_optimizer::MethodId;

/// The most camera parameters a request may carry (COLMAP's largest model has 12).
pub const MAX_CAMERA_PARAMS: usize = 12;

/// The most samples of a phone's motion a request may carry.
pub const MAX_MOTION_SAMPLES: usize = 200;

/// The longest span of a phone's motion, µs (10 s: enough turns to tell people apart, short
/// enough that VIO drift stays small).
pub const MAX_MOTION_SPAN_US: u64 = 10_000_000;

/// The `request` part of `POST /v1/localize`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LocalizeRequest {
    /// Caller's id, echoed.
    pub id: String,
    /// Capture time on the box clock, µs (0 = now).
    #[serde(default)]
    pub timestamp: u64,
    /// Camera.
    pub camera: CameraJson,
    /// Optional prior pose (camera-to-world).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior: Option<PriorJson>,
    /// Optional method: static, direct, cvpo, joint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    /// Optional recent VIO trajectory of the phone (issue #22: which tracked person holds
    /// it), oldest first.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion: Option<Vec<MotionSampleJson>>,
}

/// One sample of a phone's VIO trajectory, in its own odometry frame, gravity-aligned with
/// y up as ARKit and ARCore give it.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct MotionSampleJson {
    /// Time on the box clock, µs.
    pub t_us: u64,
    /// Camera position in the odometry frame, m.
    pub position: [f64; 3],
    /// Camera orientation in the odometry frame, qw, qx, qy, qz.
    pub orientation: [f64; 4],
}

/// Why a phone's motion cannot be used. The message names the field and the sample.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotionError {
    /// More samples than the API takes.
    #[error("motion: at most {MAX_MOTION_SAMPLES} samples, {0} sent")]
    TooMany(usize),
    /// A position or orientation that is not a finite number.
    #[error("motion[{index}].{field}: must be finite numbers")]
    NotFinite {
        /// The sample.
        index: usize,
        /// `position` or `orientation`.
        field: &'static str,
    },
    /// An orientation quaternion of zero length.
    #[error("motion[{index}].orientation: the quaternion [qw, qx, qy, qz] is zero")]
    ZeroOrientation {
        /// The sample.
        index: usize,
    },
    /// Times that do not increase.
    #[error("motion[{index}].t_us: times must increase ({t_us} is not after {previous})")]
    NotIncreasing {
        /// The sample.
        index: usize,
        /// Its time.
        t_us: u64,
        /// The time before it.
        previous: u64,
    },
    /// A trajectory longer than the API takes.
    #[error("motion: spans {:.1} s, at most {} s", *span_us as f64 / 1e6, MAX_MOTION_SPAN_US / 1_000_000)]
    TooLong {
        /// First to last sample, µs.
        span_us: u64,
    },
}

/// Why `motion` cannot be used, if it cannot: at most [`MAX_MOTION_SAMPLES`] samples over at
/// most [`MAX_MOTION_SPAN_US`], strictly increasing times, finite numbers, non-zero
/// quaternions.
pub fn check_motion(motion: &[MotionSampleJson]) -> Result<(), MotionError> {
    if motion.len() > MAX_MOTION_SAMPLES {
        return Err(MotionError::TooMany(motion.len()));
    }
    for (index, sample) in motion.iter().enumerate() {
        if sample.position.iter().any(|v| !v.is_finite()) {
            return Err(MotionError::NotFinite {
                index,
                field: "position",
            });
        }
        if sample.orientation.iter().any(|v| !v.is_finite()) {
            return Err(MotionError::NotFinite {
                index,
                field: "orientation",
            });
        }
        if sample.orientation.iter().map(|v| v * v).sum::<f64>() < 1e-12 {
            return Err(MotionError::ZeroOrientation { index });
        }
        if let Some(previous) = index.checked_sub(1).map(|i| motion[i].t_us) {
            if sample.t_us <= previous {
                return Err(MotionError::NotIncreasing {
                    index,
                    t_us: sample.t_us,
                    previous,
                });
            }
        }
    }
    if let (Some(first), Some(last)) = (motion.first(), motion.last()) {
        let span_us = last.t_us - first.t_us;
        if span_us > MAX_MOTION_SPAN_US {
            return Err(MotionError::TooLong { span_us });
        }
    }
    Ok(())
}

/// Why a request cannot be served, before its image is looked at.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RequestError {
    /// A method name the API does not know.
    #[error("unknown method `{name}` ({})", MethodId::names().join(", "))]
    UnknownMethod {
        /// The name sent.
        name: String,
    },
    /// Too many camera parameters, or one that is not a finite number.
    #[error("camera params: at most {MAX_CAMERA_PARAMS} finite numbers")]
    CameraParams,
    /// A prior that cannot be used.
    #[error(transparent)]
    Prior(#[from] PriorError),
    /// A motion trajectory that cannot be used.
    #[error(transparent)]
    Motion(#[from] MotionError),
}

impl LocalizeRequest {
    /// The method asked for: [`MethodId::Default`] when none is named.
    pub fn method_id(&self) -> Result<MethodId, RequestError> {
        match self.method.as_deref() {
            None => Ok(MethodId::Default),
            Some(name) => MethodId::from_name(name).ok_or_else(|| RequestError::UnknownMethod {
                name: name.to_string(),
            }),
        }
    }

    /// Every check that needs no camera table and no image: the method, the camera's
    /// parameter list, the prior, the motion.
    pub fn check(&self) -> Result<MethodId, RequestError> {
        let method = self.method_id()?;
        let params = &self.camera.params;
        if params.len() > MAX_CAMERA_PARAMS || params.iter().any(|p| !p.is_finite()) {
            return Err(RequestError::CameraParams);
        }
        if let Some(prior) = &self.prior {
            prior.check()?;
        }
        if let Some(motion) = &self.motion {
            check_motion(motion)?;
        }
        Ok(method)
    }
}

/// Camera of a request, COLMAP model names and parameter order.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CameraJson {
    /// COLMAP model name.
    pub model: String,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Parameters.
    pub params: Vec<f64>,
}

/// A prior pose: the phone's own estimate, camera-to-world in the map frame.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PriorJson {
    /// Position, m.
    pub position: [f64; 3],
    /// Orientation qw, qx, qy, qz.
    pub orientation: [f64; 4],
    /// One σ of the position, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_sigma_m: Option<f64>,
    /// One σ of the orientation, deg.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub orientation_sigma_deg: Option<f64>,
}

/// Why a prior cannot be used. The message names the field, as a client's developer needs.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PriorError {
    /// A position or orientation that is not a finite number.
    #[error("prior: position and orientation must be finite numbers")]
    NotFinite,
    /// An orientation quaternion of zero length.
    #[error("prior: the orientation quaternion [qw, qx, qy, qz] is zero")]
    ZeroOrientation,
    /// A σ that is not above 0.
    #[error("prior: {field} must be a number above 0")]
    Sigma {
        /// `position_sigma_m` or `orientation_sigma_deg`.
        field: &'static str,
    },
}

impl PriorJson {
    /// Why the prior cannot be used, if it cannot: every number finite, a non-zero
    /// orientation quaternion, and σ above 0 where given.
    pub fn check(&self) -> Result<(), PriorError> {
        if self
            .position
            .iter()
            .chain(&self.orientation)
            .any(|v| !v.is_finite())
        {
            return Err(PriorError::NotFinite);
        }
        if self.orientation.iter().map(|v| v * v).sum::<f64>() < 1e-12 {
            return Err(PriorError::ZeroOrientation);
        }
        for (field, sigma) in [
            ("position_sigma_m", self.position_sigma_m),
            ("orientation_sigma_deg", self.orientation_sigma_deg),
        ] {
            if sigma.is_some_and(|s| !(s.is_finite() && s > 0.0)) {
                return Err(PriorError::Sigma { field });
            }
        }
        Ok(())
    }
}

/// Copies checked `motion` (see [`check_motion`]) into the optimizer's request; samples past
/// the wire's room are left out.
pub fn motion_to_wire(
    motion: &[MotionSampleJson],
    wire: &mut evsbox_schemas::gateway_to_optimizer::PhoneMotion,
) {
    let n = motion.len().min(wire.samples.len());
    for (to, sample) in wire.samples.iter_mut().zip(&motion[..n]) {
        to.t_us = sample.t_us;
        to.position = sample.position;
        to.orientation = sample.orientation;
    }
    wire.count = n as u32;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good_prior() -> PriorJson {
        PriorJson {
            position: [1.0, 2.0, 1.5],
            orientation: [1.0, 0.0, 0.0, 0.0],
            position_sigma_m: Some(0.3),
            orientation_sigma_deg: None,
        }
    }

    #[test]
    fn a_prior_is_checked_before_it_reaches_the_optimizer() {
        assert_eq!(good_prior().check(), Ok(()));
        let mut bad = good_prior();
        bad.position[1] = f64::NAN;
        assert_eq!(bad.check(), Err(PriorError::NotFinite));
        let mut bad = good_prior();
        bad.orientation = [0.0; 4];
        assert_eq!(bad.check(), Err(PriorError::ZeroOrientation));
        let mut bad = good_prior();
        bad.position_sigma_m = Some(0.0);
        assert_eq!(
            bad.check(),
            Err(PriorError::Sigma {
                field: "position_sigma_m"
            })
        );
        let mut bad = good_prior();
        bad.orientation_sigma_deg = Some(f64::INFINITY);
        assert!(bad
            .check()
            .unwrap_err()
            .to_string()
            .contains("orientation_sigma_deg"));
    }

    fn walk(n: usize) -> Vec<MotionSampleJson> {
        (0..n)
            .map(|i| MotionSampleJson {
                t_us: 1_000_000 + i as u64 * 50_000,
                position: [0.1 * i as f64, 1.4, -0.05 * i as f64],
                orientation: [1.0, 0.0, 0.0, 0.0],
            })
            .collect()
    }

    #[test]
    fn a_motion_trajectory_is_checked_and_its_fault_named() {
        assert_eq!(check_motion(&walk(MAX_MOTION_SAMPLES)), Ok(()));
        assert_eq!(check_motion(&[]), Ok(()));
        assert_eq!(
            check_motion(&walk(MAX_MOTION_SAMPLES + 1)),
            Err(MotionError::TooMany(MAX_MOTION_SAMPLES + 1))
        );
        let mut bad = walk(10);
        bad[4].position[2] = f64::NAN;
        assert_eq!(
            check_motion(&bad).unwrap_err().to_string(),
            "motion[4].position: must be finite numbers"
        );
        let mut bad = walk(10);
        bad[2].orientation = [0.0; 4];
        assert_eq!(
            check_motion(&bad),
            Err(MotionError::ZeroOrientation { index: 2 })
        );
        let mut bad = walk(10);
        bad[6].t_us = bad[5].t_us;
        let e = check_motion(&bad).unwrap_err();
        assert!(
            matches!(e, MotionError::NotIncreasing { index: 6, .. }),
            "{e}"
        );
        assert!(e.to_string().starts_with("motion[6].t_us"), "{e}");
        let mut bad = walk(10);
        bad[9].t_us = bad[0].t_us + MAX_MOTION_SPAN_US + 1;
        assert!(check_motion(&bad)
            .unwrap_err()
            .to_string()
            .contains("at most 10 s"));
        // Through the request's own check, and in its JSON.
        let text = format!(
            r#"{{"id": "q", "camera": {{"model": "PINHOLE", "width": 64, "height": 48,
               "params": [50, 50, 32, 24]}}, "motion": {}}}"#,
            serde_json::to_string(&walk(3)).unwrap()
        );
        let mut request: LocalizeRequest = serde_json::from_str(&text).unwrap();
        assert_eq!(request.check(), Ok(MethodId::Default));
        request.motion.as_mut().unwrap()[1].t_us = 0;
        assert!(matches!(request.check(), Err(RequestError::Motion(_))));
        let unknown = text.replace("\"t_us\"", "\"time\"");
        assert!(serde_json::from_str::<LocalizeRequest>(&unknown).is_err());
    }

    #[test]
    fn a_request_names_a_known_method_and_sane_camera_parameters() {
        let text = r#"{"id": "q1", "camera": {"model": "PINHOLE", "width": 64, "height": 48,
                       "params": [50, 50, 32, 24]}, "method": "joint"}"#;
        let mut request: LocalizeRequest = serde_json::from_str(text).unwrap();
        assert_eq!(request.timestamp, 0, "a missing timestamp means now");
        assert_eq!(request.check(), Ok(MethodId::Joint));
        request.method = None;
        assert_eq!(request.check(), Ok(MethodId::Default));
        request.method = Some("magic".into());
        let e = request.check().unwrap_err();
        assert!(e.to_string().contains("static, direct, cvpo, joint"), "{e}");
        request.method = None;
        request.camera.params = vec![1.0; 13];
        assert_eq!(request.check(), Err(RequestError::CameraParams));
        request.camera.params = vec![50.0, 50.0, 32.0, 24.0];
        request.prior = Some(PriorJson {
            orientation: [0.0; 4],
            ..good_prior()
        });
        assert_eq!(
            request.check(),
            Err(RequestError::Prior(PriorError::ZeroOrientation))
        );
        assert!(
            serde_json::from_str::<LocalizeRequest>(&text.replace("\"method\"", "\"methd\""))
                .is_err(),
            "unknown fields are refused, not ignored"
        );
    }
}
