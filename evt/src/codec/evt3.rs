//! EVT 3.0: 16-bit words, type in bits 15..12 (`shared/docs/event-camera.md` §4).
//!
//! Owns: the decoder state across buffers (half word, y, vector base and polarity, time
//! high/low and wrap count, OTHERS group) and the encoder. Never: allocates per event, or
//! panics on any input. The decoder's hot loop takes the IMX636's vector triplet
//! VECT_12 VECT_12 VECT_8 as one 32-bit mask when all three words are in the buffer; word by
//! word gives the same events, so a triplet split across buffers decodes identically.

use std::hint::select_unpredictable;

use super::{
    check_order, collect_cd_run, CdRun, DecodeStats, EncodeError, ErrorLog, Event, EventSink,
    Polarity, TriggerEdge,
};

const ADDR_Y: u16 = 0x0;
const ADDR_Y_NON_CD: u16 = 0x1;
const ADDR_X: u16 = 0x2;
const VECT_BASE_X: u16 = 0x3;
const VECT_12: u16 = 0x4;
const VECT_8: u16 = 0x5;
const TIME_LOW: u16 = 0x6;
const CONTINUED_4: u16 = 0x7;
const TIME_HIGH: u16 = 0x8;
const PADDING: u16 = 0x9;
const EXT_TRIGGER: u16 = 0xA;
const OTHERS: u16 = 0xE;
const CONTINUED_12: u16 = 0xF;

/// OTHERS subtypes with ERC counts.
const ERC_IN: u16 = 0x014;
const ERC_OUT: u16 = 0x016;
/// How far [`Evt3Decoder::split_point`] looks for a TIME_HIGH (an IMX636 sends one every
/// 4 096 µs; a million words is seconds of a dense stream).
const SPLIT_SEARCH_WORDS: usize = 1 << 20;
/// Words of an IMX636 monitoring block ([`monitoring_block_words`]).
const MONITORING_BLOCK_WORDS: usize = 9;
/// CD events the sparse path collects before handing them to the sink in one call.
const BATCH: usize = 256;
/// Time-high values apart for a backwards step to be a wrap (OpenEB's HAL rule).
const WRAP_THRESHOLD: u64 = 2048;

#[derive(Debug, Clone, Copy)]
struct OthersGroup {
    subtype: u16,
    payload: u32,
    continued: u8,
}

/// Streaming EVT 3.0 decoder.
#[derive(Debug, Clone)]
pub struct Evt3Decoder {
    state: Evt3State,
    pending_byte: Option<u8>,
    log: ErrorLog,
    /// Set on a continuation that stopped: the offset in the bytes of its `decode` call of
    /// the first word it did not take.
    halted_at: Option<usize>,
}

/// Everything the word loop touches, copied into locals for the length of one buffer so that
/// it lives in registers rather than behind `&mut self`.
#[derive(Debug, Clone, Copy)]
struct Evt3State {
    width: u16,
    height: u16,
    started: bool,
    time_high: u64,
    loops: u64,
    t_us: u64,
    y: u16,
    cd_valid: bool,
    y_out_of_range: bool,
    base_x: u32,
    vector_polarity: Polarity,
    vector_base_valid: bool,
    vect12_in_run: u8,
    others: Option<OthersGroup>,
    /// A continuation decoder ([`Evt3Decoder::continuation`]) does not know the row until the
    /// stream names one, nor the vector base until a VECT_BASE_X.
    row_unknown: bool,
    vector_unknown: bool,
    /// A continuation met a word that needs what it does not know, and stopped before it.
    halted: bool,
    stats: DecodeStats,
}

#[inline(always)]
fn polarity_of(word: u16) -> Polarity {
    if word & 0x800 != 0 {
        Polarity::On
    } else {
        Polarity::Off
    }
}

