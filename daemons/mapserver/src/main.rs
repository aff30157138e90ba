//! mapserver daemon: wires config, iceoryx2 and the stage logic.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use evsbox_mapserver::{
    resolve_static_map, venue_summary, MapServer, MapServerConfig, SharedStaticMap, StorePoll,
};
use evsbox_runtime::ipc::FixedOutbox;
use evsbox_runtime::prelude::*;
use evsbox_runtime::rpc;
use evsbox_schemas::message_header::wall_clock_ns;
use evsbox_schemas::prelude::*;

/// Expiry of short-term features and the heartbeat figures, every 200 ms.
const HOUSEKEEPING: Duration = Duration::from_millis(200);

/// Tracks of one frame: (frame id, time, where each track stands).
type FrameFloors = (u64, u64, Vec<TrackFloor>);

/// Publishes where the tracked people stand, for the optimizer's holder association, and
/// counts them under `counter`.
fn publish_floors(
    out: &mut Outbox<TrackFloor, TrackFloorsHeader>,
    floors: Vec<FrameFloors>,
    counter: &'static str,
    health: &mut Health,
) {
    for (frame_id, t_us, tracks) in floors {
        let mut header = TrackFloorsHeader::zeroed();
        header.frame_id = frame_id;
        header.t_us = t_us;
        header.count = tracks.len() as u32;
        match out.send_copy(header, &tracks) {
            Ok(()) => health.add(counter, tracks.len() as u64),
            Err(e) => health.error(e),
        }
    }
}

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start(
        "mapserver",
        DaemonArgs::from_env(),
        &[MAP_VERSION, TRACK_FLOORS],
    ) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: MapServerConfig = daemon.config.section("mapserver")?;
    // What the status note says of the static map; the venue's other boxes go before it.
    let mut static_note = String::new();
    let domain = daemon.config.runtime.domain.clone();
    // A lifelong map store, when static_map names one: its current version is watched.
    let mut store = None;
    let static_map = match &config.static_map {
        None => {
            daemon.health.set_state(DaemonState::Degraded);
            static_note =
                "no static map configured (mapserver.static_map): serving dynamic layers only"
                    .to_string();
            daemon.health.note(&static_note);
            None
        }
        Some(configured) => {
            let started = Instant::now();
            let loaded = resolve_static_map(configured)
                .map_err(|e| e.to_string())
                .and_then(|(file, found)| {
                    store = found;
                    SharedStaticMap::load(&file, Path::new(&config.shared_dir), &domain)
                        .map_err(|e| e.to_string())
                });
            match loaded {
                Ok(map) => {
                    tracing::info!(
                        points = map.map.points().len(),
                        version = map.map.version(),
                        shared = %map.map.path().display(),
                        ms = started.elapsed().as_millis() as u64,
                        "static map loaded"
                    );
                    Some(map)
                }
                Err(e) => {
                    // Keep serving the dynamic layers: a bad map file must not take the box down.
                    daemon.health.set_state(DaemonState::Degraded);
                    daemon.health.error(format!("static map not loaded: {e}"));
                    static_note = "static map failed to load: see last_error".to_string();
                    daemon.health.note(&static_note);
                    None
                }
            }
        }
    };
    let mut server = MapServer::new(&config, static_map);
    match server.restore() {
        Ok(Some(restored)) => tracing::info!(%restored, "dynamic layers restored"),
        Ok(None) => {}
        Err(e) => daemon
            .health
            .error(format!("{e}; starting with empty dynamic layers")),
    }
    // What survived the previous run (a restart after a crash must not lose the layers).
    let (restored, _) = server.layers();
    daemon.health.set_counter(
        "restored_points",
        (restored.dynamic + restored.scene_update) as u64,
    );
    // Set before the first message is handled, not only at the housekeeping tick: a status
    // read between the two must not show a restarted mapserver serving no static map (CI saw
    // `static_points` 0 beside `feature_msgs_in` > 0).
    daemon
        .health
        .set_counter("static_points", server.static_points() as u64);
    if server.static_points() > 0 {
        static_note = server.static_note();
        daemon.health.note(&static_note);
    }
    let features: Inbox<DynamicFeature, DynamicFeaturesHeader> =
        Inbox::open(&daemon.node, &DYNAMIC_FEATURES).context("dynamic features subscriber")?;
    // The venue's other boxes, from the bridge (issue #25); quiet where no bridge runs.
    let remote: Inbox<DynamicFeature, RemoteFeaturesHeader> =
        Inbox::open(&daemon.node, &REMOTE_FEATURES).context("remote features subscriber")?;
    let mut versions = FixedOutbox::<MapVersionChanged>::open(&daemon.node, &MAP_VERSION)
        .context("map version")?;
    // Where the tracked people stand, for the optimizer's holder association (issue #22).
    let mut floors_out: Outbox<TrackFloor, TrackFloorsHeader> =
        Outbox::open(&daemon.node, &TRACK_FLOORS).context("track floors publisher")?;
    let snapshot = rpc::open_map_snapshot(&daemon.node)?;
    let rpc_server = snapshot
        .server_builder()
        .initial_max_slice_len(MAX_SNAPSHOT_POINTS)
        .create()
        .map_err(|e| anyhow::anyhow!("map snapshot server: {e:?}"))?;
    let wakeup = rpc::open_wakeup(&daemon.node, &MAP_SNAPSHOT)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("map snapshot wake-up listener: {e:?}"))?;
    let announce = |versions: &mut FixedOutbox<MapVersionChanged>, server: &MapServer| {
        let mut v = MapVersionChanged::zeroed();
        v.static_map_version = server.static_version();
        v.dynamic_version = server.dynamic_version();
        versions.send(v)
    };
    announce(&mut versions, &server)?;
    let mut announced = server.dynamic_version();
    let persist_every = Duration::from_secs_f64(config.persist_interval_s);
    let timers = [
        HOUSEKEEPING,
        persist_every,
        Duration::from_secs_f64(config.store_poll_s),
    ];
    let stop = daemon.run_with_timers(
        &[features.listener(), &wakeup, remote.listener()],
        &timers,
        |health, event| {
            match event {
                LoopEvent::Input(2) => {
                    let now = wall_clock_ns();
                    let mut floors = Vec::new();
                    let mut refused = Vec::new();
                    let mut rejected = Vec::new();
                    let drained = remote.drain(
                        |header, slice| match server.on_remote(header, slice, now) {
                            Ok(tracks) if !tracks.is_empty() => {
                                floors.push((header.frame_id, header.t_us, tracks))
                            }
                            Ok(_) => {}
                            Err(e) => refused.push(e.to_string()),
                        },
                        |e| rejected.push(e.to_string()),
                    );
                    for e in refused.into_iter().chain(rejected) {
                        health.add("remote_refused", 1);
                        health.error(e);
                    }
                    publish_floors(&mut floors_out, floors, "remote_track_floors_out", health);
                    match drained {
                        Ok(n) => health.add_with_rate("remote_msgs_in", n as u64),
                        Err(e) => health.error(e),
                    }
                }
                LoopEvent::Input(0) => {
                    let mut floors = Vec::new();
                    let drained = features.drain(
                        |header, slice| {
                            let n = (header.count as usize).min(slice.len());
                            server.on_features(header, &slice[..n]);
                            let tracks = evsbox_mapserver::dynamic_map::track_floors(&slice[..n]);
                            if !tracks.is_empty() {
                                floors.push((header.frame_id, header.t_us, tracks));
                            }
                        },
                        |e| health.error(e),
                    );
                    publish_floors(&mut floors_out, floors, "track_floors_out", health);
                    match drained {
                        Ok(n) => health.add_with_rate("feature_msgs_in", n as u64),
                        Err(e) => health.error(e),
                    }
                }
                LoopEvent::Input(_) | LoopEvent::Tick => {
                    let _ = wakeup.try_wait(|_| {});
                    // Serve every waiting request; the tick also polls in case a wake-up was lost.
                    loop {
                        let request = match rpc_server.receive() {
                            Ok(Some(r)) => r,
                            Ok(None) => break,
                            Err(e) => {
                                health.error(format!("snapshot receive: {e:?}"));
                                break;
                            }
                        };
                        if let Err(e) = request
                            .payload()
                            .header
                            .check(MessageKind::MapSnapshotRequest)
                        {
                            health.error(e);
                            continue;
                        }
                        let started = Instant::now();
                        let (reply, points) = server.answer(request.payload());
                        let sent = request.loan_slice_uninit(points.len()).map(|mut r| {
                            *r.user_header_mut() = reply;
                            r.write_from_fn(|i| points[i])
                        });
                        match sent.map(|r| r.send()) {
                            Ok(Ok(())) => {
                                health.add_with_rate("snapshots", 1);
                                health.gauge("snapshot_us", started.elapsed().as_secs_f64() * 1e6);
                            }
                            Ok(Err(e)) => health.error(format!("snapshot send: {e:?}")),
                            Err(e) => health.error(format!("snapshot loan: {e:?}")),
                        }
                    }
                }
                LoopEvent::Timer(0) => {
                    let now = wall_clock_ns();
                    server.expire(now);
                    let boxes = server.remote_boxes(now);
                    health.set_counter(
                        "remote_boxes",
                        boxes.iter().filter(|b| !b.silent).count() as u64,
                    );
                    health.set_counter(
                        "remote_silent",
                        boxes.iter().filter(|b| b.silent).count() as u64,
                    );
                    health
                        .set_counter("remote_points", boxes.iter().map(|b| b.points as u64).sum());
                    if !boxes.is_empty() {
                        // The venue first: the note is cut at its capacity.
                        health.note(&format!("{}; {static_note}", venue_summary(&boxes)));
                    }
                    let (counts, memory) = server.layers();
                    health.set_counter("static_points", server.static_points() as u64);
                    health.set_counter("dynamic_points", counts.dynamic as u64);
                    health.set_counter("scene_update_points", counts.scene_update as u64);
                    health.set_counter("downweighted_static", counts.downweighted as u64);
                    health.set_counter("evicted", counts.evicted);
                    health.gauge("layers_mib", memory as f64 / (1 << 20) as f64);
                    if server.dynamic_version() != announced {
                        announced = server.dynamic_version();
                        if let Err(e) = announce(&mut versions, &server) {
                            health.error(e);
                        }
                    }
                }
                LoopEvent::Timer(1) => {
                    if let Err(e) = server.persist() {
                        health.error(format!("saving the dynamic layers: {e}"));
                    }
                }
                LoopEvent::Timer(_) => {
                    let Some(store) = &store else { return };
                    // A refresh or a rollback made another version current: serve it.
                    match server.follow_store(store, Path::new(&config.shared_dir), &domain) {
                        StorePoll::Unchanged => {}
                        StorePoll::Switched { from, to } => {
                            tracing::info!(
                                from,
                                to,
                                points = server.static_points(),
                                "static map version switched"
                            );
                            health.add("map_switches", 1);
                            health.set_counter("static_points", server.static_points() as u64);
                            static_note = server.static_note();
                            health.note(&static_note);
                            if let Err(e) = announce(&mut versions, &server) {
                                health.error(e);
                            }
                        }
                        StorePoll::Refused { version, why } => health.error(format!(
                            "map store version {version} not served: {why}; v{} stays",
                            server.static_version()
                        )),
                        StorePoll::StoreError(why) => health.error(format!("map store: {why}")),
                    }
                }
            }
        },
    )?;
    if let Err(e) = server.persist() {
        tracing::error!(error = %e, "saving the dynamic layers at stop");
    }
    tracing::info!(?stop, "mapserver stopped");
    Ok(())
}
