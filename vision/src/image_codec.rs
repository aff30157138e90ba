//! Still images in and out of their file formats (JPEG, PNG), in pure Rust.
//!
//! Owns: decoding an encoded photo into 8-bit gray or RGB the way the pipeline expects it
//! (EXIF orientation applied, gray by the ITU-R BT.601 weights OpenCV uses), and encoding
//! gray PNGs. Never: reading or writing files — callers hand it bytes — or decoding formats
//! other than JPEG and PNG.
//!
//! Why not OpenCV's imgcodecs: Debian's build of it links GDAL, GDCM, libde265 and 120 more
//! libraries, and loading them cost every `evsbox` command and daemon start about 90 ms
//! before `main` ran. The rest of OpenCV loads in 6 ms.

use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader};
use std::io::Cursor;

/// An 8-bit image, row-major, `channels` bytes a pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image8 {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// `width * height * channels` bytes.
    pub pixels: Vec<u8>,
}

/// Why an image could not be decoded or encoded.
#[derive(Debug, thiserror::Error)]
pub enum ImageCodecError {
    /// The bytes are neither JPEG nor PNG.
    #[error("not a JPEG or PNG image")]
    Unsupported,
    /// The decoder refused the bytes (truncated, corrupt, too large).
    #[error("the image cannot be decoded")]
    Decode(#[source] image::ImageError),
    /// The image decoded to no pixels.
    #[error("the image has no pixels")]
    Empty,
    /// Encoding failed (only for inconsistent sizes).
    #[error("the image cannot be encoded")]
    Encode(#[source] image::ImageError),
}

/// The format of `bytes` by its magic number, when it is one this module reads.
pub fn sniff(bytes: &[u8]) -> Option<ImageFormat> {
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(ImageFormat::Png)
    } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(ImageFormat::Jpeg)
    } else {
        None
    }
}

fn decode(bytes: &[u8]) -> Result<DynamicImage, ImageCodecError> {
    let format = sniff(bytes).ok_or(ImageCodecError::Unsupported)?;
    let mut decoder = ImageReader::with_format(Cursor::new(bytes), format)
        .into_decoder()
        .map_err(ImageCodecError::Decode)?;
    // Phones store portrait photos as landscape pixels plus an EXIF rotation; the camera
    // model and the surveyed poses are of the image as displayed, as OpenCV's imread gives it.
    let orientation = decoder.orientation().map_err(ImageCodecError::Decode)?;
    let mut image = DynamicImage::from_decoder(decoder).map_err(ImageCodecError::Decode)?;
    image.apply_orientation(orientation);
    if image.width() == 0 || image.height() == 0 {
        return Err(ImageCodecError::Empty);
    }
    Ok(image)
}

/// Decodes a JPEG or PNG to 8-bit gray.
pub fn decode_gray(bytes: &[u8]) -> Result<Image8, ImageCodecError> {
    let image = decode(bytes)?;
    let (width, height) = (image.width(), image.height());
    let pixels = match image {
        DynamicImage::ImageLuma8(gray) => gray.into_raw(),
        other => other.to_rgb8().chunks_exact(3).map(luma_bt601).collect(),
    };
    Ok(Image8 {
        width,
        height,
        pixels,
    })
}

/// Decodes a JPEG or PNG to interleaved 8-bit RGB.
pub fn decode_rgb(bytes: &[u8]) -> Result<Image8, ImageCodecError> {
    let image = decode(bytes)?;
    let (width, height) = (image.width(), image.height());
    Ok(Image8 {
        width,
        height,
        pixels: image.to_rgb8().into_raw(),
    })
}

/// Encodes 8-bit gray pixels as a PNG.
pub fn encode_png_gray(width: u32, height: u32, gray: &[u8]) -> Result<Vec<u8>, ImageCodecError> {
    encode_png(width, height, gray, image::ExtendedColorType::L8)
}

/// Encodes 8-bit interleaved RGB pixels as a PNG.
pub fn encode_png_rgb(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>, ImageCodecError> {
    encode_png(width, height, rgb, image::ExtendedColorType::Rgb8)
}

fn encode_png(
    width: u32,
    height: u32,
    pixels: &[u8],
    color: image::ExtendedColorType,
) -> Result<Vec<u8>, ImageCodecError> {
    let mut out = Vec::new();
    image::write_buffer_with_format(
        &mut Cursor::new(&mut out),
        pixels,
        width,
        height,
        color,
        ImageFormat::Png,
    )
    .map_err(ImageCodecError::Encode)?;
    Ok(out)
}

/// Gray from RGB with OpenCV's fixed-point BT.601 weights (`cvtColor(RGB2GRAY)`), so a photo
/// gives the same gray here as it did through `imread(IMREAD_GRAYSCALE)`.
pub fn luma_bt601(rgb: &[u8]) -> u8 {
    let (r, g, b) = (rgb[0] as u32, rgb[1] as u32, rgb[2] as u32);
    ((r * 4899 + g * 9617 + b * 1868 + (1 << 13)) >> 14) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gray_of_a_color_png_uses_bt601_weights() {
        // Pure red, green, blue and white pixels.
        let rgb = [255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255];
        let gray = decode_gray(&encode_png_rgb(4, 1, &rgb).unwrap()).unwrap();
        assert_eq!((gray.width, gray.height), (4, 1));
        assert_eq!(gray.pixels, vec![76, 150, 29, 255]);
    }

    #[test]
    fn gray_png_round_trips() {
        let gray: Vec<u8> = (0..48).map(|i| (i * 5) as u8).collect();
        let png = encode_png_gray(8, 6, &gray).unwrap();
        let back = decode_gray(&png).unwrap();
        assert_eq!((back.width, back.height), (8, 6));
        assert_eq!(back.pixels, gray);
        assert_eq!(decode_rgb(&png).unwrap().pixels.len(), 8 * 6 * 3);
    }

    #[test]
    fn other_formats_and_truncated_files_are_refused() {
        assert!(matches!(
            decode_gray(b"GIF89a......"),
            Err(ImageCodecError::Unsupported)
        ));
        let png = encode_png_gray(16, 16, &[9; 256]).unwrap();
        assert!(matches!(
            decode_gray(&png[..png.len() / 2]),
            Err(ImageCodecError::Decode(_))
        ));
    }

    #[test]
    fn a_jpeg_decodes_to_its_gray_within_compression_error() {
        let rgb: Vec<u8> = (0..64 * 64)
            .flat_map(|i| {
                let v = ((i % 64) * 4) as u8;
                [v, v, v]
            })
            .collect();
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
            .encode(&rgb, 64, 64, image::ExtendedColorType::Rgb8)
            .unwrap();
        let gray = decode_gray(&jpeg).unwrap();
        assert_eq!((gray.width, gray.height), (64, 64));
        let worst = gray
            .pixels
            .iter()
            .zip(rgb.chunks_exact(3))
            .map(|(g, p)| (*g as i32 - p[0] as i32).abs())
            .max()
            .unwrap();
        assert!(worst <= 6, "worst gray error {worst}");
    }
}
