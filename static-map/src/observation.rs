//! The observation file (`.evsobs`, format version 1): what one localized query or one box
//! frame gives the lifelong refresh — the camera, its pose, its keypoints and descriptors,
//! who sent it and under which lighting — and never the image.
//!
//! ```text
//! "EVSOBS\r\n" | format version u32 | JSON length u32 | JSON (ObservationHeader)
//!             | keypoints (f32 x, f32 y) × n | descriptors (n × kind bytes) | CRC-32 u32
//! ```
//!
//! The CRC covers everything before it. Files are written atomically; a reader refuses a
//! newer version, a wrong checksum or sizes that disagree, naming the file.
//!
//! Owns: the byte layout and its checks. Never: deciding what to keep (the optimizer) or
//! what to do with it (refresh.rs).

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point2, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{DescriptorKind, Descriptors};

use crate::model::Appearance;
use crate::refresh::MapObservation;

/// First bytes of every observation file.
pub const MAGIC: [u8; 8] = *b"EVSOBS\r\n";
/// Format version written; readers refuse newer ones.
pub const FORMAT_VERSION: u32 = 1;
/// The most keypoints one observation holds (the optimizer's extractors give at most 4096).
pub const MAX_KEYPOINTS: usize = 16_384;

/// The JSON part of the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationHeader {
    /// Device id, or `box`.
    pub contributor: String,
    /// `day` or `night`.
    pub condition: String,
    /// When it was taken, seconds since the Unix epoch (retention counts from it).
    pub taken_unix_s: u64,
    /// The static map version it was localized against.
    pub map_version: u64,
    /// Its camera.
    pub camera: PinholeCamera,
    /// World-from-camera translation, m.
    pub translation: [f64; 3],
    /// World-from-camera rotation, w x y z.
    pub rotation_wxyz: [f64; 4],
    /// Claimed position accuracy of the pose, m (0 for the box's calibrated pose).
    pub sigma_position_m: f64,
    /// Static inliers of the localization.
    pub inliers: usize,
    /// Keypoints (and descriptors) that follow.
    pub keypoints: usize,
    /// `orb` or `xfeat`.
    pub descriptor_kind: String,
}

/// Why an observation file could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum ObservationFileError {
    /// I/O.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Not an observation file, or damaged.
    #[error("{path}: {what}")]
    Invalid {
        /// File.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
}

/// One stored observation: its header and what refresh reads.
#[derive(Debug, Clone)]
pub struct StoredObservation {
    /// The JSON part.
    pub header: ObservationHeader,
    /// The observation.
    pub observation: MapObservation,
}

/// The bytes of `observation` with its bookkeeping.
pub fn encode(
    observation: &MapObservation,
    map_version: u64,
    sigma_position_m: f64,
    inliers: usize,
) -> Vec<u8> {
    let q = observation.world_from_camera.rotation.quaternion();
    let t = observation.world_from_camera.translation.vector;
    let header = ObservationHeader {
        contributor: observation.contributor.clone(),
        condition: observation.condition.name().into(),
        taken_unix_s: observation.taken_unix_s,
        map_version,
        camera: observation.camera,
        translation: [t.x, t.y, t.z],
        rotation_wxyz: [q.w, q.i, q.j, q.k],
        sigma_position_m,
        inliers,
        keypoints: observation.keypoints.len(),
        descriptor_kind: observation.descriptors.kind.name().into(),
    };
    let json = serde_json::to_vec(&header).unwrap_or_default();
    let mut bytes = Vec::with_capacity(
        16 + json.len() + observation.keypoints.len() * 8 + observation.descriptors.data.len(),
    );
    bytes.extend_from_slice(&MAGIC);
    bytes.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    bytes.extend_from_slice(&(json.len() as u32).to_le_bytes());
    bytes.extend_from_slice(&json);
    for k in &observation.keypoints {
        bytes.extend_from_slice(&(k.x as f32).to_le_bytes());
        bytes.extend_from_slice(&(k.y as f32).to_le_bytes());
    }
    bytes.extend_from_slice(&observation.descriptors.data);
    let crc = crc32fast::hash(&bytes);
    bytes.extend_from_slice(&crc.to_le_bytes());
    bytes
}

