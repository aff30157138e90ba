//! capture daemon: wires config, iceoryx2 and the event source. Logic lives in the library.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Context;
use evsbox_capture::chunker::{ChunkConsumer, ChunkInfo, ChunkPolicy, Chunker};
use evsbox_capture::pairing::{FrameStamp, Pairer, Pairing, PairingConfig};
use evsbox_capture::release::{release_due, AwaitingPairing};
use evsbox_capture::rgb::folder::FolderSource;
use evsbox_capture::rgb::live::LiveRgb;
use evsbox_capture::rgb::u3v::{U3vSettings, U3vSource};
use evsbox_capture::rgb::v4l2::V4l2Source;
use evsbox_capture::rgb::{RgbFrame, RgbSource};
use evsbox_capture::sources::raw_replay::{Pacing, RawReplay, ReplayState};
use evsbox_capture::test_pattern::TestPattern;
use evsbox_capture::usb::live::{LiveConfig, LiveSource};
use evsbox_capture::{CaptureConfig, ChunkMode, EventSourceKind, ReplayPacing, RgbSourceKind};
use evsbox_evt::codec::{AnyDecoder, EventFormat};
use evsbox_runtime::prelude::*;
use evsbox_schemas::prelude::*;

/// Wall time the loop gives the source per timer tick, so heartbeats keep flowing.
const PUMP_BUDGET: Duration = Duration::from_millis(20);

/// Publishes finished chunks and counts what went out.
struct ChunkPublisher {
    outbox: Outbox<PackedEvent, EventChunkHeader>,
    width: u16,
    height: u16,
    decode_errors: u64,
    cd: u64,
    triggers: u64,
    chunks: u64,
    errors: Vec<String>,
    /// Trigger edges (t, rising) for the pairer, when live RGB frames need pairing.
    collect_edges: bool,
    edges: Vec<(u64, bool)>,
    clock_us: u64,
}

impl ChunkConsumer for ChunkPublisher {
    fn chunk(&mut self, info: &ChunkInfo, packed: &[PackedEvent]) {
        self.clock_us = self.clock_us.max(info.last_t_us);
        if self.collect_edges && info.trigger_count > 0 {
            for e in packed.iter().filter(|e| e.kind() == EventKind::ExtTrigger) {
                self.edges.push((
                    info.base_t_us + e.dt_us as u64,
                    e.edge() == TriggerEdge::Rising,
                ));
            }
        }
        let mut header = EventChunkHeader::zeroed();
        header.base_t_us = info.base_t_us;
        header.first_t_us = info.first_t_us;
        header.last_t_us = info.last_t_us;
        header.cd_count = info.cd_count;
        header.trigger_count = info.trigger_count;
        header.width = self.width;
        header.height = self.height;
        header.decode_errors_total = self.decode_errors;
        header.dropped_chunks_total = self.outbox.failed_sends;
        match self.outbox.send_copy(header, packed) {
            Ok(()) => {
                self.cd += info.cd_count as u64;
                self.triggers += info.trigger_count as u64;
                self.chunks += 1;
            }
            // a slow subscriber never blocks the source: the chunk is dropped and counted
            Err(e) => self.errors.push(e.to_string()),
        }
    }
}

fn publish_frame(out: &mut Outbox<u8, RgbFrameHeader>, frame: &RgbFrame) -> Result<(), PortError> {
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
    out.send_copy(header, &frame.data)
}

