//! Promise: the mapserver daemon verifies a static map file, shares it in shared memory and
//! names the shared copy in its snapshot replies (the reader maps it and finds the same
//! points); it answers "global map at t" with the dynamic features published on DynamicFeatures
//! that are alive at t; a corrupt map file leaves it serving the dynamic layers with the error
//! in its heartbeat; and after SIGTERM and a restart the dynamic layers are back.

use std::time::{Duration, Instant};

use evsbox_e2e::{wait_until, Domain, PATIENCE};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, Outbox};
use evsbox_runtime::rpc;
use evsbox_schemas::prelude::*;
use evsbox_static_map::{format, model::Point, MappedMap, StaticMap};
use nix::sys::signal::Signal;

fn static_map(points: usize) -> StaticMap {
    let mut map = StaticMap::empty();
    map.version = 77;
    for i in 0..points {
        map.points.push(Point {
            id: i as u64 + 1,
            xyz: [i as f64 * 0.01, 1.0, 2.0],
            rgb: [1, 2, 3],
            error: 0.3,
            track: vec![],
        });
    }
    map
}

/// Sends a snapshot request and waits for the reply.
fn snapshot(
    client: &iceoryx2::port::client::Client<
        iceoryx2::service::ipc::Service,
        MapSnapshotRequest,
        (),
        [MapPoint],
        MapSnapshotDescriptor,
    >,
    notifier: &iceoryx2::port::notifier::Notifier<iceoryx2::service::ipc::Service>,
    t_us: u64,
) -> Option<(MapSnapshotDescriptor, Vec<MapPoint>)> {
    let mut request = MapSnapshotRequest::zeroed();
    request.query_id = t_us;
    request.t_us = t_us;
    request.layers = 7;
    request.max_points = 1000;
    let pending = client.send_copy(request).ok()?;
    let _ = notifier.notify();
    // A lost request is retried by the callers' waits: give up on this one well before them.
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        if let Ok(Some(response)) = pending.receive() {
            return Some((*response.user_header(), response.payload().to_vec()));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    None
}

#[test]
fn mapserver_shares_the_static_map_and_serves_dynamic_layers() {
    let mut domain = Domain::new("mapserver");
    let dir = tempfile::tempdir().unwrap();
    let map_path = dir.path().join("venue.evsmap");
    format::write(&static_map(5000), &map_path).unwrap();
    let shm = dir.path().join("shm");
    let state = dir.path().join("state");
    std::fs::create_dir_all(&shm).unwrap();
    let config = domain.config_file(
        "mapserver.toml",
        &format!(
            "[mapserver]\nstatic_map = {:?}\nshared_dir = {:?}\nstate_dir = {:?}\nshort_term_s = 1.0\nlong_term_s = 60.0\n",
            map_path.display().to_string(),
            shm.display().to_string(),
            state.display().to_string()
        ),
    );
    let config_arg = config.to_str().unwrap();
    let server = domain.spawn_daemon("mapserver", &["--config", config_arg]);
    assert!(wait_until(PATIENCE, || domain.status_of("mapserver")
        ["alive"]
        == true));

    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let node = create_node(&EvsboxConfig::defaults().unwrap(), "e2e-map-reader").unwrap();
    let mut features: Outbox<DynamicFeature, DynamicFeaturesHeader> =
        Outbox::open(&node, &DYNAMIC_FEATURES).unwrap();
    let service = rpc::open_map_snapshot(&node).unwrap();
    let client = service.client_builder().create().unwrap();
    let notifier = rpc::open_wakeup(&node, &MAP_SNAPSHOT)
        .unwrap()
        .notifier_builder()
        .create()
        .unwrap();

    let (reply, points) = snapshot(&client, &notifier, 0).expect("snapshot reply");
    assert_eq!(
        (reply.status, reply.static_map_version, reply.static_points),
        (0, 77, 5000)
    );
    assert!(points.is_empty());
    let shared = std::path::PathBuf::from(reply.static_map_path.as_str());
    assert!(shared.starts_with(&shm), "{}", shared.display());
    let mapped = MappedMap::open(&shared, true).unwrap();
    assert_eq!(mapped.points().len(), 5000);
    assert_eq!(mapped.points()[4999].xyz, [49.99, 1.0, 2.0]);

    // Two frames of dynamic features, 0.5 s apart.
    for (t_us, track) in [(10_000_000u64, 1u64), (10_500_000, 2)] {
        let mut header = DynamicFeaturesHeader::zeroed();
        header.t_us = t_us;
        header.count = 3;
        let f = DynamicFeature {
            track_id: track,
            position: [1.0, 2.0, 0.5],
            ..Default::default()
        };
        features.send_copy(header, &[f, f, f]).unwrap();
    }
    let alive_at = |t: u64| -> Option<Vec<u64>> {
        let (reply, points) = snapshot(&client, &notifier, t)?;
        assert_eq!(reply.dynamic_points as usize, points.len());
        Some(points.iter().map(|p| p.track_id).collect())
    };
    assert!(
        wait_until(PATIENCE, || alive_at(10_600_000)
            .is_some_and(|t| t.len() == 6)),
        "both frames alive at 10.6 s"
    );
    assert_eq!(
        alive_at(11_200_000).unwrap(),
        vec![2, 2, 2],
        "the first frame expired at 11.0 s"
    );
    assert!(
        alive_at(9_000_000).unwrap().is_empty(),
        "nothing was seen before 10 s"
    );

    // SIGTERM saves the layers; the restarted daemon has them.
    assert_eq!(
        domain.signal_and_wait(server, Signal::SIGTERM, Duration::from_secs(5)),
        Some(0)
    );
    assert!(
        state.read_dir().unwrap().count() >= 1,
        "no state file written"
    );
    // A corrupt map file: the daemon still starts, says why, and serves the restored layers.
    let mut bytes = std::fs::read(&map_path).unwrap();
    let n = bytes.len();
    bytes[n - 100] ^= 0xFF;
    std::fs::write(&map_path, bytes).unwrap();
    domain.spawn_daemon("mapserver", &["--config", config_arg]);
    assert!(
        wait_until(PATIENCE, || {
            let s = domain.status_of("mapserver");
            s["alive"] == true
                && s["last_error"]
                    .as_str()
                    .is_some_and(|e| e.contains("checksum"))
        }),
        "{:?}",
        domain.status_of("mapserver")
    );
    let (reply, points) = snapshot(&client, &notifier, 10_600_000).expect("reply after restart");
    assert_eq!(reply.status, 1, "no static map after the corrupt file");
    assert_eq!(points.len(), 6, "dynamic layers restored");
}
