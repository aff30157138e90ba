//! The iceoryx2 services of evsbox: names, messaging pattern and sizing, in one table.
//!
//! Owns: every service name and how much shared memory each may take. Daemons create their
//! ports from these specs, and check free `/dev/shm` against [`PubSubSpec::worst_case_bytes`]
//! before they start (iceoryx2 reserves the worst case; a too-small /dev/shm kills the
//! publisher with SIGBUS instead of returning an error).

use crate::bridge_to_mapserver::RemoteFeaturesHeader;
use crate::capture_to_preprocess::{EventChunkHeader, PackedEvent, RgbFrameHeader};
use crate::daemons_to_monitor::Heartbeat;
use crate::depth_to_mapserver::{DynamicFeature, DynamicFeaturesHeader};
use crate::depth_to_optimizer::{ObjectCropsHeader, MAX_CROPS_PER_FRAME, MAX_CROP_PIXELS};
use crate::gateway_to_optimizer::{LocalizeReply, LocalizeRequestHeader, MAX_QUERY_PIXELS};
use crate::optimizer_to_mapserver::{
    MapPoint, MapSnapshotDescriptor, MapSnapshotRequest, MapVersionChanged, TrackFloor,
    TrackFloorsHeader,
};
use crate::preprocess_to_tracker::FramePairHeader;
use crate::tracker_to_depth::Tracks;

/// Most events one chunk carries: 1 ms at the default 50 Mev/s ERC limit is 50 k; a denser
/// slice is split into several chunks. Smaller chunks buy a deeper subscriber queue (256
/// chunks, a quarter second) for the same shared memory.
pub const MAX_EVENTS_PER_CHUNK: usize = 65_536;
/// Largest RGB frame: 2048 × 1536 × 3 bytes.
pub const MAX_RGB_FRAME_BYTES: usize = 2048 * 1536 * 3;
/// Largest frame-pair payload: the RGB frame plus a 1280×720 f32 plane and an i16 plane.
pub const MAX_FRAME_PAIR_BYTES: usize = MAX_RGB_FRAME_BYTES + 1280 * 720 * (4 + 2);
/// Most dynamic features per frame.
pub const MAX_DYNAMIC_FEATURES_PER_FRAME: usize = 4096;
/// Most points in one snapshot reply.
pub const MAX_SNAPSHOT_POINTS: usize = 65_536;

/// Sizing of one publish-subscribe service.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PubSubSpec {
    /// Service name.
    pub name: &'static str,
    /// Bytes of the user header.
    pub header_bytes: usize,
    /// Bytes of one payload element.
    pub element_bytes: usize,
    /// Elements per sample at most (1 for fixed-size messages).
    pub max_elements: usize,
    /// Publishers that may exist at once (a restarting daemon needs a spare slot).
    pub max_publishers: usize,
    /// Subscribers that may exist at once.
    pub max_subscribers: usize,
    /// Samples each subscriber buffers.
    pub subscriber_buffer: usize,
    /// Samples a subscriber may hold at once.
    pub subscriber_borrowed: usize,
    /// Samples kept for late joiners.
    pub history: usize,
    /// Samples a publisher may loan at once.
    pub publisher_loans: usize,
    /// When true the oldest sample is overwritten for a slow subscriber (the producer never
    /// blocks); drops are counted by the producer.
    pub safe_overflow: bool,
}

impl PubSubSpec {
    /// Largest payload in bytes.
    pub const fn max_payload_bytes(&self) -> usize {
        self.element_bytes * self.max_elements
    }

    /// Samples one publisher pre-allocates in the worst case.
    pub const fn samples_per_publisher(&self) -> usize {
        self.max_subscribers * (self.subscriber_buffer + self.subscriber_borrowed)
            + self.history
            + self.publisher_loans
    }

    /// Shared memory that one publisher of this service reserves, in the worst case.
    pub const fn worst_case_bytes(&self) -> usize {
        // 64 bytes: iceoryx2's own per-sample header, rounded up.
        self.samples_per_publisher() * (self.header_bytes + self.max_payload_bytes() + 64)
    }
}

/// Sizing of one request-response service.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RequestResponseSpec {
    /// Service name.
    pub name: &'static str,
    /// Bytes of the request (header + largest slice).
    pub request_bytes: usize,
    /// Bytes of the response (header + largest slice).
    pub response_bytes: usize,
    /// Largest request slice, in elements.
    pub max_request_elements: usize,
    /// Largest response slice, in elements.
    pub max_response_elements: usize,
    /// Clients that may exist at once.
    pub max_clients: usize,
    /// Servers that may exist at once.
    pub max_servers: usize,
    /// Requests in flight per client.
    pub max_active_requests_per_client: usize,
}

impl RequestResponseSpec {
    /// Shared memory that one client reserves for its requests, in the worst case.
    pub const fn client_worst_case_bytes(&self) -> usize {
        (self.max_active_requests_per_client + 1) * (self.request_bytes + 64)
    }