enum Source {
    None,
    TestPattern(TestPattern, Instant),
    Replay(Box<RawReplay>, bool),
    Usb(Box<LiveSource>, Box<AnyDecoder>),
}

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("capture", DaemonArgs::from_env(), &[EVENTS, RGB_FRAMES]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: CaptureConfig = daemon.config.section("capture")?;
    let events: Outbox<PackedEvent, EventChunkHeader> =
        Outbox::open(&daemon.node, &EVENTS).context("event chunk publisher")?;
    let mut rgb_out: Outbox<u8, RgbFrameHeader> =
        Outbox::open(&daemon.node, &RGB_FRAMES).context("RGB frame publisher")?;
    let epoch = Instant::now();
    let mut live_rgb: Option<LiveRgb> = None;
    let mut rgb_source: Option<FolderSource> = None;
    let mut rgb_passes = 0u64;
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
    let mut pairer = Pairer::new(PairingConfig {
        frame_period_us: (1e6 / config.rgb_frame_rate_hz) as u64,
        expected_host_latency_us: config.rgb_expected_latency_us,
        ..PairingConfig::default()
    });
    let mut awaiting_pairing = AwaitingPairing::default();
    let mut decisions: Vec<Pairing> = Vec::new();
    let mut rgb_errors_seen = 0u64;

    let (mut width, mut height) = (config.width, config.height);
    let mut source = match config.event_source {
        EventSourceKind::TestPattern => {
            daemon.health.note(&format!(
                "event source: test pattern; RGB source: {:?}",
                config.rgb_source
            ));
            Source::TestPattern(
                TestPattern::new(width, height, config.test_pattern_rate_eps, config.chunk_us),
                Instant::now(),
            )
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
            Source::Replay(Box::new(replay), false)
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
            Source::Usb(
                Box::new(live),
                Box::new(AnyDecoder::new(EventFormat::Evt3, width, height)),
            )
        }
        EventSourceKind::None => {
            daemon.health.set_state(DaemonState::Degraded);
            daemon
                .health
                .note("event source: none configured; publishing nothing");
            Source::None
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
    let mut chunker = Chunker::new(
        policy,
        ChunkPublisher {
            outbox: events,
            width,
            height,
            decode_errors: 0,
            cd: 0,
            triggers: 0,
            chunks: 0,
            errors: Vec::new(),
            collect_edges: live_rgb.is_some(),
            edges: Vec::new(),
            clock_us: 0,
        },
    );
    // A chunk waits at most this long for its slice to fill (quiet scenes, end of data).
    let stale_after =
        Duration::from_micros(config.chunk_us as u64 * 3).max(Duration::from_millis(3));
    let mut pattern_buffer = Vec::new();
    let mut usb_was_connected = false;
    let mut usb_failures_seen = 0u64;
    let stop = daemon.run_with_timers(&[], &[Duration::from_millis(2)], |health, event| {
        if event != LoopEvent::Timer(0) {
            return;
        }
        let before = {
            let c = chunker.consumer();
            (c.cd, c.triggers, c.chunks)
        };
        match &mut source {
            Source::None => {}
            Source::TestPattern(pattern, started) => {
                let now_us = started.elapsed().as_micros() as u64;
                while pattern.next_begin_us() + config.chunk_us as u64 <= now_us {
                    let span = pattern.next_chunk(&mut pattern_buffer);
                    let time_of = |e: Option<&PackedEvent>| {
                        e.map_or(span.begin_us, |e| span.begin_us + e.dt_us as u64)
                    };
                    let info = ChunkInfo {
                        base_t_us: span.begin_us,
                        first_t_us: time_of(pattern_buffer.first()),
                        last_t_us: time_of(pattern_buffer.last()),
                        cd_count: span.cd_count,
                        trigger_count: span.trigger_count,
                    };
                    chunker.consumer_mut().chunk(&info, &pattern_buffer);
                }
            }
            Source::Replay(replay, finished) => {
                if !*finished {
                    chunker.consumer_mut().decode_errors = replay.decode_errors();
                    match replay.pump(&mut chunker, PUMP_BUDGET) {
                        Ok(ReplayState::Running) => {}
                        Ok(ReplayState::Finished) => {
                            chunker.flush();
                            *finished = true;
                            health.note("replay finished; publishing nothing more");
                        }
                        Err(e) => {
                            chunker.flush();
                            *finished = true;
                            health.error(e);
                        }
                    }
                    health.set_counter("decode_errors", replay.decode_errors());
                    health.set_counter("replay_loops", replay.loops_done);
                }
            }
            Source::Usb(live, decoder) => {
                let deadline = Instant::now() + PUMP_BUDGET;
                while Instant::now() < deadline {
                    let Ok(buffer) = live.receiver.try_recv() else {
                        break;
                    };
                    decoder.decode(&buffer, &mut chunker);
                }
                chunker.consumer_mut().decode_errors = decoder.stats().errors();
                let counters = &live.counters;
                let connected = counters.connected.load(Ordering::Relaxed);
                if connected != usb_was_connected {
                    health.note(if connected {
                        "event source: live USB camera (EVT3), streaming"
                    } else {
                        "event source: live USB camera, disconnected; retrying with backoff"
                    });
                    health.set_state(if connected {
                        DaemonState::Running
                    } else {
                        DaemonState::Degraded
                    });
                    usb_was_connected = connected;
                }
                let failures = counters.failures.load(Ordering::Relaxed);
                if failures > usb_failures_seen {
                    usb_failures_seen = failures;
                    if let Ok(last) = counters.last_error.lock() {
                        health.error(&*last);
                    }
                }
                health.set_counter("usb_errors", failures);
                health.set_counter(
                    "usb_dropped_buffers",
                    counters.stream.dropped_buffers.load(Ordering::Relaxed),
                );
                health.set_counter("decode_errors", decoder.stats().errors());
            }
        }
        chunker.flush_stale(Instant::now(), stale_after);
        // RGB frames of a recording go out once the event clock has passed the end of their
        // exposure, after the events up to there: the order a camera delivers them in.
        let event_clock = match &source {
            Source::Replay(replay, finished) => Some(if *finished {
                u64::MAX
            } else {
                replay.clock_us()
            }),
            Source::TestPattern(pattern, _) => Some(pattern.next_begin_us()),
            _ => None,
        };
        // A looping replay starts its next pass on a later clock: the folder's frames follow.
        let replay_pass = match &source {
            Source::Replay(replay, _) => Some((replay.loops_done, replay.loop_offset_us())),
            _ => None,
        };
        if let (Some(frames), Some(clock)) = (rgb_source.as_mut(), event_clock) {
            loop {
                let released = release_due(frames, clock, &mut || chunker.flush(), &mut |frame| {
                    match publish_frame(&mut rgb_out, &frame) {
                        Ok(()) => health.add_with_rate("rgb_frames", 1),
                        Err(e) => health.error(e),
                    }
                });
                if let Err(e) = released {
                    health.error(e);
                }
                match replay_pass {
                    Some((passes, offset)) if passes > rgb_passes => {
                        // The old pass's frames all went out above: the clock is past them.
                        let unsent = frames.follow_loop(offset);
                        health.add("rgb_frames_past_loop_end", unsent as u64);
                        rgb_passes = passes;
                    }
                    _ => break,
                }
            }
        }
        if let Some(live) = &live_rgb {
            // Live frames: pair each with its rising edge on the event clock.
            let now_us = epoch.elapsed().as_micros() as u64;
            let publisher = chunker.consumer_mut();
            for (t, rising) in publisher.edges.drain(..) {
                pairer.push_edge(t, rising, now_us);
            }
            pairer.advance_event_clock(publisher.clock_us);
            while let Ok((frame, host_us)) = live.frames.try_recv() {
                pairer.push_frame(FrameStamp {
                    frame_id: frame.frame_id,
                    device_t_us: frame.device_timestamp_ns / 1000,
                    host_us,
                });
                awaiting_pairing.push(frame);
            }
            pairer.poll(&mut decisions);
            for decision in decisions.drain(..) {
                if let Some(frame) = awaiting_pairing.decide(&decision) {
                    if let Err(e) = publish_frame(&mut rgb_out, &frame) {
                        health.error(e);
                    }
                }
            }
            awaiting_pairing.trim();
            health.set_counter("rgb_frames_dropped_undecided", awaiting_pairing.dropped());
            let stats = pairer.stats();
            health.set_counter("rgb_frames", live.counters.frames.load(Ordering::Relaxed));
            health.set_counter("rgb_dropped", live.counters.dropped.load(Ordering::Relaxed));
            health.set_counter("paired_frames", stats.paired);
            health.set_counter("unmatched_frames", stats.unmatched_frames);
            health.set_counter("double_edges", stats.double_edges);
            health.gauge("clock_offset_us", stats.offset_us);
            health.gauge("clock_drift_ppm", stats.drift_ppm);
            let errors = live.counters.errors.load(Ordering::Relaxed);
            if errors > rgb_errors_seen {
                rgb_errors_seen = errors;
                if let Ok(last) = live.counters.last_error.lock() {
                    health.error(&*last);
                }
            }
        }
        let publisher = chunker.consumer_mut();
        for e in publisher.errors.drain(..) {
            health.error(e);
        }
        health.add_with_rate("events", publisher.cd - before.0);
        health.add_with_rate("triggers", publisher.triggers - before.1);
        health.add("chunks", publisher.chunks - before.2);
        health.set_counter("dropped_chunks", publisher.outbox.failed_sends);
    })?;
    if let Source::Usb(live, _) = &mut source {
        live.stop();
    }
    if let Some(live) = &mut live_rgb {
        live.stop();
    }
    tracing::info!(?stop, "capture stopped");
    Ok(())
}
