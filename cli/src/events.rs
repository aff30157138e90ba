//! `evsbox events …`: stats, CSV export, format conversion and event-image rendering of RAW
//! (EVT 2.0/2.1/3.0) and DAT files.
//!
//! Owns: these file tools. Never: loads a file whole (everything streams in 1 MiB pieces,
//! or, for `stats` of EVT 3.0, reads a mapping in rounds of 64 MiB).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use evsbox_evt::codec::evt3::{Evt3Continuation, Evt3Decoder};
use evsbox_evt::codec::{
    AnyEncoder, CountingSink, DecodeStats, EncodeError, Event, EventFormat, EventSink, JoinSink,
    Polarity, TriggerEdge,
};
use evsbox_evt::event_file::{EventFile, EventFileError, FileKind};
use evsbox_evt::raw_file::{RawFileError, RawHeader, RawWriter};
use serde::Serialize;

use crate::progress::Progress;

/// Why an events command failed.
#[derive(Debug, thiserror::Error)]
pub enum EventsError {
    /// Reading the input.
    #[error(transparent)]
    Input(#[from] EventFileError),
    /// Writing a RAW output.
    #[error(transparent)]
    Output(#[from] RawFileError),
    /// Writing CSV or PNG.
    #[error("{path}: {message}")]
    Write {
        /// file
        path: PathBuf,
        /// what failed
        message: String,
    },
    /// Re-encoding.
    #[error(transparent)]
    Encode(#[from] EncodeError),
    /// Bad arguments.
    #[error("{0}")]
    Usage(String),
}

fn write_error(path: &Path, e: impl std::fmt::Display) -> EventsError {
    EventsError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// `evsbox events stats` result; the JSON keys are part of the CLI contract.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct EventStats {
    /// `evt2`, `evt21`, `evt3` or `dat`.
    pub format: String,
    /// Sensor width.
    pub width: u16,
    /// Sensor height.
    pub height: u16,
    /// CD events.
    pub cd_events: u64,
    /// CD events, polarity on.
    pub cd_on: u64,
    /// CD events, polarity off.
    pub cd_off: u64,
    /// Rising trigger edges.
    pub ext_triggers_rising: u64,
    /// Falling trigger edges.
    pub ext_triggers_falling: u64,
    /// First event time (any kind), µs.
    pub first_t_us: Option<u64>,
    /// Last event time, µs.
    pub last_t_us: Option<u64>,
    /// Protocol errors found.
    pub decode_errors: u64,
    /// Monitoring words: ERC counts and other OTHERS words (EVT 2.x/3.0), not errors.
    pub monitoring_words: u64,
    /// Sum of the ERC input counts (events the sensor produced before its rate control).
    pub erc_in_count: u64,
    /// Sum of the ERC output counts (events it let through).
    pub erc_out_count: u64,
}

/// Counts the events of `path`. An EVT 3.0 file is mapped and decoded in as many parts side by
/// side as there are cores ([`count_evt3_in_parts`]); every other format streams.
pub fn stats(path: &Path) -> Result<EventStats, EventsError> {
    let mut file = EventFile::open(path)?;
    let mut progress = Progress::new("stats");
    let (counts, decoded) = if file.kind == FileKind::Raw(EventFormat::Evt3) {
        let parts = std::thread::available_parallelism().map_or(1, |n| n.get().min(MAX_PARTS));
        let geometry = (file.width, file.height);
        count_evt3_in_parts(
            path,
            file.payload_len,
            geometry,
            parts,
            ROUND_BYTES,
            |d, t| progress.update(d, t),
        )?
    } else {
        let mut counts = CountingSink::default();
        file.read_all(&mut counts, |d, t| progress.update(d, t))?;
        (counts, file.stats())
    };
    progress.finish();
    Ok(EventStats {
        format: file.kind.name().to_string(),
        width: file.width,
        height: file.height,
        cd_events: counts.cd_on + counts.cd_off,
        cd_on: counts.cd_on,
        cd_off: counts.cd_off,
        ext_triggers_rising: counts.rising,
        ext_triggers_falling: counts.falling,
        first_t_us: counts.first_t_us,
        last_t_us: counts.last_t_us,
        decode_errors: decoded.errors(),
        monitoring_words: decoded.erc_words + decoded.other_words,
        erc_in_count: decoded.erc_in_count,
        erc_out_count: decoded.erc_out_count,
    })
}

/// Most parts an EVT 3.0 file is decoded in at once.
const MAX_PARTS: usize = 8;
/// Bytes of one round of [`count_evt3_in_parts`] in `events stats`: progress moves once a
/// round, and each part of a round is long enough that starting its thread costs nothing.
pub const ROUND_BYTES: usize = 64 << 20;
/// Parts shorter than this are not worth a thread.
const MIN_PART_BYTES: usize = 1 << 20;

/// Counts the events of the EVT 3.0 payload (the last `payload_len` bytes of `path`, a
/// `width`×`height` sensor) in rounds of `round_bytes` (rounded down to an even count, so
/// that every round starts on a word), each cut into `parts` at TIME_HIGH words
/// ([`Evt3Decoder::split_point`]) and decoded side by side, then joined: the counts and
/// counters are those of one decoder reading it all (tests/evt3_split.rs in the evt crate).
pub fn count_evt3_in_parts(
    path: &Path,
    payload_len: u64,
    (width, height): (u16, u16),
    parts: usize,
    round_bytes: usize,
    mut progress: impl FnMut(u64, u64),
) -> Result<(CountingSink, DecodeStats), EventsError> {
    let read_error = |e: std::io::Error| {
        EventsError::Input(EventFileError::Raw(RawFileError::Io {
            path: path.to_path_buf(),
            source: e,
        }))
    };
    let file = File::open(path).map_err(read_error)?;
    // SAFETY: the mapping is only read. A file truncated while mapped would fault; RAW files
    // are written under a temporary name and renamed whole (RawWriter), so a finished
    // recording does not change under a reader.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(read_error)?;
    let _ = map.advise(memmap2::Advice::Sequential);
    let start = (map.len() as u64).saturating_sub(payload_len) as usize;
    let payload = &map[start..];
    let mut decoder = Evt3Decoder::new(width, height);
    let mut counts = CountingSink::default();
    let round_bytes = (round_bytes & !1).max(2);
    for (round_index, round) in payload.chunks(round_bytes).enumerate() {
        decode_round(&mut decoder, round, parts, &mut counts);
        let done = (round_index * round_bytes + round.len()) as u64;
        progress(done, payload.len() as u64);
    }
    decoder.finish();
    Ok((counts, *decoder.stats()))
}

/// One round: `parts` continuations started at split points, each decoding up to the next,
/// joined in order; where one halted, the joined decoder decodes the rest of its part.
fn decode_round(decoder: &mut Evt3Decoder, round: &[u8], parts: usize, counts: &mut CountingSink) {
    struct Part {
        start: usize,
        end: usize,
        continuation: Evt3Continuation,
        counts: CountingSink,
    }
    let mut later: Vec<Part> = Vec::new();
    for k in 1..parts.max(1) {
        let previous = later.last().map_or(0, |p| p.start);
        let near = (round.len() * k / parts).max(previous + MIN_PART_BYTES);
        let Some(cut) = Evt3Decoder::split_point(round, near) else {
            continue;
        };
        if round.len() - cut < MIN_PART_BYTES {
            break;
        }
        if let Some(continuation) = decoder.continuation(round, cut) {
            if let Some(last) = later.last_mut() {
                last.end = cut;
            }
            later.push(Part {
                start: cut,
                end: round.len(),
                continuation,
                counts: CountingSink::default(),
            });
        }
    }
    let first_end = later.first().map_or(round.len(), |p| p.start);
    std::thread::scope(|scope| {
        for part in later.iter_mut() {
            let bytes = &round[part.start..part.end];
            scope.spawn(move || part.continuation.decode(bytes, &mut part.counts));
        }
        decoder.decode(&round[..first_end], counts);
    });
    for part in later {
        let join = decoder.join(part.continuation);
        counts.append_later(part.counts, join.time_offset_us);
        if let Some(resume) = join.resume_at {
            decoder.decode(&round[part.start + resume..part.end], counts);
        }
    }
}

/// Human summary of [`EventStats`].
pub fn render_stats(s: &EventStats) -> String {
    let span = match (s.first_t_us, s.last_t_us) {
        (Some(a), Some(b)) => format!("{a} µs … {b} µs ({:.3} s)", (b - a) as f64 / 1e6),
        _ => "no events".into(),
    };
    format!(
        "format {} {}x{}\nCD events {} (on {}, off {})\ntrigger edges: rising {}, falling {}\ntime {}\nmonitoring words {} (ERC in {}, out {})\ndecode errors {}\n",
        s.format, s.width, s.height, s.cd_events, s.cd_on, s.cd_off, s.ext_triggers_rising,
        s.ext_triggers_falling, span, s.monitoring_words, s.erc_in_count, s.erc_out_count,
        s.decode_errors
    )
}

struct CsvSink {
    cd: BufWriter<File>,
    triggers: BufWriter<File>,
    error: Option<std::io::Error>,
}

impl EventSink for CsvSink {
    fn cd(&mut self, t_us: u64, x: u16, y: u16, polarity: Polarity) {
        if self.error.is_none() {
            if let Err(e) = writeln!(
                self.cd,
                "{t_us},{x},{y},{}",
                (polarity == Polarity::On) as u8
            ) {
                self.error = Some(e);
            }
        }
    }

    fn trigger(&mut self, t_us: u64, channel: u8, edge: TriggerEdge) {
        if self.error.is_none() {
            if let Err(e) = writeln!(
                self.triggers,
                "{t_us},{channel},{}",
                (edge == TriggerEdge::Rising) as u8
            ) {
                self.error = Some(e);
            }
        }
    }
}

/// Writes CD events to `cd_csv` (`t,x,y,p`) and trigger edges to `trigger_csv` (`t,id,edge`),
/// one row per event in stream order, times as decoded. Returns the stats of the pass.
pub fn export(path: &Path, cd_csv: &Path, trigger_csv: &Path) -> Result<u64, EventsError> {
    let mut file = EventFile::open(path)?;
    let create = |p: &Path| -> Result<BufWriter<File>, EventsError> {
        let mut w =
            BufWriter::with_capacity(1 << 20, File::create(p).map_err(|e| write_error(p, e))?);
        let header: &[u8] = if p == cd_csv {
            b"t,x,y,p\n"
        } else {
            b"t,id,edge\n"
        };
        w.write_all(header).map_err(|e| write_error(p, e))?;
        Ok(w)
    };
    let mut sink = CsvSink {
        cd: create(cd_csv)?,
        triggers: create(trigger_csv)?,
        error: None,
    };
    let mut progress = Progress::new("export");
    file.read_all(&mut sink, |d, t| progress.update(d, t))?;
    progress.finish();
    if let Some(e) = sink.error {
        return Err(write_error(cd_csv, e));
    }
    sink.cd.flush().map_err(|e| write_error(cd_csv, e))?;
    sink.triggers
        .flush()
        .map_err(|e| write_error(trigger_csv, e))?;
    Ok(file.decode_errors())
}

/// Re-encodes `input` into `output` in `format`, keeping the header's other keys. Returns the
/// input's decode errors (events inside corrupt words are lost, the rest converted).
pub fn convert(input: &Path, output: &Path, format: EventFormat) -> Result<u64, EventsError> {
    let mut file = EventFile::open(input)?;
    let mut header = file
        .raw_header
        .clone()
        .unwrap_or_else(|| RawHeader::new(format, file.width, file.height));
    header.format = format;
    header.sync_format_keys();
    header.set("evsbox_version", evsbox_evt::raw_file::RECORDING_VERSION);
    let mut writer = RawWriter::create(output, &header)?;
    let mut encoder = match format {
        EventFormat::Evt3 => {
            AnyEncoder::Evt3(evsbox_evt::codec::evt3::Evt3Encoder::new(file.width))
        }
        f => AnyEncoder::new(f),
    };
    let mut events: Vec<Event> = Vec::new();
    let mut bytes = Vec::new();
    let mut progress = Progress::new("convert");
    loop {
        events.clear();
        let more = file.step(&mut events)?;
        bytes.clear();
        encoder.encode(&events, &mut bytes)?;
        writer.write_payload(&bytes)?;
        progress.update(file.done_bytes(), file.payload_len);
        if !more {
            break;
        }
    }
    progress.finish();
    writer.finish()?;
    Ok(file.decode_errors())
}

struct ImageSink {
    from: u64,
    to: u64,
    width: usize,
    counts: Vec<i32>,
    events: u64,
    latest_t: u64,
}

impl EventSink for ImageSink {
    fn cd(&mut self, t_us: u64, x: u16, y: u16, polarity: Polarity) {
        self.latest_t = t_us;
        if t_us >= self.from && t_us < self.to {
            let i = y as usize * self.width + x as usize;
            self.counts[i] += if polarity == Polarity::On { 1 } else { -1 };
            self.events += 1;
        }
    }

    fn trigger(&mut self, t_us: u64, _: u8, _: TriggerEdge) {
        self.latest_t = t_us;
    }
}

/// Renders the events of [`at_us`, `at_us + window_us`) as a PNG: white background, blue where
/// ON events dominate, red where OFF events do. Returns how many events went in.
pub fn render(
    path: &Path,
    at_us: u64,
    window_us: u64,
    png_path: &Path,
) -> Result<u64, EventsError> {
    if window_us == 0 {
        return Err(EventsError::Usage("--window-us must be at least 1".into()));
    }
    let mut file = EventFile::open(path)?;
    let (w, h) = (file.width as usize, file.height as usize);
    let mut sink = ImageSink {
        from: at_us,
        to: at_us.saturating_add(window_us),
        width: w,
        counts: vec![0; w * h],
        events: 0,
        latest_t: 0,
    };
    // Files are time-ordered: stop once a piece ends past the window.
    while file.step(&mut sink)? && sink.latest_t < sink.to {}
    let mut rgb = vec![255u8; w * h * 3];
    for (i, &c) in sink.counts.iter().enumerate() {
        let px = &mut rgb[i * 3..i * 3 + 3];
        match c.signum() {
            1 => px.copy_from_slice(&[40, 90, 220]),
            -1 => px.copy_from_slice(&[220, 50, 40]),
            _ => {}
        }
    }
    let out = File::create(png_path).map_err(|e| write_error(png_path, e))?;
    let mut encoder = png::Encoder::new(BufWriter::new(out), w as u32, h as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder
        .write_header()
        .map_err(|e| write_error(png_path, e))?;
    writer
        .write_image_data(&rgb)
        .map_err(|e| write_error(png_path, e))?;
    writer.finish().map_err(|e| write_error(png_path, e))?;
    Ok(sink.events)
}
