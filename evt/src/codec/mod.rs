//! Event codecs of Prophesee sensors: EVT 2.0, EVT 2.1 and EVT 3.0 (spec:
//! `shared/docs/event-camera.md` §2–4).
//!
//! Decoders take byte buffers of any size, keep their state across buffers (half words, split
//! vectors, OTHERS groups), drop everything before the first TIME_HIGH, unroll time wraps and
//! hand events to an [`EventSink`] — no allocation per event. Corrupt input is counted in
//! [`DecodeStats`] and logged at a bounded rate; it never panics, and decoding resynchronizes
//! on the next valid word. Encoders write the same formats so that recordings can be made and
//! tests can round-trip.

pub mod evt2;
pub mod evt21;
pub mod evt3;
pub mod reference;

use std::time::{Duration, Instant};

pub use crate::{Polarity, TriggerEdge};

/// An event format of the RAW payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EventFormat {
    /// EVT 2.0, 32-bit words.
    Evt2,
    /// EVT 2.1, 64-bit vectorized words, with the given byte order.
    Evt21(Evt21Endianness),
    /// EVT 3.0, 16-bit words.
    Evt3,
}

/// Byte order of EVT 2.1 words.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Evt21Endianness {
    /// IMX636/646: the type/time/x/y half first, then the mask half, each a little-endian u32.
    Legacy,
    /// GenX320: a plain little-endian u64.
    Little,
}

impl EventFormat {
    /// The name used in RAW headers' `format` key (`EVT2`, `EVT21`, `EVT3`).
    pub fn header_name(self) -> &'static str {
        match self {
            Self::Evt2 => "EVT2",
            Self::Evt21(_) => "EVT21",
            Self::Evt3 => "EVT3",
        }
    }

    /// The legacy `evt` key's value.
    pub fn legacy_evt(self) -> &'static str {
        match self {
            Self::Evt2 => "2.0",
            Self::Evt21(_) => "2.1",
            Self::Evt3 => "3.0",
        }
    }

    /// Short name for the CLI and stats (`evt2`, `evt21`, `evt3`).
    pub fn cli_name(self) -> &'static str {
        match self {
            Self::Evt2 => "evt2",
            Self::Evt21(_) => "evt21",
            Self::Evt3 => "evt3",
        }
    }
}

/// A contrast-detection event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CdEvent {
    /// Time, µs (wraps unrolled).
    pub t_us: u64,
    /// Column.
    pub x: u16,
    /// Row.
    pub y: u16,
    /// Polarity.
    pub polarity: Polarity,
}

/// An external-trigger edge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TriggerEvent {
    /// Time, µs.
    pub t_us: u64,
    /// Channel id (0 on the box's IMX646 board).
    pub channel: u8,
    /// Edge.
    pub edge: TriggerEdge,
}

/// Either kind of event, in stream order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Event {
    /// CD event.
    Cd(CdEvent),
    /// Trigger edge.
    Trigger(TriggerEvent),
}

impl Event {
    /// Its time, µs.
    pub fn t_us(&self) -> u64 {
        match self {
            Self::Cd(e) => e.t_us,
            Self::Trigger(e) => e.t_us,
        }
    }
}

/// CD events as the sparse path of a decoder collects them: their times, and beside them each
/// one's pixel packed as the EVT 3.0 ADDR_X word carries it (column in bits 0–10, polarity
/// in bit 11) with the row above (bits 12–22). Kept in these two columns because writing them
/// is two stores a word, where a [`CdEvent`] is four.
#[derive(Debug, Clone, Copy)]
pub struct CdRun<'a> {
    times: &'a [u64],
    pixels: &'a [u32],
}

impl<'a> CdRun<'a> {
    /// A run of events from their times and packed pixels (as the type says); the longer of
    /// the two is cut to the shorter.
    pub fn new(times: &'a [u64], pixels: &'a [u32]) -> Self {
        let n = times.len().min(pixels.len());
        Self {
            times: &times[..n],
            pixels: &pixels[..n],
        }
    }

    /// Events in the run.
    pub fn len(&self) -> usize {
        self.times.len()
    }

    /// True when it holds none.
    pub fn is_empty(&self) -> bool {
        self.times.is_empty()
    }

    /// The events, in stream order.
    pub fn events(&self) -> impl Iterator<Item = CdEvent> + 'a {
        self.times
            .iter()
            .zip(self.pixels)
            .map(|(&t_us, &pixel)| CdEvent {
                t_us,
                x: (pixel & 0x7FF) as u16,
                y: ((pixel >> 12) & 0x7FF) as u16,
                polarity: if pixel & 0x800 != 0 {
                    Polarity::On
                } else {
                    Polarity::Off
                },
            })
    }
}

