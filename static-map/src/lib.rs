//! The static map (paper §5.3): the owned model, its memory-mappable file, COLMAP import and
//! export, and the build from posed images.
//!
//! Owns: everything about the static layer. Never: the dynamic layers or IPC.

pub mod build;
pub mod claims;
pub mod colmap;
pub mod diff;
pub mod format;
pub mod model;
pub mod observation;
pub mod refresh;
pub mod store;

use std::path::Path;

use serde::Serialize;

pub use format::{MapFileError, MappedMap};
pub use model::StaticMap;

/// What `evsbox map info` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MapInfo {
    /// Format version of the file.
    pub format_version: u32,
    /// Content version.
    pub version: u64,
    /// Points.
    pub points: usize,
    /// Images.
    pub images: usize,
    /// Cameras.
    pub cameras: usize,
    /// Observations (2D points) in all images.
    pub observations: usize,
    /// `orb`, `xfeat` or `none`.
    pub descriptor_kind: String,
    /// Bounds of the points, map frame, m.
    pub bbox_min: [f64; 3],
    /// Bounds of the points, map frame, m.
    pub bbox_max: [f64; 3],
    /// Mean track length.
    pub mean_track_length: f64,
    /// File size, bytes.
    pub file_bytes: u64,
    /// How much claimed accuracy is widened on this map (1: not measured; `claims`).
    pub claim_scale: f64,
}

/// Reads the summary of the map at `path` (checksum verified).
pub fn info(path: &Path) -> Result<MapInfo, MapFileError> {
    let map = MappedMap::open(path, true)?;
    let points = map.points();
    let (bbox_min, bbox_max) = model::bounds_of(points.iter().map(|p| p.xyz));
    Ok(MapInfo {
        format_version: format::FORMAT_VERSION,
        version: map.version(),
        points: points.len(),
        images: map.images().len(),
        cameras: map.cameras().len(),
        observations: map.observations().len(),
        descriptor_kind: map
            .descriptor_kind()
            .map(|k| k.name().to_string())
            .unwrap_or_else(|| "none".into()),
        bbox_min,
        bbox_max,
        mean_track_length: if points.is_empty() {
            0.0
        } else {
            map.tracks().len() as f64 / points.len() as f64
        },
        file_bytes: map.file_bytes(),
        claim_scale: map.claim_scale(),
    })
}
