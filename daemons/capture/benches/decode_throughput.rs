//! Decode throughput on one core, in million events per second, for EVT 3.0 (a dense
//! vectorized scene, a sparse scene through the encoder, and a sparse stream in a real
//! IMX636's word order, `evsbox_evt::synthetic`) and EVT 2.0, each beside the straightforward reference
//! decoder (one word and one event at a time) in the same run. The sink packs every event into
//! a reused buffer of `PackedEvent`, as the capture daemon's chunker does, so that the figure
//! includes writing the events out, not only parsing.

use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput};
use evsbox_evt::codec::{
    reference, AnyDecoder, AnyEncoder, CdEvent, Event, EventFormat, EventSink, Polarity,
    TriggerEdge,
};
use evsbox_schemas::capture_to_preprocess::PackedEvent;

const W: u16 = 1280;
const H: u16 = 720;

/// Packs events into a reused buffer (cleared when full, like a chunk being published).
struct PackedSink {
    events: Vec<PackedEvent>,
    total: u64,
}

impl PackedSink {
    fn new() -> Self {
        Self {
            events: Vec::with_capacity(1 << 16),
            total: 0,
        }
    }
    #[inline]
    fn make_room(&mut self, n: usize) {
        if self.events.len() + n > self.events.capacity() {
            self.total += self.events.len() as u64;
            self.events.clear();
        }
    }
    fn count(&self) -> u64 {
        self.total + self.events.len() as u64
    }
}

impl EventSink for PackedSink {
    #[inline]
    fn cd(&mut self, t: u64, x: u16, y: u16, p: Polarity) {
        self.make_room(1);
        self.events.push(PackedEvent::cd(t as u32, x, y, p));
    }
    #[inline]
    fn cd_vector(&mut self, t: u64, x: u16, y: u16, mask: u32, p: Polarity) {
        self.make_room(32);
        PackedEvent::push_vector(&mut self.events, t as u32, x, y, mask, p);
    }
    fn trigger(&mut self, t: u64, c: u8, e: TriggerEdge) {
        self.make_room(1);
        self.events
            .push(PackedEvent::trigger(t as u32, c as u16, e));
    }
}

fn rng(state: &mut u64) -> u64 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}

/// Dense: every µs a few rows with 32-pixel blocks ~75 % full (vector triplets).
fn dense_scene() -> Vec<Event> {
    let mut s = 42u64;
    let mut events = Vec::new();
    for t in 0..2_000u64 {
        for _ in 0..4 {
            let y = (rng(&mut s) % H as u64) as u16;
            let polarity = if rng(&mut s) & 1 == 0 {
                Polarity::On
            } else {
                Polarity::Off
            };
            let block = (rng(&mut s) % (W as u64 / 32)) as u16 * 32;
            for i in 0..32u16 {
                if !rng(&mut s).is_multiple_of(4) {
                    events.push(Event::Cd(CdEvent {
                        t_us: t,
                        x: block + i,
                        y,
                        polarity,
                    }));
                }
            }
        }
    }
    events
}

/// Sparse: isolated events at random pixels, a new time low every event or so.
fn sparse_scene() -> Vec<Event> {
    let mut s = 7u64;
    let mut events = Vec::new();
    let mut t = 0u64;
    for _ in 0..300_000 {
        t += rng(&mut s) % 3;
        events.push(Event::Cd(CdEvent {
            t_us: t,
            x: (rng(&mut s) % W as u64) as u16,
            y: (rng(&mut s) % H as u64) as u16,
            polarity: if rng(&mut s) & 1 == 0 {
                Polarity::On
            } else {
                Polarity::Off
            },
        }));
    }
    events
}

fn encode(format: EventFormat, events: &[Event]) -> Vec<u8> {
    let mut out = Vec::new();
    AnyEncoder::new(format).encode(events, &mut out).unwrap();
    out
}

fn mev_per_s(events: u64, elapsed: Duration) -> f64 {
    events as f64 / elapsed.as_secs_f64() / 1e6
}

/// Median Mev/s over `runs` full decodes.
fn measure(runs: usize, mut decode: impl FnMut() -> u64) -> f64 {
    let mut rates: Vec<f64> = (0..runs)
        .map(|_| {
            let start = Instant::now();
            let n = decode();
            mev_per_s(n, start.elapsed())
        })
        .collect();
    rates.sort_by(|a, b| a.partial_cmp(b).unwrap());
    rates[runs / 2]
}

fn main() {
    let cases: Vec<(&str, EventFormat, Vec<u8>, usize)> = {
        let dense = dense_scene();
        let sparse = sparse_scene();
        vec![
            (
                "evt3_dense",
                EventFormat::Evt3,
                encode(EventFormat::Evt3, &dense),
                dense.len(),
            ),
            (
                "evt3_sparse",
                EventFormat::Evt3,
                encode(EventFormat::Evt3, &sparse),
                sparse.len(),
            ),
            {
                let mut bytes = Vec::new();
                let counts =
                    evsbox_evt::synthetic::imx636_sparse_evt3(W, H, 113_000.0, 3.0, 1, &mut bytes);
                (
                    "evt3_sparse_imx636",
                    EventFormat::Evt3,
                    bytes,
                    counts.cd_events as usize,
                )
            },
            (
                "evt2_dense",
                EventFormat::Evt2,
                encode(EventFormat::Evt2, &dense),
                dense.len(),
            ),
        ]
    };
    let mut criterion = Criterion::default()
        .sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();
    let mut rows = Vec::new();
    for (name, format, bytes, count) in &cases {
        let fast = || {
            let mut sink = PackedSink::new();
            let mut decoder = AnyDecoder::new(*format, W, H);
            decoder.decode(bytes, &mut sink);
            std::hint::black_box(&sink.events);
            sink.count()
        };
        let plain = || {
            let mut sink = PackedSink::new();
            match format {
                EventFormat::Evt3 => reference::decode_evt3(bytes, W, H, &mut sink),
                _ => reference::decode_evt2(bytes, W, H, &mut sink),
            }
            std::hint::black_box(&sink.events);
            sink.count()
        };
        assert_eq!(fast(), *count as u64, "{name}: decoder lost events");
        assert_eq!(plain(), *count as u64, "{name}: reference lost events");
        let mut group = criterion.benchmark_group("decode");
        group.throughput(Throughput::Elements(*count as u64));
        group.bench_function(format!("{name}/evsbox"), |b| b.iter(fast));
        group.bench_function(format!("{name}/reference"), |b| b.iter(plain));
        group.finish();
        let (a, r) = (measure(15, fast), measure(15, plain));
        rows.push((name, *count, bytes.len(), a, r));
    }
    println!("\n| stream | events | bytes/event | evsbox (Mev/s) | reference (Mev/s) | ratio |");
    println!("|---|---|---|---|---|---|");
    for (name, count, bytes, a, r) in rows {
        println!(
            "| {name} | {count} | {:.2} | {a:.0} | {r:.0} | {:.1}× |",
            bytes as f64 / count as f64,
            a / r
        );
    }
    criterion.final_summary();
}