/// Receives decoded events. Monomorphized into the decoders: no dynamic dispatch per event.
pub trait EventSink {
    /// One CD event.
    fn cd(&mut self, t_us: u64, x: u16, y: u16, polarity: Polarity);

    /// Up to 32 CD events at (x_base + i, y) for each set bit i of `mask`, all at `t_us` and
    /// already checked against the sensor width. Sinks that can take a run at once override it.
    #[inline]
    fn cd_vector(&mut self, t_us: u64, x_base: u16, y: u16, mask: u32, polarity: Polarity) {
        let mut bits = mask;
        while bits != 0 {
            let i = bits.trailing_zeros() as u16;
            self.cd(t_us, x_base + i, y, polarity);
            bits &= bits - 1;
        }
    }

    /// CD events in stream order, as a decoder's sparse path collects them ([`CdRun`]).
    /// Sinks that can take them at once override it.
    #[inline]
    fn cd_run(&mut self, run: CdRun<'_>) {
        for e in run.events() {
            self.cd(e.t_us, e.x, e.y, e.polarity);
        }
    }

    /// One trigger edge.
    fn trigger(&mut self, t_us: u64, channel: u8, edge: TriggerEdge);
}

impl EventSink for Vec<Event> {
    fn cd(&mut self, t_us: u64, x: u16, y: u16, polarity: Polarity) {
        self.push(Event::Cd(CdEvent {
            t_us,
            x,
            y,
            polarity,
        }));
    }

    fn trigger(&mut self, t_us: u64, channel: u8, edge: TriggerEdge) {
        self.push(Event::Trigger(TriggerEvent {
            t_us,
            channel,
            edge,
        }));
    }
}

/// Counts what a stream held, for `evsbox events stats` and benchmarks.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct CountingSink {
    /// CD events with polarity on.
    pub cd_on: u64,
    /// CD events with polarity off.
    pub cd_off: u64,
    /// Rising edges.
    pub rising: u64,
    /// Falling edges.
    pub falling: u64,
    /// First event time.
    pub first_t_us: Option<u64>,
    /// Last event time.
    pub last_t_us: Option<u64>,
}

impl CountingSink {
    #[inline]
    fn saw(&mut self, t_us: u64) {
        if self.first_t_us.is_none() {
            self.first_t_us = Some(t_us);
        }
        self.last_t_us = Some(t_us);
    }
}

impl EventSink for CountingSink {
    #[inline]
    fn cd(&mut self, t_us: u64, _x: u16, _y: u16, polarity: Polarity) {
        self.saw(t_us);
        match polarity {
            Polarity::On => self.cd_on += 1,
            Polarity::Off => self.cd_off += 1,
        }
    }

    #[inline]
    fn cd_vector(&mut self, t_us: u64, _x: u16, _y: u16, mask: u32, polarity: Polarity) {
        self.saw(t_us);
        let n = mask.count_ones() as u64;
        match polarity {
            Polarity::On => self.cd_on += n,
            Polarity::Off => self.cd_off += n,
        }
    }

    #[inline]
    fn cd_run(&mut self, run: CdRun<'_>) {
        let (Some(&first), Some(&last)) = (run.times.first(), run.times.last()) else {
            return;
        };
        self.saw(first);
        self.last_t_us = Some(last);
        let on = run.pixels.iter().map(|&p| (p >> 11) & 1).sum::<u32>() as u64;
        self.cd_on += on;
        self.cd_off += run.len() as u64 - on;
    }

    fn trigger(&mut self, t_us: u64, _channel: u8, edge: TriggerEdge) {
        self.saw(t_us);
        match edge {
            TriggerEdge::Rising => self.rising += 1,
            TriggerEdge::Falling => self.falling += 1,
        }
    }
}

/// A sink that can gather the two parts of a stream decoded side by side
/// ([`evt3::Evt3Decoder::split_point`]) and join them as if one decoder had read it all.
pub trait JoinSink: EventSink + Default + Send {
    /// Appends what `later` gathered from the second part, its times moved by
    /// `time_offset_us` ([`evt3::Join::time_offset_us`]).
    fn append_later(&mut self, later: Self, time_offset_us: u64);
}

impl JoinSink for CountingSink {
    fn append_later(&mut self, later: Self, time_offset_us: u64) {
        self.cd_on += later.cd_on;
        self.cd_off += later.cd_off;
        self.rising += later.rising;
        self.falling += later.falling;
        let moved = |t: Option<u64>| t.map(|t| t + time_offset_us);
        self.first_t_us = self.first_t_us.or(moved(later.first_t_us));
        self.last_t_us = moved(later.last_t_us).or(self.last_t_us);
    }
}

