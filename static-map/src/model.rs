//! The static map as owned data: COLMAP's cameras, images (pose + 2D observations) and 3D
//! points (position, colour, error, track), plus one descriptor per point. Import, build and
//! export work on this; the daemon and the optimizer read the file form (`format.rs`) mapped.
//!
//! Owns: the in-memory model. Never: file layout, or a camera-model table of its own (the
//! vision crate's `colmap_camera` is the one).

use evsbox_vision::features::DescriptorKind;

// COLMAP's model table is the vision crate's (one table for maps, queries and datasets).
pub use evsbox_vision::colmap_camera::{
    model_by_id, model_by_name, CameraModel, CAMERA_MODELS, MAX_CAMERA_PARAMS,
};

/// A camera (COLMAP's cameras.txt line).
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Id.
    pub id: u32,
    /// Model.
    pub model: CameraModel,
    /// Width, px.
    pub width: u64,
    /// Height, px.
    pub height: u64,
    /// `model.params` parameters in COLMAP's order.
    pub params: Vec<f64>,
}

impl Camera {
    /// The evsbox pinhole model of this camera, for the models that map onto it exactly
    /// (parameters as stored, so in COLMAP's pixel-centre convention).
    pub fn pinhole(&self) -> Option<evsbox_vision::camera::PinholeCamera> {
        evsbox_vision::colmap_camera::camera_from_colmap(
            self.model,
            self.width as u32,
            self.height as u32,
            &self.params,
        )
        .ok()
    }
}

/// A 2D observation of an image; `point3d_id` is None when it has no 3D point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Column, px (COLMAP: pixel centres at +0.5).
    pub x: f64,
    /// Row, px.
    pub y: f64,
    /// The 3D point it observes.
    pub point3d_id: Option<u64>,
}

/// A registered image (COLMAP's images.txt pair of lines).
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Id.
    pub id: u32,
    /// camera_from_world rotation, w x y z.
    pub qvec: [f64; 4],
    /// camera_from_world translation.
    pub tvec: [f64; 3],
    /// Camera id.
    pub camera_id: u32,
    /// File name.
    pub name: String,
    /// 2D points.
    pub observations: Vec<Observation>,
}

/// One element of a track: the image and the index of the observation in it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrackElement {
    /// Image id.
    pub image_id: u32,
    /// Index into the image's observations.
    pub point2d_idx: u32,
}

/// A 3D point.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// Id.
    pub id: u64,
    /// Position, map frame.
    pub xyz: [f64; 3],
    /// Colour.
    pub rgb: [u8; 3],
    /// Mean reprojection error, px.
    pub error: f64,
    /// Observations.
    pub track: Vec<TrackElement>,
}

/// The whole static map.
#[derive(Debug, Clone, PartialEq)]
pub struct StaticMap {
    /// Content version (bumped whenever the map is rebuilt or re-imported).
    pub version: u64,
    /// Cameras.
    pub cameras: Vec<Camera>,
    /// Images.
    pub images: Vec<Image>,
    /// Points.
    pub points: Vec<Point>,
    /// Kind of the per-point descriptors; None when the map has none.
    pub descriptor_kind: Option<DescriptorKind>,
    /// `points.len() * kind.bytes()` bytes (point i's descriptor at i), or empty. These are
    /// the points as the map was built or imported: its [`Appearance::Day`] descriptors.
    pub descriptors: Vec<u8>,
    /// The points as a lifelong refresh saw them under other lighting (issue #23): one full
    /// set per condition, aligned with `points` like `descriptors` (a point that was never
    /// seen under that condition keeps its built descriptor there). At most
    /// [`MAX_APPEARANCES`] sets, each condition once, never `Day`.
    pub appearances: Vec<AppearanceSet>,
    /// How much the solver's claimed accuracy must be widened to mean what it says on this
    /// map: [`crate::claims::calibrate`] measures it on the map's own surveyed images. None
    /// when never measured (maps written before it, or too small to measure): claims are then
    /// the solver's.
    pub claim_scale: Option<f64>,
}

