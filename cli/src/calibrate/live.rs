//! `--live` for the intrinsics commands: views taken from what the capture daemon publishes
//! while the technician moves the board, with guidance on the terminal (views taken, which
//! image regions no corner has covered yet), kept as files under the calibration directory
//! (`views/rgb-<time>/`, `views/event-<time>/`) so that the calibration's inputs stay with it;
//! the offline solve then runs on them.
//!
//! Owns: choosing live frames as views. Never: the solve (the offline commands).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use nalgebra::Point2;

use evsbox_runtime::config::EvsboxConfig;
use evsbox_schemas::capture_to_preprocess::{PixelFormat, RgbFrameHeader};
use evsbox_vision::chessboard::{find_corners, Board};
use evsbox_vision::features::GrayImage;

/// Knobs of a live session.
#[derive(Debug, Clone, Copy)]
pub struct LiveSettings {
    /// Views to take.
    pub views: usize,
    /// Give up after this long.
    pub timeout: Duration,
    /// Frames looked at per second of capture time at most (detection is the cost).
    pub frames_per_second: f64,
}

/// A new directory `out/views/<prefix>-<unix time>`.
pub fn views_dir(out: &Path, prefix: &str) -> anyhow::Result<PathBuf> {
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let dir = out.join("views").join(format!("{prefix}-{stamp}"));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

/// An RGB frame as 8-bit gray (rows tight), or None for a format without a gray form here.
pub fn frame_gray(header: &RgbFrameHeader, pixels: &[u8]) -> Option<(u32, u32, Vec<u8>)> {
    let (w, h, stride) = (
        header.width as usize,
        header.height as usize,
        header.stride as usize,
    );
    let format = PixelFormat::from_u32(header.pixel_format)?;
    let channels = match format {
        PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
        _ => 1,
    };
    if w == 0 || h == 0 || stride < w * channels || pixels.len() < stride * (h - 1) + w * channels {
        return None;
    }
    let row = |y: usize| &pixels[y * stride..y * stride + w * channels];
    let mut gray = Vec::with_capacity(w * h);
    match format {
        PixelFormat::Mono8 => (0..h).for_each(|y| gray.extend_from_slice(row(y))),
        PixelFormat::Rgb8 | PixelFormat::Bgr8 => {
            let (r, b) = if format == PixelFormat::Rgb8 {
                (0, 2)
            } else {
                (2, 0)
            };
            for y in 0..h {
                for p in row(y).chunks_exact(3) {
                    let v = 0.299 * p[r] as f32 + 0.587 * p[1] as f32 + 0.114 * p[b] as f32;
                    gray.push(v.round() as u8);
                }
            }
        }
        bayer => {
            use opencv::prelude::*;
            // OpenCV names a Bayer pattern by its second row's first two pixels: a sensor's
            // RGGB is OpenCV's BG.
            let code = match bayer {
                PixelFormat::BayerRg8 => opencv::imgproc::COLOR_BayerBG2GRAY,
                PixelFormat::BayerGr8 => opencv::imgproc::COLOR_BayerGB2GRAY,
                PixelFormat::BayerBg8 => opencv::imgproc::COLOR_BayerRG2GRAY,
                PixelFormat::BayerGb8 => opencv::imgproc::COLOR_BayerGR2GRAY,
                _ => return None,
            };
            let mut tight = Vec::with_capacity(w * h);
            (0..h).for_each(|y| tight.extend_from_slice(row(y)));
            let src =
                opencv::core::Mat::new_rows_cols_with_data(h as i32, w as i32, &tight).ok()?;
            let mut dst = opencv::core::Mat::default();
            opencv::imgproc::cvt_color(&src, &mut dst, code, 0).ok()?;
            gray = dst.data_bytes().ok()?.to_vec();
        }
    }
    Some((w as u32, h as u32, gray))
}

/// Where a view's board is: corner centroid (fractions of the image), its width (fraction)
/// and the ratio of its height to its width in the image (changes with tilt).
type Placement = (f64, f64, f64, f64);

fn placement(corners: &[Point2<f64>], w: u32, h: u32) -> Placement {
    let n = corners.len().max(1) as f64;
    let cx = corners.iter().map(|p| p.x).sum::<f64>() / n / w as f64;
    let cy = corners.iter().map(|p| p.y).sum::<f64>() / n / h as f64;
    let bounds = corners
        .iter()
        .fold([f64::MAX, f64::MAX, f64::MIN, f64::MIN], |b, p| {
            [b[0].min(p.x), b[1].min(p.y), b[2].max(p.x), b[3].max(p.y)]
        });
    let width = (bounds[2] - bounds[0]).max(1e-6);
    (cx, cy, width / w as f64, (bounds[3] - bounds[1]) / width)
}

/// A view differs from those taken when its board moved by 8 % of the image, or changed its
/// apparent size or its aspect (tilt) by 15 %: near-duplicates add nothing to a calibration.
fn is_new(place: Placement, taken: &[Placement]) -> bool {
    taken.iter().all(|t| {
        let moved = ((place.0 - t.0).powi(2) + (place.1 - t.1).powi(2)).sqrt();
        moved > 0.08
            || (place.2 - t.2).abs() > 0.15 * t.2.max(1e-6)
            || (place.3 - t.3).abs() > 0.15 * t.3.max(1e-6)
    })
}

fn region_name(row: usize, col: usize) -> String {
    let rows = ["top", "upper middle", "lower middle", "bottom"];
    let cols = ["left", "centre-left", "centre-right", "right"];
    format!("{} {}", rows[row.min(3)], cols[col.min(3)])
}

/// Takes `settings.views` views of `board` from capture's RGB frames into `dir` (PNG), printing
/// guidance to stderr; returns the files written.
pub fn take_rgb_views(
    config: &EvsboxConfig,
    board: &Board,
    dir: &Path,
    settings: &LiveSettings,
    stop: &AtomicBool,
) -> anyhow::Result<usize> {
    use evsbox_runtime::ipc::{create_node, Inbox};
    use evsbox_schemas::services::RGB_FRAMES;

    let node = create_node(config, &format!("evsbox-calibrate-{}", std::process::id()))?;
    let rgb: Inbox<u8, RgbFrameHeader> = Inbox::open(&node, &RGB_FRAMES)?;
    let started = Instant::now();
    // Paced by the frames' own (event-clock) times, not by arrival: frames can arrive in
    // bursts (a replay, a stalled link), and a burst holds different poses.
    let every_us = (1e6 / settings.frames_per_second.max(0.1)) as u64;
    let mut last_look_us: Option<u64> = None;
    let mut taken: Vec<Placement> = Vec::new();
    let mut covered = [[false; 4]; 4];
    let mut frames_seen = 0u64;
    let mut failure: Option<anyhow::Error> = None;
    eprintln!(
        "evsbox calibrate: live — show the board {}×{} to the RGB camera; move it between views (all regions of the image, tilted, near and far)",
        board.cols, board.rows
    );
    while taken.len() < settings.views && !stop.load(Ordering::Relaxed) {
        if started.elapsed() > settings.timeout {
            // An empty views directory would only puzzle the next technician; remove_dir
            // leaves one that holds views.
            let _ = std::fs::remove_dir(dir);
            bail!(
                "{} of {} views in {:.0} s ({frames_seen} frames seen): {}",
                taken.len(),
                settings.views,
                settings.timeout.as_secs_f64(),
                if frames_seen == 0 {
                    "no frame arrived — is capture running (evsbox status)?"
                } else {
                    "the board was rarely found whole — show all of it, well lit, and hold it still a moment"
                }
            );
        }
        let got = rgb.drain(
            |header, pixels| {
                frames_seen += 1;
                let t = header.event_clock_t_us;
                let due = last_look_us.is_none_or(|last| t < last || t >= last + every_us);
                if failure.is_some() || !due || taken.len() >= settings.views {
                    return;
                }
                last_look_us = Some(t);
                let Some((w, h, gray)) = frame_gray(header, pixels) else {
                    return;
                };
                let corners = match GrayImage::new(w as usize, h as usize, &gray)
                    .map_err(anyhow::Error::from)
                    .and_then(|image| find_corners(&image, board).map_err(anyhow::Error::from))
                {
                    Ok(Some(c)) => c,
                    Ok(None) => return,
                    Err(e) => {
                        failure = Some(e);
                        return;
                    }
                };
                let place = placement(&corners.points, w, h);
                if !is_new(place, &taken) {
                    return;
                }
                let path = dir.join(format!("view{:02}.png", taken.len()));
                if let Err(e) = write_gray(&path, w, h, &gray) {
                    failure = Some(e);
                    return;
                }
                taken.push(place);
                for p in &corners.points {
                    let (c, r) = (
                        (p.x / w as f64 * 4.0) as usize,
                        (p.y / h as f64 * 4.0) as usize,
                    );
                    if c < 4 && r < 4 {
                        covered[r][c] = true;
                    }
                }
                let empty: Vec<String> = (0..16)
                    .filter(|&k| !covered[k / 4][k % 4])
                    .map(|k| region_name(k / 4, k % 4))
                    .collect();
                eprintln!(
                    "evsbox calibrate: view {}/{} taken (board at {:.0} %, {:.0} % of the image, {:.0} % wide){}",
                    taken.len(),
                    settings.views,
                    place.0 * 100.0,
                    place.1 * 100.0,
                    place.2 * 100.0,
                    if empty.is_empty() {
                        String::new()
                    } else {
                        format!("; not covered yet: {}", empty.join(", "))
                    }
                );
            },
            |e| tracing::warn!(error = %e, "RGB frame refused"),
        )?;
        if let Some(e) = failure.take() {
            return Err(e);
        }
        if got == 0 {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    Ok(taken.len())
}

fn write_gray(path: &Path, w: u32, h: u32, gray: &[u8]) -> anyhow::Result<()> {
    let mat = opencv::core::Mat::new_rows_cols_with_data(h as i32, w as i32, gray)?;
    let name = path.to_str().context("view path is not UTF-8")?;
    if !opencv::imgcodecs::imwrite(name, &mat, &opencv::core::Vector::new())? {
        bail!("writing {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_of_every_format_turn_gray_and_bad_ones_are_refused() {
        let header = |format: PixelFormat, stride: u32| {
            let mut h = RgbFrameHeader::zeroed();
            h.width = 2;
            h.height = 2;
            h.stride = stride;
            h.pixel_format = format as u32;
            h
        };
        let bgr = [255, 0, 0, 0, 0, 255, 9, 9, 0, 255, 0, 0, 0, 0, 0, 0];
        let (_, _, g) = frame_gray(&header(PixelFormat::Bgr8, 8), &bgr).unwrap();
        assert_eq!(g, vec![29, 76, 150, 0]);
        let (_, _, g) = frame_gray(&header(PixelFormat::Mono8, 3), &[1, 2, 0, 3, 4]).unwrap();
        assert_eq!(g, vec![1, 2, 3, 4]);
        assert!(frame_gray(&header(PixelFormat::Rgb8, 6), &[0; 8]).is_none());
        assert!(frame_gray(&header(PixelFormat::Rgb8, 2), &[0; 12]).is_none());
    }

    #[test]
    fn near_duplicate_views_are_not_new() {
        let taken = [(0.5, 0.5, 0.3, 0.6)];
        assert!(!is_new((0.52, 0.51, 0.31, 0.62), &taken));
        assert!(is_new((0.62, 0.5, 0.3, 0.6), &taken));
        assert!(is_new((0.5, 0.5, 0.4, 0.6), &taken));
        assert!(is_new((0.5, 0.5, 0.3, 0.8), &taken));
        assert_eq!(region_name(0, 3), "top right");
    }
}
