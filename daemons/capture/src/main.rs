//! capture daemon: wires config, iceoryx2 and the event source. Logic lives in the library.

use std::time::{Duration, Instant};

use anyhow::Context;
use evsbox_capture::chunker::ChunkPolicy;
use evsbox_capture::pairing::{Pairer, PairingConfig};
use evsbox_capture::pump::{ChunkSink, EventSource, FrameSink, LivePairing, Pump};
use evsbox_capture::rgb::folder::FolderSource;
use evsbox_capture::rgb::live::LiveRgb;
use evsbox_capture::rgb::u3v::{U3vSettings, U3vSource};
use evsbox_capture::rgb::v4l2::V4l2Source;
use evsbox_capture::rgb::{RgbFrame, RgbSource};
use evsbox_capture::sources::raw_replay::{Pacing, RawReplay};
use evsbox_capture::test_pattern::TestPattern;
use evsbox_capture::usb::live::{LiveConfig, LiveSource};
use evsbox_capture::{CaptureConfig, ChunkMode, EventSourceKind, ReplayPacing, RgbSourceKind};
use evsbox_evt::codec::{AnyDecoder, EventFormat};
use evsbox_runtime::prelude::*;
use evsbox_schemas::prelude::*;

/// The event chunk publisher.
struct EventsOut(Outbox<PackedEvent, EventChunkHeader>);

impl ChunkSink for EventsOut {
    type Error = PortError;
    fn send(&mut self, header: EventChunkHeader, events: &[PackedEvent]) -> Result<(), PortError> {
        self.0.send_copy(header, events)
    }
    fn dropped(&self) -> u64 {
        self.0.failed_sends
    }
}

/// The RGB frame publisher.
struct FramesOut(Outbox<u8, RgbFrameHeader>);

