//! XFeat (Potje et al., CVPR 2024) through ONNX Runtime: the learned backend of
//! [`FeatureExtractor`], and a cosine matcher for its descriptors. The network (backbone and
//! heads, converted by `evsbox models install xfeat`) runs in one session created once; the
//! sparse-keypoint post-processing of the reference implementation runs here: softmax over the
//! 8×8 cell logits, 5×5 non-maximum suppression above a threshold, scores = keypoint
//! probability × bilinear reliability, top-k, bicubic sampling of the L2-normalized dense
//! descriptors, L2 normalization. Images whose sides are not multiples of 32 are resized to the
//! nearest smaller multiples (bilinear) and keypoints scaled back, as the reference does.
//!
//! Owns: XFeat inference and matching. Never: model files' provisioning (the CLI does that).

use std::path::Path;

use ort::session::Session;

use crate::features::{
    check_kinds, DescriptorKind, DescriptorMatcher, Descriptors, FeatureError, FeatureExtractor,
    Features, GrayImage, Keypoint, Match, MatchError,
};
use crate::onnx_runtime::OnnxRuntime;

/// Raw network outputs for an input of `height`×`width` (multiples of 32).
#[derive(Debug, Clone)]
pub struct XFeatOutputs {
    /// Rows of the output grid (height / 8).
    pub rows: usize,
    /// Columns of the output grid (width / 8).
    pub cols: usize,
    /// [64, rows, cols] dense descriptors, not normalized.
    pub feats: Vec<f32>,
    /// [65, rows, cols] cell logits.
    pub keypoint_logits: Vec<f32>,
    /// [rows, cols] reliability.
    pub heatmap: Vec<f32>,
}

/// The XFeat extractor.
pub struct XFeatExtractor {
    session: Session,
    /// Most keypoints kept.
    pub top_k: usize,
    /// Keypoint probability threshold of the NMS.
    pub detection_threshold: f32,
}

fn backend(e: impl std::fmt::Display) -> FeatureError {
    FeatureError::Backend(format!("XFeat: {e}"))
}

impl XFeatExtractor {
    /// Opens the model at `model` with `intra_threads` threads per inference.
    pub fn open(
        runtime: &OnnxRuntime,
        model: &Path,
        intra_threads: usize,
        top_k: usize,
    ) -> Result<Self, FeatureError> {
        let session = runtime
            .session_from_file(model, intra_threads)
            .map_err(backend)?;
        Ok(Self {
            session,
            top_k,
            detection_threshold: 0.05,
        })
    }

    /// Runs the network on a gray image in [0, 1] of `height`×`width` (multiples of 32).
    pub fn run(
        &mut self,
        image: &[f32],
        height: usize,
        width: usize,
    ) -> Result<XFeatOutputs, FeatureError> {
        if !height.is_multiple_of(32)
            || !width.is_multiple_of(32)
            || height == 0
            || width == 0
            || image.len() != height * width
        {
            return Err(FeatureError::Backend(format!(
                "XFeat input must be a multiple of 32 on each side, got {width}×{height} with {} values",
                image.len()
            )));
        }
        let input = ort::value::Tensor::from_array(([1usize, 1, height, width], image.to_vec()))
            .map_err(backend)?;
        let outputs = self
            .session
            .run(ort::inputs!["image" => input])
            .map_err(backend)?;
        let take = |name: &str, channels: usize| -> Result<Vec<f32>, FeatureError> {
            let (shape, data) = outputs[name].try_extract_tensor::<f32>().map_err(backend)?;
            let expected = [1, channels as i64, (height / 8) as i64, (width / 8) as i64];
            if shape.to_vec() != expected {
                return Err(FeatureError::Backend(format!(
                    "XFeat output {name} has shape {:?}, expected {expected:?}",
                    shape.to_vec()
                )));
            }
            Ok(data.to_vec())
        };
        Ok(XFeatOutputs {
            rows: height / 8,
            cols: width / 8,
            feats: take("feats", 64)?,
            keypoint_logits: take("keypoint_logits", 65)?,
            heatmap: take("heatmap", 1)?,
        })
    }
}

