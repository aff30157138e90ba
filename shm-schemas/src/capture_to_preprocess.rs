//! capture → preprocess (and any recorder): decoded event chunks and RGB frames.
//!
//! Producer: the capture daemon. Consumers: preprocess, `evsbox record`, monitors.
//! Owns: the packed event layout and the frame header. Never: decoding or pairing logic.

use iceoryx2::prelude::ZeroCopySend;

use crate::message_header::MessageHeader;

// The event vocabulary is owned by the codecs' crate; the wire format reuses it.
pub use evsbox_evt::{Polarity, TriggerEdge};

/// What a [`PackedEvent`] is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum EventKind {
    /// Contrast-detection event at a pixel.
    Cd,
    /// External trigger edge (x holds the channel id).
    ExtTrigger,
}

/// One event in 8 bytes: time offset from the chunk's base time, x with the polarity in the top
/// bit, y with the kind in the top bit. Sensor coordinates need 11 bits, so 15 are plenty.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Default, ZeroCopySend)]
#[repr(C)]
pub struct PackedEvent {
    /// µs since [`EventChunkHeader::base_t_us`].
    pub dt_us: u32,
    x_pol: u16,
    y_kind: u16,
}

const TOP_BIT: u16 = 0x8000;

impl PackedEvent {
    /// A CD event. `x` and `y` must be below 32768 (sensor coordinates are below 2048).
    #[inline]
    pub fn cd(dt_us: u32, x: u16, y: u16, polarity: Polarity) -> Self {
        debug_assert!(x < TOP_BIT && y < TOP_BIT);
        let pol = if polarity == Polarity::On { TOP_BIT } else { 0 };
        Self {
            dt_us,
            x_pol: (x & !TOP_BIT) | pol,
            y_kind: y & !TOP_BIT,
        }
    }

    /// An external-trigger edge on `channel`.
    #[inline]
    pub fn trigger(dt_us: u32, channel: u16, edge: TriggerEdge) -> Self {
        let pol = if edge == TriggerEdge::Rising {
            TOP_BIT
        } else {
            0
        };
        Self {
            dt_us,
            x_pol: (channel & !TOP_BIT) | pol,
            y_kind: TOP_BIT,
        }
    }

    /// Appends the CD events of a 32-pixel vector (bit i of `mask` = pixel `x_base + i`) to
    /// `out` in column order, writing straight into its spare capacity. Branch-free: all 32
    /// slots are written and the count advances by each bit, which beats a loop over set bits
    /// for the dense vectors an IMX636 sends (477 vs 350 Mev/s in the decode benchmark).
    #[inline]
    pub fn push_vector(
        out: &mut Vec<PackedEvent>,
        dt_us: u32,
        x_base: u16,
        y: u16,
        mask: u32,
        polarity: Polarity,
    ) {
        out.reserve(32);
        let len = out.len();
        let pol = if polarity == Polarity::On { TOP_BIT } else { 0 };
        let y_kind = y & !TOP_BIT;
        let spare = &mut out.spare_capacity_mut()[..32];
        let mut n = 0usize;
        for i in 0..32u16 {
            spare[n & 31].write(Self {
                dt_us,
                x_pol: ((x_base + i) & !TOP_BIT) | pol,
                y_kind,
            });
            n += ((mask >> i) & 1) as usize;
        }
        // SAFETY: the first n ≤ 32 spare slots were written above (slot k holds the k-th set
        // bit's event; later writes only go to slots ≥ the current count), and 32 slots were
        // reserved.
        unsafe { out.set_len(len + n) };
    }

    /// The two packed halves (x with polarity in bit 15, y with kind in bit 15), for loops
    /// that decode the bits themselves.
    #[inline]
    pub fn packed_xy(&self) -> (u16, u16) {
        (self.x_pol, self.y_kind)
    }

    /// Kind of event.
    #[inline]
    pub fn kind(&self) -> EventKind {
        if self.y_kind & TOP_BIT != 0 {
            EventKind::ExtTrigger
        } else {
            EventKind::Cd
        }
    }

    /// Column of a CD event, channel id of a trigger.
    #[inline]
    pub fn x(&self) -> u16 {
        self.x_pol & !TOP_BIT
    }

    /// Row of a CD event (0 for triggers).
    #[inline]
    pub fn y(&self) -> u16 {
        self.y_kind & !TOP_BIT
    }

    /// Polarity of a CD event (for a trigger: On = rising).
    #[inline]
    pub fn polarity(&self) -> Polarity {
        if self.x_pol & TOP_BIT != 0 {
            Polarity::On
        } else {
            Polarity::Off
        }
    }

    /// Edge of a trigger event (for a CD event: Rising = On).
    #[inline]
    pub fn edge(&self) -> TriggerEdge {
        match self.polarity() {
            Polarity::On => TriggerEdge::Rising,
            Polarity::Off => TriggerEdge::Falling,
        }
    }
}

impl std::fmt::Debug for PackedEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.kind() {
            EventKind::Cd => write!(
                f,
                "Cd(+{}us, {}, {}, {:?})",
                self.dt_us,
                self.x(),
                self.y(),
                self.polarity()
            ),
            EventKind::ExtTrigger => write!(
                f,
                "Trigger(+{}us, ch {}, {:?})",
                self.dt_us,
                self.x(),
                self.edge()
            ),
        }
    }
}