impl Evt3Decoder {
    /// A decoder for a `width`×`height` sensor.
    pub fn new(width: u16, height: u16) -> Self {
        Self {
            state: Evt3State::new(width, height),
            pending_byte: None,
            log: ErrorLog::default(),
            halted_at: None,
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> &DecodeStats {
        &self.state.stats
    }

    /// Current time of the stream, µs.
    pub fn time_us(&self) -> u64 {
        self.state.t_us
    }

    /// End of stream: a half word left over is a truncation.
    pub fn finish(&mut self) {
        if self.pending_byte.take().is_some() {
            self.state.stats.truncated_bytes += 1;
        }
        // A bare OTHERS word at the very end is whole; one cut inside its payload is not.
        let cut = self.state.others.is_some_and(|g| g.continued > 0);
        self.state.close_others(cut);
    }

    /// A byte offset in `bytes`, at or after `near` (rounded to a word), where a
    /// [`Evt3Continuation`] can take over: a TIME_HIGH word whose next words name a row before
    /// any needs one. `bytes` must start on a word boundary of the stream. None when no such
    /// word lies within a million words after `near`, or before the last word.
    ///
    /// Why a TIME_HIGH: it sets the time whole, and it ends any OTHERS group, so what the
    /// continuation does not know is only the row, the vector base and the loop count.
    pub fn split_point(bytes: &[u8], near: usize) -> Option<usize> {
        let (pairs, _) = bytes.as_chunks::<2>();
        let kind = |i: usize| u16::from_le_bytes(pairs[i]) >> 12;
        let first = (near / 2).max(1);
        let last = pairs.len().min(first.saturating_add(SPLIT_SEARCH_WORDS));
        (first..last).find_map(|i| {
            if kind(i) != TIME_HIGH {
                return None;
            }
            let ahead = (i + 1..pairs.len().min(i + 17)).map(kind);
            for k in ahead {
                match k {
                    ADDR_Y | ADDR_Y_NON_CD => return Some(2 * i),
                    ADDR_X | VECT_12 | VECT_8 => return None,
                    _ => {}
                }
            }
            None
        })
    }

    /// A decoder for `bytes[split..]`, to run beside this one while this one decodes
    /// `bytes[..split]` (`split` from [`Evt3Decoder::split_point`], `bytes` starting where
    /// this decoder stands). None when the word at `split` is not a TIME_HIGH or this
    /// decoder holds half a word.
    pub fn continuation(&self, bytes: &[u8], split: usize) -> Option<Evt3Continuation> {
        let word = u16::from_le_bytes([*bytes.get(split)?, *bytes.get(split + 1)?]);
        if word >> 12 != TIME_HIGH || !split.is_multiple_of(2) || self.pending_byte.is_some() {
            return None;
        }
        let mut state = Evt3State::new(self.state.width, self.state.height);
        state.row_unknown = true;
        state.vector_unknown = true;
        let start_bytes = self.state.stats.bytes + split as u64;
        // Counted from the stream's start, so that logged offsets name the right byte.
        state.stats.bytes = start_bytes;
        Some(Evt3Continuation {
            decoder: Self {
                state,
                pending_byte: None,
                log: ErrorLog::default(),
                halted_at: None,
            },
            time_high: (word & 0xFFF) as u64,
            start_bytes,
        })
    }

    /// Takes over from `later` once this decoder has decoded exactly the bytes before its
    /// split: the state becomes the stream's state where `later` stopped, as if one decoder
    /// had read it all. The events `later` delivered must be moved by
    /// [`Join::time_offset_us`]; where `later` halted, this decoder goes on from
    /// [`Join::resume_at`] (an offset in `later`'s bytes).
    pub fn join(&mut self, later: Evt3Continuation) -> Join {
        let Evt3Continuation {
            decoder,
            time_high,
            start_bytes,
        } = later;
        let before = &mut self.state;
        // The TIME_HIGH at the split ends what this decoder left open and steps the time.
        let split_word = (TIME_HIGH << 12) | time_high as u16;
        before.end_others_group(&mut self.log, split_word, start_bytes);
        let mut wraps = 0;
        if before.started && time_high != before.time_high {
            if before.time_high >= time_high + WRAP_THRESHOLD {
                wraps = 1;
            } else if time_high < before.time_high {
                before.stats.non_monotonic_time_high += 1;
                Evt3State::error(
                    &mut self.log,
                    "TIME_HIGH went backwards",
                    split_word,
                    start_bytes,
                );
            }
        }
        let loops = before.loops + wraps;
        let mut after = decoder.state;
        after.loops += loops;
        after.t_us += loops << 24;
        if after.row_unknown {
            (after.y, after.cd_valid, after.y_out_of_range) =
                (before.y, before.cd_valid, before.y_out_of_range);
        }
        if after.vector_unknown {
            after.base_x = before.base_x;
            after.vector_polarity = before.vector_polarity;
            after.vector_base_valid = before.vector_base_valid;
            after.vect12_in_run = before.vect12_in_run;
        }
        (after.row_unknown, after.vector_unknown, after.halted) = (false, false, false);
        let bytes = after.stats.bytes;
        after.stats.add(&before.stats);
        after.stats.bytes = bytes;
        after.stats.time_wraps += wraps;
        self.state = after;
        self.pending_byte = decoder.pending_byte;
        Join {
            time_offset_us: loops << 24,
            resume_at: decoder.halted_at,
        }
    }

    /// Decodes `bytes`, continuing from the previous call.
    pub fn decode<S: EventSink>(&mut self, mut bytes: &[u8], sink: &mut S) {
        let mut st = self.state;
        let log = &mut self.log;
        let start_offset = st.stats.bytes;
        st.stats.bytes += bytes.len() as u64;
        if let Some(low) = self.pending_byte {
            let Some((&high, rest)) = bytes.split_first() else {
                self.state = st;
                return;
            };
            self.pending_byte = None;
            st.word(u16::from_le_bytes([low, high]), sink, log, start_offset);
            if st.halted {
                // The joined decoder completes this word again from the byte kept.
                (st.stats.bytes, self.pending_byte, self.halted_at) =
                    (start_offset, Some(low), Some(0));
                self.state = st;
                return;
            }
            bytes = rest;
        }
        // Bytes of this call before `bytes` now (the one that completed a carried word).
        let lead = (st.stats.bytes - start_offset) as usize - bytes.len();
        let (pairs, _) = bytes.as_chunks::<2>();
        let words = pairs.len();
        let word_at = |i: usize| u16::from_le_bytes(pairs[i]);
        let mut batch = SparseBatch::new();
        let mut batched = 0usize;
        let width = st.width;
        // What the sparse path takes, by word type: a row below the height, a column below
        // the width, any time low (an 11-bit value is always below 0x800); nothing else.
        let mut limit = [0u16; 16];
        limit[ADDR_Y as usize] = st.height;
        limit[ADDR_X as usize] = width;
        limit[TIME_LOW as usize] = 0x800;
        let mut plain = st.plain();
        let mut time_base = st.time_base();
        let (mut y, mut t_us) = (st.y, st.t_us);
        let mut i = 0;
        let takes = |w: u16| (w & 0x7FF) < limit[(w >> 12) as usize];
        while i < words {
            // The sparse path takes a row, a column or a time low, in range, while the stream
            // has started, a row is valid and no OTHERS group is open: four words at a time
            // with one more well-predicted branch when the next three are such too, else one.
            let w = word_at(i);
            let kind = w >> 12;
            if plain && takes(w) {
                let step = if i + 4 <= words {
                    let next = [word_at(i + 1), word_at(i + 2), word_at(i + 3)];
                    takes(next[0]) & takes(next[1]) & takes(next[2])
                } else {
                    false
                };
                if step {
                    for k in 0..4 {
                        let w = word_at(i + k);
                        batch.sparse_word(w, time_base, &mut y, &mut t_us, &mut batched);
                    }
                    i += 4;
                } else {
                    batch.sparse_word(w, time_base, &mut y, &mut t_us, &mut batched);
                    i += 1;
                }
                if batched > BATCH - 4 {
                    batch.flush(batched, sink);
                    batched = 0;
                }
                continue;
            }
            batch.flush(batched, sink);
            batched = 0;
            (st.y, st.t_us) = (y, t_us);
            // A whole IMX636 monitoring block, every ~400 µs: its nine words at once.
            if kind == OTHERS && st.plain() && i + MONITORING_BLOCK_WORDS < words {
                let block: [u16; MONITORING_BLOCK_WORDS + 1] =
                    std::array::from_fn(|k| word_at(i + k));
                if st.monitoring_block(&block) {
                    i += MONITORING_BLOCK_WORDS;
                    continue;
                }
            }
            // A complete VECT_12 VECT_12 VECT_8 triplet inside the sensor, as one mask; not
            // while an OTHERS group is open, which its first word ends (the one-word path
            // counts that; a proptest found the triplet path leaving the group open, so that a
            // CONTINUED word after it completed an ERC count).
            if kind == VECT_12
                && st.others.is_none()
                && i + 2 < words
                && st.cd_valid
                && st.vector_base_valid
                && st.vect12_in_run == 0
                && st.base_x + 32 <= width as u32
            {
                let w1 = word_at(i + 1);
                let w2 = word_at(i + 2);
                if w1 >> 12 == VECT_12 && w2 >> 12 == VECT_8 {
                    let mask = (w & 0xFFF) as u32
                        | ((w1 & 0xFFF) as u32) << 12
                        | ((w2 & 0xFF) as u32) << 24;
                    if mask != 0 {
                        sink.cd_vector(st.t_us, st.base_x as u16, st.y, mask, st.vector_polarity);
                    }
                    st.base_x += 32;
                    i += 3;
                    continue;
                }
            }
            st.word(w, sink, log, start_offset + (lead + 2 * i) as u64);
            if st.halted {
                // Only a continuation halts; the caller resumes from here with the state
                // `join` gives it.
                st.stats.bytes = start_offset + (lead + 2 * i) as u64;
                self.halted_at = Some(lead + 2 * i);
                break;
            }
            plain = st.plain();
            time_base = st.time_base();
            (y, t_us) = (st.y, st.t_us);
            i += 1;
        }
        batch.flush(batched, sink);
        (st.y, st.t_us) = (y, t_us);
        if bytes.len() % 2 == 1 && self.halted_at.is_none() {
            self.pending_byte = Some(bytes[bytes.len() - 1]);
        }
        self.state = st;
    }
}

/// The CD events of the sparse path, written for every word whether it is an event or not
/// (the count advances only on events), so that collecting them takes no branch: a time and
/// a packed pixel ([`CdRun`]), two stores a word. The count lives in the decode loop's
/// registers, not here.
struct SparseBatch {
    times: [u64; BATCH],
    pixels: [u32; BATCH],
}

impl SparseBatch {
    fn new() -> Self {
        Self {
            times: [0; BATCH],
            pixels: [0; BATCH],
        }
    }

    /// One word of the sparse path (a row, a column or a time low): every update is a select,
    /// because on a sparse stream the three types come in no order a branch predictor learns.
    #[inline(always)]
    fn sparse_word(&mut self, w: u16, time_base: u64, y: &mut u16, t_us: &mut u64, n: &mut usize) {
        let kind = w >> 12;
        *y = select_unpredictable(kind == ADDR_Y, w & 0x7FF, *y);
        *t_us = select_unpredictable(kind == TIME_LOW, time_base | (w & 0xFFF) as u64, *t_us);
        let at = *n % BATCH;
        self.times[at] = *t_us;
        self.pixels[at] = (w & 0xFFF) as u32 | (*y as u32) << 12;
        *n += (kind == ADDR_X) as usize;
    }

    /// Hands the first `n` to `sink`.
    #[inline]
    fn flush<S: EventSink>(&self, n: usize, sink: &mut S) {
        if n > 0 {
            sink.cd_run(CdRun::new(&self.times[..n], &self.pixels[..n]));
        }
    }
}

/// A decoder that starts at a split point of a stream, not knowing what came before it:
/// [`Evt3Decoder::continuation`]. It halts at the first word that would need it (an event
/// before any row, a vector before any base), which on a real stream comes almost never.
#[derive(Debug, Clone)]
pub struct Evt3Continuation {
    decoder: Evt3Decoder,
    time_high: u64,
    start_bytes: u64,
}

impl Evt3Continuation {
    /// Decodes `bytes` (from the split point on; may be called again with what follows).
    pub fn decode<S: EventSink>(&mut self, bytes: &[u8], sink: &mut S) {
        if self.decoder.halted_at.is_none() {
            self.decoder.decode(bytes, sink);
        }
    }
}

/// What [`Evt3Decoder::join`] tells its caller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Join {
    /// µs to add to the time of every event the continuation delivered (the loop count it
    /// could not know).
    pub time_offset_us: u64,
    /// Where the continuation halted, as an offset in the bytes it was given: decoding goes
    /// on from there with the joined decoder. None when it took every byte.
    pub resume_at: Option<usize>,
}

impl Evt3State {
    /// True when the sparse path may take a word: the stream has started, the current row
    /// is a CD row inside the sensor and no OTHERS group is open. A row that is valid stays
    /// valid through every word the sparse path takes, so it never needs to check it.
    #[inline(always)]
    fn plain(&self) -> bool {
        self.started && self.cd_valid && self.others.is_none()
    }

