//! `evsbox eval perception --dataset DIR [--json]`: runs the tracker's classical backend over
//! every session of a dataset (event count images over the 33 ms before each RGB exposure
//! ends, as the box sees them) and scores it against the ground truth: precision and recall at
//! IoU ≥ 0.5 on the event-camera boxes of people who show at least 200 pixels (smaller ones are
//! "don't care"), and identity switches. The dynamic-point 3D error needs the depth stage
//! (issue #8) and is reported as not available until then.
//!
//! Owns: the perception evaluation. Never: tracking logic (evsbox-tracker).

use std::collections::HashMap;
use std::path::Path;

use serde::Serialize;

use evsbox_capture::codec::{AnyDecoder, EventSink, Polarity, TriggerEdge};
use evsbox_capture::raw_file::RawReader;
use evsbox_sim::layout::read_manifest;
use evsbox_tracker::detect::{detect, BoundingBox, DetectorConfig};
use evsbox_tracker::tracking::{MultiTracker, TrackingConfig};

/// Smallest visible size of a person that must be found, px.
pub const MIN_PIXELS: u32 = 200;
/// Frames a track needs before it is scored.
const WARM_UP_FRAMES: u64 = 5;

/// Scores of one session.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SessionScore {
    /// Session name.
    pub name: String,
    /// Frames scored.
    pub frames: u64,
    /// Ground-truth boxes matched at IoU ≥ 0.5.
    pub true_positives: u64,
    /// Published tracks matching nothing.
    pub false_positives: u64,
    /// Ground-truth boxes missed.
    pub false_negatives: u64,
    /// A ground-truth person matched by another track id than before.
    pub id_switches: u64,
    /// tp / (tp + fn).
    pub recall: f64,
    /// tp / (tp + fp).
    pub precision: f64,
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct PerceptionReport {
    /// Per session.
    pub sessions: Vec<SessionScore>,
    /// Over all sessions.
    pub recall: f64,
    /// Over all sessions.
    pub precision: f64,
    /// Over all sessions.
    pub id_switches: u64,
    /// Why the dynamic-point error is missing.
    pub dynamic_point_error: String,
}

/// Why a dataset could not be evaluated.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The dataset.
    #[error(transparent)]
    Layout(#[from] evsbox_sim::layout::LayoutError),
    /// A file.
    #[error("{path}: {message}")]
    File {
        /// File.
        path: String,
        /// What is wrong.
        message: String,
    },
}

struct Collect(Vec<(u64, u16, u16)>);

impl EventSink for Collect {
    fn cd(&mut self, t_us: u64, x: u16, y: u16, _polarity: Polarity) {
        self.0.push((t_us, x, y));
    }

    fn trigger(&mut self, _t_us: u64, _channel: u8, _edge: TriggerEdge) {}
}

fn file_error(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::File {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

fn number<T: std::str::FromStr>(
    path: &Path,
    line: usize,
    field: Option<&&str>,
) -> Result<T, EvalError> {
    field.and_then(|f| f.parse().ok()).ok_or_else(|| {
        file_error(
            path,
            format!("line {line}: a field is missing or not a number"),
        )
    })
}

/// Ground truth per frame: people to find (object id, box) and don't-care boxes.
type Truth = (
    HashMap<u64, Vec<(u32, BoundingBox)>>,
    HashMap<u64, Vec<BoundingBox>>,
);

fn read_truth(path: &Path) -> Result<Truth, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| file_error(path, e))?;
    let (mut find, mut dont_care) = (HashMap::new(), HashMap::new());
    for (n, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let pixels: u32 = number(path, n + 1, f.get(20))?;
        if pixels == 0 {
            continue;
        }
        let g = |i: usize| -> Result<f32, EvalError> { number(path, n + 1, f.get(i)) };
        let b = BoundingBox {
            x: g(16)?,
            y: g(17)?,
            w: g(18)? - g(16)? + 1.0,
            h: g(19)? - g(17)? + 1.0,
        };
        let frame: u64 = number(path, n + 1, f.first())?;
        if pixels < MIN_PIXELS {
            dont_care.entry(frame).or_insert_with(Vec::new).push(b);
        } else {
            let object: u32 = number(path, n + 1, f.get(2))?;
            find.entry(frame).or_insert_with(Vec::new).push((object, b));
        }
    }
    Ok((find, dont_care))
}

