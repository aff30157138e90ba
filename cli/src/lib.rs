//! The `evsbox` command's logic: the development/single-box supervisor (`evsbox run`), the
//! health view (`evsbox status`), `evsbox stop`, event-file tools and the synthetic world.
//!
//! Owns: process supervision and heartbeat interpretation. Never: stage logic.
#![warn(missing_docs)]

pub mod calibrate;
pub mod dataset_import;
pub mod eval;
pub mod eval_appearance;
pub mod eval_crossview;
pub mod eval_localization;
pub mod eval_plot;
pub mod events;
pub mod lifelong;
pub mod localize;
pub mod map;
pub mod models;
pub mod paths;
pub mod progress;
pub mod query;
pub mod record;
pub mod sim;
pub mod status;
pub mod supervisor;
