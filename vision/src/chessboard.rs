//! Camera intrinsics from views of a chessboard (paper §4.1.3): OpenCV's corner detection with
//! sub-pixel refinement, `calibrateCamera` (pinhole, Brown–Conrady k1 k2 p1 p2 k3), per-view
//! reprojection errors, rejection of views that disagree with the others, and a coverage
//! report of the image regions no corner fell in (a calibration extrapolates there).
//!
//! Owns: the board geometry, detection and the solve. Never: reads or writes files.

use nalgebra::Point2;
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;

use crate::camera::{LensModel, PinholeCamera};
use crate::features::GrayImage;

/// A chessboard target: `cols` × `rows` inner corners, squares of `square_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Board {
    /// Inner corners along a row.
    pub cols: u32,
    /// Inner corners along a column.
    pub rows: u32,
    /// Side of a square, m.
    pub square_m: f64,
}

/// Why a calibration could not be made.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// The board description is not `chessboard:COLSxROWS:SQUARE_M`.
    #[error("board {0:?}: expected chessboard:COLSxROWS:SQUARE_M, e.g. chessboard:9x6:0.025 (inner corners, metres)")]
    BadBoard(String),
    /// Too few views with the whole board found.
    #[error("the board was found in {found} view(s), at least {need} are needed: show it whole, at several angles and distances")]
    TooFewViews {
        /// Views with the board.
        found: usize,
        /// Needed.
        need: usize,
    },
    /// OpenCV failed.
    #[error("OpenCV: {0}")]
    OpenCv(String),
}

fn cv(e: opencv::Error) -> CalibrateError {
    CalibrateError::OpenCv(e.to_string())
}

impl Board {
    /// Parses `chessboard:COLSxROWS:SQUARE_M`.
    pub fn parse(text: &str) -> Result<Self, CalibrateError> {
        let bad = || CalibrateError::BadBoard(text.to_string());
        let mut parts = text.split(':');
        if parts.next() != Some("chessboard") {
            return Err(bad());
        }
        let (cols, rows) = parts
            .next()
            .and_then(|s| s.split_once('x'))
            .ok_or_else(bad)?;
        let cols: u32 = cols.parse().map_err(|_| bad())?;
        let rows: u32 = rows.parse().map_err(|_| bad())?;
        let square_m: f64 = parts.next().ok_or_else(bad)?.parse().map_err(|_| bad())?;
        let sane = parts.next().is_none()
            && (2..=100).contains(&cols)
            && (2..=100).contains(&rows)
            && square_m > 0.0
            && square_m < 10.0;
        if !sane {
            return Err(bad());
        }
        Ok(Self {
            cols,
            rows,
            square_m,
        })
    }

    /// The inner corners in the board's frame (row-major, z = 0), m.
    pub fn object_points(&self) -> Vec<[f64; 3]> {
        (0..self.rows)
            .flat_map(|r| {
                (0..self.cols)
                    .map(move |c| [c as f64 * self.square_m, r as f64 * self.square_m, 0.0])
            })
            .collect()
    }
}

/// The board's inner corners in `image`, sub-pixel refined, row-major as
/// [`Board::object_points`]; None when the whole board is not found.
pub fn find_corners(
    image: &GrayImage<'_>,
    board: &Board,
) -> Result<Option<Vec<Point2<f64>>>, CalibrateError> {
    let mat = Mat::new_rows_cols_with_data(image.height as i32, image.width as i32, image.pixels)
        .map_err(cv)?;
    let size = Size::new(board.cols as i32, board.rows as i32);
    let mut corners: Vector<Point2f> = Vector::new();
    let found = opencv::calib3d::find_chessboard_corners(
        &mat,
        size,
        &mut corners,
        opencv::calib3d::CALIB_CB_ADAPTIVE_THRESH | opencv::calib3d::CALIB_CB_NORMALIZE_IMAGE,
    )
    .map_err(cv)?;
    if !found || corners.len() != (board.cols * board.rows) as usize {
        return Ok(None);
    }
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        30,
        1e-3,
    )
    .map_err(cv)?;
    opencv::imgproc::corner_sub_pix(
        &mat,
        &mut corners,
        Size::new(11, 11),
        Size::new(-1, -1),
        criteria,
    )
    .map_err(cv)?;
    Ok(Some(
        corners
            .iter()
            .map(|p| Point2::new(p.x as f64, p.y as f64))
            .collect(),
    ))
}

/// Knobs of the solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrateSettings {
    /// Fewest views with the board.
    pub min_views: usize,
    /// A view whose RMS exceeds this many times the median view RMS (and 0.5 px) is dropped
    /// and the camera solved again without it.
    pub reject_factor: f64,
    /// Coverage grid: cells per image side.
    pub coverage_cells: usize,
    /// Keep k3 and the tangential terms at 0: for ordinary (not wide-angle), well-centred
    /// lenses they mostly fit corner noise and drag the principal point with them.
    pub radial_only: bool,
    /// Solve the Kannala–Brandt fisheye model (OpenCV's `cv::fisheye::calibrate`) instead of
    /// Brown–Conrady: for lenses of more than ~100° field of view.
    pub fisheye: bool,
}

