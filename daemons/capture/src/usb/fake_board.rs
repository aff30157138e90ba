//! A scripted EVK4-class board for tests: it parses every command frame, records it, keeps a
//! register map, and answers as a Treuzell board does (echoed property, failure bit for
//! unknown commands). It can be told to vanish after some commands (an unplug).
//!
//! Owns: nothing the daemon uses in production. Never: accepts a malformed frame silently
//! (it replies with a failure, as a board would).

use std::collections::BTreeMap;

use super::evk4::{CHIP_ID_IMX636_FAMILY, REG_CHIP_ID, REG_SENSOR_VARIANT};
use super::treuzell::{encode_frame, parse_frame, property, FAILURE_BIT};
use super::{CommandTransport, UsbError};

/// A fake board.
#[derive(Debug, Clone)]
pub struct FakeBoard {
    /// Register values.
    pub registers: BTreeMap<u32, u32>,
    /// Every frame received, parsed: (property, payload words).
    pub received: Vec<(u32, Vec<u32>)>,
    /// Whether the stream is on.
    pub streaming: bool,
    /// After this many commands the board is gone (`NoDevice`).
    pub unplug_after: Option<usize>,
    reply: Option<Vec<u8>>,
}

impl FakeBoard {
    /// A board carrying an IMX646 (`imx646`) or an IMX636.
    pub fn new(imx646: bool) -> Self {
        let mut registers = BTreeMap::new();
        registers.insert(REG_CHIP_ID, CHIP_ID_IMX636_FAMILY);
        registers.insert(REG_SENSOR_VARIANT, if imx646 { 0b10 } else { 0b00 });
        Self {
            registers,
            received: Vec::new(),
            streaming: false,
            unplug_after: None,
            reply: None,
        }
    }

    /// The register writes received, in order: (address, value).
    pub fn writes(&self) -> Vec<(u32, u32)> {
        self.received
            .iter()
            .filter(|(p, _)| *p == property::READ_REGISTER | property::WRITE_FLAG)
            .map(|(_, w)| (w[1], w[2]))
            .collect()
    }

    fn answer(&mut self, property_id: u32, payload: &[u32]) -> Vec<u8> {
        const WRITE: u32 = property::READ_REGISTER | property::WRITE_FLAG;
        match (property_id, payload) {
            (property::READ_REGISTER, [device, address, count]) => {
                let values: Vec<u32> = (0..*count)
                    .map(|i| *self.registers.get(&(address + 4 * i)).unwrap_or(&0))
                    .collect();
                let mut words = vec![*device, *address];
                words.extend(values);
                encode_frame(property_id, &words)
            }
            (WRITE, [device, address, value]) => {
                self.registers.insert(*address, *value);
                encode_frame(property_id, &[*device, *address])
            }
            (property::STREAM, [_device, on]) => {
                self.streaming = *on == 1;
                encode_frame(property_id, &[])
            }
            (property::DEVICE_COUNT, []) => encode_frame(property_id, &[1]),
            _ => encode_frame(FAILURE_BIT, &[]),
        }
    }
}

impl CommandTransport for FakeBoard {
    fn send(&mut self, frame: &[u8]) -> Result<(), UsbError> {
        if self.unplug_after.is_some_and(|n| self.received.len() >= n) {
            return Err(UsbError::NoDevice);
        }
        let reply = match parse_frame(frame) {
            Some((property_id, payload)) => {
                self.received.push((property_id, payload.clone()));
                self.answer(property_id, &payload)
            }
            None => encode_frame(FAILURE_BIT, &[]),
        };
        self.reply = Some(reply);
        Ok(())
    }

    fn receive(&mut self, buf: &mut [u8]) -> Result<usize, UsbError> {
        let reply = self.reply.take().ok_or(UsbError::Timeout("reply read"))?;
        let n = reply.len().min(buf.len());
        buf[..n].copy_from_slice(&reply[..n]);
        Ok(n)
    }
}
