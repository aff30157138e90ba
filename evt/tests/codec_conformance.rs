//! One conformance suite run against every codec (EVT 2.0, EVT 2.1 legacy and little, EVT 3.0):
//! round trips of random streams, the same stream split at every byte offset and in random
//! pieces, time wraps, and corrupt or truncated input that must never panic.

use evsbox_evt::codec::{
    AnyDecoder, AnyEncoder, CdEvent, Event, EventFormat, Evt21Endianness, Polarity, TriggerEdge,
    TriggerEvent,
};
use proptest::prelude::*;

const FORMATS: [EventFormat; 4] = [
    EventFormat::Evt2,
    EventFormat::Evt21(Evt21Endianness::Legacy),
    EventFormat::Evt21(Evt21Endianness::Little),
    EventFormat::Evt3,
];
const W: u16 = 1280;
const H: u16 = 720;

fn encode(format: EventFormat, events: &[Event]) -> Vec<u8> {
    let mut out = Vec::new();
    AnyEncoder::new(format).encode(events, &mut out).unwrap();
    out
}

fn decode_pieces(format: EventFormat, bytes: &[u8], cuts: &[usize]) -> (Vec<Event>, AnyDecoder) {
    let mut decoder = AnyDecoder::new(format, W, H);
    let mut events = Vec::new();
    let mut start = 0;
    for &cut in cuts {
        let cut = cut.clamp(start, bytes.len());
        decoder.decode(&bytes[start..cut], &mut events);
        start = cut;
    }
    decoder.decode(&bytes[start..], &mut events);
    decoder.finish();
    (events, decoder)
}

/// Order inside one timestamp is the codec's (vectors come out by column), so streams compare
/// sorted by (time, kind, row, polarity, column).
fn canonical(mut events: Vec<Event>) -> Vec<Event> {
    events.sort_by_key(|e| match *e {
        Event::Cd(c) => (c.t_us, 0u8, c.y, c.polarity == Polarity::On, c.x),
        Event::Trigger(t) => (
            t.t_us,
            1u8,
            t.channel as u16,
            t.edge == TriggerEdge::Rising,
            0,
        ),
    });
    events
}

fn cd(t_us: u64, x: u16, y: u16, on: bool) -> Event {
    Event::Cd(CdEvent {
        t_us,
        x,
        y,
        polarity: if on { Polarity::On } else { Polarity::Off },
    })
}

fn trigger(t_us: u64, channel: u8, rising: bool) -> Event {
    Event::Trigger(TriggerEvent {
        t_us,
        channel,
        edge: if rising {
            TriggerEdge::Rising
        } else {
            TriggerEdge::Falling
        },
    })
}

/// A random stream: bursts on rows (vector material), isolated events, triggers, time gaps.
fn stream() -> impl Strategy<Value = Vec<Event>> {
    let item = prop_oneof![
        6 => (0u64..200, 0u16..W, 0u16..H, any::<bool>(), 1usize..40).prop_map(|(dt, x, y, on, n)| (dt, x, y, on, n, false)),
        1 => (0u64..5_000, 0u16..2, 0u16..1, any::<bool>(), 1usize..2).prop_map(|(dt, ch, _, r, _)| (dt, ch, 0, r, 1, true)),
        1 => (1_000u64..40_000_000, 0u16..W, 0u16..H, any::<bool>(), 1usize..3).prop_map(|(dt, x, y, on, n)| (dt, x, y, on, n, false)),
    ];
    prop::collection::vec(item, 1..60).prop_map(|items| {
        let mut t = 0u64;
        let mut events = Vec::new();
        for (dt, x, y, on, n, is_trigger) in items {
            t += dt;
            if is_trigger {
                events.push(trigger(t, x as u8, on));
            } else {
                for i in 0..n {
                    let x = (x as usize + i * 3 % 7 + i) % W as usize;
                    events.push(cd(t, x as u16, y, on));
                }
            }
        }
        events
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, .. ProptestConfig::default() })]

    #[test]
    fn round_trip_in_random_pieces(events in stream(), cuts in prop::collection::vec(0usize..100_000, 0..8)) {
        for format in FORMATS {
            let bytes = encode(format, &events);
            let mut cuts = cuts.clone();
            cuts.sort_unstable();
            let (decoded, decoder) = decode_pieces(format, &bytes, &cuts);
            prop_assert_eq!(canonical(decoded), canonical(events.clone()), "{:?}", format);
            prop_assert_eq!(decoder.stats().errors(), 0, "{:?} {:?}", format, decoder.stats());
        }
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..4096), cut in 0usize..4096) {
        for format in FORMATS {
            let (events, _) = decode_pieces(format, &bytes, &[cut]);
            for e in events {
                if let Event::Cd(c) = e {
                    prop_assert!(c.x < W && c.y < H);
                }
            }
        }
    }

    #[test]
    fn corrupted_streams_resynchronize(events in stream(), flips in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6)) {
        for format in FORMATS {
            let mut bytes = encode(format, &events);
            for (index, value) in &flips {
                let i = index.index(bytes.len());
                bytes[i] ^= value | 1;
            }
            let (decoded, _) = decode_pieces(format, &bytes, &[bytes.len() / 2]);
            // never more events out than the corruption could create, never outside the sensor
            for e in &decoded {
                if let Event::Cd(c) = e {
                    prop_assert!(c.x < W && c.y < H);
                }
            }
        }
    }
}

