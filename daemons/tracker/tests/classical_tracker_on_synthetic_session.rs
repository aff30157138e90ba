//! Measures the classical tracker's pieces on a synthetic session with walking people: event
//! count images over the 33 ms before each RGB exposure ends, detection, multi-object
//! tracking, then precision and recall at IoU ≥ 0.5 against the ground-truth event-camera
//! boxes of people who show at least 200 pixels, and id switches.
//!
//! Where it stands (issue #8 is open): people who overlap in the image merge into one blob;
//! splitting a blob by the predicted boxes of the confirmed tracks inside it raised recall from
//! 0.25 to 0.56 in the crowded office, at a precision of 0.33 (split boxes often overlap their
//! person by less than IoU 0.5, so they count as a miss and a false positive), 5 id switches.
//! The bounds below hold that level so that a regression shows; issue #8's target is recall
//! ≥ 0.8, which needs better splitting (per-pixel assignment, motion direction) and the RGB
//! check.

use std::collections::HashMap;

use evsbox_capture::codec::{AnyDecoder, EventSink, Polarity, TriggerEdge};
use evsbox_capture::raw_file::RawReader;
use evsbox_sim::dataset::{generate, parse_sessions, Quality, SimOptions};
use evsbox_sim::venue::ScenePreset;
use evsbox_tracker::detect::{detect, BoundingBox, DetectorConfig};
use evsbox_tracker::tracking::{MultiTracker, TrackingConfig};

struct Collect(Vec<(u64, u16, u16)>);
impl EventSink for Collect {
    fn cd(&mut self, t_us: u64, x: u16, y: u16, _polarity: Polarity) {
        self.0.push((t_us, x, y));
    }

    fn trigger(&mut self, _t_us: u64, _channel: u8, _edge: TriggerEdge) {}
}

#[test]
fn classical_tracker_finds_the_walking_people() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("office");
    generate(
        &SimOptions {
            scene: ScenePreset::Office,
            sessions: parse_sessions("week1").unwrap(),
            out: out.clone(),
            seed: 9,
            quality: Quality::Fast,
            duration_s: Some(3.0),
            reference_images: Some(1),
            force: false,
        },
        &mut |_, _, _| {},
    )
    .unwrap();
    let session = out.join("sessions/week1");
    let mut reader = RawReader::open(&session.join("events.raw")).unwrap();
    let (w, h) = (reader.header.width as usize, reader.header.height as usize);
    let mut decoder = AnyDecoder::new(reader.header.format, w as u16, h as u16);
    let mut events = Collect(Vec::new());
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = reader.read_payload(&mut buf).unwrap();
        if n == 0 {
            break;
        }
        decoder.decode(&buf[..n], &mut events);
    }
    let frames: Vec<(u64, u64)> = std::fs::read_to_string(session.join("rgb/frames.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                f[0].parse().unwrap(),
                f[2].parse::<u64>().unwrap() + f[3].parse::<u64>().unwrap(),
            )
        })
        .collect();
    // People showing ≥ 200 px must be found; smaller ones are "don't care": a track on them
    // is neither a hit nor a false positive.
    let mut truth: HashMap<u64, Vec<(u32, BoundingBox)>> = HashMap::new();
    let mut dont_care: HashMap<u64, Vec<BoundingBox>> = HashMap::new();
    let objects = std::fs::read_to_string(session.join("gt/objects.csv")).unwrap();
    for l in objects.lines().skip(1) {
        let f: Vec<&str> = l.split(',').collect();
        let pixels = f[20].parse::<u32>().unwrap_or(0);
        if pixels == 0 {
            continue;
        }
        let n = |i: usize| f[i].parse::<f32>().unwrap();
        let b = BoundingBox {
            x: n(16),
            y: n(17),
            w: n(18) - n(16) + 1.0,
            h: n(19) - n(17) + 1.0,
        };
        let frame: u64 = f[0].parse().unwrap();
        if pixels < 200 {
            dont_care.entry(frame).or_default().push(b);
        } else {
            truth
                .entry(frame)
                .or_default()
                .push((f[2].parse().unwrap(), b));
        }
    }
    let mut mot = MultiTracker::new(TrackingConfig::default());
    let (mut tp, mut fp, mut fn_, mut switches) = (0, 0, 0, 0);
    let mut last_id: HashMap<u32, u64> = HashMap::new();
    let mut counts = vec![0u16; w * h];
    for &(frame, end) in &frames {
        counts.iter_mut().for_each(|c| *c = 0);
        let begin = end.saturating_sub(33_333);
        for &(t, x, y) in events.0.iter().filter(|e| e.0 > begin && e.0 <= end) {
            let _ = t;
            counts[y as usize * w + x as usize] =
                counts[y as usize * w + x as usize].saturating_add(1);
        }
        let dets = detect(&counts, w, h, &DetectorConfig::default());
        if std::env::var_os("EVSBOX_DEBUG_TRACKER").is_some() && frame % 20 == 10 {
            eprintln!("frame {frame}: gt {:?}", truth.get(&frame));
            eprintln!(
                "  dets {:?}",
                dets.iter().map(|d| d.bbox).collect::<Vec<_>>()
            );
        }
        mot.update(end, &dets);
        if frame < 5 {
            continue; // tracks need a few frames to be confirmed
        }
        let tracks: Vec<(u64, BoundingBox)> = mot.confirmed().map(|t| (t.id, t.bbox())).collect();
        let gt = truth.get(&frame).cloned().unwrap_or_default();
        let mut matched = vec![false; tracks.len()];
        for (object, b) in &gt {
            let best = tracks
                .iter()
                .enumerate()
                .filter(|(i, _)| !matched[*i])
                .map(|(i, t)| (i, t.1.iou(b)))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            match best {
                Some((i, iou)) if iou >= 0.5 => {
                    matched[i] = true;
                    tp += 1;
                    if let Some(prev) = last_id.insert(*object, tracks[i].0) {
                        switches += (prev != tracks[i].0) as usize;
                    }
                }
                _ => fn_ += 1,
            }
        }
        let small = dont_care.get(&frame).cloned().unwrap_or_default();
        fp += tracks
            .iter()
            .zip(&matched)
            .filter(|(t, m)| !**m && !small.iter().any(|b| t.1.iou(b) >= 0.5))
            .count();
    }
    let recall = tp as f64 / (tp + fn_).max(1) as f64;
    let precision = tp as f64 / (tp + fp).max(1) as f64;
    eprintln!("classical tracker: recall {recall:.3}, precision {precision:.3} (tp {tp}, fp {fp}, fn {fn_}), id switches {switches}");
    assert!(tp + fn_ > 100, "too few ground-truth boxes: {}", tp + fn_);
    assert!(recall >= 0.45, "recall {recall:.3}");
    assert!(precision >= 0.25, "precision {precision:.3}");
}