/// Bilinear resize of a gray image (PyTorch `interpolate`, align_corners = False).
pub fn resize_bilinear(src: &[f32], h: usize, w: usize, out_h: usize, out_w: usize) -> Vec<f32> {
    let axis = |out: usize, size: usize| -> Vec<(usize, usize, f32)> {
        (0..out)
            .map(|i| {
                let s = ((i as f32 + 0.5) * (size as f32 / out as f32) - 0.5).max(0.0);
                let i0 = (s.floor() as usize).min(size - 1);
                (i0, (i0 + 1).min(size - 1), s - i0 as f32)
            })
            .collect()
    };
    let (ys, xs) = (axis(out_h, h), axis(out_w, w));
    let mut out = Vec::with_capacity(out_h * out_w);
    for &(y0, y1, fy) in &ys {
        for &(x0, x1, fx) in &xs {
            let top = src[y0 * w + x0] * (1.0 - fx) + src[y0 * w + x1] * fx;
            let bottom = src[y1 * w + x0] * (1.0 - fx) + src[y1 * w + x1] * fx;
            out.push(top * (1.0 - fy) + bottom * fy);
        }
    }
    out
}

/// Cubic convolution weights of PyTorch's bicubic sampling (A = −0.75).
fn cubic_weights(t: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// Grid position of image pixel `(x, y)` in a `rows`×`cols` map sampled as the reference does
/// (coordinates normalized by the image size − 1, then `grid_sample` with align_corners = False).
fn grid_position(
    x: f32,
    y: f32,
    width: usize,
    height: usize,
    cols: usize,
    rows: usize,
) -> (f32, f32) {
    let gx = 2.0 * x / (width as f32 - 1.0) - 1.0;
    let gy = 2.0 * y / (height as f32 - 1.0) - 1.0;
    (
        ((gx + 1.0) * cols as f32 - 1.0) / 2.0,
        ((gy + 1.0) * rows as f32 - 1.0) / 2.0,
    )
}

impl XFeatOutputs {
    fn bilinear_heat(&self, ix: f32, iy: f32) -> f32 {
        let (x0, y0) = (ix.floor(), iy.floor());
        let (fx, fy) = (ix - x0, iy - y0);
        let at = |x: i64, y: i64| -> f32 {
            if x < 0 || y < 0 || x >= self.cols as i64 || y >= self.rows as i64 {
                0.0
            } else {
                self.heatmap[y as usize * self.cols + x as usize]
            }
        };
        let (x0, y0) = (x0 as i64, y0 as i64);
        at(x0, y0) * (1.0 - fx) * (1.0 - fy)
            + at(x0 + 1, y0) * fx * (1.0 - fy)
            + at(x0, y0 + 1) * (1.0 - fx) * fy
            + at(x0 + 1, y0 + 1) * fx * fy
    }

    /// Bicubic sample of the normalized descriptors (`normalized`, [64, rows, cols]).
    fn bicubic_descriptor(&self, normalized: &[f32], ix: f32, iy: f32, out: &mut [f32; 64]) {
        let (x0, y0) = (ix.floor(), iy.floor());
        let (wx, wy) = (cubic_weights(ix - x0), cubic_weights(iy - y0));
        let (x0, y0) = (x0 as i64 - 1, y0 as i64 - 1);
        out.fill(0.0);
        let plane = self.rows * self.cols;
        for (j, wyj) in wy.iter().enumerate() {
            let y = y0 + j as i64;
            if y < 0 || y >= self.rows as i64 {
                continue;
            }
            for (i, wxi) in wx.iter().enumerate() {
                let x = x0 + i as i64;
                if x < 0 || x >= self.cols as i64 {
                    continue;
                }
                let w = wyj * wxi;
                let base = y as usize * self.cols + x as usize;
                for (c, o) in out.iter_mut().enumerate() {
                    *o += w * normalized[c * plane + base];
                }
            }
        }
    }
}

fn normalize(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
}

/// Sparse keypoints and descriptors from raw outputs of an input of `height`×`width`, keypoints
/// scaled by (`scale_x`, `scale_y`) back to the original image.
pub fn sparse_features(
    out: &XFeatOutputs,
    height: usize,
    width: usize,
    scale: (f32, f32),
    top_k: usize,
    threshold: f32,
) -> Features {
    let (rows, cols) = (out.rows, out.cols);
    let plane = rows * cols;
    // Dense descriptors normalized per cell.
    let mut normalized = out.feats.clone();
    for cell in 0..plane {
        let n = (0..64)
            .map(|c| normalized[c * plane + cell].powi(2))
            .sum::<f32>()
            .sqrt()
            .max(1e-12);
        for c in 0..64 {
            normalized[c * plane + cell] /= n;
        }
    }
    // Keypoint probability at full resolution: softmax over 65 bins, the 64 cell positions.
    let mut heat = vec![0.0f32; height * width];
    for y in 0..rows {
        for x in 0..cols {
            let cell = y * cols + x;
            let max = (0..65)
                .map(|c| out.keypoint_logits[c * plane + cell])
                .fold(f32::MIN, f32::max);
            let sum: f32 = (0..65)
                .map(|c| (out.keypoint_logits[c * plane + cell] - max).exp())
                .sum();
            for c in 0..64 {
                let p = (out.keypoint_logits[c * plane + cell] - max).exp() / sum;
                heat[(y * 8 + c / 8) * width + x * 8 + c % 8] = p;
            }
        }
    }
    // 5×5 NMS above the threshold.
    let mut candidates: Vec<(f32, usize, usize)> = Vec::new();
    for y in 0..height {
        for x in 0..width {
            let v = heat[y * width + x];
            if v <= threshold {
                continue;
            }
            let mut is_max = true;
            'window: for yy in y.saturating_sub(2)..(y + 3).min(height) {
                for xx in x.saturating_sub(2)..(x + 3).min(width) {
                    if heat[yy * width + xx] > v {
                        is_max = false;
                        break 'window;
                    }
                }
            }
            if is_max {
                let (ix, iy) = grid_position(x as f32, y as f32, width, height, cols, rows);
                candidates.push((v * out.bilinear_heat(ix, iy), x, y));
            }
        }
    }
    candidates.retain(|c| c.0 > 0.0);
    candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
    candidates.truncate(top_k);
    let mut features = Features {
        keypoints: Vec::with_capacity(candidates.len()),
        descriptors: Descriptors::empty(DescriptorKind::XFeat),
    };
    let mut d = [0.0f32; 64];
    for (score, x, y) in candidates {
        let (ix, iy) = grid_position(x as f32, y as f32, width, height, cols, rows);
        out.bicubic_descriptor(&normalized, ix, iy, &mut d);
        normalize(&mut d);
        features.keypoints.push(Keypoint {
            x: x as f32 * scale.0,
            y: y as f32 * scale.1,
            size: 8.0,
            angle: -1.0,
            response: score,
            octave: 0,
        });
        let bytes: Vec<u8> = d.iter().flat_map(|v| v.to_le_bytes()).collect();
        features.descriptors.push(&bytes);
    }
    features
}

