//! When RGB frames go out: the order capture's two kinds of RGB source put frames on the bus.
//!
//! - A recording's frames ([`release_due`]) already know their exposure on the event clock;
//!   each goes out once the event clock has passed the end of its exposure, after the events
//!   up to there — the order a camera delivers them in, so that preprocess sees a replay as
//!   it would see the live box.
//! - A live camera's frames ([`AwaitingPairing`]) wait for the pairer's decision (their
//!   rising edge, or none) and go out with it, in arrival order.
//!
//! Owns: both orders and the bound on frames waiting. Never: IPC (the caller publishes), or
//! the pairing itself (`pairing.rs`).

use std::collections::VecDeque;

use crate::pairing::Pairing;
use crate::rgb::{RgbError, RgbFrame, RgbSource};

/// Hands `publish` every frame of `frames` whose exposure ends at or before the event clock
/// `clock_us` (frames without an event time go at once), in order; `before_each` runs first
/// (the daemon flushes its event chunk there, so that the events come before the frame).
/// Returns the frames handed over. Stops at the end of the source or at its first error.
pub fn release_due(
    frames: &mut dyn RgbSource,
    clock_us: u64,
    before_each: &mut dyn FnMut(),
    publish: &mut dyn FnMut(RgbFrame),
) -> Result<usize, RgbError> {
    let mut released = 0;
    while let Some((_, event_t, exposure)) = frames.peek() {
        if event_t.is_some_and(|t| t + exposure as u64 > clock_us) {
            break;
        }
        before_each();
        match frames.next_frame()? {
            Some(frame) => {
                publish(frame);
                released += 1;
            }
            None => break,
        }
    }
    Ok(released)
}

/// Live frames waiting for their pairing decision, in arrival order, at most
/// [`AwaitingPairing::CAPACITY`].
#[derive(Debug, Default)]
pub struct AwaitingPairing {
    frames: VecDeque<RgbFrame>,
    dropped: u64,
}

impl AwaitingPairing {
    /// Frames kept waiting: two seconds at 30 Hz. A camera that restarts its frame ids, or
    /// decisions that never come, must not grow the queue without bound; the pairer decides
    /// within a few frame periods when it decides at all.
    pub const CAPACITY: usize = 64;

    /// A frame arrived.
    pub fn push(&mut self, frame: RgbFrame) {
        self.frames.push_back(frame);
    }

    /// The frame `decision` is about, with its event time set (None when unpaired). Frames
    /// that arrived before it and were never decided are dropped and counted: the pairer
    /// decides in arrival order, so none of them will be.
    pub fn decide(&mut self, decision: &Pairing) -> Option<RgbFrame> {
        let (id, event_t) = match *decision {
            Pairing::Paired {
                frame_id,
                edge_t_us,
            } => (frame_id, Some(edge_t_us)),
            Pairing::Unpaired { frame_id } => (frame_id, None),
        };
        let position = self.frames.iter().position(|f| f.frame_id == id)?;
        self.dropped += position as u64;
        self.frames.drain(..position);
        let mut frame = self.frames.pop_front()?;
        frame.event_t_us = event_t;
        Some(frame)
    }

    /// Drops the oldest frames beyond [`AwaitingPairing::CAPACITY`], counting them.
    pub fn trim(&mut self) {
        while self.frames.len() > Self::CAPACITY {
            self.frames.pop_front();
            self.dropped += 1;
        }
    }

    /// Frames waiting.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// True when none waits.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Frames dropped without a decision so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::capture_to_preprocess::PixelFormat;

    fn frame(frame_id: u64, event_t_us: Option<u64>) -> RgbFrame {
        RgbFrame {
            frame_id,
            device_timestamp_ns: frame_id * 33_333_000,
            host_arrival_ns: 0,
            event_t_us,
            exposure_us: 10_000,
            width: 1,
            height: 1,
            format: PixelFormat::Mono8,
            data: vec![frame_id as u8],
        }
    }

    struct Recorded(VecDeque<RgbFrame>);

    impl RgbSource for Recorded {
        fn peek(&self) -> Option<(u64, Option<u64>, u32)> {
            self.0
                .front()
                .map(|f| (f.device_timestamp_ns, f.event_t_us, f.exposure_us))
        }
        fn next_frame(&mut self) -> Result<Option<RgbFrame>, RgbError> {
            Ok(self.0.pop_front())
        }
    }

    #[test]
    fn recorded_frames_go_out_once_the_clock_passes_their_exposure() {
        let mut source = Recorded(
            [
                frame(0, Some(100_000)),
                frame(1, Some(133_333)),
                frame(2, None),
            ]
            .into(),
        );
        let (mut flushes, mut out) = (0, Vec::new());
        let mut release = |clock: u64, source: &mut Recorded| {
            release_due(source, clock, &mut || flushes += 1, &mut |f| {
                out.push(f.frame_id)
            })
            .unwrap()
        };
        assert_eq!(release(109_999, &mut source), 0, "exposure not over");
        assert_eq!(release(110_000, &mut source), 1);
        // Frame 1 ends at 143 333; frame 2 has no event time but waits its turn.
        assert_eq!(release(143_332, &mut source), 0);
        assert_eq!(release(143_333, &mut source), 2);
        assert_eq!(out, vec![0, 1, 2]);
        assert_eq!(flushes, 3, "the events go out before each frame");
    }

    #[test]
    fn live_frames_go_out_with_their_decision_and_the_wait_is_bounded() {
        let mut waiting = AwaitingPairing::default();
        for id in 0..3 {
            waiting.push(frame(id, None));
        }
        let paired = waiting
            .decide(&Pairing::Paired {
                frame_id: 1,
                edge_t_us: 5_000,
            })
            .unwrap();
        assert_eq!((paired.frame_id, paired.event_t_us), (1, Some(5_000)));
        assert_eq!(waiting.dropped(), 1, "frame 0 was passed over");
        let unpaired = waiting.decide(&Pairing::Unpaired { frame_id: 2 }).unwrap();
        assert_eq!((unpaired.frame_id, unpaired.event_t_us), (2, None));
        assert!(waiting.decide(&Pairing::Unpaired { frame_id: 9 }).is_none());
        for id in 10..10 + AwaitingPairing::CAPACITY as u64 + 5 {
            waiting.push(frame(id, None));
        }
        waiting.trim();
        assert_eq!(waiting.len(), AwaitingPairing::CAPACITY);
        assert_eq!(waiting.dropped(), 1 + 5);
    }
}
