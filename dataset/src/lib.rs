//! evsbox-dataset: what a recording or synthetic session looks like on disk
//! (`docs/dataset.md`), and how durable files are written.
//!
//! Owns: the layout's file names, the RGB frame index (`frames.csv`), the ground truth of
//! people (`gt/objects.csv`), the manifests and pose tables (`layout`), stored poses, 8-bit PNG frames, the one CSV table reader, and [`durable::write_atomic`]. Never: decodes events (that is `evsbox-evt`),
//! touches hardware or IPC, or writes a durable file in place.
#![warn(missing_docs)]

pub mod durable;
pub mod frames;
pub mod layout;
pub mod objects;
pub mod pose;
pub mod table;

/// The event stream of a recording, a Prophesee RAW file.
pub const EVENTS_FILE: &str = "events.raw";
/// The folder of RGB frames and their index.
pub const RGB_DIR: &str = "rgb";
/// The box's RGB frames nearest the queries at the sensor's resolution (synthetic sessions
/// generated with `evsbox sim --sensor-frames`).
pub const RGB_SENSOR_DIR: &str = "rgb-sensor";
