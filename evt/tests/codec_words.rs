//! Hand-assembled words from the format specification (`event-camera.md` §2–4), each with the
//! exact events and counters a decoder must produce.

use evsbox_evt::codec::evt3::{erc_count_words, others_words};
use evsbox_evt::codec::{evt2, AnyDecoder, CdEvent, Event, EventFormat, Evt21Endianness, Polarity};

fn evt3(words: &[u16]) -> (Vec<Event>, evsbox_evt::codec::DecodeStats) {
    let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
    let mut d = AnyDecoder::new(EventFormat::Evt3, 1280, 720);
    let mut events = Vec::new();
    d.decode(&bytes, &mut events);
    d.finish();
    (events, *d.stats())
}

fn cd(t_us: u64, x: u16, y: u16, on: bool) -> Event {
    Event::Cd(CdEvent {
        t_us,
        x,
        y,
        polarity: if on { Polarity::On } else { Polarity::Off },
    })
}

#[test]
fn evt3_drops_words_before_the_first_time_high() {
    let (events, stats) = evt3(&[0x0005, 0x2805, 0x8001, 0x6010, 0x0007, 0x2803]);
    // 0x8001: TH=1 → t = 4096; 0x6010: TL=16; y=7; x=3 ON
    assert_eq!(events, vec![cd(4096 + 16, 3, 7, true)]);
    assert_eq!(stats.words_before_first_time_high, 2);
    assert_eq!(stats.errors(), 0);
}

#[test]
fn evt3_vector_triplet_and_per_word_agree() {
    // base x=100 OFF, masks: bit0 of first VECT_12, bit 11 of the second, bit 7 of VECT_8
    let words = [0x8000, 0x6005, 0x0002, 0x3064, 0x4001, 0x4800, 0x5080];
    let (events, stats) = evt3(&words);
    assert_eq!(
        events,
        vec![
            cd(5, 100, 2, false),
            cd(5, 123, 2, false),
            cd(5, 131, 2, false)
        ]
    );
    assert_eq!(stats.errors(), 0);
    // fed one byte at a time (no fast path possible) the result is the same
    let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
    let mut d = AnyDecoder::new(EventFormat::Evt3, 1280, 720);
    let mut slow = Vec::new();
    for b in &bytes {
        d.decode(std::slice::from_ref(b), &mut slow);
    }
    assert_eq!(slow, events);
}

#[test]
fn evt3_counts_protocol_errors_and_keeps_going() {
    let (events, stats) = evt3(&[
        0x8002, // TH 2
        0x4001, // VECT_12 without base → invalid vector base
        0x0010, // y=16
        0x3000, // base 0
        0x5001, // VECT_8 without VECT_12s → partial vector
        0x8001, // TH backwards by 1 → non-monotonic
        0x07FF, // y = 2047 ≥ 720
        0x2001, // dropped, out of geometry
        0x0001, // y=1
        0x27FF, // x = 2047 ≥ 1280 → out of geometry
        0xB123, // unknown type
        0xF123, // CONTINUED_12 outside a group
        0x9999, // padding, not an error
        0x2002, // x=2 OFF at t = TH 1
    ]);
    assert_eq!(events, vec![cd(8192, 0, 16, false), cd(4096, 2, 1, false)]);
    assert_eq!(stats.invalid_vector_base, 1);
    assert_eq!(stats.partial_vectors, 1);
    assert_eq!(stats.non_monotonic_time_high, 1);
    assert_eq!(stats.out_of_geometry, 2);
    assert_eq!(stats.unknown_words, 2);
    assert_eq!(stats.padding_words, 1);
    assert_eq!(stats.errors(), 7);
}

#[test]
fn evt3_erc_counts_and_triggers() {
    let mut words = vec![0x8000, 0x6064];
    words.extend(erc_count_words(true, 123_456));
    words.extend(erc_count_words(false, 7));
    words.extend(others_words(0x0123, 1));
    words.push(0xA001); // rising edge, channel 0
    words.push(0xA300); // falling edge, channel 3
    let (events, stats) = evt3(&words);
    assert_eq!(stats.erc_words, 2);
    assert_eq!(stats.erc_in_count, 123_456);
    assert_eq!(stats.erc_out_count, 7);
    assert_eq!(stats.other_words, 1);
    assert_eq!(events.len(), 2);
    match (events[0], events[1]) {
        (Event::Trigger(a), Event::Trigger(b)) => {
            assert_eq!((a.t_us, a.channel, a.edge as u8), (100, 0, 1));
            assert_eq!((b.t_us, b.channel, b.edge as u8), (100, 3, 0));
        }
        other => panic!("{other:?}"),
    }
}

