//! Local features: one extractor trait and one matcher trait for every backend. ORB through
//! OpenCV is the backend that is always there; the learned backend (XFeat through ONNX
//! Runtime) implements the same traits. Descriptors carry their kind, so a map built with one
//! kind and a query of another are refused instead of matched into garbage.
//!
//! Owns: keypoints, descriptors and matching. Never: image decoding or files.

use opencv::core::{KeyPoint, Mat, Vector};
use opencv::prelude::*;

/// What produced a descriptor (the values are those of the wire schema's `DescriptorKind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DescriptorKind {
    /// ORB: 256-bit binary, compared by Hamming distance.
    Orb = 1,
    /// XFeat: 64 f32, L2-normalized, compared by cosine similarity.
    XFeat = 2,
    /// SIFT (OpenCV's detector, keypoints placed to a fraction of a pixel): RootSIFT folded
    /// to 64 f32 (adjacent orientation bins summed), L2-normalized, compared by cosine
    /// similarity as XFeat's are (`sift.rs`).
    Sift = 3,
}

impl DescriptorKind {
    /// From the wire/file value.
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Orb),
            2 => Some(Self::XFeat),
            3 => Some(Self::Sift),
            _ => None,
        }
    }

    /// Bytes per descriptor.
    pub fn bytes(self) -> usize {
        match self {
            Self::Orb => 32,
            Self::XFeat | Self::Sift => 256,
        }
    }

    /// Name in files and messages.
    pub fn name(self) -> &'static str {
        match self {
            Self::Orb => "orb",
            Self::XFeat => "xfeat",
            Self::Sift => "sift",
        }
    }

    /// True for the kinds whose descriptors are 64 unit f32 compared by cosine similarity.
    pub fn is_unit_vector(self) -> bool {
        matches!(self, Self::XFeat | Self::Sift)
    }
}

/// A detected keypoint, in pixels of the image it came from (OpenCV convention: pixel
/// centres at integer coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Column, px.
    pub x: f32,
    /// Row, px.
    pub y: f32,
    /// Detector scale (diameter), px.
    pub size: f32,
    /// Orientation, degrees (−1 when none).
    pub angle: f32,
    /// Detector response (higher is stronger).
    pub response: f32,
    /// Pyramid level.
    pub octave: i32,
}

/// Descriptors of one image, row-major, `kind.bytes()` each.
#[derive(Debug, Clone, PartialEq)]
pub struct Descriptors {
    /// Their kind.
    pub kind: DescriptorKind,
    /// `len() * kind.bytes()` bytes.
    pub data: Vec<u8>,
}

impl Descriptors {
    /// No descriptors of `kind`.
    pub fn empty(kind: DescriptorKind) -> Self {
        Self {
            kind,
            data: Vec::new(),
        }
    }

    /// Number of descriptors.
    pub fn len(&self) -> usize {
        self.data.len() / self.kind.bytes()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Descriptor `i`.
    pub fn get(&self, i: usize) -> &[u8] {
        let n = self.kind.bytes();
        &self.data[i * n..(i + 1) * n]
    }

    /// Appends one descriptor (must be `kind.bytes()` long).
    pub fn push(&mut self, descriptor: &[u8]) {
        debug_assert_eq!(descriptor.len(), self.kind.bytes());
        self.data.extend_from_slice(descriptor);
    }
}

/// Keypoints and their descriptors.
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    /// Keypoints.
    pub keypoints: Vec<Keypoint>,
    /// One descriptor per keypoint.
    pub descriptors: Descriptors,
}

/// An 8-bit grayscale image borrowed from the caller.
#[derive(Debug, Clone, Copy)]
pub struct GrayImage<'a> {
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// `width * height` bytes, row-major.
    pub pixels: &'a [u8],
}

impl<'a> GrayImage<'a> {
    /// Checks the size.
    pub fn new(width: usize, height: usize, pixels: &'a [u8]) -> Result<Self, FeatureError> {
        if width == 0 || height == 0 || pixels.len() != width * height {
            return Err(FeatureError::BadImage {
                width,
                height,
                bytes: pixels.len(),
            });
        }
        Ok(Self {
            width,
            height,
            pixels,
        })
    }
}

