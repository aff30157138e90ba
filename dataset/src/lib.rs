//! evsbox-dataset: what a recording or synthetic session looks like on disk
//! (`docs/dataset.md`), and how durable files are written.
//!
//! Owns: the layout's file names, the RGB frame index (`frames.csv`) header, 8-bit PNG
//! frames, and [`durable::write_atomic`]. Never: decodes events (that is `evsbox-evt`),
//! touches hardware or IPC, or writes a durable file in place.
#![warn(missing_docs)]

pub mod durable;
pub mod frames;

/// The event stream of a recording, a Prophesee RAW file.
pub const EVENTS_FILE: &str = "events.raw";
/// The folder of RGB frames and their index.
pub const RGB_DIR: &str = "rgb";
