//! The bridge's encoding on the wire between boxes: what one box's bridge puts in a Zenoh
//! sample and another's takes out. Little-endian, field by field (never a memory image of a
//! `#[repr(C)]` struct, whose padding and layout are this build's business), versioned, with
//! a CRC-32 over everything before it.
//!
//! ```text
//! "EVZB"  wire version u16  kind u8  reserved u8  schema version u32  name len u8  name
//! kind 1, features:  frame_id u64  t_us u64  event_to_wall_us i64  descriptor kind u32
//!                    count u32, then per feature: track_id u64  position 3×f64
//!                    covariance 6×f32  pixel 2×f32  descriptor kind u32  len u16  bytes
//! kind 2, heartbeat: sent_wall_us u64  event_to_wall_us i64 (i64::MIN = not known)
//!                    interval_ms u32  features_out u64
//! CRC-32 (IEEE) u32 of all the bytes before it
//! ```
//!
//! Owns: encode and decode, and every check a received sample must pass. Never: sockets,
//! sessions or shared memory.

use evsbox_schemas::prelude::{
    DynamicFeature, MAX_DESCRIPTOR_BYTES, MAX_DYNAMIC_FEATURES_PER_FRAME, SCHEMA_VERSION,
};

/// First bytes of every sample.
pub const MAGIC: &[u8; 4] = b"EVZB";
/// Version of this encoding. A receiver refuses any other, by number.
pub const WIRE_VERSION: u16 = 1;
/// Longest box or venue name.
pub const MAX_NAME: usize = evsbox_schemas::bridge_to_mapserver::MAX_BOX_NAME;

const KIND_FEATURES: u8 = 1;
const KIND_HEARTBEAT: u8 = 2;
/// Bytes of one feature before its descriptor.
const FEATURE_FIXED: usize = 8 + 24 + 24 + 8 + 4 + 2;

/// What a frame of dynamic features says besides the features.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHead {
    /// The box's frame id.
    pub frame_id: u64,
    /// Observation time on the source box's event clock, µs.
    pub t_us: u64,
    /// The source's wall clock minus its event clock, µs (its best estimate).
    pub event_to_wall_us: i64,
    /// Descriptor family of the frame.
    pub descriptor_kind: u32,
}

/// One box's frame of dynamic features, as its depth stage published them.
#[derive(Debug, Clone)]
pub struct FeaturesFrame {
    /// Frame id, time and clock.
    pub head: FrameHead,
    /// The features.
    pub features: Vec<DynamicFeature>,
}

/// A bridge's periodic "I am here".
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Heartbeat {
    /// When it was sent, on the source's wall clock, µs since the Unix epoch.
    pub sent_wall_us: u64,
    /// The source's wall clock minus its event clock, µs, when it has seen its own features.
    pub event_to_wall_us: Option<i64>,
    /// Its heartbeat interval, ms (a receiver calls it silent after three).
    pub interval_ms: u32,
    /// Frames of features it has published since it started.
    pub features_out: u64,
}

/// What a sample carries.
#[derive(Debug, Clone)]
pub enum Payload {
    /// Dynamic features.
    Features(FeaturesFrame),
    /// A heartbeat.
    Heartbeat(Heartbeat),
}

/// A decoded sample: who sent it and what.
#[derive(Debug, Clone)]
pub struct Message {
    /// The source box's name.
    pub source_box: String,
    /// The payload.
    pub payload: Payload,
}

