//! AprilTag 36h11 markers (paper §4.1.3: the event↔RGB and box↔world extrinsics): detection
//! through OpenCV's aruco module with sub-pixel corners, the tag's cells (to render or show
//! one), and a tag's pose in a camera from its four corners.
//!
//! The tag frame is OpenCV's: origin at the tag's centre, x to the right and y up as the tag
//! is printed, z out of the printed face towards whoever looks at it. Corners come in the
//! detector's order: top-left, top-right, bottom-right, bottom-left of the printed tag.
//!
//! Owns: detection and single-tag geometry. Never: reads or writes files.

use nalgebra::{Isometry3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, Point2d, Point2f, Point3d, Ptr, Vector};
use opencv::prelude::*;

use crate::camera::PinholeCamera;
use crate::features::GrayImage;

/// Ids of the 36h11 family.
pub const TAG36H11_IDS: u32 = 587;
/// Cells per side of a 36h11 tag, its one-cell black border included.
pub const TAG_CELLS: usize = 8;

/// Why tags could not be detected or posed.
#[derive(Debug, thiserror::Error)]
pub enum TagError {
    /// No such tag in the family.
    #[error("tag id {0} is not in AprilTag 36h11 (ids 0..587)")]
    NoSuchTag(u32),
    /// The tag size is not a length.
    #[error("tag size {0} m: give the side of the tag's black square in metres (> 0)")]
    BadSize(f64),
    /// OpenCV failed.
    #[error("OpenCV: {0}")]
    OpenCv(String),
}

fn cv(e: opencv::Error) -> TagError {
    TagError::OpenCv(e.to_string())
}

/// One tag found in an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagDetection {
    /// Tag id in the 36h11 family.
    pub id: u32,
    /// Corners, px: top-left, top-right, bottom-right, bottom-left of the printed tag.
    pub corners: [Point2<f64>; 4],
}

fn dictionary() -> Result<Ptr<opencv::aruco::Dictionary>, TagError> {
    opencv::aruco::get_predefined_dictionary(
        opencv::aruco::PREDEFINED_DICTIONARY_NAME::DICT_APRILTAG_36h11,
    )
    .map_err(cv)
}

/// The 36h11 tags in `image`, corners refined to sub-pixel, sorted by id.
pub fn detect(image: &GrayImage<'_>) -> Result<Vec<TagDetection>, TagError> {
    let mat = Mat::new_rows_cols_with_data(image.height as i32, image.width as i32, image.pixels)
        .map_err(cv)?;
    let mut parameters = opencv::aruco::DetectorParameters::create().map_err(cv)?;
    parameters.set_corner_refinement_method(opencv::aruco::CORNER_REFINE_SUBPIX);
    parameters.set_corner_refinement_win_size(5);
    parameters.set_corner_refinement_max_iterations(50);
    parameters.set_corner_refinement_min_accuracy(0.01);
    let mut corners: Vector<Vector<Point2f>> = Vector::new();
    let mut ids: Vector<i32> = Vector::new();
    let mut rejected: Vector<Vector<Point2f>> = Vector::new();
    opencv::aruco::detect_markers(
        &mat,
        &dictionary()?,
        &mut corners,
        &mut ids,
        &parameters,
        &mut rejected,
    )
    .map_err(cv)?;
    let mut found: Vec<TagDetection> = ids
        .iter()
        .zip(corners.iter())
        .filter(|(_, c)| c.len() == 4)
        .map(|(id, c)| TagDetection {
            id: id.max(0) as u32,
            corners: std::array::from_fn(|k| {
                let p = c.get(k).unwrap_or_default();
                Point2::new(p.x as f64, p.y as f64)
            }),
        })
        .collect();
    found.sort_by_key(|d| d.id);
    Ok(found)
}

/// The cells of tag `id`, row-major from the printed tag's top-left, its black border
/// included: true where the cell is black.
pub fn tag_cells(id: u32) -> Result<[[bool; TAG_CELLS]; TAG_CELLS], TagError> {
    if id >= TAG36H11_IDS {
        return Err(TagError::NoSuchTag(id));
    }
    let mut image = Mat::default();
    opencv::aruco::draw_marker(&dictionary()?, id as i32, TAG_CELLS as i32, &mut image, 1)
        .map_err(cv)?;
    let mut cells = [[false; TAG_CELLS]; TAG_CELLS];
    for (r, row) in cells.iter_mut().enumerate() {
        for (c, cell) in row.iter_mut().enumerate() {
            *cell = *image.at_2d::<u8>(r as i32, c as i32).map_err(cv)? < 128;
        }
    }
    Ok(cells)
}

/// The corners of a tag of side `size_m` in its own frame, in detection order.
pub fn tag_corners(size_m: f64) -> [Point3<f64>; 4] {
    let h = size_m / 2.0;
    [
        Point3::new(-h, h, 0.0),
        Point3::new(h, h, 0.0),
        Point3::new(h, -h, 0.0),
        Point3::new(-h, -h, 0.0),
    ]
}

