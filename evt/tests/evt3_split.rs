//! EVT 3.0 decoded in two parts side by side (`split_point`, `continuation`, `join`) must
//! give what one decoder gives over the whole stream: the same events in the same order, the
//! same counters, and the same state for whatever follows. Checked on word soups that hold
//! every word type, errors, OTHERS groups cut anywhere and time wraps, and on a stream shaped
//! like a real IMX636's.

use evsbox_evt::codec::evt3::{monitoring_block_words, Evt3Decoder};
use evsbox_evt::codec::{CountingSink, Event, JoinSink};
use evsbox_evt::synthetic::imx636_sparse_evt3;
use proptest::prelude::*;

const W: u16 = 1280;
const H: u16 = 720;

fn bytes_of(words: &[u16]) -> Vec<u8> {
    words.iter().flat_map(|w| w.to_le_bytes()).collect()
}

fn whole(bytes: &[u8], tail: &[u8]) -> (Vec<Event>, Evt3Decoder) {
    let mut decoder = Evt3Decoder::new(W, H);
    let mut events = Vec::new();
    decoder.decode(bytes, &mut events);
    decoder.decode(tail, &mut events);
    decoder.finish();
    (events, decoder)
}

fn shifted(events: Vec<Event>, offset: u64) -> impl Iterator<Item = Event> {
    events.into_iter().map(move |e| match e {
        Event::Cd(mut c) => {
            c.t_us += offset;
            Event::Cd(c)
        }
        Event::Trigger(mut t) => {
            t.t_us += offset;
            Event::Trigger(t)
        }
    })
}

/// Decodes `bytes` as two parts split at `split` (the continuation started there), joins,
/// resumes where the continuation halted, then decodes `tail` with the joined decoder.
/// Returns the events and whether the continuation halted.
fn in_two(bytes: &[u8], split: usize, tail: &[u8]) -> (Vec<Event>, Evt3Decoder, bool) {
    let mut first = Evt3Decoder::new(W, H);
    let mut later = first
        .continuation(bytes, split)
        .expect("a TIME_HIGH at the split");
    let mut events = Vec::new();
    first.decode(&bytes[..split], &mut events);
    let mut later_events = Vec::new();
    later.decode(&bytes[split..], &mut later_events);
    let join = first.join(later);
    events.extend(shifted(later_events, join.time_offset_us));
    if let Some(resume) = join.resume_at {
        first.decode(&bytes[split + resume..], &mut events);
    }
    first.decode(tail, &mut events);
    first.finish();
    (events, first, join.resume_at.is_some())
}

/// A word of any type, weighted towards the frequent ones, with values that are sometimes
/// outside the sensor.
fn word() -> impl Strategy<Value = u16> {
    prop_oneof![
        6 => (0u16..0x300).prop_map(|y| y),            // ADDR_Y, some rows beyond 720
        8 => (0u16..0x1000).prop_map(|v| 0x2000 | v),  // ADDR_X, both polarities, some beyond 1280
        6 => (0u16..0x1000).prop_map(|v| 0x6000 | v),  // TIME_LOW
        2 => (0u16..0x1000).prop_map(|v| 0x8000 | v),  // TIME_HIGH: forwards, backwards, wraps
        1 => (0u16..0x1000).prop_map(|v| 0x3000 | v),  // VECT_BASE_X
        2 => (0u16..0x1000).prop_map(|v| 0x4000 | v),  // VECT_12
        1 => (0u16..0x1000).prop_map(|v| 0x5000 | v),  // VECT_8
        1 => prop_oneof![Just(0xE014u16), Just(0xE016), Just(0xE0FF)], // OTHERS
        1 => (0u16..0x1000).prop_map(|v| 0xF000 | v),  // CONTINUED_12
        1 => (0u16..0x10).prop_map(|v| 0x7000 | v),    // CONTINUED_4
        1 => (0u16..0x1000).prop_map(|v| 0xA000 | v),  // EXT_TRIGGER
        1 => (0u16..0x1000).prop_map(|v| 0x1000 | v),  // ADDR_Y non-CD
        1 => any::<u16>(),
    ]
}

/// A piece of a soup: one word, or a monitoring block as an IMX636 sends it, whole or cut
/// short.
fn piece() -> impl Strategy<Value = Vec<u16>> {
    prop_oneof![
        12 => word().prop_map(|w| vec![w]),
        1 => (0u32..1 << 22, 0u32..1 << 22, 1usize..=9).prop_map(|(a, b, len)| {
            monitoring_block_words(a, b)[..len].to_vec()
        }),
    ]
}

