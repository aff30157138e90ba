//! EVT 2.1: 64-bit vectorized words (`event-camera.md` §3). The upper 32 bits have the EVT 2.0
//! layout (type, ts_low, x, y; TIME_HIGH and EXT_TRIGGER identical), the lower 32 bits are the
//! valid mask of 32 pixels from x. Byte order `legacy` (IMX636/646: upper half first, each half
//! a little-endian u32) or `little` (a plain little-endian u64).
//!
//! Owns: decoder state across buffers and the encoder. Never: allocates per event, or panics.

use super::evt2::{advance_time_high, TimeHigh, CD_OFF, CD_ON, EXT_TRIGGER, OTHERS, TIME_HIGH};
use super::{
    check_order, collect_cd_run, DecodeStats, EncodeError, ErrorLog, Event, EventSink,
    Evt21Endianness, Polarity, TriggerEdge, WordCarry,
};

/// Streaming EVT 2.1 decoder.
#[derive(Debug, Clone)]
pub struct Evt21Decoder {
    endianness: Evt21Endianness,
    width: u16,
    height: u16,
    carry: WordCarry<8>,
    time: TimeHigh,
    stats: DecodeStats,
    log: ErrorLog,
}

#[inline(always)]
fn split(endianness: Evt21Endianness, b: &[u8]) -> (u32, u32) {
    let first = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let second = u32::from_le_bytes([b[4], b[5], b[6], b[7]]);
    match endianness {
        Evt21Endianness::Legacy => (first, second),
        Evt21Endianness::Little => (second, first),
    }
}

fn join(endianness: Evt21Endianness, upper: u32, lower: u32, out: &mut Vec<u8>) {
    let (a, b) = match endianness {
        Evt21Endianness::Legacy => (upper, lower),
        Evt21Endianness::Little => (lower, upper),
    };
    out.extend_from_slice(&a.to_le_bytes());
    out.extend_from_slice(&b.to_le_bytes());
}

