//! Bulk data streaming with several transfers in flight (OpenEB: 20 × 128 KiB, 100 ms
//! timeouts), through libusb's asynchronous API, which rusb does not wrap.
//!
//! Completed transfers are handed over in completion order (= stream order) through a bounded
//! channel; when the consumer is behind, the buffer is dropped and counted instead of
//! blocking the USB event thread. A transfer that reports the device gone ends the stream.
//!
//! Owns: the transfers and their buffers until every callback has returned. Never: frees a
//! transfer, its buffer or the state its callback reads while libusb still owns it.

use std::marker::PhantomData;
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

/// The libusb calls a stream makes. [`Libusb`] is the real one; the unit tests drive a fake
/// that completes transfers, and withholds cancelled ones, on command.
trait Engine {
    /// `libusb_alloc_transfer(0)`; null on failure.
    fn alloc() -> *mut ffi::libusb_transfer;
    /// `libusb_submit_transfer`.
    ///
    /// # Safety
    /// `transfer` came from [`Engine::alloc`], is filled and not in flight.
    unsafe fn submit(transfer: *mut ffi::libusb_transfer) -> c_int;
    /// `libusb_cancel_transfer` (an error code when not in flight, which is harmless).
    ///
    /// # Safety
    /// `transfer` came from [`Engine::alloc`] and is not freed.
    unsafe fn cancel(transfer: *mut ffi::libusb_transfer);
    /// `libusb_free_transfer`.
    ///
    /// # Safety
    /// `transfer` came from [`Engine::alloc`] and is not in flight.
    unsafe fn free(transfer: *mut ffi::libusb_transfer);
    /// Runs event handling for up to `timeout`; completion callbacks run inside.
    fn handle_events(&self, timeout: Duration) -> Result<(), UsbError>;
}

/// libusb itself, on one context.
struct Libusb(Context);

impl Engine for Libusb {
    fn alloc() -> *mut ffi::libusb_transfer {
        // SAFETY: plain allocation of a transfer without iso packets.
        unsafe { ffi::libusb_alloc_transfer(0) }
    }
    unsafe fn submit(transfer: *mut ffi::libusb_transfer) -> c_int {
        ffi::libusb_submit_transfer(transfer)
    }
    unsafe fn cancel(transfer: *mut ffi::libusb_transfer) {
        ffi::libusb_cancel_transfer(transfer);
    }
    unsafe fn free(transfer: *mut ffi::libusb_transfer) {
        ffi::libusb_free_transfer(transfer)
    }
    fn handle_events(&self, timeout: Duration) -> Result<(), UsbError> {
        self.0
            .handle_events(Some(timeout))
            .map_err(|e| super::rusb_device::usb_error(e, "event handling"))
    }
}

/// A running stream; dropping it cancels and reaps every transfer.
///
/// The lifetime ties the stream to the device handle its transfers were submitted on: the
/// handle cannot be closed while the stream runs.
pub struct BulkStream<'h> {
    inner: Stream<Libusb>,
    _handle: PhantomData<&'h DeviceHandle<Context>>,
}

struct Stream<E: Engine> {
    engine: E,
    shared: Arc<Shared>,
    slots: Vec<Slot>,
}

