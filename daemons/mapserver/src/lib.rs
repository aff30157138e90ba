//! Map server stage: owns the static map (mapped read-only, zero-copy for readers) and the
//! time-indexed dynamic map, and answers "global map at time t" (paper §5.3, §6.4–6.5).
//! This release serves the snapshot service with an explicit "no static map loaded" answer and
//! counts incoming dynamic features; the maps come with issue #6.
//!
//! Owns: the `[mapserver]` section and snapshot replies. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod static_map;

use evsbox_runtime::config::{ConfigError, Validate};
use evsbox_schemas::fixed_str::FixedStr;
use evsbox_schemas::optimizer_to_mapserver::{MapSnapshotDescriptor, MapSnapshotRequest};
use serde::Deserialize;

/// Snapshot status: no static map is loaded.
pub const STATUS_NO_STATIC_MAP: u32 = 1;

/// `[mapserver]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapServerConfig {
    /// Static map file, empty = none.
    pub static_map: String,
}

impl Validate for MapServerConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        Ok(())
    }
}

/// The answer to a snapshot request while no map is loaded.
pub fn snapshot_without_map(
    request: &MapSnapshotRequest,
    dynamic_version: u64,
) -> MapSnapshotDescriptor {
    let mut reply = MapSnapshotDescriptor::zeroed();
    reply.query_id = request.query_id;
    reply.t_us = request.t_us;
    reply.dynamic_version = dynamic_version;
    reply.status = STATUS_NO_STATIC_MAP;
    reply.static_map_path = FixedStr::empty();
    reply
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reply_echoes_the_query_and_says_no_map() {
        let mut request = MapSnapshotRequest::zeroed();
        request.query_id = 42;
        request.t_us = 7;
        let reply = snapshot_without_map(&request, 3);
        assert_eq!(
            (reply.query_id, reply.t_us, reply.status),
            (42, 7, STATUS_NO_STATIC_MAP)
        );
        assert_eq!(reply.dynamic_version, 3);
    }
}
