//! `evsbox record --out DIR [--duration S]`: records what the capture daemon publishes — the
//! event stream (re-encoded as EVT 3.0 RAW, trigger edges included), the RGB frames (PNG) and
//! their index with each frame's event-clock time — into the dataset layout of a session
//! (`events.raw`, `rgb/frames.csv`, `rgb/*.png`, docs/dataset.md), so that `evsbox replay DIR`
//! or a dataset's session can feed it back through capture.
//!
//! Nothing is lost silently: chunks or frames missed on the way (the subscriber's buffer
//! overflowed) are counted from the publishers' sequence numbers and reported, as are frames
//! the PNG writers could not keep up with. The recording is written into `DIR.partial` and
//! renamed to `DIR` when complete, with a versioned manifest (`recording.json`).
//!
//! Owns: the recording layout and its writer. Never: talks to the cameras (capture does).

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use evsbox_dataset::frames::{write_png, Channels, FrameRow, INDEX_FILE, INDEX_HEADER};
use evsbox_evt::codec::evt3::Evt3Encoder;
use evsbox_evt::codec::{AnyEncoder, CdEvent, Event, EventFormat, TriggerEvent};
use evsbox_evt::raw_file::{RawHeader, RawWriter};
use evsbox_schemas::capture_to_preprocess::{
    EventChunkHeader, EventKind, PackedEvent, PairingState, PixelFormat, RgbFrameHeader,
};

pub use evsbox_dataset::layout::{
    RecordingManifest, RECORDING_FORMAT, RECORDING_MANIFEST as MANIFEST_FILE, RECORDING_VERSION,
};
/// Frames waiting for the PNG writers before new ones are dropped (and counted).
const FRAME_QUEUE: usize = 64;
/// PNG writer threads.
const PNG_WRITERS: usize = 2;

