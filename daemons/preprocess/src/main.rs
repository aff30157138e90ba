//! preprocess daemon: wires config, iceoryx2 and the stage logic.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use anyhow::Context;
use evsbox_preprocess::event_window::EventWindow;
use evsbox_preprocess::step::{Preprocessor, RgbIn};
use evsbox_preprocess::{InputStats, PreprocessConfig};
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
    let mut step = Preprocessor::new(&config)?;
    daemon.health.note(&format!(
        "blur {}x{}, window {:?}, {}",
        config.blur_kernel,
        config.blur_kernel,
        config.window,
        if step.undistorts() {
            "undistorting event planes"
        } else {
            "no undistortion configured"
        }
    ));

    let mut stats = InputStats::default();
    let mut window = EventWindow::new(config.history_ms * 1000);
    let mut pending: VecDeque<Pending> = VecDeque::new();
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
                            let (begin_us, end_us) =
                                step.window_of(h.event_clock_t_us, h.exposure_us as u64);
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
                let rgb = RgbIn {
                    frame_id: frame.header.frame_id,
                    width: frame.header.width as usize,
                    height: frame.header.height as usize,
                    format: PixelFormat::from_u32(frame.header.pixel_format)
                        .unwrap_or(PixelFormat::Mono8),
                    pixels: &frame.pixels,
                };
                let mut header = FramePairHeader::zeroed();
                let window_us = (frame.begin_us, frame.end_us);
                let notes = match step.pair(
                    rgb,
                    window_us,
                    complete,
                    geometry,
                    &window,
                    &mut header,
                    &mut payload,
                ) {
                    Ok(notes) => notes,
                    Err(e) => {
                        health.error_about(Subject::Frame(frame.header.frame_id), e.to_string());
                        continue;
                    }
                };
                if let Some((calibration, sensor)) = notes.calibration_mismatch {
                    health.error(format!(
                        "calibration is for {}x{} but the sensor is {}x{}; not undistorting",
                        calibration.0, calibration.1, sensor.0, sensor.1
                    ));
                }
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
            // Frames capture sent that overflowed this daemon's queue while it was behind.
            health.set_counter("missed_rgb_frames", rgb.sequence().missed);
            health.set_counter("unpaired_frames", unpaired_frames);
            health.set_counter("frame_pairs", published);
            health.set_counter("incomplete_pairs", incomplete);
            health.gauge("pending_frames", pending.len() as f64);
        },
    )?;
    tracing::info!(?stop, "preprocess stopped");
    Ok(())
}
