//! The venue as this box's bridge hears it: which boxes speak, how long ago each was heard,
//! how far each one's clock is from ours, and the conversion of its observation times onto
//! this box's clock (a phone's query and its VIO are timed on the clock of the box it asks).
//!
//! Two offsets make that conversion, both estimated from what arrives, never configured:
//! - each box's *event-to-wall* offset (its wall clock minus its event camera's clock), which
//!   its own bridge measures from its depth stage's messages (publish time minus observation
//!   time: that includes the pipeline's latency, so the smallest over a window is kept) and
//!   sends with every frame;
//! - the *wall offset* between a source box and this one: the sample's Zenoh timestamp (the
//!   source's physical clock when it sent) minus this box's clock on receipt. Transit only
//!   makes that smaller, so the largest over a window is kept. Zenoh's HLC is left off on
//!   purpose: it would pull each box's timestamps towards the fastest clock, which hides the
//!   very offset to be measured.
//!
//! Owns: the peer table, the clock estimates, accept or refuse per sample. Never: I/O.

use std::collections::{BTreeMap, VecDeque};

use crate::wire::{FeaturesFrame, Heartbeat};

/// How many samples an offset estimate looks back over.
const OFFSET_WINDOW: usize = 64;
/// A clock measured *behind* ours is believed only over this many samples: transit only
/// lowers a sample, so a few delayed ones (a loaded box, the queue right after connecting)
/// look like a clock behind. One measured ahead is at least that far ahead at once.
const SAMPLES_TO_BELIEVE_BEHIND: usize = 32;
/// Boxes not heard for this many heartbeat intervals are silent.
pub const SILENT_AFTER_BEATS: u64 = 3;

/// The extreme of a signed quantity over the last [`OFFSET_WINDOW`] samples.
#[derive(Debug, Clone, Default)]
pub struct WindowedExtreme {
    samples: VecDeque<i64>,
}

impl WindowedExtreme {
    /// Adds a sample.
    pub fn push(&mut self, value: i64) {
        if self.samples.len() == OFFSET_WINDOW {
            self.samples.pop_front();
        }
        self.samples.push_back(value);
    }
    /// Samples in the window.
    pub fn len(&self) -> usize {
        self.samples.len()
    }
    /// No sample yet.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }
    /// Smallest in the window.
    pub fn min(&self) -> Option<i64> {
        self.samples.iter().copied().min()
    }
    /// Largest in the window.
    pub fn max(&self) -> Option<i64> {
        self.samples.iter().copied().max()
    }
}

/// What this bridge knows of one other box.
#[derive(Debug, Clone)]
pub struct Peer {
    /// Our wall clock when it was last heard, µs.
    pub last_heard_wall_us: u64,
    /// Its heartbeat interval, ms (what "silent" is measured in).
    pub interval_ms: u32,
    /// Source wall minus ours, per sample (largest kept).
    wall_offset_us: WindowedExtreme,
    /// Its event-to-wall offset, newest.
    event_to_wall_us: Option<i64>,
    /// Frames accepted from it.
    pub frames_in: u64,
    /// Frames refused because its clock is too far from ours.
    pub refused_clock: u64,
}

impl Peer {
    /// Its measured wall-clock offset from ours, µs (source minus ours).
    pub fn wall_offset_us(&self) -> Option<i64> {
        self.wall_offset_us.max()
    }
    /// Whether it has not been heard for [`SILENT_AFTER_BEATS`] intervals at `now_wall_us`.
    pub fn silent(&self, now_wall_us: u64) -> bool {
        now_wall_us.saturating_sub(self.last_heard_wall_us)
            > SILENT_AFTER_BEATS * self.interval_ms.max(1) as u64 * 1000
    }
    /// Seconds since it was heard.
    pub fn age_s(&self, now_wall_us: u64) -> f64 {
        now_wall_us.saturating_sub(self.last_heard_wall_us) as f64 / 1e6
    }
}

/// A frame to hand to the local mapserver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Accepted {
    /// Its observation time on this box's clock, µs.
    pub t_us: u64,
    /// The source's wall clock minus ours, µs.
    pub clock_offset_us: i64,
}

