//! The phone API's contract (`docs/openapi.json`, design.md §5), shared by the gateway that
//! serves it and every client that speaks it (`evsbox query`, the tests):
//! - [`request`]: the `request` part of `POST /v1/localize`, its camera and prior, and their
//!   checks;
//! - [`answer`]: the answers, localized and error;
//! - [`multipart`]: building the multipart body a client sends;
//! - [`tokens`]: the device token file.
//!
//! Owns: the JSON shapes and their checks. Never: HTTP serving, IPC, image decoding — a client
//! links this crate without a server or a camera stack.
#![warn(missing_docs)]

pub mod answer;
pub mod multipart;
pub mod request;
pub mod tokens;

pub use answer::{ErrorAnswer, HolderJson, LocalizeAnswer};
pub use request::{CameraJson, LocalizeRequest, MotionSampleJson, PriorJson};
