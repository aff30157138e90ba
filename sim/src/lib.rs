//! Synthetic world (design.md §6): a textured venue with moving and moved objects, stationary
//! RGB and event cameras with known calibration, ESIM-style events written as real EVT 3.0
//! with trigger edges per RGB exposure, and phone traces with ground truth, over sessions of
//! weeks and months. `evsbox sim` drives [`dataset::generate`]; the layout it writes is
//! documented in docs/dataset.md and read back through `evsbox_dataset::layout`.
//!
//! Owns: everything generated for tests, benchmarks and the embedded default. Never: is needed
//! by a deployed box.
#![warn(missing_docs)]

pub mod dataset;
pub mod esim;
pub mod exposure;
pub mod lighting;
pub mod render;
pub mod rig;
pub mod rng;
pub mod session;
pub mod solid;
pub mod spec;
pub mod texture;
pub mod venue;
pub mod views;
pub mod walkers;
