//! LighterGlue (the XFeat authors' small LightGlue) through ONNX Runtime: a learned matcher of
//! two XFeat keypoint sets that looks at the keypoints' positions and at each other set, so it
//! keeps matching under a change of viewpoint where nearest neighbours of the descriptors fail.
//! The network (converted by `evsbox models install lighterglue`) gives the log assignment
//! matrix; the mutual-best filter of the reference runs here.
//!
//! Its cost grows with M × N (attention between the sets), so callers hand it small sets: the
//! box's points of one object against the query keypoints near where that object projects.
//! Sets above [`MAX_KEYPOINTS`] are refused rather than allowed to balloon memory.
//!
//! Owns: LighterGlue inference and its match filter. Never: extraction (XFeat) or model files'
//! provisioning (the CLI does that).

use std::path::Path;

use ort::session::Session;

use crate::features::{DescriptorKind, Descriptors, FeatureError, Keypoint, Match};
use crate::onnx_runtime::OnnxRuntime;

/// Most keypoints a side one call accepts (attention memory is M × N floats per layer).
pub const MAX_KEYPOINTS: usize = 4096;
/// Descriptor length LighterGlue takes (XFeat's).
pub const DESCRIPTOR_DIM: usize = 64;

/// One side of a match: keypoints in an image of `width` × `height` px with their XFeat
/// descriptors.
#[derive(Debug, Clone, Copy)]
pub struct GlueSide<'a> {
    /// Keypoints (only `x`, `y` are used).
    pub keypoints: &'a [Keypoint],
    /// One XFeat descriptor per keypoint, L2-normalized.
    pub descriptors: &'a Descriptors,
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
}

/// The log assignment matrix, (M + 1) × (N + 1), row-major; the last row and column are the
/// log-probabilities that a keypoint has no match.
#[derive(Debug, Clone, PartialEq)]
pub struct LogAssignment {
    /// Keypoints of side 0.
    pub m: usize,
    /// Keypoints of side 1.
    pub n: usize,
    /// `(m + 1) * (n + 1)` values.
    pub scores: Vec<f32>,
}

impl LogAssignment {
    /// log P(i ↔ j), or of "no match" at `j == n` / `i == m`.
    pub fn at(&self, i: usize, j: usize) -> f32 {
        self.scores[i * (self.n + 1) + j]
    }

    /// Mutual best pairs whose probability exceeds `min_probability` (kornia's
    /// `filter_matches`); `distance` is 1 − probability, so lower is better as for the other
    /// matchers.
    pub fn mutual_matches(&self, min_probability: f32) -> Vec<Match> {
        let (m, n) = (self.m, self.n);
        let mut out = Vec::new();
        if m == 0 || n == 0 {
            return out;
        }
        let best_in_row: Vec<usize> = (0..m)
            .map(|i| {
                (0..n)
                    .max_by(|&a, &b| self.at(i, a).total_cmp(&self.at(i, b)))
                    .unwrap_or(0)
            })
            .collect();
        let best_in_column: Vec<usize> = (0..n)
            .map(|j| {
                (0..m)
                    .max_by(|&a, &b| self.at(a, j).total_cmp(&self.at(b, j)))
                    .unwrap_or(0)
            })
            .collect();
        for (i, &j) in best_in_row.iter().enumerate() {
            let probability = self.at(i, j).exp();
            if best_in_column[j] == i && probability > min_probability {
                out.push(Match {
                    query: i as u32,
                    train: j as u32,
                    distance: 1.0 - probability,
                });
            }
        }
        out
    }
}

/// The LighterGlue matcher: one ONNX Runtime session, created once.
pub struct LighterGlueMatcher {
    session: Session,
    /// Smallest match probability kept (the reference's `min_conf`, 0.1).
    pub min_probability: f32,
}

fn backend(e: impl std::fmt::Display) -> FeatureError {
    FeatureError::Backend(format!("LighterGlue: {e}"))
}

/// One side as the network's inputs take it.
#[derive(Debug)]
struct SideTensors {
    /// [count, 2] pixel positions.
    positions: Vec<f32>,
    /// [count, 64] descriptors.
    descriptors: Vec<f32>,
    /// (width, height).
    size: [f32; 2],
}

impl SideTensors {
    fn count(&self) -> usize {
        self.positions.len() / 2
    }
}