/// Why a sample from another box was not handed on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// Its clock is off from ours by more than the bound.
    #[error("box {source_box}: its clock is {offset_ms:.1} ms from ours, more than the {bound_ms:.0} ms allowed ([bridge] max_clock_offset_ms); fix its time sync (chrony, PTP)")]
    ClockOffset {
        /// The box.
        source_box: String,
        /// Measured offset, ms.
        offset_ms: f64,
        /// The bound, ms.
        bound_ms: f64,
    },
    /// Another box uses this box's own name.
    #[error(
        "another box publishes under this box's own name {0:?}: give each box its own [bridge] box"
    )]
    DuplicateName(String),
    /// The venue table is full.
    #[error("box {source_box}: the venue already has {max} other boxes ([bridge] max_boxes)")]
    TooManyBoxes {
        /// The box.
        source_box: String,
        /// The bound.
        max: usize,
    },
}

/// The peer table and clock state of one bridge.
#[derive(Debug, Clone)]
pub struct Venue {
    own_box: String,
    max_clock_offset_us: i64,
    max_boxes: usize,
    local_event_to_wall_us: WindowedExtreme,
    peers: BTreeMap<String, Peer>,
}

impl Venue {
    /// The venue of box `own_box`, refusing frames from clocks more than
    /// `max_clock_offset_us` off and more than `max_boxes` other boxes.
    pub fn new(own_box: &str, max_clock_offset_us: i64, max_boxes: usize) -> Self {
        Self {
            own_box: own_box.to_string(),
            max_clock_offset_us,
            max_boxes,
            local_event_to_wall_us: WindowedExtreme::default(),
            peers: BTreeMap::new(),
        }
    }

    /// This box's own depth stage published a frame observed at `t_us` (event clock) at
    /// `publish_wall_us`: one sample of this box's event-to-wall offset.
    pub fn on_local_frame(&mut self, t_us: u64, publish_wall_us: u64) {
        self.local_event_to_wall_us
            .push(publish_wall_us as i64 - t_us as i64);
    }

    /// This box's event-to-wall offset, µs, once its own depth stage has published.
    pub fn local_event_to_wall_us(&self) -> Option<i64> {
        self.local_event_to_wall_us.min()
    }

    /// The peers, by name.
    pub fn peers(&self) -> &BTreeMap<String, Peer> {
        &self.peers
    }

    fn peer(&mut self, source_box: &str, now_wall_us: u64) -> Result<&mut Peer, Refusal> {
        if source_box == self.own_box {
            return Err(Refusal::DuplicateName(source_box.to_string()));
        }
        if !self.peers.contains_key(source_box) && self.peers.len() >= self.max_boxes {
            return Err(Refusal::TooManyBoxes {
                source_box: source_box.to_string(),
                max: self.max_boxes,
            });
        }
        let peer = self
            .peers
            .entry(source_box.to_string())
            .or_insert_with(|| Peer {
                last_heard_wall_us: now_wall_us,
                interval_ms: 1000,
                wall_offset_us: WindowedExtreme::default(),
                event_to_wall_us: None,
                frames_in: 0,
                refused_clock: 0,
            });
        peer.last_heard_wall_us = now_wall_us;
        Ok(peer)
    }

    /// A heartbeat from `source_box`, sent at `sent_wall_us` (its Zenoh timestamp) and
    /// received at `now_wall_us`.
    pub fn on_heartbeat(
        &mut self,
        source_box: &str,
        heartbeat: &Heartbeat,
        sent_wall_us: u64,
        now_wall_us: u64,
    ) -> Result<i64, Refusal> {
        let peer = self.peer(source_box, now_wall_us)?;
        peer.interval_ms = heartbeat.interval_ms;
        peer.wall_offset_us
            .push(sent_wall_us as i64 - now_wall_us as i64);
        if heartbeat.event_to_wall_us.is_some() {
            peer.event_to_wall_us = heartbeat.event_to_wall_us;
        }
        Ok(peer.wall_offset_us().unwrap_or(0))
    }

