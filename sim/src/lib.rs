//! Synthetic world (design.md §6): a textured venue with moving and moved objects, stationary
//! RGB and event cameras with known calibration, ESIM-style events written as real EVT 3.0,
//! and phone traces with ground truth, over sessions of weeks and months.
//!
//! Owns: everything generated for tests and the embedded default. Never: is needed by a
//! deployed box. The world itself arrives with issue #5; until then the capture daemon's test
//! pattern feeds the pipeline.
#![warn(missing_docs)]