    /// The loop count and time high, as the bits above a TIME_LOW.
    #[inline(always)]
    fn time_base(&self) -> u64 {
        (self.loops << 24) | (self.time_high << 12)
    }

    fn new(width: u16, height: u16) -> Self {
        Self {
            width,
            height,
            started: false,
            time_high: 0,
            loops: 0,
            t_us: 0,
            y: 0,
            cd_valid: false,
            y_out_of_range: false,
            base_x: 0,
            vector_polarity: Polarity::Off,
            vector_base_valid: false,
            vect12_in_run: 0,
            others: None,
            row_unknown: false,
            vector_unknown: false,
            halted: false,
            stats: DecodeStats::default(),
        }
    }

    /// Takes `block` (nine words and the one after) when it is an IMX636 monitoring block
    /// ([`monitoring_block_words`]) that the next word does not extend: the counts are those
    /// of the same words one at a time.
    #[inline]
    fn monitoring_block(&mut self, block: &[u16; MONITORING_BLOCK_WORDS + 1]) -> bool {
        let group = |g: &[u16]| {
            let payload = (g[1] & 0xFFF) as u64 | ((g[2] & 0xFFF) as u64) << 12;
            let whole = g[1] >> 12 == CONTINUED_12
                && g[2] >> 12 == CONTINUED_12
                && g[3] >> 12 == CONTINUED_4;
            (whole, payload & 0x3F_FFFF)
        };
        let (input_whole, input) = group(&block[0..4]);
        let (output_whole, output) = group(&block[4..8]);
        let next = block[9] >> 12;
        if block[0] != (OTHERS << 12) | ERC_IN
            || block[4] != (OTHERS << 12) | ERC_OUT
            || block[8] != (OTHERS << 12) | MONITORING_END
            || !input_whole
            || !output_whole
            || next == CONTINUED_12
            || next == CONTINUED_4
        {
            return false;
        }
        self.stats.erc_words += 2;
        self.stats.erc_in_count += input;
        self.stats.erc_out_count += output;
        self.stats.other_words += 1;
        true
    }

