//! A session's ground truth of people, `gt/objects.csv` (docs/dataset.md): one row per person
//! per RGB frame in which the person shows in either camera — the 3D box in the world and
//! the 2D box it covers in each camera (empty bounds and 0 pixels where it does not show).
//!
//! Owns: the file's name, header and rows. Never: decides what counts as visible (the
//! simulator writes it, `evsbox eval` scores against it).

use std::path::Path;

use crate::table::{read_rows, TableError};

/// The file, relative to the session folder.
pub const OBJECTS_FILE: &str = "gt/objects.csv";
/// Its header line.
pub const OBJECTS_HEADER: &str = "frame_id,t_us,object_id,kind,center_x,center_y,center_z,\
half_x,half_y,half_z,yaw_rad,rgb_x0,rgb_y0,rgb_x1,rgb_y1,rgb_pixels,event_x0,event_y0,\
event_x1,event_y1,event_pixels";

/// One person in one frame.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObjectRow {
    /// The RGB frame.
    pub frame_id: u64,
    /// Mid-exposure, µs on the event clock.
    pub t_us: u64,
    /// The person's id, stable over the session.
    pub object_id: u32,
    /// `person`.
    pub kind: String,
    /// Centre of the 3D box, world frame, m.
    pub center: [f64; 3],
    /// Half extents of the box, m.
    pub half: [f64; 3],
    /// Heading about the world's up axis, rad.
    pub yaw_rad: f64,
    /// Where the person shows in the RGB frame.
    pub rgb: Footprint,
    /// Where the person shows in the event camera.
    pub event: Footprint,
}

/// The 2D box a person covers in one camera, inclusive pixel bounds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Footprint {
    /// Left, top, right, bottom, px; None where the person does not show.
    pub bounds: Option<[u32; 4]>,
    /// Pixels covered.
    pub pixels: u32,
}

/// The flat CSV row: serde's csv support reads no nested arrays, so the columns are named
/// here once and [`ObjectRow`] is built from them.
#[derive(serde::Deserialize)]
struct FlatRow {
    frame_id: u64,
    t_us: u64,
    object_id: u32,
    kind: String,
    center_x: f64,
    center_y: f64,
    center_z: f64,
    half_x: f64,
    half_y: f64,
    half_z: f64,
    yaw_rad: f64,
    rgb_x0: Option<u32>,
    rgb_y0: Option<u32>,
    rgb_x1: Option<u32>,
    rgb_y1: Option<u32>,
    rgb_pixels: u32,
    event_x0: Option<u32>,
    event_y0: Option<u32>,
    event_x1: Option<u32>,
    event_y1: Option<u32>,
    event_pixels: u32,
}

fn footprint(bounds: [Option<u32>; 4], pixels: u32) -> Footprint {
    let [Some(x0), Some(y0), Some(x1), Some(y1)] = bounds else {
        return Footprint {
            bounds: None,
            pixels,
        };
    };
    Footprint {
        bounds: Some([x0, y0, x1, y1]),
        pixels,
    }
}

/// Reads `gt/objects.csv`.
pub fn read_objects(path: &Path) -> Result<Vec<ObjectRow>, TableError> {
    let flat: Vec<FlatRow> = read_rows(path, OBJECTS_HEADER)?;
    Ok(flat
        .into_iter()
        .map(|r| ObjectRow {
            frame_id: r.frame_id,
            t_us: r.t_us,
            object_id: r.object_id,
            kind: r.kind,
            center: [r.center_x, r.center_y, r.center_z],
            half: [r.half_x, r.half_y, r.half_z],
            yaw_rad: r.yaw_rad,
            rgb: footprint([r.rgb_x0, r.rgb_y0, r.rgb_x1, r.rgb_y1], r.rgb_pixels),
            event: footprint(
                [r.event_x0, r.event_y0, r.event_x1, r.event_y1],
                r.event_pixels,
            ),
        })
        .collect())
}

impl Footprint {
    fn fields(&self) -> String {
        match self.bounds {
            Some([x0, y0, x1, y1]) => format!("{x0},{y0},{x1},{y1},{}", self.pixels),
            None => format!(",,,,{}", self.pixels),
        }
    }
}

impl ObjectRow {
    /// The row as a line of the file, newline included (positions to 0.1 mm, extents to
    /// 1 mm, the heading to 10 µrad).
    pub fn line(&self) -> String {
        let [cx, cy, cz] = self.center;
        let [hx, hy, hz] = self.half;
        format!(
            "{},{},{},{},{cx:.4},{cy:.4},{cz:.4},{hx:.3},{hy:.3},{hz:.3},{:.5},{},{}\n",
            self.frame_id,
            self.t_us,
            self.object_id,
            self.kind,
            self.yaw_rad,
            self.rgb.fields(),
            self.event.fields()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_written_are_read_back_and_a_bad_one_is_named() {
        let row = ObjectRow {
            frame_id: 3,
            t_us: 100_000,
            object_id: 7,
            kind: "person".into(),
            center: [1.25, -2.5, 0.9],
            half: [0.25, 0.2, 0.9],
            yaw_rad: 0.5,
            rgb: Footprint {
                bounds: Some([10, 20, 30, 60]),
                pixels: 640,
            },
            event: Footprint::default(),
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("objects.csv");
        std::fs::write(&path, format!("{OBJECTS_HEADER}\n{}", row.line())).unwrap();
        assert_eq!(read_objects(&path).unwrap(), vec![row.clone()]);
        let bad = row.line().replacen(",640,", ",many,", 1);
        std::fs::write(&path, format!("{OBJECTS_HEADER}\n{}{bad}", row.line())).unwrap();
        let e = read_objects(&path).unwrap_err();
        assert!(
            matches!(
                e,
                TableError::Row {
                    line: 3,
                    column: "rgb_pixels",
                    ..
                }
            ),
            "{e}"
        );
        std::fs::write(&path, "frame_id,t_us\n1,2\n").unwrap();
        assert!(matches!(
            read_objects(&path),
            Err(TableError::Header { .. })
        ));
    }
}