/// What a decoder saw besides events: monitoring words and protocol errors.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct DecodeStats {
    /// Bytes handed to the decoder.
    pub bytes: u64,
    /// Words skipped before the first TIME_HIGH (normal at stream start).
    pub words_before_first_time_high: u64,
    /// Time wraps unrolled.
    pub time_wraps: u64,
    /// ERC monitoring words (OTHERS 0x014 / 0x016).
    pub erc_words: u64,
    /// Sum of ERC input counts.
    pub erc_in_count: u64,
    /// Sum of ERC output counts.
    pub erc_out_count: u64,
    /// Other OTHERS words (subtypes not interpreted).
    pub other_words: u64,
    /// Padding words (EVT3 0x9, e.g. 0x9999 fillers).
    pub padding_words: u64,
    /// Error: a vector without VECT_BASE_X, or whose base puts pixels beyond the width.
    pub invalid_vector_base: u64,
    /// Error: a VECT_8 not preceded by two VECT_12 (incomplete triplet).
    pub partial_vectors: u64,
    /// Error: TIME_HIGH went backwards without being a wrap.
    pub non_monotonic_time_high: u64,
    /// Error: an event with x ≥ width or y ≥ height (dropped).
    pub out_of_geometry: u64,
    /// Error: a word of an unknown or unused type, or a CONTINUED outside a group.
    pub unknown_words: u64,
    /// Bytes of a trailing partial word when the stream ended (a truncated file).
    pub truncated_bytes: u64,
}

impl DecodeStats {
    /// Adds `other`'s counters to these (two parts of one stream decoded apart).
    pub fn add(&mut self, other: &DecodeStats) {
        self.bytes += other.bytes;
        self.words_before_first_time_high += other.words_before_first_time_high;
        self.time_wraps += other.time_wraps;
        self.erc_words += other.erc_words;
        self.erc_in_count += other.erc_in_count;
        self.erc_out_count += other.erc_out_count;
        self.other_words += other.other_words;
        self.padding_words += other.padding_words;
        self.invalid_vector_base += other.invalid_vector_base;
        self.partial_vectors += other.partial_vectors;
        self.non_monotonic_time_high += other.non_monotonic_time_high;
        self.out_of_geometry += other.out_of_geometry;
        self.unknown_words += other.unknown_words;
        self.truncated_bytes += other.truncated_bytes;
    }

    /// Protocol errors of every kind together.
    pub fn errors(&self) -> u64 {
        self.invalid_vector_base
            + self.partial_vectors
            + self.non_monotonic_time_high
            + self.out_of_geometry
            + self.unknown_words
            + self.truncated_bytes.min(1)
    }
}

/// The bytes of a word split across two buffers, kept until the next buffer completes it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct WordCarry<const N: usize> {
    bytes: [u8; N],
    len: usize,
}

impl<const N: usize> Default for WordCarry<N> {
    fn default() -> Self {
        Self {
            bytes: [0; N],
            len: 0,
        }
    }
}

impl<const N: usize> WordCarry<N> {
    /// Completes a carried word from the front of `input`. Returns the word when one became
    /// whole, and what is left of `input` (empty when it only extended the carry).
    #[inline]
    pub(crate) fn complete<'a>(&mut self, input: &'a [u8]) -> (Option<[u8; N]>, &'a [u8]) {
        if self.len == 0 {
            return (None, input);
        }
        let take = (N - self.len).min(input.len());
        self.bytes[self.len..self.len + take].copy_from_slice(&input[..take]);
        self.len += take;
        if self.len < N {
            return (None, &input[take..]);
        }
        self.len = 0;
        (Some(self.bytes), &input[take..])
    }

    /// Keeps the tail of a buffer that is shorter than a word.
    #[inline]
    pub(crate) fn keep(&mut self, tail: &[u8]) {
        self.bytes[..tail.len()].copy_from_slice(tail);
        self.len = tail.len();
    }

    /// True while a word is still incomplete (the last input was used up extending it).
    #[inline]
    pub(crate) fn is_pending(&self) -> bool {
        self.len > 0
    }

    /// Bytes carried and drops them (the stream ended inside a word).
    pub(crate) fn take_truncated(&mut self) -> usize {
        std::mem::take(&mut self.len)
    }
}

/// Rate limit for protocol-error log lines: at most one per second per decoder.
#[derive(Debug, Default, Clone)]
pub(crate) struct ErrorLog {
    last: Option<Instant>,
    suppressed: u64,
}

impl ErrorLog {
    #[cold]
    pub(crate) fn report(&mut self, format: &str, what: &str, word: u64, offset: u64) {
        let now = Instant::now();
        if self
            .last
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1))
        {
            tracing::warn!(
                format,
                error = what,
                word = format_args!("{word:#x}"),
                byte_offset = offset,
                suppressed = self.suppressed,
                "event stream protocol error"
            );
            self.last = Some(now);
            self.suppressed = 0;
        } else {
            self.suppressed += 1;
        }
    }
}