    /// Whether a word of `kind` reads the row or the vector base that a continuation does not
    /// know yet.
    fn depends_on_the_unknown(&self, kind: u16) -> bool {
        let vector = kind == VECT_12 || kind == VECT_8;
        (self.row_unknown && (kind == ADDR_X || vector)) || (self.vector_unknown && vector)
    }

    /// What the word after an OTHERS group does to it when it is not a CONTINUED word: a
    /// group without payload is whole, one cut inside its payload is an error.
    fn end_others_group(&mut self, log: &mut ErrorLog, w: u16, offset: u64) {
        if let Some(group) = self.others {
            if group.continued == 0 {
                // A subtype that takes no payload is whole by itself: the IMX636 ends each
                // monitoring block (the two ERC counts) with a bare 0xE0FF every ~400 µs.
                self.close_others(false);
            } else {
                self.close_others(true);
                Self::error(log, "OTHERS group interrupted", w, offset);
            }
        }
    }

    #[cold]
    #[inline(never)]
    fn error(log: &mut ErrorLog, what: &str, word: u16, offset: u64) {
        log.report("EVT3", what, word as u64, offset);
    }

    #[inline(always)]
    fn close_others(&mut self, interrupted: bool) {
        if let Some(group) = self.others.take() {
            if interrupted {
                self.stats.unknown_words += 1;
                return;
            }
            match group.subtype {
                ERC_IN => {
                    self.stats.erc_words += 1;
                    self.stats.erc_in_count += (group.payload & 0x3F_FFFF) as u64;
                }
                ERC_OUT => {
                    self.stats.erc_words += 1;
                    self.stats.erc_out_count += (group.payload & 0x3F_FFFF) as u64;
                }
                _ => self.stats.other_words += 1,
            }
        }
    }

