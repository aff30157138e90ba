//! A live RGB camera on its own thread: frames go through a bounded queue to the daemon loop
//! (a full queue drops the oldest-waiting frame and counts it; the camera is never blocked),
//! stamped with the host time of arrival for pairing.
//!
//! Owns: the camera thread. Never: pairs (the loop does, with the event stream's edges).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::{RgbError, RgbFrame, RgbSource};
use crate::worker::{sleep_unless_stopped, Worker};

/// Counters shared with the loop.
#[derive(Debug, Default)]
pub struct LiveRgbCounters {
    /// Frames handed over.
    pub frames: AtomicU64,
    /// Frames dropped because the loop was behind.
    pub dropped: AtomicU64,
    /// Errors (open failures, read failures).
    pub errors: AtomicU64,
    /// Last error in words.
    pub last_error: Mutex<String>,
}

/// The running camera thread.
pub struct LiveRgb {
    /// Frames in arrival order, with host arrival (µs since `epoch`).
    pub frames: Receiver<(RgbFrame, u64)>,
    /// Counters.
    pub counters: Arc<LiveRgbCounters>,
    worker: Worker,
}

/// Opens a source (retried with backoff when it fails).
pub type Opener = Box<dyn FnMut() -> Result<Box<dyn RgbSource>, RgbError> + Send>;

impl LiveRgb {
    /// Starts the thread; `epoch` is the host clock origin shared with the event side.
    pub fn spawn(mut open: Opener, epoch: Instant) -> Self {
        let (sender, frames): (SyncSender<(RgbFrame, u64)>, _) = std::sync::mpsc::sync_channel(4);
        let counters = Arc::new(LiveRgbCounters::default());
        let worker = {
            let counters = Arc::clone(&counters);
            Worker::spawn("evsbox-rgb", move |stop| {
                let mut backoff = Duration::from_secs(1);
                while !stop.load(Ordering::Relaxed) {
                    let mut source = match open() {
                        Ok(s) => s,
                        Err(e) => {
                            record(&counters, &e);
                            sleep_unless_stopped(&stop, backoff);
                            backoff = (backoff * 2).min(Duration::from_secs(30));
                            continue;
                        }
                    };
                    backoff = Duration::from_secs(1);
                    while !stop.load(Ordering::Relaxed) {
                        match source.next_frame() {
                            Ok(Some(frame)) => {
                                let host_us = epoch.elapsed().as_micros() as u64;
                                match sender.try_send((frame, host_us)) {
                                    Ok(()) => {
                                        counters.frames.fetch_add(1, Ordering::Relaxed);
                                    }
                                    Err(TrySendError::Full(_)) => {
                                        counters.dropped.fetch_add(1, Ordering::Relaxed);
                                    }
                                    Err(TrySendError::Disconnected(_)) => return,
                                }
                            }
                            Ok(None) => std::thread::sleep(Duration::from_millis(1)),
                            Err(e) => {
                                record(&counters, &e);
                                break;
                            }
                        }
                    }
                }
            })
        };
        Self {
            frames,
            counters,
            worker,
        }
    }

    /// Stops and joins the thread.
    pub fn stop(&mut self) {
        self.worker.stop();
    }
}

fn record(counters: &LiveRgbCounters, e: &RgbError) {
    tracing::warn!(error = %e, "RGB camera unavailable");
    // The message before the count: a reader that sees the count grow reads this error.
    if let Ok(mut last) = counters.last_error.lock() {
        *last = e.to_string();
    }
    counters.errors.fetch_add(1, Ordering::Release);
}
