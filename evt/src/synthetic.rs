//! Streams shaped like what a real camera sends, for benchmarks and tests: an IMX636's EVT 3.0
//! at a sparse scene's rate, word for word as the sensor orders them.
//!
//! Owns: the word mix of a real sparse recording (what issue #20 measured on an EVK4: ADDR_Y,
//! ADDR_X and TIME_LOW dominate, 1.7 vector words per 10 000, a monitoring block about every
//! 400 µs). Never: goes through the encoder — an encoder writes the words it prefers, a sensor
//! writes these, and the decoder must be measured on the sensor's.

use crate::codec::evt3::monitoring_block_words;

/// What [`imx636_sparse_evt3`] wrote.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SparseStreamCounts {
    /// CD events in the stream (vector bits included).
    pub cd_events: u64,
    /// 16-bit words.
    pub words: u64,
    /// Monitoring blocks (the ERC counts and a bare OTHERS 0x0FF).
    pub monitoring_blocks: u64,
    /// Words of vector triplets (VECT_BASE_X, VECT_12 ×2, VECT_8).
    pub vector_words: u64,
    /// Last event time, µs.
    pub last_t_us: u64,
}

fn next(state: &mut u64) -> u64 {
    // xorshift64: deterministic, no dependency, good enough to scatter pixels.
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}

/// Appends `seconds` of a sparse IMX636 stream (`width`×`height`, `rate_hz` CD events a second
/// on average) to `out`, seeded by `seed`. Each event is the sensor's TIME_LOW (when the µs
/// changed: one event in five shares the one before's), ADDR_Y (when the row changed: one in
/// seven shares it) and ADDR_X; one event in about 7 000 comes as a
/// vector triplet instead (a short run of pixels on one row at one time, so about 1.7 vector
/// words per 10 000); TIME_HIGH on every 4 096 µs boundary (wraps after 2^24 µs as the sensor
/// wraps); a monitoring block (ERC in, ERC out, OTHERS 0x0FF) every 400 µs.
pub fn imx636_sparse_evt3(
    width: u16,
    height: u16,
    rate_hz: f64,
    seconds: f64,
    seed: u64,
    out: &mut Vec<u8>,
) -> SparseStreamCounts {
    let mut counts = SparseStreamCounts::default();
    let mut rng = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let push = |out: &mut Vec<u8>, counts: &mut SparseStreamCounts, w: u16| {
        out.extend_from_slice(&w.to_le_bytes());
        counts.words += 1;
    };
    let end_us = (seconds * 1e6) as u64;
    let mean_gap_us = 1e6 / rate_hz.max(1.0);
    let mut t = 0u64;
    let mut time_high: Option<u64> = None;
    let mut time_low: Option<u64> = None;
    let mut row: Option<u16> = None;
    let mut next_monitoring = 400u64;
    while t < end_us {
        // Exponential gaps: a Poisson process of events.
        let u = ((next(&mut rng) >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
        let burst = next(&mut rng);
        // One event in five shares the µs of the one before (a moving edge fires neighbours
        // together), so the word order is irregular as a real scene's is.
        if !burst.is_multiple_of(5) {
            t += (-u.ln() * mean_gap_us).round() as u64;
        }
        if t >= end_us {
            break;
        }
        let mut set_time = |out: &mut Vec<u8>, counts: &mut SparseStreamCounts, at: u64| {
            let high = at >> 12;
            if time_high != Some(high) {
                let mut h = time_high.map_or(high, |h| h + 1);
                while h <= high {
                    push(out, counts, 0x8000 | (h & 0xFFF) as u16);
                    h += 1;
                }
                time_high = Some(high);
                time_low = None;
            }
            if time_low != Some(at & 0xFFF) {
                push(out, counts, 0x6000 | (at & 0xFFF) as u16);
                time_low = Some(at & 0xFFF);
            }
        };
        while next_monitoring <= t {
            set_time(out, &mut counts, next_monitoring);
            let input = (next(&mut rng) % 200) as u32;
            for w in monitoring_block_words(input, input) {
                push(out, &mut counts, w);
            }
            counts.monitoring_blocks += 1;
            next_monitoring += 400;
        }
        set_time(out, &mut counts, t);
        // One in seven on the row of the one before.
        let y = match row {
            Some(y) if (burst >> 32).is_multiple_of(7) => y,
            _ => (next(&mut rng) % height as u64) as u16,
        };
        if row != Some(y) {
            push(out, &mut counts, y & 0x7FF);
            row = Some(y);
        }
        let polarity = ((next(&mut rng) & 1) as u16) << 11;
        if next(&mut rng).is_multiple_of(7000) && width >= 32 {
            let base = (next(&mut rng) % (width as u64 - 31)) as u16;
            let mask = (next(&mut rng) as u32) | 1;
            push(out, &mut counts, 0x3000 | polarity | base);
            push(out, &mut counts, 0x4000 | (mask & 0xFFF) as u16);
            push(out, &mut counts, 0x4000 | ((mask >> 12) & 0xFFF) as u16);
            push(out, &mut counts, 0x5000 | ((mask >> 24) & 0xFF) as u16);
            counts.vector_words += 4;
            counts.cd_events += mask.count_ones() as u64;
        } else {
            let x = (next(&mut rng) % width as u64) as u16;
            push(out, &mut counts, 0x2000 | polarity | x);
            counts.cd_events += 1;
        }
        counts.last_t_us = t;
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::evt3::Evt3Decoder;
    use crate::codec::CountingSink;

    #[test]
    fn the_sparse_stream_has_the_real_recordings_shape_and_decodes_without_errors() {
        let mut bytes = Vec::new();
        let counts = imx636_sparse_evt3(1280, 720, 113_000.0, 2.0, 5, &mut bytes);
        let per_event = counts.words as f64 / counts.cd_events as f64;
        assert!(
            (2.5..4.0).contains(&per_event),
            "{per_event} words per event"
        );
        let vectors_per_10k = counts.vector_words as f64 / counts.words as f64 * 1e4;
        assert!((0.5..4.0).contains(&vectors_per_10k), "{vectors_per_10k}");
        assert_eq!(counts.monitoring_blocks, 2_000_000 / 400 - 1);
        let mut decoder = Evt3Decoder::new(1280, 720);
        let mut sink = CountingSink::default();
        decoder.decode(&bytes, &mut sink);
        decoder.finish();
        assert_eq!(decoder.stats().errors(), 0, "{:?}", decoder.stats());
        assert_eq!(sink.cd_on + sink.cd_off, counts.cd_events);
        assert_eq!(sink.last_t_us, Some(counts.last_t_us));
        assert_eq!(
            decoder.stats().erc_words + decoder.stats().other_words,
            3 * counts.monitoring_blocks
        );
    }
}
