//! EVT 2.0: 32-bit little-endian words, type in bits 31..28 (`event-camera.md` §2).
//!
//! Owns: decoder state across buffers (partial word, time high and wrap count, OTHERS/IMU
//! continuation) and the encoder. Never: allocates per event, or panics on any input.

use super::{
    check_order, DecodeStats, EncodeError, ErrorLog, Event, EventSink, Polarity, TriggerEdge,
    WordCarry,
};

pub(crate) const CD_OFF: u32 = 0x0;
pub(crate) const CD_ON: u32 = 0x1;
pub(crate) const TIME_HIGH: u32 = 0x8;
pub(crate) const EXT_TRIGGER: u32 = 0xA;
const IMU: u32 = 0xD;
pub(crate) const OTHERS: u32 = 0xE;
const CONTINUED: u32 = 0xF;

/// Period of the 34-bit timestamp, µs.
pub(crate) const TIME_PERIOD_US: u64 = 1 << 34;
/// A backwards step of at least this much is a wrap (OpenEB).
pub(crate) const WRAP_MIN_STEP_US: u64 = TIME_PERIOD_US - 10_000;

/// Time-high bookkeeping shared by EVT 2.0 and 2.1 (same 28-bit field, 64 µs units).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct TimeHigh {
    pub started: bool,
    pub value: u64,
    pub loops: u64,
}

impl TimeHigh {
    /// Applies a TIME_HIGH value; returns (wrapped, went_backwards_without_wrap).
    #[inline]
    pub fn update(&mut self, new: u64) -> (bool, bool) {
        if !self.started {
            self.started = true;
            self.value = new;
            return (false, false);
        }
        let (prev_us, new_us) = (self.value << 6, new << 6);
        let mut result = (false, false);
        if prev_us >= new_us + WRAP_MIN_STEP_US {
            self.loops += 1;
            result.0 = true;
        } else if new_us < prev_us {
            result.1 = true;
        }
        self.value = new;
        result
    }

