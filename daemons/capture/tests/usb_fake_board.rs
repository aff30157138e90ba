//! The USB protocol against the scripted fake board: the exact command frames of
//! identification, bring-up and stop, and the errors a real board can produce.

use std::time::Duration;

use evsbox_capture::usb::evk4::{Evk4, SensorKind, START_SEQUENCE};
use evsbox_capture::usb::fake_board::FakeBoard;
use evsbox_capture::usb::treuzell::{encode_frame, property, TreuzellBoard};
use evsbox_capture::usb::UsbError;

const READ: u32 = property::READ_REGISTER;
const WRITE: u32 = property::READ_REGISTER | property::WRITE_FLAG;

#[test]
fn frames_are_little_endian_property_length_payload() {
    assert_eq!(
        encode_frame(READ, &[0, 0x14, 1]),
        vec![0x02, 0x01, 0x01, 0x00, 12, 0, 0, 0, 0, 0, 0, 0, 0x14, 0, 0, 0, 1, 0, 0, 0]
    );
}

#[test]
fn identifies_imx646_and_imx636() {
    let camera = Evk4::open(FakeBoard::new(true)).unwrap();
    assert_eq!(camera.sensor, SensorKind::Imx646);
    assert_eq!(
        camera.board().transport().received,
        vec![(READ, vec![0, 0x14, 1]), (READ, vec![0, 0xF128, 1])]
    );
    assert_eq!(
        Evk4::open(FakeBoard::new(false)).unwrap().sensor,
        SensorKind::Imx636
    );
}

#[test]
fn bring_up_sends_exactly_the_documented_sequence() {
    let mut camera = Evk4::open(FakeBoard::new(true)).unwrap();
    camera.start(50_000_000, Duration::ZERO).unwrap();
    let board = camera.board().transport();
    let after_identify: Vec<(u32, Vec<u32>)> = board.received[2..].to_vec();
    let mut expected: Vec<(u32, Vec<u32>)> = START_SEQUENCE
        .iter()
        .map(|&(a, v)| (WRITE, vec![0, a, v]))
        .collect();
    expected.extend([
        (READ, vec![0, 0x7004, 1]),
        (WRITE, vec![0, 0x7004, 1 << 10]),
        (WRITE, vec![0, 0x6008, 200]),
        (WRITE, vec![0, 0x600C, 10_000]), // 50 Mev/s × 200 µs
        (WRITE, vec![0, 0x6028, 1]),
        (property::STREAM, vec![0, 1]),
    ]);
    assert_eq!(after_identify, expected);
    assert!(board.streaming);

    camera.stop().unwrap();
    let board = camera.board().transport();
    let tail: Vec<(u32, Vec<u32>)> = board.received[board.received.len() - 3..].to_vec();
    assert_eq!(
        tail,
        vec![
            (property::STREAM, vec![0, 0]),
            (READ, vec![0, 0x7004, 1]),
            (WRITE, vec![0, 0x7004, 0]),
        ]
    );
    assert!(!board.streaming);
    assert_eq!(board.registers[&0x7004] & (1 << 10), 0);
}

#[test]
fn erc_off_and_the_rate_cap() {
    let mut camera = Evk4::open(FakeBoard::new(true)).unwrap();
    camera.start(0, Duration::ZERO).unwrap();
    assert!(camera.board().transport().writes().contains(&(0x6028, 0)));
    let mut camera = Evk4::open(FakeBoard::new(true)).unwrap();
    camera.start(10_000_000_000, Duration::ZERO).unwrap();
    assert!(camera
        .board()
        .transport()
        .writes()
        .contains(&(0x600C, 640_000)));
}

#[test]
fn wrong_chip_unknown_command_and_unplug_are_errors() {
    let mut other = FakeBoard::new(true);
    other.registers.insert(0x14, 0x1234_5678);
    assert!(matches!(Evk4::open(other), Err(UsbError::Protocol(m)) if m.contains("0x12345678")));
    let mut odd = FakeBoard::new(true);
    odd.registers.insert(0xF128, 0b01);
    assert!(matches!(Evk4::open(odd), Err(UsbError::Protocol(_))));

    let mut board = TreuzellBoard::new(FakeBoard::new(true));
    let err = board.request(0x0012_3456, &[]).unwrap_err();
    assert_eq!(
        err,
        UsbError::CommandFailed {
            property: 0x0012_3456,
            reply: 0x8000_0000
        }
    );
    assert!(err.to_string().contains("unknown command"));

    let mut unplugging = FakeBoard::new(true);
    unplugging.unplug_after = Some(4);
    let mut camera = Evk4::open(unplugging).unwrap();
    assert_eq!(
        camera.start(50_000_000, Duration::ZERO),
        Err(UsbError::NoDevice)
    );
}
