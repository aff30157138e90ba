//! The ONNX backend: a recurrent event+RGB depth network in the spirit of RAM-Net, run through
//! ONNX Runtime, its hidden state carried from frame to frame and reset on gaps.
//!
//! Model contract (docs/models.md; a trained network is dropped in as a file):
//! - inputs `events` f32 [1, 1, H, W] (event counts of the frame's window, resized to H×W),
//!   `rgb` f32 [1, 3, H, W] (RGB in [0, 1], resized to H×W), `state` f32 [1, C, h, w];
//! - outputs `depth` f32 [1, 1, H, W] (z in the event camera frame, m; ≤ 0 = no estimate),
//!   `state_out` f32 shaped like `state`, and optionally `depth_sigma` f32 [1, 1, H, W] (m).
//!
//! All sizes are read from the model and must be fixed.
//!
//! Owns: the session, the state and the contract checks. Never: which boxes get a depth.

use std::path::Path;

use ort::session::Session;

use evsbox_vision::depth::{DepthEstimate, DepthSource};
use evsbox_vision::onnx_runtime::OnnxRuntime;

/// Why the network cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RecurrentError {
    /// No runtime or no model.
    #[error("depth network unavailable: {0}")]
    Unavailable(String),
    /// The model does not follow the contract.
    #[error("{path}: {message} (see docs/models.md for the depth network contract)")]
    Contract {
        /// Model file.
        path: String,
        /// What differs.
        message: String,
    },
    /// Inference failed.
    #[error("depth network inference: {0}")]
    Inference(String),
}

/// Relative uncertainty assumed when the model has no `depth_sigma` output.
const DEFAULT_RELATIVE_SIGMA: f64 = 0.1;

/// The network and its state.
pub struct RecurrentDepth {
    session: Session,
    size: (usize, usize),
    state_shape: Vec<usize>,
    state: Vec<f32>,
    has_sigma: bool,
    reset_gap_us: u64,
    last_t_us: Option<u64>,
    /// State resets so far (first frame, gaps, clock jumps).
    pub resets: u64,
    depth: Vec<f32>,
    sigma: Vec<f32>,
}

fn contract(path: &Path, message: impl Into<String>) -> RecurrentError {
    RecurrentError::Contract {
        path: path.display().to_string(),
        message: message.into(),
    }
}

impl RecurrentDepth {
    /// Opens the model at `path`; its state is reset when two frames are more than
    /// `reset_gap_us` apart.
    pub fn open(
        path: &Path,
        intra_threads: usize,
        reset_gap_us: u64,
    ) -> Result<Self, RecurrentError> {
        if !path.is_file() {
            return Err(RecurrentError::Unavailable(format!(
                "no model at {} (put a network that follows docs/models.md there, or set [depth] backend = \"geometric\")",
                path.display()
            )));
        }
        let runtime =
            OnnxRuntime::get(None).map_err(|e| RecurrentError::Unavailable(e.to_string()))?;
        let session = runtime
            .session_from_file(path, intra_threads)
            .map_err(|e| RecurrentError::Unavailable(e.to_string()))?;
        let shape_of =
            |outlets: &[ort::value::Outlet], name: &str| -> Result<Vec<usize>, RecurrentError> {
                let outlet = outlets
                    .iter()
                    .find(|o| o.name() == name)
                    .ok_or_else(|| contract(path, format!("no tensor named `{name}`")))?;
                let shape = outlet
                    .dtype()
                    .tensor_shape()
                    .ok_or_else(|| contract(path, format!("`{name}` is not a tensor")))?;
                shape
                    .iter()
                    .map(|&d| usize::try_from(d).ok().filter(|&d| d > 0))
                    .collect::<Option<Vec<usize>>>()
                    .ok_or_else(|| {
                        contract(
                            path,
                            format!(
                                "`{name}` has a dynamic shape {:?}; the contract needs fixed sizes",
                                shape.to_vec()
                            ),
                        )
                    })
            };
        let events = shape_of(session.inputs(), "events")?;
        let rgb = shape_of(session.inputs(), "rgb")?;
        let state_shape = shape_of(session.inputs(), "state")?;
        let depth = shape_of(session.outputs(), "depth")?;
        let state_out = shape_of(session.outputs(), "state_out")?;
        if events.len() != 4 || events[0] != 1 || events[1] != 1 {
            return Err(contract(
                path,
                format!("`events` must be [1, 1, H, W], is {events:?}"),
            ));
        }
        let (h, w) = (events[2], events[3]);
        if rgb != [1, 3, h, w] || depth != [1, 1, h, w] || state_out != state_shape {
            return Err(contract(
                path,
                format!("shapes differ: rgb {rgb:?} (want [1, 3, {h}, {w}]), depth {depth:?} (want [1, 1, {h}, {w}]), state {state_shape:?} vs state_out {state_out:?}"),
            ));
        }
        let has_sigma = session.outputs().iter().any(|o| o.name() == "depth_sigma");
        let state_len = state_shape.iter().product();
        Ok(Self {
            session,
            size: (w, h),
            state_shape,
            state: vec![0.0; state_len],
            has_sigma,
            reset_gap_us,
            last_t_us: None,
            resets: 0,
            depth: Vec::new(),
            sigma: Vec::new(),
        })
    }

