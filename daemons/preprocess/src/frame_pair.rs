//! Assembles a FramePair: the RGB frame (resized for the tracker when configured) and the
//! blurred event image of its exposure, as planes of one payload.
//!
//! Owns: the payload layout (planes back to back, each described in the header) and the
//! bilinear resize. Never: decides when a pair is due (the daemon loop does, with the wait
//! bound).

use evsbox_schemas::capture_to_preprocess::PixelFormat;
use evsbox_schemas::preprocess_to_tracker::{ElementType, FramePairHeader, PlaneDesc, PlaneKind};

use crate::event_image::EventImage;

/// Bilinear resize of an interleaved 8-bit image with `channels` channels.
pub fn resize_u8(src: &[u8], w: usize, h: usize, channels: usize, dw: usize, dh: usize) -> Vec<u8> {
    if (w, h) == (dw, dh) {
        return src.to_vec();
    }
    let mut out = vec![0u8; dw * dh * channels];
    let sx = w as f32 / dw as f32;
    let sy = h as f32 / dh as f32;
    for y in 0..dh {
        let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (h - 1) as f32);
        let y0 = fy as usize;
        let y1 = (y0 + 1).min(h - 1);
        let ay = fy - y0 as f32;
        for x in 0..dw {
            let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (w - 1) as f32);
            let x0 = fx as usize;
            let x1 = (x0 + 1).min(w - 1);
            let ax = fx - x0 as f32;
            for c in 0..channels {
                let p = |xx: usize, yy: usize| src[(yy * w + xx) * channels + c] as f32;
                let top = p(x0, y0) * (1.0 - ax) + p(x1, y0) * ax;
                let bottom = p(x0, y1) * (1.0 - ax) + p(x1, y1) * ax;
                out[(y * dw + x) * channels + c] = (top * (1.0 - ay) + bottom * ay + 0.5) as u8;
            }
        }
    }
    out
}

/// Lays out `rgb` (already at its final size) and the signed event image as planes; returns
/// the header fields for the planes and the payload bytes.
pub fn build_payload(
    rgb: &[u8],
    rgb_width: usize,
    rgb_height: usize,
    rgb_format: PixelFormat,
    image: &EventImage,
    header: &mut FramePairHeader,
    payload: &mut Vec<u8>,
) {
    payload.clear();
    let channels = rgb_format.bytes_per_pixel();
    header.planes[0] = PlaneDesc {
        kind: PlaneKind::Rgb as u32,
        element: ElementType::U8 as u32,
        channels: channels as u32,
        pixel_format: rgb_format as u32,
        width: rgb_width as u32,
        height: rgb_height as u32,
        stride: (rgb_width * channels) as u32,
        offset: 0,
        len: rgb.len() as u64,
    };
    payload.extend_from_slice(rgb);
    // f32 plane aligned to 4 bytes
    while !payload.len().is_multiple_of(4) {
        payload.push(0);
    }
    let offset = payload.len() as u64;
    for v in &image.signed {
        payload.extend_from_slice(&v.to_le_bytes());
    }
    header.planes[1] = PlaneDesc {
        kind: PlaneKind::EventSignedCount as u32,
        element: ElementType::F32 as u32,
        channels: 1,
        pixel_format: 0,
        width: image.width as u32,
        height: image.height as u32,
        stride: (image.width * 4) as u32,
        offset,
        len: (image.signed.len() * 4) as u64,
    };
    let offset = payload.len() as u64;
    for i in 0..image.on_off.len() {
        payload.extend_from_slice(&(image.count(i) as u16).to_le_bytes());
    }
    header.planes[2] = PlaneDesc {
        kind: PlaneKind::EventCount as u32,
        element: ElementType::U16 as u32,
        channels: 1,
        pixel_format: 0,
        width: image.width as u32,
        height: image.height as u32,
        stride: (image.width * 2) as u32,
        offset,
        len: (image.on_off.len() * 2) as u64,
    };
    header.plane_count = 3;
    header.event_count = image.events;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_halves_a_gradient() {
        let w = 8;
        let src: Vec<u8> = (0..w * 2).map(|i| ((i % w) * 10) as u8).collect();
        let out = resize_u8(&src, w, 2, 1, 4, 1);
        assert_eq!(out, vec![5, 25, 45, 65]);
        assert_eq!(resize_u8(&src, w, 2, 1, w, 2), src);
    }

    #[test]
    fn payload_planes_describe_their_bytes() {
        let mut image = EventImage::new(4, 2);
        image.on_off[5] = 2;
        image.finish();
        image.events = 2;
        let rgb = vec![7u8; 9];
        let mut header = FramePairHeader::zeroed();
        let mut payload = Vec::new();
        build_payload(
            &rgb,
            3,
            1,
            PixelFormat::Rgb8,
            &image,
            &mut header,
            &mut payload,
        );
        let p = header.planes[1];
        assert_eq!(p.offset % 4, 0);
        let at = p.offset as usize + 5 * 4;
        assert_eq!(
            f32::from_le_bytes(payload[at..at + 4].try_into().unwrap()),
            -2.0
        );
        assert_eq!(header.planes[0].len, 9);
        assert_eq!((header.plane_count, header.event_count), (3, 2));
        let c = header.planes[2];
        let at = c.offset as usize + 5 * 2;
        assert_eq!(
            u16::from_le_bytes(payload[at..at + 2].try_into().unwrap()),
            2
        );
        assert_eq!(payload.len() as u64, c.offset + c.len);
    }
}
