//! Hardware-in-loop harness for trigger timing (design.md §7): RGB VSync → EXT_TRIGGER edge
//! latency, jitter, missing and double edges, and frame↔trigger pairing, measured through the
//! capture daemon's own pairing code. The simulated camera pair injects known faults (jitter,
//! clock drift, dropped and double edges, a late start) so that CI checks that each is
//! detected and counted.
//!
//! Owns: the simulation, the measurement and its report. Never: changes camera settings.
#![warn(missing_docs)]

pub mod args;
pub mod device;
pub mod plot;
pub mod report;
pub mod simulation;