/// Why a received sample was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// Shorter than its fields say.
    #[error("sample of {len} bytes ends before its {field}")]
    Truncated {
        /// Bytes received.
        len: usize,
        /// The field it ended in.
        field: &'static str,
    },
    /// Not an evsbox bridge sample.
    #[error("not an evsbox bridge sample (magic {0:02x?})")]
    Magic([u8; 4]),
    /// Another version of this encoding.
    #[error("wire version {found}, this build reads {expected}: update the older box")]
    WireVersion {
        /// In the sample.
        found: u16,
        /// Of this build.
        expected: u16,
    },
    /// The shared-memory types it mirrors are of another schema version.
    #[error("schema version {found}, this build has {expected}: update the older box")]
    SchemaVersion {
        /// In the sample.
        found: u32,
        /// Of this build.
        expected: u32,
    },
    /// The CRC does not match: damaged in transit or not ours.
    #[error("checksum mismatch (sample {found:08x}, computed {computed:08x})")]
    Checksum {
        /// In the sample.
        found: u32,
        /// Over its bytes.
        computed: u32,
    },
    /// An unknown kind of sample.
    #[error("unknown sample kind {0}")]
    Kind(u8),
    /// A name that is not a Zenoh key chunk of at most [`MAX_NAME`] bytes.
    #[error("box name {0:?} is not 1–32 of [A-Za-z0-9_-]")]
    Name(String),
    /// More features than a frame may hold.
    #[error("{count} features in one frame, at most {max}")]
    TooMany {
        /// In the sample.
        count: u32,
        /// Allowed.
        max: usize,
    },
    /// A descriptor longer than the schema holds.
    #[error("feature {index}: descriptor of {len} bytes, at most {max}")]
    Descriptor {
        /// Feature index.
        index: usize,
        /// Its length.
        len: usize,
        /// Allowed.
        max: usize,
    },
    /// A position or covariance that is not a finite number.
    #[error("feature {index}: {field} is not finite")]
    NotFinite {
        /// Feature index.
        index: usize,
        /// Which field.
        field: &'static str,
    },
    /// Bytes left after the last field.
    #[error("{0} bytes after the last field")]
    Trailing(usize),
}

/// Whether `name` may be a box or venue name (the schema's rule).
pub use evsbox_schemas::bridge_to_mapserver::valid_box_name as valid_name;

fn start(kind: u8, source_box: &str, capacity: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(capacity);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&WIRE_VERSION.to_le_bytes());
    out.push(kind);
    out.push(0);
    out.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    let name = &source_box.as_bytes()[..source_box.len().min(MAX_NAME)];
    out.push(name.len() as u8);
    out.extend_from_slice(name);
    out
}

fn finish(mut out: Vec<u8>) -> Vec<u8> {
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

/// Encodes a frame of features. Only the used bytes of each descriptor travel.
pub fn encode_features(source_box: &str, head: &FrameHead, features: &[DynamicFeature]) -> Vec<u8> {
    let descriptors: usize = features
        .iter()
        .map(|f| (f.descriptor_len as usize).min(MAX_DESCRIPTOR_BYTES))
        .sum();
    let mut out = start(
        KIND_FEATURES,
        source_box,
        64 + features.len() * FEATURE_FIXED + descriptors,
    );
    out.extend_from_slice(&head.frame_id.to_le_bytes());
    out.extend_from_slice(&head.t_us.to_le_bytes());
    out.extend_from_slice(&head.event_to_wall_us.to_le_bytes());
    out.extend_from_slice(&head.descriptor_kind.to_le_bytes());
    out.extend_from_slice(&(features.len() as u32).to_le_bytes());
    for f in features {
        out.extend_from_slice(&f.track_id.to_le_bytes());
        for v in f.position {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in f.covariance {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in f.pixel {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&f.descriptor_kind.to_le_bytes());
        let len = (f.descriptor_len as usize).min(MAX_DESCRIPTOR_BYTES);
        out.extend_from_slice(&(len as u16).to_le_bytes());
        out.extend_from_slice(&f.descriptor[..len]);
    }
    finish(out)
}

/// Encodes a heartbeat.
pub fn encode_heartbeat(source_box: &str, heartbeat: &Heartbeat) -> Vec<u8> {
    let mut out = start(KIND_HEARTBEAT, source_box, 64);
    out.extend_from_slice(&heartbeat.sent_wall_us.to_le_bytes());
    out.extend_from_slice(&heartbeat.event_to_wall_us.unwrap_or(i64::MIN).to_le_bytes());
    out.extend_from_slice(&heartbeat.interval_ms.to_le_bytes());
    out.extend_from_slice(&heartbeat.features_out.to_le_bytes());
    finish(out)
}

/// A cursor over a sample's bytes that names the field it ran out in.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
    len: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], WireError> {
        if self.bytes.len() - self.at < n {
            return Err(WireError::Truncated {
                len: self.len,
                field,
            });
        }
        let out = &self.bytes[self.at..self.at + n];
        self.at += n;
        Ok(out)
    }
    fn array<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], WireError> {
        Ok(self.take(N, field)?.try_into().expect("N bytes"))
    }
    fn u8(&mut self, field: &'static str) -> Result<u8, WireError> {
        Ok(self.take(1, field)?[0])
    }
    fn u16(&mut self, field: &'static str) -> Result<u16, WireError> {
        Ok(u16::from_le_bytes(self.array(field)?))
    }
    fn u32(&mut self, field: &'static str) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.array(field)?))
    }
    fn u64(&mut self, field: &'static str) -> Result<u64, WireError> {
        Ok(u64::from_le_bytes(self.array(field)?))
    }
    fn i64(&mut self, field: &'static str) -> Result<i64, WireError> {
        Ok(i64::from_le_bytes(self.array(field)?))
    }
    fn f64(&mut self, field: &'static str) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(self.array(field)?))
    }
    fn f32(&mut self, field: &'static str) -> Result<f32, WireError> {
        Ok(f32::from_le_bytes(self.array(field)?))
    }
}