/// Luma (Rec. 601, integer) of interleaved 8-bit RGB.
pub fn rgb_to_gray(rgb: &[u8]) -> Vec<u8> {
    rgb.chunks_exact(3)
        .map(|p| ((77 * p[0] as u32 + 150 * p[1] as u32 + 29 * p[2] as u32 + 128) >> 8) as u8)
        .collect()
}

/// Why features could not be extracted.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// The pixel buffer does not match the size.
    #[error("image of {width}×{height} needs {} bytes, got {bytes}", width * height)]
    BadImage {
        /// Width.
        width: usize,
        /// Height.
        height: usize,
        /// Bytes given.
        bytes: usize,
    },
    /// OpenCV failed.
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
    /// The learned backend failed (model missing, inference error).
    #[error("{0}")]
    Backend(String),
}

/// Turns images into features.
pub trait FeatureExtractor {
    /// Kind of the descriptors it produces.
    fn kind(&self) -> DescriptorKind;
    /// Features of `image`, strongest first.
    fn extract(&mut self, image: &GrayImage<'_>) -> Result<Features, FeatureError>;
}

/// ORB through OpenCV (oriented FAST + rotated BRIEF, 8-level pyramid).
pub struct OrbExtractor {
    orb: opencv::core::Ptr<opencv::features2d::ORB>,
}

impl OrbExtractor {
    /// At most `max_features` per image.
    pub fn new(max_features: usize) -> Result<Self, FeatureError> {
        let orb = opencv::features2d::ORB::create(
            max_features.min(i32::MAX as usize) as i32,
            1.2,
            8,
            19,
            0,
            2,
            opencv::features2d::ORB_ScoreType::HARRIS_SCORE,
            31,
            12,
        )?;
        Ok(Self { orb })
    }
}

/// One OpenCV detector's keypoints and descriptors (one row each) on `image`.
pub(crate) fn detect_and_compute(
    detector: &mut impl opencv::features2d::Feature2DTrait,
    image: &GrayImage<'_>,
) -> Result<(Vector<KeyPoint>, Mat), FeatureError> {
    let mat = Mat::new_rows_cols_with_data(image.height as i32, image.width as i32, image.pixels)?;
    let mut keypoints: Vector<KeyPoint> = Vector::new();
    let mut descriptors = Mat::default();
    detector.detect_and_compute(
        &mat,
        &opencv::core::no_array(),
        &mut keypoints,
        &mut descriptors,
        false,
    )?;
    Ok((keypoints, descriptors))
}

impl FeatureExtractor for OrbExtractor {
    fn kind(&self) -> DescriptorKind {
        DescriptorKind::Orb
    }

    fn extract(&mut self, image: &GrayImage<'_>) -> Result<Features, FeatureError> {
        let (keypoints, descriptors) = detect_and_compute(&mut self.orb, image)?;
        let mut out = Features {
            keypoints: Vec::with_capacity(keypoints.len()),
            descriptors: Descriptors::empty(DescriptorKind::Orb),
        };
        if keypoints.is_empty() {
            return Ok(out);
        }
        let bytes = descriptors.data_bytes()?;
        if bytes.len() != keypoints.len() * 32 {
            return Err(FeatureError::Backend(format!(
                "ORB returned {} descriptor bytes for {} keypoints",
                bytes.len(),
                keypoints.len()
            )));
        }
        let mut order: Vec<usize> = (0..keypoints.len()).collect();
        let kps: Vec<KeyPoint> = keypoints.to_vec();
        order.sort_by(|&a, &b| kps[b].response().total_cmp(&kps[a].response()));
        for i in order {
            let k = &kps[i];
            out.keypoints.push(Keypoint {
                x: k.pt().x,
                y: k.pt().y,
                size: k.size(),
                angle: k.angle(),
                response: k.response(),
                octave: k.octave(),
            });
            out.descriptors.push(&bytes[i * 32..(i + 1) * 32]);
        }
        Ok(out)
    }
}

/// A correspondence between descriptor `query` of one set and `train` of another.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// Index in the query set.
    pub query: u32,
    /// Index in the train set.
    pub train: u32,
    /// Descriptor distance (Hamming bits for ORB, 1 − cosine for XFeat).
    pub distance: f32,
}

