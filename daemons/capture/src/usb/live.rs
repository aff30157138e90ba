//! The live camera as a source: a thread that opens the board, brings the sensor up, streams
//! bulk data into a bounded queue, and on unplug or error reports it and tries again with
//! exponential backoff (1 s doubling to 30 s, back to 1 s after a session that lasted).
//!
//! Owns: the USB thread and its counters. Never: blocks on the consumer (a full queue drops
//! the buffer and counts it), or gives up while the daemon runs.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::worker::{sleep_unless_stopped, Worker};

use super::async_bulk::{BulkStream, BulkStreamConfig, StreamCounters};
use super::evk4::Evk4;
use super::rusb_device::{RusbBoard, RusbCommands};
use super::{UsbError, ENDPOINT_DATA_IN};

/// Settings of a live session.
#[derive(Debug, Clone)]
pub struct LiveConfig {
    /// ERC limit, events/s (0 = off).
    pub erc_events_per_s: u64,
    /// Transfers in flight.
    pub transfers: usize,
    /// Bytes per transfer.
    pub transfer_bytes: usize,
    /// Buffers the queue to the decoder holds.
    pub queue_buffers: usize,
    /// Wait after the start sequence (OpenEB: 1 s).
    pub settle: Duration,
    /// First reconnection delay.
    pub backoff_initial: Duration,
    /// Longest reconnection delay.
    pub backoff_max: Duration,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            erc_events_per_s: 50_000_000,
            transfers: 20,
            transfer_bytes: 128 << 10,
            queue_buffers: 256,
            settle: Duration::from_secs(1),
            backoff_initial: Duration::from_secs(1),
            backoff_max: Duration::from_secs(30),
        }
    }
}

/// What the USB thread reports.
#[derive(Debug, Default)]
pub struct LiveCounters {
    /// Data path counters of the current and past sessions.
    pub stream: Arc<StreamCounters>,
    /// A session is streaming now.
    pub connected: AtomicBool,
    /// Sessions started.
    pub sessions: AtomicU64,
    /// Failed attempts and lost sessions.
    pub failures: AtomicU64,
    /// Last error, in words.
    pub last_error: Mutex<String>,
}

/// Everything an attempt needs.
pub struct SessionContext<'a> {
    /// Settings.
    pub config: &'a LiveConfig,
    /// Set when the daemon stops.
    pub stop: &'a AtomicBool,
    /// Where data buffers go.
    pub sender: &'a SyncSender<Vec<u8>>,
    /// Counters.
    pub counters: &'a LiveCounters,
}

/// One attempt: open, stream until `stop` (Ok) or failure (Err).
pub type Attempt = Box<dyn FnMut(&SessionContext) -> Result<(), UsbError> + Send>;

/// The running source.
pub struct LiveSource {
    /// Data buffers in stream order.
    pub receiver: Receiver<Vec<u8>>,
    /// Shared counters.
    pub counters: Arc<LiveCounters>,
    worker: Worker,
}

impl LiveSource {
    /// Starts the USB thread with the real board.
    pub fn spawn_usb(config: LiveConfig) -> Self {
        Self::spawn(config, Box::new(rusb_session))
    }

    /// Starts the USB thread with `attempt` (tests pass a fake).
    pub fn spawn(config: LiveConfig, mut attempt: Attempt) -> Self {
        let (sender, receiver) = std::sync::mpsc::sync_channel(config.queue_buffers);
        let counters = Arc::new(LiveCounters::default());
        let worker = {
            let counters = Arc::clone(&counters);
            Worker::spawn("evsbox-usb", move |stop| {
                supervise(&config, &stop, &sender, &counters, &mut attempt)
            })
        };
        Self {
            receiver,
            counters,
            worker,
        }
    }

    /// Stops the thread and waits for it.
    pub fn stop(&mut self) {
        self.worker.stop();
    }
}

