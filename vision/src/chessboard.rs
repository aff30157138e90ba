//! Camera intrinsics from views of a chessboard or a ChArUco board (paper §4.1.3): OpenCV's
//! corner detection with sub-pixel refinement (ChArUco: ArUco markers, then the chessboard
//! corners between them, each named by its id, so a board seen only in part still counts), `calibrateCamera` (pinhole, Brown–Conrady k1 k2 p1 p2 k3), per-view
//! reprojection errors, rejection of views that disagree with the others, and a coverage
//! report of the image regions no corner fell in (a calibration extrapolates there).
//!
//! Owns: the board geometry, detection and the solve. Never: reads or writes files.

use nalgebra::Point2;
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;

use crate::camera::{LensModel, PinholeCamera};
use crate::features::GrayImage;

/// A calibration target: `cols` × `rows` inner (chessboard) corners, squares of `square_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Board {
    /// Inner corners along a row.
    pub cols: u32,
    /// Inner corners along a column.
    pub rows: u32,
    /// Side of a square, m.
    pub square_m: f64,
    /// Plain chessboard or ChArUco.
    pub pattern: Pattern,
}

/// What is printed in the squares.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    /// Black and white squares only: found whole or not at all.
    Chessboard,
    /// OpenCV's ChArUco layout: an ArUco marker of side `marker_m` in every white square, the
    /// top-left square black. Each corner is known by its id, so partial views are used.
    Charuco {
        /// Side of a marker, m.
        marker_m: f64,
        /// The ArUco dictionary, an entry of [`DICTIONARIES`].
        dictionary: usize,
    },
}

/// The ArUco dictionaries a ChArUco board may use: (name in the board text, OpenCV's id).
pub const DICTIONARIES: [(&str, i32); 7] = [
    ("4x4_50", opencv::aruco::DICT_4X4_50),
    ("4x4_250", opencv::aruco::DICT_4X4_250),
    ("5x5_100", opencv::aruco::DICT_5X5_100),
    ("5x5_1000", opencv::aruco::DICT_5X5_1000),
    ("6x6_250", opencv::aruco::DICT_6X6_250),
    ("7x7_1000", opencv::aruco::DICT_7X7_1000),
    ("apriltag_36h11", opencv::aruco::DICT_APRILTAG_36h11),
];

type CharucoPtr = opencv::core::Ptr<opencv::aruco::CharucoBoard>;
type DictionaryPtr = opencv::core::Ptr<opencv::aruco::Dictionary>;

/// The dictionary of a board text that names none: large enough for any board, and 5×5 bits
/// stay readable on a small printout.
const DEFAULT_DICTIONARY: usize = 3;

/// The corners of one view: their ids (row-major index into [`Board::object_points`]) and
/// pixels, in the same order.
#[derive(Debug, Clone, PartialEq)]
pub struct BoardCorners {
    /// Corner ids.
    pub ids: Vec<usize>,
    /// Corner pixels.
    pub points: Vec<Point2<f64>>,
}

impl BoardCorners {
    /// All corners of a board, in order.
    pub fn whole(points: Vec<Point2<f64>>) -> Self {
        Self {
            ids: (0..points.len()).collect(),
            points,
        }
    }

    /// The corners whose entry in `keep` is true.
    pub fn keeping(&self, keep: &[bool]) -> Self {
        let (ids, points) = self
            .ids
            .iter()
            .zip(&self.points)
            .zip(keep)
            .filter(|(_, &k)| k)
            .map(|((&id, &p), _)| (id, p))
            .unzip();
        Self { ids, points }
    }
}

