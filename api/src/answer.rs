//! The API's answers, as the gateway sends them and a client reads them: a localized pose,
//! an error, and the two informational documents (`/v1/map`, `/v1/health`).
//!
//! Owns: the answers' JSON shapes. Never: how an answer is computed.

use serde::{Deserialize, Serialize};

/// `200` of `POST /v1/localize` (and a `/v1/stream` answer): the phone's pose in the map.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct LocalizeAnswer {
    /// The request's id, echoed.
    pub id: String,
    /// Camera-to-world pose.
    pub pose: PoseJson,
    /// One σ the solver claims.
    pub accuracy: AccuracyJson,
    /// Inliers of the winning pose.
    pub inliers: InliersJson,
    /// The static map's version that placed it.
    pub map_version: u64,
    /// Where the time went.
    pub timings_ms: TimingsJson,
    /// The optimizer's note on the method (which won, and why).
    pub method_note: String,
    /// Which tracked person holds the phone, when the request carried its `motion`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub holder: Option<HolderJson>,
}

/// The box's answer to "which of the people I track holds this phone" (issue #22), from the
/// request's motion and the box's tracks: the track, or why none.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct HolderJson {
    /// `associated` or `refused`.
    pub status: String,
    /// The track, when associated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track_id: Option<u64>,
    /// Yaw of the phone's odometry frame in the map, deg, when associated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub odometry_yaw_deg: Option<f64>,
    /// One σ of that yaw, deg.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub odometry_yaw_sigma_deg: Option<f64>,
    /// RMS of the fit of the phone's path to the track's, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_m: Option<f64>,
    /// The track's floor position (map x, y) at the query time, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub floor_position: Option<[f64; 2]>,
    /// Why no track was associated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// A pose in the map frame.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct PoseJson {
    /// Position, m.
    pub position: [f64; 3],
    /// Orientation qw, qx, qy, qz.
    pub orientation: [f64; 4],
    /// Always `map`.
    pub frame: String,
}

/// Claimed one-σ accuracy.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct AccuracyJson {
    /// Position, m.
    pub position_m: f64,
    /// Orientation, deg.
    pub orientation_deg: f64,
}

/// Inliers by layer.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct InliersJson {
    /// On the static map.
    #[serde(rename = "static")]
    pub static_map: u32,
    /// On the box's dynamic layers.
    pub dynamic: u32,
}

/// Time spent, ms.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct TimingsJson {
    /// From the request's arrival to the answer.
    pub total: f64,
    /// In the optimizer.
    pub optimizer: f64,
}

/// Every error of the API: `{"error": {"code", "message"}}`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct ErrorAnswer {
    /// The error.
    pub error: ErrorBody,
}

/// A `/v1/stream` error message: the error with the HTTP status it would have had.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct StreamErrorAnswer {
    /// HTTP status.
    pub status: u16,
    /// The error.
    pub error: ErrorBody,
}

/// An error's machine code and human message.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct ErrorBody {
    /// Stable code, e.g. `malformed`, `not_localized` (docs/openapi.json lists them).
    pub code: String,
    /// What went wrong, for a developer.
    pub message: String,
}

/// `GET /v1/map`: what a client may send.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct MapInfo {
    /// Always `map`.
    pub frame: String,
    /// The static map's version.
    pub map_version: u64,
    /// COLMAP camera model names a query may use.
    pub camera_models: Vec<String>,
    /// Method names a query may ask for.
    pub methods: Vec<String>,
    /// The most pixels a query image may have.
    pub max_image_pixels: usize,
}

/// `GET /v1/health`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct Health {
    /// `ok`.
    pub status: String,
    /// The gateway's version.
    pub version: String,
    /// Free places in the optimizer's queue.
    pub queue_free: usize,
    /// Queries localized since start.
    pub localized: u64,
    /// Queries refused for the client's fault.
    pub client_errors: u64,
    /// Queries not served for the box's fault.
    pub unavailable: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_static_inliers_are_named_static_on_the_wire() {
        let answer = LocalizeAnswer {
            id: "q".into(),
            pose: PoseJson {
                position: [1.0, 2.0, 3.0],
                orientation: [1.0, 0.0, 0.0, 0.0],
                frame: "map".into(),
            },
            accuracy: AccuracyJson {
                position_m: 0.1,
                orientation_deg: 1.0,
            },
            inliers: InliersJson {
                static_map: 40,
                dynamic: 2,
            },
            map_version: 3,
            timings_ms: TimingsJson {
                total: 5.0,
                optimizer: 4.0,
            },
            method_note: "static".into(),
            holder: None,
        };
        let json = serde_json::to_value(&answer).unwrap();
        assert_eq!(json["inliers"]["static"], 40);
        assert_eq!(json["pose"]["frame"], "map");
        assert_eq!(
            serde_json::from_value::<LocalizeAnswer>(json).unwrap(),
            answer
        );
    }
}