/// Scores one session directory.
pub fn evaluate_session(
    name: &str,
    dir: &Path,
    detector: &DetectorConfig,
    tracking: &TrackingConfig,
) -> Result<SessionScore, EvalError> {
    let raw = dir.join("events.raw");
    let mut reader = RawReader::open(&raw).map_err(|e| file_error(&raw, e))?;
    let (w, h) = (reader.header.width as usize, reader.header.height as usize);
    let mut decoder = AnyDecoder::new(reader.header.format, w as u16, h as u16);
    let mut events = Collect(Vec::new());
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = reader
            .read_payload(&mut buf)
            .map_err(|e| file_error(&raw, e))?;
        if n == 0 {
            break;
        }
        decoder.decode(&buf[..n], &mut events);
    }
    let index = dir.join("rgb/frames.csv");
    let text = std::fs::read_to_string(&index).map_err(|e| file_error(&index, e))?;
    let mut frames = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let id: u64 = number(&index, n + 1, f.first())?;
        let start: u64 = number(&index, n + 1, f.get(2))?;
        let exposure: u64 = number(&index, n + 1, f.get(3))?;
        frames.push((id, start + exposure));
    }
    let (truth, dont_care) = read_truth(&dir.join("gt/objects.csv"))?;
    let mut mot = MultiTracker::new(*tracking);
    let mut score = SessionScore {
        name: name.into(),
        ..SessionScore::default()
    };
    let mut last_id: HashMap<u32, u64> = HashMap::new();
    let mut counts = vec![0u16; w * h];
    let mut first = 0usize; // events are time-ordered: a moving start index
    for &(frame, end) in &frames {
        counts.iter_mut().for_each(|c| *c = 0);
        let begin = end.saturating_sub(33_333);
        while first < events.0.len() && events.0[first].0 <= begin {
            first += 1;
        }
        for &(_, x, y) in events.0[first..].iter().take_while(|e| e.0 <= end) {
            let i = y as usize * w + x as usize;
            if let Some(c) = counts.get_mut(i) {
                *c = c.saturating_add(1);
            }
        }
        mot.update(end, &detect(&counts, w, h, detector));
        if frame < WARM_UP_FRAMES {
            continue;
        }
        score.frames += 1;
        let tracks: Vec<(u64, BoundingBox)> = mot.confirmed().map(|t| (t.id, t.bbox())).collect();
        let mut matched = vec![false; tracks.len()];
        for (object, b) in truth.get(&frame).map(Vec::as_slice).unwrap_or(&[]) {
            let best = tracks
                .iter()
                .enumerate()
                .filter(|(i, _)| !matched[*i])
                .map(|(i, t)| (i, t.1.iou(b)))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            match best {
                Some((i, iou)) if iou >= 0.5 => {
                    matched[i] = true;
                    score.true_positives += 1;
                    if let Some(prev) = last_id.insert(*object, tracks[i].0) {
                        score.id_switches += (prev != tracks[i].0) as u64;
                    }
                }
                _ => score.false_negatives += 1,
            }
        }
        let small = dont_care.get(&frame).map(Vec::as_slice).unwrap_or(&[]);
        score.false_positives += tracks
            .iter()
            .zip(&matched)
            .filter(|(t, m)| !**m && !small.iter().any(|b| t.1.iou(b) >= 0.5))
            .count() as u64;
    }
    let (tp, fp, fn_) = (
        score.true_positives as f64,
        score.false_positives as f64,
        score.false_negatives as f64,
    );
    score.recall = tp / (tp + fn_).max(1.0);
    score.precision = tp / (tp + fp).max(1.0);
    Ok(score)
}

/// Scores every session of the dataset at `dir`.
pub fn evaluate(
    dir: &Path,
    detector: &DetectorConfig,
    tracking: &TrackingConfig,
) -> Result<PerceptionReport, EvalError> {
    let manifest = read_manifest(dir)?;
    let mut sessions = Vec::new();
    for s in &manifest.sessions {
        sessions.push(evaluate_session(
            &s.name,
            &dir.join(&s.dir),
            detector,
            tracking,
        )?);
    }
    let tp: u64 = sessions.iter().map(|s| s.true_positives).sum();
    let fp: u64 = sessions.iter().map(|s| s.false_positives).sum();
    let fn_: u64 = sessions.iter().map(|s| s.false_negatives).sum();
    Ok(PerceptionReport {
        recall: tp as f64 / (tp + fn_).max(1) as f64,
        precision: tp as f64 / (tp + fp).max(1) as f64,
        id_switches: sessions.iter().map(|s| s.id_switches).sum(),
        sessions,
        dynamic_point_error: "not available: the depth stage is not built yet (issue #8)".into(),
    })
}

/// Human text.
pub fn render(report: &PerceptionReport) -> String {
    let mut s = String::from("session   frames  recall  precision  id switches\n");
    for x in &report.sessions {
        s.push_str(&format!(
            "{:<9} {:>6}  {:>6.3}  {:>9.3}  {:>11}\n",
            x.name, x.frames, x.recall, x.precision, x.id_switches
        ));
    }
    s.push_str(&format!(
        "all                {:>6.3}  {:>9.3}  {:>11}\ndynamic-point 3D error: {}\n",
        report.recall, report.precision, report.id_switches, report.dynamic_point_error
    ));
    s
}