/// Why a calibration could not be made.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// The board description is neither `chessboard:COLSxROWS:SQUARE_M` nor
    /// `charuco:SQUARESxSQUARES:SQUARE_M:MARKER_M[:DICTIONARY]`.
    #[error("board {0:?}: expected chessboard:COLSxROWS:SQUARE_M, e.g. chessboard:9x6:0.025 (inner corners, metres), or charuco:SQUARES_XxSQUARES_Y:SQUARE_M:MARKER_M[:DICTIONARY], e.g. charuco:10x7:0.03:0.022:5x5_1000 (squares, metres; dictionaries 4x4_50, 4x4_250, 5x5_100, 5x5_1000, 6x6_250, 7x7_1000, apriltag_36h11)")]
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
    /// Parses `chessboard:COLSxROWS:SQUARE_M` (inner corners) or
    /// `charuco:SQUARES_XxSQUARES_Y:SQUARE_M:MARKER_M[:DICTIONARY]` (squares, as OpenCV's
    /// CharucoBoard counts them).
    pub fn parse(text: &str) -> Result<Self, CalibrateError> {
        let bad = || CalibrateError::BadBoard(text.to_string());
        let parts: Vec<&str> = text.split(':').collect();
        let grid = |s: &str| -> Option<(u32, u32)> {
            let (a, b) = s.split_once('x')?;
            Some((a.parse().ok()?, b.parse().ok()?))
        };
        let length = |s: &str| -> Option<f64> {
            let v: f64 = s.parse().ok()?;
            (v > 0.0 && v < 10.0).then_some(v)
        };
        let board = match parts.as_slice() {
            ["chessboard", size, square] => {
                let (cols, rows) = grid(size).ok_or_else(bad)?;
                Self {
                    cols,
                    rows,
                    square_m: length(square).ok_or_else(bad)?,
                    pattern: Pattern::Chessboard,
                }
            }
            ["charuco", size, square, marker, rest @ ..] if rest.len() <= 1 => {
                let (squares_x, squares_y) = grid(size).ok_or_else(bad)?;
                let square_m = length(square).ok_or_else(bad)?;
                let marker_m = length(marker).ok_or_else(bad)?;
                let dictionary = match rest.first() {
                    None => DEFAULT_DICTIONARY,
                    Some(name) => DICTIONARIES
                        .iter()
                        .position(|(n, _)| n.eq_ignore_ascii_case(name))
                        .ok_or_else(bad)?,
                };
                if marker_m >= square_m || squares_x < 3 || squares_y < 3 {
                    return Err(bad());
                }
                Self {
                    cols: squares_x - 1,
                    rows: squares_y - 1,
                    square_m,
                    pattern: Pattern::Charuco {
                        marker_m,
                        dictionary,
                    },
                }
            }
            _ => return Err(bad()),
        };
        if !((2..=100).contains(&board.cols) && (2..=100).contains(&board.rows)) {
            return Err(bad());
        }
        Ok(board)
    }

    /// Fewest corners of a view worth using: the whole board for a chessboard; for ChArUco a
    /// quarter of the corners and at least 8 (fewer say little about the lens and their pose
    /// is poorly determined).
    pub fn min_corners(&self) -> usize {
        let all = (self.cols * self.rows) as usize;
        match self.pattern {
            Pattern::Chessboard => all,
            Pattern::Charuco { .. } => (all / 4).max(8).min(all),
        }
    }

    /// OpenCV's CharucoBoard of a ChArUco board and its dictionary (None for a chessboard).
    fn charuco(&self) -> Result<Option<(CharucoPtr, DictionaryPtr)>, CalibrateError> {
        let Pattern::Charuco {
            marker_m,
            dictionary,
        } = self.pattern
        else {
            return Ok(None);
        };
        let dictionary =
            opencv::aruco::get_predefined_dictionary_i32(DICTIONARIES[dictionary].1).map_err(cv)?;
        opencv::aruco::CharucoBoard::create(
            self.cols as i32 + 1,
            self.rows as i32 + 1,
            self.square_m as f32,
            marker_m as f32,
            &dictionary,
        )
        .map(|board| Some((board, dictionary)))
        .map_err(cv)
    }

    /// The printed face of a ChArUco board, `px_per_square` pixels per square, no margin
    /// (8-bit gray, rows of `(cols + 1) · px_per_square`); None for a chessboard.
    pub fn charuco_face(
        &self,
        px_per_square: u32,
    ) -> Result<Option<(u32, u32, Vec<u8>)>, CalibrateError> {
        let Some((mut board, _)) = self.charuco()? else {
            return Ok(None);
        };
        let (w, h) = (
            (self.cols + 1) * px_per_square,
            (self.rows + 1) * px_per_square,
        );
        let mut face = Mat::default();
        board
            .draw(Size::new(w as i32, h as i32), &mut face, 0, 1)
            .map_err(cv)?;
        Ok(Some((w, h, face.data_bytes().map_err(cv)?.to_vec())))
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

/// How hard [`find_corners_with`] looks for a chessboard.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Search {
    /// Every threshold and dilation OpenCV tries, at full resolution: for stored views, where
    /// a missed board is a lost view and time does not matter.
    Thorough,
    /// For frames streaming from a camera while a technician moves the board: a quick check
    /// first (`CALIB_CB_FAST_CHECK`, which makes a frame without a board cheap; without it a
    /// failed search is OpenCV's slow path), and the search on a copy at most
    /// [`LIVE_SEARCH_WIDTH`] wide, the corners then refined on the full image. A frame missed
    /// here costs nothing: the next one comes a frame period later.
    Live,
}

