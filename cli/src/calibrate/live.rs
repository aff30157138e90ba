//! `--live` for the intrinsics commands: views taken from what the capture daemon publishes
//! while the technician moves the board, with guidance on the terminal (views taken, which
//! image regions no corner has covered yet), kept as files under the calibration directory
//! (`views/rgb-<time>/`, `views/event-<time>/`) so that the calibration's inputs stay with it;
//! the offline solve then runs on them.
//!
//! Owns: choosing live frames as views. Never: the solve (the offline commands).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use nalgebra::Point2;

use evsbox_runtime::config::EvsboxConfig;
use evsbox_schemas::capture_to_preprocess::{PixelFormat, RgbFrameHeader};
use evsbox_vision::chessboard::{find_corners_with, Board, Search};
use evsbox_vision::features::GrayImage;

/// Knobs of a live session.
#[derive(Debug, Clone, Copy)]
pub struct LiveSettings {
    /// Views to take.
    pub views: usize,
    /// Give up after this long.
    pub timeout: Duration,
    /// Frames looked at per second of capture time at most (detection is the cost; a camera's
    /// frame rate or more looks at every frame the detector can keep up with).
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

/// A frame handed to the detector thread.
struct LookFrame {
    width: u32,
    height: u32,
    gray: Vec<u8>,
}

/// What the detector found in one frame.
enum Look {
    /// The board, whole (its corners), in this frame.
    Found(LookFrame, Vec<Point2<f64>>),
    /// No board, or not all of it.
    NotFound,
    /// Detection itself failed (OpenCV error): the session stops with it.
    Failed(anyhow::Error),
}

/// The frame the detector looks at next: one picked uniformly among the due frames that
/// arrived since it last took one (a reservoir of one). Whatever a look costs on this machine,
/// the frames looked at then cannot lock onto a period of the scene — a looped replay, a board
/// swung back and forth — as "the newest frame when the detector is free" would.
#[derive(Default)]
struct NextLook {
    frame: Option<LookFrame>,
    /// Due frames offered since the detector last took one.
    offered: u64,
    /// The session is over: the detector ends.
    closed: bool,
}

/// Counters of a live session, for guidance and for the final message.
#[derive(Debug, Default, Clone, Copy)]
struct LiveCounts {
    frames_seen: u64,
    looked_at: u64,
    board_found: u64,
    repeats: u64,
}

/// Takes `settings.views` views of `board` from capture's RGB frames into `dir` (PNG), printing
/// guidance to stderr; returns the views taken.
///
/// The frames are drained as fast as capture publishes them (a subscriber that falls behind
/// only loses frames), and the board is searched for on a second thread ([`Search::Live`]), at
/// most `settings.frames_per_second` frames per second of capture time: guidance comes at
/// frame rate when detection keeps up, and at the rate detection allows otherwise.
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
    eprintln!(
        "evsbox calibrate: live — show the board {}×{} to the RGB camera; move it between views (all regions of the image, tilted, near and far)",
        board.cols, board.rows
    );
    let next = Arc::new((Mutex::new(NextLook::default()), Condvar::new()));
    let (looks_tx, looks) = std::sync::mpsc::channel::<Look>();
    let detector = {
        let next = Arc::clone(&next);
        let board = *board;
        std::thread::Builder::new()
            .name("board-detector".into())
            .spawn(move || detect_boards(&next, &board, &looks_tx))
            .context("starting the board detector thread")?
    };
    let result = take_views(&rgb, &next, &looks, dir, settings, stop);
    {
        let (slot, wake) = &*next;
        slot.lock().unwrap_or_else(|p| p.into_inner()).closed = true;
        wake.notify_all();
    }
    let _ = detector.join();
    result
}

/// The detector thread: takes the next frame to look at, searches it, reports the look.
fn detect_boards(next: &(Mutex<NextLook>, Condvar), board: &Board, looks: &Sender<Look>) {
    let (slot, wake) = next;
    loop {
        let frame = {
            let mut state = slot.lock().unwrap_or_else(|p| p.into_inner());
            loop {
                if state.closed {
                    return;
                }
                if let Some(frame) = state.frame.take() {
                    state.offered = 0;
                    break frame;
                }
                state = wake.wait(state).unwrap_or_else(|p| p.into_inner());
            }
        };
        let look = match GrayImage::new(frame.width as usize, frame.height as usize, &frame.gray)
            .map_err(anyhow::Error::from)
            .and_then(|image| {
                find_corners_with(&image, board, Search::Live).map_err(anyhow::Error::from)
            }) {
            Ok(Some(corners)) => Look::Found(frame, corners.points),
            Ok(None) => Look::NotFound,
            Err(e) => Look::Failed(e),
        };
        if looks.send(look).is_err() {
            return;
        }
    }
}