    #[inline(always)]
    fn vector<S: EventSink>(
        &mut self,
        mut mask: u32,
        bits: u32,
        word: u16,
        offset: u64,
        sink: &mut S,
        log: &mut ErrorLog,
    ) {
        if !self.vector_base_valid {
            self.stats.invalid_vector_base += 1;
            Self::error(log, "vector without VECT_BASE_X", word, offset);
            return;
        }
        if self.cd_valid {
            let width = self.width as u32;
            if self.base_x + bits > width {
                let inside = width.saturating_sub(self.base_x);
                let outside = if inside >= 32 { 0 } else { mask >> inside };
                if outside != 0 {
                    self.stats.out_of_geometry += outside.count_ones() as u64;
                    Self::error(log, "vector pixel beyond the sensor width", word, offset);
                }
                mask = if inside >= 32 {
                    mask
                } else {
                    mask & ((1u32 << inside) - 1)
                };
            }
            if mask != 0 {
                sink.cd_vector(
                    self.t_us,
                    self.base_x as u16,
                    self.y,
                    mask,
                    self.vector_polarity,
                );
            }
        } else if self.y_out_of_range {
            self.stats.out_of_geometry += mask.count_ones() as u64;
        }
        self.base_x += bits;
    }

    /// One word. The three most frequent types (ADDR_X, TIME_LOW, ADDR_Y) are tested first
    /// with plain compares: a jump table over all sixteen types mispredicts on every sparse
    /// stream and costs more than the whole rest of the decode.
    #[inline(always)]
    fn word<S: EventSink>(&mut self, w: u16, sink: &mut S, log: &mut ErrorLog, offset: u64) {
        let kind = w >> 12;
        if self.started && self.others.is_none() {
            if kind == ADDR_X {
                let x = w & 0x7FF;
                if self.cd_valid && x < self.width {
                    sink.cd(self.t_us, x, self.y, polarity_of(w));
                    return;
                }
            } else if kind == TIME_LOW {
                self.t_us = (self.loops << 24) | (self.time_high << 12) | (w & 0xFFF) as u64;
                return;
            } else if kind == ADDR_Y && w & 0x7FF < self.height {
                self.y = w & 0x7FF;
                self.cd_valid = true;
                self.y_out_of_range = false;
                self.row_unknown = false;
                return;
            }
        }
        self.rare_word(w, sink, log, offset);
    }