/// The widest image [`Search::Live`] searches at full size (a 2048×1536 frame is searched at
/// a quarter of its pixels; sub-pixel refinement still runs on all of them).
pub const LIVE_SEARCH_WIDTH: u32 = 1024;

/// The board's corners in `image`, sub-pixel refined: a chessboard's all of them (row-major as
/// [`Board::object_points`]) or none; a ChArUco board's those found, by id, when at least
/// [`Board::min_corners`]. None when the board is not (usably) seen. Searches thoroughly.
pub fn find_corners(
    image: &GrayImage<'_>,
    board: &Board,
) -> Result<Option<BoardCorners>, CalibrateError> {
    find_corners_with(image, board, Search::Thorough)
}

/// [`find_corners`] with the chosen [`Search`] (a ChArUco board is always searched the same
/// way: marker detection has no slow path of this kind).
pub fn find_corners_with(
    image: &GrayImage<'_>,
    board: &Board,
    search: Search,
) -> Result<Option<BoardCorners>, CalibrateError> {
    let mat = Mat::new_rows_cols_with_data(image.height as i32, image.width as i32, image.pixels)
        .map_err(cv)?;
    if let Some((charuco, dictionary)) = board.charuco()? {
        return find_charuco_corners(&mat, board, &charuco, &dictionary);
    }
    let size = Size::new(board.cols as i32, board.rows as i32);
    let mut flags =
        opencv::calib3d::CALIB_CB_ADAPTIVE_THRESH | opencv::calib3d::CALIB_CB_NORMALIZE_IMAGE;
    let mut scale = 1.0f32;
    let mut corners: Vector<Point2f> = Vector::new();
    let found = if search == Search::Live {
        flags |= opencv::calib3d::CALIB_CB_FAST_CHECK;
        if image.width as u32 > LIVE_SEARCH_WIDTH {
            scale = image.width as f32 / LIVE_SEARCH_WIDTH as f32;
            let small_size = Size::new(
                LIVE_SEARCH_WIDTH as i32,
                (image.height as f32 / scale).round().max(1.0) as i32,
            );
            let mut small = Mat::default();
            opencv::imgproc::resize(
                &mat,
                &mut small,
                small_size,
                0.0,
                0.0,
                opencv::imgproc::INTER_AREA,
            )
            .map_err(cv)?;
            opencv::calib3d::find_chessboard_corners(&small, size, &mut corners, flags)
                .map_err(cv)?
        } else {
            opencv::calib3d::find_chessboard_corners(&mat, size, &mut corners, flags).map_err(cv)?
        }
    } else {
        opencv::calib3d::find_chessboard_corners(&mat, size, &mut corners, flags).map_err(cv)?
    };
    if !found || corners.len() != (board.cols * board.rows) as usize {
        return Ok(None);
    }
    if scale != 1.0 {
        corners = corners
            .iter()
            .map(|p| Point2f::new(p.x * scale, p.y * scale))
            .collect();
    }
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        30,
        1e-3,
    )
    .map_err(cv)?;
    // An 11 px half-window reaches the true corner from where a 2× smaller search put it.
    opencv::imgproc::corner_sub_pix(
        &mat,
        &mut corners,
        Size::new(11, 11),
        Size::new(-1, -1),
        criteria,
    )
    .map_err(cv)?;
    Ok(Some(BoardCorners::whole(
        corners
            .iter()
            .map(|p| Point2::new(p.x as f64, p.y as f64))
            .collect(),
    )))
}

