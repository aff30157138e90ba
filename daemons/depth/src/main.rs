//! depth daemon: wires config, iceoryx2 and the stage logic.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use evsbox_depth::geometric::GeometricDepth;
use evsbox_depth::recurrent::RecurrentDepth;
use evsbox_depth::stage::{DepthStage, StageError};
use evsbox_depth::{load_calibration, load_static_points, DepthBackend, DepthConfig};
use evsbox_runtime::config::FeaturesSection;
use evsbox_runtime::ipc::FixedInbox;
use evsbox_runtime::prelude::*;
use evsbox_schemas::prelude::*;

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start(
        "depth",
        DaemonArgs::from_env(),
        &[DYNAMIC_FEATURES, OBJECT_CROPS],
    ) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: DepthConfig = daemon.config.section("depth")?;
    let pairs: Inbox<u8, FramePairHeader> =
        Inbox::open(&daemon.node, &FRAME_PAIRS).context("frame pair subscriber")?;
    let tracks =
        FixedInbox::<Tracks>::open(&daemon.node, &TRACKS, 0).context("tracks subscriber")?;
    let mut features_out: Outbox<DynamicFeature, DynamicFeaturesHeader> =
        Outbox::open(&daemon.node, &DYNAMIC_FEATURES).context("dynamic features publisher")?;
    let mut crops_out: Outbox<u8, ObjectCropsHeader> =
        Outbox::open(&daemon.node, &OBJECT_CROPS).context("object crops publisher")?;
    let features: FeaturesSection = daemon.config.section("features")?;
    let mut chosen = evsbox_vision::backend::choose_configured(
        &features.backend,
        &features.models_dir,
        features.max_features,
        features.intra_threads,
    )?;
    chosen.log();
    let mut notes = vec![chosen.note.clone()];
    // Without a calibration the stage cannot place anything in the map: the daemon keeps
    // consuming its inputs (so that peers see a live subscriber) and says what to do.
    let mut stage = match load_calibration(Path::new(&config.calibration_dir)) {
        Err(e) => {
            tracing::error!(error = %e, "no calibration: depth is not computed");
            notes.push(format!("no depth: {e}"));
            None
        }
        Ok(calibration) => {
            let (static_points, map_kind) = if let Some(map) = &config.static_map {
                match load_static_points(map) {
                    Ok(loaded) => loaded,
                    Err(e) => {
                        tracing::warn!(error = %e, "static map points unavailable");
                        notes.push(e.to_string());
                        (Vec::new(), None)
                    }
                }
            } else {
                notes.push(
                    "no static map configured (depth.static_map): foot-line source off".into(),
                );
                (Vec::new(), None)
            };
            // Dynamic features must be matchable with the map's: with `auto`, an ORB map gets
            // ORB dynamic features even where XFeat is installed.
            if features.backend == "auto"
                && map_kind == Some(evsbox_vision::features::DescriptorKind::Orb)
                && chosen.extractor.kind() != evsbox_vision::features::DescriptorKind::Orb
            {
                chosen.extractor = Box::new(evsbox_vision::features::OrbExtractor::new(
                    features.max_features,
                )?);
                notes.push("ORB dynamic features, as the static map's".into());
            }
            let network = match config.backend {
                DepthBackend::Geometric => None,
                DepthBackend::Onnx => match RecurrentDepth::open(
                    Path::new(&config.model),
                    features.intra_threads,
                    config.reset_gap_ms * 1000,
                ) {
                    Ok(n) => {
                        notes.push(format!("depth network {}", config.model));
                        Some(n)
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "depth network unavailable: geometric backend runs");
                        notes.push(format!("geometric fallback: {e}"));
                        None
                    }
                },
            };
            let geometric = GeometricDepth::new(&calibration, static_points, config.geometric());
            notes.push(format!(
                "geometric depth: ground contact at z = {} m, stereo {}, {} static points",
                config.floor_z_m,
                if config.stereo { "on" } else { "off" },
                geometric.static_points()
            ));
            // The optimizer's view normalization wants each person's crop (read as a value,
            // as the night hours below).
            let mut settings = config.stage();
            if daemon
                .config
                .value("optimizer.view_normalization")
                .unwrap_or(false)
            {
                settings.object_crops = Some(evsbox_depth::stage::object_crop_limits());
                notes.push("object crops for view normalization".into());
            }
            Some(DepthStage::new(
                calibration,
                geometric,
                network,
                chosen.extractor,
                settings,
            ))
        }
    };
    let degraded = stage.is_none() || chosen.fallback;
    daemon.health.set_state(if degraded {
        DaemonState::Degraded
    } else {
        DaemonState::Running
    });
    daemon.health.note(&notes.join("; "));
    // The lifelong map's box observations: the newest frame, every interval (issue #23).
    let observe_every = Duration::from_secs_f64(config.box_observation_interval_s);
    let mut observed_at: Option<Instant> = None;
    // The optimizer's night hours say the lighting (read as values: no daemon depends on
    // another daemon's crate).
    let night: (u32, u32) = (
        daemon
            .config
            .value("optimizer.night_from_utc_hour")
            .unwrap_or(18),
        daemon
            .config
            .value("optimizer.night_until_utc_hour")
            .unwrap_or(6),
    );
    let stop = daemon.run(&[pairs.listener(), tracks.listener()], |health, event| {
        if let (Some(dir), Some(stage)) = (&config.observations_dir, &mut stage) {
            if observed_at.is_none_or(|t| t.elapsed() >= observe_every) {
                let now = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_millis() as u64)
                    .unwrap_or(0);
                let condition = evsbox_static_map::model::Appearance::at(now / 1000, night);
                match stage.box_observation(condition, now / 1000) {
                    None => {}
                    Some(Err(e)) => {
                        observed_at = Some(Instant::now());
                        health.error(format!("box observation: {e}"));
                    }
                    Some(Ok(observation)) => {
                        observed_at = Some(Instant::now());
                        match evsbox_static_map::observation::store(
                            dir,
                            &observation,
                            now,
                            0,
                            0,
                            0.0,
                            0,
                            evsbox_depth::BOX_OBSERVATIONS_KEPT,
                        ) {
                            Ok(_) => health.add("box_observations", 1),
                            Err(e) => health.error(e),
                        }
                    }
                }
            }
        }
        let result = match event {
            // Pairs first, whichever input woke the loop: a frame's tracks always follow its
            // pair, and handled before a pair still waiting they would find none. Tracks are
            // taken off their queue, then the pairs are looked at once more, then the tracks
            // handled: the tracker answers within milliseconds, so tracks taken now may be of a
            // pair that reached this daemon's queue after the first look (preprocess delivered
            // it before the tracker could answer it, so the second look finds it).
            LoopEvent::Input(_) => {
                let pairs_done = take_pairs(&pairs, &mut stage, health);
                let mut arrived: Vec<Tracks> = Vec::new();
                let taken = tracks.drain(|t| arrived.push(*t));
                let pairs_again = take_pairs(&pairs, &mut stage, health);
                let tracks_done = {
                    let mut frames = Vec::new();
                    let mut refused = Vec::new();
                    for t in &arrived {
                        if let Some(stage) = &mut stage {
                            let started = std::time::Instant::now();
                            match stage.on_tracks(t) {
                                Ok(frame) => frames.push((frame, started.elapsed())),
                                Err(e) => refused.push((t.frame_id, e)),
                            }
                        }
                    }
                    // Tracks of a frame newer than every pair taken: its pair is on its way
                    // (a busy moment between the two looks); one more look, one more try.
                    let newest = stage.as_ref().and_then(|s| s.newest_pair());
                    let (early, mut refused): (Vec<_>, Vec<_>) =
                        refused.into_iter().partition(|(frame_id, e)| {
                            matches!(e, StageError::NoPair(_))
                                && newest.is_some_and(|n| *frame_id > n)
                        });
                    if !early.is_empty() {
                        health.add("tracks_early", early.len() as u64);
                        if let Err(e) = take_pairs(&pairs, &mut stage, health) {
                            health.error(e);
                        }
                        for (frame_id, _) in early {
                            let Some(t) = arrived.iter().find(|t| t.frame_id == frame_id) else {
                                continue;
                            };
                            if let Some(stage) = &mut stage {
                                let started = std::time::Instant::now();
                                match stage.on_tracks(t) {
                                    Ok(frame) => frames.push((frame, started.elapsed())),
                                    Err(e) => refused.push((frame_id, e)),
                                }
                            }
                        }
                    }
                    for (frame_id, e) in refused {
                        match e {
                            // Counted in `startup_drops` below; a start-up transient is no error.
                            StageError::StartupDrop(_) => {
                                tracing::debug!(frame_id, "start-up: {e}")
                            }
                            // Counted in `shed_frames`: depth sheds frames while it is behind
                            // real time; logged at the first and then at each doubling.
                            StageError::Shed(_) => {
                                let shed = stage.as_ref().map_or(0, |s| s.stats.shed_frames);
                                if shed.is_power_of_two() {
                                    tracing::warn!(frame_id, shed, "{e}");
                                }
                            }
                            e => health.error_about(Subject::Frame(frame_id), e),
                        }
                    }
                    for (frame, took) in frames {
                        health.gauge("frame_ms", took.as_secs_f64() * 1e3);
                        if frame.features.is_empty() {
                            continue;
                        }
                        if !frame.crops.is_empty() {
                            let (header, pixels) = evsbox_depth::stage::object_crops_message(
                                frame.header.frame_id,
                                frame.header.t_us,
                                &frame.crops,
                            );
                            match crops_out.send_copy(header, &pixels) {
                                Ok(()) => health.add("object_crops_out", frame.crops.len() as u64),
                                Err(e) => health.error(e),
                            }
                        }
                        match features_out.send_copy(frame.header, &frame.features) {
                            Ok(()) => {
                                health.add_with_rate("features_out", frame.features.len() as u64)
                            }
                            Err(e) => health.error(e),
                        }
                    }
                    if let Some(stage) = &stage {
                        health.set_counter("boxes_with_depth", stage.stats.boxes_with_depth);
                        health.set_counter("boxes_without_depth", stage.stats.boxes_without_depth);
                        health.set_counter("network_resets", stage.network_resets());
                        health.set_counter("startup_drops", stage.stats.startup_drops);
                        health.set_counter("shed_frames", stage.stats.shed_frames);
                    }
                    taken.map(|n| health.add("tracks_in", n as u64))
                };
                for done in [pairs_done, pairs_again] {
                    if let Err(e) = done {
                        health.error(e);
                    }
                }
                tracks_done
            }
            _ => Ok(()),
        };
        if let Err(e) = result {
            health.error(e);
        }
    })?;
    tracing::info!(?stop, "depth stopped");
    Ok(())
}

/// Takes every waiting frame pair into the stage; refused pairs and rejected messages are
/// counted and logged. Returns how many were taken.
fn take_pairs(
    pairs: &Inbox<u8, FramePairHeader>,
    stage: &mut Option<DepthStage>,
    health: &mut Health,
) -> Result<usize, PortError> {
    let mut refused = Vec::new();
    let mut rejected = Vec::new();
    let drained = pairs.drain(
        |header, payload| {
            if let Some(stage) = stage {
                if let Err(e) = stage.on_pair(header, payload) {
                    refused.push((Subject::Frame(header.frame_id), e.to_string()));
                }
            }
        },
        |e| rejected.push((Subject::Daemon, e.to_string())),
    );
    for (subject, e) in refused.into_iter().chain(rejected) {
        health.error_about(subject, e);
    }
    if let Ok(n) = drained {
        health.add_with_rate("frame_pairs_in", n as u64);
    }
    drained
}
