//! RAW header parsing on arbitrary bytes: an error or a header, never a panic.
#![no_main]

use evsbox_evt::raw_file::RawHeader;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut reader = std::io::Cursor::new(data);
    let _ = RawHeader::read_from(&mut reader, std::path::Path::new("fuzz.raw"));
});