impl FeatureExtractor for XFeatExtractor {
    fn kind(&self) -> DescriptorKind {
        DescriptorKind::XFeat
    }

    fn extract(&mut self, image: &GrayImage<'_>) -> Result<Features, FeatureError> {
        let (h, w) = (image.height, image.width);
        let (h32, w32) = (h / 32 * 32, w / 32 * 32);
        if h32 == 0 || w32 == 0 {
            return Err(FeatureError::Backend(format!(
                "XFeat needs at least 32×32 pixels, got {w}×{h}"
            )));
        }
        let gray: Vec<f32> = image.pixels.iter().map(|&p| p as f32 / 255.0).collect();
        let input = if (h32, w32) == (h, w) {
            gray
        } else {
            resize_bilinear(&gray, h, w, h32, w32)
        };
        let outputs = self.run(&input, h32, w32)?;
        Ok(sparse_features(
            &outputs,
            h32,
            w32,
            (w as f32 / w32 as f32, h as f32 / h32 as f32),
            self.top_k,
            self.detection_threshold,
        ))
    }
}

/// Mutual-nearest-neighbour matching of L2-normalized float descriptors by cosine similarity,
/// with a similarity floor and an optional ratio test on (1 − similarity).
#[derive(Debug, Clone, Copy)]
pub struct CosineMatcher {
    /// Smallest accepted similarity (XFeat's reference uses 0.82).
    pub min_similarity: f32,
    /// Ratio of best to second-best distance (1 − similarity) must be below this; 1 disables.
    pub ratio: f32,
}