fn supervise(
    config: &LiveConfig,
    stop: &AtomicBool,
    sender: &SyncSender<Vec<u8>>,
    counters: &LiveCounters,
    attempt: &mut Attempt,
) {
    let mut backoff = config.backoff_initial;
    while !stop.load(Ordering::Relaxed) {
        let started = Instant::now();
        counters.sessions.fetch_add(1, Ordering::Relaxed);
        let context = SessionContext {
            config,
            stop,
            sender,
            counters,
        };
        let result = attempt(&context);
        counters.connected.store(false, Ordering::Relaxed);
        match result {
            Ok(()) => return,
            Err(e) => {
                tracing::warn!(error = %e, retry_in_s = backoff.as_secs_f64(), "event camera unavailable");
                // The message first: a reader that sees the count grow reads this error, not
                // an empty or older one (the daemon reported "" once when the count led).
                if let Ok(mut last) = counters.last_error.lock() {
                    *last = e.to_string();
                }
                counters.failures.fetch_add(1, Ordering::Release);
            }
        }
        if started.elapsed() > Duration::from_secs(10) {
            backoff = config.backoff_initial;
        }
        sleep_unless_stopped(stop, backoff);
        backoff = (backoff * 2).min(config.backoff_max);
    }
}

/// One session with the real board.
fn rusb_session(ctx: &SessionContext) -> Result<(), UsbError> {
    let board = RusbBoard::open_first()?;
    let mut camera = Evk4::open(RusbCommands::new(&board))?;
    tracing::info!(device = %board.description, sensor = ?camera.sensor, "event camera found");
    camera.start(ctx.config.erc_events_per_s, ctx.config.settle)?;
    let stream = BulkStream::start(
        &board.context,
        &board.handle,
        BulkStreamConfig {
            endpoint: ENDPOINT_DATA_IN,
            transfers: ctx.config.transfers,
            size: ctx.config.transfer_bytes,
            timeout: Duration::from_millis(100),
        },
        ctx.sender.clone(),
        Arc::clone(&ctx.counters.stream),
    )?;
    ctx.counters.connected.store(true, Ordering::Relaxed);
    while !ctx.stop.load(Ordering::Relaxed) {
        stream.handle_events(Duration::from_millis(100))?;
        if stream.disconnected() {
            return Err(UsbError::NoDevice);
        }
    }
    drop(stream);
    camera.stop()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reconnects_with_backoff_and_keeps_stream_order() {
        let config = LiveConfig {
            backoff_initial: Duration::from_millis(1),
            backoff_max: Duration::from_millis(4),
            queue_buffers: 64,
            ..LiveConfig::default()
        };
        let mut attempt_no = 0u32;
        let mut next_buffer = 0u8;
        let attempt: Attempt = Box::new(move |ctx: &SessionContext| {
            attempt_no += 1;
            match attempt_no {
                1 | 2 => Err(UsbError::NotFound {
                    looked_for: "04b4:00f5".into(),
                }),
                3 => {
                    ctx.counters.connected.store(true, Ordering::Relaxed);
                    for _ in 0..3 {
                        ctx.sender.send(vec![next_buffer]).unwrap();
                        next_buffer += 1;
                    }
                    Err(UsbError::NoDevice)
                }
                _ => {
                    ctx.counters.connected.store(true, Ordering::Relaxed);
                    while !ctx.stop.load(Ordering::Relaxed) {
                        if next_buffer < 6 {
                            ctx.sender.send(vec![next_buffer]).unwrap();
                            next_buffer += 1;
                        }
                        std::thread::sleep(Duration::from_millis(1));
                    }
                    Ok(())
                }
            }
        });
        let mut source = LiveSource::spawn(config, attempt);
        let mut got = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(5);
        while got.len() < 6 && Instant::now() < deadline {
            if let Ok(b) = source.receiver.recv_timeout(Duration::from_millis(50)) {
                got.push(b[0]);
            }
        }
        assert_eq!(got, vec![0, 1, 2, 3, 4, 5]);
        assert!(source.counters.connected.load(Ordering::Relaxed));
        assert_eq!(source.counters.failures.load(Ordering::Relaxed), 3);
        assert_eq!(source.counters.sessions.load(Ordering::Relaxed), 4);
        assert_eq!(
            *source.counters.last_error.lock().unwrap(),
            UsbError::NoDevice.to_string()
        );
        source.stop();
        assert!(!source.counters.connected.load(Ordering::Relaxed));
    }
}