/// Why two descriptor sets cannot be matched.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MatchError {
    /// Different kinds.
    #[error("cannot match {query} descriptors against {train} descriptors: rebuild the map with the query's feature kind, or query with the map's")]
    KindMismatch {
        /// Query kind.
        query: &'static str,
        /// Train kind.
        train: &'static str,
    },
    /// The matcher does not handle this kind.
    #[error("this matcher does not handle {0} descriptors")]
    Unsupported(&'static str),
}

/// Matches two descriptor sets.
pub trait DescriptorMatcher {
    /// Matches of `query` into `train`.
    fn match_sets(
        &self,
        query: &Descriptors,
        train: &Descriptors,
    ) -> Result<Vec<Match>, MatchError>;
}

/// Refuses sets of different kinds, and sets of a kind other than the matcher's `handles`.
pub fn check_kinds(
    query: &Descriptors,
    train: &Descriptors,
    handles: DescriptorKind,
) -> Result<(), MatchError> {
    if query.kind != train.kind {
        return Err(MatchError::KindMismatch {
            query: query.kind.name(),
            train: train.kind.name(),
        });
    }
    if query.kind != handles {
        return Err(MatchError::Unsupported(query.kind.name()));
    }
    Ok(())
}

/// Brute-force Hamming matching for binary descriptors, with Lowe's ratio test and an optional
/// mutual-nearest-neighbour check.
#[derive(Debug, Clone, Copy)]
pub struct HammingMatcher {
    /// Best / second-best distance must be below this (1 disables the test).
    pub ratio: f32,
    /// Keep only matches that are each other's nearest neighbour.
    pub mutual: bool,
    /// Largest accepted distance, bits.
    pub max_distance: u32,
}

impl Default for HammingMatcher {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            mutual: true,
            max_distance: 64,
        }
    }
}

fn words(d: &[u8]) -> [u64; 4] {
    let mut w = [0u64; 4];
    for (k, chunk) in d.chunks_exact(8).take(4).enumerate() {
        w[k] = u64::from_le_bytes(chunk.try_into().unwrap_or([0; 8]));
    }
    w
}

/// Hamming distance of two binary descriptors: the bits in which they differ. The one
/// definition every stage uses; the matcher's inner loop below is the same distance on
/// descriptors packed as four words.
pub fn hamming_bits(a: &[u8], b: &[u8]) -> u32 {
    a.iter().zip(b).map(|(x, y)| (x ^ y).count_ones()).sum()
}

/// Distance of two descriptors of `kind` on one scale for both kinds, 0 (same) to 1 and
/// more: ORB's differing bits / 256, XFeat's 1 − cosine similarity (its descriptors are unit
/// vectors). Guided matching and the lifelong refresh compare against it.
pub fn normalized_distance(kind: DescriptorKind, a: &[u8], b: &[u8]) -> f32 {
    match kind {
        DescriptorKind::Orb => hamming_bits(a, b) as f32 / 256.0,
        DescriptorKind::XFeat | DescriptorKind::Sift => {
            let dot: f32 = a
                .chunks_exact(4)
                .zip(b.chunks_exact(4))
                .map(|(x, y)| {
                    f32::from_le_bytes([x[0], x[1], x[2], x[3]])
                        * f32::from_le_bytes([y[0], y[1], y[2], y[3]])
                })
                .sum();
            1.0 - dot
        }
    }
}

/// [`hamming_bits`] of two 256-bit descriptors packed as words.
#[inline(always)]
fn hamming(a: &[u64; 4], b: &[u64; 4]) -> u32 {
    (a[0] ^ b[0]).count_ones()
        + (a[1] ^ b[1]).count_ones()
        + (a[2] ^ b[2]).count_ones()
        + (a[3] ^ b[3]).count_ones()
}

/// Best and second-best (distance, index) of `q` among `train`.
fn two_nearest(q: &[u64; 4], train: &[[u64; 4]]) -> (u32, usize, u32) {
    // The baseline x86-64 target has no POPCNT instruction, and its bit-trick fallback makes
    // matching against a large map 3–4× slower; every CPU a box runs on has it.
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU supports POPCNT, checked just above.
        return unsafe { two_nearest_popcnt(q, train) };
    }
    two_nearest_body(q, train)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn two_nearest_popcnt(q: &[u64; 4], train: &[[u64; 4]]) -> (u32, usize, u32) {
    two_nearest_body(q, train)
}

