//! The ONNX backend: a learned RGB+event single-object tracker (the paper's cross-modal ViT
//! tracker is one) run through ONNX Runtime on every confirmed track, with the classical
//! backend still finding new objects and ending lost ones.
//!
//! Model contract (docs/models.md):
//! - inputs `template_rgb` f32 [N, 3, T, T], `template_events` f32 [N, 1, T, T],
//!   `search_rgb` f32 [N, 3, S, S], `search_events` f32 [N, 1, S, S]; N targets batched.
//!   RGB in [0, 1]; events are counts c mapped to c / (c + 1). The template is the square of
//!   side 2·√(w·h) around a track's box when it was confirmed, the search region the square of
//!   side 4·√(w·h) around its predicted centre, both cut from the event image and from the
//!   RGB frame at the same place of the scene, resized bilinearly;
//! - outputs `boxes` f32 [N, 4] (cx, cy, w, h normalized to the search square) and
//!   `scores` f32 [N] in [0, 1].
//!
//! T and S are read from the model. Owns: crops, templates, the batch. Never: track birth.

use std::collections::HashMap;
use std::path::Path;

use ort::session::Session;

use evsbox_vision::onnx_runtime::OnnxRuntime;

use crate::detect::BoundingBox;
use crate::rgb_confirm::BoxMapping;

/// Why the learned tracker cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum OnnxTrackerError {
    /// No runtime or no model.
    #[error("tracker network unavailable: {0}")]
    Unavailable(String),
    /// The model does not follow the contract.
    #[error("{path}: {message} (see docs/models.md for the tracker contract)")]
    Contract {
        /// Model file.
        path: String,
        /// What differs.
        message: String,
    },
    /// Inference failed.
    #[error("tracker network inference: {0}")]
    Inference(String),
}

/// One frame as the learned tracker sees it.
pub struct FrameImages<'a> {
    /// Event counts, row-major.
    pub counts: &'a [u16],
    /// Event image size.
    pub event_size: (usize, usize),
    /// RGB interleaved (3 channels), row-major.
    pub rgb: &'a [u8],
    /// RGB size.
    pub rgb_size: (usize, usize),
}

struct Template {
    rgb: Vec<f32>,
    events: Vec<f32>,
}

/// The network, the templates of the tracks it follows, and the crop geometry.
pub struct OnnxTracker {
    session: Session,
    template_side: usize,
    search_side: usize,
    mapping: BoxMapping,
    templates: HashMap<u64, Template>,
    /// Lowest score whose box replaces the classical one.
    pub min_score: f32,
}