impl Evt21Decoder {
    /// A decoder for a `width`×`height` sensor.
    pub fn new(endianness: Evt21Endianness, width: u16, height: u16) -> Self {
        Self {
            endianness,
            width,
            height,
            carry: WordCarry::default(),
            time: TimeHigh::default(),
            stats: DecodeStats::default(),
            log: ErrorLog::default(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> &DecodeStats {
        &self.stats
    }

    /// End of stream.
    pub fn finish(&mut self) {
        self.stats.truncated_bytes += self.carry.take_truncated() as u64;
    }

    /// Decodes `bytes`, continuing from the previous call.
    pub fn decode<S: EventSink>(&mut self, mut bytes: &[u8], sink: &mut S) {
        let offset = self.stats.bytes;
        self.stats.bytes += bytes.len() as u64;
        let (completed, rest) = self.carry.complete(bytes);
        if self.carry.is_pending() {
            return; // the whole input went into the unfinished word
        }
        bytes = rest;
        if let Some(word) = completed {
            let (upper, lower) = split(self.endianness, &word);
            self.word(upper, lower, sink, offset);
        }
        let mut chunks = bytes.chunks_exact(8);
        for (i, c) in chunks.by_ref().enumerate() {
            let (upper, lower) = split(self.endianness, c);
            self.word(upper, lower, sink, offset + 8 * i as u64);
        }
        self.carry.keep(chunks.remainder());
    }

    #[inline]
    fn word<S: EventSink>(&mut self, upper: u32, lower: u32, sink: &mut S, offset: u64) {
        let kind = upper >> 28;
        if !self.time.started {
            if kind == TIME_HIGH {
                self.time.update((upper & 0x0FFF_FFFF) as u64);
            } else {
                self.stats.words_before_first_time_high += 1;
            }
            return;
        }
        let ts_low = ((upper >> 22) & 0x3F) as u64;
        match kind {
            CD_OFF | CD_ON => {
                let x = (upper >> 11) & 0x7FF;
                let y = (upper & 0x7FF) as u16;
                let mut mask = lower;
                if y >= self.height {
                    self.stats.out_of_geometry += mask.count_ones() as u64;
                    self.log.report(
                        "EVT2.1",
                        "row beyond the sensor height",
                        upper as u64,
                        offset,
                    );
                    return;
                }
                let width = self.width as u32;
                if x + 32 > width {
                    let inside = width.saturating_sub(x);
                    let outside = if inside >= 32 { 0 } else { mask >> inside };
                    if outside != 0 {
                        self.stats.out_of_geometry += outside.count_ones() as u64;
                        self.log.report(
                            "EVT2.1",
                            "pixel beyond the sensor width",
                            upper as u64,
                            offset,
                        );
                    }
                    mask = if inside >= 32 {
                        mask
                    } else {
                        mask & ((1u32 << inside) - 1)
                    };
                }
                if mask != 0 {
                    let polarity = if kind == CD_ON {
                        Polarity::On
                    } else {
                        Polarity::Off
                    };
                    sink.cd_vector(self.time.time(ts_low), x as u16, y, mask, polarity);
                }
            }
            TIME_HIGH => {
                let (wrapped, backwards) = self.time.update((upper & 0x0FFF_FFFF) as u64);
                if wrapped {
                    self.stats.time_wraps += 1;
                }
                if backwards {
                    self.stats.non_monotonic_time_high += 1;
                    self.log
                        .report("EVT2.1", "TIME_HIGH went backwards", upper as u64, offset);
                }
            }
            EXT_TRIGGER => {
                let edge = if upper & 1 != 0 {
                    TriggerEdge::Rising
                } else {
                    TriggerEdge::Falling
                };
                sink.trigger(self.time.time(ts_low), ((upper >> 8) & 0x1F) as u8, edge);
            }
            OTHERS => {
                let count = (lower & 0x3F_FFFF) as u64;
                match upper & 0xFFFF {
                    0x0014 => {
                        self.stats.erc_words += 1;
                        self.stats.erc_in_count += count;
                    }
                    0x0016 => {
                        self.stats.erc_words += 1;
                        self.stats.erc_out_count += count;
                    }
                    _ => self.stats.other_words += 1,
                }
            }
            _ => {
                self.stats.unknown_words += 1;
                self.log
                    .report("EVT2.1", "unknown word type", upper as u64, offset);
            }
        }
    }
}

/// EVT 2.1 encoder: one vector word per (time, row, polarity, 32-pixel aligned block).
#[derive(Debug, Clone)]
pub struct Evt21Encoder {
    endianness: Evt21Endianness,
    time_high: Option<u64>,
    last_t: Option<u64>,
    block: Vec<u16>,
}

impl Evt21Encoder {
    /// An encoder writing `endianness` byte order.
    pub fn new(endianness: Evt21Endianness) -> Self {
        Self {
            endianness,
            time_high: None,
            last_t: None,
            block: Vec::new(),
        }
    }

    fn set_time(&mut self, t: u64, out: &mut Vec<u8>) {
        if self.time_high != Some(t >> 6) {
            let endianness = self.endianness;
            advance_time_high(&mut self.time_high, t, |w| join(endianness, w, 0, out));
        }
    }

    /// Appends the encoding of `events` (time-ordered) to `out`.
    pub fn encode(&mut self, events: &[Event], out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let mut k = 0;
        while k < events.len() {
            match events[k] {
                Event::Trigger(e) => {
                    check_order(&mut self.last_t, e.t_us)?;
                    if e.channel > 0x1F {
                        return Err(EncodeError::OutOfRange {
                            what: "trigger channel",
                            value: e.channel as u64,
                            max: 0x1F,
                            format: "EVT2.1",
                        });
                    }
                    self.set_time(e.t_us, out);
                    let upper = (EXT_TRIGGER << 28)
                        | (((e.t_us & 0x3F) as u32) << 22)
                        | ((e.channel as u32) << 8)
                        | (e.edge == TriggerEdge::Rising) as u32;
                    join(self.endianness, upper, 0, out);
                    k += 1;
                }
                Event::Cd(first) => {
                    check_order(&mut self.last_t, first.t_us)?;
                    let end = collect_cd_run(events, k, &first, &mut self.block, "EVT2.1")?;
                    self.set_time(first.t_us, out);
                    let kind = if first.polarity == Polarity::On {
                        CD_ON
                    } else {
                        CD_OFF
                    };
                    let head = (kind << 28) | (((first.t_us & 0x3F) as u32) << 22) | first.y as u32;
                    self.block.sort_unstable();
                    let mut i = 0;
                    while i < self.block.len() {
                        let base = self.block[i] & !31;
                        let mut mask = 0u32;
                        let mut j = i;
                        while j < self.block.len() && self.block[j] < base + 32 {
                            let bit = 1u32 << (self.block[j] - base);
                            if mask & bit != 0 {
                                // a duplicate pixel needs a word of its own
                                join(self.endianness, head | ((base as u32) << 11), bit, out);
                            }
                            mask |= bit;
                            j += 1;
                        }
                        join(self.endianness, head | ((base as u32) << 11), mask, out);
                        i = j;
                    }
                    self.block.clear();
                    k = end;
                }
            }
        }
        Ok(())
    }
}