/// Any of the decoders, chosen at run time from a RAW header.
#[derive(Debug, Clone)]
pub enum AnyDecoder {
    /// EVT 2.0
    Evt2(evt2::Evt2Decoder),
    /// EVT 2.1
    Evt21(evt21::Evt21Decoder),
    /// EVT 3.0
    Evt3(evt3::Evt3Decoder),
}

impl AnyDecoder {
    /// A decoder for `format` on a `width`×`height` sensor.
    pub fn new(format: EventFormat, width: u16, height: u16) -> Self {
        match format {
            EventFormat::Evt2 => Self::Evt2(evt2::Evt2Decoder::new(width, height)),
            EventFormat::Evt21(e) => Self::Evt21(evt21::Evt21Decoder::new(e, width, height)),
            EventFormat::Evt3 => Self::Evt3(evt3::Evt3Decoder::new(width, height)),
        }
    }

    /// Decodes `bytes`, continuing from the previous call.
    #[inline]
    pub fn decode<S: EventSink>(&mut self, bytes: &[u8], sink: &mut S) {
        match self {
            Self::Evt2(d) => d.decode(bytes, sink),
            Self::Evt21(d) => d.decode(bytes, sink),
            Self::Evt3(d) => d.decode(bytes, sink),
        }
    }

    /// Declares the end of the stream (a partial word left over is counted as truncated).
    pub fn finish(&mut self) {
        match self {
            Self::Evt2(d) => d.finish(),
            Self::Evt21(d) => d.finish(),
            Self::Evt3(d) => d.finish(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> &DecodeStats {
        match self {
            Self::Evt2(d) => d.stats(),
            Self::Evt21(d) => d.stats(),
            Self::Evt3(d) => d.stats(),
        }
    }
}

/// Any of the encoders.
#[derive(Debug, Clone)]
pub enum AnyEncoder {
    /// EVT 2.0
    Evt2(evt2::Evt2Encoder),
    /// EVT 2.1
    Evt21(evt21::Evt21Encoder),
    /// EVT 3.0
    Evt3(evt3::Evt3Encoder),
}

impl AnyEncoder {
    /// An encoder for `format`.
    pub fn new(format: EventFormat) -> Self {
        match format {
            EventFormat::Evt2 => Self::Evt2(evt2::Evt2Encoder::default()),
            EventFormat::Evt21(e) => Self::Evt21(evt21::Evt21Encoder::new(e)),
            EventFormat::Evt3 => Self::Evt3(evt3::Evt3Encoder::default()),
        }
    }

    /// Appends the encoding of `events` (in time order) to `out`.
    pub fn encode(&mut self, events: &[Event], out: &mut Vec<u8>) -> Result<(), EncodeError> {
        match self {
            Self::Evt2(e) => e.encode(events, out),
            Self::Evt21(e) => e.encode(events, out),
            Self::Evt3(e) => e.encode(events, out),
        }
    }
}

/// Why events could not be encoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// Events must be in non-decreasing time order.
    #[error("event at {t_us} µs comes after one at {previous_us} µs: sort events by time first")]
    OutOfOrder {
        /// offending time
        t_us: u64,
        /// previous time
        previous_us: u64,
    },
    /// A coordinate or id does not fit the format.
    #[error("{what} = {value} does not fit the {format} format (max {max})")]
    OutOfRange {
        /// field
        what: &'static str,
        /// value
        value: u64,
        /// largest allowed
        max: u64,
        /// format
        format: &'static str,
    },
}

/// Collects into `columns` the x of the CD events from `events[start]` on that share its time,
/// row and polarity (a vector run); returns the index after the run. Coordinates must fit the
/// 11-bit fields of every format.
pub(crate) fn collect_cd_run(
    events: &[Event],
    start: usize,
    first: &CdEvent,
    columns: &mut Vec<u16>,
    format: &'static str,
) -> Result<usize, EncodeError> {
    let mut end = start;
    while let Some(Event::Cd(e)) = events.get(end) {
        if e.t_us != first.t_us || e.y != first.y || e.polarity != first.polarity {
            break;
        }
        if e.x > 0x7FF || e.y > 0x7FF {
            return Err(EncodeError::OutOfRange {
                what: "coordinate",
                value: e.x.max(e.y) as u64,
                max: 0x7FF,
                format,
            });
        }
        columns.push(e.x);
        end += 1;
    }
    Ok(end)
}

/// Checks ordering and returns the event's time.
#[inline]
pub(crate) fn check_order(previous: &mut Option<u64>, t_us: u64) -> Result<(), EncodeError> {
    if let Some(p) = *previous {
        if t_us < p {
            return Err(EncodeError::OutOfOrder {
                t_us,
                previous_us: p,
            });
        }
    }
    *previous = Some(t_us);
    Ok(())
}