    /// The model's input size (width, height).
    pub fn size(&self) -> (usize, usize) {
        self.size
    }

    /// Runs one frame at event time `t_us`: `events` and `rgb` already at the model's size
    /// (W×H and W×H×3 interleaved, RGB in [0, 1]).
    pub fn step(&mut self, t_us: u64, events: &[f32], rgb: &[f32]) -> Result<(), RecurrentError> {
        let (w, h) = self.size;
        if events.len() != w * h || rgb.len() != w * h * 3 {
            return Err(RecurrentError::Inference(format!(
                "inputs must be {w}×{h}: got {} event values and {} RGB values",
                events.len(),
                rgb.len()
            )));
        }
        let gap = match self.last_t_us {
            Some(last) => t_us < last || t_us - last > self.reset_gap_us,
            None => true,
        };
        if gap {
            self.state.iter_mut().for_each(|v| *v = 0.0);
            self.resets += 1;
        }
        self.last_t_us = Some(t_us);
        // Interleaved RGB → planar.
        let mut planar = vec![0f32; w * h * 3];
        for (i, px) in rgb.chunks_exact(3).enumerate() {
            for c in 0..3 {
                planar[c * w * h + i] = px[c];
            }
        }
        let tensor = |shape: Vec<usize>, data: Vec<f32>| {
            ort::value::Tensor::from_array((shape, data))
                .map_err(|e| RecurrentError::Inference(e.to_string()))
        };
        let inputs = ort::inputs![
            "events" => tensor(vec![1, 1, h, w], events.to_vec())?,
            "rgb" => tensor(vec![1, 3, h, w], planar)?,
            "state" => tensor(self.state_shape.clone(), self.state.clone())?,
        ];
        let outputs = self
            .session
            .run(inputs)
            .map_err(|e| RecurrentError::Inference(e.to_string()))?;
        let take = |name: &str, len: usize| -> Result<Vec<f32>, RecurrentError> {
            let (_, data) = outputs[name]
                .try_extract_tensor::<f32>()
                .map_err(|e| RecurrentError::Inference(e.to_string()))?;
            if data.len() != len {
                return Err(RecurrentError::Inference(format!(
                    "output {name} has {} values, expected {len}",
                    data.len()
                )));
            }
            Ok(data.to_vec())
        };
        self.depth = take("depth", w * h)?;
        self.state = take("state_out", self.state.len())?;
        self.sigma = if self.has_sigma {
            take("depth_sigma", w * h)?
        } else {
            Vec::new()
        };
        Ok(())
    }

    /// Depth of the box `[x, y, w, h]` given in an image of `image_size` (the event plane):
    /// the median of the network's depth over the box, with the model's uncertainty (or 10 %
    /// of the depth) plus the spread inside the box.
    pub fn box_depth(&self, bbox: [f32; 4], image_size: (usize, usize)) -> Option<DepthEstimate> {
        let (w, h) = self.size;
        if self.depth.len() != w * h || image_size.0 == 0 || image_size.1 == 0 {
            return None;
        }
        let sx = w as f64 / image_size.0 as f64;
        let sy = h as f64 / image_size.1 as f64;
        let [bx, by, bw, bh] = bbox.map(|v| v as f64);
        let x0 = ((bx * sx).floor().max(0.0) as usize).min(w - 1);
        let y0 = ((by * sy).floor().max(0.0) as usize).min(h - 1);
        let x1 = (((bx + bw) * sx).ceil() as usize).clamp(x0 + 1, w);
        let y1 = (((by + bh) * sy).ceil() as usize).clamp(y0 + 1, h);
        let mut values = Vec::new();
        let mut sigmas = Vec::new();
        for y in y0..y1 {
            for x in x0..x1 {
                let d = self.depth[y * w + x];
                if d > 0.0 && d.is_finite() {
                    values.push(d as f64);
                    if let Some(s) = self.sigma.get(y * w + x) {
                        sigmas.push(*s as f64);
                    }
                }
            }
        }
        if values.is_empty() {
            return None;
        }
        values.sort_by(f64::total_cmp);
        let median = values[values.len() / 2];
        let model_sigma = if sigmas.is_empty() {
            DEFAULT_RELATIVE_SIGMA * median
        } else {
            sigmas.sort_by(f64::total_cmp);
            sigmas[sigmas.len() / 2]
        };
        let spread = (values[values.len() * 3 / 4] - values[values.len() / 4]) / 1.349;
        Some(DepthEstimate {
            depth_m: median,
            sigma_m: model_sigma.hypot(spread / (values.len() as f64).sqrt()),
            source: DepthSource::Network,
        })
    }
}