impl Default for CalibrateSettings {
    fn default() -> Self {
        Self {
            min_views: 5,
            reject_factor: 3.0,
            coverage_cells: 4,
            radial_only: false,
            fisheye: false,
        }
    }
}

/// A calibration and how well it fits.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// The camera.
    pub camera: PinholeCamera,
    /// RMS reprojection error over the views used, px.
    pub rms_px: f64,
    /// Per input view: its RMS error, or None when the board was not found in it.
    pub view_rms_px: Vec<Option<f64>>,
    /// Indices of the views used.
    pub used: Vec<usize>,
    /// Indices of the views with the board that were rejected as outliers.
    pub rejected: Vec<usize>,
    /// Coverage cells (row-major, `cells` × `cells`) without any corner of a used view.
    pub empty_cells: Vec<(usize, usize)>,
    /// Cells per side of the coverage grid.
    pub cells: usize,
}

/// Solves the camera of `width`×`height` from the corners found per view (None where the
/// board was not found).
pub fn calibrate(
    views: &[Option<Vec<Point2<f64>>>],
    board: &Board,
    width: u32,
    height: u32,
    settings: &CalibrateSettings,
) -> Result<Calibration, CalibrateError> {
    let found: Vec<usize> = (0..views.len()).filter(|&i| views[i].is_some()).collect();
    if found.len() < settings.min_views {
        return Err(CalibrateError::TooFewViews {
            found: found.len(),
            need: settings.min_views,
        });
    }
    let mut used = found.clone();
    let mut rejected = Vec::new();
    loop {
        let (camera, rms, per_view) = solve(views, &used, board, width, height, settings)?;
        let mut sorted = per_view.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        let limit = (settings.reject_factor * median).max(0.5);
        let worst = per_view
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .map(|(k, &e)| (k, e));
        match worst {
            Some((k, e)) if e > limit && used.len() > settings.min_views => {
                rejected.push(used.remove(k));
            }
            _ => {
                let mut view_rms_px = vec![None; views.len()];
                for (k, &i) in used.iter().enumerate() {
                    view_rms_px[i] = Some(per_view[k]);
                }
                for &i in &rejected {
                    view_rms_px[i] = Some(view_error(views, i, board, &camera)?);
                }
                let cells = settings.coverage_cells.max(1);
                let mut hit = vec![false; cells * cells];
                for &i in &used {
                    for p in views[i].iter().flatten() {
                        let cx = ((p.x / width as f64) * cells as f64) as usize;
                        let cy = ((p.y / height as f64) * cells as f64) as usize;
                        if cx < cells && cy < cells {
                            hit[cy * cells + cx] = true;
                        }
                    }
                }
                let empty_cells = (0..cells * cells)
                    .filter(|&c| !hit[c])
                    .map(|c| (c / cells, c % cells))
                    .collect();
                return Ok(Calibration {
                    camera,
                    rms_px: rms,
                    view_rms_px,
                    used,
                    rejected,
                    empty_cells,
                    cells,
                });
            }
        }
    }
}

fn object_vector(board: &Board) -> Vector<Point3f> {
    board
        .object_points()
        .iter()
        .map(|p| Point3f::new(p[0] as f32, p[1] as f32, p[2] as f32))
        .collect()
}

fn image_vector(points: &[Point2<f64>]) -> Vector<Point2f> {
    points
        .iter()
        .map(|p| Point2f::new(p.x as f32, p.y as f32))
        .collect()
}

