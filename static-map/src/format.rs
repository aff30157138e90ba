//! The static map file (`.evsmap`, format version 2): a fixed header, then sections of
//! `#[repr(C)]` little-endian records, each section 64-byte aligned, so that a reader maps the
//! file and uses the records in place (zero copy, any number of readers). A CRC-32 of the
//! header and one of the payload are checked on load. Files are written atomically (temporary
//! file, fsync, rename, fsync of the directory).
//!
//! ```text
//! header (256 B) | cameras | images | names | observations | points | tracks | descriptors
//!                 | appearance set 1 | … | appearance set n     (version 2; n ≤ 8, often 0)
//! ```
//!
//! Version 2 adds the appearance sets of a lifelong map (one descriptor per point per extra
//! lighting condition, each set 64-byte aligned, their conditions in the header). A version 1
//! file reads as a map without appearances: its reserved bytes were zero. The header's claim
//! scale (`StaticMap::claim_scale`) took 8 of those reserved bytes later: a file written before
//! it holds 0 there, which reads as 1 (not measured), so the format version stayed 2.
//!
//! Owns: the byte layout, its checks and the mapped reader. Never: COLMAP parsing or building.

use std::path::{Path, PathBuf};

use bytemuck::{Pod, Zeroable};

use evsbox_vision::features::DescriptorKind;

use super::model::{
    model_by_id, Appearance, AppearanceSet, Camera, Image, Observation, Point, StaticMap,
    TrackElement, MAX_APPEARANCES, MAX_CAMERA_PARAMS,
};

/// First bytes of every map file.
pub const MAGIC: [u8; 8] = *b"EVSMAP\r\n";
/// Format version written; readers refuse newer ones.
pub const FORMAT_VERSION: u32 = 2;
const ALIGN: usize = 64;
const NO_POINT: i64 = -1;

/// File header.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct Header {
    magic: [u8; 8],
    format_version: u32,
    header_bytes: u32,
    descriptor_kind: u32,
    descriptor_bytes: u32,
    /// Content version.
    pub map_version: u64,
    counts: [u64; 6],
    offsets: [u64; 7],
    file_bytes: u64,
    payload_crc32: u32,
    header_crc32: u32,
    /// Version 2: the condition of each appearance set (`Appearance as u8`), in file order.
    appearance_conditions: [u8; MAX_APPEARANCES],
    /// Version 2: how many appearance sets follow the descriptors.
    appearance_sets: u32,
    appearance_pad: u32,
    /// Version 2: offset of the first set; set k starts `k * stride` after it, where stride
    /// is the descriptor bytes of all points rounded up to 64.
    appearance_offset: u64,
    /// The map's claim scale (`StaticMap::claim_scale`); 0 when not measured, as in every
    /// file written before it, which reads as 1.
    claim_scale: f64,
    reserved: [u8; 72],
}

const HEADER_BYTES: usize = std::mem::size_of::<Header>();
const _: () = assert!(HEADER_BYTES == 256);

// Section indices.
const CAMERAS: usize = 0;
const IMAGES: usize = 1;
const NAMES: usize = 2;
const OBSERVATIONS: usize = 3;
const POINTS: usize = 4;
const TRACKS: usize = 5;
const DESCRIPTORS: usize = 6;

/// A camera record.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct CameraRecord {
    /// Id.
    pub id: u32,
    /// COLMAP model id.
    pub model: u32,
    /// Width, px.
    pub width: u64,
    /// Height, px.
    pub height: u64,
    /// Parameters in use.
    pub num_params: u32,
    pad: u32,
    /// Parameters.
    pub params: [f64; MAX_CAMERA_PARAMS],
}

/// An image record.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct ImageRecord {
    /// Id.
    pub id: u32,
    /// Camera id.
    pub camera_id: u32,
    /// camera_from_world rotation, w x y z.
    pub qvec: [f64; 4],
    /// camera_from_world translation.
    pub tvec: [f64; 3],
    /// Name: offset into the names section.
    pub name_offset: u64,
    /// Name length.
    pub name_len: u64,
    /// First observation.
    pub observations_start: u64,
    /// Observation count.
    pub observations_len: u64,
}

