//! preprocess → tracker and depth: an RGB frame with the event image of its exposure.
//!
//! Producer: preprocess. Consumers: tracker, depth. The payload holds up to
//! [`MAX_PLANES`] images back to back, each described by a [`PlaneDesc`].
//! Never: pointers into other processes' memory; everything is inside the sample.

use iceoryx2::prelude::ZeroCopySend;

use crate::message_header::MessageHeader;

/// Most image planes one frame pair carries.
pub const MAX_PLANES: usize = 4;

/// What a plane holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum PlaneKind {
    /// Unused slot.
    None = 0,
    /// The RGB frame (possibly resized), 8-bit, format given by `PlaneDesc::pixel_format`.
    Rgb = 1,
    /// Polarity-signed event counts (i16), blurred as configured.
    EventSignedCount = 2,
    /// Unsigned event counts of both polarities (u16).
    EventCount = 3,
    /// Time surface: µs since the window start of the last event at each pixel (f32).
    EventTimeSurface = 4,
}

/// Element type of a plane.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum ElementType {
    /// u8
    U8 = 1,
    /// i16
    I16 = 2,
    /// u16
    U16 = 3,
    /// f32
    F32 = 4,
}

/// Where one image lives in the payload.
#[derive(Clone, Copy, Debug, Default, ZeroCopySend)]
#[repr(C)]
pub struct PlaneDesc {
    /// [`PlaneKind`] as u32 (0 = unused).
    pub kind: u32,
    /// [`ElementType`] as u32.
    pub element: u32,
    /// Channels per pixel.
    pub channels: u32,
    /// For RGB planes, [`crate::capture_to_preprocess::PixelFormat`] as u32.
    pub pixel_format: u32,
    /// Image size.
    pub width: u32,
    /// Image size.
    pub height: u32,
    /// Bytes per row.
    pub stride: u32,
    /// Byte offset of the first row in the payload.
    pub offset: u64,
    /// Bytes of the plane.
    pub len: u64,
}

impl PlaneDesc {
    /// A plane of rows without padding at `offset`.
    pub fn tight(
        kind: PlaneKind,
        element: ElementType,
        channels: u32,
        pixel_format: u32,
        width: u32,
        height: u32,
        offset: u64,
    ) -> Self {
        let stride = width * channels * element.bytes() as u32;
        Self {
            kind: kind as u32,
            element: element as u32,
            channels,
            pixel_format,
            width,
            height,
            stride,
            offset,
            len: stride as u64 * height as u64,
        }
    }
}

/// User header of a frame pair; payload is `[u8]` holding the planes.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct FramePairHeader {
    /// Kind [`crate::message_header::MessageKind::FramePair`].
    pub header: MessageHeader,
    /// Frame id of the RGB frame.
    pub frame_id: u64,
    /// Event-clock window that the event planes cover, µs.
    pub window_begin_us: u64,
    /// End of the window, µs (exclusive).
    pub window_end_us: u64,
    /// Events accumulated into the event planes.
    pub event_count: u64,
    /// Gaussian kernel size applied to the event planes (0 = none, else 3/5/7/9).
    pub blur_kernel: u32,
    /// 1 when all events of the window arrived, 0 when the pair went out after the wait bound.
    pub complete: u32,
    /// Whether the planes were undistorted with the calibration (1) or not (0).
    pub undistorted: u32,
    /// Planes in use.
    pub plane_count: u32,
    /// Plane descriptions; slots past `plane_count` are zeroed.
    pub planes: [PlaneDesc; MAX_PLANES],
}

/// Why a plane of a frame pair cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlaneError {
    /// The pair has no plane of that kind and element type.
    #[error(
        "frame pair {frame} has no {kind:?} plane of {element:?} (preprocess must publish one)"
    )]
    Missing {
        /// Frame.
        frame: u64,
        /// Plane kind asked for.
        kind: PlaneKind,
        /// Element type asked for.
        element: ElementType,
    },
    /// The plane lies outside the payload or is inconsistent.
    #[error("frame pair {frame}: plane {width}×{height}×{channels}, stride {stride}, at {offset}+{len} does not fit a {payload}-byte payload")]
    OutOfBounds {
        /// Frame.
        frame: u64,
        /// Size.
        width: u32,
        /// Size.
        height: u32,
        /// Channels.
        channels: u32,
        /// Bytes per row.
        stride: u32,
        /// Offset.
        offset: u64,
        /// Length.
        len: u64,
        /// Payload bytes.
        payload: usize,
    },
}

impl ElementType {
    /// Bytes of one element.
    pub fn bytes(self) -> usize {
        match self {
            ElementType::U8 => 1,
            ElementType::I16 | ElementType::U16 => 2,
            ElementType::F32 => 4,
        }
    }
}

/// A plane of a received frame pair, checked against its payload.
#[derive(Debug, Clone, Copy)]
pub struct PlaneView<'a> {
    /// Its description.
    pub desc: PlaneDesc,
    payload: &'a [u8],
    row_bytes: usize,
}

