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

/// The localization method a query asks for, as it goes on the wire (`method`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum MethodId {
    /// The optimizer's configured default (`[optimizer] method`).
    Default = 0,
    /// The static map only.
    Static = 1,
    /// DirectEVS-like: one PnP over static and dynamic points alike.
    Direct = 2,
    /// Cross-view pose optimization (paper eq. 8–10).
    Cvpo = 3,
    /// One covariance-weighted refinement over both layers' inliers.
    Joint = 4,
}

impl MethodId {
    /// The methods a phone may name, in the order of the API's documentation.
    pub const NAMED: [MethodId; 4] = [Self::Static, Self::Direct, Self::Cvpo, Self::Joint];

    /// The API's name (`static`, `direct`, `cvpo`, `joint`; `default` for 0).
    pub fn name(self) -> &'static str {
        match self {
            Self::Default => "default",
            Self::Static => "static",
            Self::Direct => "direct",
            Self::Cvpo => "cvpo",
            Self::Joint => "joint",
        }
    }

    /// The method of an API name (not `default`: leaving it out asks for that).
    pub fn from_name(name: &str) -> Option<Self> {
        Self::NAMED.into_iter().find(|m| m.name() == name)
    }

    /// The method of a wire value.
    pub fn from_u32(value: u32) -> Option<Self> {
        [Self::Default]
            .into_iter()
            .chain(Self::NAMED)
            .find(|m| *m as u32 == value)
    }

    /// The API names of [`MethodId::NAMED`].
    pub fn names() -> [&'static str; 4] {
        Self::NAMED.map(Self::name)
    }
}

/// Intrinsics of the query camera.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct QueryCamera {
    /// COLMAP camera model id (the number COLMAP writes in cameras.bin; the table is
    /// `evsbox_vision::colmap_camera::CAMERA_MODELS`).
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

/// The most motion samples a request carries (the phone API's limit).
pub const MAX_MOTION_SAMPLES: usize = 200;

/// One sample of the phone's VIO trajectory, in its odometry frame (gravity-aligned, y up,
/// as ARKit and ARCore give it).
#[derive(Clone, Copy, Debug, Default, ZeroCopySend)]
#[repr(C)]
pub struct MotionSample {
    /// Time on the box clock, µs.
    pub t_us: u64,
    /// Camera position, m.
    pub position: [f64; 3],
    /// Camera orientation (w, x, y, z).
    pub orientation: [f64; 4],
}

/// The phone's recent trajectory (issue #22), oldest first; `count` 0 when none was sent.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct PhoneMotion {
    /// Samples in use.
    pub count: u32,
    /// Padding; zero.
    pub reserved: u32,
    /// The samples.
    pub samples: [MotionSample; MAX_MOTION_SAMPLES],
}

impl PhoneMotion {
    /// The samples in use (at most [`MAX_MOTION_SAMPLES`], whatever `count` says).
    pub fn samples(&self) -> &[MotionSample] {
        &self.samples[..(self.count as usize).min(MAX_MOTION_SAMPLES)]
    }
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
    /// [`MethodId`] as u32: 0 configured default, 1 static, 2 direct, 3 CVPO, 4 joint.
    pub method: u32,
    /// 1 when the sending device's token may contribute to the lifelong map (`evsbox token
    /// contribute`): the optimizer may then keep this query as an observation (issue #23).
    pub contributes: u32,
    /// The sending device's token id (the gateway fills it in).
    pub client_id: FixedStr<64>,
    /// The phone's recent VIO trajectory, when it sent one.
    pub motion: PhoneMotion,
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
    /// No map estimate: placed by the box's track of the phone's holder (issue #22).
    HolderTrack = 4,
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
    /// Which tracked person holds the phone, when the request carried its motion.
    pub holder: HolderReply,
}

/// Outcome of the holder association ([`HolderReply::status`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum HolderStatus {
    /// The request carried no motion.
    NotAsked = 0,
    /// `track_id` holds the phone.
    Associated = 1,
    /// No track was associated; `reason` says why.
    Refused = 2,
}

/// Which tracked person holds the phone, from the phone's motion and the box's tracks. Its
/// default (all zero) is [`HolderStatus::NotAsked`].
#[derive(Clone, Copy, Debug, Default, ZeroCopySend)]
#[repr(C)]
pub struct HolderReply {
    /// [`HolderStatus`] as u32.
    pub status: u32,
    /// Padding; zero.
    pub reserved: u32,
    /// The associated track.
    pub track_id: u64,
    /// Yaw of the phone's odometry frame in the map, rad.
    pub yaw_rad: f64,
    /// σ of that yaw, rad.
    pub yaw_sigma_rad: f64,
    /// RMS of the fit's residuals, m.
    pub residual_m: f64,
    /// The track's floor position at the query time, map x, y, m.
    pub floor: [f64; 2],
    /// Why no track was associated, in words.
    pub reason: FixedStr<160>,
}
