//! Event sources of the capture daemon: RAW replay and the live USB camera (`usb/`), both
//! feeding the same decoder → chunker path.

pub mod raw_replay;