fn side_tensors(side: &GlueSide) -> Result<SideTensors, FeatureError> {
    if side.descriptors.kind != DescriptorKind::XFeat {
        return Err(FeatureError::Backend(format!(
            "LighterGlue matches XFeat descriptors, not {}",
            side.descriptors.kind.name()
        )));
    }
    let count = side.keypoints.len();
    if side.descriptors.len() != count {
        return Err(FeatureError::Backend(format!(
            "LighterGlue: {count} keypoints but {} descriptors",
            side.descriptors.len()
        )));
    }
    if count > MAX_KEYPOINTS {
        return Err(FeatureError::Backend(format!(
            "LighterGlue takes at most {MAX_KEYPOINTS} keypoints a side, got {count}: match smaller sets"
        )));
    }
    if side.width == 0 || side.height == 0 {
        return Err(FeatureError::Backend(
            "LighterGlue: empty image size".into(),
        ));
    }
    let mut positions = Vec::with_capacity(count * 2);
    for k in side.keypoints {
        if !k.x.is_finite() || !k.y.is_finite() {
            return Err(FeatureError::Backend(
                "LighterGlue: a keypoint position is not finite".into(),
            ));
        }
        positions.extend([k.x, k.y]);
    }
    let descriptors: Vec<f32> = side
        .descriptors
        .data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(SideTensors {
        positions,
        descriptors,
        size: [side.width as f32, side.height as f32],
    })
}

impl LighterGlueMatcher {
    /// Opens the model at `model` with `intra_threads` threads per inference.
    pub fn open(
        runtime: &OnnxRuntime,
        model: &Path,
        intra_threads: usize,
    ) -> Result<Self, FeatureError> {
        let session = runtime
            .session_from_file(model, intra_threads)
            .map_err(backend)?;
        Ok(Self {
            session,
            min_probability: 0.1,
        })
    }

    /// The log assignment of two sides. Either side empty gives an (M+1)×(N+1) matrix of
    /// "no match" without running the network.
    pub fn assign(&mut self, a: GlueSide, b: GlueSide) -> Result<LogAssignment, FeatureError> {
        let (a, b) = (side_tensors(&a)?, side_tensors(&b)?);
        let (m, n) = (a.count(), b.count());
        if m == 0 || n == 0 {
            return Ok(LogAssignment {
                m,
                n,
                scores: vec![0.0; (m + 1) * (n + 1)],
            });
        }
        self.run(a, b)
    }

    /// Mutual matches of side `a` (query indices) into side `b` (train indices).
    pub fn match_sides(&mut self, a: GlueSide, b: GlueSide) -> Result<Vec<Match>, FeatureError> {
        Ok(self.assign(a, b)?.mutual_matches(self.min_probability))
    }

    fn run(&mut self, a: SideTensors, b: SideTensors) -> Result<LogAssignment, FeatureError> {
        use ort::value::Tensor;
        let (m, n) = (a.count(), b.count());
        let t = |shape: [usize; 3], data: Vec<f32>| Tensor::from_array((shape, data));
        let s = |size: [f32; 2]| Tensor::from_array(([1usize, 2], size.to_vec()));
        let outputs = self
            .session
            .run(ort::inputs![
                "keypoints0" => t([1, m, 2], a.positions).map_err(backend)?,
                "descriptors0" => t([1, m, DESCRIPTOR_DIM], a.descriptors).map_err(backend)?,
                "image_size0" => s(a.size).map_err(backend)?,
                "keypoints1" => t([1, n, 2], b.positions).map_err(backend)?,
                "descriptors1" => t([1, n, DESCRIPTOR_DIM], b.descriptors).map_err(backend)?,
                "image_size1" => s(b.size).map_err(backend)?,
            ])
            .map_err(backend)?;
        let (shape, data) = outputs["scores"]
            .try_extract_tensor::<f32>()
            .map_err(backend)?;
        let expected = [1, m as i64 + 1, n as i64 + 1];
        if shape.to_vec() != expected {
            return Err(FeatureError::Backend(format!(
                "LighterGlue output has shape {:?}, expected {expected:?}",
                shape.to_vec()
            )));
        }
        Ok(LogAssignment {
            m,
            n,
            scores: data.to_vec(),
        })
    }
}

/// Reference inputs and output of the converted network (`vision/fixtures/lighterglue/`, made
/// by `deploy/models/lighterglue_onnx.py fixture` from an independent numpy forward pass).
pub mod fixture {
    use crate::xfeat::fixture::floats;

    /// Side 0 keypoints, [1, 7, 2].
    pub const KEYPOINTS0: &[u8] = include_bytes!("../fixtures/lighterglue/keypoints0.f32");
    /// Side 0 descriptors, [1, 7, 64].
    pub const DESCRIPTORS0: &[u8] = include_bytes!("../fixtures/lighterglue/descriptors0.f32");
    /// Side 0 image size (w, h).
    pub const IMAGE_SIZE0: &[u8] = include_bytes!("../fixtures/lighterglue/image_size0.f32");
    /// Side 1 keypoints, [1, 9, 2].
    pub const KEYPOINTS1: &[u8] = include_bytes!("../fixtures/lighterglue/keypoints1.f32");
    /// Side 1 descriptors, [1, 9, 64].
    pub const DESCRIPTORS1: &[u8] = include_bytes!("../fixtures/lighterglue/descriptors1.f32");
    /// Side 1 image size (w, h).
    pub const IMAGE_SIZE1: &[u8] = include_bytes!("../fixtures/lighterglue/image_size1.f32");
    /// Expected log assignment, [1, 8, 10].
    pub const SCORES: &[u8] = include_bytes!("../fixtures/lighterglue/scores.f32");
    /// Its description (shapes, weights checksum).
    pub const META: &str = include_str!("../fixtures/lighterglue/fixture.json");

