//! The event image blur equals OpenCV's `GaussianBlur` (σ derived from the kernel size,
//! reflect-101 borders) for every kernel of paper Table 4.

use evsbox_preprocess::event_image::EventImage;
use evsbox_vision::opencv_backend::gaussian_blur_f32;

#[test]
fn blur_matches_opencv_for_3_5_7_9() {
    let (w, h) = (97, 61);
    let mut state = 7u64;
    let mut image = EventImage::new(w, h);
    for v in image.signed.iter_mut() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        *v = (state % 9) as f32 - 4.0;
    }
    let original = image.signed.clone();
    for k in [3usize, 5, 7, 9] {
        image.signed.copy_from_slice(&original);
        image.blur(k);
        let reference = gaussian_blur_f32(&original, w, h, k as i32).unwrap();
        let worst = image
            .signed
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "kernel {k}: max difference {worst}");
    }
}