    /// Shared memory that one server reserves for its responses, in the worst case.
    pub const fn server_worst_case_bytes(&self) -> usize {
        self.max_clients * (self.max_active_requests_per_client + 1) * (self.response_bytes + 64)
    }
}

/// capture → preprocess: decoded event chunks.
pub const EVENTS: PubSubSpec = PubSubSpec {
    name: "evsbox/capture/events",
    header_bytes: size_of::<EventChunkHeader>(),
    element_bytes: size_of::<PackedEvent>(),
    max_elements: MAX_EVENTS_PER_CHUNK,
    max_publishers: 2,
    max_subscribers: 4,
    subscriber_buffer: 256,
    subscriber_borrowed: 2,
    history: 0,
    publisher_loans: 2,
    safe_overflow: true,
};

/// capture → preprocess: RGB frames with their event-clock time.
pub const RGB_FRAMES: PubSubSpec = PubSubSpec {
    name: "evsbox/capture/rgb",
    header_bytes: size_of::<RgbFrameHeader>(),
    element_bytes: 1,
    max_elements: MAX_RGB_FRAME_BYTES,
    max_publishers: 2,
    max_subscribers: 3,
    // Eight frame periods (266 ms at 30 Hz). A replay or camera that stalled and catches up
    // sends frames back to back; with a buffer of three a loaded box lost two of twenty in
    // CI (`rgb_frames_in` 18 of capture's 20). Costs 15 more samples of 9 MiB, touched only
    // when used.
    subscriber_buffer: 8,
    subscriber_borrowed: 1,
    history: 0,
    publisher_loans: 2,
    safe_overflow: true,
};

/// preprocess → tracker, depth: RGB + event image pairs.
pub const FRAME_PAIRS: PubSubSpec = PubSubSpec {
    name: "evsbox/preprocess/frame-pairs",
    header_bytes: size_of::<FramePairHeader>(),
    element_bytes: 1,
    max_elements: MAX_FRAME_PAIR_BYTES,
    max_publishers: 2,
    // Tracker, depth, the gateway's operator page, and one spare for a restarting daemon
    // whose dead port is not yet reclaimed.
    max_subscribers: 4,
    // Four frame periods (133 ms at 30 Hz): the depth stage holds a pair until its tracks
    // come, and a stall of its XFeat step longer than two periods on a loaded box lost pairs
    // with a buffer of two (seen twice in CI: "tracks of frame N arrived without its frame
    // pair"). Costs 6 more samples of 15 MB of shared memory.
    subscriber_buffer: 4,
    subscriber_borrowed: 1,
    history: 0,
    publisher_loans: 2,
    safe_overflow: true,
};

/// tracker → depth: tracked boxes.
pub const TRACKS: PubSubSpec = PubSubSpec {
    name: "evsbox/tracker/tracks",
    header_bytes: 0,
    element_bytes: size_of::<Tracks>(),
    max_elements: 1,
    max_publishers: 2,
    max_subscribers: 4,
    subscriber_buffer: 16,
    subscriber_borrowed: 2,
    history: 1,
    publisher_loans: 2,
    safe_overflow: true,
};

/// depth → mapserver: world-frame dynamic features.
pub const DYNAMIC_FEATURES: PubSubSpec = PubSubSpec {
    name: "evsbox/depth/dynamic-features",
    header_bytes: size_of::<DynamicFeaturesHeader>(),
    element_bytes: size_of::<DynamicFeature>(),
    max_elements: MAX_DYNAMIC_FEATURES_PER_FRAME,
    max_publishers: 2,
    // The mapserver, the bridge (issue #25) and a spare for a restarting one.
    max_subscribers: 4,
    subscriber_buffer: 8,
    subscriber_borrowed: 2,
    history: 0,
    publisher_loans: 2,
    safe_overflow: true,
};

/// depth → optimizer: the box's crop of each tracked object at a frame (issue #21 item 2).
pub const OBJECT_CROPS: PubSubSpec = PubSubSpec {
    name: "evsbox/depth/object-crops",
    header_bytes: size_of::<ObjectCropsHeader>(),
    element_bytes: 1,
    max_elements: MAX_CROPS_PER_FRAME * MAX_CROP_PIXELS,
    max_publishers: 2,
    // The optimizer and a spare for a restarting one.
    max_subscribers: 2,
    // Only the newest crop of each track is wanted: a short queue, drained as it fills.
    subscriber_buffer: 4,
    subscriber_borrowed: 2,
    history: 0,
    publisher_loans: 2,
    safe_overflow: true,
};

/// Dynamic features of the venue's other boxes, from the bridge (issue #25).
pub const REMOTE_FEATURES: PubSubSpec = PubSubSpec {
    name: "evsbox/bridge/remote-features",
    header_bytes: size_of::<RemoteFeaturesHeader>(),
    element_bytes: size_of::<DynamicFeature>(),
    max_elements: MAX_DYNAMIC_FEATURES_PER_FRAME,
    max_publishers: 2,
    max_subscribers: 2,
    // Several boxes' frames arrive together: 32 frames is a second of three boxes.
    subscriber_buffer: 32,
    subscriber_borrowed: 2,
    history: 0,
    publisher_loans: 2,
    safe_overflow: true,
};

