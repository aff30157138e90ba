//! Straightforward reference decoders: one word at a time, one event at a time, no fast paths.
//! They exist to cross-check the production decoders on random streams and to give the
//! benchmarks their baseline. Same semantics for valid streams; error accounting is minimal.
//!
//! Owns: nothing the daemons use. Never: optimized (that is the point).

use super::{EventSink, Polarity, TriggerEdge};

/// EVT 3.0, the plain way. Input must be whole words (an even number of bytes).
pub fn decode_evt3<S: EventSink>(bytes: &[u8], width: u16, height: u16, sink: &mut S) {
    let (mut started, mut th, mut loops, mut t) = (false, 0u64, 0u64, 0u64);
    let (mut y, mut cd_valid, mut base_x, mut pol, mut base_valid) =
        (0u16, false, 0u32, Polarity::Off, false);
    for pair in bytes.chunks_exact(2) {
        let w = u16::from_le_bytes([pair[0], pair[1]]);
        let kind = w >> 12;
        if !started {
            if kind == 0x8 {
                started = true;
                th = (w & 0xFFF) as u64;
                t = th << 12;
            }
            continue;
        }
        let polarity = if w & 0x800 != 0 {
            Polarity::On
        } else {
            Polarity::Off
        };
        match kind {
            0x0 => {
                y = w & 0x7FF;
                cd_valid = y < height;
            }
            0x1 => cd_valid = false,
            0x2 => {
                let x = w & 0x7FF;
                if cd_valid && x < width {
                    sink.cd(t, x, y, polarity);
                }
            }
            0x3 => {
                base_x = (w & 0x7FF) as u32;
                pol = polarity;
                base_valid = true;
            }
            0x4 | 0x5 => {
                let bits = if kind == 0x4 { 12 } else { 8 };
                if base_valid {
                    for i in 0..bits {
                        if (w >> i) & 1 == 1 {
                            let x = base_x + i;
                            if cd_valid && x < width as u32 {
                                sink.cd(t, x as u16, y, pol);
                            }
                        }
                    }
                    base_x += bits;
                }
            }
            0x6 => t = (loops << 24) | (th << 12) | (w & 0xFFF) as u64,
            0x8 => {
                let new = (w & 0xFFF) as u64;
                if th >= new + 2048 {
                    loops += 1;
                }
                th = new;
                t = (loops << 24) | (th << 12);
            }
            0xA => {
                let edge = if w & 1 != 0 {
                    TriggerEdge::Rising
                } else {
                    TriggerEdge::Falling
                };
                sink.trigger(t, ((w >> 8) & 0xF) as u8, edge);
            }
            _ => {}
        }
    }
}

/// EVT 2.0, the plain way. Input must be whole words.
pub fn decode_evt2<S: EventSink>(bytes: &[u8], width: u16, height: u16, sink: &mut S) {
    let (mut started, mut th, mut loops) = (false, 0u64, 0u64);
    for quad in bytes.chunks_exact(4) {
        let w = u32::from_le_bytes([quad[0], quad[1], quad[2], quad[3]]);
        let kind = w >> 28;
        if !started {
            if kind == 0x8 {
                started = true;
                th = (w & 0x0FFF_FFFF) as u64;
            }
            continue;
        }
        let t = (loops << 34) | (th << 6) | ((w >> 22) & 0x3F) as u64;
        match kind {
            0x0 | 0x1 => {
                let x = ((w >> 11) & 0x7FF) as u16;
                let y = (w & 0x7FF) as u16;
                if x < width && y < height {
                    let p = if kind == 1 {
                        Polarity::On
                    } else {
                        Polarity::Off
                    };
                    sink.cd(t, x, y, p);
                }
            }
            0x8 => {
                let new = (w & 0x0FFF_FFFF) as u64;
                if (th << 6) >= (new << 6) + (1u64 << 34) - 10_000 {
                    loops += 1;
                }
                th = new;
            }
            0xA => {
                let edge = if w & 1 != 0 {
                    TriggerEdge::Rising
                } else {
                    TriggerEdge::Falling
                };
                sink.trigger(t, ((w >> 8) & 0x1F) as u8, edge);
            }
            _ => {}
        }
    }
}
