//! The box's newest crop of each tracked object, as the depth stage publishes them, for view
//! normalization (issue #21 item 2; `normalized.rs` uses them).
//!
//! Why here and not in the mapserver: only the optimizer reads a crop, and it reads the newest
//! one at the query's time; a copy through the mapserver would add a request to every query
//! and a second copy of every frame's pixels, for nothing that the mapserver's layers do with
//! them (they are not map points, and they are never persisted).
//!
//! Owns: decoding a crops message (every field checked: it comes from another process) and the
//! bounded shelf of crops. Never: writing a crop anywhere — they are pictures of people, held
//! in memory for seconds.

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion};

use evsbox_schemas::depth_to_optimizer::{
    ObjectCropEntry, ObjectCropsHeader, MAX_CROPS_PER_FRAME, MAX_CROP_PIXELS,
};
use evsbox_vision::camera::{LensModel, PinholeCamera};
use evsbox_vision::depth::from_upper_triangle;
use evsbox_vision::object_crop::ObjectCrop;

/// Why one crop of a message was not taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CropMessageError {
    /// The header claims more crops than it has entries.
    #[error("object crops message of frame {frame_id} claims {count} crops, at most {MAX_CROPS_PER_FRAME} fit")]
    TooMany {
        /// The frame.
        frame_id: u64,
        /// What it claimed.
        count: u32,
    },
    /// A crop's pixels are not inside the payload, or its size is out of bounds.
    #[error("object crop of track {track_id}, frame {frame_id}: {width} × {height} px at byte {offset} of a {payload} byte payload (at most {MAX_CROP_PIXELS} px)")]
    Pixels {
        /// The frame.
        frame_id: u64,
        /// The track.
        track_id: u64,
        /// Its size.
        width: u32,
        /// Its size.
        height: u32,
        /// Where it claimed to begin.
        offset: u32,
        /// The payload's length.
        payload: usize,
    },
    /// A camera or pose value is not finite, a focal length not positive, the quaternion not a
    /// rotation, or the lens model unknown.
    #[error("object crop of track {track_id}, frame {frame_id}: {what}")]
    Geometry {
        /// The frame.
        frame_id: u64,
        /// The track.
        track_id: u64,
        /// What is wrong.
        what: &'static str,
    },
}

/// The crops of one message. Each bad crop gives its error and is left out; the others are
/// taken.
pub fn decode(
    header: &ObjectCropsHeader,
    payload: &[u8],
) -> (Vec<ObjectCrop>, Vec<CropMessageError>) {
    let frame_id = header.frame_id;
    let mut errors = Vec::new();
    if header.count as usize > MAX_CROPS_PER_FRAME {
        errors.push(CropMessageError::TooMany {
            frame_id,
            count: header.count,
        });
    }
    let n = (header.count as usize).min(MAX_CROPS_PER_FRAME);
    let crops = header.crops[..n]
        .iter()
        .filter_map(|entry| match crop_of(entry, header, payload) {
            Ok(c) => Some(c),
            Err(e) => {
                errors.push(e);
                None
            }
        })
        .collect();
    (crops, errors)
}

fn crop_of(
    e: &ObjectCropEntry,
    header: &ObjectCropsHeader,
    payload: &[u8],
) -> Result<ObjectCrop, CropMessageError> {
    let geometry = |what| CropMessageError::Geometry {
        frame_id: header.frame_id,
        track_id: e.track_id,
        what,
    };
    let pixels = e.width as usize * e.height as usize;
    let start = e.offset as usize;
    if e.width == 0 || e.height == 0 || pixels > MAX_CROP_PIXELS || start + pixels > payload.len() {
        return Err(CropMessageError::Pixels {
            frame_id: header.frame_id,
            track_id: e.track_id,
            width: e.width,
            height: e.height,
            offset: e.offset,
            payload: payload.len(),
        });
    }
    let model = LensModel::from_u32(e.lens_model).ok_or_else(|| geometry("unknown lens model"))?;
    let finite = [e.fx, e.fy, e.cx, e.cy]
        .iter()
        .chain(&e.distortion)
        .chain(&e.rotation)
        .chain(&e.translation)
        .chain(&e.centre)
        .all(|v| v.is_finite())
        && e.covariance.iter().all(|v| v.is_finite());
    if !finite {
        return Err(geometry("a value is not finite"));
    }
    if !(e.fx > 0.0 && e.fy > 0.0) {
        return Err(geometry("a focal length is not positive"));
    }
    let [w, x, y, z] = e.rotation;
    let q = Quaternion::new(w, x, y, z);
    if (q.norm() - 1.0).abs() > 1e-3 {
        return Err(geometry("the rotation is not a unit quaternion"));
    }
    let covariance = from_upper_triangle(&e.covariance);
    if covariance.symmetric_eigenvalues().min() < 0.0 {
        return Err(geometry("the covariance is not positive semi-definite"));
    }
    Ok(ObjectCrop {
        track_id: e.track_id,
        t_us: header.t_us,
        camera: PinholeCamera {
            width: e.width,
            height: e.height,
            fx: e.fx,
            fy: e.fy,
            cx: e.cx,
            cy: e.cy,
            distortion: e.distortion,
            model,
        },
        world_from_camera: Isometry3::from_parts(
            Translation3::from(e.translation),
            UnitQuaternion::from_quaternion(q),
        ),
        pixels: payload[start..start + pixels].to_vec(),
        centre: Point3::from(e.centre),
        covariance,
    })
}

