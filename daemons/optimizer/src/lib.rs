//! Optimizer stage (a *task*): localizes a phone query against the static and dynamic maps and
//! fuses the two estimates (paper §5.4, eq. 6–10; `shared/docs/cvpo.md`). This release serves
//! the localization service: it validates each request and answers with an explicit status —
//! never a guessed pose. The solvers come with issue #9.
//!
//! Owns: the `[optimizer]` section and request validation. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod localize;

use evsbox_runtime::config::{ConfigError, Validate};
use evsbox_schemas::fixed_str::FixedStr;
use evsbox_schemas::gateway_to_optimizer::{
    LocalizeReply, LocalizeRequestHeader, LocalizeStatus, MAX_QUERY_PIXELS,
};
use serde::Deserialize;

/// Localization method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Static map only.
    Static,
    /// DirectEVS-like alignment on the global point cloud.
    Direct,
    /// Cross-view pose optimization.
    Cvpo,
    /// Our improvement: one covariance-weighted refinement over both layers' inliers.
    Joint,
}

/// `[optimizer]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerConfig {
    /// Default method.
    pub method: Method,
}

impl Validate for OptimizerConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        Ok(())
    }
}

/// Why a request is unusable, if it is.
pub fn check_request(header: &LocalizeRequestHeader, pixels: &[u8]) -> Result<(), String> {
    let camera = &header.camera;
    let area = camera.width as usize * camera.height as usize;
    if camera.width == 0 || camera.height == 0 || area > MAX_QUERY_PIXELS {
        return Err(format!(
            "image size {}x{} outside 1..={} pixels",
            camera.width, camera.height, MAX_QUERY_PIXELS
        ));
    }
    if pixels.len() != area {
        return Err(format!(
            "image has {} bytes, {}x{} gray needs {area}",
            pixels.len(),
            camera.width,
            camera.height
        ));
    }
    if camera.param_count == 0 || camera.param_count as usize > camera.params.len() {
        return Err(format!("camera has {} parameters", camera.param_count));
    }
    if camera.params[..camera.param_count as usize]
        .iter()
        .any(|p| !p.is_finite())
    {
        return Err("camera parameters must be finite".into());
    }
    Ok(())
}

/// The reply to a request: InvalidRequest with the reason, or NotImplemented until the solvers
/// exist. Never a pose.
pub fn answer(header: &LocalizeRequestHeader, pixels: &[u8]) -> LocalizeReply {
    let mut reply = LocalizeReply::zeroed();
    reply.query_id = header.query_id;
    match check_request(header, pixels) {
        Err(reason) => {
            reply.status = LocalizeStatus::InvalidRequest as u32;
            reply.reason = FixedStr::new(&reason);
        }
        Ok(()) => {
            reply.status = LocalizeStatus::NotImplemented as u32;
            reply.reason = FixedStr::new("localization not built yet (issue #9)");
        }
    }
    reply
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(width: u32, height: u32) -> LocalizeRequestHeader {
        let mut header = LocalizeRequestHeader::zeroed();
        header.query_id = 9;
        header.camera.width = width;
        header.camera.height = height;
        header.camera.param_count = 4;
        header.camera.params[..4].copy_from_slice(&[500.0, 500.0, 320.0, 240.0]);
        header
    }

    #[test]
    fn never_a_pose_and_reasons_for_bad_requests() {
        let good = request(4, 2);
        let reply = answer(&good, &[0; 8]);
        assert_eq!(reply.status, LocalizeStatus::NotImplemented as u32);
        assert_eq!(reply.query_id, 9);
        assert_eq!(reply.position, [0.0; 3]);
        let reply = answer(&good, &[0; 7]);
        assert_eq!(reply.status, LocalizeStatus::InvalidRequest as u32);
        assert!(reply.reason.as_str().contains("7 bytes"));
        let mut nan = request(4, 2);
        nan.camera.params[0] = f64::NAN;
        assert_eq!(
            answer(&nan, &[0; 8]).status,
            LocalizeStatus::InvalidRequest as u32
        );
        assert_eq!(
            answer(&request(0, 2), &[]).status,
            LocalizeStatus::InvalidRequest as u32
        );
    }
}