/// One solve on the views `used`: the camera, overall RMS and the RMS of each used view.
fn solve(
    views: &[Option<Vec<Point2<f64>>>],
    used: &[usize],
    board: &Board,
    width: u32,
    height: u32,
    settings: &CalibrateSettings,
) -> Result<(PinholeCamera, f64, Vec<f64>), CalibrateError> {
    let mut object: Vector<Vector<Point3f>> = Vector::new();
    let mut image: Vector<Vector<Point2f>> = Vector::new();
    for &i in used {
        if let Some(points) = &views[i] {
            object.push(object_vector(board));
            image.push(image_vector(points));
        }
    }
    let mut k = Mat::default();
    let mut d = Mat::default();
    let mut rvecs: Vector<Mat> = Vector::new();
    let mut tvecs: Vector<Mat> = Vector::new();
    let size = Size::new(width as i32, height as i32);
    let (rms, model) = if settings.fisheye {
        // cv::fisheye's default criteria: 100 iterations.
        let criteria = TermCriteria::new(
            opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
            100,
            f64::EPSILON,
        )
        .map_err(cv)?;
        let rms = opencv::calib3d::calibrate(
            &object,
            &image,
            size,
            &mut k,
            &mut d,
            &mut rvecs,
            &mut tvecs,
            opencv::calib3d::Fisheye_CALIB_RECOMPUTE_EXTRINSIC
                | opencv::calib3d::Fisheye_CALIB_FIX_SKEW,
            criteria,
        )
        .map_err(cv)?;
        (rms, LensModel::KannalaBrandt)
    } else {
        // OpenCV's own default: 30 iterations.
        let criteria = TermCriteria::new(
            opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
            30,
            f64::EPSILON,
        )
        .map_err(cv)?;
        let rms = opencv::calib3d::calibrate_camera(
            &object,
            &image,
            size,
            &mut k,
            &mut d,
            &mut rvecs,
            &mut tvecs,
            if settings.radial_only {
                opencv::calib3d::CALIB_FIX_K3 | opencv::calib3d::CALIB_ZERO_TANGENT_DIST
            } else {
                0
            },
            criteria,
        )
        .map_err(cv)?;
        (rms, LensModel::BrownConrady)
    };
    let at = |m: &Mat, r: i32, c: i32| m.at_2d::<f64>(r, c).copied().map_err(cv);
    let mut distortion = [0.0; 5];
    let terms = if model == LensModel::KannalaBrandt {
        4
    } else {
        5
    };
    for (i, v) in distortion.iter_mut().enumerate().take(terms) {
        *v = *d.at::<f64>(i as i32).map_err(cv)?;
    }
    let camera = PinholeCamera {
        distortion,
        model,
        ..PinholeCamera::ideal(
            width,
            height,
            at(&k, 0, 0)?,
            at(&k, 1, 1)?,
            at(&k, 0, 2)?,
            at(&k, 1, 2)?,
        )
    };
    let mut per_view = Vec::with_capacity(used.len());
    for (k_view, &i) in used.iter().enumerate() {
        let points = views[i].as_ref().map_or(&[][..], |v| &v[..]);
        per_view.push(reprojection_rms(
            board,
            &camera,
            points,
            &rvecs.get(k_view).map_err(cv)?,
            &tvecs.get(k_view).map_err(cv)?,
        )?);
    }
    Ok((camera, rms, per_view))
}

fn reprojection_rms(
    board: &Board,
    camera: &PinholeCamera,
    points: &[Point2<f64>],
    rvec: &Mat,
    tvec: &Mat,
) -> Result<f64, CalibrateError> {
    // The camera's own projection (both lens models), the same as OpenCV's projectPoints
    // for Brown–Conrady.
    let camera_from_board = crate::apriltag::isometry_of(rvec, tvec)
        .map_err(|e| CalibrateError::OpenCv(e.to_string()))?;
    let object: Vec<nalgebra::Point3<f64>> = board
        .object_points()
        .iter()
        .map(|p| nalgebra::Point3::new(p[0], p[1], p[2]))
        .collect();
    Ok(crate::apriltag::reprojection_rms(
        camera,
        &camera_from_board,
        &object,
        points,
    ))
}

/// The RMS of view `i` under `camera`, its pose solved by PnP (for rejected views).
fn view_error(
    views: &[Option<Vec<Point2<f64>>>],
    i: usize,
    board: &Board,
    camera: &PinholeCamera,
) -> Result<f64, CalibrateError> {
    let points = views[i].as_ref().map_or(&[][..], |v| &v[..]);
    let pixels: Vector<opencv::core::Point2d> = points
        .iter()
        .map(|p| opencv::core::Point2d::new(p.x, p.y))
        .collect();
    let (pixels, k, d) = crate::apriltag::pnp_inputs(camera, pixels)
        .map_err(|e| CalibrateError::OpenCv(e.to_string()))?;
    let mut rvec = Mat::default();
    let mut tvec = Mat::default();
    opencv::calib3d::solve_pnp(
        &object_vector(board),
        &pixels,
        &k,
        &d,
        &mut rvec,
        &mut tvec,
        false,
        opencv::calib3d::SOLVEPNP_ITERATIVE,
    )
    .map_err(cv)?;
    reprojection_rms(board, camera, points, &rvec, &tvec)
}

/// The RMS reprojection error (px) of one view's corners under `camera`, the board's pose
/// solved by PnP: how well a stored calibration explains a fresh photo.
pub fn residual_under(
    corners: &[Point2<f64>],
    board: &Board,
    camera: &PinholeCamera,
) -> Result<f64, CalibrateError> {
    view_error(&[Some(corners.to_vec())], 0, board, camera)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boards_parse_and_bad_ones_say_the_form() {
        let b = Board::parse("chessboard:9x6:0.025").unwrap();
        assert_eq!((b.cols, b.rows, b.square_m), (9, 6, 0.025));
        assert_eq!(b.object_points()[10], [0.025, 0.025, 0.0]);
        for bad in [
            "charuco:9x6:0.02",
            "chessboard:9:0.02",
            "chessboard:9x6",
            "chessboard:1x6:0.02",
            "chessboard:9x6:-1",
        ] {
            let e = Board::parse(bad).unwrap_err().to_string();
            assert!(e.contains("chessboard:COLSxROWS:SQUARE_M"), "{bad}: {e}");
        }
    }
}
