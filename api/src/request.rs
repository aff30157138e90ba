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
    /// parameter list, the prior.
    pub fn check(&self) -> Result<MethodId, RequestError> {
        let method = self.method_id()?;
        let params = &self.camera.params;
        if params.len() > MAX_CAMERA_PARAMS || params.iter().any(|p| !p.is_finite()) {
            return Err(RequestError::CameraParams);
        }
        if let Some(prior) = &self.prior {
            prior.check()?;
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