impl Default for CosineMatcher {
    fn default() -> Self {
        Self {
            min_similarity: 0.82,
            ratio: 1.0,
        }
    }
}

impl CosineMatcher {
    /// The matcher for a unit-vector kind: XFeat's reference settings (mutual, similarity ≥
    /// 0.82, no ratio test), and for SIFT also Lowe's ratio test at its usual 0.8 on L2
    /// distances, which on unit vectors is 0.64 on 1 − similarity (‖a − b‖² = 2 (1 − a·b)).
    pub fn for_kind(kind: DescriptorKind) -> Self {
        match kind {
            DescriptorKind::Sift => Self {
                ratio: 0.8 * 0.8,
                ..Self::default()
            },
            _ => Self::default(),
        }
    }
}

/// Descriptors of `d` as a row-major f32 matrix (n × 64).
pub fn descriptor_matrix(d: &Descriptors) -> nalgebra::DMatrix<f32> {
    let n = d.len();
    nalgebra::DMatrix::from_fn(64, n, |r, c| {
        let b = &d.get(c)[r * 4..r * 4 + 4];
        f32::from_le_bytes([b[0], b[1], b[2], b[3]])
    })
}

impl DescriptorMatcher for CosineMatcher {
    fn match_sets(
        &self,
        query: &Descriptors,
        train: &Descriptors,
    ) -> Result<Vec<Match>, MatchError> {
        // SIFT's folded RootSIFT is laid out as XFeat's: 64 unit f32.
        let handles = if query.kind == DescriptorKind::Sift {
            DescriptorKind::Sift
        } else {
            DescriptorKind::XFeat
        };
        check_kinds(query, train, handles)?;
        if query.is_empty() || train.is_empty() {
            return Ok(Vec::new());
        }
        let (q, t) = (descriptor_matrix(query), descriptor_matrix(train));
        let similarity = q.transpose() * &t; // query × train, one GEMM, column-major
        let nq = similarity.nrows();
        // One pass over the contiguous columns (one per train descriptor) finds both each
        // query's best and second-best train and each train's best query.
        let mut best_train = vec![(0usize, f32::MIN, f32::MIN); nq];
        let mut best_query = Vec::with_capacity(similarity.ncols());
        for (j, column) in similarity.column_iter().enumerate() {
            let mut bq = 0;
            for (i, &s) in column.iter().enumerate() {
                let entry = &mut best_train[i];
                if s > entry.1 {
                    entry.2 = entry.1;
                    entry.1 = s;
                    entry.0 = j;
                } else if s > entry.2 {
                    entry.2 = s;
                }
                if s > column[bq] {
                    bq = i;
                }
            }
            best_query.push(bq);
        }
        let mut out = Vec::new();
        for (i, &(j, best, second)) in best_train.iter().enumerate() {
            if best < self.min_similarity || best_query[j] != i {
                continue;
            }
            if self.ratio < 1.0 && second > f32::MIN && (1.0 - best) >= self.ratio * (1.0 - second)
            {
                continue;
            }
            out.push(Match {
                query: i as u32,
                train: j as u32,
                distance: 1.0 - best,
            });
        }
        Ok(out)
    }
}