fn find_charuco_corners(
    mat: &impl opencv::core::ToInputArray,
    board: &Board,
    charuco: &CharucoPtr,
    dictionary: &DictionaryPtr,
) -> Result<Option<BoardCorners>, CalibrateError> {
    let mut parameters = opencv::aruco::DetectorParameters::create().map_err(cv)?;
    parameters.set_corner_refinement_method(opencv::aruco::CORNER_REFINE_SUBPIX);
    let mut marker_corners: Vector<Vector<Point2f>> = Vector::new();
    let mut marker_ids: Vector<i32> = Vector::new();
    let mut rejected: Vector<Vector<Point2f>> = Vector::new();
    opencv::aruco::detect_markers(
        mat,
        dictionary,
        &mut marker_corners,
        &mut marker_ids,
        &parameters,
        &mut rejected,
    )
    .map_err(cv)?;
    if marker_ids.is_empty() {
        return Ok(None);
    }
    let mut corners: Vector<Point2f> = Vector::new();
    let mut ids: Vector<i32> = Vector::new();
    // Without a camera matrix OpenCV interpolates each corner from its neighbouring markers'
    // local homography, then refines it with cornerSubPix; 2 markers must agree on a corner.
    opencv::aruco::interpolate_corners_charuco(
        &marker_corners,
        &marker_ids,
        mat,
        charuco,
        &mut corners,
        &mut ids,
        &Mat::default(),
        &Mat::default(),
        2,
    )
    .map_err(cv)?;
    let found = BoardCorners {
        ids: ids.iter().map(|i| i.max(0) as usize).collect(),
        points: refine_charuco_corners(mat, board, &corners)?,
    };
    let BoardCorners { ids, points } =
        found.keeping(&consistent_corners(&found, board.cols as usize));
    let rows_seen = ids.iter().map(|i| i / board.cols as usize);
    let cols_seen = ids.iter().map(|i| i % board.cols as usize);
    let spans = |v: &mut dyn Iterator<Item = usize>| {
        let (lo, hi) = v.fold((usize::MAX, 0), |(lo, hi), x| (lo.min(x), hi.max(x)));
        hi > lo
    };
    if ids.len() < board.min_corners()
        || !spans(&mut rows_seen.clone())
        || !spans(&mut cols_seen.clone())
    {
        return Ok(None);
    }
    Ok(Some(BoardCorners { ids, points }))
}

/// Which corners (a mask in their order) sit where their grid neighbours say they should: each
/// is predicted from every pair of neighbours along a row, column or diagonal (the pair's
/// midpoint, or the extrapolation of two on one side) and kept when the median prediction is
/// within 1 px or 6 % of a square. OpenCV 4.6's ChArUco interpolation puts the odd corner pixels off; one such
/// corner in a view drags its whole solve. A corner no neighbours can check is dropped too.
fn consistent_corners(corners: &BoardCorners, cols: usize) -> Vec<bool> {
    let at: std::collections::HashMap<(i64, i64), Point2<f64>> = corners
        .ids
        .iter()
        .zip(&corners.points)
        .map(|(&id, &p)| (((id / cols) as i64, (id % cols) as i64), p))
        .collect();
    let get = |r: i64, c: i64| {
        if c < 0 || c >= cols as i64 {
            None
        } else {
            at.get(&(r, c)).copied()
        }
    };
    let mut keep = Vec::with_capacity(corners.ids.len());
    for (&id, &p) in corners.ids.iter().zip(&corners.points) {
        let (r, c) = ((id / cols) as i64, (id % cols) as i64);
        let mut errors = Vec::new();
        let mut square_px = f64::MAX;
        for (dr, dc) in [(0, 1), (1, 0), (1, 1), (1, -1)] {
            let (ahead, behind) = (get(r + dr, c + dc), get(r - dr, c - dc));
            for q in [ahead, behind].into_iter().flatten() {
                if dr == 0 || dc == 0 {
                    square_px = square_px.min((q - p).norm());
                }
            }
            if let (Some(a), Some(b)) = (ahead, behind) {
                errors.push((p - nalgebra::center(&a, &b)).norm());
            }
            for (n1, n2) in [
                (ahead, get(r + 2 * dr, c + 2 * dc)),
                (behind, get(r - 2 * dr, c - 2 * dc)),
            ] {
                if let (Some(n1), Some(n2)) = (n1, n2) {
                    errors.push((p - (n1 + (n1 - n2))).norm());
                }
            }
        }
        errors.sort_by(f64::total_cmp);
        let limit = (0.06 * square_px).max(1.0);
        keep.push(errors.get(errors.len() / 2).is_some_and(|&e| e <= limit));
    }
    keep
}

