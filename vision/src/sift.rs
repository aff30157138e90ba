//! SIFT features through OpenCV: the detector the COLMAP/HLoc peer uses, whose keypoints are
//! interpolated to a fraction of a pixel in position and scale (ORB's FAST corners lie on
//! integer pixels of their pyramid level). On the real facade that precision, not the number
//! of matches or points, is what separated evsbox from the peer (README, Real photos).
//!
//! The descriptor is RootSIFT (L1-normalized, square-rooted) folded to 64 dimensions by
//! summing each pair of adjacent orientation bins, then L2-normalized: the same layout as
//! XFeat's (64 unit f32, cosine similarity), so that maps, observations, the wire and the
//! matchers carry it unchanged. SIFT reports one keypoint per dominant orientation; only the
//! strongest of those at one position is kept.
//!
//! Owns: SIFT extraction. Never: matching (the cosine matcher does it) or files.

use opencv::core::KeyPoint;
use opencv::prelude::*;

use crate::features::{
    detect_and_compute, DescriptorKind, Descriptors, FeatureError, FeatureExtractor, Features,
    GrayImage, Keypoint,
};

/// OpenCV's SIFT with evsbox's settings.
pub struct SiftExtractor {
    sift: opencv::core::Ptr<opencv::features2d::SIFT>,
}

/// Contrast threshold (OpenCV divides it by the 3 layers per octave): 0.02 keeps about as many
/// keypoints as COLMAP's default peak threshold (0.02 / 3) does.
const CONTRAST_THRESHOLD: f64 = 0.02;

impl SiftExtractor {
    /// At most `max_features` keypoints per image (the strongest).
    pub fn new(max_features: usize) -> Result<Self, FeatureError> {
        let sift = opencv::features2d::SIFT::create(
            max_features.min(i32::MAX as usize) as i32,
            3,
            CONTRAST_THRESHOLD,
            10.0,
            1.6,
        )?;
        Ok(Self { sift })
    }
}

/// RootSIFT of a 128-bin SIFT descriptor, folded to 64 and L2-normalized.
pub fn fold_root_sift(row: &[f32]) -> [f32; 64] {
    let l1 = row.iter().map(|v| v.abs()).sum::<f32>().max(1e-9);
    let mut folded = [0f32; 64];
    for (j, out) in folded.iter_mut().enumerate() {
        let a = row.get(2 * j).copied().unwrap_or(0.0).max(0.0);
        let b = row.get(2 * j + 1).copied().unwrap_or(0.0).max(0.0);
        *out = (a / l1).sqrt() + (b / l1).sqrt();
    }
    let l2 = folded.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-9);
    folded.iter_mut().for_each(|v| *v /= l2);
    folded
}

impl FeatureExtractor for SiftExtractor {
    fn kind(&self) -> DescriptorKind {
        DescriptorKind::Sift
    }

    fn extract(&mut self, image: &GrayImage<'_>) -> Result<Features, FeatureError> {
        let (keypoints, descriptors) = detect_and_compute(&mut self.sift, image)?;
        let mut out = Features {
            keypoints: Vec::with_capacity(keypoints.len()),
            descriptors: Descriptors::empty(DescriptorKind::Sift),
        };
        if keypoints.is_empty() {
            return Ok(out);
        }
        if descriptors.rows() != keypoints.len() as i32 || descriptors.cols() != 128 {
            return Err(FeatureError::Backend(format!(
                "SIFT returned a {}×{} descriptor matrix for {} keypoints",
                descriptors.rows(),
                descriptors.cols(),
                keypoints.len()
            )));
        }
        let kps: Vec<KeyPoint> = keypoints.to_vec();
        let mut order: Vec<usize> = (0..kps.len()).collect();
        order.sort_by(|&a, &b| kps[b].response().total_cmp(&kps[a].response()));
        let mut seen = std::collections::HashSet::new();
        for i in order {
            let k = &kps[i];
            // One keypoint per position (to 1/8 px): the others are its other orientations.
            if !seen.insert(((k.pt().x * 8.0) as i32, (k.pt().y * 8.0) as i32)) {
                continue;
            }
            let row = descriptors.at_row::<f32>(i as i32)?;
            let folded = fold_root_sift(row);
            let bytes: Vec<u8> = folded.iter().flat_map(|v| v.to_le_bytes()).collect();
            out.keypoints.push(Keypoint {
                x: k.pt().x,
                y: k.pt().y,
                size: k.size(),
                angle: k.angle(),
                response: k.response(),
                // SIFT packs octave and layer; nothing downstream reads levels of this kind.
                octave: 0,
            });
            out.descriptors.push(&bytes);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folded_root_sift_is_a_unit_vector_that_keeps_the_bins_apart() {
        let mut row = [0f32; 128];
        row[0] = 9.0;
        row[1] = 7.0;
        row[64] = 16.0;
        let d = fold_root_sift(&row);
        let norm: f32 = d.iter().map(|v| v * v).sum();
        assert!((norm - 1.0).abs() < 1e-5, "{norm}");
        // sqrt(9/32) + sqrt(7/32) against sqrt(16/32), before the L2 normalization.
        let (a, b) = (
            (9f32 / 32.0).sqrt() + (7f32 / 32.0).sqrt(),
            (16f32 / 32.0).sqrt(),
        );
        assert!((d[0] / d[32] - a / b).abs() < 1e-5, "{} {}", d[0], d[32]);
        assert!(d[1..32].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn sift_finds_subpixel_keypoints_on_a_textured_image() {
        // A blob pattern: SIFT places blob centres off the integer grid.
        let (w, h) = (160usize, 120usize);
        let mut pixels = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f32 / 7.3, y as f32 / 5.1);
                let v = (fx.sin() * fy.cos() + (0.37 * fx + 0.21 * fy).sin()) * 60.0 + 128.0;
                pixels[y * w + x] = v.clamp(0.0, 255.0) as u8;
            }
        }
        let image = GrayImage::new(w, h, &pixels).unwrap();
        let features = SiftExtractor::new(500).unwrap().extract(&image).unwrap();
        assert!(
            features.keypoints.len() >= 20,
            "{}",
            features.keypoints.len()
        );
        assert_eq!(features.descriptors.len(), features.keypoints.len());
        assert_eq!(features.descriptors.kind, DescriptorKind::Sift);
        let off_grid = features
            .keypoints
            .iter()
            .filter(|k| (k.x - k.x.round()).abs() > 0.05 || (k.y - k.y.round()).abs() > 0.05)
            .count();
        assert!(
            off_grid * 2 > features.keypoints.len(),
            "{off_grid} of {} keypoints off the pixel grid",
            features.keypoints.len()
        );
    }
}