/// The newest crop of each track, at most `max_tracks` (the oldest go first), none older than
/// `max_age_us` before the newest frame seen.
#[derive(Debug)]
pub struct CropShelf {
    max_tracks: usize,
    max_age_us: u64,
    crops: Vec<ObjectCrop>,
}

impl CropShelf {
    /// An empty shelf.
    pub fn new(max_tracks: usize, max_age_us: u64) -> Self {
        Self {
            max_tracks: max_tracks.max(1),
            max_age_us,
            crops: Vec::new(),
        }
    }

    /// Takes a frame's crops: each replaces its track's older one. A frame older than the
    /// newest held (a restarted replay) starts the shelf anew.
    pub fn take(&mut self, crops: Vec<ObjectCrop>) {
        let newest = self.crops.iter().map(|c| c.t_us).max();
        if let (Some(newest), Some(first)) = (newest, crops.first()) {
            if first.t_us + self.max_age_us < newest {
                self.crops.clear();
            }
        }
        for crop in crops {
            match self.crops.iter_mut().find(|c| c.track_id == crop.track_id) {
                Some(held) if held.t_us <= crop.t_us => *held = crop,
                Some(_) => {}
                None => self.crops.push(crop),
            }
        }
        let newest = self.crops.iter().map(|c| c.t_us).max().unwrap_or(0);
        self.crops.retain(|c| c.t_us + self.max_age_us >= newest);
        if self.crops.len() > self.max_tracks {
            self.crops.sort_by_key(|c| std::cmp::Reverse(c.t_us));
            self.crops.truncate(self.max_tracks);
        }
    }

    /// The crops within `max_age_us` of `t_us` (a query's time).
    pub fn at(&self, t_us: u64) -> Vec<ObjectCrop> {
        self.crops
            .iter()
            .filter(|c| c.t_us.abs_diff(t_us) <= self.max_age_us)
            .cloned()
            .collect()
    }

    /// Crops held.
    pub fn len(&self) -> usize {
        self.crops.len()
    }

    /// Whether none is held.
    pub fn is_empty(&self) -> bool {
        self.crops.is_empty()
    }