/// Refines interpolated ChArUco corners with our own cornerSubPix, each in a window that stays
/// inside its two squares (clear of the markers): OpenCV before 4.13 returns them shifted by
/// +0.5 px (opencv/opencv#25539) and sometimes a few pixels off (opencv_contrib#3301);
/// refining from there converges to the saddle point itself, whatever the version.
fn refine_charuco_corners(
    mat: &impl opencv::core::ToInputArray,
    board: &Board,
    corners: &Vector<Point2f>,
) -> Result<Vec<Point2<f64>>, CalibrateError> {
    let Pattern::Charuco { marker_m, .. } = board.pattern else {
        return Ok(Vec::new());
    };
    let clear = (1.0 - marker_m / board.square_m) / 2.0;
    let all: Vec<Point2f> = corners.iter().collect();
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        30,
        1e-3,
    )
    .map_err(cv)?;
    let mut refined = Vec::with_capacity(all.len());
    for (k, p) in all.iter().enumerate() {
        // The nearest other corner is about a square away in the image.
        let square_px = all
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != k)
            .map(|(_, q)| ((q.x - p.x).powi(2) + (q.y - p.y).powi(2)).sqrt())
            .fold(f32::MAX, f32::min);
        let half = ((square_px as f64 * clear * 0.8).floor() as i32).clamp(2, 5);
        let mut one: Vector<Point2f> = Vector::from_iter([*p]);
        opencv::imgproc::corner_sub_pix(
            mat,
            &mut one,
            Size::new(half, half),
            Size::new(-1, -1),
            criteria,
        )
        .map_err(cv)?;
        let q = one.get(0).map_err(cv)?;
        refined.push(Point2::new(q.x as f64, q.y as f64));
    }
    Ok(refined)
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
    /// ChArUco corners dropped for disagreeing with the solve (a chessboard's: always 0).
    pub corners_rejected: usize,
}

/// Solves the camera of `width`×`height` from the corners found per view (None where the
/// board was not found).
pub fn calibrate(
    views: &[Option<BoardCorners>],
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
    let (views, corners_rejected) =
        drop_outlier_corners(views, &found, board, width, height, settings)?;
    let views = &views[..];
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
        let (camera, rms, errors) = solve(views, &used, board, width, height, settings)?;
        let per_view: Vec<f64> = errors.iter().map(|e| self::rms(e)).collect();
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
                    for p in views[i].iter().flat_map(|v| &v.points) {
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
                    corners_rejected,
                });
            }
        }
    }
}

fn rms(errors: &[f64]) -> f64 {
    (errors.iter().map(|e| e * e).sum::<f64>() / errors.len().max(1) as f64).sqrt()
}

/// ChArUco views without their outlier corners: solved on all views, corners whose error
/// exceeds 4× the overall RMS (and 1 px) are dropped, a view left with fewer than
/// [`Board::min_corners`] is dropped, and again until none is (at most 3 rounds). A chessboard
/// is found whole or not at all, its views are returned as they are.
fn drop_outlier_corners(
    views: &[Option<BoardCorners>],
    found: &[usize],
    board: &Board,
    width: u32,
    height: u32,
    settings: &CalibrateSettings,
) -> Result<(Vec<Option<BoardCorners>>, usize), CalibrateError> {
    let mut views = views.to_vec();
    let mut dropped = 0;
    if board.pattern == Pattern::Chessboard {
        return Ok((views, dropped));
    }
    let mut used = found.to_vec();
    for _ in 0..3 {
        let (_, overall, errors) = solve(&views, &used, board, width, height, settings)?;
        let limit = (4.0 * overall).max(1.0);
        let mut changed = false;
        for (k, &i) in used.iter().enumerate() {
            let Some(corners) = views[i].take() else {
                continue;
            };
            let keep: Vec<bool> = errors[k].iter().map(|&e| e <= limit).collect();
            let kept = keep.iter().filter(|&&k| k).count();
            changed |= kept < keep.len();
            dropped += keep.len() - kept;
            views[i] = (kept >= board.min_corners()).then(|| corners.keeping(&keep));
        }
        used.retain(|&i| views[i].is_some());
        if !changed || used.len() < settings.min_views {
            break;
        }
    }
    Ok((views, dropped))
}