    /// Every other case, including the error paths of the frequent types.
    #[inline(never)]
    fn rare_word<S: EventSink>(&mut self, w: u16, sink: &mut S, log: &mut ErrorLog, offset: u64) {
        let kind = w >> 12;
        if !self.started {
            if kind != TIME_HIGH {
                self.stats.words_before_first_time_high += 1;
                return;
            }
            self.started = true;
            self.time_high = (w & 0xFFF) as u64;
            self.t_us = self.time_high << 12;
            return;
        }
        if (self.row_unknown || self.vector_unknown) && self.depends_on_the_unknown(kind) {
            self.halted = true;
            return;
        }
        if kind != CONTINUED_12 && kind != CONTINUED_4 {
            self.end_others_group(log, w, offset);
        }
        match kind {
            ADDR_Y => {
                self.row_unknown = false;
                self.y = w & 0x7FF;
                self.cd_valid = self.y < self.height;
                self.y_out_of_range = !self.cd_valid;
                if self.y_out_of_range {
                    Self::error(log, "row beyond the sensor height", w, offset);
                }
            }
            ADDR_Y_NON_CD => {
                self.row_unknown = false;
                self.cd_valid = false;
                self.y_out_of_range = false;
            }
            ADDR_X => {
                let x = w & 0x7FF;
                if self.cd_valid {
                    if x < self.width {
                        sink.cd(self.t_us, x, self.y, polarity_of(w));
                    } else {
                        self.stats.out_of_geometry += 1;
                        Self::error(log, "column beyond the sensor width", w, offset);
                    }
                } else if self.y_out_of_range {
                    self.stats.out_of_geometry += 1;
                }
            }
            VECT_BASE_X => {
                self.vector_unknown = false;
                self.base_x = (w & 0x7FF) as u32;
                self.vector_polarity = polarity_of(w);
                self.vector_base_valid = true;
                self.vect12_in_run = 0;
                if self.base_x >= self.width as u32 {
                    self.stats.invalid_vector_base += 1;
                    Self::error(log, "VECT_BASE_X beyond the sensor width", w, offset);
                }
            }
            VECT_12 => {
                self.vector((w & 0xFFF) as u32, 12, w, offset, sink, log);
                self.vect12_in_run = self.vect12_in_run.saturating_add(1);
            }
            VECT_8 => {
                if self.vect12_in_run != 2 {
                    self.stats.partial_vectors += 1;
                    Self::error(log, "VECT_8 without two VECT_12 before it", w, offset);
                }
                self.vector((w & 0xFF) as u32, 8, w, offset, sink, log);
                self.vect12_in_run = 0;
            }
            TIME_LOW => {
                self.t_us = (self.loops << 24) | (self.time_high << 12) | (w & 0xFFF) as u64;
            }
            TIME_HIGH => {
                let new = (w & 0xFFF) as u64;
                if new != self.time_high {
                    if self.time_high >= new + WRAP_THRESHOLD {
                        self.loops += 1;
                        self.stats.time_wraps += 1;
                    } else if new < self.time_high {
                        self.stats.non_monotonic_time_high += 1;
                        Self::error(log, "TIME_HIGH went backwards", w, offset);
                    }
                    self.time_high = new;
                }
                self.t_us = (self.loops << 24) | (self.time_high << 12);
            }
            EXT_TRIGGER => {
                let edge = if w & 1 != 0 {
                    TriggerEdge::Rising
                } else {
                    TriggerEdge::Falling
                };
                sink.trigger(self.t_us, ((w >> 8) & 0xF) as u8, edge);
            }
            OTHERS => {
                self.others = Some(OthersGroup {
                    subtype: w & 0xFFF,
                    payload: 0,
                    continued: 0,
                });
            }
            CONTINUED_12 => match self.others.as_mut() {
                Some(group) if group.continued < 2 => {
                    group.payload |= ((w & 0xFFF) as u32) << (12 * group.continued as u32);
                    group.continued += 1;
                }
                _ => {
                    self.close_others(true);
                    self.stats.unknown_words += 1;
                    Self::error(log, "CONTINUED_12 outside an OTHERS group", w, offset);
                }
            },
            CONTINUED_4 => match self.others.as_mut() {
                Some(group) if group.continued == 2 => {
                    group.payload |= ((w & 0xF) as u32) << 24;
                    self.close_others(false);
                }
                _ => {
                    self.close_others(true);
                    self.stats.unknown_words += 1;
                    Self::error(log, "CONTINUED_4 outside an OTHERS group", w, offset);
                }
            },
            PADDING => self.stats.padding_words += 1,
            _ => {
                self.stats.unknown_words += 1;
                Self::error(log, "unknown word type", w, offset);
            }
        }
    }
}

/// EVT 3.0 encoder: TIME_HIGH steps from 0 (so absolute times survive), TIME_LOW and ADDR_Y
/// only on change, and vector triplets for runs of events on one row at one time.
#[derive(Debug, Clone)]
pub struct Evt3Encoder {
    width: u16,
    time_high_abs: Option<u64>,
    time_low: Option<u64>,
    y: Option<u16>,
    last_t: Option<u64>,
    row: Vec<u16>,
}

impl Default for Evt3Encoder {
    fn default() -> Self {
        Self::new(1280)
    }
}

/// The words of an OTHERS group carrying `payload` (28 bits) of `subtype`.
pub fn others_words(subtype: u16, payload: u32) -> [u16; 4] {
    [
        (OTHERS << 12) | (subtype & 0xFFF),
        (CONTINUED_12 << 12) | (payload & 0xFFF) as u16,
        (CONTINUED_12 << 12) | ((payload >> 12) & 0xFFF) as u16,
        (CONTINUED_4 << 12) | ((payload >> 24) & 0xF) as u16,
    ]
}

/// The words of an ERC count (input when `input`, else output).
pub fn erc_count_words(input: bool, count: u32) -> [u16; 4] {
    others_words(if input { ERC_IN } else { ERC_OUT }, count & 0x3F_FFFF)
}

/// The OTHERS subtype that ends an IMX636 monitoring block, alone, without a payload.
pub const MONITORING_END: u16 = 0x0FF;

/// The words of one monitoring block as an IMX636 (EVK4) sends it about every 400 µs: the ERC
/// input and output counts, then a bare OTHERS 0x0FF.
pub fn monitoring_block_words(erc_in: u32, erc_out: u32) -> [u16; 9] {
    let (i, o) = (
        erc_count_words(true, erc_in),
        erc_count_words(false, erc_out),
    );
    [
        i[0],
        i[1],
        i[2],
        i[3],
        o[0],
        o[1],
        o[2],
        o[3],
        (OTHERS << 12) | MONITORING_END,
    ]
}

fn push(out: &mut Vec<u8>, word: u16) {
    out.extend_from_slice(&word.to_le_bytes());
}

impl Evt3Encoder {
    /// An encoder for a sensor `width` pixels wide (vectors never reach past it).
    pub fn new(width: u16) -> Self {
        Self {
            width,
            time_high_abs: None,
            time_low: None,
            y: None,
            last_t: None,
            row: Vec::new(),
        }
    }