#[inline(always)]
fn two_nearest_body(q: &[u64; 4], train: &[[u64; 4]]) -> (u32, usize, u32) {
    let (mut best, mut best_i, mut second) = (u32::MAX, usize::MAX, u32::MAX);
    for (i, t) in train.iter().enumerate() {
        let d = hamming(q, t);
        if d < best {
            second = best;
            best = d;
            best_i = i;
        } else if d < second {
            second = d;
        }
    }
    (best, best_i, second)
}

impl DescriptorMatcher for HammingMatcher {
    fn match_sets(
        &self,
        query: &Descriptors,
        train: &Descriptors,
    ) -> Result<Vec<Match>, MatchError> {
        check_kinds(query, train, DescriptorKind::Orb)?;
        let q: Vec<[u64; 4]> = (0..query.len()).map(|i| words(query.get(i))).collect();
        let t: Vec<[u64; 4]> = (0..train.len()).map(|i| words(train.get(i))).collect();
        let reverse: Vec<usize> = if self.mutual {
            t.iter().map(|d| two_nearest(d, &q).1).collect()
        } else {
            Vec::new()
        };
        let mut out = Vec::new();
        for (i, d) in q.iter().enumerate() {
            let (best, j, second) = two_nearest(d, &t);
            if j == usize::MAX || best > self.max_distance {
                continue;
            }
            if second != u32::MAX && best as f32 >= self.ratio * second as f32 {
                continue;
            }
            if self.mutual && reverse[j] != i {
                continue;
            }
            out.push(Match {
                query: i as u32,
                train: j as u32,
                distance: best as f32,
            });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn textured(width: usize, height: usize, shift: usize) -> Vec<u8> {
        // Deterministic blobs and edges with plenty of corners.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut rects = Vec::new();
        for _ in 0..120 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            rects.push((
                (state % width as u64) as usize,
                ((state >> 16) % height as u64) as usize,
                4 + ((state >> 32) % 20) as usize,
                4 + ((state >> 40) % 20) as usize,
                ((state >> 48) % 256) as u8,
            ));
        }
        let mut img = vec![128u8; width * height];
        for (x0, y0, w, h, v) in rects {
            for y in y0..(y0 + h).min(height) {
                for x in x0..(x0 + w).min(width) {
                    if x + shift < width {
                        img[y * width + x + shift] = v;
                    }
                }
            }
        }
        img
    }

    #[test]
    fn orb_matches_a_shifted_image_at_the_shift() {
        let (w, h) = (320, 240);
        let a = textured(w, h, 0);
        let b = textured(w, h, 7);
        let mut orb = OrbExtractor::new(500).unwrap();
        let fa = orb.extract(&GrayImage::new(w, h, &a).unwrap()).unwrap();
        let fb = orb.extract(&GrayImage::new(w, h, &b).unwrap()).unwrap();
        assert!(fa.keypoints.len() > 100, "{} keypoints", fa.keypoints.len());
        let matches = HammingMatcher::default()
            .match_sets(&fa.descriptors, &fb.descriptors)
            .unwrap();
        let good = matches
            .iter()
            .filter(|m| {
                let (p, q) = (
                    fa.keypoints[m.query as usize],
                    fb.keypoints[m.train as usize],
                );
                ((q.x - p.x - 7.0).abs() < 1.5) && ((q.y - p.y).abs() < 1.5)
            })
            .count();
        assert!(
            matches.len() > 50 && good as f32 > 0.9 * matches.len() as f32,
            "{good} of {} matches at the shift",
            matches.len()
        );
    }

    #[test]
    fn kinds_must_agree() {
        let orb = Descriptors {
            kind: DescriptorKind::Orb,
            data: vec![0; 64],
        };
        let xfeat = Descriptors {
            kind: DescriptorKind::XFeat,
            data: vec![0; 256],
        };
        let e = HammingMatcher::default()
            .match_sets(&orb, &xfeat)
            .unwrap_err();
        assert!(
            e.to_string()
                .contains("cannot match orb descriptors against xfeat"),
            "{e}"
        );
    }

    #[test]
    fn bad_image_sizes_are_refused() {
        assert!(GrayImage::new(10, 10, &[0; 99]).is_err());
        assert!(GrayImage::new(0, 10, &[]).is_err());
    }
}