/// The pattern of a real EVK4 (IMX636) recording: every ~400 µs a monitoring block of the two
/// ERC counts and a bare OTHERS 0xE0FF, between sparse CD words. It decodes with no error.
#[test]
fn evt3_monitoring_blocks_of_a_real_imx636_decode_without_errors() {
    use evsbox_evt::codec::evt3::monitoring_block_words;
    let mut words = vec![0x8000, 0x6064];
    for k in 0..50u16 {
        words.extend([0x0010 + k, 0x2000 + k, 0x6100 + k]); // ADDR_Y, ADDR_X, TIME_LOW
        words.extend(monitoring_block_words(1000 + k as u32, 900));
    }
    // A bare OTHERS right before another group, and as the very last word.
    words.extend([0xE0FF, 0xE0FF]);
    words.extend(monitoring_block_words(5, 5));
    words.push(0xE0FF);
    let (events, stats) = evt3(&words);
    assert_eq!(stats.errors(), 0, "{stats:?}");
    assert_eq!(events.len(), 50);
    assert_eq!(stats.erc_words, 102);
    assert_eq!(stats.other_words, 54, "each 0x0FF is one monitoring word");
    assert_eq!(
        stats.erc_in_count,
        (0..50).map(|k| 1000 + k).sum::<u64>() + 5
    );
    // A group cut inside its payload is still an error.
    let (_, stats) = evt3(&[0x8000, 0xE014, 0xF001, 0x2001]);
    assert_eq!(stats.unknown_words, 1);
    assert_eq!(stats.errors(), 1);
}

#[test]
fn evt3_wrap_when_time_high_drops_by_2048_or_more() {
    let (events, stats) = evt3(&[0x8FFF, 0x0001, 0x2001, 0x8000, 0x2002]);
    assert_eq!(
        events,
        vec![cd(0xFFF << 12, 1, 1, false), cd(1 << 24, 2, 1, false)]
    );
    assert_eq!(stats.time_wraps, 1);
}

#[test]
fn evt2_words_from_the_spec() {
    let words: [u32; 5] = [
        0x8000_0001,                                 // TIME_HIGH: t bits 33..6 = 1 → 64 µs
        (0x1 << 28) | (5 << 22) | (640 << 11) | 360, // CD ON at 64+5
        (0xA << 28) | (6 << 22) | (2 << 8) | 1,      // trigger id 2 rising at 70
        evt2::erc_count_words(true, 99)[0],
        evt2::erc_count_words(true, 99)[1],
    ];
    let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
    let mut d = AnyDecoder::new(EventFormat::Evt2, 1280, 720);
    let mut events = Vec::new();
    d.decode(&bytes, &mut events);
    assert_eq!(events[0], cd(69, 640, 360, true));
    match events[1] {
        Event::Trigger(t) => assert_eq!((t.t_us, t.channel, t.edge as u8), (70, 2, 1)),
        e => panic!("{e:?}"),
    }
    assert_eq!(d.stats().erc_in_count, 99);
}

#[test]
fn evt21_legacy_byte_order_of_the_docs_example() {
    // The docs: logical 0x0102030405060708 goes out as 0x0403020108070605 on IMX636, i.e. the
    // upper half's little-endian bytes first. A CD ON word: upper = type 1, ts 3, x 64, y 9;
    // mask 0b101 → pixels 64 and 66.
    let upper: u32 = (0x1 << 28) | (3 << 22) | (64 << 11) | 9;
    let mask: u32 = 0b101;
    let th: u32 = 0x8000_0000;
    let legacy: Vec<u8> = [th, 0, upper, mask]
        .iter()
        .flat_map(|w| w.to_le_bytes())
        .collect();
    let little: Vec<u8> = [0, th, mask, upper]
        .iter()
        .flat_map(|w| w.to_le_bytes())
        .collect();
    for (endianness, bytes) in [
        (Evt21Endianness::Legacy, legacy),
        (Evt21Endianness::Little, little),
    ] {
        let mut d = AnyDecoder::new(EventFormat::Evt21(endianness), 1280, 720);
        let mut events = Vec::new();
        d.decode(&bytes, &mut events);
        assert_eq!(
            events,
            vec![cd(3, 64, 9, true), cd(3, 66, 9, true)],
            "{endianness:?}"
        );
    }
    let logical: u64 = 0x0102030405060708;
    let upper_first: Vec<u8> = [(logical >> 32) as u32, logical as u32]
        .iter()
        .flat_map(|w| w.to_le_bytes())
        .collect();
    assert_eq!(
        u64::from_le_bytes(upper_first.try_into().unwrap()),
        0x0506070801020304u64
    );
}
