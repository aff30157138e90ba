//! Bulk data streaming with several transfers in flight (OpenEB: 20 × 128 KiB, 100 ms
//! timeouts), through libusb's asynchronous API, which rusb does not wrap.
//!
//! Completed transfers are handed over in completion order (= stream order) through a bounded
//! channel; when the consumer is behind, the buffer is dropped and counted instead of
//! blocking the USB event thread. A transfer that reports the device gone ends the stream.
//!
//! Owns: the transfers and their buffers until every callback has returned. Never: frees a
//! transfer that libusb still owns.

use std::os::raw::{c_int, c_void};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::Arc;
use std::time::Duration;

use rusb::ffi::{self, constants};
use rusb::{Context, DeviceHandle, UsbContext};

use super::UsbError;

/// Counters shared with the consumer.
#[derive(Debug, Default)]
pub struct StreamCounters {
    /// Buffers handed over.
    pub buffers: AtomicU64,
    /// Bytes handed over.
    pub bytes: AtomicU64,
    /// Buffers dropped because the consumer was behind.
    pub dropped_buffers: AtomicU64,
    /// Transfer errors other than timeouts.
    pub transfer_errors: AtomicU64,
    /// Set when the device went away.
    pub disconnected: AtomicBool,
}

struct Shared {
    sender: SyncSender<Vec<u8>>,
    counters: Arc<StreamCounters>,
    stopping: AtomicBool,
    in_flight: AtomicUsize,
}

struct Slot {
    transfer: *mut ffi::libusb_transfer,
    _buffer: Box<[u8]>,
}

/// A running stream; dropping it cancels and reaps every transfer.
pub struct BulkStream {
    context: Context,
    shared: Arc<Shared>,
    slots: Vec<Slot>,
}

extern "system" fn on_complete(transfer: *mut ffi::libusb_transfer) {
    // SAFETY: libusb passes back the transfer we submitted; its user_data is the `Shared`
    // that BulkStream keeps alive until in_flight is zero.
    let (shared, status, data) = unsafe {
        let t = &*transfer;
        let shared = &*(t.user_data as *const Shared);
        let len = t.actual_length.max(0) as usize;
        (shared, t.status, std::slice::from_raw_parts(t.buffer, len))
    };
    if !data.is_empty() {
        match shared.sender.try_send(data.to_vec()) {
            Ok(()) => {
                shared.counters.buffers.fetch_add(1, Ordering::Relaxed);
                shared
                    .counters
                    .bytes
                    .fetch_add(data.len() as u64, Ordering::Relaxed);
            }
            Err(TrySendError::Full(_)) => {
                shared
                    .counters
                    .dropped_buffers
                    .fetch_add(1, Ordering::Relaxed);
            }
            Err(TrySendError::Disconnected(_)) => shared.stopping.store(true, Ordering::Relaxed),
        }
    }
    let resubmit = match status {
        constants::LIBUSB_TRANSFER_COMPLETED | constants::LIBUSB_TRANSFER_TIMED_OUT => true,
        constants::LIBUSB_TRANSFER_NO_DEVICE => {
            shared.counters.disconnected.store(true, Ordering::Relaxed);
            false
        }
        constants::LIBUSB_TRANSFER_CANCELLED => false,
        _ => {
            shared
                .counters
                .transfer_errors
                .fetch_add(1, Ordering::Relaxed);
            true
        }
    };
    // SAFETY: the transfer is ours and not in flight while its callback runs.
    if resubmit
        && !shared.stopping.load(Ordering::Relaxed)
        && unsafe { ffi::libusb_submit_transfer(transfer) } == 0
    {
        return;
    }
    shared.in_flight.fetch_sub(1, Ordering::AcqRel);
}