    /// Bytes of pixels held.
    pub fn pixel_bytes(&self) -> usize {
        self.crops.iter().map(|c| c.pixels.len()).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn crop(track_id: u64, t_us: u64) -> ObjectCrop {
        ObjectCrop {
            track_id,
            t_us,
            camera: PinholeCamera::ideal(4, 3, 10.0, 10.0, 1.5, 1.0),
            world_from_camera: Isometry3::translation(1.0, 2.0, 3.0),
            pixels: vec![track_id as u8; 12],
            centre: Point3::new(0.5, 4.0, 1.0),
            covariance: Matrix3::identity() * 0.01,
        }
    }

    /// The message of `crops` as the depth stage lays it out (entries in order, pixels one
    /// after another).
    fn message(crops: &[ObjectCrop]) -> (ObjectCropsHeader, Vec<u8>) {
        let mut header = ObjectCropsHeader::zeroed();
        header.frame_id = 9;
        header.t_us = crops[0].t_us;
        let mut payload = Vec::new();
        for (entry, c) in header.crops.iter_mut().zip(crops) {
            *entry = ObjectCropEntry {
                track_id: c.track_id,
                width: c.camera.width,
                height: c.camera.height,
                offset: payload.len() as u32,
                lens_model: 0,
                fx: c.camera.fx,
                fy: c.camera.fy,
                cx: c.camera.cx,
                cy: c.camera.cy,
                distortion: c.camera.distortion,
                rotation: [1.0, 0.0, 0.0, 0.0],
                translation: [1.0, 2.0, 3.0],
                centre: [0.5, 4.0, 1.0],
                covariance: [0.01, 0.0, 0.0, 0.01, 0.0, 0.01],
            };
            payload.extend_from_slice(&c.pixels);
            header.count += 1;
        }
        (header, payload)
    }

    #[test]
    fn a_message_decodes_to_its_crops() {
        let sent = [crop(3, 100), crop(5, 100)];
        let (header, payload) = message(&sent);
        let (got, errors) = decode(&header, &payload);
        assert!(errors.is_empty(), "{errors:?}");
        assert_eq!(got.len(), 2);
        for (g, s) in got.iter().zip(&sent) {
            assert_eq!(g.track_id, s.track_id);
            assert_eq!(g.pixels, s.pixels);
            assert_eq!(g.camera, s.camera);
            assert!((g.centre - s.centre).norm() < 1e-12);
            assert!((g.covariance - s.covariance).norm() < 1e-9);
            assert!(
                (g.world_from_camera.translation.vector - s.world_from_camera.translation.vector)
                    .norm()
                    < 1e-12
            );
        }
    }

    #[test]
    fn a_bad_crop_is_refused_and_the_others_taken() {
        let (mut header, payload) = message(&[crop(3, 100), crop(5, 100), crop(7, 100)]);
        header.crops[0].offset = payload.len() as u32 - 4; // its pixels run past the payload
        header.crops[1].fx = f64::NAN;
        let (got, errors) = decode(&header, &payload);
        assert_eq!(got.iter().map(|c| c.track_id).collect::<Vec<_>>(), vec![7]);
        assert!(
            matches!(errors[0], CropMessageError::Pixels { track_id: 3, .. }),
            "{errors:?}"
        );
        assert!(
            matches!(errors[1], CropMessageError::Geometry { track_id: 5, .. }),
            "{errors:?}"
        );
        header.count = 200;
        let (got, errors) = decode(&header, &payload);
        assert!(matches!(
            errors[0],
            CropMessageError::TooMany { count: 200, .. }
        ));
        assert_eq!(got.len(), 1);
        header.count = 1;
        header.crops[0] = message(&[crop(3, 100)]).0.crops[0];
        header.crops[0].rotation = [2.0, 0.0, 0.0, 0.0];
        assert!(matches!(
            decode(&header, &payload).1[0],
            CropMessageError::Geometry { .. }
        ));
    }

    #[test]
    fn the_shelf_keeps_each_tracks_newest_within_its_bounds() {
        let mut shelf = CropShelf::new(2, 1_000_000);
        shelf.take(vec![crop(1, 100), crop(2, 100)]);
        shelf.take(vec![crop(1, 200_000)]);
        assert_eq!(shelf.len(), 2);
        let at = shelf.at(200_000);
        assert_eq!(at.iter().find(|c| c.track_id == 1).unwrap().t_us, 200_000);
        // A third track pushes out the oldest.
        shelf.take(vec![crop(3, 300_000)]);
        let mut ids: Vec<u64> = shelf.at(300_000).iter().map(|c| c.track_id).collect();
        ids.sort_unstable();
        assert_eq!(ids, vec![1, 3]);
        // Older than the bound before the newest frame: let go; and a query far from every
        // crop gets none.
        shelf.take(vec![crop(3, 1_250_000)]);
        assert_eq!(
            shelf
                .at(1_250_000)
                .iter()
                .map(|c| c.track_id)
                .collect::<Vec<_>>(),
            vec![3]
        );
        assert!(shelf.at(5_000_000).is_empty());
        // A replay from the start: the shelf starts anew.
        shelf.take(vec![crop(8, 50)]);
        assert_eq!(
            shelf.at(50).iter().map(|c| c.track_id).collect::<Vec<_>>(),
            vec![8]
        );
        assert_eq!(shelf.pixel_bytes(), 12);
    }
}