    /// A frame of features from `source_box`: accepted with its time on this box's clock,
    /// or refused.
    pub fn on_features(
        &mut self,
        source_box: &str,
        frame: &FeaturesFrame,
        sent_wall_us: u64,
        now_wall_us: u64,
    ) -> Result<Accepted, Refusal> {
        let bound = self.max_clock_offset_us;
        let local = self.local_event_to_wall_us();
        let peer = self.peer(source_box, now_wall_us)?;
        peer.wall_offset_us
            .push(sent_wall_us as i64 - now_wall_us as i64);
        peer.event_to_wall_us = Some(frame.head.event_to_wall_us);
        let offset = peer.wall_offset_us().unwrap_or(0);
        let behind_is_known = peer.wall_offset_us.len() >= SAMPLES_TO_BELIEVE_BEHIND;
        if offset > bound || (offset < -bound && behind_is_known) {
            peer.refused_clock += 1;
            return Err(Refusal::ClockOffset {
                source_box: source_box.to_string(),
                offset_ms: offset as f64 / 1e3,
                bound_ms: bound as f64 / 1e3,
            });
        }
        peer.frames_in += 1;
        Ok(Accepted {
            t_us: to_local_clock(frame.head.t_us, frame.head.event_to_wall_us, offset, local),
            clock_offset_us: offset,
        })
    }

    /// Boxes heard once that are silent at `now_wall_us`.
    pub fn silent(&self, now_wall_us: u64) -> Vec<&str> {
        self.peers
            .iter()
            .filter(|(_, p)| p.silent(now_wall_us))
            .map(|(n, _)| n.as_str())
            .collect()
    }

    /// One line for the heartbeat's note: each box, its age, its clock offset.
    pub fn summary(&self, now_wall_us: u64) -> String {
        if self.peers.is_empty() {
            return format!("box {}: no other box heard yet", self.own_box);
        }
        let boxes: Vec<String> = self
            .peers
            .iter()
            .map(|(name, p)| {
                let state = if p.silent(now_wall_us) {
                    "SILENT"
                } else {
                    "ok"
                };
                format!(
                    "{name} {state} {:.1}s {:+.1}ms",
                    p.age_s(now_wall_us),
                    p.wall_offset_us().unwrap_or(0) as f64 / 1e3
                )
            })
            .collect();
        format!("box {}: {}", self.own_box, boxes.join(", "))
    }
}