/// The session's main loop: drains frames, offers the due ones to the detector, keeps the new
/// views it reports and prints guidance, until enough views, a stop or the timeout.
fn take_views(
    rgb: &evsbox_runtime::ipc::Inbox<u8, RgbFrameHeader>,
    next: &(Mutex<NextLook>, Condvar),
    looks: &Receiver<Look>,
    dir: &Path,
    settings: &LiveSettings,
    stop: &AtomicBool,
) -> anyhow::Result<usize> {
    use rand::Rng;

    let started = Instant::now();
    let mut rng = rand::rng();
    // Paced by the frames' own (event-clock) times, not by arrival: frames can arrive in
    // bursts (a replay, a stalled link), and a burst holds different poses.
    let every_us = (1e6 / settings.frames_per_second.max(0.1)) as u64;
    let mut last_due_us: Option<u64> = None;
    let mut taken: Vec<Placement> = Vec::new();
    let mut covered = [[false; 4]; 4];
    let mut counts = LiveCounts::default();
    let mut last_guidance = Instant::now();
    let mut since_guidance = LiveCounts::default();
    let (slot, wake) = next;
    while taken.len() < settings.views && !stop.load(Ordering::Relaxed) {
        if started.elapsed() > settings.timeout {
            // An empty views directory would only puzzle the next technician; remove_dir
            // leaves one that holds views.
            let _ = std::fs::remove_dir(dir);
            bail!(
                "{} of {} views in {:.0} s ({} frames seen, {} looked at, the board found whole in {}, {} of them repeats of a view taken): {}",
                taken.len(),
                settings.views,
                settings.timeout.as_secs_f64(),
                counts.frames_seen,
                counts.looked_at,
                counts.board_found,
                counts.repeats,
                if counts.frames_seen == 0 {
                    "no frame arrived — is capture running (evsbox status)?"
                } else if counts.board_found == counts.repeats {
                    "the board was rarely found whole — show all of it, well lit, and hold it still a moment"
                } else {
                    "move the board to new places between views"
                }
            );
        }
        let got = rgb.drain(
            |header, pixels| {
                counts.frames_seen += 1;
                let t = header.event_clock_t_us;
                // A time before the last due one is a restarted clock (a replay looping,
                // capture restarted): due again.
                let due = last_due_us.is_none_or(|last| t < last || t >= last + every_us);
                if !due {
                    return;
                }
                last_due_us = Some(t);
                let mut state = slot.lock().unwrap_or_else(|p| p.into_inner());
                state.offered += 1;
                // The k-th offered frame replaces the held one with probability 1/k: each of
                // them is then equally likely to be the one looked at.
                if state.frame.is_none() || rng.random_range(0..state.offered) == 0 {
                    if let Some((width, height, gray)) = frame_gray(header, pixels) {
                        state.frame = Some(LookFrame {
                            width,
                            height,
                            gray,
                        });
                        wake.notify_one();
                    }
                }
            },
            |e| tracing::warn!(error = %e, "RGB frame refused"),
        )?;
        let mut looked = false;
        while let Ok(look) = looks.try_recv() {
            looked = true;
            counts.looked_at += 1;
            since_guidance.looked_at += 1;
            let (frame, corners) = match look {
                Look::Failed(e) => return Err(e),
                Look::NotFound => continue,
                Look::Found(frame, corners) => (frame, corners),
            };
            counts.board_found += 1;
            since_guidance.board_found += 1;
            let place = placement(&corners, frame.width, frame.height);
            if !is_new(place, &taken) {
                counts.repeats += 1;
                since_guidance.repeats += 1;
                continue;
            }
            let path = dir.join(format!("view{:02}.png", taken.len()));
            write_gray(&path, frame.width, frame.height, &frame.gray)?;
            taken.push(place);
            for p in &corners {
                let (c, r) = (
                    (p.x / frame.width as f64 * 4.0) as usize,
                    (p.y / frame.height as f64 * 4.0) as usize,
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
            last_guidance = Instant::now();
            since_guidance = LiveCounts::default();
        }
        // No view for a while: say what the camera sees, so that the technician knows
        // whether the board is found at all.
        if last_guidance.elapsed() >= GUIDANCE_EVERY && taken.len() < settings.views {
            eprintln!("evsbox calibrate: {}", guidance(&since_guidance, counts));
            last_guidance = Instant::now();
            since_guidance = LiveCounts::default();
        }
        if got == 0 && !looked {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    eprintln!(
        "evsbox calibrate: {} views taken in {:.1} s from {} frames ({} looked at, the board found whole in {}, {} repeats of a view skipped)",
        taken.len(),
        started.elapsed().as_secs_f64(),
        counts.frames_seen,
        counts.looked_at,
        counts.board_found,
        counts.repeats
    );
    Ok(taken.len())
}

/// How often guidance is repeated while no view is taken.
const GUIDANCE_EVERY: Duration = Duration::from_secs(3);

/// One line about the last few seconds, when they gave no view.
fn guidance(recent: &LiveCounts, total: LiveCounts) -> String {
    if total.frames_seen == 0 {
        "waiting for frames from capture".into()
    } else if recent.looked_at == 0 {
        format!(
            "{} frames seen, none looked at yet (the detector is busy)",
            total.frames_seen
        )
    } else if recent.board_found == 0 {
        format!(
            "board not found in the last {} frames looked at — show all of it, well lit",
            recent.looked_at
        )
    } else {
        format!(
            "board found in {} of the last {} frames, all near views already taken — move it somewhere new",
            recent.board_found, recent.looked_at
        )
    }
}

fn write_gray(path: &Path, w: u32, h: u32, gray: &[u8]) -> anyhow::Result<()> {
    let png = evsbox_vision::image_codec::encode_png_gray(w, h, gray)?;
    std::fs::write(path, png).with_context(|| format!("writing {}", path.display()))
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
