//! Every decoder on arbitrary bytes, split at an arbitrary point: must never panic, and every
//! CD event must lie inside the sensor. Run: `cargo fuzz run decode_any_format` (nightly).
#![no_main]

use evsbox_evt::codec::{AnyDecoder, Event, EventFormat, Evt21Endianness};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.len() < 2 {
        return;
    }
    let cut = data[0] as usize * data.len() / 256;
    let bytes = &data[1..];
    for format in [
        EventFormat::Evt2,
        EventFormat::Evt21(Evt21Endianness::Legacy),
        EventFormat::Evt21(Evt21Endianness::Little),
        EventFormat::Evt3,
    ] {
        let mut decoder = AnyDecoder::new(format, 1280, 720);
        let mut events: Vec<Event> = Vec::new();
        let cut = cut.min(bytes.len());
        decoder.decode(&bytes[..cut], &mut events);
        decoder.decode(&bytes[cut..], &mut events);
        decoder.finish();
        for e in events {
            if let Event::Cd(c) = e {
                assert!(c.x < 1280 && c.y < 720);
            }
        }
    }
});