/// Shape of a stream.
#[derive(Debug, Clone, Copy)]
pub struct BulkStreamConfig {
    /// Bulk IN endpoint.
    pub endpoint: u8,
    /// Transfers kept in flight.
    pub transfers: usize,
    /// Bytes per transfer.
    pub size: usize,
    /// Per-transfer timeout (a timed-out transfer hands over what it has and is resubmitted).
    pub timeout: Duration,
}

impl BulkStream {
    /// Submits the transfers of `config` on `handle`; buffers go to `sender`.
    pub fn start(
        context: &Context,
        handle: &DeviceHandle<Context>,
        config: BulkStreamConfig,
        sender: SyncSender<Vec<u8>>,
        counters: Arc<StreamCounters>,
    ) -> Result<Self, UsbError> {
        let BulkStreamConfig {
            endpoint,
            transfers,
            size,
            timeout,
        } = config;
        let shared = Arc::new(Shared {
            sender,
            counters,
            stopping: AtomicBool::new(false),
            in_flight: AtomicUsize::new(0),
        });
        let mut stream = Self {
            context: context.clone(),
            shared,
            slots: Vec::with_capacity(transfers),
        };
        for _ in 0..transfers {
            let mut buffer = vec![0u8; size].into_boxed_slice();
            // SAFETY: plain allocation of a transfer without iso packets.
            let transfer = unsafe { ffi::libusb_alloc_transfer(0) };
            if transfer.is_null() {
                return Err(UsbError::Usb("libusb_alloc_transfer failed".into()));
            }
            // SAFETY: the buffer and `Shared` outlive the transfer (both are freed only after
            // the transfer is reaped in Drop); the handle outlives the stream by contract.
            let rc = unsafe {
                ffi::libusb_fill_bulk_transfer(
                    transfer,
                    handle.as_raw(),
                    endpoint,
                    buffer.as_mut_ptr(),
                    size as c_int,
                    on_complete,
                    Arc::as_ptr(&stream.shared) as *mut c_void,
                    timeout.as_millis() as u32,
                );
                ffi::libusb_submit_transfer(transfer)
            };
            stream.slots.push(Slot {
                transfer,
                _buffer: buffer,
            });
            if rc != 0 {
                return Err(UsbError::Usb(format!(
                    "libusb_submit_transfer failed ({rc})"
                )));
            }
            stream.shared.in_flight.fetch_add(1, Ordering::AcqRel);
        }
        Ok(stream)
    }

    /// Runs libusb's event handling for up to `timeout`; callbacks run inside.
    pub fn handle_events(&self, timeout: Duration) -> Result<(), UsbError> {
        self.context
            .handle_events(Some(timeout))
            .map_err(|e| super::rusb_device::usb_error(e, "event handling"))
    }

    /// True when the device went away.
    pub fn disconnected(&self) -> bool {
        self.shared.counters.disconnected.load(Ordering::Relaxed)
    }
}

impl Drop for BulkStream {
    fn drop(&mut self) {
        self.shared.stopping.store(true, Ordering::Relaxed);
        for slot in &self.slots {
            // SAFETY: cancelling a transfer that is not in flight is a harmless error code.
            unsafe { ffi::libusb_cancel_transfer(slot.transfer) };
        }
        // Reap: every callback must have returned before buffers and transfers are freed.
        let mut rounds = 0;
        while self.shared.in_flight.load(Ordering::Acquire) > 0 && rounds < 100 {
            let _ = self.context.handle_events(Some(Duration::from_millis(20)));
            rounds += 1;
        }
        if self.shared.in_flight.load(Ordering::Acquire) > 0 {
            // libusb still owns some transfers: leaking them is the only safe choice.
            tracing::error!("USB transfers did not complete after cancel; leaking their buffers");
            for slot in self.slots.drain(..) {
                std::mem::forget(slot._buffer);
            }
            return;
        }
        for slot in &self.slots {
            // SAFETY: no transfer is in flight any more.
            unsafe { ffi::libusb_free_transfer(slot.transfer) };
        }
    }
}
