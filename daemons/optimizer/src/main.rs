//! optimizer daemon: wires config, iceoryx2 and the stage logic.

use std::time::{Duration, Instant};

use anyhow::Context;
use evsbox_optimizer::crops::CropShelf;
use evsbox_optimizer::holder::TrackFloorHistory;
use evsbox_optimizer::localize::LayerPoints;
use evsbox_optimizer::{answer, MapView, OptimizerConfig, PriorOutcome};
use evsbox_runtime::config::FeaturesSection;
use evsbox_runtime::prelude::*;
use evsbox_runtime::rpc;
use evsbox_schemas::optimizer_to_mapserver::layers;
use evsbox_schemas::prelude::*;
use evsbox_static_map::MappedMap;

/// The static layer of the map file the mapserver names, kept while its path and version
/// stay the same.
struct StaticCache {
    key: Option<(String, u64)>,
    layer: Option<LayerPoints>,
}

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("optimizer", DaemonArgs::from_env(), &[]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: OptimizerConfig = daemon.config.section("optimizer")?;
    let settings = config.localize();
    let observe = config.observe();
    let localize = rpc::open_localize(&daemon.node)?;
    let server = localize
        .server_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("localize server: {e:?}"))?;
    let wakeup = rpc::open_wakeup(&daemon.node, &LOCALIZE)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("localize wake-up listener: {e:?}"))?;
    let snapshots = rpc::open_map_snapshot(&daemon.node)?;
    let map_client = snapshots
        .client_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("map snapshot client: {e:?}"))?;
    let map_notifier = rpc::open_wakeup(&daemon.node, &MAP_SNAPSHOT)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("map snapshot notifier: {e:?}"))?;
    // The tracked people's floor positions: drained at each query, so the subscriber queue
    // holds the last ~10 s between queries; the history keeps 12 s of at most 256 tracks.
    let track_floors: Inbox<TrackFloor, TrackFloorsHeader> =
        Inbox::open(&daemon.node, &TRACK_FLOORS).context("track floors subscriber")?;
    let mut floor_history = TrackFloorHistory::new(12_000_000, 256);
    // The box's newest crop of each track, for view normalization: a second old at most, 64
    // tracks (4 MiB of pixels at the crops' size bound).
    let crops_in: Inbox<u8, ObjectCropsHeader> =
        Inbox::open(&daemon.node, &OBJECT_CROPS).context("object crops subscriber")?;
    let mut shelf = CropShelf::new(64, 1_000_000);
    let holder_settings = evsbox_vision::holder::AssociationSettings::default();
    let features: FeaturesSection = daemon.config.section("features")?;
    let mut chosen = evsbox_vision::backend::choose_configured(
        &features.backend,
        &features.models_dir,
        features.max_features,
        features.intra_threads,
    )?;
    chosen.log();
    let (mut dynamic_glue, glue_note) = match evsbox_optimizer::open_dynamic_matcher(
        config.dynamic_matcher,
        std::path::Path::new(&features.models_dir),
        features.intra_threads,
    ) {
        None => (None, None),
        Some(Ok(glue)) => (Some(glue), Some("dynamic matcher: LighterGlue".to_string())),
        Some(Err(why)) => {
            tracing::warn!(reason = %why.reason, "dynamic matcher");
            (None, Some(why.note))
        }
    };
    let glue_fallback = config.dynamic_matcher == evsbox_optimizer::DynamicMatcher::LighterGlue
        && dynamic_glue.is_none();
    daemon
        .health
        .set_state(if chosen.fallback || glue_fallback {
            DaemonState::Degraded
        } else {
            DaemonState::Running
        });
    // A fallback is said first: the heartbeat's note is cut at 96 bytes.
    let note = match (glue_fallback, glue_note) {
        (true, Some(n)) => format!("{n}; method {:?}; {}", config.method, chosen.note),
        (_, Some(n)) => format!("method {:?}; {}; {n}", config.method, chosen.note),
        (_, None) => format!("method {:?}; {}", config.method, chosen.note),
    };
    daemon.health.note(&note);
    // Queries must carry the map's descriptor kind (MapKindExtractors).
    let mut follow_map = (features.backend == "auto")
        .then(|| evsbox_optimizer::MapKindExtractors::new(features.max_features));
    let timeout = Duration::from_millis(config.snapshot_timeout_ms);
    let mut cache = StaticCache {
        key: None,
        layer: None,
    };
    // Where people walked is taken as it comes, not only when a query arrives: the
    // subscriber's queue holds 320 messages, and a venue of several boxes sends one per box
    // and frame, which would overwrite the start of an 8 s phone path before the query.
    let drain_floors = |history: &mut TrackFloorHistory, health: &mut Health| {
        if let Err(e) = track_floors.drain(
            |floors, slice| {
                let n = (floors.count as usize).min(slice.len());
                history.push(floors.t_us, &slice[..n]);
            },
            |e| health.error(e),
        ) {
            health.error(e);
        }
    };
    let drain_crops = |shelf: &mut CropShelf, health: &mut Health| {
        let mut refused = Vec::new();
        let drained = crops_in.drain(
            |header, payload| {
                let (crops, errors) = evsbox_optimizer::crops::decode(header, payload);
                shelf.take(crops);
                refused.extend(errors);
            },
            |e| health.error(e),
        );
        for e in refused {
            health.add("object_crops_refused", 1);
            health.error(e);
        }
        match drained {
            Ok(n) => health.add("object_crop_msgs_in", n as u64),
            Err(e) => health.error(e),
        }
        health.set_counter("object_crops_held", shelf.len() as u64);
    };
    let inputs = [&wakeup, track_floors.listener(), crops_in.listener()];
    let stop = daemon.run(&inputs, |health, event| {
        drain_floors(&mut floor_history, health);
        drain_crops(&mut shelf, health);
        if let LoopEvent::Input(1 | 2) = event {
            return;
        }
        let _ = wakeup.try_wait(|_| {});
        loop {
            let request = match server.receive() {
                Ok(Some(r)) => r,
                Ok(None) => break,
                Err(e) => {
                    health.error(format!("localize receive: {e:?}"));
                    break;
                }
            };
            let header = request.user_header();
            if let Err(e) = header.header.check(MessageKind::LocalizeRequest) {
                health.error(e);
                continue;
            }
            // The global map at the query's time.
            let mut snapshot = None;
            let mut ask = MapSnapshotRequest::zeroed();
            ask.query_id = header.query_id;
            ask.t_us = header.t_us;
            ask.layers = layers::DYNAMIC | layers::SCENE_UPDATE;
            ask.max_points = 20_000;
            match map_client.send_copy(ask) {
                Ok(pending) => {
                    let _ = map_notifier.notify();
                    let deadline = Instant::now() + timeout;
                    while Instant::now() < deadline {
                        if let Ok(Some(response)) = pending.receive() {
                            snapshot = Some((*response.user_header(), response.payload().to_vec()));
                            break;
                        }
                        std::thread::sleep(Duration::from_micros(200));
                    }
                }
                Err(e) => health.error(format!("map snapshot request: {e:?}")),
            }
            let kind = cache
                .layer
                .as_ref()
                .map(|l| l.descriptors.kind)
                .unwrap_or(evsbox_vision::features::DescriptorKind::Orb);
            let dynamic_layer;
            let view = match &snapshot {
                None => None,
                Some((descriptor, points)) => {
                    let path = descriptor.static_map_path.as_str().to_string();
                    let key = (path.clone(), descriptor.static_map_version);
                    if descriptor.status == 0
                        && !path.is_empty()
                        && cache.key.as_ref() != Some(&key)
                    {
                        match MappedMap::open(std::path::Path::new(&path), true) {
                            Ok(map) => {
                                cache.layer =
                                    LayerPoints::from_static_map(&map, &settings.retrieval);
                                cache.key = Some(key);
                                health.set_counter("static_points", map.points().len() as u64);
                            }
                            Err(e) => health.error(format!("static map {path}: {e}")),
                        }
                    }
                    dynamic_layer = LayerPoints::from_map_points(points, kind);
                    health.set_counter("dynamic_points", dynamic_layer.len() as u64);
                    Some(MapView {
                        static_layer: cache.layer.as_ref(),
                        dynamic_layer: &dynamic_layer,
                        map_version: descriptor.static_map_version,
                    })
                }
            };
            let map_kind = cache.layer.as_ref().map(|l| l.descriptors.kind);
            let followed = match (follow_map.as_mut(), map_kind) {
                (Some(follow), Some(kind)) => follow.for_map(kind).unwrap_or_else(|e| {
                    health.error(format!("query extractor for the map's kind: {e}"));
                    None
                }),
                _ => None,
            };
            let extractor = followed.unwrap_or(&mut *chosen.extractor);
            drain_floors(&mut floor_history, health);
            // Which tracked person holds the phone: the answer may use their track.
            // Only the people where the phone's own prior allows it to be.
            let anchor = evsbox_optimizer::holder::FloorAnchor::of_request(
                &header.prior,
                &settings.prior,
            );
            let holder = floor_history.associate(
                &header.motion,
                header.t_us,
                &holder_settings,
                anchor.as_ref(),
            );
            match holder.status {
                1 => health.add("holder_associated", 1),
                2 => health.add("holder_refused", 1),
                _ => {}
            }
            let crops = if config.view_normalization {
                drain_crops(&mut shelf, health);
                shelf.at(header.t_us)
            } else {
                Vec::new()
            };
            if !crops.is_empty() {
                health.add("view_normalized_queries", 1);
            }
            let answered = answer(
                header,
                request.payload(),
                view.as_ref(),
                evsbox_optimizer::QueryBackends {
                    extractor,
                    dynamic_glue: dynamic_glue.as_mut(),
                    crops: &crops,
                },
                config.method,
                &settings,
                &holder,
            );
            let (reply, prior) = (answered.reply, answered.prior);
            match answered.holder {
                PriorOutcome::NotUsed => {}
                PriorOutcome::Admitted => health.add("track_admitted", 1),
                PriorOutcome::PlacedNearIt => health.add("placed_near_track", 1),
                PriorOutcome::Refused => health.add("refused_by_track", 1),
                PriorOutcome::Unplaced => health.add("unplaced_with_track", 1),
            }
            if answered.placed_by_track {
                health.add("placed_by_track", 1);
            }
            health.set_counter("tracks_followed", floor_history.tracks() as u64);
            health.gauge("localize_ms", reply.timings_ms[0] as f64);
            // How often phones' priors disagree with the map: a venue whose phones are refused
            // often has a map that no longer fits (or phones with a broken VIO).
            match prior {
                PriorOutcome::NotUsed => {}
                PriorOutcome::Admitted => health.add("prior_admitted", 1),
                PriorOutcome::PlacedNearIt => health.add("placed_near_prior", 1),
                PriorOutcome::Refused => health.add("refused_by_prior", 1),
                PriorOutcome::Unplaced => health.add("unplaced_with_prior", 1),
            }
            let counter = match reply.status {
                1 => "localized",
                2 => "not_localized",
                3 => "invalid_requests",
                _ => "map_unavailable",
            };
            health.add(counter, 1);
            // One line per query, searchable by its id (`journalctl F_QUERY_ID=…`).
            let query_id = header.query_id;
            if reply.status == 1 {
                tracing::debug!(daemon = "optimizer", query_id, outcome = counter, ms = reply.timings_ms[0], "query answered");
            } else {
                let reason = reply.reason.as_str();
                tracing::info!(daemon = "optimizer", query_id, outcome = counter, %reason, "query not localized");
            }
            match request.send_copy(reply) {
                Ok(()) => health.add_with_rate("queries", 1),
                Err(e) => health.error_about(Subject::Query(query_id), format!("localize reply: {e:?}")),
            }
            // After the reply: the lifelong map's observation, when the gate keeps it.
            if let (Some(dir), Some(fix)) = (&config.observations_dir, &answered.map_fix) {
                let now_ms = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_millis() as u64)
                    .unwrap_or(0);
                let query = evsbox_optimizer::observe::QueryContext {
                    device: header.client_id.as_str(),
                    allowed: header.contributes == 1,
                    condition: config.lighting_at(now_ms / 1000),
                    taken_unix_s: now_ms / 1000,
                    claim_scale: fix.claim_scale,
                };
                match evsbox_optimizer::observe::keep(
                    &fix.localization,
                    &fix.features,
                    &fix.camera,
                    &query,
                    &observe,
                ) {
                    Err(why) => health.add(why.counter(), 1),
                    Ok(observation) => match evsbox_static_map::observation::store(
                        dir,
                        &observation,
                        now_ms,
                        query_id,
                        reply.map_version,
                        reply.accuracy_position_m,
                        fix.localization.inliers_static,
                        config.observations_per_device,
                    ) {
                        Ok((_, dropped)) => {
                            health.add("observations_kept", 1);
                            health.add("observations_over_quota", dropped as u64);
                        }
                        Err(e) => health.error_about(Subject::Query(query_id), e),
                    },
                }
            }
        }
    })?;
    tracing::info!(?stop, "optimizer stopped");
    Ok(())
}
