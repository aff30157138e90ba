//! tracker daemon: wires config, iceoryx2 and the stage logic.

use anyhow::Context;
use evsbox_runtime::ipc::FixedOutbox;
use evsbox_runtime::prelude::*;
use evsbox_schemas::prelude::*;
use evsbox_tracker::classical::ClassicalTracker;
use evsbox_tracker::onnx::OnnxTracker;
use evsbox_tracker::rgb_confirm::{BoxMapping, RgbConfirm};
use evsbox_tracker::{TrackerBackend, TrackerConfig};
use evsbox_vision::calibration::CalibrationSet;

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("tracker", DaemonArgs::from_env(), &[TRACKS]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: TrackerConfig = daemon.config.section("tracker")?;
    let pairs: Inbox<u8, FramePairHeader> =
        Inbox::open(&daemon.node, &FRAME_PAIRS).context("frame pair subscriber")?;
    let mut tracks_out =
        FixedOutbox::<Tracks>::open(&daemon.node, &TRACKS).context("tracks publisher")?;
    let mut tracker = ClassicalTracker::new(config.detector(), config.tracking());
    let mut notes = vec!["classical backend (event density + Kalman/Hungarian)".to_string()];
    let mut degraded = false;
    let mapping = match CalibrationSet::read_dir(std::path::Path::new(&config.calibration_dir)) {
        Ok(calibration) => BoxMapping::Calibrated {
            calibration: Box::new(calibration),
            depth_m: 5.0,
        },
        Err(e) => {
            tracing::warn!(error = %e, "no calibration: event and RGB boxes mapped as if both cameras shared their view");
            notes.push(format!("event→RGB mapping assumes a shared view ({e})"));
            BoxMapping::SameView
        }
    };
    match &mapping {
        BoxMapping::Calibrated { calibration, .. } if config.person_height_m > 0.0 => {
            notes.push(format!(
                "blobs taller than a {} m person cut",
                config.person_height_m
            ));
            tracker = tracker.with_person_scale(
                (**calibration).clone(),
                // One floor for the venue: the depth stage's, checked by its own section.
                daemon.config.value::<f64>("depth.floor_z_m")?,
                config.person_height_m,
            );
        }
        _ => {}
    }
    if config.rgb_confirm {
        notes.push(format!(
            "RGB check on (boxes grown to their foreground: {}; lost tracks brought back by their colours: {})",
            if config.rgb_complete { "on" } else { "off" },
            if config.rgb_appearance { "on" } else { "off" },
        ));
        tracker = tracker.with_rgb_confirmation(RgbConfirm::new(config.confirm(), mapping.clone()));
    } else {
        notes.push("RGB check off".into());
    }
    if config.backend == TrackerBackend::Onnx {
        let features: evsbox_runtime::config::FeaturesSection =
            daemon.config.section("features")?;
        match OnnxTracker::open(
            std::path::Path::new(&config.model),
            features.intra_threads,
            mapping,
        ) {
            Ok(mut learned) => {
                learned.min_score = config.min_score;
                notes.push(format!(
                    "ONNX tracker {} follows confirmed tracks",
                    config.model
                ));
                tracker = tracker.with_learned_tracker(learned);
            }
            Err(e) => {
                tracing::warn!(error = %e, "ONNX tracker unavailable: the classical backend runs alone");
                notes.push(format!("classical fallback: {e}"));
                degraded = true;
            }
        }
    }
    daemon.health.set_state(if degraded {
        DaemonState::Degraded
    } else {
        DaemonState::Running
    });
    daemon.health.note(&notes.join("; "));
    let stop = daemon.run(&[pairs.listener()], |health, event| {
        if let LoopEvent::Input(_) = event {
            let mut outgoing = Vec::new();
            let mut refused = Vec::new();
            let mut rejected = Vec::new();
            let drained = pairs.drain(
                |header, payload| {
                    let started = std::time::Instant::now();
                    match tracker.process(header, payload) {
                        Ok(t) => outgoing.push((t, started.elapsed())),
                        Err(e) => refused.push((Subject::Frame(header.frame_id), e.to_string())),
                    }
                },
                |e| rejected.push((Subject::Daemon, e.to_string())),
            );
            let learned = std::mem::take(&mut tracker.learned_errors)
                .into_iter()
                .map(|e| (Subject::Daemon, e));
            for (subject, e) in refused.into_iter().chain(rejected).chain(learned) {
                health.error_about(subject, e);
            }
            match drained {
                Ok(n) => health.add_with_rate("frame_pairs_in", n as u64),
                Err(e) => health.error(e),
            }
            for (tracks, took) in outgoing {
                health.gauge("frame_ms", took.as_secs_f64() * 1e3);
                health.set_counter("tracks", tracks.count as u64);
                health.set_counter("detections", tracker.last_detections as u64);
                health.set_counter("rgb_rejected", tracker.rgb_rejected());
                health.set_counter("rgb_grown", tracker.rgb_grown());
                health.set_counter("tracks_returned", tracker.tracks_returned());
                match tracks_out.send(tracks) {
                    Ok(()) => health.add_with_rate("tracks_msgs", 1),
                    Err(e) => health.error(e),
                }
            }
        }
    })?;
    tracing::info!(?stop, "tracker stopped");
    Ok(())
}