/// An observation record.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct ObservationRecord {
    /// Column, px.
    pub x: f64,
    /// Row, px.
    pub y: f64,
    /// Point id, −1 for none.
    pub point3d_id: i64,
}

/// A point record.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct PointRecord {
    /// Id.
    pub id: u64,
    /// Position, map frame, m.
    pub xyz: [f64; 3],
    /// Mean reprojection error, px.
    pub error: f64,
    /// Colour.
    pub rgb: [u8; 3],
    pad: u8,
    /// Track length.
    pub track_len: u32,
    /// First track element.
    pub track_start: u64,
}

/// A track element record.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct TrackRecord {
    /// Image id.
    pub image_id: u32,
    /// Observation index in the image.
    pub point2d_idx: u32,
}

/// Why a map file could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum MapFileError {
    /// I/O.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Not a map file.
    #[error(
        "{0}: not an evsbox map file (bad magic); import COLMAP models with `evsbox map import`"
    )]
    NotAMap(PathBuf),
    /// A newer format.
    #[error("{path}: map format version {found} is newer than this evsbox reads ({FORMAT_VERSION}): upgrade evsbox")]
    NewerVersion {
        /// File.
        path: PathBuf,
        /// Version in the file.
        found: u32,
    },
    /// Truncated or inconsistent.
    #[error("{path}: corrupt map file ({what}); rebuild or re-import it")]
    Corrupt {
        /// File.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// The map cannot be stored.
    #[error("map cannot be written: {0}")]
    Invalid(String),
}

fn pad_to(buf: &mut Vec<u8>) {
    while !buf.len().is_multiple_of(ALIGN) {
        buf.push(0);
    }
}