    fn set_time(&mut self, t_us: u64, out: &mut Vec<u8>) {
        let target = t_us >> 12;
        let mut current = match self.time_high_abs {
            Some(c) => c,
            None => {
                push(out, TIME_HIGH << 12);
                0
            }
        };
        if current != target {
            // Forward steps of at most 1024 keep every wrap detectable; a wrap itself is
            // written as a sensor writes it, 0xFFF then 0, which every decoder's wrap rule
            // recognizes (some require a drop of nearly the full 12 bits).
            while current != target {
                let period_last = current | 0xFFF;
                current = if current == period_last {
                    current + 1
                } else {
                    (current + 1024).min(target).min(period_last)
                };
                push(out, (TIME_HIGH << 12) | (current & 0xFFF) as u16);
            }
            self.time_low = None;
        }
        self.time_high_abs = Some(target);
        let low = t_us & 0xFFF;
        if self.time_low != Some(low) {
            push(out, (TIME_LOW << 12) | low as u16);
            self.time_low = Some(low);
        }
    }

    fn set_row(&mut self, y: u16, out: &mut Vec<u8>) {
        if self.y != Some(y) {
            push(out, (ADDR_Y << 12) | y);
            self.y = Some(y);
        }
    }

    /// Writes the CD events of one (t, y, polarity) group whose columns are in `self.row`.
    fn flush_row(&mut self, polarity: Polarity, out: &mut Vec<u8>) {
        let pol_bit: u16 = if polarity == Polarity::On { 0x800 } else { 0 };
        self.row.sort_unstable();
        let mut i = 0;
        while i < self.row.len() {
            let x0 = self.row[i];
            let base = if self.width >= 32 {
                x0.min(self.width - 32)
            } else {
                x0
            };
            let mut mask = 0u32;
            let mut j = i;
            let mut duplicates = Vec::new();
            while j < self.row.len() && self.row[j] < base + 32 && self.width >= 32 {
                let bit = 1u32 << (self.row[j] - base);
                if mask & bit != 0 {
                    duplicates.push(self.row[j]);
                } else {
                    mask |= bit;
                }
                j += 1;
            }
            if mask.count_ones() >= 3 {
                push(out, (VECT_BASE_X << 12) | pol_bit | base);
                push(out, (VECT_12 << 12) | (mask & 0xFFF) as u16);
                push(out, (VECT_12 << 12) | ((mask >> 12) & 0xFFF) as u16);
                push(out, (VECT_8 << 12) | ((mask >> 24) & 0xFF) as u16);
                for x in duplicates {
                    push(out, (ADDR_X << 12) | pol_bit | x);
                }
                i = j;
            } else {
                push(out, (ADDR_X << 12) | pol_bit | x0);
                i += 1;
            }
        }
        self.row.clear();
    }

