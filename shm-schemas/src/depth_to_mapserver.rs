//! depth → mapserver: world-frame features on moving objects (paper eq. 4–5).
//!
//! Producer: depth. Consumer: mapserver. Payload: a slice of [`DynamicFeature`].

use iceoryx2::prelude::ZeroCopySend;

use crate::message_header::MessageHeader;

/// Largest descriptor in bytes (XFeat: 64 × f32).
pub const MAX_DESCRIPTOR_BYTES: usize = 256;

/// Descriptor family; a map and a query of different kinds cannot be matched.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum DescriptorKind {
    /// ORB, 32 bytes binary (Hamming).
    Orb = 1,
    /// XFeat, 64 × f32 L2-normalized.
    XFeat = 2,
}

/// One feature on a moving object, back-projected into the map frame.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct DynamicFeature {
    /// Track it lies on.
    pub track_id: u64,
    /// World (map-frame) position, metres.
    pub position: [f64; 3],
    /// Covariance of `position`, upper triangle row-major (xx, xy, xz, yy, yz, zz), m²;
    /// elongated along the box camera's viewing ray.
    pub covariance: [f32; 6],
    /// Pixel in the event image where it was observed.
    pub pixel: [f32; 2],
    /// Bytes of `descriptor` in use.
    pub descriptor_len: u32,
    /// [`DescriptorKind`] as u32.
    pub descriptor_kind: u32,
    /// Descriptor bytes.
    pub descriptor: [u8; MAX_DESCRIPTOR_BYTES],
}

/// User header of a dynamic-features message.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct DynamicFeaturesHeader {
    /// Kind [`crate::message_header::MessageKind::DynamicFeatures`].
    pub header: MessageHeader,
    /// Frame they come from.
    pub frame_id: u64,
    /// Observation time on the event clock, µs.
    pub t_us: u64,
    /// Features in the payload.
    pub count: u32,
    /// [`DescriptorKind`] of all of them.
    pub descriptor_kind: u32,
}

impl Default for DynamicFeature {
    fn default() -> Self {
        // SAFETY: every field is an integer, float or array of those; all-zero is valid.
        unsafe { core::mem::zeroed() }
    }
}