impl<'a> PlaneView<'a> {
    /// Width, px.
    pub fn width(&self) -> usize {
        self.desc.width as usize
    }

    /// Height, px.
    pub fn height(&self) -> usize {
        self.desc.height as usize
    }

    /// The bytes of row `y` (without stride padding).
    pub fn row(&self, y: usize) -> &'a [u8] {
        let start = self.desc.offset as usize + y * self.desc.stride as usize;
        &self.payload[start..start + self.row_bytes]
    }

    /// An 8-bit image plane as gray levels (BT.601 luma in fixed point), row-major without
    /// padding; None for pixel formats other than Mono8, Rgb8 and Bgr8.
    pub fn to_gray(&self) -> Option<Vec<u8>> {
        use crate::capture_to_preprocess::PixelFormat;
        let weights = match (
            PixelFormat::from_u32(self.desc.pixel_format),
            self.desc.channels,
        ) {
            (Some(PixelFormat::Mono8), 1) => None,
            (Some(PixelFormat::Rgb8), 3) => Some([77u32, 150, 29]),
            (Some(PixelFormat::Bgr8), 3) => Some([29u32, 150, 77]),
            _ => return None,
        };
        let mut gray = Vec::with_capacity(self.width() * self.height());
        for y in 0..self.height() {
            let row = self.row(y);
            match weights {
                None => gray.extend_from_slice(row),
                Some([a, b, c]) => gray.extend(row.chunks_exact(3).map(|p| {
                    ((p[0] as u32 * a + p[1] as u32 * b + p[2] as u32 * c + 128) >> 8) as u8
                })),
            }
        }
        Some(gray)
    }

    /// A u16 plane as values, row-major without padding.
    pub fn to_u16(&self) -> Vec<u16> {
        let mut out = Vec::new();
        self.read_u16_into(&mut out);
        out
    }

    /// As [`Self::to_u16`], into a buffer kept across frames (no allocation per frame).
    pub fn read_u16_into(&self, out: &mut Vec<u16>) {
        out.clear();
        out.reserve(self.width() * self.height());
        for y in 0..self.height() {
            out.extend(
                self.row(y)
                    .chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]])),
            );
        }
    }
}

impl FramePairHeader {
    /// Appends a plane of tight rows (`bytes`, little-endian elements) to `payload`, aligned
    /// to 4 bytes, and describes it in the next free slot; false when all slots are used or
    /// `bytes` does not hold width × height × channels elements.
    #[allow(clippy::too_many_arguments)]
    pub fn push_plane(
        &mut self,
        payload: &mut Vec<u8>,
        kind: PlaneKind,
        element: ElementType,
        channels: u32,
        pixel_format: u32,
        width: u32,
        height: u32,
        bytes: &[u8],
    ) -> bool {
        let slot = self.plane_count as usize;
        let expected = width as usize * height as usize * channels as usize * element.bytes();
        if slot >= MAX_PLANES || bytes.len() != expected {
            return false;
        }
        while !payload.len().is_multiple_of(4) {
            payload.push(0);
        }
        self.planes[slot] = PlaneDesc::tight(
            kind,
            element,
            channels,
            pixel_format,
            width,
            height,
            payload.len() as u64,
        );
        payload.extend_from_slice(bytes);
        self.plane_count += 1;
        true
    }

    /// The first plane of `kind` with `element` elements, checked to lie inside `payload`
    /// (a pair from another process is never trusted).
    pub fn plane<'a>(
        &self,
        kind: PlaneKind,
        element: ElementType,
        payload: &'a [u8],
    ) -> Result<PlaneView<'a>, PlaneError> {
        let planes = &self.planes[..(self.plane_count as usize).min(MAX_PLANES)];
        let desc = *planes
            .iter()
            .find(|p| p.kind == kind as u32 && p.element == element as u32)
            .ok_or(PlaneError::Missing {
                frame: self.frame_id,
                kind,
                element,
            })?;
        let bad = || PlaneError::OutOfBounds {
            frame: self.frame_id,
            width: desc.width,
            height: desc.height,
            channels: desc.channels,
            stride: desc.stride,
            offset: desc.offset,
            len: desc.len,
            payload: payload.len(),
        };
        let (w, h, c) = (
            desc.width as usize,
            desc.height as usize,
            desc.channels as usize,
        );
        let row_bytes = w
            .checked_mul(c)
            .and_then(|v| v.checked_mul(element.bytes()))
            .ok_or_else(bad)?;
        let stride = desc.stride as usize;
        let start = usize::try_from(desc.offset).map_err(|_| bad())?;
        if w == 0 || h == 0 || c == 0 || stride < row_bytes {
            return Err(bad());
        }
        let needed = stride
            .checked_mul(h - 1)
            .and_then(|b| b.checked_add(row_bytes))
            .ok_or_else(bad)?;
        if start
            .checked_add(needed)
            .is_none_or(|end| end > payload.len())
            || needed as u64 > desc.len
        {
            return Err(bad());
        }
        Ok(PlaneView {
            desc,
            payload,
            row_bytes,
        })
    }
}