/// The file bytes of `map`.
pub fn encode(map: &StaticMap) -> Result<Vec<u8>, MapFileError> {
    let (kind, desc_bytes) = match map.descriptor_kind {
        Some(k) => (k as u32, k.bytes()),
        None => (0, 0),
    };
    if map.descriptors.len() != map.points.len() * desc_bytes {
        return Err(MapFileError::Invalid(format!(
            "{} descriptor bytes for {} points of {} bytes each",
            map.descriptors.len(),
            map.points.len(),
            desc_bytes
        )));
    }
    if map.appearances.len() > MAX_APPEARANCES {
        return Err(MapFileError::Invalid(format!(
            "{} appearance sets, at most {MAX_APPEARANCES}",
            map.appearances.len()
        )));
    }
    let mut appearance_conditions = [0u8; MAX_APPEARANCES];
    for (k, set) in map.appearances.iter().enumerate() {
        if set.descriptors.len() != map.descriptors.len() {
            return Err(MapFileError::Invalid(format!(
                "the {} appearance has {} descriptor bytes, the points {}",
                set.condition.name(),
                set.descriptors.len(),
                map.descriptors.len()
            )));
        }
        if set.condition == Appearance::Day
            || map.appearances[..k]
                .iter()
                .any(|a| a.condition == set.condition)
        {
            return Err(MapFileError::Invalid(format!(
                "appearance {} given twice (the built descriptors are the day set)",
                set.condition.name()
            )));
        }
        appearance_conditions[k] = set.condition as u8;
    }
    let mut cameras = Vec::with_capacity(map.cameras.len());
    for c in &map.cameras {
        if c.params.len() != c.model.params {
            return Err(MapFileError::Invalid(format!(
                "camera {} ({}) has {} parameters, the model has {}",
                c.id,
                c.model.name,
                c.params.len(),
                c.model.params
            )));
        }
        let mut params = [0.0; MAX_CAMERA_PARAMS];
        params[..c.params.len()].copy_from_slice(&c.params);
        cameras.push(CameraRecord {
            id: c.id,
            model: c.model.id,
            width: c.width,
            height: c.height,
            num_params: c.params.len() as u32,
            pad: 0,
            params,
        });
    }
    let mut images = Vec::with_capacity(map.images.len());
    let mut names = Vec::new();
    let mut observations = Vec::new();
    for im in &map.images {
        images.push(ImageRecord {
            id: im.id,
            camera_id: im.camera_id,
            qvec: im.qvec,
            tvec: im.tvec,
            name_offset: names.len() as u64,
            name_len: im.name.len() as u64,
            observations_start: observations.len() as u64,
            observations_len: im.observations.len() as u64,
        });
        names.extend_from_slice(im.name.as_bytes());
        observations.extend(im.observations.iter().map(|o| ObservationRecord {
            x: o.x,
            y: o.y,
            point3d_id: o.point3d_id.map(|id| id as i64).unwrap_or(NO_POINT),
        }));
    }
    let mut points = Vec::with_capacity(map.points.len());
    let mut tracks = Vec::new();
    for p in &map.points {
        points.push(PointRecord {
            id: p.id,
            xyz: p.xyz,
            error: p.error,
            rgb: p.rgb,
            pad: 0,
            track_len: p.track.len() as u32,
            track_start: tracks.len() as u64,
        });
        tracks.extend(p.track.iter().map(|t| TrackRecord {
            image_id: t.image_id,
            point2d_idx: t.point2d_idx,
        }));
    }
    let mut buf = vec![0u8; HEADER_BYTES];
    let mut offsets = [0u64; 7];
    let sections: [&[u8]; 7] = [
        bytemuck::cast_slice(&cameras),
        bytemuck::cast_slice(&images),
        &names,
        bytemuck::cast_slice(&observations),
        bytemuck::cast_slice(&points),
        bytemuck::cast_slice(&tracks),
        &map.descriptors,
    ];
    for (k, section) in sections.iter().enumerate() {
        pad_to(&mut buf);
        offsets[k] = buf.len() as u64;
        buf.extend_from_slice(section);
    }
    pad_to(&mut buf);
    let appearance_offset = buf.len() as u64;
    for set in &map.appearances {
        buf.extend_from_slice(&set.descriptors);
        pad_to(&mut buf);
    }
    let mut header = Header {
        magic: MAGIC,
        format_version: FORMAT_VERSION,
        header_bytes: HEADER_BYTES as u32,
        descriptor_kind: kind,
        descriptor_bytes: desc_bytes as u32,
        map_version: map.version,
        counts: [
            cameras.len() as u64,
            images.len() as u64,
            names.len() as u64,
            observations.len() as u64,
            points.len() as u64,
            tracks.len() as u64,
        ],
        offsets,
        file_bytes: buf.len() as u64,
        payload_crc32: crc32fast::hash(&buf[HEADER_BYTES..]),
        header_crc32: 0,
        appearance_conditions,
        appearance_sets: map.appearances.len() as u32,
        appearance_pad: 0,
        appearance_offset,
        claim_scale: map.claim_scale.unwrap_or(0.0),
        reserved: [0; 72],
    };
    header.header_crc32 = crc32fast::hash(bytemuck::bytes_of(&header));
    buf[..HEADER_BYTES].copy_from_slice(bytemuck::bytes_of(&header));
    Ok(buf)
}

/// Writes `map` to `path` atomically.
pub fn write(map: &StaticMap, path: &Path) -> Result<(), MapFileError> {
    let bytes = encode(map)?;
    let io = |source| MapFileError::Io {
        path: path.to_path_buf(),
        source,
    };
    evsbox_dataset::durable::write_atomic(path, &bytes).map_err(io)
}

/// A map file mapped read-only, checked, with typed views of its sections.
pub struct MappedMap {
    path: PathBuf,
    bytes: Bytes,
    header: Header,
}

enum Bytes {
    Mapped(memmap2::Mmap),
    Owned(Vec<u8>),
}

impl std::ops::Deref for Bytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            Bytes::Mapped(m) => m,
            Bytes::Owned(v) => v,
        }
    }
}

fn section<T: Pod>(bytes: &[u8], offset: u64, count: u64) -> Option<&[T]> {
    let start = usize::try_from(offset).ok()?;
    let len = usize::try_from(count)
        .ok()?
        .checked_mul(std::mem::size_of::<T>())?;
    let slice = bytes.get(start..start.checked_add(len)?)?;
    bytemuck::try_cast_slice(slice).ok()
}

