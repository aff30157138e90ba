//! The real box: the event camera over USB (Trigger In on) and the RGB camera (USB3 Vision or
//! V4L2) stream for the given minutes; every trigger edge and every frame goes through the
//! capture daemon's pairer, exactly as in the daemon. Without a reference clock for VSync, the
//! latency reported is the residual of each edge against the fitted clock model (its spread
//! is the jitter of the whole chain; its constant part is absorbed by the model's offset).
//!
//! Owns: the measurement run. Never: leaves a camera streaming (both threads are joined).

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use evsbox_capture::pairing::{FrameStamp, Pairer, Pairing, PairingConfig, PairingStats};
use evsbox_capture::rgb::live::LiveRgb;
use evsbox_capture::rgb::u3v::{U3vSettings, U3vSource};
use evsbox_capture::rgb::v4l2::V4l2Source;
use evsbox_capture::rgb::RgbSource;
use evsbox_capture::usb::live::{LiveConfig, LiveSource};
use evsbox_evt::codec::{AnyDecoder, EventFormat, EventSink, Polarity, TriggerEdge};

use crate::simulation::{FrameTiming, Measurement};

/// Which RGB camera to use.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RgbCamera {
    /// First USB3 Vision camera.
    U3v,
    /// V4L2 device node.
    V4l2(String),
}

/// Why the run could not happen.
#[derive(Debug, thiserror::Error)]
pub enum DeviceRunError {
    /// A camera never streamed.
    #[error("no data from the {which} within {seconds} s: {last_error}")]
    NoData {
        /// which camera
        which: &'static str,
        /// wait
        seconds: u64,
        /// its last error
        last_error: String,
    },
}

struct Edges<'a> {
    pairer: &'a mut Pairer,
    host_us: u64,
    clock: u64,
}

impl EventSink for Edges<'_> {
    fn cd(&mut self, t_us: u64, _: u16, _: u16, _: Polarity) {
        self.clock = self.clock.max(t_us);
    }
    fn cd_vector(&mut self, t_us: u64, _: u16, _: u16, _: u32, _: Polarity) {
        self.clock = self.clock.max(t_us);
    }
    fn trigger(&mut self, t_us: u64, _: u8, edge: TriggerEdge) {
        self.clock = self.clock.max(t_us);
        self.pairer
            .push_edge(t_us, edge == TriggerEdge::Rising, self.host_us);
    }
}

/// Measures for `minutes`.
pub fn run(
    minutes: f64,
    rgb: RgbCamera,
    fps: f64,
    expected_latency_us: i64,
) -> Result<Measurement, DeviceRunError> {
    let epoch = Instant::now();
    let mut events = LiveSource::spawn_usb(LiveConfig::default());
    let opener: evsbox_capture::rgb::live::Opener = match rgb {
        RgbCamera::U3v => Box::new(|| {
            U3vSource::open_first(&U3vSettings::default())
                .map(|s| Box::new(s) as Box<dyn RgbSource>)
        }),
        RgbCamera::V4l2(path) => Box::new(move || {
            V4l2Source::open(&path, 1280, 720, b"YUYV", 10_000)
                .map(|s| Box::new(s) as Box<dyn RgbSource>)
        }),
    };
    let mut frames = LiveRgb::spawn(opener, epoch);
    let wait = Duration::from_secs(10);
    let deadline = Instant::now() + wait;
    while Instant::now() < deadline
        && !(events.counters.connected.load(Ordering::Relaxed)
            && frames.counters.frames.load(Ordering::Relaxed) > 0)
    {
        std::thread::sleep(Duration::from_millis(50));
    }
    if !events.counters.connected.load(Ordering::Relaxed) {
        let last = events
            .counters
            .last_error
            .lock()
            .map(|s| s.clone())
            .unwrap_or_default();
        return Err(DeviceRunError::NoData {
            which: "event camera",
            seconds: wait.as_secs(),
            last_error: last,
        });
    }
    if frames.counters.frames.load(Ordering::Relaxed) == 0 {
        let last = frames
            .counters
            .last_error
            .lock()
            .map(|s| s.clone())
            .unwrap_or_default();
        return Err(DeviceRunError::NoData {
            which: "RGB camera",
            seconds: wait.as_secs(),
            last_error: last,
        });
    }
    let mut pairer = Pairer::new(PairingConfig {
        frame_period_us: (1e6 / fps) as u64,
        expected_host_latency_us: expected_latency_us,
        ..PairingConfig::default()
    });
    let mut decoder = AnyDecoder::new(EventFormat::Evt3, 1280, 720);
    let mut decisions = Vec::new();
    let mut device_times = std::collections::HashMap::new();
    let until = Instant::now() + Duration::from_secs_f64(minutes * 60.0);
    let mut clock = 0u64;
    while Instant::now() < until {
        while let Ok(buffer) = events.receiver.try_recv() {
            let mut sink = Edges {
                pairer: &mut pairer,
                host_us: epoch.elapsed().as_micros() as u64,
                clock,
            };
            decoder.decode(&buffer, &mut sink);
            clock = sink.clock;
        }
        pairer.advance_event_clock(clock);
        while let Ok((frame, host_us)) = frames.frames.try_recv() {
            device_times.insert(frame.frame_id, frame.device_timestamp_ns / 1000);
            pairer.push_frame(FrameStamp {
                frame_id: frame.frame_id,
                device_t_us: frame.device_timestamp_ns / 1000,
                host_us,
            });
        }
        pairer.poll(&mut decisions);
        std::thread::sleep(Duration::from_millis(2));
    }
    events.stop();
    frames.stop();
    let stats: PairingStats = pairer.stats();
    let mut timings = Vec::new();
    let slope = 1.0 + stats.drift_ppm * 1e-6;
    let mut previous: Option<(u64, u64)> = None;
    for d in &decisions {
        if let Pairing::Paired {
            frame_id,
            edge_t_us,
        } = *d
        {
            let device = device_times.get(&frame_id).copied().unwrap_or(0) as f64;
            let residual = edge_t_us as f64 - (stats.offset_us + slope * device);
            let jitter = match previous {
                Some((f0, e0)) if f0 + 1 == frame_id => {
                    let d0 = device_times.get(&f0).copied().unwrap_or(0) as f64;
                    (edge_t_us as f64 - e0 as f64) - slope * (device - d0)
                }
                _ => f64::NAN,
            };
            if jitter.is_finite() {
                timings.push(FrameTiming {
                    frame_id,
                    latency_us: residual,
                    jitter_us: jitter,
                });
            }
            previous = Some((frame_id, edge_t_us));
        } else {
            previous = None;
        }
    }
    Ok(Measurement {
        timings,
        decisions,
        stats,
        truth: Default::default(),
    })
}