/// User header of an event chunk; the payload is a slice of [`PackedEvent`] in stream order.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct EventChunkHeader {
    /// Kind [`crate::message_header::MessageKind::EventChunk`].
    pub header: MessageHeader,
    /// Event-clock time that `PackedEvent::dt_us` is relative to (µs, wraps unrolled).
    pub base_t_us: u64,
    /// Time of the first and last event in the chunk.
    pub first_t_us: u64,
    /// Time of the last event in the chunk.
    pub last_t_us: u64,
    /// Number of CD events in the payload.
    pub cd_count: u32,
    /// Number of trigger events in the payload.
    pub trigger_count: u32,
    /// Decode errors since the source started (cumulative).
    pub decode_errors_total: u64,
    /// Chunks that this publisher could not deliver since it started (cumulative).
    pub dropped_chunks_total: u64,
    /// Sensor geometry.
    pub width: u16,
    /// Sensor geometry.
    pub height: u16,
    /// Source id (0 = the box's event camera).
    pub source_id: u32,
}

/// Pixel layout of an [`RgbFrameHeader`] payload.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum PixelFormat {
    /// 8-bit gray.
    Mono8 = 1,
    /// 8-bit R, G, B interleaved.
    Rgb8 = 2,
    /// 8-bit B, G, R interleaved (OpenCV order).
    Bgr8 = 3,
    /// Bayer RGGB, 8 bits.
    BayerRg8 = 4,
    /// Bayer GRBG, 8 bits.
    BayerGr8 = 5,
    /// Bayer BGGR, 8 bits.
    BayerBg8 = 6,
    /// Bayer GBRG, 8 bits.
    BayerGb8 = 7,
    /// YUV 4:2:2 (YUYV).
    Yuyv = 8,
}

impl PixelFormat {
    /// Decodes the wire value.
    pub fn from_u32(value: u32) -> Option<Self> {
        Some(match value {
            1 => Self::Mono8,
            2 => Self::Rgb8,
            3 => Self::Bgr8,
            4 => Self::BayerRg8,
            5 => Self::BayerGr8,
            6 => Self::BayerBg8,
            7 => Self::BayerGb8,
            8 => Self::Yuyv,
            _ => return None,
        })
    }

    /// Bytes per pixel (2 for YUYV, per pixel on average).
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Yuyv => 2,
            _ => 1,
        }
    }
}

/// How a frame's event-clock time was found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum PairingState {
    /// Matched to its trigger edge; `event_clock_t_us` is that edge.
    Paired = 1,
    /// No trigger edge could be matched; `event_clock_t_us` is 0 and must not be used.
    Unpaired = 2,
}

/// User header of an RGB frame; the payload is `height * stride` bytes of pixels.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct RgbFrameHeader {
    /// Kind [`crate::message_header::MessageKind::RgbFrame`].
    pub header: MessageHeader,
    /// Frame counter of the camera (monotonic per camera session).
    pub frame_id: u64,
    /// Camera's own timestamp of the exposure start, ns.
    pub device_timestamp_ns: u64,
    /// Host monotonic clock at arrival, ns.
    pub host_arrival_ns: u64,
    /// Exposure start on the event clock (µs), valid when `pairing` is Paired.
    pub event_clock_t_us: u64,
    /// [`PairingState`] as u32.
    pub pairing: u32,
    /// [`PixelFormat`] as u32.
    pub pixel_format: u32,
    /// Image size.
    pub width: u32,
    /// Image size.
    pub height: u32,
    /// Bytes per row.
    pub stride: u32,
    /// Exposure time, µs.
    pub exposure_us: u32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packed_event_round_trips_fields() {
        for &(x, y, pol) in &[
            (0u16, 0u16, Polarity::Off),
            (1279, 719, Polarity::On),
            (2047, 2047, Polarity::Off),
        ] {
            let e = PackedEvent::cd(123_456, x, y, pol);
            assert_eq!(
                (e.dt_us, e.x(), e.y(), e.polarity(), e.kind()),
                (123_456, x, y, pol, EventKind::Cd)
            );
        }
        let t = PackedEvent::trigger(9, 3, TriggerEdge::Falling);
        assert_eq!(
            (t.kind(), t.x(), t.edge()),
            (EventKind::ExtTrigger, 3, TriggerEdge::Falling)
        );
        assert_eq!(std::mem::size_of::<PackedEvent>(), 8);
    }

    #[test]
    fn vector_expansion_matches_bit_by_bit() {
        for mask in [0u32, 1, 0x8000_0001, 0xFFFF_FFFF, 0x1234_5678] {
            let expected: Vec<PackedEvent> = (0..32)
                .filter(|i| mask >> i & 1 == 1)
                .map(|i| PackedEvent::cd(7, 100 + i as u16, 5, Polarity::Off))
                .collect();
            let mut pushed = vec![PackedEvent::default()];
            PackedEvent::push_vector(&mut pushed, 7, 100, 5, mask, Polarity::Off);
            assert_eq!(&pushed[1..], &expected[..], "mask {mask:#x}");
        }
    }

    #[test]
    fn pixel_format_wire_values() {
        for v in 1..=8 {
            assert_eq!(PixelFormat::from_u32(v).map(|f| f as u32), Some(v));
        }
        assert_eq!(PixelFormat::from_u32(0), None);
    }
}
