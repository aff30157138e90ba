//! depth → mapserver: world-frame features on moving objects (paper eq. 4–5).
//!
//! Producer: depth. Consumer: mapserver. Payload: a slice of [`DynamicFeature`].

use iceoryx2::prelude::ZeroCopySend;

use crate::message_header::MessageHeader;

/// Largest descriptor in bytes (XFeat: 64 × f32).
pub const MAX_DESCRIPTOR_BYTES: usize = 256;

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
    /// The descriptor family as u32, the values of `evsbox_vision::features::DescriptorKind`
    /// (1 ORB, 32 bytes binary; 2 XFeat, 64 × f32 L2-normalized): the wire keeps the number,
    /// the vision crate owns its meaning.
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
    /// Descriptor family of all of them (`evsbox_vision::features::DescriptorKind` values).
    pub descriptor_kind: u32,
}

impl Default for DynamicFeature {
    fn default() -> Self {
        // SAFETY: every field is an integer, float or array of those; all-zero is valid.
        unsafe { core::mem::zeroed() }
    }
}
