//! `evsbox calibrate rgb-intrinsics --images DIR --board chessboard:COLSxROWS:SQUARE_M [--out
//! DIR] [--force] [--json]`: the RGB camera's intrinsics from photos of a chessboard, written
//! as versioned files into the calibration directory — `rgb_intrinsics.json` (what the
//! daemons read), `rgb_intrinsics.yaml` (OpenCV FileStorage: `camera_matrix`,
//! `distortion_coefficients`) and `rgb_intrinsics.report.json` (every input view with its
//! residual, used or rejected, and the coverage) — each written atomically. A calibration
//! with a lower RMS already there is not replaced without `--force`.
//!
//! Owns: reading the photos and writing the files. Never: the solve (`evsbox_vision::chessboard`).

pub mod extrinsics;
pub mod live;
pub mod register;
pub mod sync_check;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::Serialize;

use evsbox_vision::calibration::{IntrinsicsFile, CALIBRATION_VERSION};
use evsbox_vision::camera::LensModel;
use evsbox_vision::chessboard::{
    calibrate, find_corners, Board, BoardCorners, CalibrateSettings, Calibration,
};
use evsbox_vision::features::GrayImage;

/// What `--json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct IntrinsicsResult {
    /// Focal length x, px.
    pub fx: f64,
    /// Focal length y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// Lens model: "pinhole" (Brown–Conrady) or "fisheye" (Kannala–Brandt).
    pub model: String,
    /// k1 k2 p1 p2 k3 (pinhole) or k1 k2 k3 k4 0 (fisheye).
    pub dist: [f64; 5],
    /// RMS reprojection error over the views used, px.
    pub rms_px: f64,
    /// Views used.
    pub views_used: usize,
    /// Views with the board, rejected as outliers (file names).
    pub views_rejected: Vec<String>,
    /// Views in which the whole board was not found (file names).
    pub views_without_board: Vec<String>,
    /// Coverage cells (row, column of a 4×4 grid) without a corner: the calibration
    /// extrapolates there.
    pub empty_cells: Vec<(usize, usize)>,
    /// Files written (empty when an existing better calibration was kept).
    pub written: Vec<String>,
}

#[derive(Serialize)]
struct ViewReport {
    file: String,
    board_found: bool,
    rms_px: Option<f64>,
    used: bool,
}

#[derive(Serialize)]
struct Report<'a> {
    version: u32,
    command: &'a str,
    board: String,
    width: u32,
    height: u32,
    rms_px: f64,
    views: Vec<ViewReport>,
    empty_cells: &'a [(usize, usize)],
    coverage_cells: usize,
}

fn read_gray(path: &Path) -> anyhow::Result<(u32, u32, Vec<u8>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let gray = evsbox_vision::image_codec::decode_gray(&bytes)
        .with_context(|| format!("{}: not a JPEG or PNG that can be read", path.display()))?;
    Ok((gray.width, gray.height, gray.pixels))
}

/// The image files of `dir` (PNG, JPEG), sorted by name.
fn images_in(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("{}: no PNG or JPEG images", dir.display());
    }
    Ok(files)
}

/// Writes `bytes` to `path` atomically (`evsbox_dataset::durable`).
fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    evsbox_dataset::durable::write_atomic(path, bytes)
        .with_context(|| format!("writing {}", path.display()))
}