/// mapserver → anyone: map version changes.
pub const MAP_VERSION: PubSubSpec = PubSubSpec {
    name: "evsbox/mapserver/version",
    header_bytes: 0,
    element_bytes: size_of::<MapVersionChanged>(),
    max_elements: 1,
    max_publishers: 2,
    max_subscribers: 8,
    subscriber_buffer: 4,
    subscriber_borrowed: 1,
    history: 1,
    publisher_loans: 1,
    safe_overflow: true,
};

/// mapserver → optimizer: the tracked people's floor positions, one sample a frame. The
/// optimizer reads them only when a query comes, so its queue is the history: 320 samples,
/// over 10 s at 30 Hz, the longest phone trajectory the API takes; older ones are overwritten.
pub const TRACK_FLOORS: PubSubSpec = PubSubSpec {
    name: "evsbox/mapserver/track-floors",
    header_bytes: size_of::<TrackFloorsHeader>(),
    element_bytes: size_of::<TrackFloor>(),
    max_elements: crate::tracker_to_depth::MAX_TRACKS,
    max_publishers: 2,
    max_subscribers: 2,
    subscriber_buffer: 320,
    subscriber_borrowed: 2,
    history: 0,
    publisher_loans: 2,
    safe_overflow: true,
};

/// every daemon → monitors: heartbeats.
pub const HEARTBEATS: PubSubSpec = PubSubSpec {
    name: "evsbox/health/heartbeat",
    header_bytes: 0,
    element_bytes: size_of::<Heartbeat>(),
    max_elements: 1,
    max_publishers: 24,
    max_subscribers: 8,
    subscriber_buffer: 32,
    subscriber_borrowed: 2,
    history: 1,
    publisher_loans: 1,
    safe_overflow: true,
};

/// optimizer → mapserver: global map at time t.
pub const MAP_SNAPSHOT: RequestResponseSpec = RequestResponseSpec {
    name: "evsbox/mapserver/snapshot",
    request_bytes: size_of::<MapSnapshotRequest>(),
    response_bytes: size_of::<MapSnapshotDescriptor>()
        + MAX_SNAPSHOT_POINTS * size_of::<MapPoint>(),
    max_request_elements: 1,
    max_response_elements: MAX_SNAPSHOT_POINTS,
    max_clients: 4,
    max_servers: 2,
    max_active_requests_per_client: 2,
};

/// gateway → optimizer: localize a phone image.
pub const LOCALIZE: RequestResponseSpec = RequestResponseSpec {
    name: "evsbox/optimizer/localize",
    request_bytes: size_of::<LocalizeRequestHeader>() + MAX_QUERY_PIXELS,
    response_bytes: size_of::<LocalizeReply>(),
    max_request_elements: MAX_QUERY_PIXELS,
    max_response_elements: 1,
    max_clients: 4,
    max_servers: 2,
    max_active_requests_per_client: 4,
};

/// The daemons of one box, in pipeline order (design.md §2).
pub const DAEMONS: [&str; 7] = [
    "capture",
    "preprocess",
    "tracker",
    "depth",
    "mapserver",
    "optimizer",
    "gateway",
];

/// Daemons a box runs only where its configuration asks for them: the bridge, in a venue of
/// several boxes (issue #25). `evsbox status` lists them once they report.
pub const OPTIONAL_DAEMONS: [&str; 1] = ["bridge"];

/// All publish-subscribe services.
pub const ALL_PUB_SUB: [PubSubSpec; 10] = [
    EVENTS,
    RGB_FRAMES,
    FRAME_PAIRS,
    TRACKS,
    DYNAMIC_FEATURES,
    MAP_VERSION,
    TRACK_FLOORS,
    HEARTBEATS,
    REMOTE_FEATURES,
    OBJECT_CROPS,
];

/// Name of the event (wake-up) service that accompanies a publish-subscribe service.
pub fn wakeup_service_name(data_service: &str) -> String {
    format!("{data_service}/wakeup")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_sizes_fit_a_box() {
        let mut names: Vec<&str> = ALL_PUB_SUB.iter().map(|s| s.name).collect();
        names.push(MAP_SNAPSHOT.name);
        names.push(LOCALIZE.name);
        let count = names.len();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), count);
        // every publisher of the whole box together must fit the NUC's default /dev/shm
        // (half of 16 GiB RAM) with a wide margin
        let total: usize = ALL_PUB_SUB.iter().map(|s| s.worst_case_bytes()).sum();
        assert!(total < 2 << 30, "pub-sub worst case {total} bytes");
        assert_eq!(RGB_FRAMES.max_payload_bytes(), 9_437_184);
    }
}
