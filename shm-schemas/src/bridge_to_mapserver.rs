//! bridge → mapserver: dynamic features that another box of the venue saw (issue #25).
//!
//! Producer: bridge (received over Zenoh, checked, times converted to this box's clock).
//! Consumer: mapserver, which keeps each box's layers apart. Payload: a slice of
//! [`crate::depth_to_mapserver::DynamicFeature`], exactly as the other box's depth stage
//! published them; a message with no features says only that the box is alive.

use iceoryx2::prelude::ZeroCopySend;

use crate::fixed_str::FixedStr;
use crate::message_header::MessageHeader;

/// Longest box name (a Zenoh key chunk: letters, digits, `-`, `_`).
pub const MAX_BOX_NAME: usize = 32;

/// Whether `name` may name a box or a venue: 1 to [`MAX_BOX_NAME`] of `[A-Za-z0-9_-]`, a
/// Zenoh key chunk without wildcards. The bridge checks it on the wire, the mapserver on
/// receipt and in its state files.
pub fn valid_box_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= MAX_BOX_NAME
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

/// User header of a remote-features message.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct RemoteFeaturesHeader {
    /// Kind [`crate::message_header::MessageKind::RemoteFeatures`].
    pub header: MessageHeader,
    /// The box that saw them (its `[bridge] box`).
    pub source_box: FixedStr<MAX_BOX_NAME>,
    /// Its frame id.
    pub frame_id: u64,
    /// Observation time converted to this box's clock, µs (0 in a keep-alive).
    pub t_us: u64,
    /// Features in the payload; 0 = a keep-alive (the box's bridge is heard).
    pub count: u32,
    /// Descriptor family of all of them (`evsbox_vision::features::DescriptorKind` values).
    pub descriptor_kind: u32,
    /// The source's wall clock minus this box's, as measured from the Zenoh timestamps, µs.
    pub clock_offset_us: i64,
}

/// Bit where a track id's venue slot starts. A remote box's tracks reach the optimizer (in
/// snapshots and track floors) as `slot << 48 | id`: `slot` is the mapserver's number for
/// that box (1, 2, … in the order first heard; 0 is this box), so two boxes' track 5 stay
/// two tracks. `evsbox status` lists the slots.
pub const VENUE_SLOT_SHIFT: u32 = 48;

/// Track `track_id` of the box in venue slot `slot`.
pub const fn venue_track_id(slot: u16, track_id: u64) -> u64 {
    ((slot as u64) << VENUE_SLOT_SHIFT) | (track_id & ((1 << VENUE_SLOT_SHIFT) - 1))
}

/// The venue slot a track id belongs to (0 = this box).
pub const fn venue_slot(track_id: u64) -> u16 {
    (track_id >> VENUE_SLOT_SHIFT) as u16
}