/// Decodes and checks one sample. The checksum is checked before any field is believed.
pub fn decode(sample: &[u8]) -> Result<Message, WireError> {
    let len = sample.len();
    if len < 4 + 4 {
        return Err(WireError::Truncated {
            len,
            field: "header",
        });
    }
    let magic: [u8; 4] = sample[..4].try_into().expect("4 bytes");
    if &magic != MAGIC {
        return Err(WireError::Magic(magic));
    }
    let (body, crc) = sample.split_at(len - 4);
    let found = u32::from_le_bytes(crc.try_into().expect("4 bytes"));
    let computed = crc32fast::hash(body);
    // The version before the checksum: a newer box's sample may be laid out otherwise, and
    // the operator needs "update the older box", not "damaged".
    if body.len() >= 6 {
        let version = u16::from_le_bytes([body[4], body[5]]);
        if version != WIRE_VERSION {
            return Err(WireError::WireVersion {
                found: version,
                expected: WIRE_VERSION,
            });
        }
    }
    if found != computed {
        return Err(WireError::Checksum { found, computed });
    }
    let mut r = Reader {
        bytes: body,
        at: 4,
        len,
    };
    r.u16("wire version")?;
    let kind = r.u8("kind")?;
    r.u8("reserved")?;
    let schema = r.u32("schema version")?;
    if schema != SCHEMA_VERSION {
        return Err(WireError::SchemaVersion {
            found: schema,
            expected: SCHEMA_VERSION,
        });
    }
    let name_len = r.u8("box name length")? as usize;
    let name = String::from_utf8_lossy(r.take(name_len, "box name")?).into_owned();
    if !valid_name(&name) {
        return Err(WireError::Name(name));
    }
    let payload = match kind {
        KIND_FEATURES => Payload::Features(features(&mut r)?),
        KIND_HEARTBEAT => {
            let sent_wall_us = r.u64("sent time")?;
            let e2w = r.i64("event-to-wall offset")?;
            Payload::Heartbeat(Heartbeat {
                sent_wall_us,
                event_to_wall_us: (e2w != i64::MIN).then_some(e2w),
                interval_ms: r.u32("interval")?,
                features_out: r.u64("features out")?,
            })
        }
        other => return Err(WireError::Kind(other)),
    };
    if r.at != body.len() {
        return Err(WireError::Trailing(body.len() - r.at));
    }
    Ok(Message {
        source_box: name,
        payload,
    })
}

