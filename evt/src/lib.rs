//! evsbox-evt: event data as Prophesee sensors and tools write it — the EVT 2.0, 2.1 and 3.0
//! codecs, RAW files (header, streamed reading, atomic writing), DAT files, and telling
//! which an event file is.
//!
//! Owns: the event vocabulary ([`Polarity`], [`TriggerEdge`], [`codec::Event`]) and every
//! byte layout of it on disk or on the wire from a sensor. Never: hardware, IPC or threads —
//! the capture daemon, the simulator, the CLI and the fuzzers all link it, and none of them
//! may pull a USB or shared-memory stack through it.
#![warn(missing_docs)]

pub mod codec;
pub mod dat_file;
pub mod event_file;
pub mod raw_file;
pub mod synthetic;

/// Polarity of a contrast-detection (CD) event.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Polarity {
    /// Brightness decreased.
    Off,
    /// Brightness increased.
    On,
}

/// Edge of an external-trigger event.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TriggerEdge {
    /// Falling edge (value 0 on the wire).
    Falling,
    /// Rising edge (value 1 on the wire).
    Rising,
}
