//! preprocess daemon: wires config, iceoryx2 and the stage logic.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use anyhow::Context;
use evsbox_preprocess::event_image::EventImage;
use evsbox_preprocess::event_window::EventWindow;
use evsbox_preprocess::frame_pair::{build_payload, resize_u8};
use evsbox_preprocess::{load_event_camera, InputStats, PreprocessConfig};
use evsbox_runtime::prelude::*;
use evsbox_schemas::prelude::*;

/// A paired frame waiting for the events of its window.
struct Pending {
    header: RgbFrameHeader,
    pixels: Vec<u8>,
    begin_us: u64,
    end_us: u64,
    arrived: Instant,
}

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("preprocess", DaemonArgs::from_env(), &[FRAME_PAIRS]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: PreprocessConfig = daemon.config.section("preprocess")?;
    let events: Inbox<PackedEvent, EventChunkHeader> =
        Inbox::open(&daemon.node, &EVENTS).context("event chunk subscriber")?;
    let rgb: Inbox<u8, RgbFrameHeader> =
        Inbox::open(&daemon.node, &RGB_FRAMES).context("RGB frame subscriber")?;
    let mut pairs: Outbox<u8, FramePairHeader> =
        Outbox::open(&daemon.node, &FRAME_PAIRS).context("frame pair publisher")?;
    let undistort_map = if config.calibration_file.is_empty() {
        None
    } else {
        let camera = load_event_camera(&config.calibration_file)?;
        Some((
            (camera.width as usize, camera.height as usize),
            evsbox_vision::undistort::undistort_map(&camera),
        ))
    };
    daemon.health.note(&format!(
        "blur {}x{}, window {:?}, {}",
        config.blur_kernel,
        config.blur_kernel,
        config.window,
        if undistort_map.is_some() {
            "undistorting event planes"
        } else {
            "no undistortion configured"
        }
    ));

    let mut stats = InputStats::default();
    let mut window = EventWindow::new(config.history_ms * 1000);
    let mut pending: VecDeque<Pending> = VecDeque::new();
    let mut image: Option<EventImage> = None;
    let mut payload = Vec::new();
    let mut geometry = (1280usize, 720usize);
    let (mut published, mut incomplete, mut unpaired_frames) = (0u64, 0u64, 0u64);
    let wait_bound = Duration::from_millis(config.wait_bound_ms);
    let stop = daemon.run_with_timers(
        &[events.listener(), rgb.listener()],
        &[Duration::from_millis(5)],
        |health, event| {
            let result = match event {
                LoopEvent::Input(0) => events
                    .drain(
                        |h, e| {
                            stats.observe_chunk(h, e);
                            if h.width > 0 && h.height > 0 {
                                geometry = (h.width as usize, h.height as usize);
                            }
                            window.push(h.base_t_us, h.last_t_us.max(h.base_t_us), e);
                        },
                        |e| health.error(e),
                    )
                    .map(|_| ()),
                LoopEvent::Input(_) => rgb
                    .drain(
                        |h, pixels| {
                            if h.pairing != PairingState::Paired as u32 {
                                unpaired_frames += 1;
                                return;
                            }
                            let (begin_us, end_us) = config.window.window(
                                h.event_clock_t_us,
                                h.exposure_us as u64,
                                config.window_us,
                            );
                            pending.push_back(Pending {
                                header: *h,
                                pixels: pixels.to_vec(),
                                begin_us,
                                end_us,
                                arrived: Instant::now(),
                            });
                        },
                        |e| health.error(e),
                    )
                    .map(|_| ()),
                _ => Ok(()),
            };
            if let Err(e) = result {
                health.error(e);
            }
            // Frames go out in order, once their window is covered or the wait bound passed.
            while let Some(front) = pending.front() {
                let complete = window.covers(front.end_us);
                if !complete && front.arrived.elapsed() < wait_bound {
                    break;
                }
                let Some(frame) = pending.pop_front() else {
                    break;
                };
                if image
                    .as_ref()
                    .is_some_and(|i| (i.width, i.height) != geometry)
                {
                    image = None;
                }
                let image = image.get_or_insert_with(|| EventImage::new(geometry.0, geometry.1));
                image.clear();
                window.for_each_in(frame.begin_us, frame.end_us, |base, evs| {
                    image.accumulate(base, evs, frame.begin_us, frame.end_us)
                });
                let mut undistorted = false;
                if let Some((size, map)) = &undistort_map {
                    if *size == geometry {
                        image.undistort(map);
                        undistorted = true;
                    } else {
                        health.error(format!(
                            "calibration is for {}x{} but the sensor is {}x{}; not undistorting",
                            size.0, size.1, geometry.0, geometry.1
                        ));
                    }
                }
                image.finish_blurred(config.blur_kernel as usize);
                let format =
                    PixelFormat::from_u32(frame.header.pixel_format).unwrap_or(PixelFormat::Mono8);
                let channels = format.bytes_per_pixel();
                let (w, h) = (frame.header.width as usize, frame.header.height as usize);
                let (rw, rh) = if config.resize_width > 0 {
                    (config.resize_width as usize, config.resize_height as usize)
                } else {
                    (w, h)
                };
                if frame.pixels.len() < w * h * channels {
                    health.error_about(
                        Subject::Frame(frame.header.frame_id),
                        format!(
                            "frame {} has {} bytes, {w}x{h} {format:?} needs {}",
                            frame.header.frame_id,
                            frame.pixels.len(),
                            w * h * channels
                        ),
                    );
                    continue;
                }
                let resized = resize_u8(&frame.pixels[..w * h * channels], w, h, channels, rw, rh);
                let mut header = FramePairHeader::zeroed();
                header.frame_id = frame.header.frame_id;
                header.window_begin_us = frame.begin_us;
                header.window_end_us = frame.end_us;
                header.blur_kernel = config.blur_kernel;
                header.complete = complete as u32;
                header.undistorted = undistorted as u32;
                build_payload(&resized, rw, rh, format, image, &mut header, &mut payload);
                match pairs.send_copy(header, &payload) {
                    Ok(()) => {
                        published += 1;
                        if !complete {
                            incomplete += 1;
                        }
                    }
                    Err(e) => health.error(e),
                }
            }
            health.set_counter("chunks_in", stats.chunks);
            health.set_counter("events_in", stats.cd_events);
            health.set_counter("frame_starts_in", stats.rising_edges);
            health.set_counter("inconsistent_chunks", stats.inconsistent_chunks);
            health.set_counter("missed_chunks", events.sequence().missed);
            health.set_counter("producer_restarts", events.sequence().restarts);
            health.set_counter("rgb_frames_in", rgb.received());
            health.set_counter("unpaired_frames", unpaired_frames);
            health.set_counter("frame_pairs", published);
            health.set_counter("incomplete_pairs", incomplete);
            health.gauge("pending_frames", pending.len() as f64);
        },
    )?;
    tracing::info!(?stop, "preprocess stopped");
    Ok(())
}