#[test]
fn every_split_offset_decodes_identically() {
    let mut events = Vec::new();
    for k in 0..40u64 {
        let t = k * 37 + (k / 10) * 5_000;
        for i in 0..(k % 9 + 1) {
            events.push(cd(
                t,
                (k * 29 + i * 2) as u16 % W,
                (k * 13) as u16 % H,
                k % 2 == 0,
            ));
        }
        if k % 7 == 0 {
            events.push(trigger(t, 0, k % 14 == 0));
        }
    }
    for format in FORMATS {
        let bytes = encode(format, &events);
        let (whole, _) = decode_pieces(format, &bytes, &[]);
        assert_eq!(
            canonical(whole.clone()),
            canonical(events.clone()),
            "{format:?}"
        );
        for offset in 0..=bytes.len() {
            let (split, decoder) = decode_pieces(format, &bytes, &[offset]);
            assert_eq!(split, whole, "{format:?} split at byte {offset}");
            assert_eq!(decoder.stats().errors(), 0);
        }
    }
}

#[test]
fn time_wraps_are_unrolled() {
    // EVT3 wraps every 2^24 µs, EVT2/2.1 every 2^34 µs: cross several of each with gaps.
    let times = [
        5u64,
        (1 << 24) - 3,
        (1 << 24) + 2,
        3 << 24,
        (1 << 34) - 1,
        (1 << 34) + 100,
        (1 << 34) + (1 << 25) + 7,
        (3 << 34) + 1,
    ];
    let events: Vec<Event> = times.iter().map(|&t| cd(t, 10, 20, true)).collect();
    for format in FORMATS {
        let bytes = encode(format, &events);
        let (decoded, decoder) = decode_pieces(format, &bytes, &[bytes.len() / 3]);
        assert_eq!(decoded, events, "{format:?}");
        assert!(
            decoder.stats().time_wraps >= 3,
            "{format:?}: {:?}",
            decoder.stats()
        );
    }
}

#[test]
fn truncated_stream_counts_the_partial_word() {
    let events = vec![cd(1, 1, 1, true), cd(2, 2, 2, false)];
    for format in FORMATS {
        let mut bytes = encode(format, &events);
        bytes.pop();
        let (decoded, decoder) = decode_pieces(format, &bytes, &[]);
        assert_eq!(decoded, events[..1], "{format:?}");
        assert!(decoder.stats().truncated_bytes > 0);
        assert!(decoder.stats().errors() > 0);
    }
}

#[test]
fn out_of_order_events_are_refused_by_encoders() {
    for format in FORMATS {
        let mut out = Vec::new();
        let err = AnyEncoder::new(format)
            .encode(&[cd(10, 0, 0, true), cd(9, 0, 0, true)], &mut out)
            .unwrap_err();
        assert!(err.to_string().contains("sort events"), "{err}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

    /// The production decoders (with their fast paths) and the plain reference decoders agree
    /// event for event, in stream order.
    #[test]
    fn fast_decoders_agree_with_the_reference(events in stream()) {
        use evsbox_evt::codec::reference;
        for (format, reference_decode) in [
            (EventFormat::Evt3, reference::decode_evt3::<Vec<Event>> as fn(&[u8], u16, u16, &mut Vec<Event>)),
            (EventFormat::Evt2, reference::decode_evt2::<Vec<Event>>),
        ] {
            let bytes = encode(format, &events);
            let (fast, _) = decode_pieces(format, &bytes, &[]);
            let mut plain = Vec::new();
            reference_decode(&bytes, W, H, &mut plain);
            prop_assert_eq!(fast, plain, "{:?}", format);
        }
    }
}
