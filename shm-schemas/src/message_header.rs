//! The header at the start of every message: schema version, kind, sequence, publish time.
//!
//! Owns: message identity and the receive-side version check. Never: payload semantics.

use iceoryx2::prelude::ZeroCopySend;

use crate::version::SCHEMA_VERSION;

/// What a message is; written by the producer, checked by the consumer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum MessageKind {
    /// [`crate::capture_to_preprocess::EventChunkHeader`]
    EventChunk = 1,
    /// [`crate::capture_to_preprocess::RgbFrameHeader`]
    RgbFrame = 2,
    /// [`crate::preprocess_to_tracker::FramePairHeader`]
    FramePair = 3,
    /// [`crate::tracker_to_depth::Tracks`]
    Tracks = 4,
    /// [`crate::depth_to_mapserver::DynamicFeaturesHeader`]
    DynamicFeatures = 5,
    /// [`crate::optimizer_to_mapserver::MapSnapshotRequest`]
    MapSnapshotRequest = 6,
    /// [`crate::optimizer_to_mapserver::MapSnapshotDescriptor`]
    MapSnapshotReply = 7,
    /// [`crate::gateway_to_optimizer::LocalizeRequestHeader`]
    LocalizeRequest = 8,
    /// [`crate::gateway_to_optimizer::LocalizeReply`]
    LocalizeReply = 9,
    /// [`crate::daemons_to_monitor::Heartbeat`]
    Heartbeat = 10,
    /// [`crate::optimizer_to_mapserver::MapVersionChanged`]
    MapVersionChanged = 11,
    /// [`crate::optimizer_to_mapserver::TrackFloorsHeader`]
    TrackFloors = 12,
    /// [`crate::bridge_to_mapserver::RemoteFeaturesHeader`]
    RemoteFeatures = 13,
    /// [`crate::depth_to_optimizer::ObjectCropsHeader`]
    ObjectCrops = 14,
}

/// First field of every message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct MessageHeader {
    /// [`SCHEMA_VERSION`] of the producer.
    pub schema_version: u32,
    /// [`MessageKind`] as its `u32` value.
    pub kind: u32,
    /// Per-producer sequence number, starting at 0 when the producer starts.
    pub sequence: u64,
    /// Wall-clock (CLOCK_REALTIME) time of publishing, ns since the Unix epoch.
    pub publish_time_ns: u64,
}

/// Why a received message was not accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MessageCheckError {
    /// The producer was built from another schema version: rebuild and redeploy all daemons
    /// from one release.
    #[error("message schema version {found} differs from this build's {expected}: deploy all evsbox daemons from one release")]
    SchemaVersion {
        /// version in the message
        found: u32,
        /// version of this build
        expected: u32,
    },
    /// The message is of another kind than the service carries.
    #[error("message kind {found} where kind {expected} was expected")]
    Kind {
        /// kind in the message
        found: u32,
        /// kind this service carries
        expected: u32,
    },
}

impl MessageHeader {
    /// A header of `kind` with this build's schema version, stamped now.
    pub fn new(kind: MessageKind, sequence: u64) -> Self {
        Self {
            schema_version: SCHEMA_VERSION,
            kind: kind as u32,
            sequence,
            publish_time_ns: wall_clock_ns(),
        }
    }

    /// Checks version and kind on receipt.
    pub fn check(&self, expected: MessageKind) -> Result<(), MessageCheckError> {
        if self.schema_version != SCHEMA_VERSION {
            return Err(MessageCheckError::SchemaVersion {
                found: self.schema_version,
                expected: SCHEMA_VERSION,
            });
        }
        if self.kind != expected as u32 {
            return Err(MessageCheckError::Kind {
                found: self.kind,
                expected: expected as u32,
            });
        }
        Ok(())
    }
}

/// CLOCK_REALTIME in ns since the Unix epoch (0 if the clock is before 1970).
pub fn wall_clock_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_refuses_other_version_and_kind() {
        let mut header = MessageHeader::new(MessageKind::Tracks, 7);
        assert_eq!(header.check(MessageKind::Tracks), Ok(()));
        assert_eq!(
            header.check(MessageKind::Heartbeat),
            Err(MessageCheckError::Kind {
                found: MessageKind::Tracks as u32,
                expected: MessageKind::Heartbeat as u32
            })
        );
        header.schema_version = SCHEMA_VERSION + 1;
        assert!(matches!(
            header.check(MessageKind::Tracks),
            Err(MessageCheckError::SchemaVersion { .. })
        ));
    }
}

/// A message (or message user header) that starts with a [`MessageHeader`].
pub trait Message {
    /// The kind this type is published as.
    const KIND: MessageKind;
    /// Its header.
    fn message_header(&self) -> &MessageHeader;
    /// Its header, for the producer to stamp.
    fn message_header_mut(&mut self) -> &mut MessageHeader;
}

/// Implements [`Message`] for types whose first field is `header: MessageHeader`.
macro_rules! impl_message {
    ($($ty:ty => $kind:ident),* $(,)?) => {
        $(impl $crate::message_header::Message for $ty {
            const KIND: $crate::message_header::MessageKind =
                $crate::message_header::MessageKind::$kind;
            fn message_header(&self) -> &$crate::message_header::MessageHeader {
                &self.header
            }
            fn message_header_mut(&mut self) -> &mut $crate::message_header::MessageHeader {
                &mut self.header
            }
        }
        impl $ty {
            /// All fields zero, header stamped with this build's version and the kind.
            pub fn zeroed() -> Self {
                // SAFETY: every field of every message type is an integer, a float, or an
                // array or repr(C) struct of those, for which all-zero bytes are a valid value.
                let mut value: Self = unsafe { core::mem::zeroed() };
                value.header = $crate::message_header::MessageHeader::new(
                    $crate::message_header::MessageKind::$kind,
                    0,
                );
                value
            }
        }
        impl Default for $ty {
            fn default() -> Self {
                Self::zeroed()
            }
        })*
    };
}

impl_message! {
    crate::capture_to_preprocess::EventChunkHeader => EventChunk,
    crate::capture_to_preprocess::RgbFrameHeader => RgbFrame,
    crate::preprocess_to_tracker::FramePairHeader => FramePair,
    crate::tracker_to_depth::Tracks => Tracks,
    crate::depth_to_mapserver::DynamicFeaturesHeader => DynamicFeatures,
    crate::optimizer_to_mapserver::MapSnapshotRequest => MapSnapshotRequest,
    crate::optimizer_to_mapserver::MapSnapshotDescriptor => MapSnapshotReply,
    crate::optimizer_to_mapserver::MapVersionChanged => MapVersionChanged,
    crate::optimizer_to_mapserver::TrackFloorsHeader => TrackFloors,
    crate::gateway_to_optimizer::LocalizeRequestHeader => LocalizeRequest,
    crate::gateway_to_optimizer::LocalizeReply => LocalizeReply,
    crate::daemons_to_monitor::Heartbeat => Heartbeat,
    crate::bridge_to_mapserver::RemoteFeaturesHeader => RemoteFeatures,
    crate::depth_to_optimizer::ObjectCropsHeader => ObjectCrops,
}
