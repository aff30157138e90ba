//! gateway → optimizer (request-response): localize one phone image.
//!
//! The gateway decodes the phone's JPEG/PNG and sends 8-bit gray pixels as the request slice;
//! the optimizer answers with a fixed-size [`LocalizeReply`]. A query that cannot be localized
//! gets `status != Localized` and no pose, never a guessed one.

use iceoryx2::prelude::ZeroCopySend;

use crate::fixed_str::FixedStr;
use crate::message_header::MessageHeader;

/// Largest query image the gateway forwards, in pixels (4032 × 3024, a 12 MP phone).
pub const MAX_QUERY_PIXELS: usize = 4032 * 3024;

/// COLMAP camera model ids (the numbers COLMAP writes in cameras.bin).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum CameraModelId {
    /// f, cx, cy
    SimplePinhole = 0,
    /// fx, fy, cx, cy
    Pinhole = 1,
    /// f, cx, cy, k
    SimpleRadial = 2,
    /// f, cx, cy, k1, k2
    Radial = 3,
    /// fx, fy, cx, cy, k1, k2, p1, p2
    OpenCv = 4,
    /// fx, fy, cx, cy, k1, k2, k3, k4
    OpenCvFisheye = 5,
}

/// Intrinsics of the query camera.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct QueryCamera {
    /// [`CameraModelId`] as u32.
    pub model: u32,
    /// Image size.
    pub width: u32,
    /// Image size.
    pub height: u32,
    /// Parameters in use.
    pub param_count: u32,
    /// Model parameters in COLMAP order.
    pub params: [f64; 12],
}

/// Optional prior pose (e.g. from the phone's VIO), camera-to-world in the map frame.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct PosePrior {
    /// 1 when set.
    pub valid: u32,
    /// Padding for alignment; zero.
    pub reserved: u32,
    /// Position, m.
    pub position: [f64; 3],
    /// Orientation quaternion (w, x, y, z).
    pub orientation: [f64; 4],
    /// 1-σ position uncertainty, m.
    pub sigma_position_m: f64,
    /// 1-σ orientation uncertainty, degrees.
    pub sigma_orientation_deg: f64,
}

/// Request user header; the payload is `width * height` gray bytes, row-major.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct LocalizeRequestHeader {
    /// Kind [`crate::message_header::MessageKind::LocalizeRequest`].
    pub header: MessageHeader,
    /// Gateway-assigned query id (echoed).
    pub query_id: u64,
    /// Capture time on the box clock, µs.
    pub t_us: u64,
    /// Query camera.
    pub camera: QueryCamera,
    /// Optional prior.
    pub prior: PosePrior,
    /// Method to run: 0 configured default, 1 static only, 2 direct, 3 CVPO.
    pub method: u32,
    /// Padding; zero.
    pub reserved: u32,
    /// Client's request id, echoed (e.g. a UUID).
    pub client_id: FixedStr<64>,
}

/// Outcome of a localization.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum LocalizeStatus {
    /// `pose` is valid.
    Localized = 1,
    /// Too few inliers or degenerate geometry; `reason` says which.
    NotLocalized = 2,
    /// The request itself was unusable (bad intrinsics, image size mismatch).
    InvalidRequest = 3,
    /// No map loaded or map server unreachable.
    MapUnavailable = 4,
    /// The optimizer exists but its algorithm is not built yet (foundation stage).
    NotImplemented = 5,
}

/// Which estimate the fusion picked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum FusionWinner {
    /// No pose.
    None = 0,
    /// Static-map estimate P_s.
    Static = 1,
    /// Dynamic-map estimate P_d.
    Dynamic = 2,
    /// Joint refinement over both sets.
    Joint = 3,
}

/// Reply to one localization request.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct LocalizeReply {
    /// Kind [`crate::message_header::MessageKind::LocalizeReply`].
    pub header: MessageHeader,
    /// Echo of the request.
    pub query_id: u64,
    /// [`LocalizeStatus`] as u32.
    pub status: u32,
    /// [`FusionWinner`] as u32.
    pub winner: u32,
    /// Camera position in the map frame (camera-to-world translation), m.
    pub position: [f64; 3],
    /// Camera-to-world rotation, quaternion (w, x, y, z).
    pub orientation: [f64; 4],
    /// 6×6 covariance of (translation, rotation-vector), row-major.
    pub covariance: [f64; 36],
    /// 1-σ position accuracy, m.
    pub accuracy_position_m: f64,
    /// 1-σ orientation accuracy, degrees.
    pub accuracy_orientation_deg: f64,
    /// Inliers against static points.
    pub inliers_static: u32,
    /// Inliers against dynamic points.
    pub inliers_dynamic: u32,
    /// Static map version used.
    pub map_version: u64,
    /// Stage timings, ms: features, matching, pnp, fusion, total, then spare.
    pub timings_ms: [f32; 8],
    /// Why it failed or why the winner won, in words.
    pub reason: FixedStr<128>,
}
