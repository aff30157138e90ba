//! EVK4-class camera bring-up (IMX636 / IMX646 directly behind USB): identify the sensor,
//! play the minimal start sequence, enable Trigger In channel 0, set the ERC rate, start and
//! stop the stream (`event-camera.md` §5, §6, §8).
//!
//! Owns: the register values of those steps. Never: touches registers it has no documented
//! meaning for.

use std::time::Duration;

use super::treuzell::TreuzellBoard;
use super::{CommandTransport, UsbError};

/// Chip id register and the value IMX636/646 report.
pub const REG_CHIP_ID: u32 = 0x0014;
/// Expected chip id.
pub const CHIP_ID_IMX636_FAMILY: u32 = 0xA040_1806;
/// Register whose bits 1..0 tell IMX636 (0) from IMX646 (0b10).
pub const REG_SENSOR_VARIANT: u32 = 0xF128;
/// Trigger In control: bit 10 enables channel 0 (Main).
pub const REG_TRIGGER_IN: u32 = 0x7004;
/// Trigger In enable bit.
pub const TRIGGER_IN_ENABLE: u32 = 1 << 10;
/// ERC reference period (µs).
pub const REG_ERC_PERIOD: u32 = 0x6008;
/// ERC target events per period.
pub const REG_ERC_TARGET: u32 = 0x600C;
/// ERC enable.
pub const REG_ERC_ENABLE: u32 = 0x6028;
/// The reference period OpenEB writes, µs.
pub const ERC_PERIOD_US: u32 = 200;
/// Largest target count (22 bits used, 640000 documented).
pub const ERC_MAX_COUNT: u32 = 640_000;

/// The minimal start sequence of OpenEB's EVK4 sample plugin: (register, value).
pub const START_SEQUENCE: [(u32, u32); 5] = [
    (0xB000, 0x0000_02F9),
    (0x9028, 0x0000_0000),
    (0x9008, 0x0000_0645),
    (0x002C, 0x0022_C724),
    (0x0004, 0xF000_5442),
];

/// Which sensor sits on the board.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SensorKind {
    /// Sony IMX636.
    Imx636,
    /// Sony IMX646 (the box's sensor).
    Imx646,
}

/// ERC target count per period for `events_per_s` (0 = ERC off).
pub fn erc_target_count(events_per_s: u64) -> u32 {
    ((events_per_s * ERC_PERIOD_US as u64 / 1_000_000) as u32).min(ERC_MAX_COUNT)
}

/// An identified EVK4-class camera.
pub struct Evk4<T: CommandTransport> {
    board: TreuzellBoard<T>,
    /// The sensor found.
    pub sensor: SensorKind,
    streaming: bool,
}

impl<T: CommandTransport> Evk4<T> {
    /// Identifies the sensor behind `transport`.
    pub fn open(transport: T) -> Result<Self, UsbError> {
        let mut board = TreuzellBoard::new(transport);
        let id = board.read_register(REG_CHIP_ID)?;
        if id != CHIP_ID_IMX636_FAMILY {
            return Err(UsbError::Protocol(format!(
                "chip id {id:#010x} is not an IMX636/IMX646 ({CHIP_ID_IMX636_FAMILY:#010x})"
            )));
        }
        let sensor = match board.read_register(REG_SENSOR_VARIANT)? & 0b11 {
            0b00 => SensorKind::Imx636,
            0b10 => SensorKind::Imx646,
            other => {
                return Err(UsbError::Protocol(format!(
                    "sensor variant bits {other:#04b} are neither IMX636 (00) nor IMX646 (10)"
                )))
            }
        };
        Ok(Self {
            board,
            sensor,
            streaming: false,
        })
    }

    /// The board (tests inspect the transport through it).
    pub fn board(&self) -> &TreuzellBoard<T> {
        &self.board
    }

    /// Start sequence, `settle` wait, Trigger In channel 0 on, ERC at `erc_events_per_s`
    /// (0 = off), then the stream.
    pub fn start(&mut self, erc_events_per_s: u64, settle: Duration) -> Result<(), UsbError> {
        for (address, value) in START_SEQUENCE {
            self.board.write_register(address, value)?;
        }
        std::thread::sleep(settle);
        self.board
            .modify_register(REG_TRIGGER_IN, TRIGGER_IN_ENABLE, 0)?;
        if erc_events_per_s == 0 {
            self.board.write_register(REG_ERC_ENABLE, 0)?;
        } else {
            self.board.write_register(REG_ERC_PERIOD, ERC_PERIOD_US)?;
            self.board
                .write_register(REG_ERC_TARGET, erc_target_count(erc_events_per_s))?;
            self.board.write_register(REG_ERC_ENABLE, 1)?;
        }
        self.board.stream(true)?;
        self.streaming = true;
        Ok(())
    }

    /// Stops the stream and disables Trigger In.
    pub fn stop(&mut self) -> Result<(), UsbError> {
        if self.streaming {
            self.board.stream(false)?;
            self.streaming = false;
        }
        self.board
            .modify_register(REG_TRIGGER_IN, 0, TRIGGER_IN_ENABLE)
    }
}