    pub(crate) fn size(bytes: &[u8]) -> [f32; 2] {
        let v = floats(bytes);
        [v[0], v[1]]
    }
}

/// Largest absolute difference between the model's log assignment and the fixture's.
pub fn fixture_error(matcher: &mut LighterGlueMatcher) -> Result<f32, FeatureError> {
    use crate::xfeat::fixture::floats;
    let out = matcher.run(
        SideTensors {
            positions: floats(fixture::KEYPOINTS0),
            descriptors: floats(fixture::DESCRIPTORS0),
            size: fixture::size(fixture::IMAGE_SIZE0),
        },
        SideTensors {
            positions: floats(fixture::KEYPOINTS1),
            descriptors: floats(fixture::DESCRIPTORS1),
            size: fixture::size(fixture::IMAGE_SIZE1),
        },
    )?;
    let want = floats(fixture::SCORES);
    if want.len() != out.scores.len() {
        return Err(FeatureError::Backend(format!(
            "fixture has {} values, the model gave {}",
            want.len(),
            out.scores.len()
        )));
    }
    Ok(out
        .scores
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assignment(m: usize, n: usize, probabilities: &[f32]) -> LogAssignment {
        let mut scores = vec![f32::ln(0.5); (m + 1) * (n + 1)];
        for i in 0..m {
            for j in 0..n {
                scores[i * (n + 1) + j] = probabilities[i * n + j].ln();
            }
        }
        LogAssignment { m, n, scores }
    }

    #[test]
    fn filter_keeps_mutual_best_pairs_above_the_threshold() {
        // Row 0 and row 1 both prefer column 0; only row 1 is column 0's best. Row 2's best
        // (column 2) is mutual but too unlikely.
        let a = assignment(3, 3, &[0.6, 0.1, 0.0, 0.7, 0.2, 0.0, 0.0, 0.0, 0.05]);
        let kept: Vec<(u32, u32)> = a
            .mutual_matches(0.1)
            .iter()
            .map(|m| (m.query, m.train))
            .collect();
        assert_eq!(kept, vec![(1, 0)]);
        let loose: Vec<(u32, u32)> = a
            .mutual_matches(0.01)
            .iter()
            .map(|m| (m.query, m.train))
            .collect();
        assert_eq!(loose, vec![(1, 0), (2, 2)]);
        assert!((a.mutual_matches(0.1)[0].distance - 0.3).abs() < 1e-6);
    }

    #[test]
    fn empty_assignment_has_no_matches() {
        assert!(assignment(2, 0, &[]).mutual_matches(0.1).is_empty());
        assert!(assignment(0, 3, &[]).mutual_matches(0.1).is_empty());
    }

    #[test]
    fn sides_are_checked_before_the_network_runs() {
        let kp = Keypoint {
            x: 1.0,
            y: 2.0,
            size: 1.0,
            angle: -1.0,
            response: 1.0,
            octave: 0,
        };
        let mut xfeat = Descriptors::empty(DescriptorKind::XFeat);
        xfeat.push(&[0u8; 256]);
        let ok = GlueSide {
            keypoints: std::slice::from_ref(&kp),
            descriptors: &xfeat,
            width: 64,
            height: 48,
        };
        assert!(side_tensors(&ok).is_ok());
        let orb = Descriptors {
            kind: DescriptorKind::Orb,
            data: vec![0; 32],
        };
        let err = side_tensors(&GlueSide {
            descriptors: &orb,
            ..ok
        })
        .unwrap_err();
        assert!(err.to_string().contains("XFeat descriptors"), "{err}");
        let two = [kp, kp];
        let err = side_tensors(&GlueSide {
            keypoints: &two,
            ..ok
        })
        .unwrap_err();
        assert!(err.to_string().contains("2 keypoints but 1"), "{err}");
        let nan = Keypoint { x: f32::NAN, ..kp };
        let err = side_tensors(&GlueSide {
            keypoints: std::slice::from_ref(&nan),
            ..ok
        })
        .unwrap_err();
        assert!(err.to_string().contains("not finite"), "{err}");
    }
}
