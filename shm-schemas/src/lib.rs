//! Every type that crosses a process boundary in evsbox, and the service names and sizing that
//! carry them.
//!
//! Owns: the memory layout of messages in shared memory (`#[repr(C)]`, [`ZeroCopySend`],
//! self-contained: no pointers, no heap), the schema version, and the table of iceoryx2
//! services. Never: logic, I/O, or a dependency on another evsbox crate.
//!
//! Files are named by direction (`capture_to_preprocess.rs` is the contract between those two
//! processes) so that a reader can follow a frame from the camera to the phone's answer.
//!
//! ```
//! use evsbox_schemas::prelude::*;
//! let mut event = PackedEvent::cd(12, 640, 360, Polarity::On);
//! assert_eq!(event.x(), 640);
//! assert_eq!(event.polarity(), Polarity::On);
//! event = PackedEvent::trigger(40, 0, TriggerEdge::Rising);
//! assert_eq!(event.kind(), EventKind::ExtTrigger);
//! assert_eq!(SCHEMA_VERSION, MessageHeader::new(MessageKind::EventChunk, 0).schema_version);
//! ```
#![warn(missing_docs)]

pub mod bridge_to_mapserver;
pub mod capture_to_preprocess;
pub mod daemons_to_monitor;
pub mod depth_to_mapserver;
pub mod depth_to_optimizer;
pub mod fixed_str;
pub mod gateway_to_optimizer;
pub mod message_header;
pub mod optimizer_to_mapserver;
pub mod preprocess_to_tracker;
pub mod services;
pub mod tracker_to_depth;
pub mod version;

pub use iceoryx2::prelude::ZeroCopySend;

/// The imports that a daemon needs to speak every schema.
pub mod prelude {
    pub use crate::bridge_to_mapserver::*;
    pub use crate::capture_to_preprocess::*;
    pub use crate::daemons_to_monitor::*;
    pub use crate::depth_to_mapserver::*;
    pub use crate::depth_to_optimizer::*;
    pub use crate::fixed_str::FixedStr;
    pub use crate::gateway_to_optimizer::*;
    pub use crate::message_header::*;
    pub use crate::optimizer_to_mapserver::*;
    pub use crate::preprocess_to_tracker::*;
    pub use crate::services::*;
    pub use crate::tracker_to_depth::*;
    pub use crate::version::*;
}