    #[inline]
    pub fn time(&self, ts_low: u64) -> u64 {
        (self.loops << 34) | (self.value << 6) | ts_low
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Continuation {
    None,
    Others { subtype: u16 },
    Imu { remaining: u8 },
}

/// Streaming EVT 2.0 decoder.
#[derive(Debug, Clone)]
pub struct Evt2Decoder {
    width: u16,
    height: u16,
    carry: WordCarry<4>,
    time: TimeHigh,
    continuation: Continuation,
    stats: DecodeStats,
    log: ErrorLog,
}

impl Evt2Decoder {
    /// A decoder for a `width`×`height` sensor.
    pub fn new(width: u16, height: u16) -> Self {
        Self {
            width,
            height,
            carry: WordCarry::default(),
            time: TimeHigh::default(),
            continuation: Continuation::None,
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
            self.word(u32::from_le_bytes(word), sink, offset);
        }
        let mut chunks = bytes.chunks_exact(4);
        for (i, c) in chunks.by_ref().enumerate() {
            self.word(
                u32::from_le_bytes([c[0], c[1], c[2], c[3]]),
                sink,
                offset + 4 * i as u64,
            );
        }
        self.carry.keep(chunks.remainder());
    }

    /// One word: CD events first with plain compares (see the EVT3 decoder for why), the rest
    /// out of line.
    #[inline(always)]
    fn word<S: EventSink>(&mut self, w: u32, sink: &mut S, offset: u64) {
        let kind = w >> 28;
        if kind <= CD_ON && self.time.started && self.continuation == Continuation::None {
            let x = ((w >> 11) & 0x7FF) as u16;
            let y = (w & 0x7FF) as u16;
            if x < self.width && y < self.height {
                let polarity = if kind == CD_ON {
                    Polarity::On
                } else {
                    Polarity::Off
                };
                sink.cd(self.time.time(((w >> 22) & 0x3F) as u64), x, y, polarity);
                return;
            }
        }
        self.rare_word(w, sink, offset);
    }

    #[inline(never)]
    fn rare_word<S: EventSink>(&mut self, w: u32, sink: &mut S, offset: u64) {
        let kind = w >> 28;
        if !self.time.started {
            if kind == TIME_HIGH {
                self.time.update((w & 0x0FFF_FFFF) as u64);
            } else {
                self.stats.words_before_first_time_high += 1;
            }
            return;
        }
        let ts_low = ((w >> 22) & 0x3F) as u64;
        if kind != CONTINUED {
            if let Continuation::Others { .. } = self.continuation {
                // OTHERS without its optional CONTINUED: a monitoring word without a count.
                self.stats.other_words += 1;
            }
            self.continuation = Continuation::None;
        }
        match kind {
            CD_OFF | CD_ON => {
                let x = ((w >> 11) & 0x7FF) as u16;
                let y = (w & 0x7FF) as u16;
                if x < self.width && y < self.height {
                    let polarity = if kind == CD_ON {
                        Polarity::On
                    } else {
                        Polarity::Off
                    };
                    sink.cd(self.time.time(ts_low), x, y, polarity);
                } else {
                    self.stats.out_of_geometry += 1;
                    self.log
                        .report("EVT2", "event outside the sensor", w as u64, offset);
                }
            }
            TIME_HIGH => {
                let (wrapped, backwards) = self.time.update((w & 0x0FFF_FFFF) as u64);
                if wrapped {
                    self.stats.time_wraps += 1;
                }
                if backwards {
                    self.stats.non_monotonic_time_high += 1;
                    self.log
                        .report("EVT2", "TIME_HIGH went backwards", w as u64, offset);
                }
            }
            EXT_TRIGGER => {
                let edge = if w & 1 != 0 {
                    TriggerEdge::Rising
                } else {
                    TriggerEdge::Falling
                };
                sink.trigger(self.time.time(ts_low), ((w >> 8) & 0x1F) as u8, edge);
            }
            OTHERS => {
                self.continuation = Continuation::Others {
                    subtype: (w & 0xFFFF) as u16,
                };
            }
            IMU => {
                self.stats.other_words += 1;
                self.continuation = Continuation::Imu { remaining: 5 };
            }
            CONTINUED => match self.continuation {
                Continuation::Others { subtype } => {
                    let count = (w & 0x3F_FFFF) as u64;
                    match subtype {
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
                    self.continuation = Continuation::None;
                }
                Continuation::Imu { remaining } => {
                    self.continuation = if remaining > 1 {
                        Continuation::Imu {
                            remaining: remaining - 1,
                        }
                    } else {
                        Continuation::None
                    };
                }
                Continuation::None => {
                    self.stats.unknown_words += 1;
                    self.log
                        .report("EVT2", "CONTINUED outside a group", w as u64, offset);
                }
            },
            _ => {
                self.stats.unknown_words += 1;
                self.log
                    .report("EVT2", "unknown word type", w as u64, offset);
            }
        }
    }
}

/// Writes TIME_HIGH words so that the decoder's time reaches the 64 µs step of `t_us`,
/// crossing each 2^34 µs wrap explicitly (a word just before and one just after it).
pub(crate) fn advance_time_high(current: &mut Option<u64>, t_us: u64, mut emit: impl FnMut(u32)) {
    let target = t_us >> 6;
    let period = TIME_PERIOD_US >> 6;
    let mut now = match *current {
        Some(c) => c,
        None => {
            emit(TIME_HIGH << 28);
            0
        }
    };
    while target / period > now / period {
        let last_of_period = (now / period + 1) * period - 1;
        emit((TIME_HIGH << 28) | (last_of_period % period) as u32);
        now = last_of_period + 1;
        emit(TIME_HIGH << 28);
    }
    if now != target {
        emit((TIME_HIGH << 28) | (target % period) as u32);
    }
    *current = Some(target);
}

/// EVT 2.0 encoder.
#[derive(Debug, Clone, Default)]
pub struct Evt2Encoder {
    time_high: Option<u64>,
    last_t: Option<u64>,
}

impl Evt2Encoder {
    /// Appends the encoding of `events` (time-ordered) to `out`.
    pub fn encode(&mut self, events: &[Event], out: &mut Vec<u8>) -> Result<(), EncodeError> {
        for event in events {
            let t = event.t_us();
            check_order(&mut self.last_t, t)?;
            if self.time_high != Some(t >> 6) {
                advance_time_high(&mut self.time_high, t, |w| {
                    out.extend_from_slice(&w.to_le_bytes())
                });
            }
            let ts_low = ((t & 0x3F) as u32) << 22;
            let word = match *event {
                Event::Cd(e) => {
                    if e.x > 0x7FF || e.y > 0x7FF {
                        return Err(EncodeError::OutOfRange {
                            what: "coordinate",
                            value: e.x.max(e.y) as u64,
                            max: 0x7FF,
                            format: "EVT2",
                        });
                    }
                    let kind = if e.polarity == Polarity::On {
                        CD_ON
                    } else {
                        CD_OFF
                    };
                    (kind << 28) | ts_low | ((e.x as u32) << 11) | e.y as u32
                }
                Event::Trigger(e) => {
                    if e.channel > 0x1F {
                        return Err(EncodeError::OutOfRange {
                            what: "trigger channel",
                            value: e.channel as u64,
                            max: 0x1F,
                            format: "EVT2",
                        });
                    }
                    let edge = (e.edge == TriggerEdge::Rising) as u32;
                    (EXT_TRIGGER << 28) | ts_low | ((e.channel as u32) << 8) | edge
                }
            };
            out.extend_from_slice(&word.to_le_bytes());
        }
        Ok(())
    }
}

/// An ERC count as OTHERS + CONTINUED words (input when `input`).
pub fn erc_count_words(input: bool, count: u32) -> [u32; 2] {
    let subtype = if input { 0x0014 } else { 0x0016 };
    [
        (OTHERS << 28) | subtype,
        (CONTINUED << 28) | (count & 0x3F_FFFF),
    ]
}