/// A source's observation time `t_us` (its event clock, with event-to-wall offset
/// `source_event_to_wall_us`, its wall clock `wall_offset_us` ahead of ours) on this box's
/// event clock, whose event-to-wall offset is `local_event_to_wall_us`. A box that has not
/// seen its own camera yet has no event clock of its own: it takes the source's.
pub fn to_local_clock(
    t_us: u64,
    source_event_to_wall_us: i64,
    wall_offset_us: i64,
    local_event_to_wall_us: Option<i64>,
) -> u64 {
    let Some(local) = local_event_to_wall_us else {
        return t_us;
    };
    let on_our_wall = t_us as i64 + source_event_to_wall_us - wall_offset_us;
    (on_our_wall - local).max(0) as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::FrameHead;

    fn frame(t_us: u64, event_to_wall_us: i64) -> FeaturesFrame {
        FeaturesFrame {
            head: FrameHead {
                frame_id: 1,
                t_us,
                event_to_wall_us,
                descriptor_kind: 1,
            },
            features: Vec::new(),
        }
    }

    const S: u64 = 1_000_000;

    /// Box B's camera started 100 s after ours and its wall clock runs 3 ms ahead: an
    /// observation at B's event time 5 s happened at our event time 105 s.
    #[test]
    fn times_move_onto_this_box_clock() {
        let wall0 = 1_700_000_000 * S;
        let mut venue = Venue::new("a", 50_000, 8);
        // Ours: event clock 0 at wall0; our depth stage publishes 30 ms after observing.
        for k in 0..10 {
            let t = 100 * S + k * 33_333;
            venue.on_local_frame(t, wall0 + t + 30_000 + (k % 3) * 5_000);
        }
        assert_eq!(
            venue.local_event_to_wall_us(),
            Some((wall0 + 30_000) as i64)
        );
        // B's: event clock 0 at wall0 + 100 s on its own wall clock, which is ours + 3 ms.
        let b_e2w = (wall0 + 100 * S + 3_000 + 30_000) as i64;
        let observed_b = 5 * S;
        // Sent 31 ms after it observed, on its clock; 2 ms in transit.
        let sent = observed_b as i64 + b_e2w + 1_000;
        let received = (sent - 3_000 + 2_000) as u64;
        let accepted = venue
            .on_features("b", &frame(observed_b, b_e2w), sent as u64, received)
            .unwrap();
        // The transit makes the measured offset 1 ms, not 3; the time is off by that much.
        assert_eq!(accepted.clock_offset_us, 1_000);
        assert!(
            accepted.t_us.abs_diff(105 * S) <= 2_000,
            "{} µs",
            accepted.t_us
        );
        // A box without its own camera takes the source's clock.
        assert_eq!(to_local_clock(5 * S, 77, 3, None), 5 * S);
    }

    #[test]
    fn a_clock_too_far_off_is_refused_and_named() {
        let mut venue = Venue::new("a", 50_000, 8);
        let now = 1_700_000_000 * S;
        // 80 ms ahead: refused at once (transit cannot make a clock look ahead).
        let e = venue
            .on_features("early", &frame(S, 0), now + 80_000, now)
            .unwrap_err();
        assert!(matches!(e, Refusal::ClockOffset { .. }), "{e}");
        assert!(e.to_string().contains("80.0 ms"), "{e}");
        assert_eq!(venue.peers()["early"].refused_clock, 1);
        // 80 ms behind: at first perhaps only delayed samples, taken; refused once the window
        // holds enough to say the clock is behind.
        for k in 0..SAMPLES_TO_BELIEVE_BEHIND as u64 - 1 {
            let sent = now + k - 80_000;
            assert!(venue
                .on_features("late", &frame(S, 0), sent, now + k)
                .is_ok());
        }
        let e = venue
            .on_features("late", &frame(S, 0), now - 80_000, now + 40)
            .unwrap_err();
        assert!(e.to_string().contains("-80.0 ms"), "{e}");
        assert_eq!(venue.peers()["late"].refused_clock, 1);
        // A connection's first frames came late (the machine was busy): they do not refuse a
        // box whose clock is right, and the estimate recovers as prompt ones come.
        let mut busy = Venue::new("a", 50_000, 8);
        for k in 0..5u64 {
            assert!(busy
                .on_features("busy", &frame(S, 0), now + k * S - 66_000, now + k * S)
                .is_ok());
        }
        assert!(busy
            .on_features("busy", &frame(S, 0), now + 6 * S - 500, now + 6 * S)
            .is_ok());
        assert_eq!(busy.peers()["busy"].wall_offset_us(), Some(-500));
        // Once its clock is fixed, the same box is accepted.
        for k in 0..OFFSET_WINDOW as u64 {
            let _ = venue.on_features("late", &frame(S, 0), now + k - 1_000, now + k);
        }
        assert!(venue.on_features("late", &frame(S, 0), now, now).is_ok());
    }

    #[test]
    fn silence_own_name_and_table_bound() {
        let mut venue = Venue::new("a", 50_000, 2);
        let now = 1_700_000_000 * S;
        let beat = Heartbeat {
            sent_wall_us: now,
            event_to_wall_us: None,
            interval_ms: 500,
            features_out: 0,
        };
        venue.on_heartbeat("b", &beat, now, now).unwrap();
        venue.on_heartbeat("c", &beat, now, now).unwrap();
        assert!(matches!(
            venue.on_heartbeat("d", &beat, now, now),
            Err(Refusal::TooManyBoxes { max: 2, .. })
        ));
        assert!(matches!(
            venue.on_heartbeat("a", &beat, now, now),
            Err(Refusal::DuplicateName(_))
        ));
        // Three intervals of 500 ms without a word: silent.
        assert!(venue.silent(now + 1_400_000).is_empty());
        venue
            .on_heartbeat("c", &beat, now, now + 1_000_000)
            .unwrap();
        assert_eq!(venue.silent(now + 1_600_000), vec!["b"]);
        let line = venue.summary(now + 1_600_000);
        assert!(line.contains("b SILENT 1.6s"), "{line}");
        assert!(line.contains("c ok 0.6s"), "{line}");
    }
}
