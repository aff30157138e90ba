//! Hardware-in-loop harness for trigger timing (design.md §7): RGB VSync → EXT_TRIGGER edge
//! latency, jitter, missing and double edges, frame↔trigger pairing under load, on the real box
//! or against a simulated camera pair in CI.
//!
//! Owns: timing measurement and its report. Never: changes camera settings beyond what a
//! measurement needs. The harness itself arrives with issue #4; this crate holds its place in
//! the layout so that the workspace shape of design.md §3 is complete.
#![warn(missing_docs)]