/// Reference input and outputs of the converted network (`vision/fixtures/xfeat/`, made by
/// `deploy/models/xfeat_onnx.py fixture` from an independent numpy forward pass).
pub mod fixture {
    /// Input, [1, 1, 64, 96].
    pub const IMAGE: &[u8] = include_bytes!("../fixtures/xfeat/image.f32");
    /// Expected `feats`, [1, 64, 8, 12].
    pub const FEATS: &[u8] = include_bytes!("../fixtures/xfeat/feats.f32");
    /// Expected `keypoint_logits`, [1, 65, 8, 12].
    pub const KEYPOINT_LOGITS: &[u8] = include_bytes!("../fixtures/xfeat/keypoint_logits.f32");
    /// Expected `heatmap`, [1, 1, 8, 12].
    pub const HEATMAP: &[u8] = include_bytes!("../fixtures/xfeat/heatmap.f32");
    /// Its description (shapes, weights checksum).
    pub const META: &str = include_str!("../fixtures/xfeat/fixture.json");
    /// Input size.
    pub const HEIGHT: usize = 64;
    /// Input size.
    pub const WIDTH: usize = 96;

    /// Little-endian f32 values.
    pub fn floats(bytes: &[u8]) -> Vec<f32> {
        bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    }
}

/// Largest absolute difference between the model's outputs and the fixture's (all three).
pub fn fixture_error(extractor: &mut XFeatExtractor) -> Result<f32, FeatureError> {
    let out = extractor.run(
        &fixture::floats(fixture::IMAGE),
        fixture::HEIGHT,
        fixture::WIDTH,
    )?;
    let mut worst = 0.0f32;
    for (got, want) in [
        (&out.feats, fixture::FEATS),
        (&out.keypoint_logits, fixture::KEYPOINT_LOGITS),
        (&out.heatmap, fixture::HEATMAP),
    ] {
        let want = fixture::floats(want);
        if want.len() != got.len() {
            return Err(FeatureError::Backend(format!(
                "fixture has {} values, the model gave {}",
                want.len(),
                got.len()
            )));
        }
        worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(worst, f32::max);
    }
    Ok(worst)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_resize_matches_pytorch_half_pixel_sampling() {
        // 2×4 → 1×2: each output is the mean of a 2×2 block under half-pixel sampling.
        let src = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0];
        let out = resize_bilinear(&src, 2, 4, 1, 2);
        assert_eq!(out, vec![2.5, 4.5]);
        assert_eq!(resize_bilinear(&src, 2, 4, 2, 4), src.to_vec());
    }

    #[test]
    fn cubic_weights_sum_to_one_and_interpolate() {
        for t in [0.0f32, 0.25, 0.5, 0.9] {
            let w = cubic_weights(t);
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn cosine_matcher_is_mutual_and_refuses_orb() {
        let mk = |rows: &[[f32; 2]]| {
            let mut d = Descriptors::empty(DescriptorKind::XFeat);
            for r in rows {
                let mut v = [0.0f32; 64];
                v[0] = r[0];
                v[1] = r[1];
                normalize(&mut v);
                d.push(&v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>());
            }
            d
        };
        let a = mk(&[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]);
        let b = mk(&[[0.0, 1.0], [1.0, 0.02]]);
        let m = CosineMatcher::default().match_sets(&a, &b).unwrap();
        let pairs: Vec<(u32, u32)> = m.iter().map(|m| (m.query, m.train)).collect();
        assert_eq!(
            pairs,
            vec![(0, 1), (1, 0)],
            "the diagonal one is nobody's mutual best"
        );
        let orb = Descriptors {
            kind: DescriptorKind::Orb,
            data: vec![0; 32],
        };
        assert!(CosineMatcher::default().match_sets(&a, &orb).is_err());
    }
}
