//! Treuzell command frames: little-endian u32 property, u32 payload byte count, payload words.
//! The reply echoes the property; bit 31 set means failure (0x80000000 alone: unknown
//! command). Replies are at most 1024 bytes.
//!
//! Owns: frame encoding and reply checking. Never: knows what a register means.

use super::{CommandTransport, UsbError};

/// Properties of the protocol.
pub mod property {
    /// Read registers: payload [device, address, count].
    pub const READ_REGISTER: u32 = 0x0001_0102;
    /// Set on a property to make it a write.
    pub const WRITE_FLAG: u32 = 0x4000_0000;
    /// Serial number.
    pub const SERIAL: u32 = 0x72;
    /// Firmware version.
    pub const FIRMWARE_VERSION: u32 = 0x79;
    /// Number of devices on the board.
    pub const DEVICE_COUNT: u32 = 0x1_0000;
    /// Start/stop streaming: payload [device, 1 | 0].
    pub const STREAM: u32 = 0x1_0200;
}

/// Failure bit of a reply's property.
pub const FAILURE_BIT: u32 = 0x8000_0000;
/// Largest reply.
pub const MAX_REPLY: usize = 1024;

/// Encodes one command frame.
pub fn encode_frame(property: u32, payload: &[u32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(8 + 4 * payload.len());
    out.extend_from_slice(&property.to_le_bytes());
    out.extend_from_slice(&((payload.len() * 4) as u32).to_le_bytes());
    for word in payload {
        out.extend_from_slice(&word.to_le_bytes());
    }
    out
}

/// Splits a frame into (property, payload words); None if malformed.
pub fn parse_frame(bytes: &[u8]) -> Option<(u32, Vec<u32>)> {
    if bytes.len() < 8 {
        return None;
    }
    let property = u32::from_le_bytes(bytes[0..4].try_into().ok()?);
    let len = u32::from_le_bytes(bytes[4..8].try_into().ok()?) as usize;
    if !len.is_multiple_of(4) || bytes.len() < 8 + len {
        return None;
    }
    let words = bytes[8..8 + len]
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Some((property, words))
}

/// Checks a reply to `property` and returns its payload.
pub fn check_reply(property: u32, reply: &[u8]) -> Result<Vec<u32>, UsbError> {
    let (echo, payload) = parse_frame(reply)
        .ok_or_else(|| UsbError::Protocol(format!("malformed reply of {} bytes", reply.len())))?;
    if echo & FAILURE_BIT != 0 {
        return Err(UsbError::CommandFailed {
            property,
            reply: echo,
        });
    }
    if echo != property {
        return Err(UsbError::Protocol(format!(
            "reply to {property:#010x} carries property {echo:#010x}"
        )));
    }
    Ok(payload)
}

/// A board reached through a command transport.
pub struct TreuzellBoard<T: CommandTransport> {
    transport: T,
    reply: Vec<u8>,
}

impl<T: CommandTransport> TreuzellBoard<T> {
    /// Wraps `transport`.
    pub fn new(transport: T) -> Self {
        Self {
            transport,
            reply: vec![0; MAX_REPLY],
        }
    }

    /// The transport (tests inspect the fake board through it).
    pub fn transport(&self) -> &T {
        &self.transport
    }

    /// Sends `property` with `payload` and returns the reply payload.
    pub fn request(&mut self, property: u32, payload: &[u32]) -> Result<Vec<u32>, UsbError> {
        self.transport.send(&encode_frame(property, payload))?;
        let n = self.transport.receive(&mut self.reply)?;
        check_reply(property, &self.reply[..n])
    }

    /// Reads register `address` of device 0.
    pub fn read_register(&mut self, address: u32) -> Result<u32, UsbError> {
        let payload = self.request(property::READ_REGISTER, &[0, address, 1])?;
        match payload.as_slice() {
            [_device, echoed, value, ..] if *echoed == address => Ok(*value),
            other => Err(UsbError::Protocol(format!(
                "register read of {address:#06x} answered {other:x?}"
            ))),
        }
    }

    /// Writes `value` to register `address` of device 0.
    pub fn write_register(&mut self, address: u32, value: u32) -> Result<(), UsbError> {
        self.request(
            property::READ_REGISTER | property::WRITE_FLAG,
            &[0, address, value],
        )
        .map(|_| ())
    }

    /// Sets bits `set` and clears bits `clear` of a register.
    pub fn modify_register(&mut self, address: u32, set: u32, clear: u32) -> Result<(), UsbError> {
        let value = self.read_register(address)?;
        self.write_register(address, (value & !clear) | set)
    }

    /// Starts (true) or stops the event stream of device 0.
    pub fn stream(&mut self, on: bool) -> Result<(), UsbError> {
        self.request(property::STREAM, &[0, on as u32]).map(|_| ())
    }
}