/// One entry of an OpenCV FileStorage file.
pub(crate) enum StorageEntry<'a> {
    /// A string.
    Text(&'a str, &'a str),
    /// An integer.
    Int(&'a str, i32),
    /// A real number.
    Real(&'a str, f64),
    /// A `rows` × `cols` matrix of doubles, row-major.
    Matrix(&'a str, usize, usize, &'a [f64]),
}

/// `entries` as an OpenCV FileStorage YAML document, written by OpenCV's own FileStorage
/// (in memory), so that `cv::FileStorage` and every OpenCV binding read it back.
pub(crate) fn opencv_storage_yaml(entries: &[StorageEntry<'_>]) -> anyhow::Result<String> {
    use opencv::core::{FileStorage, FileStorageTrait, FileStorage_Mode, Mat};
    let flags = FileStorage_Mode::WRITE as i32
        | FileStorage_Mode::MEMORY as i32
        | FileStorage_Mode::FORMAT_YAML as i32;
    let mut storage = FileStorage::new(".yaml", flags, "")?;
    for entry in entries {
        match *entry {
            StorageEntry::Text(name, value) => opencv::core::write_str(&mut storage, name, value)?,
            StorageEntry::Int(name, value) => opencv::core::write_i32(&mut storage, name, value)?,
            StorageEntry::Real(name, value) => opencv::core::write_f64(&mut storage, name, value)?,
            StorageEntry::Matrix(name, rows, cols, data) => {
                let mat = Mat::new_rows_cols_with_data(rows as i32, cols as i32, data)?;
                opencv::core::write_mat(&mut storage, name, &mat)?
            }
        }
    }
    Ok(storage.release_and_get_string()?)
}

/// The OpenCV FileStorage YAML of a camera: `camera_matrix`, `distortion_coefficients` (four
/// for cv::fisheye, five for the default model), the image size and the RMS.
pub fn opencv_yaml(calibration: &Calibration) -> anyhow::Result<String> {
    let c = &calibration.camera;
    let (model, terms) = match c.model {
        LensModel::KannalaBrandt => ("fisheye", 4),
        LensModel::BrownConrady => ("pinhole", 5),
    };
    let k = [c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0];
    opencv_storage_yaml(&[
        StorageEntry::Text("model", model),
        StorageEntry::Int("image_width", c.width as i32),
        StorageEntry::Int("image_height", c.height as i32),
        StorageEntry::Matrix("camera_matrix", 3, 3, &k),
        StorageEntry::Matrix("distortion_coefficients", 1, terms, &c.distortion[..terms]),
        StorageEntry::Real("rms_px", calibration.rms_px),
    ])
}

/// Runs `evsbox calibrate rgb-intrinsics`.
pub fn rgb_intrinsics(
    images: &Path,
    board_text: &str,
    model: LensModel,
    out: &Path,
    force: bool,
) -> anyhow::Result<IntrinsicsResult> {
    let board = Board::parse(board_text)?;
    let files = images_in(images)?;
    let mut views = Vec::with_capacity(files.len());
    let mut size: Option<(u32, u32)> = None;
    for (k, file) in files.iter().enumerate() {
        let (w, h, gray) = read_gray(file)?;
        match size {
            None => size = Some((w, h)),
            Some(s) if s != (w, h) => bail!(
                "{}: {w}×{h}, but the first image is {}×{}: calibrate one camera at one resolution",
                file.display(),
                s.0,
                s.1
            ),
            _ => {}
        }
        let image = GrayImage::new(w as usize, h as usize, &gray)?;
        let corners = find_corners(&image, &board)?;
        eprintln!(
            "evsbox calibrate: {}/{} {}: {}",
            k + 1,
            files.len(),
            file.file_name().and_then(|n| n.to_str()).unwrap_or("?"),
            found_in_words(&corners, &board)
        );
        views.push(corners);
    }
    let (width, height) = size.unwrap_or((0, 0));
    let names: Vec<String> = files
        .iter()
        .map(|f| {
            f.file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("?")
                .to_string()
        })
        .collect();
    let inputs = format!("photos in {}", images.display());
    solve_and_write(
        &views,
        &names,
        &board,
        board_text,
        width,
        height,
        out,
        force,
        Target::Rgb,
        model,
        &inputs,
    )
}

/// Which camera a calibration is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// The RGB camera (`rgb_intrinsics.*`).
    Rgb,
    /// The event camera (`event_intrinsics.*`).
    Event,
}

impl Target {
    fn stem(self) -> &'static str {
        match self {
            Self::Rgb => "rgb_intrinsics",
            Self::Event => "event_intrinsics",
        }
    }
}