/// Why a recording could not be made or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The output exists.
    #[error("{0} exists: choose another --out or remove it")]
    Exists(PathBuf),
    /// File-system error.
    #[error("{path}: {source}")]
    Io {
        /// Path.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Writing the event file failed.
    #[error("events: {0}")]
    Raw(#[from] evsbox_evt::raw_file::RawFileError),
    /// Encoding events failed.
    #[error("events: {0}")]
    Encode(#[from] evsbox_evt::codec::EncodeError),
    /// Not a recording, or a newer one.
    #[error(transparent)]
    Manifest(#[from] evsbox_dataset::layout::LayoutError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecordError + '_ {
    move |source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    }
}

struct FrameJob {
    file: PathBuf,
    width: u32,
    height: u32,
    color: Channels,
    pixels: Vec<u8>,
}

/// A recording being written.
pub struct Recorder {
    out: PathBuf,
    partial: PathBuf,
    raw: Option<(RawWriter, AnyEncoder)>,
    events: Vec<Event>,
    bytes: Vec<u8>,
    index: String,
    frames: Option<mpsc::SyncSender<FrameJob>>,
    writers: Vec<std::thread::JoinHandle<u64>>,
    started: Instant,
    /// Counters so far.
    pub manifest: RecordingManifest,
}

impl Recorder {
    /// Starts a recording that will become `out`; refuses an existing `out`.
    pub fn create(out: &Path) -> Result<Self, RecordError> {
        if out.exists() {
            return Err(RecordError::Exists(out.to_path_buf()));
        }
        let mut partial = out.as_os_str().to_owned();
        partial.push(".partial");
        let partial = PathBuf::from(partial);
        if partial.exists() {
            std::fs::remove_dir_all(&partial).map_err(io(&partial))?;
        }
        std::fs::create_dir_all(partial.join(evsbox_dataset::RGB_DIR)).map_err(io(&partial))?;
        let (sender, receiver) = mpsc::sync_channel::<FrameJob>(FRAME_QUEUE);
        let receiver = std::sync::Arc::new(std::sync::Mutex::new(receiver));
        let writers = (0..PNG_WRITERS)
            .map(|_| {
                let receiver = receiver.clone();
                std::thread::spawn(move || {
                    let mut failed = 0u64;
                    loop {
                        let job = match receiver.lock() {
                            Ok(r) => r.recv(),
                            Err(_) => break,
                        };
                        let Ok(job) = job else { break };
                        if let Err(e) =
                            write_png(&job.file, job.width, job.height, job.color, &job.pixels)
                        {
                            tracing::error!(error = %e, "RGB frame not written");
                            failed += 1;
                        }
                    }
                    failed
                })
            })
            .collect();
        Ok(Self {
            out: out.to_path_buf(),
            partial,
            raw: None,
            events: Vec::new(),
            bytes: Vec::new(),
            index: format!("{INDEX_HEADER}\n"),
            frames: Some(sender),
            writers,
            started: Instant::now(),
            manifest: RecordingManifest {
                format: RECORDING_FORMAT.into(),
                version: RECORDING_VERSION,
                events: evsbox_dataset::EVENTS_FILE.into(),
                ..RecordingManifest::default()
            },
        })
    }

    /// Appends one event chunk.
    pub fn on_chunk(
        &mut self,
        header: &EventChunkHeader,
        events: &[PackedEvent],
    ) -> Result<(), RecordError> {
        if self.raw.is_none() {
            let path = self.partial.join(evsbox_dataset::EVENTS_FILE);
            let mut raw_header = RawHeader::new(EventFormat::Evt3, header.width, header.height);
            raw_header.set("evsbox_recorded_by", "evsbox record");
            let writer = RawWriter::create(&path, &raw_header)?;
            self.raw = Some((writer, AnyEncoder::Evt3(Evt3Encoder::new(header.width))));
            self.manifest.width = header.width;
            self.manifest.height = header.height;
            self.manifest.first_t_us = header.first_t_us;
        }
        self.events.clear();
        for e in events {
            let t_us = header.base_t_us + e.dt_us as u64;
            self.events.push(match e.kind() {
                EventKind::Cd => Event::Cd(CdEvent {
                    t_us,
                    x: e.x(),
                    y: e.y(),
                    polarity: e.polarity(),
                }),
                EventKind::ExtTrigger => Event::Trigger(TriggerEvent {
                    t_us,
                    channel: e.x() as u8,
                    edge: e.edge(),
                }),
            });
        }
        if let Some((writer, encoder)) = &mut self.raw {
            self.bytes.clear();
            encoder.encode(&self.events, &mut self.bytes)?;
            writer.write_payload(&self.bytes)?;
        }
        self.manifest.chunks += 1;
        self.manifest.cd_events += header.cd_count as u64;
        self.manifest.triggers += header.trigger_count as u64;
        self.manifest.decode_errors = header.decode_errors_total;
        if !events.is_empty() {
            self.manifest.last_t_us = self.manifest.last_t_us.max(header.last_t_us);
        }
        Ok(())
    }

    /// Appends one RGB frame (queued for a PNG writer; counted as dropped when they lag).
    pub fn on_frame(&mut self, header: &RgbFrameHeader, pixels: &[u8]) {
        let format = PixelFormat::from_u32(header.pixel_format);
        let (color, channels) = match format {
            Some(PixelFormat::Rgb8) | Some(PixelFormat::Bgr8) => (Channels::Rgb, 3),
            Some(PixelFormat::Mono8) => (Channels::Gray, 1),
            _ => {
                self.manifest.unsupported_frames += 1;
                return;
            }
        };
        let (w, h) = (header.width as usize, header.height as usize);
        let stride = header.stride as usize;
        let row = w * channels;
        if stride < row || pixels.len() < stride * h.saturating_sub(1) + row {
            self.manifest.dropped_frames += 1;
            return;
        }
        let mut tight = Vec::with_capacity(row * h);
        for y in 0..h {
            tight.extend_from_slice(&pixels[y * stride..y * stride + row]);
        }
        if format == Some(PixelFormat::Bgr8) {
            for px in tight.chunks_exact_mut(3) {
                px.swap(0, 2);
            }
        }
        let name = format!("{:06}.png", header.frame_id);
        let job = FrameJob {
            file: self.partial.join(evsbox_dataset::RGB_DIR).join(&name),
            width: header.width,
            height: header.height,
            color,
            pixels: tight,
        };
        let Some(frames) = &self.frames else { return };
        match frames.try_send(job) {
            Ok(()) => {
                let row = FrameRow {
                    frame_id: header.frame_id,
                    device_timestamp_ns: header.device_timestamp_ns,
                    event_t_us: (header.pairing == PairingState::Paired as u32)
                        .then_some(header.event_clock_t_us),
                    exposure_us: header.exposure_us,
                    file: name,
                };
                self.index.push_str(&row.line());
                self.manifest.rgb_frames += 1;
            }
            Err(_) => self.manifest.dropped_frames += 1,
        }
    }

    /// Completes the recording: flushes the writers, writes the index and manifest, renames
    /// `DIR.partial` to `DIR`. `missed_*` come from the subscribers' sequence numbers.
    pub fn finish(
        mut self,
        missed_chunks: u64,
        missed_frames: u64,
    ) -> Result<RecordingManifest, RecordError> {
        self.frames = None; // the writers end when the queue is drained
        for writer in std::mem::take(&mut self.writers) {
            self.manifest.dropped_frames += writer.join().unwrap_or(0);
        }
        match self.raw.take() {
            Some((writer, _)) => writer.finish()?,
            None => {
                // No event came: still a valid (empty) RAW file, so that replay says so.
                let path = self.partial.join(evsbox_dataset::EVENTS_FILE);
                RawWriter::create(&path, &RawHeader::new(EventFormat::Evt3, 0, 0))?.finish()?;
            }
        }
        if self.manifest.rgb_frames > 0 {
            let index = self.partial.join(evsbox_dataset::RGB_DIR).join(INDEX_FILE);
            std::fs::write(&index, &self.index).map_err(io(&index))?;
            self.manifest.rgb = evsbox_dataset::RGB_DIR.into();
        } else {
            let _ = std::fs::remove_dir(self.partial.join(evsbox_dataset::RGB_DIR));
        }
        self.manifest.missed_chunks = missed_chunks;
        self.manifest.missed_frames = missed_frames;
        self.manifest.duration_s = self.started.elapsed().as_secs_f64();
        let manifest_path = self.partial.join(MANIFEST_FILE);
        let json = serde_json::to_string_pretty(&self.manifest).unwrap_or_default();
        std::fs::write(&manifest_path, json).map_err(io(&manifest_path))?;
        std::fs::File::open(&manifest_path)
            .and_then(|f| f.sync_all())
            .map_err(io(&manifest_path))?;
        evsbox_dataset::durable::commit_rename(&self.partial, &self.out).map_err(io(&self.out))?;
        Ok(self.manifest.clone())
    }
}

/// Reads a recording's manifest; refuses newer versions and other files.
pub fn read_manifest(dir: &Path) -> Result<RecordingManifest, RecordError> {
    Ok(evsbox_dataset::layout::read_recording_manifest(dir)?)
}

/// Records the capture daemon's output of `config`'s domain into `out` for `duration` (or
/// until `stop` is set), printing progress every second to stderr.
pub fn record(
    config: &evsbox_runtime::config::EvsboxConfig,
    out: &Path,
    duration: Option<Duration>,
    stop: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<RecordingManifest> {
    use evsbox_runtime::ipc::{create_node, Inbox};
    use evsbox_schemas::services::{EVENTS, RGB_FRAMES};
    use std::sync::atomic::Ordering;

    if out.exists() {
        return Err(RecordError::Exists(out.to_path_buf()).into());
    }
    let node = create_node(config, &format!("evsbox-record-{}", std::process::id()))?;
    let events: Inbox<PackedEvent, EventChunkHeader> = Inbox::open(&node, &EVENTS)?;
    let rgb: Inbox<u8, RgbFrameHeader> = Inbox::open(&node, &RGB_FRAMES)?;
    // Created once subscribed: `DIR.partial` existing means nothing published from now on is
    // missed.
    let mut recorder = Recorder::create(out)?;
    let started = Instant::now();
    let mut last_report = Instant::now();
    let mut failure: Option<RecordError> = None;
    eprintln!("evsbox record: recording into {} …", out.display());
    while !stop.load(Ordering::Relaxed) && duration.is_none_or(|d| started.elapsed() < d) {
        let mut got = 0;
        got += events.drain(
            |h, e| {
                if failure.is_none() {
                    if let Err(err) = recorder.on_chunk(h, e) {
                        failure = Some(err);
                    }
                }
            },
            |e| tracing::warn!(error = %e, "event chunk refused"),
        )?;
        got += rgb.drain(
            |h, p| recorder.on_frame(h, p),
            |e| tracing::warn!(error = %e, "RGB frame refused"),
        )?;
        if let Some(err) = failure.take() {
            return Err(err.into());
        }
        if last_report.elapsed() >= Duration::from_secs(1) {
            let m = &recorder.manifest;
            eprintln!(
                "evsbox record: {:.0} s, {} events, {} triggers, {} frames, {} lost",
                started.elapsed().as_secs_f64(),
                m.cd_events,
                m.triggers,
                m.rgb_frames,
                m.dropped_frames
                    + m.unsupported_frames
                    + events.sequence().missed
                    + rgb.sequence().missed
            );
            last_report = Instant::now();
        }
        if got == 0 {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    let manifest = recorder.finish(events.sequence().missed, rgb.sequence().missed)?;
    Ok(manifest)
}

/// What a replay plays: the event file, the RGB folder (None: no frames), the sensor
/// geometry, and the calibration that comes with it (a dataset's; a recording's is the
/// box's own).
struct Replayed {
    events: PathBuf,
    rgb: Option<PathBuf>,
    width: u16,
    height: u16,
    calibration: Option<PathBuf>,
}

/// A recording (`recording.json`), or a session of a dataset (`DIR/sessions/<name>` beside
/// `DIR/dataset.json`, as `evsbox sim` writes them: one per box with `--boxes`).
fn replayed(dir: &Path) -> Result<Replayed, RecordError> {
    let dir = std::fs::canonicalize(dir).map_err(io(dir))?;
    let dataset = dir
        .parent()
        .filter(|p| p.file_name().is_some_and(|n| n == "sessions"))
        .and_then(Path::parent)
        .filter(|root| root.join("dataset.json").is_file());
    let (Some(root), false) = (
        dataset,
        dir.join(evsbox_dataset::layout::RECORDING_MANIFEST)
            .exists(),
    ) else {
        let manifest = read_manifest(&dir)?;
        return Ok(Replayed {
            events: dir.join(&manifest.events),
            rgb: (!manifest.rgb.is_empty()).then(|| dir.join(&manifest.rgb)),
            width: manifest.width,
            height: manifest.height,
            calibration: None,
        });
    };
    let dataset: evsbox_dataset::layout::DatasetManifest =
        evsbox_dataset::layout::read_versioned(&root.join("dataset.json"))?;
    let parse = |path: &Path| -> Result<serde_json::Value, RecordError> {
        let text = std::fs::read_to_string(path).map_err(io(path))?;
        serde_json::from_str(&text).map_err(|e| {
            RecordError::Manifest(evsbox_dataset::layout::LayoutError::Parse {
                path: path.to_path_buf(),
                line: e.line(),
                message: e.to_string(),
            })
        })
    };
    let session = parse(&dir.join("session.json"))?;
    let calibration = root.join(&dataset.calibration);
    let intrinsics = parse(&calibration.join("event_intrinsics.json"))?;
    let field = |v: &serde_json::Value, key: &str| v[key].as_str().unwrap_or("").to_string();
    let size = |key: &str| intrinsics[key].as_u64().unwrap_or(0).min(u16::MAX as u64) as u16;
    let rgb = field(&session, "rgb");
    Ok(Replayed {
        events: dir.join(field(&session, "events")),
        rgb: (!rgb.is_empty()).then(|| dir.join(rgb)),
        width: size("width"),
        height: size("height"),
        calibration: Some(calibration),
    })
}

/// The configuration that replays recording `dir` through capture: `config`'s merged
/// settings with the capture section pointed at the recording (events, RGB folder when there
/// is one, sensor geometry), as TOML for `--config`. A session of a dataset brings its
/// calibration: preprocess, tracker and depth read it.
pub fn replay_overlay(
    config: &evsbox_runtime::config::EvsboxConfig,
    dir: &Path,
    fast: bool,
    looping: bool,
) -> Result<String, RecordError> {
    let replayed = replayed(dir)?;
    let mut merged = config.merged().clone();
    let mut set = |section: &str, key: &str, value: toml::Value| {
        let table = merged
            .entry(section)
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        if let toml::Value::Table(table) = table {
            table.insert(key.to_string(), value);
        }
    };
    let path = |p: &Path| toml::Value::from(p.display().to_string());
    set("capture", "event_source", "raw-replay".into());
    set("capture", "replay_file", path(&replayed.events));
    set(
        "capture",
        "replay_pacing",
        if fast { "fast" } else { "realtime" }.into(),
    );
    set("capture", "replay_loop", looping.into());
    set("capture", "width", i64::from(replayed.width).into());
    set("capture", "height", i64::from(replayed.height).into());
    match &replayed.rgb {
        None => set("capture", "rgb_source", "none".into()),
        Some(rgb) => {
            set("capture", "rgb_source", "folder".into());
            set("capture", "rgb_folder", path(rgb));
        }
    }
    if let Some(calibration) = &replayed.calibration {
        set(
            "preprocess",
            "calibration_file",
            path(&calibration.join("event_intrinsics.json")),
        );
        set("tracker", "calibration_dir", path(calibration));
        set("depth", "calibration_dir", path(calibration));
    }
    Ok(toml::to_string(&merged).unwrap_or_default())
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_evt::codec::{AnyDecoder, Polarity};
    use evsbox_evt::raw_file::RawReader;
    use evsbox_schemas::capture_to_preprocess::{Polarity as P, TriggerEdge as E};

    fn chunk(base: u64, events: &[PackedEvent]) -> EventChunkHeader {
        let mut h = EventChunkHeader::zeroed();
        h.base_t_us = base;
        h.first_t_us = base + events.first().map_or(0, |e| e.dt_us as u64);
        h.last_t_us = base + events.last().map_or(0, |e| e.dt_us as u64);
        h.cd_count = events.iter().filter(|e| e.kind() == EventKind::Cd).count() as u32;
        h.trigger_count = events.len() as u32 - h.cd_count;
        h.width = 64;
        h.height = 48;
        h
    }

    #[test]
    fn chunks_and_frames_round_trip_through_the_recording_files() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("rec");
        let mut recorder = Recorder::create(&out).unwrap();
        let a = [
            PackedEvent::cd(0, 3, 4, P::On),
            PackedEvent::trigger(5, 0, E::Rising),
            PackedEvent::cd(9, 63, 47, P::Off),
        ];
        let b = [
            PackedEvent::cd(100, 10, 11, P::On),
            PackedEvent::trigger(150, 0, E::Falling),
        ];
        recorder.on_chunk(&chunk(1_000, &a), &a).unwrap();
        recorder.on_chunk(&chunk(2_000, &b), &b).unwrap();
        let mut frame = RgbFrameHeader::zeroed();
        frame.frame_id = 7;
        frame.device_timestamp_ns = 123;
        frame.event_clock_t_us = 1_005;
        frame.pairing = PairingState::Paired as u32;
        frame.pixel_format = PixelFormat::Bgr8 as u32;
        frame.width = 2;
        frame.height = 2;
        frame.stride = 8; // padded rows
        frame.exposure_us = 900;
        let pixels = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0];
        recorder.on_frame(&frame, &pixels);
        frame.pixel_format = PixelFormat::Yuyv as u32;
        recorder.on_frame(&frame, &pixels);
        let manifest = recorder.finish(2, 0).unwrap();
        assert!(!dir.path().join("rec.partial").exists());
        assert_eq!(read_manifest(&out).unwrap(), manifest);
        assert_eq!(
            (manifest.cd_events, manifest.triggers, manifest.rgb_frames),
            (3, 2, 1)
        );
        assert_eq!(
            (manifest.missed_chunks, manifest.unsupported_frames),
            (2, 1)
        );
        assert_eq!(manifest.lost(), 3);

        let mut reader = RawReader::open(&out.join("events.raw")).unwrap();
        let mut bytes = vec![0u8; 1 << 16];
        let n = reader.read_payload(&mut bytes).unwrap();
        let mut decoder = AnyDecoder::new(EventFormat::Evt3, 64, 48);
        let mut sink: Vec<Event> = Vec::new();
        decoder.decode(&bytes[..n], &mut sink);
        decoder.finish();
        let times: Vec<u64> = sink.iter().map(|e| e.t_us()).collect();
        assert_eq!(times, vec![1_000, 1_005, 1_009, 2_100, 2_150]);
        assert_eq!(
            sink[2],
            Event::Cd(CdEvent {
                t_us: 1_009,
                x: 63,
                y: 47,
                polarity: Polarity::Off
            })
        );

        let index = std::fs::read_to_string(out.join("rgb").join(INDEX_FILE)).unwrap();
        assert_eq!(
            index,
            format!("{INDEX_HEADER}\n7,123,1005,900,000007.png\n")
        );
        let (w, h, channels, data) =
            evsbox_dataset::frames::read_png(&out.join("rgb/000007.png")).unwrap();
        assert_eq!((w, h, channels), (2, 2, Channels::Rgb));
        assert_eq!(
            data,
            vec![3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10],
            "BGR → RGB, padding gone"
        );
    }

    #[test]
    fn an_existing_output_and_a_newer_manifest_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            Recorder::create(dir.path()),
            Err(RecordError::Exists(_))
        ));
        std::fs::write(
            dir.path().join(MANIFEST_FILE),
            r#"{"format":"evsbox-recording","version":9,"events":"events.raw","rgb":"","width":1,"height":1,"cd_events":0,"triggers":0,"chunks":0,"rgb_frames":0,"missed_chunks":0,"missed_frames":0,"dropped_frames":0,"unsupported_frames":0,"decode_errors":0,"first_t_us":0,"last_t_us":0,"duration_s":0}"#,
        )
        .unwrap();
        let err = read_manifest(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("newer") && err.contains("upgrade evsbox"),
            "{err}"
        );
    }
}