/// The tag's pose in `camera` (camera_from_tag) from its corners, by OpenCV's IPPE for
/// squares, and the RMS reprojection error of the four corners, px.
pub fn camera_from_tag(
    detection: &TagDetection,
    size_m: f64,
    camera: &PinholeCamera,
) -> Result<(Isometry3<f64>, f64), TagError> {
    if !(size_m > 0.0 && size_m.is_finite()) {
        return Err(TagError::BadSize(size_m));
    }
    let object: Vector<Point3d> = tag_corners(size_m)
        .iter()
        .map(|p| Point3d::new(p.x, p.y, p.z))
        .collect();
    let image: Vector<Point2d> = detection
        .corners
        .iter()
        .map(|p| Point2d::new(p.x, p.y))
        .collect();
    let (image, k, d) = pnp_inputs(camera, image)?;
    let mut rvec = Mat::default();
    let mut tvec = Mat::default();
    opencv::calib3d::solve_pnp(
        &object,
        &image,
        &k,
        &d,
        &mut rvec,
        &mut tvec,
        false,
        opencv::calib3d::SOLVEPNP_IPPE_SQUARE,
    )
    .map_err(cv)?;
    let pose = isometry_of(&rvec, &tvec)?;
    let rms = reprojection_rms(camera, &pose, &tag_corners(size_m), &detection.corners);
    Ok((pose, rms))
}

/// What OpenCV's PnP takes for `camera`'s pixels ([`crate::opencv_backend::pnp_inputs`]).
pub fn pnp_inputs(
    camera: &PinholeCamera,
    pixels: Vector<Point2d>,
) -> Result<(Vector<Point2d>, Mat, Mat), TagError> {
    crate::opencv_backend::pnp_inputs(camera, pixels).map_err(cv)
}

/// OpenCV's camera matrix and distortion vector of `camera`
/// ([`crate::opencv_backend::camera_matrices`]).
pub fn camera_matrices(camera: &PinholeCamera) -> Result<(Mat, Mat), TagError> {
    crate::opencv_backend::camera_matrices(camera).map_err(cv)
}

/// The isometry of an OpenCV rotation (Rodrigues vector or 3×3 matrix) and translation.
pub fn isometry_of(rotation: &Mat, translation: &Mat) -> Result<Isometry3<f64>, TagError> {
    let at = |m: &Mat, i: i32| m.at::<f64>(i).copied().map_err(cv);
    let t = Vector3::new(
        at(translation, 0)?,
        at(translation, 1)?,
        at(translation, 2)?,
    );
    let r = if rotation.total() == 9 {
        let mut m = nalgebra::Matrix3::zeros();
        for r in 0..3 {
            for c in 0..3 {
                m[(r, c)] = *rotation.at_2d::<f64>(r as i32, c as i32).map_err(cv)?;
            }
        }
        UnitQuaternion::from_matrix(&m)
    } else {
        UnitQuaternion::from_rotation_matrix(&Rotation3::new(Vector3::new(
            at(rotation, 0)?,
            at(rotation, 1)?,
            at(rotation, 2)?,
        )))
    };
    Ok(Isometry3::from_parts(Translation3::from(t), r))
}

/// RMS distance between `pixels` and the projections of `points` seen from
/// `camera_from_points`, px (a point behind the camera counts as 1000 px off).
pub fn reprojection_rms(
    camera: &PinholeCamera,
    camera_from_points: &Isometry3<f64>,
    points: &[Point3<f64>],
    pixels: &[Point2<f64>],
) -> f64 {
    let n = points.len().min(pixels.len()).max(1);
    let sum: f64 = points
        .iter()
        .zip(pixels)
        .map(|(p, uv)| match camera.project(&(camera_from_points * p)) {
            Some(q) => (q - uv).norm_squared(),
            None => 1.0e6,
        })
        .sum();
    (sum / n as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tags_have_a_black_border_and_differ() {
        let a = tag_cells(0).unwrap();
        let b = tag_cells(1).unwrap();
        let last = TAG_CELLS - 1;
        assert!(a[0].iter().chain(&a[last]).all(|&b| b));
        assert!(a.iter().all(|row| row[0] && row[last]));
        assert_ne!(a, b);
        assert!(matches!(tag_cells(587), Err(TagError::NoSuchTag(587))));
    }

    /// A tag drawn straight into an image (no camera) is found with its id and corners.
    #[test]
    fn a_drawn_tag_is_found_at_its_corners() {
        let cells = tag_cells(42).unwrap();
        let (w, h, side, x0, y0) = (200usize, 160usize, 10usize, 50usize, 30usize);
        let mut image = vec![255u8; w * h];
        for y in 0..TAG_CELLS * side {
            for x in 0..TAG_CELLS * side {
                if cells[y / side][x / side] {
                    image[(y0 + y) * w + x0 + x] = 0;
                }
            }
        }
        let found = detect(&GrayImage::new(w, h, &image).unwrap()).unwrap();
        assert_eq!(found.len(), 1, "{found:?}");
        assert_eq!(found[0].id, 42);
        // Pixel edges lie at half-integers: the square spans x0-0.5 .. x0+80-0.5.
        let (l, r) = (x0 as f64 - 0.5, (x0 + 80) as f64 - 0.5);
        let (t, b) = (y0 as f64 - 0.5, (y0 + 80) as f64 - 0.5);
        let want = [(l, t), (r, t), (r, b), (l, b)];
        for (got, (x, y)) in found[0].corners.iter().zip(want) {
            assert!(
                (got.x - x).abs() < 0.6 && (got.y - y).abs() < 0.6,
                "{:?} vs {want:?}",
                found[0].corners
            );
        }
    }
}
