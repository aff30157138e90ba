//! A real board over libusb (rusb): discovery by vendor/product id, interface claim, and the
//! command transport on the bulk endpoints 0x02 (out) and 0x82 (in).
//!
//! Owns: the device handle. Never: uses rusb's global context (its functions panic where
//! there is no usbfs, as in CI); always an explicit `rusb::Context`.

use std::time::Duration;

use rusb::{Context, DeviceHandle, UsbContext};

use super::{
    CommandTransport, UsbError, ENDPOINT_COMMAND_OUT, ENDPOINT_RESPONSE_IN, INTERFACE,
    KNOWN_DEVICES,
};

/// Command-out timeout (OpenEB: 1 s).
pub const COMMAND_TIMEOUT: Duration = Duration::from_secs(1);
/// Reply-in timeout (OpenEB: 10 s).
pub const REPLY_TIMEOUT: Duration = Duration::from_secs(10);

/// Maps libusb errors onto ours.
pub fn usb_error(e: rusb::Error, what: &'static str) -> UsbError {
    match e {
        rusb::Error::NoDevice => UsbError::NoDevice,
        rusb::Error::Access => UsbError::Access(what.to_string()),
        rusb::Error::Timeout => UsbError::Timeout(what),
        other => UsbError::Usb(format!("{what}: {other}")),
    }
}

/// An opened board.
pub struct RusbBoard {
    /// The libusb context the handle belongs to (also drives async transfers).
    pub context: Context,
    /// The open handle, interface claimed.
    pub handle: DeviceHandle<Context>,
    /// "vvvv:pppp name" of what was opened.
    pub description: String,
}

fn looked_for() -> String {
    KNOWN_DEVICES
        .iter()
        .map(|(v, p, _)| format!("{v:04x}:{p:04x}"))
        .collect::<Vec<_>>()
        .join(", ")
}

impl RusbBoard {
    /// Opens the first known board.
    pub fn open_first() -> Result<Self, UsbError> {
        let context = Context::new().map_err(|e| usb_error(e, "libusb init"))?;
        let devices = context.devices().map_err(|e| usb_error(e, "device list"))?;
        for device in devices.iter() {
            let Ok(descriptor) = device.device_descriptor() else {
                continue;
            };
            let ids = (descriptor.vendor_id(), descriptor.product_id());
            let Some((_, _, name)) = KNOWN_DEVICES.iter().find(|(v, p, _)| (*v, *p) == ids) else {
                continue;
            };
            let handle = device.open().map_err(|e| usb_error(e, "open"))?;
            let _ = handle.set_auto_detach_kernel_driver(true);
            handle
                .claim_interface(INTERFACE)
                .map_err(|e| usb_error(e, "claim interface"))?;
            // OpenEB sets alt setting 0 except on firmware older than bcdDevice 0x0307.
            let version = descriptor.device_version();
            let bcd = ((version.major() as u16) << 8)
                | ((version.minor() as u16) << 4)
                | version.sub_minor() as u16;
            if bcd >= 0x0307 {
                handle
                    .set_alternate_setting(INTERFACE, 0)
                    .map_err(|e| usb_error(e, "set alt setting"))?;
            }
            return Ok(Self {
                context,
                handle,
                description: format!("{:04x}:{:04x} {name}", ids.0, ids.1),
            });
        }
        Err(UsbError::NotFound {
            looked_for: looked_for(),
        })
    }
}

/// The command channel of an opened board.
pub struct RusbCommands<'a> {
    handle: &'a DeviceHandle<Context>,
}

impl<'a> RusbCommands<'a> {
    /// Commands over `board`'s handle.
    pub fn new(board: &'a RusbBoard) -> Self {
        Self {
            handle: &board.handle,
        }
    }
}

impl CommandTransport for RusbCommands<'_> {
    fn send(&mut self, frame: &[u8]) -> Result<(), UsbError> {
        let n = self
            .handle
            .write_bulk(ENDPOINT_COMMAND_OUT, frame, COMMAND_TIMEOUT)
            .map_err(|e| usb_error(e, "command write"))?;
        if n != frame.len() {
            return Err(UsbError::Protocol(format!(
                "short command write: {n} of {} bytes",
                frame.len()
            )));
        }
        Ok(())
    }

    fn receive(&mut self, buf: &mut [u8]) -> Result<usize, UsbError> {
        self.handle
            .read_bulk(ENDPOINT_RESPONSE_IN, buf, REPLY_TIMEOUT)
            .map_err(|e| usb_error(e, "reply read"))
    }
}