fn contract(path: &Path, message: impl Into<String>) -> OnnxTrackerError {
    OnnxTrackerError::Contract {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// A square of `side` px centred on `(cx, cy)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Square {
    /// Centre, px.
    pub cx: f32,
    /// Centre, px.
    pub cy: f32,
    /// Side, px.
    pub side: f32,
}

/// Bilinear crop of the square into `out_side`², `channels` values per pixel (planar out),
/// zero outside the image.
fn crop<T: Copy>(
    image: &[T],
    size: (usize, usize),
    channels: usize,
    square: Square,
    out_side: usize,
    value: impl Fn(T) -> f32,
) -> Vec<f32> {
    let (w, h) = size;
    let mut out = vec![0f32; channels * out_side * out_side];
    let scale = square.side / out_side as f32;
    let (x0, y0) = (square.cx - square.side / 2.0, square.cy - square.side / 2.0);
    for oy in 0..out_side {
        let fy = y0 + (oy as f32 + 0.5) * scale - 0.5;
        for ox in 0..out_side {
            let fx = x0 + (ox as f32 + 0.5) * scale - 0.5;
            if fx < 0.0 || fy < 0.0 || fx > (w - 1) as f32 || fy > (h - 1) as f32 {
                continue;
            }
            let (ix, iy) = (fx as usize, fy as usize);
            let (jx, jy) = ((ix + 1).min(w - 1), (iy + 1).min(h - 1));
            let (ax, ay) = (fx - ix as f32, fy - iy as f32);
            for c in 0..channels {
                let p = |x: usize, y: usize| value(image[(y * w + x) * channels + c]);
                let top = p(ix, iy) * (1.0 - ax) + p(jx, iy) * ax;
                let bottom = p(ix, jy) * (1.0 - ax) + p(jx, jy) * ax;
                out[c * out_side * out_side + oy * out_side + ox] = top * (1.0 - ay) + bottom * ay;
            }
        }
    }
    out
}

fn events_value(c: u16) -> f32 {
    let c = c as f32;
    c / (c + 1.0)
}

impl OnnxTracker {
    /// Opens the model at `path`; RGB crops are placed with `mapping`.
    pub fn open(
        path: &Path,
        intra_threads: usize,
        mapping: BoxMapping,
    ) -> Result<Self, OnnxTrackerError> {
        if !path.is_file() {
            return Err(OnnxTrackerError::Unavailable(format!(
                "no model at {} (put a tracker that follows docs/models.md there, or set [tracker] backend = \"classical\")",
                path.display()
            )));
        }
        let runtime =
            OnnxRuntime::get(None).map_err(|e| OnnxTrackerError::Unavailable(e.to_string()))?;
        let session = runtime
            .session_from_file(path, intra_threads)
            .map_err(|e| OnnxTrackerError::Unavailable(e.to_string()))?;
        let side = |name: &str, channels: i64| -> Result<usize, OnnxTrackerError> {
            let input = session
                .inputs()
                .iter()
                .find(|o| o.name() == name)
                .ok_or_else(|| contract(path, format!("no input named `{name}`")))?;
            let shape = input
                .dtype()
                .tensor_shape()
                .ok_or_else(|| contract(path, format!("`{name}` is not a tensor")))?;
            match shape.len() {
                4 if shape[1] == channels && shape[2] > 0 && shape[2] == shape[3] => {
                    Ok(shape[2] as usize)
                }
                _ => Err(contract(
                    path,
                    format!(
                        "`{name}` must be [N, {channels}, side, side], is {:?}",
                        shape.to_vec()
                    ),
                )),
            }
        };
        let template_side = side("template_rgb", 3)?;
        let search_side = side("search_rgb", 3)?;
        if side("template_events", 1)? != template_side || side("search_events", 1)? != search_side
        {
            return Err(contract(
                path,
                "event and RGB crops must have the same sides",
            ));
        }
        for name in ["boxes", "scores"] {
            if !session.outputs().iter().any(|o| o.name() == name) {
                return Err(contract(path, format!("no output named `{name}`")));
            }
        }
        Ok(Self {
            session,
            template_side,
            search_side,
            mapping,
            templates: HashMap::new(),
            min_score: 0.5,
        })
    }

    /// Template and search sides (T, S).
    pub fn sides(&self) -> (usize, usize) {
        (self.template_side, self.search_side)
    }

    fn crops(&self, frame: &FrameImages<'_>, square: Square, side: usize) -> (Vec<f32>, Vec<f32>) {
        let events = crop(
            frame.counts,
            frame.event_size,
            1,
            square,
            side,
            events_value,
        );
        let in_rgb = self.mapping.map_box(
            &BoundingBox {
                x: square.cx - square.side / 2.0,
                y: square.cy - square.side / 2.0,
                w: square.side,
                h: square.side,
            },
            frame.event_size,
            frame.rgb_size,
        );
        let rgb_square = Square {
            cx: (in_rgb.0 + in_rgb.2) as f32 / 2.0,
            cy: (in_rgb.1 + in_rgb.3) as f32 / 2.0,
            side: ((in_rgb.2 - in_rgb.0) * (in_rgb.3 - in_rgb.1))
                .max(1.0)
                .sqrt() as f32,
        };
        let rgb = crop(frame.rgb, frame.rgb_size, 3, rgb_square, side, |v: u8| {
            v as f32 / 255.0
        });
        (rgb, events)
    }

    /// Follows the confirmed tracks `(id, box)` in this frame; a track seen for the first time
    /// gets its template from this frame. Returns (id, box in event pixels, score) for every
    /// track followed.
    pub fn follow(
        &mut self,
        frame: &FrameImages<'_>,
        tracks: &[(u64, BoundingBox)],
    ) -> Result<Vec<(u64, BoundingBox, f32)>, OnnxTrackerError> {
        let live: std::collections::HashSet<u64> = tracks.iter().map(|t| t.0).collect();
        self.templates.retain(|id, _| live.contains(id));
        for (id, b) in tracks {
            if !self.templates.contains_key(id) {
                let (cx, cy) = b.centre();
                let side = 2.0 * (b.w * b.h).max(1.0).sqrt();
                let (rgb, events) = self.crops(frame, Square { cx, cy, side }, self.template_side);
                self.templates.insert(*id, Template { rgb, events });
            }
        }
        if tracks.is_empty() {
            return Ok(Vec::new());
        }
        let (t, s) = (self.template_side, self.search_side);
        let n = tracks.len();
        let mut template_rgb = Vec::with_capacity(n * 3 * t * t);
        let mut template_events = Vec::with_capacity(n * t * t);
        let mut search_rgb = Vec::with_capacity(n * 3 * s * s);
        let mut search_events = Vec::with_capacity(n * s * s);
        let mut squares = Vec::with_capacity(n);
        for (id, b) in tracks {
            let template = &self.templates[id];
            template_rgb.extend_from_slice(&template.rgb);
            template_events.extend_from_slice(&template.events);
            let (cx, cy) = b.centre();
            let square = Square {
                cx,
                cy,
                side: 4.0 * (b.w * b.h).max(1.0).sqrt(),
            };
            let (rgb, events) = self.crops(frame, square, s);
            search_rgb.extend(rgb);
            search_events.extend(events);
            squares.push(square);
        }
        let tensor = |shape: [usize; 4], data: Vec<f32>| {
            ort::value::Tensor::from_array((shape, data))
                .map_err(|e| OnnxTrackerError::Inference(e.to_string()))
        };
        let inputs = ort::inputs![
            "template_rgb" => tensor([n, 3, t, t], template_rgb)?,
            "template_events" => tensor([n, 1, t, t], template_events)?,
            "search_rgb" => tensor([n, 3, s, s], search_rgb)?,
            "search_events" => tensor([n, 1, s, s], search_events)?,
        ];
        let outputs = self
            .session
            .run(inputs)
            .map_err(|e| OnnxTrackerError::Inference(e.to_string()))?;
        let take = |name: &str, len: usize| -> Result<Vec<f32>, OnnxTrackerError> {
            let (_, data) = outputs[name]
                .try_extract_tensor::<f32>()
                .map_err(|e| OnnxTrackerError::Inference(e.to_string()))?;
            if data.len() != len {
                return Err(OnnxTrackerError::Inference(format!(
                    "output {name} has {} values, expected {len}",
                    data.len()
                )));
            }
            Ok(data.to_vec())
        };
        let boxes = take("boxes", n * 4)?;
        let scores = take("scores", n)?;
        Ok(tracks
            .iter()
            .zip(squares)
            .enumerate()
            .filter(|(i, _)| boxes[i * 4..i * 4 + 4].iter().all(|v| v.is_finite()))
            .map(|(i, ((id, _), square))| {
                let b = &boxes[i * 4..i * 4 + 4];
                let (x0, y0) = (square.cx - square.side / 2.0, square.cy - square.side / 2.0);
                let (w, h) = (b[2] * square.side, b[3] * square.side);
                let bbox = BoundingBox {
                    x: x0 + b[0] * square.side - w / 2.0,
                    y: y0 + b[1] * square.side - h / 2.0,
                    w,
                    h,
                };
                (*id, bbox, scores[i])
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crops_sample_the_square_and_stay_zero_outside() {
        // A 4×4 image with value = x; the square covering it exactly reproduces it.
        let image: Vec<u16> = (0..16).map(|i| (i % 4) as u16).collect();
        let out = crop(
            &image,
            (4, 4),
            1,
            Square {
                cx: 2.0,
                cy: 2.0,
                side: 4.0,
            },
            4,
            |v| v as f32,
        );
        assert_eq!(&out[..4], &[0.0, 1.0, 2.0, 3.0]);
        let outside = crop(
            &image,
            (4, 4),
            1,
            Square {
                cx: -10.0,
                cy: -10.0,
                side: 4.0,
            },
            4,
            |v| v as f32,
        );
        assert!(outside.iter().all(|&v| v == 0.0));
    }
}