fn soup(len: std::ops::Range<usize>) -> impl Strategy<Value = Vec<u16>> {
    prop::collection::vec(piece(), len).prop_map(|p| p.concat())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, .. ProptestConfig::default() })]

    /// The fast paths (four sparse words at once, vector triplets, whole monitoring blocks)
    /// give what the stream gives one word per call, where none of them can fire.
    #[test]
    fn fast_paths_agree_with_one_word_at_a_time(words in soup(1..400)) {
        let bytes = bytes_of(&words);
        let (expected, one) = whole(&bytes, &[]);
        let mut decoder = Evt3Decoder::new(W, H);
        let mut events = Vec::new();
        for word in bytes.chunks(2) {
            decoder.decode(word, &mut events);
        }
        decoder.finish();
        prop_assert_eq!(events, expected);
        prop_assert_eq!(decoder.stats(), one.stats());
    }

    /// At any TIME_HIGH of a soup, halting or not, two parts give what one decoder gives.
    #[test]
    fn two_parts_decode_as_one_at_any_time_high(
        words in soup(1..600),
        tail in prop::collection::vec(word(), 0..60),
        pick in any::<prop::sample::Index>(),
    ) {
        let bytes = bytes_of(&words);
        let tail = bytes_of(&tail);
        let highs: Vec<usize> = (0..words.len()).filter(|&i| words[i] >> 12 == 0x8).collect();
        prop_assume!(!highs.is_empty());
        let split = 2 * highs[pick.index(highs.len())];
        let (expected, one) = whole(&bytes, &tail);
        let (events, two, _) = in_two(&bytes, split, &tail);
        prop_assert_eq!(events, expected);
        prop_assert_eq!(two.stats(), one.stats());
        prop_assert_eq!(two.time_us(), one.time_us());
    }

    /// The same at the split point the decoder chooses, with counting sinks joined.
    #[test]
    fn counting_sinks_join_at_the_chosen_split(
        words in soup(1..600),
        near in 0usize..1200,
    ) {
        let bytes = bytes_of(&words);
        if let Some(split) = Evt3Decoder::split_point(&bytes, near) {
            prop_assert!(split >= near.min(bytes.len()) / 2 * 2);
            let mut one = Evt3Decoder::new(W, H);
            let mut expected = CountingSink::default();
            one.decode(&bytes, &mut expected);
            let mut first = Evt3Decoder::new(W, H);
            let mut later = first.continuation(&bytes, split).unwrap();
            let mut counts = CountingSink::default();
            first.decode(&bytes[..split], &mut counts);
            let mut later_counts = CountingSink::default();
            later.decode(&bytes[split..], &mut later_counts);
            let join = first.join(later);
            counts.append_later(later_counts, join.time_offset_us);
            if let Some(resume) = join.resume_at {
                first.decode(&bytes[split + resume..], &mut counts);
            }
            prop_assert_eq!(counts, expected);
            prop_assert_eq!(first.stats(), one.stats());
        }
    }
}

#[test]
fn a_real_shaped_stream_splits_without_halting_across_a_time_wrap() {
    // 20 s: one wrap of the 24-bit time (16.8 s) falls in the second half.
    let mut bytes = Vec::new();
    let counts = imx636_sparse_evt3(W, H, 20_000.0, 20.0, 3, &mut bytes);
    let split = Evt3Decoder::split_point(&bytes, bytes.len() / 2).expect("a split point");
    assert!(split - bytes.len() / 2 < 4096, "{split}");
    let (expected, one) = whole(&bytes, &[]);
    let (events, two, halted) = in_two(&bytes, split, &[]);
    assert!(!halted);
    assert_eq!(events.len(), expected.len());
    assert_eq!(events, expected);
    assert_eq!(two.stats(), one.stats());
    assert_eq!(one.stats().time_wraps, 1);
    assert_eq!(one.stats().errors(), 0);
    assert_eq!(expected.last().map(Event::t_us), Some(counts.last_t_us));
}

#[test]
fn a_continuation_halts_at_a_vector_before_any_base_and_the_join_resumes_there() {
    // TIME_HIGH 0, row 5, base 100 (on); split at the second TIME_HIGH; then a VECT_12 that
    // needs the base from before the split.
    let words = [
        0x8000,
        0x6001,
        0x0005,
        0x3800 | 100,
        0x8001,
        0x6002,
        0x4000 | 0b101,
        0x2000 | 7,
    ];
    let bytes = bytes_of(&words);
    let (expected, one) = whole(&bytes, &[]);
    let (events, two, halted) = in_two(&bytes, 8, &[]);
    assert!(halted);
    assert_eq!(events, expected);
    assert_eq!(events.len(), 3); // columns 100 and 102 of the vector, then column 7
    assert_eq!(two.stats(), one.stats());
}

#[test]
fn a_split_is_only_offered_where_a_row_comes_before_any_event() {
    // TIME_HIGH then an event on the row from before: not a split point; the next TIME_HIGH,
    // followed by a row, is.
    let words = [
        0x8000, 0x0005, 0x2001, 0x8001, 0x6003, 0x2002, 0x8002, 0x6004, 0x0006, 0x2003,
    ];
    let bytes = bytes_of(&words);
    assert_eq!(Evt3Decoder::split_point(&bytes, 2), Some(12));
    assert_eq!(Evt3Decoder::split_point(&bytes, 14), None);
}
