//! optimizer → mapserver (request-response): "global map at time t", and what the mapserver
//! publishes for the optimizer: map-version notices and the floor positions of the tracked
//! people (which of them holds a querying phone, issue #22).
//!
//! The static map is not copied: it lives in a memory-mapped file that readers map read-only;
//! the reply names it and its version. Dynamic and scene-update points come back as the
//! reply's slice of [`MapPoint`].

use iceoryx2::prelude::ZeroCopySend;

use crate::depth_to_mapserver::MAX_DESCRIPTOR_BYTES;
use crate::fixed_str::FixedStr;
use crate::message_header::MessageHeader;

/// Layers a snapshot may include (bit mask).
pub mod layers {
    /// Static SfM points.
    pub const STATIC: u32 = 1;
    /// Long-term scene-update points.
    pub const SCENE_UPDATE: u32 = 2;
    /// Dynamic features alive at t.
    pub const DYNAMIC: u32 = 4;
}

/// Request: the global map as it was at `t_us`.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct MapSnapshotRequest {
    /// Kind [`crate::message_header::MessageKind::MapSnapshotRequest`].
    pub header: MessageHeader,
    /// Caller's id, echoed.
    pub query_id: u64,
    /// Query time on the box clock, µs.
    pub t_us: u64,
    /// Layers wanted ([`layers`]).
    pub layers: u32,
    /// Most points to return in the reply slice.
    pub max_points: u32,
}

/// Which layer a [`MapPoint`] belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum MapLayer {
    /// From the static map (returned only when the static file cannot be mapped).
    Static = 1,
    /// Long-term change.
    SceneUpdate = 2,
    /// Dynamic feature alive at t.
    Dynamic = 3,
}

/// A map point in a snapshot reply.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct MapPoint {
    /// Map-frame position, m.
    pub position: [f64; 3],
    /// Covariance upper triangle (xx, xy, xz, yy, yz, zz), m².
    pub covariance: [f32; 6],
    /// Weight 0..1 (down-weighted static points are below 1).
    pub weight: f32,
    /// [`MapLayer`] as u32.
    pub layer: u32,
    /// Track id for dynamic points, 0 otherwise.
    pub track_id: u64,
    /// The descriptor family as u32 (values of `evsbox_vision::features::DescriptorKind`).
    pub descriptor_kind: u32,
    /// Bytes of `descriptor` in use.
    pub descriptor_len: u32,
    /// Descriptor bytes.
    pub descriptor: [u8; MAX_DESCRIPTOR_BYTES],
}

/// Reply header: what the snapshot holds and where the static layer lives.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct MapSnapshotDescriptor {
    /// Kind [`crate::message_header::MessageKind::MapSnapshotReply`].
    pub header: MessageHeader,
    /// Echo of the request.
    pub query_id: u64,
    /// Time the snapshot represents, µs.
    pub t_us: u64,
    /// Version of the static map file.
    pub static_map_version: u64,
    /// Version of the dynamic layers (bumped on every change).
    pub dynamic_version: u64,
    /// Points in the static map.
    pub static_points: u64,
    /// Scene-update points in the reply slice.
    pub scene_update_points: u32,
    /// Dynamic points in the reply slice.
    pub dynamic_points: u32,
    /// 1 when the reply was cut at `max_points`.
    pub truncated: u32,
    /// 0 = ok, else an error code (1 = no static map loaded).
    pub status: u32,
    /// Path of the static map file to map read-only (empty when none is loaded).
    pub static_map_path: FixedStr<256>,
}

/// Published by the mapserver whenever a layer changes.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct MapVersionChanged {
    /// Kind [`crate::message_header::MessageKind::MapVersionChanged`].
    pub header: MessageHeader,
    /// Static map version now served.
    pub static_map_version: u64,
    /// Dynamic layers version now served.
    pub dynamic_version: u64,
}

/// Header of the tracked people's floor positions at one frame; the payload is a slice of
/// [`TrackFloor`].
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct TrackFloorsHeader {
    /// Kind [`crate::message_header::MessageKind::TrackFloors`].
    pub header: MessageHeader,
    /// Frame they come from.
    pub frame_id: u64,
    /// Observation time on the box clock, µs.
    pub t_us: u64,
    /// Tracks in the payload.
    pub count: u32,
    /// Padding; zero.
    pub reserved: u32,
}

/// Where one tracked person stood on the floor at a frame, in the map frame.
#[derive(Clone, Copy, Debug, Default, ZeroCopySend)]
#[repr(C)]
pub struct TrackFloor {
    /// The tracker's id.
    pub track_id: u64,
    /// Floor position (map x, y), m.
    pub floor: [f64; 2],
    /// One σ of the position per axis, m.
    pub sigma_m: f64,
}

impl Default for MapPoint {
    fn default() -> Self {
        // SAFETY: every field is an integer, float or array of those; all-zero is valid.
        unsafe { core::mem::zeroed() }
    }
}