/// Lighting conditions a map may hold descriptors for.
///
/// The built descriptors are the map's `Day`; a refresh adds the others when queries and
/// the box's frames confirm what the points look like then (a night query matches a night
/// descriptor).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Appearance {
    /// Daylight, or the lighting the map was built under.
    Day = 0,
    /// Artificial light only.
    Night = 1,
}

impl Appearance {
    /// Every condition, in storage order.
    pub const ALL: [Appearance; 2] = [Appearance::Day, Appearance::Night];

    /// The stored number.
    pub fn from_u8(v: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|a| *a as u8 == v)
    }

    /// `day` or `night`, as session manifests say it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Day => "day",
            Self::Night => "night",
        }
    }

    /// Parses `day` or `night`.
    pub fn parse(text: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.name() == text)
    }

    /// The lighting at `unix_s` when the venue's nights run from hour `from` until hour
    /// `until` (UTC, until exclusive; a night may span midnight).
    pub fn at(unix_s: u64, (from, until): (u32, u32)) -> Self {
        let hour = ((unix_s / 3600) % 24) as u32;
        let night = if from <= until {
            (from..until).contains(&hour)
        } else {
            hour >= from || hour < until
        };
        if night {
            Self::Night
        } else {
            Self::Day
        }
    }
}

/// The most appearance sets a map file holds (the header has room for eight).
pub const MAX_APPEARANCES: usize = 8;

/// One condition's descriptors of every point.
#[derive(Debug, Clone, PartialEq)]
pub struct AppearanceSet {
    /// The lighting.
    pub condition: Appearance,
    /// `points.len() * kind.bytes()` bytes, as [`StaticMap::descriptors`].
    pub descriptors: Vec<u8>,
}

impl StaticMap {
    /// A map with nothing in it (version 1).
    pub fn empty() -> Self {
        Self {
            version: 1,
            cameras: Vec::new(),
            images: Vec::new(),
            points: Vec::new(),
            descriptor_kind: None,
            descriptors: Vec::new(),
            appearances: Vec::new(),
            claim_scale: None,
        }
    }

    /// A map of bare points at `positions` (ids from 1; no images, no descriptors): for tests
    /// and benchmarks of what only needs points.
    pub fn from_positions(positions: impl IntoIterator<Item = [f64; 3]>) -> Self {
        let mut map = Self::empty();
        for (i, xyz) in positions.into_iter().enumerate() {
            map.points.push(Point {
                id: i as u64 + 1,
                xyz,
                rgb: [0; 3],
                error: 0.0,
                track: Vec::new(),
            });
        }
        map
    }

    /// Point `i`'s descriptor under `condition`: its appearance there, or the built one.
    pub fn descriptor_under(&self, condition: Appearance, i: usize) -> &[u8] {
        let n = self.descriptor_kind.map(|k| k.bytes()).unwrap_or(0);
        let set = self
            .appearances
            .iter()
            .find(|a| a.condition == condition)
            .map(|a| &a.descriptors[..])
            .unwrap_or(&self.descriptors[..]);
        set.get(i * n..(i + 1) * n).unwrap_or(&[])
    }

    /// Axis-aligned bounds of the points (zeros when there are none).
    pub fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        bounds_of(self.points.iter().map(|p| p.xyz))
    }
}

/// Bounds of a point set.
pub fn bounds_of(points: impl Iterator<Item = [f64; 3]>) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut any = false;
    for p in points {
        any = true;
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    if any {
        (lo, hi)
    } else {
        ([0.0; 3], [0.0; 3])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn night_hours_may_span_midnight() {
        let at = |hour: u64| Appearance::at(1_800_000_000 / 86_400 * 86_400 + hour * 3600, (18, 6));
        assert_eq!(
            [0, 5, 6, 12, 17, 18, 23].map(at),
            [
                Appearance::Night,
                Appearance::Night,
                Appearance::Day,
                Appearance::Day,
                Appearance::Day,
                Appearance::Night,
                Appearance::Night
            ]
        );
        // Nights within one day, and none at all.
        assert_eq!(Appearance::at(3600 * 2, (1, 3)), Appearance::Night);
        assert_eq!(Appearance::at(3600 * 3, (1, 3)), Appearance::Day);
        assert_eq!(Appearance::at(3600 * 3, (0, 0)), Appearance::Day);
    }
}