/// Each transfer in flight holds one strong count of its stream's `Shared`, as its
/// `user_data`, and gives it back only when libusb has returned it for good. A stream
/// dropped while libusb still holds transfers (the leak path of `Drop`) therefore leaves
/// `Shared` alive for their late callbacks.
extern "system" fn on_complete<E: Engine>(transfer: *mut ffi::libusb_transfer) {
    // SAFETY: libusb passes back the transfer we submitted; its user_data is a strong count
    // of `Shared` (from `Arc::into_raw`) that is released below, and its buffer is alive
    // (freed only after reaping, or leaked).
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
    if resubmit && !shared.stopping.load(Ordering::Relaxed) && unsafe { E::submit(transfer) } == 0 {
        return;
    }
    shared.in_flight.fetch_sub(1, Ordering::AcqRel);
    // SAFETY: the transfer is back for good; its count of `Shared` is released once, and
    // `shared` is not used after this.
    unsafe { drop(Arc::from_raw((*transfer).user_data as *const Shared)) };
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

impl<'h> BulkStream<'h> {
    /// Submits the transfers of `config` on `handle`; buffers go to `sender`.
    pub fn start(
        context: &Context,
        handle: &'h DeviceHandle<Context>,
        config: BulkStreamConfig,
        sender: SyncSender<Vec<u8>>,
        counters: Arc<StreamCounters>,
    ) -> Result<Self, UsbError> {
        let inner = Stream::start(
            Libusb(context.clone()),
            handle.as_raw(),
            config,
            sender,
            counters,
        )?;
        Ok(Self {
            inner,
            _handle: PhantomData,
        })
    }

    /// Runs libusb's event handling for up to `timeout`; callbacks run inside.
    pub fn handle_events(&self, timeout: Duration) -> Result<(), UsbError> {
        self.inner.engine.handle_events(timeout)
    }

    /// True when the device went away.
    pub fn disconnected(&self) -> bool {
        self.inner
            .shared
            .counters
            .disconnected
            .load(Ordering::Relaxed)
    }
}

impl<E: Engine> Stream<E> {
    fn start(
        engine: E,
        handle: *mut ffi::libusb_device_handle,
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
            engine,
            shared,
            slots: Vec::with_capacity(transfers),
        };
        for _ in 0..transfers {
            let mut buffer = vec![0u8; size].into_boxed_slice();
            let transfer = E::alloc();
            if transfer.is_null() {
                return Err(UsbError::Usb("libusb_alloc_transfer failed".into()));
            }
            let user_data = Arc::into_raw(Arc::clone(&stream.shared)) as *mut c_void;
            // SAFETY: the buffer outlives the transfer (freed only after the transfer is
            // reaped in Drop, or leaked with it); `user_data` is a strong count of `Shared`
            // the transfer owns; the handle outlives the stream (the `'h` of BulkStream).
            let rc = unsafe {
                ffi::libusb_fill_bulk_transfer(
                    transfer,
                    handle,
                    endpoint,
                    buffer.as_mut_ptr(),
                    size as c_int,
                    on_complete::<E>,
                    user_data,
                    timeout.as_millis() as u32,
                );
                E::submit(transfer)
            };
            stream.slots.push(Slot {
                transfer,
                _buffer: buffer,
            });
            if rc != 0 {
                // SAFETY: never submitted, so the count is still ours to give back.
                unsafe { drop(Arc::from_raw(user_data as *const Shared)) };
                return Err(UsbError::Usb(format!(
                    "libusb_submit_transfer failed ({rc})"
                )));
            }
            stream.shared.in_flight.fetch_add(1, Ordering::AcqRel);
        }
        Ok(stream)
    }
}

impl<E: Engine> Drop for Stream<E> {
    fn drop(&mut self) {
        self.shared.stopping.store(true, Ordering::Relaxed);
        for slot in &self.slots {
            // SAFETY: cancelling a transfer that is not in flight is a harmless error code.
            unsafe { E::cancel(slot.transfer) };
        }
        // Reap: every callback must have returned before buffers and transfers are freed.
        let mut rounds = 0;
        while self.shared.in_flight.load(Ordering::Acquire) > 0 && rounds < 100 {
            let _ = self.engine.handle_events(Duration::from_millis(20));
            rounds += 1;
        }
        let stuck = self.shared.in_flight.load(Ordering::Acquire);
        if stuck > 0 {
            // libusb still owns some transfers: leaking their buffers and transfers is the
            // only safe choice. Their counts keep `Shared` alive for their late callbacks.
            tracing::error!(
                stuck,
                "USB transfers did not complete after cancel; leaking their buffers"
            );
            for slot in self.slots.drain(..) {
                std::mem::forget(slot._buffer);
            }
            return;
        }
        for slot in &self.slots {
            // SAFETY: no transfer is in flight any more.
            unsafe { E::free(slot.transfer) };
        }
    }
}

#[cfg(test)]
mod tests {
    //! A fake libusb: transfers complete with four bytes each time events are handled, and
    //! while `HOLD` is set nothing completes, not even a cancelled transfer — what a wedged
    //! host controller does, and what sends `Drop` down its leak path.
    use super::*;
    use std::cell::{Cell, RefCell};
    use std::sync::mpsc::sync_channel;

    thread_local! {
        static QUEUED: RefCell<Vec<*mut ffi::libusb_transfer>> = const { RefCell::new(Vec::new()) };
        static CANCELLED: RefCell<Vec<*mut ffi::libusb_transfer>> = const { RefCell::new(Vec::new()) };
        static HOLD: Cell<bool> = const { Cell::new(false) };
        static ALLOCATED: Cell<usize> = const { Cell::new(0) };
    }

    extern "system" fn never_called(_: *mut ffi::libusb_transfer) {}

    struct Fake;