    /// Appends a monitoring block ([`monitoring_block_words`]) at `t_us` (not before the last
    /// encoded time), as a real camera's stream carries one between its events.
    pub fn monitoring_block(
        &mut self,
        t_us: u64,
        erc_in: u32,
        erc_out: u32,
        out: &mut Vec<u8>,
    ) -> Result<(), EncodeError> {
        check_order(&mut self.last_t, t_us)?;
        self.set_time(t_us, out);
        for w in monitoring_block_words(erc_in, erc_out) {
            push(out, w);
        }
        Ok(())
    }

    /// Appends the encoding of `events` (time-ordered) to `out`.
    pub fn encode(&mut self, events: &[Event], out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let mut k = 0;
        while k < events.len() {
            match events[k] {
                Event::Trigger(e) => {
                    check_order(&mut self.last_t, e.t_us)?;
                    if e.channel > 0xF {
                        return Err(EncodeError::OutOfRange {
                            what: "trigger channel",
                            value: e.channel as u64,
                            max: 0xF,
                            format: "EVT3",
                        });
                    }
                    self.set_time(e.t_us, out);
                    let edge = (e.edge == TriggerEdge::Rising) as u16;
                    push(out, (EXT_TRIGGER << 12) | ((e.channel as u16) << 8) | edge);
                    k += 1;
                }
                Event::Cd(first) => {
                    check_order(&mut self.last_t, first.t_us)?;
                    let end = collect_cd_run(events, k, &first, &mut self.row, "EVT3")?;
                    self.set_time(first.t_us, out);
                    self.set_row(first.y, out);
                    self.flush_row(first.polarity, out);
                    k = end;
                }
            }
        }
        Ok(())
    }
}