/// Writes an observation file atomically.
pub fn write(path: &Path, bytes: &[u8]) -> Result<(), ObservationFileError> {
    evsbox_dataset::durable::write_atomic(path, bytes).map_err(|source| ObservationFileError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads and checks the observation at `path`.
pub fn read(path: &Path) -> Result<StoredObservation, ObservationFileError> {
    let bytes = std::fs::read(path).map_err(|source| ObservationFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode(path, &bytes)
}

/// Checks and parses observation bytes (`path` only names them in errors).
pub fn decode(path: &Path, bytes: &[u8]) -> Result<StoredObservation, ObservationFileError> {
    let invalid = |what: String| ObservationFileError::Invalid {
        path: path.to_path_buf(),
        what,
    };
    if bytes.len() < 20 || bytes[..8] != MAGIC {
        return Err(invalid("not an evsbox observation file (bad magic)".into()));
    }
    let u32_at =
        |at: usize| u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]);
    let version = u32_at(8);
    if version > FORMAT_VERSION {
        return Err(invalid(format!(
            "observation format version {version} is newer than this evsbox reads ({FORMAT_VERSION}): upgrade evsbox"
        )));
    }
    let (body, crc) = bytes.split_at(bytes.len() - 4);
    if crc32fast::hash(body) != u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]) {
        return Err(invalid("checksum mismatch (truncated or damaged)".into()));
    }
    let json_len = u32_at(12) as usize;
    let json = body
        .get(16..16 + json_len)
        .ok_or_else(|| invalid("header outside the file".into()))?;
    let header: ObservationHeader =
        serde_json::from_slice(json).map_err(|e| invalid(format!("header: {e}")))?;
    let kind = [
        DescriptorKind::Orb,
        DescriptorKind::XFeat,
        DescriptorKind::Sift,
    ]
    .into_iter()
    .find(|k| k.name() == header.descriptor_kind)
    .ok_or_else(|| invalid(format!("descriptor kind `{}`", header.descriptor_kind)))?;
    let condition = Appearance::parse(&header.condition)
        .ok_or_else(|| invalid(format!("condition `{}` (day or night)", header.condition)))?;
    let n = header.keypoints;
    if n > MAX_KEYPOINTS {
        return Err(invalid(format!("{n} keypoints, at most {MAX_KEYPOINTS}")));
    }
    let rest = &body[16 + json_len..];
    if rest.len() != n * 8 + n * kind.bytes() {
        return Err(invalid(format!(
            "{} bytes of keypoints and descriptors for {n} {} keypoints",
            rest.len(),
            kind.name()
        )));
    }
    let f32_at =
        |at: usize| f32::from_le_bytes([rest[at], rest[at + 1], rest[at + 2], rest[at + 3]]);
    let keypoints: Vec<Point2<f64>> = (0..n)
        .map(|k| Point2::new(f32_at(k * 8) as f64, f32_at(k * 8 + 4) as f64))
        .collect();
    let [w, x, y, z] = header.rotation_wxyz;
    let world_from_camera = Isometry3::from_parts(
        Translation3::from(header.translation),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    );
    if !keypoints.iter().all(|k| k.x.is_finite() && k.y.is_finite())
        || !world_from_camera
            .translation
            .vector
            .iter()
            .all(|v| v.is_finite())
        || !world_from_camera
            .rotation
            .coords
            .iter()
            .all(|v| v.is_finite())
    {
        return Err(invalid("a keypoint or the pose is not finite".into()));
    }
    Ok(StoredObservation {
        observation: MapObservation {
            contributor: header.contributor.clone(),
            condition,
            camera: header.camera,
            world_from_camera,
            keypoints,
            descriptors: Descriptors {
                kind,
                data: rest[n * 8..].to_vec(),
            },
            taken_unix_s: header.taken_unix_s,
        },
        header,
    })
}

/// The header of the observation at `path`, read without the rest of the file (to choose
/// which to read whole); the checksum is checked when the file is read.
pub fn read_header(path: &Path) -> Result<ObservationHeader, ObservationFileError> {
    use std::io::Read;
    let invalid = |what: String| ObservationFileError::Invalid {
        path: path.to_path_buf(),
        what,
    };
    let io = |source| ObservationFileError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut head = [0u8; 16];
    file.read_exact(&mut head)
        .map_err(|_| invalid("shorter than its header".into()))?;
    if head[..8] != MAGIC {
        return Err(invalid("not an evsbox observation file (bad magic)".into()));
    }
    let len = u32::from_le_bytes([head[12], head[13], head[14], head[15]]) as usize;
    if len > 1 << 16 {
        return Err(invalid(format!("a {len}-byte header")));
    }
    let mut json = vec![0u8; len];
    file.read_exact(&mut json)
        .map_err(|_| invalid("header outside the file".into()))?;
    serde_json::from_slice(&json).map_err(|e| invalid(format!("header: {e}")))
}

/// The files of a directory with their headers, and the files whose header could not be read.
pub type DirectoryList = (Vec<(PathBuf, ObservationHeader)>, Vec<ObservationFileError>);