fn features(r: &mut Reader<'_>) -> Result<FeaturesFrame, WireError> {
    let frame_id = r.u64("frame id")?;
    let t_us = r.u64("time")?;
    let event_to_wall_us = r.i64("event-to-wall offset")?;
    let descriptor_kind = r.u32("descriptor kind")?;
    let count = r.u32("count")?;
    if count as usize > MAX_DYNAMIC_FEATURES_PER_FRAME {
        return Err(WireError::TooMany {
            count,
            max: MAX_DYNAMIC_FEATURES_PER_FRAME,
        });
    }
    // Bounded by the bytes actually there, not by the count a sample claims.
    let mut features = Vec::with_capacity((count as usize).min(r.bytes.len() / FEATURE_FIXED));
    for index in 0..count as usize {
        let mut f = DynamicFeature {
            track_id: r.u64("track id")?,
            ..DynamicFeature::default()
        };
        for v in &mut f.position {
            *v = r.f64("position")?;
        }
        for v in &mut f.covariance {
            *v = r.f32("covariance")?;
        }
        for v in &mut f.pixel {
            *v = r.f32("pixel")?;
        }
        if !f.position.iter().all(|v| v.is_finite()) {
            return Err(WireError::NotFinite {
                index,
                field: "position",
            });
        }
        if !f.covariance.iter().all(|v| v.is_finite()) {
            return Err(WireError::NotFinite {
                index,
                field: "covariance",
            });
        }
        f.descriptor_kind = r.u32("descriptor kind")?;
        let len = r.u16("descriptor length")? as usize;
        if len > MAX_DESCRIPTOR_BYTES {
            return Err(WireError::Descriptor {
                index,
                len,
                max: MAX_DESCRIPTOR_BYTES,
            });
        }
        f.descriptor[..len].copy_from_slice(r.take(len, "descriptor")?);
        f.descriptor_len = len as u32;
        features.push(f);
    }
    Ok(FeaturesFrame {
        head: FrameHead {
            frame_id,
            t_us,
            event_to_wall_us,
            descriptor_kind,
        },
        features,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEAD: FrameHead = FrameHead {
        frame_id: 7,
        t_us: 1_234_567,
        event_to_wall_us: -42,
        descriptor_kind: 1,
    };

    fn encode(source_box: &str, frame: &FeaturesFrame) -> Vec<u8> {
        encode_features(source_box, &frame.head, &frame.features)
    }

    fn frame(n: usize) -> FeaturesFrame {
        FeaturesFrame {
            head: HEAD,
            features: (0..n)
                .map(|i| {
                    let mut f = DynamicFeature {
                        track_id: 40 + i as u64,
                        position: [i as f64, -1.5, 0.25],
                        covariance: [0.01, 0.0, 0.0, 0.02, 0.0, 0.04],
                        pixel: [10.5, 20.25],
                        descriptor_len: 32,
                        descriptor_kind: 1,
                        ..DynamicFeature::default()
                    };
                    f.descriptor[..32].fill(i as u8 + 1);
                    f
                })
                .collect(),
        }
    }

    fn same(a: &DynamicFeature, b: &DynamicFeature) -> bool {
        a.track_id == b.track_id
            && a.position == b.position
            && a.covariance == b.covariance
            && a.pixel == b.pixel
            && a.descriptor_kind == b.descriptor_kind
            && a.descriptor_len == b.descriptor_len
            && a.descriptor == b.descriptor
    }

    #[test]
    fn features_and_heartbeats_round_trip() {
        let sent = frame(3);
        let bytes = encode("box-3", &sent);
        // Only the 32 used descriptor bytes travel, not the schema's 256.
        assert_eq!(
            bytes.len(),
            4 + 8 + 1 + 5 + 32 + 3 * (FEATURE_FIXED + 32) + 4
        );
        let got = decode(&bytes).unwrap();
        assert_eq!(got.source_box, "box-3");
        let Payload::Features(frame) = got.payload else {
            panic!("not features")
        };
        assert_eq!(frame.head, HEAD);
        assert_eq!(frame.features.len(), 3);
        assert!(frame
            .features
            .iter()
            .zip(&sent.features)
            .all(|(a, b)| same(a, b)));
        let beat = Heartbeat {
            sent_wall_us: 1_700_000_000_000_000,
            event_to_wall_us: None,
            interval_ms: 1000,
            features_out: 12,
        };
        let got = decode(&encode_heartbeat("b1", &beat)).unwrap();
        assert!(matches!(got.payload, Payload::Heartbeat(b) if b == beat));
    }

    #[test]
    fn damage_is_refused_by_name() {
        let bytes = encode("box3", &frame(2));
        // Every flipped bit anywhere is caught.
        for i in 0..bytes.len() {
            let mut damaged = bytes.clone();
            damaged[i] ^= 0x10;
            assert!(decode(&damaged).is_err(), "bit flip at byte {i} accepted");
        }
        // Every truncation is caught.
        for n in 0..bytes.len() {
            assert!(decode(&bytes[..n]).is_err(), "{n} bytes accepted");
        }
        let mut other = bytes.clone();
        other[4] = 2;
        assert_eq!(
            decode(&other).unwrap_err(),
            WireError::WireVersion {
                found: 2,
                expected: WIRE_VERSION
            }
        );
        assert!(matches!(
            decode(b"GET / HTTP/1.1\r\n"),
            Err(WireError::Magic(_))
        ));
    }

    /// Whatever arrives, decode returns: random bytes, and valid samples with random bytes
    /// overwritten and the checksum made to match (so that the field checks, not the CRC,
    /// are what stops them). Deterministic: the same 20 000 inputs every run.
    #[test]
    fn arbitrary_input_never_panics() {
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let valid = encode("b1", &frame(5));
        let mut accepted = 0;
        for i in 0..20_000 {
            let bytes: Vec<u8> = if i % 2 == 0 {
                let len = (next() % 600) as usize;
                let mut b: Vec<u8> = (0..len).map(|_| next() as u8).collect();
                if len >= 4 && i % 4 == 0 {
                    b[..4].copy_from_slice(MAGIC);
                }
                b
            } else {
                let mut b = valid.clone();
                for _ in 0..1 + next() % 4 {
                    let at = (next() as usize) % (b.len() - 4);
                    b[at] = next() as u8;
                }
                let n = b.len() - 4;
                b.truncate(n);
                finish(b)
            };
            accepted += decode(&bytes).is_ok() as u32;
        }
        // Some mutations land in harmless places (a coordinate, a descriptor byte).
        assert!(accepted > 0 && accepted < 10_000, "{accepted} accepted");
    }

    /// A sample with a valid checksum may still lie: each lie is named.
    #[test]
    fn well_formed_lies_are_refused() {
        let reseal = |mut bytes: Vec<u8>| {
            let n = bytes.len() - 4;
            bytes.truncate(n);
            finish(bytes)
        };
        let mut f = frame(1);
        f.features[0].position[1] = f64::NAN;
        assert_eq!(
            decode(&encode("b", &f)).unwrap_err(),
            WireError::NotFinite {
                index: 0,
                field: "position"
            }
        );
        assert!(matches!(
            decode(&encode("bad name", &frame(1))),
            Err(WireError::Name(_))
        ));
        // A count far beyond the bytes there: refused before anything is reserved for it.
        let mut bytes = encode("b", &frame(0));
        let count_at = bytes.len() - 4 - 4;
        bytes[count_at..count_at + 4].copy_from_slice(&4096u32.to_le_bytes());
        assert!(matches!(
            decode(&reseal(bytes)),
            Err(WireError::Truncated { .. })
        ));
        let mut bytes = encode("b", &frame(0));
        bytes[count_at..count_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            decode(&reseal(bytes)),
            Err(WireError::TooMany { .. })
        ));
        let mut bytes = encode_heartbeat(
            "b",
            &Heartbeat {
                sent_wall_us: 1,
                event_to_wall_us: Some(2),
                interval_ms: 3,
                features_out: 4,
            },
        );
        let n = bytes.len() - 4;
        bytes.insert(n, 0);
        assert_eq!(decode(&reseal(bytes)).unwrap_err(), WireError::Trailing(1));
    }
}