/// The board points of `ids`.
fn object_vector(board: &Board, ids: &[usize]) -> Vector<Point3f> {
    let all = board.object_points();
    ids.iter()
        .filter_map(|&i| all.get(i))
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
    views: &[Option<BoardCorners>],
    used: &[usize],
    board: &Board,
    width: u32,
    height: u32,
    settings: &CalibrateSettings,
) -> Result<(PinholeCamera, f64, Vec<Vec<f64>>), CalibrateError> {
    let mut object: Vector<Vector<Point3f>> = Vector::new();
    let mut image: Vector<Vector<Point2f>> = Vector::new();
    for &i in used {
        if let Some(corners) = &views[i] {
            object.push(object_vector(board, &corners.ids));
            image.push(image_vector(&corners.points));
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
        let Some(corners) = &views[i] else {
            continue;
        };
        per_view.push(corner_errors(
            board,
            &camera,
            corners,
            &rvecs.get(k_view).map_err(cv)?,
            &tvecs.get(k_view).map_err(cv)?,
        )?);
    }
    Ok((camera, rms, per_view))
}

/// Each corner's reprojection error, px.
fn corner_errors(
    board: &Board,
    camera: &PinholeCamera,
    corners: &BoardCorners,
    rvec: &Mat,
    tvec: &Mat,
) -> Result<Vec<f64>, CalibrateError> {
    // The camera's own projection (both lens models), the same as OpenCV's projectPoints
    // for Brown–Conrady.
    let camera_from_board = crate::apriltag::isometry_of(rvec, tvec)
        .map_err(|e| CalibrateError::OpenCv(e.to_string()))?;
    let all = board.object_points();
    let object: Vec<nalgebra::Point3<f64>> = corners
        .ids
        .iter()
        .filter_map(|&i| all.get(i))
        .map(|p| nalgebra::Point3::new(p[0], p[1], p[2]))
        .collect();
    Ok(object
        .iter()
        .zip(&corners.points)
        .map(|(o, uv)| {
            camera
                .project(&(camera_from_board * o))
                .map_or(1.0e3, |q| (q - uv).norm())
        })
        .collect())
}

/// The RMS of view `i` under `camera`, its pose solved by PnP (for rejected views).
fn view_error(
    views: &[Option<BoardCorners>],
    i: usize,
    board: &Board,
    camera: &PinholeCamera,
) -> Result<f64, CalibrateError> {
    let Some(corners) = &views[i] else {
        return Ok(f64::NAN);
    };
    let pixels: Vector<opencv::core::Point2d> = corners
        .points
        .iter()
        .map(|p| opencv::core::Point2d::new(p.x, p.y))
        .collect();
    let (pixels, k, d) = crate::apriltag::pnp_inputs(camera, pixels)
        .map_err(|e| CalibrateError::OpenCv(e.to_string()))?;
    let mut rvec = Mat::default();
    let mut tvec = Mat::default();
    opencv::calib3d::solve_pnp(
        &object_vector(board, &corners.ids),
        &pixels,
        &k,
        &d,
        &mut rvec,
        &mut tvec,
        false,
        opencv::calib3d::SOLVEPNP_ITERATIVE,
    )
    .map_err(cv)?;
    Ok(rms(&corner_errors(board, camera, corners, &rvec, &tvec)?))
}

/// The RMS reprojection error (px) of one view's corners under `camera`, the board's pose
/// solved by PnP: how well a stored calibration explains a fresh photo.
pub fn residual_under(
    corners: &BoardCorners,
    board: &Board,
    camera: &PinholeCamera,
) -> Result<f64, CalibrateError> {
    view_error(&[Some(corners.clone())], 0, board, camera)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boards_parse_and_bad_ones_say_the_form() {
        let b = Board::parse("chessboard:9x6:0.025").unwrap();
        assert_eq!((b.cols, b.rows, b.square_m), (9, 6, 0.025));
        assert_eq!(b.object_points()[10], [0.025, 0.025, 0.0]);
        let c = Board::parse("charuco:10x7:0.03:0.022").unwrap();
        assert_eq!((c.cols, c.rows, c.min_corners()), (9, 6, 13));
        assert_eq!(
            c.pattern,
            Pattern::Charuco {
                marker_m: 0.022,
                dictionary: DEFAULT_DICTIONARY
            }
        );
        let d = Board::parse("charuco:5x5:0.04:0.03:4X4_50").unwrap();
        assert_eq!((d.cols, d.min_corners()), (4, 8));
        for bad in [
            "charuco:9x6:0.02",
            "charuco:9x6:0.02:0.03",
            "charuco:9x6:0.03:0.02:9x9_1",
            "charuco:2x6:0.03:0.02",
            "chessboard:9x6:0.02:1",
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
