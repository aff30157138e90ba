//! depth → optimizer: the box's RGB crop of each tracked object at a frame, for view-normalized
//! matching of the box's people in the phone's image (issue #21 item 2).
//!
//! Producer: depth, once per frame it places people in. Consumer: the optimizer, which keeps
//! the newest crop of each track in memory only. Payload: the crops' gray pixels one after
//! another; the header says where each begins. Crops are pictures of people: no process writes
//! them to disk.

use iceoryx2::prelude::ZeroCopySend;

use crate::message_header::MessageHeader;

/// Most crops in one message (tracks of one frame that get one).
pub const MAX_CROPS_PER_FRAME: usize = 12;
/// Most pixels of one crop: the depth stage shrinks a larger one by a whole factor.
pub const MAX_CROP_PIXELS: usize = 256 * 256;

/// One crop: which object, the camera of the crop itself and where the object stands.
#[derive(Clone, Copy, Debug, Default, ZeroCopySend)]
#[repr(C)]
pub struct ObjectCropEntry {
    /// The tracker's id.
    pub track_id: u64,
    /// Crop size, px; its pixels are `width × height` bytes of the payload.
    pub width: u32,
    /// Crop size, px.
    pub height: u32,
    /// Byte offset of its pixels in the payload.
    pub offset: u32,
    /// The lens model of `distortion` (0 Brown–Conrady, 1 Kannala–Brandt).
    pub lens_model: u32,
    /// The crop's own pinhole: focal lengths and principal point, px.
    pub fx: f64,
    /// See `fx`.
    pub fy: f64,
    /// See `fx`.
    pub cx: f64,
    /// See `fx`.
    pub cy: f64,
    /// The box RGB camera's distortion terms.
    pub distortion: [f64; 5],
    /// The box RGB camera's pose: world-from-camera rotation as a unit quaternion (w, x, y, z).
    pub rotation: [f64; 4],
    /// World-from-camera translation, m.
    pub translation: [f64; 3],
    /// Where the object stands (median of its dynamic points), world frame, m.
    pub centre: [f64; 3],
    /// Covariance of `centre`, upper triangle (xx, xy, xz, yy, yz, zz), m².
    pub covariance: [f32; 6],
}

/// User header of an object-crops message.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct ObjectCropsHeader {
    /// Kind [`crate::message_header::MessageKind::ObjectCrops`].
    pub header: MessageHeader,
    /// Frame they come from.
    pub frame_id: u64,
    /// The frame's time on the box clock, µs.
    pub t_us: u64,
    /// Entries of `crops` in use.
    pub count: u32,
    /// Padding; zero.
    pub reserved: u32,
    /// The crops.
    pub crops: [ObjectCropEntry; MAX_CROPS_PER_FRAME],
}