/// The `.evsobs` files under `dir` with their headers, sorted by name, and the files whose
/// header could not be read.
pub fn list_dir(dir: &Path) -> Result<DirectoryList, ObservationFileError> {
    let io = |source| ObservationFileError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut paths = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).map_err(io)? {
            let path = entry.map_err(io)?.path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "evsobs") {
                paths.push(path);
            }
        }
    }
    paths.sort();
    let (mut good, mut bad) = (Vec::new(), Vec::new());
    for path in paths {
        match read_header(&path) {
            Ok(h) => good.push((path, h)),
            Err(e) => bad.push(e),
        }
    }
    Ok((good, bad))
}

/// Why a kept observation could not be stored.
#[derive(Debug, thiserror::Error)]
#[error("observation store {dir}: {source}")]
pub struct StoreError {
    /// The device's directory.
    pub dir: std::path::PathBuf,
    /// Cause.
    pub source: std::io::Error,
}

/// Writes `observation` under `dir/<device>/` (atomically, named by time and query so that
/// names sort oldest first) and keeps at most `per_device` there, deleting the oldest.
/// Returns the file and how many old ones went.
#[allow(clippy::too_many_arguments)] // one observation and its bookkeeping
pub fn store(
    dir: &std::path::Path,
    observation: &MapObservation,
    taken_unix_ms: u64,
    query_id: u64,
    map_version: u64,
    sigma_m: f64,
    inliers: usize,
    per_device: usize,
) -> Result<(std::path::PathBuf, usize), StoreError> {
    let device_dir = dir.join(crate::refresh::file_safe(&observation.contributor));
    let fail = |source| StoreError {
        dir: device_dir.clone(),
        source,
    };
    std::fs::create_dir_all(&device_dir).map_err(fail)?;
    let path = device_dir.join(format!("{taken_unix_ms:016}-{query_id:010}.evsobs"));
    let bytes = encode(observation, map_version, sigma_m, inliers);
    evsbox_dataset::durable::write_atomic(&path, &bytes).map_err(fail)?;
    let mut held: Vec<std::path::PathBuf> = std::fs::read_dir(&device_dir)
        .map_err(fail)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "evsobs"))
        .collect();
    held.sort();
    let over = held.len().saturating_sub(per_device.max(1));
    for old in &held[..over] {
        let _ = std::fs::remove_file(old);
    }
    Ok((path, over))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> MapObservation {
        let mut descriptors = Descriptors::empty(DescriptorKind::Orb);
        descriptors.push(&[7; 32]);
        descriptors.push(&[9; 32]);
        MapObservation {
            contributor: "phone-1".into(),
            condition: Appearance::Night,
            camera: PinholeCamera::ideal(640, 480, 500.0, 500.0, 320.0, 240.0),
            world_from_camera: Isometry3::from_parts(
                Translation3::new(1.0, 2.0, 3.0),
                UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
            ),
            keypoints: vec![Point2::new(10.5, 20.25), Point2::new(300.0, 400.0)],
            descriptors,
            taken_unix_s: 1_700_000_000,
        }
    }

    #[test]
    fn observations_round_trip_and_damage_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a").join("q1.evsobs");
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let bytes = encode(&sample(), 4, 0.02, 80);
        write(&path, &bytes).unwrap();
        let back = read(&path).unwrap();
        assert_eq!(back.header.map_version, 4);
        assert_eq!(back.header.inliers, 80);
        assert_eq!(back.observation.taken_unix_s, 1_700_000_000);
        let o = back.observation;
        assert_eq!(o.keypoints, sample().keypoints);
        assert_eq!(o.descriptors, sample().descriptors);
        assert_eq!(o.condition, Appearance::Night);
        assert!(
            (o.world_from_camera
                .rotation
                .angle_to(&sample().world_from_camera.rotation))
                < 1e-12
        );
        // A flipped byte, a cut file and a newer version are refused by name.
        let mut flipped = bytes.clone();
        flipped[30] ^= 1;
        let e = decode(&path, &flipped).unwrap_err().to_string();
        assert!(e.contains("q1.evsobs") && e.contains("checksum"), "{e}");
        let e = decode(&path, &bytes[..bytes.len() - 9])
            .unwrap_err()
            .to_string();
        assert!(e.contains("checksum"), "{e}");
        let mut newer = bytes.clone();
        newer[8] = 2;
        let crc = crc32fast::hash(&newer[..newer.len() - 4]);
        let at = newer.len() - 4;
        newer[at..].copy_from_slice(&crc.to_le_bytes());
        assert!(decode(&path, &newer)
            .unwrap_err()
            .to_string()
            .contains("newer"));
        // A damaged file in a directory is reported and the others are read.
        std::fs::write(dir.path().join("bad.evsobs"), b"EVSOBS\r\n....").unwrap();
        let (good, bad) = list_dir(dir.path()).unwrap();
        assert_eq!((good.len(), bad.len()), (1, 1));
    }
}