impl MappedMap {
    /// Maps `path` and checks its header, section bounds and (with `verify`) the payload CRC.
    pub fn open(path: &Path, verify: bool) -> Result<Self, MapFileError> {
        let file = std::fs::File::open(path).map_err(|source| MapFileError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        // SAFETY: the file is mapped read-only; map files are replaced by rename, never
        // written in place, so the mapped pages do not change under the reader.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|source| MapFileError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::check(path, Bytes::Mapped(mmap), verify)
    }

    /// Checks map bytes already in memory (`parsed` load, tests).
    pub fn from_bytes(path: &Path, bytes: Vec<u8>, verify: bool) -> Result<Self, MapFileError> {
        Self::check(path, Bytes::Owned(bytes), verify)
    }

    fn check(path: &Path, bytes: Bytes, verify: bool) -> Result<Self, MapFileError> {
        let corrupt = |what: String| MapFileError::Corrupt {
            path: path.to_path_buf(),
            what,
        };
        if bytes.len() < 8 || bytes[..8] != MAGIC {
            return Err(MapFileError::NotAMap(path.to_path_buf()));
        }
        if bytes.len() < HEADER_BYTES {
            return Err(corrupt(format!(
                "{} bytes, shorter than the header",
                bytes.len()
            )));
        }
        let mut header: Header = bytemuck::pod_read_unaligned(&bytes[..HEADER_BYTES]);
        if header.format_version > FORMAT_VERSION {
            return Err(MapFileError::NewerVersion {
                path: path.to_path_buf(),
                found: header.format_version,
            });
        }
        let stored = header.header_crc32;
        header.header_crc32 = 0;
        if crc32fast::hash(bytemuck::bytes_of(&header)) != stored {
            return Err(corrupt("header checksum mismatch".into()));
        }
        header.header_crc32 = stored;
        if header.file_bytes != bytes.len() as u64 {
            return Err(corrupt(format!(
                "{} bytes, the header says {} (truncated?)",
                bytes.len(),
                header.file_bytes
            )));
        }
        if verify && crc32fast::hash(&bytes[HEADER_BYTES..]) != header.payload_crc32 {
            return Err(corrupt("payload checksum mismatch".into()));
        }
        let kind = match header.descriptor_kind {
            0 => None,
            k => Some(
                DescriptorKind::from_u32(k)
                    .ok_or_else(|| corrupt(format!("unknown descriptor kind {k}")))?,
            ),
        };
        if kind.map(|k| k.bytes() as u32).unwrap_or(0) != header.descriptor_bytes {
            return Err(corrupt("descriptor size does not match its kind".into()));
        }
        let map = Self {
            path: path.to_path_buf(),
            bytes,
            header,
        };
        // Every section must lie inside the file and be aligned for its records.
        let c = header.counts;
        let ok = map.try_cameras().is_some()
            && map.try_images().is_some()
            && section::<u8>(&map.bytes, header.offsets[NAMES], c[NAMES]).is_some()
            && section::<ObservationRecord>(
                &map.bytes,
                header.offsets[OBSERVATIONS],
                c[OBSERVATIONS],
            )
            .is_some()
            && map.try_points().is_some()
            && section::<TrackRecord>(&map.bytes, header.offsets[TRACKS], c[TRACKS]).is_some()
            && section::<u8>(
                &map.bytes,
                header.offsets[DESCRIPTORS],
                c[POINTS].saturating_mul(header.descriptor_bytes as u64),
            )
            .is_some();
        if !ok {
            return Err(corrupt("a section lies outside the file".into()));
        }
        let sets = header.appearance_sets as usize;
        if sets > MAX_APPEARANCES {
            return Err(corrupt(format!("{sets} appearance sets")));
        }
        for k in 0..sets {
            match Appearance::from_u8(header.appearance_conditions[k]) {
                Some(Appearance::Day) | None => {
                    return Err(corrupt(format!(
                        "appearance set {k} has condition {}",
                        header.appearance_conditions[k]
                    )))
                }
                Some(_) => {}
            }
            if map.appearance_bytes(k).is_none() {
                return Err(corrupt("an appearance set lies outside the file".into()));
            }
        }
        Ok(map)
    }

    fn descriptor_set_bytes(&self) -> u64 {
        self.header.counts[POINTS].saturating_mul(self.header.descriptor_bytes as u64)
    }

    fn appearance_bytes(&self, k: usize) -> Option<&[u8]> {
        let len = self.descriptor_set_bytes();
        let stride = len.div_ceil(ALIGN as u64).saturating_mul(ALIGN as u64);
        let offset = self
            .header
            .appearance_offset
            .checked_add(stride.checked_mul(k as u64)?)?;
        section(&self.bytes, offset, len)
    }

    /// The appearance sets: each condition with every point's descriptor under it
    /// (`points().len() * kind.bytes()` bytes, point i at i), in file order.
    pub fn appearances(&self) -> Vec<(Appearance, &[u8])> {
        (0..self.header.appearance_sets as usize)
            .filter_map(|k| {
                let condition = Appearance::from_u8(self.header.appearance_conditions[k])?;
                Some((condition, self.appearance_bytes(k)?))
            })
            .collect()
    }

    fn try_cameras(&self) -> Option<&[CameraRecord]> {
        section(
            &self.bytes,
            self.header.offsets[CAMERAS],
            self.header.counts[CAMERAS],
        )
    }

    fn try_images(&self) -> Option<&[ImageRecord]> {
        section(
            &self.bytes,
            self.header.offsets[IMAGES],
            self.header.counts[IMAGES],
        )
    }

    fn try_points(&self) -> Option<&[PointRecord]> {
        section(
            &self.bytes,
            self.header.offsets[POINTS],
            self.header.counts[POINTS],
        )
    }

    /// Path it was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Content version.
    pub fn version(&self) -> u64 {
        self.header.map_version
    }

    /// File size, bytes.
    pub fn file_bytes(&self) -> u64 {
        self.header.file_bytes
    }

    /// How much the solver's claimed accuracy is widened on this map (1: not measured).
    pub fn claim_scale(&self) -> f64 {
        self.measured_claim_scale().unwrap_or(1.0)
    }

    /// The claim scale when the map was checked (`claims.rs`); None for a map written before
    /// the check existed, or one too small to check.
    pub fn measured_claim_scale(&self) -> Option<f64> {
        let s = self.header.claim_scale;
        (s.is_finite() && s >= 1.0).then_some(s)
    }

    /// Descriptor kind.
    pub fn descriptor_kind(&self) -> Option<DescriptorKind> {
        DescriptorKind::from_u32(self.header.descriptor_kind)
    }

    /// Cameras (bounds checked at open).
    pub fn cameras(&self) -> &[CameraRecord] {
        self.try_cameras().unwrap_or(&[])
    }

    /// Images.
    pub fn images(&self) -> &[ImageRecord] {
        self.try_images().unwrap_or(&[])
    }

    /// Points.
    pub fn points(&self) -> &[PointRecord] {
        self.try_points().unwrap_or(&[])
    }

    /// All observations.
    pub fn observations(&self) -> &[ObservationRecord] {
        section(
            &self.bytes,
            self.header.offsets[OBSERVATIONS],
            self.header.counts[OBSERVATIONS],
        )
        .unwrap_or(&[])
    }

    /// All track elements.
    pub fn tracks(&self) -> &[TrackRecord] {
        section(
            &self.bytes,
            self.header.offsets[TRACKS],
            self.header.counts[TRACKS],
        )
        .unwrap_or(&[])
    }

    /// Descriptor of point `i` (empty when the map has none).
    pub fn descriptor(&self, i: usize) -> &[u8] {
        let n = self.header.descriptor_bytes as usize;
        let all: &[u8] = section(
            &self.bytes,
            self.header.offsets[DESCRIPTORS],
            self.header.counts[POINTS] * n as u64,
        )
        .unwrap_or(&[]);
        all.get(i * n..(i + 1) * n).unwrap_or(&[])
    }

    /// Name of `image`.
    pub fn image_name(&self, image: &ImageRecord) -> Result<String, MapFileError> {
        let names: &[u8] = section(
            &self.bytes,
            self.header.offsets[NAMES],
            self.header.counts[NAMES],
        )
        .unwrap_or(&[]);
        let start = image.name_offset as usize;
        let bytes = names
            .get(start..start.saturating_add(image.name_len as usize))
            .ok_or_else(|| self.corrupt("image name outside the names section"))?;
        String::from_utf8(bytes.to_vec()).map_err(|_| self.corrupt("image name is not UTF-8"))
    }

    fn corrupt(&self, what: &str) -> MapFileError {
        MapFileError::Corrupt {
            path: self.path.clone(),
            what: what.into(),
        }
    }

    /// The owned model (for export and editing).
    pub fn to_model(&self) -> Result<StaticMap, MapFileError> {
        let mut cameras = Vec::new();
        for c in self.cameras() {
            let model = model_by_id(c.model).ok_or_else(|| self.corrupt("unknown camera model"))?;
            if c.num_params as usize != model.params {
                return Err(self.corrupt("camera parameter count"));
            }
            cameras.push(Camera {
                id: c.id,
                model,
                width: c.width,
                height: c.height,
                params: c.params[..model.params].to_vec(),
            });
        }
        let all_obs = self.observations();
        let mut images = Vec::new();
        for im in self.images() {
            let start = im.observations_start as usize;
            let obs = all_obs
                .get(start..start.saturating_add(im.observations_len as usize))
                .ok_or_else(|| self.corrupt("observations outside their section"))?;
            images.push(Image {
                id: im.id,
                qvec: im.qvec,
                tvec: im.tvec,
                camera_id: im.camera_id,
                name: self.image_name(im)?,
                observations: obs
                    .iter()
                    .map(|o| Observation {
                        x: o.x,
                        y: o.y,
                        point3d_id: (o.point3d_id >= 0).then_some(o.point3d_id as u64),
                    })
                    .collect(),
            });
        }
        let all_tracks = self.tracks();
        let mut points = Vec::new();
        let mut descriptors = Vec::new();
        for (i, p) in self.points().iter().enumerate() {
            let start = p.track_start as usize;
            let track = all_tracks
                .get(start..start.saturating_add(p.track_len as usize))
                .ok_or_else(|| self.corrupt("track outside its section"))?;
            points.push(Point {
                id: p.id,
                xyz: p.xyz,
                rgb: p.rgb,
                error: p.error,
                track: track
                    .iter()
                    .map(|t| TrackElement {
                        image_id: t.image_id,
                        point2d_idx: t.point2d_idx,
                    })
                    .collect(),
            });
            descriptors.extend_from_slice(self.descriptor(i));
        }
        Ok(StaticMap {
            version: self.version(),
            cameras,
            images,
            points,
            descriptor_kind: self.descriptor_kind(),
            descriptors,
            claim_scale: self.measured_claim_scale(),
            appearances: self
                .appearances()
                .into_iter()
                .map(|(condition, bytes)| AppearanceSet {
                    condition,
                    descriptors: bytes.to_vec(),
                })
                .collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::model_by_name;

    pub(crate) fn sample() -> StaticMap {
        StaticMap {
            version: 7,
            cameras: vec![Camera {
                id: 3,
                model: model_by_name("OPENCV").unwrap(),
                width: 640,
                height: 480,
                params: vec![500.0, 501.0, 320.0, 240.0, -0.1, 0.01, 0.001, -0.002],
            }],
            images: vec![Image {
                id: 9,
                qvec: [1.0, 0.0, 0.0, 0.0],
                tvec: [0.1, 0.2, 0.3],
                camera_id: 3,
                name: "a/b.png".into(),
                observations: vec![
                    Observation {
                        x: 1.5,
                        y: 2.5,
                        point3d_id: Some(4),
                    },
                    Observation {
                        x: 3.0,
                        y: 4.0,
                        point3d_id: None,
                    },
                ],
            }],
            points: vec![Point {
                id: 4,
                xyz: [1.0, 2.0, 3.0],
                rgb: [10, 20, 30],
                error: 0.5,
                track: vec![TrackElement {
                    image_id: 9,
                    point2d_idx: 0,
                }],
            }],
            descriptor_kind: Some(DescriptorKind::Orb),
            descriptors: (0..32).collect(),
            appearances: Vec::new(),
            // Not 1, so that the round trip shows the header keeps it.
            claim_scale: Some(1.75),
        }
    }

    #[test]
    fn appearance_sets_round_trip_and_version_1_files_read_without_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.evsmap");
        let mut map = sample();
        map.appearances.push(AppearanceSet {
            condition: Appearance::Night,
            descriptors: (100..132).collect(),
        });
        write(&map, &path).unwrap();
        let mapped = MappedMap::open(&path, true).unwrap();
        let sets = mapped.appearances();
        assert_eq!(sets.len(), 1);
        assert_eq!(sets[0].0, Appearance::Night);
        assert_eq!(sets[0].1, &(100..132).collect::<Vec<u8>>()[..]);
        let model = mapped.to_model().unwrap();
        assert_eq!(model, map);
        assert_eq!(model.descriptor_under(Appearance::Night, 0)[0], 100);
        assert_eq!(model.descriptor_under(Appearance::Day, 0)[0], 0);
        // A version 1 file: the same bytes without appearances, the old version number.
        let mut old = encode(&sample()).unwrap();
        old[8..12].copy_from_slice(&1u32.to_le_bytes());
        let mut header: Header = bytemuck::pod_read_unaligned(&old[..HEADER_BYTES]);
        header.header_crc32 = 0;
        header.header_crc32 = crc32fast::hash(bytemuck::bytes_of(&header));
        old[..HEADER_BYTES].copy_from_slice(bytemuck::bytes_of(&header));
        let v1 = MappedMap::from_bytes(&path, old, true).unwrap();
        assert!(v1.appearances().is_empty());
        assert_eq!(v1.to_model().unwrap(), sample());
        // A day set, or one of the wrong size, is refused on write.
        let mut bad = sample();
        bad.appearances.push(AppearanceSet {
            condition: Appearance::Day,
            descriptors: (0..32).collect(),
        });
        assert!(encode(&bad).is_err());
        bad.appearances[0] = AppearanceSet {
            condition: Appearance::Night,
            descriptors: vec![0; 31],
        };
        assert!(encode(&bad).is_err());
    }

    #[test]
    fn file_round_trips_through_the_mapped_reader() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.evsmap");
        let map = sample();
        write(&map, &path).unwrap();
        let mapped = MappedMap::open(&path, true).unwrap();
        assert_eq!(mapped.points().len(), 1);
        assert_eq!(mapped.descriptor(0), &(0..32).collect::<Vec<u8>>()[..]);
        assert_eq!(mapped.to_model().unwrap(), map);
        // No temporary file left beside it.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn corruption_is_detected_and_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.evsmap");
        let bytes = encode(&sample()).unwrap();
        let mut flipped = bytes.clone();
        let last = flipped.len() - 70;
        flipped[last] ^= 1;
        let e = MappedMap::from_bytes(&path, flipped, true).err().unwrap();
        assert!(e.to_string().contains("payload checksum"), "{e}");
        let e = MappedMap::from_bytes(&path, bytes[..bytes.len() - 64].to_vec(), true)
            .err()
            .unwrap();
        assert!(e.to_string().contains("truncated"), "{e}");
        let e = MappedMap::from_bytes(&path, b"# COLMAP cameras.txt".to_vec(), true)
            .err()
            .unwrap();
        assert!(matches!(e, MapFileError::NotAMap(_)));
        let mut newer = bytes.clone();
        newer[8] = 9;
        let e = MappedMap::from_bytes(&path, newer, true).err().unwrap();
        assert!(e.to_string().contains("newer"), "{e}");
        let mut header = bytes;
        header[40] ^= 0xFF; // a count
        let e = MappedMap::from_bytes(&path, header, true).err().unwrap();
        assert!(e.to_string().contains("header checksum"), "{e}");
    }
}