/// Solves from the corners of each view and writes the three files, unless a better
/// calibration of the same camera is there and `force` is off.
#[allow(clippy::too_many_arguments)]
pub fn solve_and_write(
    views: &[Option<BoardCorners>],
    names: &[String],
    board: &Board,
    board_text: &str,
    width: u32,
    height: u32,
    out: &Path,
    force: bool,
    target: Target,
    model: LensModel,
    inputs: &str,
) -> anyhow::Result<IntrinsicsResult> {
    let settings = CalibrateSettings {
        // The event camera's blinking-pixel corners are noisier than photos' (binary
        // frames): k3 and the tangential terms would fit that noise.
        radial_only: target == Target::Event,
        fisheye: model == LensModel::KannalaBrandt,
        ..CalibrateSettings::default()
    };
    let calibration = calibrate(views, board, width, height, &settings)?;
    let name = |i: usize| names[i].clone();
    let c = calibration.camera;
    let mut result = IntrinsicsResult {
        fx: c.fx,
        fy: c.fy,
        cx: c.cx,
        cy: c.cy,
        model: match c.model {
            LensModel::BrownConrady => "pinhole".into(),
            LensModel::KannalaBrandt => "fisheye".into(),
        },
        dist: c.distortion,
        rms_px: calibration.rms_px,
        views_used: calibration.used.len(),
        views_rejected: calibration.rejected.iter().map(|&i| name(i)).collect(),
        views_without_board: (0..views.len())
            .filter(|&i| views[i].is_none())
            .map(name)
            .collect(),
        empty_cells: calibration.empty_cells.clone(),
        written: Vec::new(),
    };
    let stem = target.stem();
    let json_path = out.join(format!("{stem}.json"));
    if let Ok(text) = std::fs::read_to_string(&json_path) {
        if let Ok(existing) = serde_json::from_str::<IntrinsicsFile>(&text) {
            let same_camera = (existing.camera.width, existing.camera.height) == (width, height);
            if same_camera
                && existing.rms_px > 0.0
                && existing.rms_px < calibration.rms_px
                && !force
            {
                eprintln!(
                    "evsbox calibrate: kept {} (RMS {:.3} px beats this one's {:.3} px); pass --force to replace it",
                    json_path.display(),
                    existing.rms_px,
                    calibration.rms_px
                );
                return Ok(result);
            }
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let command = format!("evsbox calibrate {}", stem.replace('_', "-"));
    let file = IntrinsicsFile {
        version: CALIBRATION_VERSION,
        camera: c,
        rms_px: calibration.rms_px,
        source: format!(
            "{command}: {} of {} views of {board_text}, {inputs}",
            calibration.used.len(),
            views.len(),
        ),
    };
    write_atomic(&json_path, serde_json::to_string_pretty(&file)?.as_bytes())?;
    let yaml_path = out.join(format!("{stem}.yaml"));
    write_atomic(&yaml_path, opencv_yaml(&calibration)?.as_bytes())?;
    let report = Report {
        version: CALIBRATION_VERSION,
        command: &command,
        board: board_text.to_string(),
        width,
        height,
        rms_px: calibration.rms_px,
        views: (0..views.len())
            .map(|i| ViewReport {
                file: names[i].clone(),
                board_found: views[i].is_some(),
                rms_px: calibration.view_rms_px[i],
                used: calibration.used.contains(&i),
            })
            .collect(),
        empty_cells: &calibration.empty_cells,
        coverage_cells: calibration.cells,
    };
    let report_path = out.join(format!("{stem}.report.json"));
    write_atomic(
        &report_path,
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    result.written = [json_path, yaml_path, report_path]
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    Ok(result)
}

/// What `evsbox calibrate verify` found.
#[derive(Debug, Clone, Serialize)]
pub struct VerifyResult {
    /// "ok" or "recalibrate".
    pub verdict: String,
    /// Why, in words.
    pub reason: String,
    /// RMS the stored calibration was made with, px.
    pub stored_rms_px: f64,
    /// Median RMS of the fresh views under the stored calibration, px.
    pub median_rms_px: f64,
    /// Each fresh view: file and RMS (None without a board).
    pub views: Vec<(String, Option<f64>)>,
}

/// Runs `evsbox calibrate verify --images DIR`: the fresh photos' corners are explained by the
/// stored RGB intrinsics in `calibration` (board pose by PnP per photo); the calibration still
/// holds when their median RMS stays within twice the RMS it was made with (at least 0.5 px).
pub fn verify(images: &Path, board_text: &str, calibration: &Path) -> anyhow::Result<VerifyResult> {
    let board = Board::parse(board_text)?;
    let stored = read_intrinsics(calibration, Target::Rgb)?;
    let mut views = Vec::new();
    for file in images_in(images)? {
        let (w, h, gray) = read_gray(&file)?;
        let name = file
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("?")
            .to_string();
        if (w, h) != (stored.camera.width, stored.camera.height) {
            bail!(
                "{name}: {w}×{h}, the calibration is for {}×{}",
                stored.camera.width,
                stored.camera.height
            );
        }
        let corners = find_corners(&GrayImage::new(w as usize, h as usize, &gray)?, &board)?;
        views.push((name, corners));
    }
    judge(
        views,
        &board,
        &stored,
        Target::Rgb,
        &images.display().to_string(),
    )
}

/// Runs `evsbox calibrate verify --raw FILE`: the same check of the stored event-camera
/// intrinsics on a fresh recording of the blinking pattern (blinking-pixel frames per
/// `window_ms`, as `event-intrinsics` makes them).
pub fn verify_event(
    raw: &Path,
    board_text: &str,
    window_ms: u64,
    calibration: &Path,
) -> anyhow::Result<VerifyResult> {
    let board = Board::parse(board_text)?;
    let stored = read_intrinsics(calibration, Target::Event)?;
    let (w, h, found) = event_board_views(raw, &board, window_ms)?;
    if (w, h) != (stored.camera.width, stored.camera.height) {
        bail!(
            "{}: {w}×{h} events, the calibration is for {}×{}",
            raw.display(),
            stored.camera.width,
            stored.camera.height
        );
    }
    let views = found
        .into_iter()
        .map(|(start, corners)| (format!("{:.2} s", start as f64 / 1e6), corners))
        .collect();
    judge(
        views,
        &board,
        &stored,
        Target::Event,
        &raw.display().to_string(),
    )
}

/// The stored intrinsics of `target` (refused when newer than this build reads).
fn read_intrinsics(calibration: &Path, target: Target) -> anyhow::Result<IntrinsicsFile> {
    let (file, command) = match target {
        Target::Rgb => (evsbox_vision::calibration::RGB_INTRINSICS, "rgb-intrinsics"),
        Target::Event => (
            evsbox_vision::calibration::EVENT_INTRINSICS,
            "event-intrinsics",
        ),
    };
    extrinsics::read_intrinsics(calibration, file, command)
}

/// How far a fresh calibration's fx, fy (of themselves) or cx, cy (of the image side) may sit
/// from the stored one: three times what the tests measure a calibration's own error to be.
const MAX_DRIFT: f64 = 0.015;

/// The verdict on fresh views (name, corners) under a stored calibration: their reprojection
/// error under it and, with 5 views or more, the calibration they give on their own.
fn judge(
    views: Vec<(String, Option<BoardCorners>)>,
    board: &Board,
    stored: &IntrinsicsFile,
    target: Target,
    source: &str,
) -> anyhow::Result<VerifyResult> {
    // Per-view PnP absorbs a change of focal length in the board's distance (nearly frontal
    // views), so with enough views the fresh ones are also calibrated on their own and
    // compared term by term.
    let corners: Vec<Option<BoardCorners>> = views.iter().map(|(_, c)| c.clone()).collect();
    let settings = CalibrateSettings {
        radial_only: target == Target::Event,
        fisheye: stored.camera.model == LensModel::KannalaBrandt,
        ..CalibrateSettings::default()
    };
    let (w, h) = (stored.camera.width, stored.camera.height);
    let drift = match calibrate(&corners, board, w, h, &settings) {
        Ok(fresh) => {
            let (a, b) = (&fresh.camera, &stored.camera);
            let terms = [
                ("fx", (a.fx - b.fx) / b.fx),
                ("fy", (a.fy - b.fy) / b.fy),
                ("cx", (a.cx - b.cx) / w as f64),
                ("cy", (a.cy - b.cy) / h as f64),
            ];
            terms
                .iter()
                .filter(|(_, d)| d.abs() > MAX_DRIFT)
                .map(|(name, d)| format!("{name} moved {:+.1} %", d * 100.0))
                .collect::<Vec<_>>()
        }
        Err(_) => Vec::new(),
    };
    let mut judged = Vec::with_capacity(views.len());
    let mut errors = Vec::new();
    for (name, corners) in views {
        let rms = match corners {
            Some(c) => Some(evsbox_vision::chessboard::residual_under(
                &c,
                board,
                &stored.camera,
            )?),
            None => None,
        };
        errors.extend(rms);
        judged.push((name, rms));
    }
    if errors.is_empty() {
        bail!("the board was found in none of the views of {source}");
    }
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    let limit = (2.0 * stored.rms_px).max(0.5);
    let again = format!(
        "run evsbox calibrate {} again",
        target.stem().replace('_', "-")
    );
    let (verdict, reason) = if !drift.is_empty() {
        (
            "recalibrate",
            format!(
                "the fresh views calibrate to a different camera: {} (more than {:.1} %) — the lens or its focus moved; {again}",
                drift.join(", "),
                MAX_DRIFT * 100.0
            ),
        )
    } else if median <= limit {
        (
            "ok",
            format!(
                "the fresh views fit the calibration: median {median:.3} px within {limit:.3} px"
            ),
        )
    } else {
        ("recalibrate", format!("the fresh views fit the calibration badly: median {median:.3} px over {limit:.3} px (twice its own {:.3} px); the lens or its focus moved — {again}", stored.rms_px))
    };
    Ok(VerifyResult {
        verdict: verdict.into(),
        reason,
        stored_rms_px: stored.rms_px,
        median_rms_px: median,
        views: judged,
    })
}

/// The technician's summary.
pub fn render(result: &IntrinsicsResult) -> String {
    let d = result.dist;
    let distortion = if result.model == "fisheye" {
        format!(
            "fisheye k1 {:.4} k2 {:.4} k3 {:.4} k4 {:.4}",
            d[0], d[1], d[2], d[3]
        )
    } else {
        format!(
            "distortion k1 {:.4} k2 {:.4} p1 {:.5} p2 {:.5} k3 {:.4}",
            d[0], d[1], d[2], d[3], d[4]
        )
    };
    let mut s = format!(
        "fx {:.2}  fy {:.2}  cx {:.2}  cy {:.2} px; {distortion}\nRMS {:.3} px over {} views",
        result.fx, result.fy, result.cx, result.cy, result.rms_px, result.views_used
    );
    if !result.views_rejected.is_empty() {
        s.push_str(&format!(
            "; rejected (disagree with the others): {}",
            result.views_rejected.join(", ")
        ));
    }
    if !result.views_without_board.is_empty() {
        s.push_str(&format!(
            "; no whole board in: {}",
            result.views_without_board.join(", ")
        ));
    }
    s.push('\n');
    if result.rms_px > 1.0 {
        s.push_str(
            "RMS above 1 px: check the board is flat and the photos sharp, then take them again.\n",
        );
    }
    if !result.empty_cells.is_empty() {
        s.push_str(&format!(
            "No corner in {} of 16 image regions (row, column): {:?} — add photos with the board there.\n",
            result.empty_cells.len(),
            result.empty_cells
        ));
    }
    if result.written.is_empty() {
        s.push_str("Nothing written: the existing calibration is better (--force replaces it).\n");
    } else {
        s.push_str(&format!("Written: {}\n", result.written.join(", ")));
    }
    s
}

/// The blinking pattern for `event-intrinsics`, as a self-contained HTML page to show full
/// screen on a laptop or tablet: the board of `board` (its squares as large as the screen
/// allows, on a white margin) whose black squares turn white and back at `hz`, so that an event
/// camera sees both polarities at exactly the black squares and nowhere else.
///
/// A ChArUco board's face (markers included) is embedded as a PNG and blinks as a whole.
pub fn pattern_page(board: &Board, hz: f64) -> anyhow::Result<String> {
    if let Some((w, h, face)) = board.charuco_face(60)? {
        return charuco_page(board, w, h, &face, hz);
    }
    Ok(chessboard_page(board, hz))
}

fn charuco_page(board: &Board, w: u32, h: u32, face: &[u8], hz: f64) -> anyhow::Result<String> {
    use base64::Engine as _;
    let mut png_bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut png_bytes, w, h);
        encoder.set_color(png::ColorType::Grayscale);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.write_header()?.write_image_data(face)?;
    }
    let data = base64::engine::general_purpose::STANDARD.encode(&png_bytes);
    let half_period_ms = (500.0 / hz).round() as u64;
    Ok(format!(
        r#"<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>evsbox ChArUco pattern {sx}x{sy}</title>
<style>html,body{{margin:0;height:100%;background:#fff;overflow:hidden;display:flex;align-items:center;justify-content:center}}
img{{max-width:calc(100vw * {sx} / ({sx} + 2));max-height:calc(100vh * {sy} / ({sy} + 2));image-rendering:pixelated}}
#hint{{position:fixed;bottom:4px;left:4px;font:12px sans-serif;color:#888}}</style></head>
<body><img id="face" alt="ChArUco board" src="data:image/png;base64,{data}">
<div id="hint">evsbox calibrate: ChArUco {sx}x{sy} squares, blinking at {hz} Hz. Click for full screen; measure one square's and one marker's side and pass them in the board (charuco:{sx}x{sy}:SQUARE_M:MARKER_M).</div>
<script>
const face = document.getElementById('face');
document.body.addEventListener('click', () => document.documentElement.requestFullscreen && document.documentElement.requestFullscreen());
setInterval(() => {{ face.style.visibility = face.style.visibility === 'hidden' ? 'visible' : 'hidden'; }}, {half_period_ms});
</script></body></html>
"#,
        sx = board.cols + 1,
        sy = board.rows + 1,
    ))
}

fn chessboard_page(board: &Board, hz: f64) -> String {
    let (squares_x, squares_y) = (board.cols + 1, board.rows + 1);
    let half_period_ms = (500.0 / hz).round() as u64;
    format!(
        r#"<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>evsbox calibration pattern {cols}x{rows}</title>
<style>html,body{{margin:0;height:100%;background:#fff;overflow:hidden}}canvas{{display:block}}
#hint{{position:fixed;bottom:4px;left:4px;font:12px sans-serif;color:#888}}</style></head>
<body><canvas id="board"></canvas>
<div id="hint">evsbox calibrate event-intrinsics: {cols}x{rows} inner corners, black squares blink at {hz} Hz. Click for full screen; keep the screen at full brightness, measure one square's side and pass it as the board's SQUARE_M.</div>
<script>
const SX = {squares_x}, SY = {squares_y}, HALF_PERIOD_MS = {half_period_ms};
const canvas = document.getElementById('board');
const ctx = canvas.getContext('2d');
let dark = true;
function draw() {{
  canvas.width = window.innerWidth; canvas.height = window.innerHeight;
  const side = Math.floor(Math.min(canvas.width / (SX + 2), canvas.height / (SY + 2)));
  const x0 = Math.floor((canvas.width - side * SX) / 2), y0 = Math.floor((canvas.height - side * SY) / 2);
  ctx.fillStyle = '#fff'; ctx.fillRect(0, 0, canvas.width, canvas.height);
  ctx.fillStyle = dark ? '#000' : '#fff';
  for (let j = 0; j < SY; j++) for (let i = 0; i < SX; i++)
    if ((i + j) % 2 === 0) ctx.fillRect(x0 + i * side, y0 + j * side, side, side);
}}
window.addEventListener('resize', draw);
canvas.addEventListener('click', () => document.documentElement.requestFullscreen && document.documentElement.requestFullscreen());
setInterval(() => {{ dark = !dark; draw(); }}, HALF_PERIOD_MS);
draw();
</script></body></html>
"#,
        cols = board.cols,
        rows = board.rows,
    )
}

/// The blinking AprilTag 36h11 `id` for `extrinsics`, as a self-contained HTML page: the tag
/// as large as the screen allows on a white margin, its black cells turning white and back at
/// `hz` (the event camera sees it blink, the RGB camera sees it in the dark phase).
pub fn tag_page(id: u32, hz: f64) -> anyhow::Result<String> {
    let cells = evsbox_vision::apriltag::tag_cells(id)?;
    let rows: Vec<String> = cells
        .iter()
        .map(|row| {
            let bits: String = row.iter().map(|&b| if b { '1' } else { '0' }).collect();
            format!("'{bits}'")
        })
        .collect();
    let half_period_ms = (500.0 / hz).round() as u64;
    Ok(format!(
        r#"<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>evsbox tag36h11 {id}</title>
<style>html,body{{margin:0;height:100%;background:#fff;overflow:hidden}}canvas{{display:block}}
#hint{{position:fixed;bottom:4px;left:4px;font:12px sans-serif;color:#888}}</style></head>
<body><canvas id="tag"></canvas>
<div id="hint">evsbox calibrate extrinsics: AprilTag 36h11 id {id}, black cells blink at {hz} Hz. Click for full screen; measure the side of the black square and pass it as --tag-size.</div>
<script>
const CELLS = [{rows}], HALF_PERIOD_MS = {half_period_ms};
const canvas = document.getElementById('tag');
const ctx = canvas.getContext('2d');
let dark = true;
function draw() {{
  canvas.width = window.innerWidth; canvas.height = window.innerHeight;
  const side = Math.floor(Math.min(canvas.width, canvas.height) / 12);
  const x0 = Math.floor((canvas.width - side * 8) / 2), y0 = Math.floor((canvas.height - side * 8) / 2);
  ctx.fillStyle = '#fff'; ctx.fillRect(0, 0, canvas.width, canvas.height);
  ctx.fillStyle = dark ? '#000' : '#fff';
  for (let r = 0; r < 8; r++) for (let c = 0; c < 8; c++)
    if (CELLS[r][c] === '1') ctx.fillRect(x0 + c * side, y0 + r * side, side, side);
}}
window.addEventListener('resize', draw);
canvas.addEventListener('click', () => document.documentElement.requestFullscreen && document.documentElement.requestFullscreen());
setInterval(() => {{ dark = !dark; draw(); }}, HALF_PERIOD_MS);
draw();
</script></body></html>
"#,
        rows = rows.join(",")
    ))
}

/// Per-pixel event counts of one time window, turned into a "blinking-pixel frame": black
/// where a pixel saw both polarities (the pattern's blinking squares), white elsewhere.
struct BlinkWindows {
    width: usize,
    height: usize,
    window_us: u64,
    start_us: Option<u64>,
    on: Vec<u16>,
    off: Vec<u16>,
    frames: Vec<(u64, Vec<u8>)>,
}

impl BlinkWindows {
    fn close(&mut self) {
        let Some(start) = self.start_us else { return };
        let frame: Vec<u8> = self
            .on
            .iter()
            .zip(&self.off)
            .map(|(&on, &off)| if on > 0 && off > 0 { 0 } else { 255 })
            .collect();
        self.frames.push((start, frame));
        self.on.fill(0);
        self.off.fill(0);
    }
}

impl evsbox_evt::codec::EventSink for BlinkWindows {
    fn cd(&mut self, t_us: u64, x: u16, y: u16, polarity: evsbox_evt::codec::Polarity) {
        let start = *self.start_us.get_or_insert(t_us);
        if t_us >= start + self.window_us {
            self.close();
            self.start_us = Some(start + (t_us - start) / self.window_us * self.window_us);
        }
        let (x, y) = (x as usize, y as usize);
        if x < self.width && y < self.height {
            let i = y * self.width + x;
            match polarity {
                evsbox_evt::codec::Polarity::On => self.on[i] = self.on[i].saturating_add(1),
                evsbox_evt::codec::Polarity::Off => self.off[i] = self.off[i].saturating_add(1),
            }
        }
    }

    fn trigger(&mut self, _: u64, _: u8, _: evsbox_evt::codec::TriggerEdge) {}
}

fn soften(frame: &[u8], width: usize, height: usize) -> anyhow::Result<Vec<u8>> {
    use opencv::prelude::*;
    let src = opencv::core::Mat::new_rows_cols_with_data(height as i32, width as i32, frame)?;
    let mut dst = opencv::core::Mat::default();
    opencv::imgproc::gaussian_blur(
        &src,
        &mut dst,
        opencv::core::Size::new(5, 5),
        1.0,
        1.0,
        opencv::core::BORDER_REPLICATE,
    )?;
    Ok(dst.data_bytes()?.to_vec())
}

/// Runs `evsbox calibrate event-intrinsics --raw FILE`: the RAW recording is cut into windows
/// of `window_ms` (hold the screen still for at least that long per pose); each window's
/// blinking-pixel frame is searched for the board, then solved as the RGB camera is.
pub fn event_intrinsics(
    raw: &Path,
    board_text: &str,
    window_ms: u64,
    out: &Path,
    force: bool,
) -> anyhow::Result<IntrinsicsResult> {
    let board = Board::parse(board_text)?;
    let (w, h, found) = event_board_views(raw, &board, window_ms)?;
    let mut views = Vec::with_capacity(found.len());
    let mut names = Vec::with_capacity(found.len());
    for (start, corners) in found {
        let name = format!(
            "{:.2}–{:.2} s",
            start as f64 / 1e6,
            (start + window_ms * 1000) as f64 / 1e6
        );
        eprintln!(
            "evsbox calibrate: window {name}: {}",
            found_in_words(&corners, &board)
        );
        views.push(corners);
        names.push(name);
    }
    let inputs = format!("{window_ms} ms windows of {}", raw.display());
    solve_and_write(
        &views,
        &names,
        &board,
        board_text,
        w,
        h,
        out,
        force,
        Target::Event,
        LensModel::BrownConrady,
        &inputs,
    )
}

/// One window of a recording: its start, µs, and the board's corners in its frame.
type WindowView = (u64, Option<BoardCorners>);

/// The board's corners in each blinking-pixel frame of `raw` (one per window of `window_ms`):
/// the sensor's width and height and (window start µs, corners) in time order.
fn event_board_views(
    raw: &Path,
    board: &Board,
    window_ms: u64,
) -> anyhow::Result<(u32, u32, Vec<WindowView>)> {
    if !(50..=10_000).contains(&window_ms) {
        bail!("--window-ms must be within 50..10000, not {window_ms}");
    }
    let (w, h, frames) = blink_frames(raw, window_ms)?;
    let mut views = Vec::with_capacity(frames.len());
    for (start, frame) in &frames {
        // A blinking-pixel frame is binary, its edges quantized to whole pixels; a slight blur
        // turns the share of each edge pixel's neighbours into gray levels the sub-pixel
        // refinement can use.
        let frame = soften(frame, w as usize, h as usize)?;
        let image = GrayImage::new(w as usize, h as usize, &frame)?;
        views.push((*start, find_corners(&image, board)?));
    }
    Ok((w, h, views))
}

/// What a view's detection found, for the progress lines.
fn found_in_words(corners: &Option<BoardCorners>, board: &Board) -> String {
    match corners {
        Some(c) if c.ids.len() < (board.cols * board.rows) as usize => {
            format!("board found in part ({} corners)", c.ids.len())
        }
        Some(_) => "board found".to_string(),
        None => "no board".to_string(),
    }
}

/// The blinking-pixel frames of a RAW recording, one per window of `window_ms`: the sensor's
/// width and height and (window start µs, frame) in time order.
#[allow(clippy::type_complexity)]
fn blink_frames(raw: &Path, window_ms: u64) -> anyhow::Result<(u32, u32, Vec<(u64, Vec<u8>)>)> {
    let mut reader = evsbox_evt::raw_file::RawReader::open(raw)?;
    let (format, w, h) = (
        reader.header.format,
        reader.header.width,
        reader.header.height,
    );
    if w == 0 || h == 0 {
        bail!("{}: the RAW header gives no sensor geometry", raw.display());
    }
    let mut decoder = evsbox_evt::codec::AnyDecoder::new(format, w, h);
    let pixels = w as usize * h as usize;
    let mut windows = BlinkWindows {
        width: w as usize,
        height: h as usize,
        window_us: window_ms * 1000,
        start_us: None,
        on: vec![0; pixels],
        off: vec![0; pixels],
        frames: Vec::new(),
    };
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let n = reader.read_payload(&mut buffer)?;
        if n == 0 {
            break;
        }
        decoder.decode(&buffer[..n], &mut windows);
    }
    decoder.finish();
    windows.close();
    if decoder.stats().errors() > 0 {
        eprintln!(
            "evsbox calibrate: {} decode errors in {} (the affected events are skipped)",
            decoder.stats().errors(),
            raw.display()
        );
    }
    Ok((w as u32, h as u32, windows.frames))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opencv_reads_back_the_yaml_it_wrote() {
        use opencv::core::{FileStorage, FileStorageTraitConst, FileStorage_Mode};
        use opencv::prelude::*;
        let calibration = Calibration {
            camera: evsbox_vision::camera::PinholeCamera {
                distortion: [0.1, -0.02, 0.003, 0.0, 0.0],
                model: LensModel::KannalaBrandt,
                ..evsbox_vision::camera::PinholeCamera::ideal(1280, 960, 600.5, 601.0, 640.2, 479.8)
            },
            rms_px: 0.25,
            view_rms_px: Vec::new(),
            used: Vec::new(),
            rejected: Vec::new(),
            empty_cells: Vec::new(),
            cells: 4,
            corners_rejected: 0,
        };
        let yaml = opencv_yaml(&calibration).unwrap();
        assert!(yaml.starts_with("%YAML:1.0"), "{yaml}");
        let flags = FileStorage_Mode::READ as i32 | FileStorage_Mode::MEMORY as i32;
        let storage = FileStorage::new(&yaml, flags, "").unwrap();
        let k = storage.get("camera_matrix").unwrap().mat().unwrap();
        assert_eq!(*k.at_2d::<f64>(0, 0).unwrap(), 600.5);
        assert_eq!(*k.at_2d::<f64>(1, 2).unwrap(), 479.8);
        let d = storage
            .get("distortion_coefficients")
            .unwrap()
            .mat()
            .unwrap();
        assert_eq!(d.cols(), 4, "cv::fisheye takes four terms");
        assert_eq!(*d.at_2d::<f64>(0, 1).unwrap(), -0.02);
        assert_eq!(
            storage.get("model").unwrap().to_string().unwrap(),
            "fisheye"
        );
        assert_eq!(storage.get("image_width").unwrap().to_i32().unwrap(), 1280);
    }
}