impl FrameSink for FramesOut {
    type Error = PortError;
    fn send(&mut self, frame: &RgbFrame) -> Result<(), PortError> {
        let mut header = RgbFrameHeader::zeroed();
        header.frame_id = frame.frame_id;
        header.device_timestamp_ns = frame.device_timestamp_ns;
        header.host_arrival_ns = frame.host_arrival_ns;
        header.pixel_format = frame.format as u32;
        header.width = frame.width;
        header.height = frame.height;
        header.stride = frame.width * frame.format.bytes_per_pixel() as u32;
        header.exposure_us = frame.exposure_us;
        match frame.event_t_us {
            Some(t) => {
                header.event_clock_t_us = t;
                header.pairing = PairingState::Paired as u32;
            }
            None => header.pairing = PairingState::Unpaired as u32,
        }
        self.0.send_copy(header, &frame.data)
    }
}

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("capture", DaemonArgs::from_env(), &[EVENTS, RGB_FRAMES]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: CaptureConfig = daemon.config.section("capture")?;
    let events: Outbox<PackedEvent, EventChunkHeader> =
        Outbox::open(&daemon.node, &EVENTS).context("event chunk publisher")?;
    let rgb_out: Outbox<u8, RgbFrameHeader> =
        Outbox::open(&daemon.node, &RGB_FRAMES).context("RGB frame publisher")?;
    let epoch = Instant::now();
    let mut live_rgb: Option<LiveRgb> = None;
    let mut rgb_source: Option<FolderSource> = None;
    match config.rgb_source {
        RgbSourceKind::None => {}
        RgbSourceKind::Folder => {
            rgb_source = Some(
                // Validated: the folder source has its folder.
                FolderSource::open(
                    config
                        .rgb_folder
                        .as_deref()
                        .unwrap_or(std::path::Path::new("")),
                )
                .with_context(|| format!("capture.rgb_folder = {:?}", config.rgb_folder))?,
            )
        }
        RgbSourceKind::U3v => {
            let settings = U3vSettings {
                pixel_format: config.rgb_pixel_format.clone(),
                exposure_us: config.rgb_exposure_us as f64,
                gain_db: None,
                frame_rate_hz: config.rgb_frame_rate_hz,
                vsync_line: config.rgb_vsync_line.clone(),
                vsync_source: "ExposureActive".into(),
            };
            live_rgb = Some(LiveRgb::spawn(
                Box::new(move || {
                    U3vSource::open_first(&settings).map(|s| Box::new(s) as Box<dyn RgbSource>)
                }),
                epoch,
            ));
        }
        RgbSourceKind::V4l2 => {
            let (path, w, h, exposure) = (
                config.rgb_device.clone(),
                config.rgb_width,
                config.rgb_height,
                config.rgb_exposure_us,
            );
            let mut fourcc = [0u8; 4];
            fourcc.copy_from_slice(&config.rgb_fourcc.as_bytes()[..4]);
            live_rgb = Some(LiveRgb::spawn(
                Box::new(move || {
                    V4l2Source::open(&path, w, h, &fourcc, exposure)
                        .map(|s| Box::new(s) as Box<dyn RgbSource>)
                }),
                epoch,
            ));
        }
    }
    let pairer = Pairer::new(PairingConfig {
        frame_period_us: (1e6 / config.rgb_frame_rate_hz) as u64,
        expected_host_latency_us: config.rgb_expected_latency_us,
        ..PairingConfig::default()
    });

    let (mut width, mut height) = (config.width, config.height);
    let source = match config.event_source {
        EventSourceKind::TestPattern => {
            daemon.health.note(&format!(
                "event source: test pattern; RGB source: {:?}",
                config.rgb_source
            ));
            EventSource::TestPattern {
                pattern: TestPattern::new(
                    width,
                    height,
                    config.test_pattern_rate_eps,
                    config.chunk_us,
                ),
                started: Instant::now(),
            }
        }
        EventSourceKind::RawReplay => {
            let pacing = match config.replay_pacing {
                ReplayPacing::Realtime => Pacing::RealTime,
                ReplayPacing::Fast => Pacing::AsFastAsPossible,
            };
            // Validated: the replay source has its file.
            let file = config
                .replay_file
                .as_deref()
                .unwrap_or(std::path::Path::new(""));
            let replay = RawReplay::open(file, pacing, config.replay_loop)
                .with_context(|| format!("capture.replay_file = {}", file.display()))?;
            (width, height) = replay.geometry();
            daemon.health.note(&format!(
                "event source: replay of {} ({:?}{})",
                file.display(),
                config.replay_pacing,
                if config.replay_loop { ", looping" } else { "" }
            ));
            EventSource::Replay {
                replay: Box::new(replay),
                finished: false,
            }
        }
        EventSourceKind::Usb => {
            let live = LiveSource::spawn_usb(LiveConfig {
                erc_events_per_s: config.usb_erc_rate_eps,
                transfers: config.usb_transfers as usize,
                transfer_bytes: config.usb_transfer_kib as usize * 1024,
                ..LiveConfig::default()
            });
            daemon.health.set_state(DaemonState::Degraded);
            daemon
                .health
                .note("event source: live USB camera (EVT3), connecting");
            EventSource::Usb {
                live: Box::new(live),
                decoder: Box::new(AnyDecoder::new(EventFormat::Evt3, width, height)),
            }
        }
        EventSourceKind::None => {
            daemon.health.set_state(DaemonState::Degraded);
            daemon
                .health
                .note("event source: none configured; publishing nothing");
            EventSource::None
        }
    };
    let policy = match config.chunk_mode {
        ChunkMode::Time => ChunkPolicy::Time {
            slice_us: config.chunk_us as u64,
        },
        ChunkMode::Count => ChunkPolicy::Count {
            events: config.chunk_events as usize,
        },
    };
    // A chunk waits at most this long for its slice to fill (quiet scenes, end of data).
    let stale_after =
        Duration::from_micros(config.chunk_us as u64 * 3).max(Duration::from_millis(3));
    let live = live_rgb.map(|camera| LivePairing::new(camera, pairer, epoch));
    let mut pump = Pump::new(
        source,
        (width, height),
        policy,
        stale_after,
        config.chunk_us as u64,
        EventsOut(events),
        FramesOut(rgb_out),
        rgb_source,
        live,
    );
    let stop = daemon.run_with_timers(&[], &[Duration::from_millis(2)], |health, event| {
        if event == LoopEvent::Timer(0) {
            pump.tick(health);
        }
    })?;
    pump.stop();
    tracing::info!(?stop, "capture stopped");
    Ok(())
}