    impl Engine for Fake {
        fn alloc() -> *mut ffi::libusb_transfer {
            ALLOCATED.set(ALLOCATED.get() + 1);
            Box::into_raw(Box::new(ffi::libusb_transfer {
                dev_handle: std::ptr::null_mut(),
                flags: 0,
                endpoint: 0,
                transfer_type: 0,
                timeout: 0,
                status: 0,
                length: 0,
                actual_length: 0,
                callback: never_called,
                user_data: std::ptr::null_mut(),
                buffer: std::ptr::null_mut(),
                num_iso_packets: 0,
                iso_packet_desc: [],
            }))
        }
        unsafe fn submit(transfer: *mut ffi::libusb_transfer) -> c_int {
            QUEUED.with_borrow_mut(|q| q.push(transfer));
            0
        }
        unsafe fn cancel(transfer: *mut ffi::libusb_transfer) {
            if QUEUED.with_borrow(|q| q.contains(&transfer)) {
                CANCELLED.with_borrow_mut(|c| c.push(transfer));
            }
        }
        unsafe fn free(transfer: *mut ffi::libusb_transfer) {
            ALLOCATED.set(ALLOCATED.get() - 1);
            drop(Box::from_raw(transfer));
        }
        fn handle_events(&self, _timeout: Duration) -> Result<(), UsbError> {
            if HOLD.get() {
                return Ok(());
            }
            for transfer in QUEUED.take() {
                let cancelled = CANCELLED.with_borrow_mut(|c| {
                    let was = c.contains(&transfer);
                    c.retain(|t| *t != transfer);
                    was
                });
                // SAFETY: the transfer is queued, so allocated, filled and ours to complete.
                unsafe {
                    let t = &mut *transfer;
                    if cancelled {
                        t.status = constants::LIBUSB_TRANSFER_CANCELLED;
                        t.actual_length = 0;
                    } else {
                        t.status = constants::LIBUSB_TRANSFER_COMPLETED;
                        std::ptr::copy_nonoverlapping([1u8, 2, 3, 4].as_ptr(), t.buffer, 4);
                        t.actual_length = 4;
                    }
                    (t.callback)(transfer);
                }
            }
            Ok(())
        }
    }

    /// A stream of three 16-byte transfers on the fake, its counters and its channel.
    fn three_transfers() -> (
        Stream<Fake>,
        Arc<StreamCounters>,
        std::sync::mpsc::Receiver<Vec<u8>>,
    ) {
        let counters = Arc::new(StreamCounters::default());
        let (sender, receiver) = sync_channel(16);
        let config = BulkStreamConfig {
            endpoint: 0x81,
            transfers: 3,
            size: 16,
            timeout: Duration::from_millis(100),
        };
        let stream = Stream::start(
            Fake,
            std::ptr::null_mut(),
            config,
            sender,
            Arc::clone(&counters),
        )
        .unwrap();
        (stream, counters, receiver)
    }

    #[test]
    fn a_stream_reaps_and_frees_every_transfer_when_dropped() {
        let (stream, counters, receiver) = three_transfers();
        stream.engine.handle_events(Duration::ZERO).unwrap();
        stream.engine.handle_events(Duration::ZERO).unwrap();
        assert_eq!(counters.buffers.load(Ordering::Relaxed), 6);
        drop(stream);
        assert_eq!(ALLOCATED.get(), 0, "every transfer freed");
        assert_eq!(Arc::strong_count(&counters), 1, "the stream's state freed");
        assert_eq!(
            receiver.iter().count(),
            6,
            "the channel closes after the buffers"
        );
    }

    #[test]
    fn a_stream_dropped_with_transfers_stuck_in_flight_keeps_their_state_alive() {
        let (stream, counters, receiver) = three_transfers();
        stream.engine.handle_events(Duration::ZERO).unwrap();
        HOLD.set(true);
        drop(stream);
        // The leak path: libusb still holds three transfers whose callbacks will read the
        // stream's state. It must outlive the stream (before the fix, the stream freed it).
        assert_eq!(
            Arc::strong_count(&counters),
            2,
            "the stream's state is alive while transfers are in flight"
        );
        assert_eq!(ALLOCATED.get(), 3, "transfers in flight are not freed");
        // The late completions (of the cancels) run against live state, are not
        // resubmitted, and release it.
        HOLD.set(false);
        Fake.handle_events(Duration::ZERO).unwrap();
        assert!(QUEUED.with_borrow(|q| q.is_empty()), "nothing resubmitted");
        assert_eq!(
            Arc::strong_count(&counters),
            1,
            "released by the last callback"
        );
        assert_eq!(
            receiver.iter().count(),
            3,
            "only the buffers before the drop"
        );
    }
}
