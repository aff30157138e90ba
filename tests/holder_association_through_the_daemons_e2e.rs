//! Promise (issue #22): the box's dynamic features of people walking reach
//! the mapserver, which publishes where each tracked person stands; a phone query that
//! carries its VIO path is answered by the optimizer with the track holding the phone — the
//! track whose floor path the phone's path is, up to the yaw and offset of the phone's own
//! odometry frame, which the answer gives — and a path nobody walked is refused with the
//! reason. The holder's track refuses a map pose it rules out, and places a query the map
//! cannot place. A query without motion gets no holder. All over iceoryx2 between the real
//! daemons.

use std::time::Duration;

use evsbox_dataset::layout::{read_poses, ColmapCamera};
use evsbox_e2e::{
    metric, shared_office_with_map, start_mapserver_and_optimizer, wait_until, Domain,
    OptimizerClient, PATIENCE,
};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, Outbox};
use evsbox_schemas::prelude::*;
use evsbox_static_map::build::load_rgb;
use evsbox_vision::features::rgb_to_gray;

/// Person `k`'s floor position at `t` s: each walks a curve of their own.
fn walker(k: u64, t: f64) -> (f64, f64) {
    let k = k as f64;
    (
        1.0 + k * 2.5 + t * 0.4,
        2.0 + (t * (0.6 + 0.35 * k)).sin() * (0.8 + 0.4 * k),
    )
}

const FRAMES: u64 = 300; // 10 s at 30 Hz
const FRAME_US: u64 = 33_333;

#[test]
fn a_query_with_motion_is_told_which_tracked_person_holds_the_phone() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, map) = shared_office_with_map(4.0);
    let mut domain = Domain::new("holder");
    start_mapserver_and_optimizer(&mut domain, dir.path(), &map);
    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let node = create_node(&EvsboxConfig::defaults().unwrap(), "e2e-holder").unwrap();

    // What the depth stage would publish: three people, a dozen features each, 10 s.
    let mut features_out: Outbox<DynamicFeature, DynamicFeaturesHeader> =
        Outbox::open(&node, &DYNAMIC_FEATURES).unwrap();
    for frame in 0..FRAMES {
        let t = frame as f64 * FRAME_US as f64 / 1e6;
        let mut features = Vec::new();
        for k in 0..3u64 {
            let (x, y) = walker(k, t);
            for j in 0..12 {
                // Spread over the person's body (the median is their position).
                let (dx, dy) = ((j % 3) as f64 * 0.1 - 0.1, (j / 3) as f64 * 0.05 - 0.075);
                features.push(DynamicFeature {
                    track_id: 40 + k,
                    position: [x + dx, y + dy, 0.3 + 0.1 * j as f64],
                    covariance: [0.01, 0.0, 0.0, 0.01, 0.0, 0.04],
                    pixel: [100.0, 100.0],
                    descriptor_len: 32,
                    descriptor_kind: 1,
                    ..DynamicFeature::default()
                });
            }
        }
        let mut header = DynamicFeaturesHeader::zeroed();
        header.frame_id = frame + 1;
        header.t_us = frame * FRAME_US;
        header.count = features.len() as u32;
        header.descriptor_kind = 1;
        features_out.send_copy(header, &features).unwrap();
        // At the camera's pace, faster: the mapserver's queue holds 8 frames.
        std::thread::sleep(Duration::from_millis(4));
    }
    assert!(
        wait_until(PATIENCE, || metric(
            &domain.status_of("mapserver"),
            "track_floors_out"
        ) >= (3 * (FRAMES - 20)) as f64),
        "{}",
        domain.status_of("mapserver")
    );

    let optimizer = OptimizerClient::open(&node);
    let ask = |header: LocalizeRequestHeader, pixels: &[u8]| optimizer.ask(header, pixels);
    let phone = dataset.join("sessions/week1/phone");
    let colmap: ColmapCamera =
        serde_json::from_str(&std::fs::read_to_string(phone.join("camera.json")).unwrap()).unwrap();
    let query = &read_poses(&phone.join("queries.csv")).unwrap()[0];
    let (w, h, rgb) = load_rgb(&phone.join(&query.name)).unwrap();
    let gray = rgb_to_gray(&rgb);
    let request = |id: u64, motion: &dyn Fn(f64) -> (f64, f64)| {
        let mut header = LocalizeRequestHeader::zeroed();
        header.query_id = id;
        header.t_us = (FRAMES - 1) * FRAME_US;
        header.camera.model = 4;
        header.camera.width = w;
        header.camera.height = h;
        header.camera.param_count = 8;
        header.camera.params[..8].copy_from_slice(&colmap.params);
        header.method = 1;
        // 8 s of VIO at 10 Hz, ending at the query.
        for i in 0..80 {
            let t_us = header.t_us - (79 - i) * 100_000;
            let (u, v) = motion(t_us as f64 / 1e6);
            let sample = &mut header.motion.samples[i as usize];
            sample.t_us = t_us;
            // ARKit axes: floor (x, −z), y up.
            sample.position = [u, 1.45, -v];
            sample.orientation = [1.0, 0.0, 0.0, 0.0];
        }
        header.motion.count = if id == 3 { 0 } else { 80 };
        header
    };
    // The phone held by person 1, in an odometry frame turned 40° and offset: odometry floor
    // = R(−40°)·(map floor − (3, −1)).
    let yaw = 40f64.to_radians();
    let held = |t: f64| {
        let (x, y) = walker(1, t);
        let (dx, dy) = (x - 3.0, y + 1.0);
        (
            yaw.cos() * dx + yaw.sin() * dy,
            -yaw.sin() * dx + yaw.cos() * dy,
        )
    };
    let reply = ask(request(1, &held), &gray);
    let holder = reply.holder;
    assert_eq!(
        holder.status,
        HolderStatus::Associated as u32,
        "{}",
        holder.reason.as_str()
    );
    assert_eq!(holder.track_id, 41);
    assert!(
        (holder.yaw_rad - yaw).abs() < 2f64.to_radians(),
        "yaw {:.2}°",
        holder.yaw_rad.to_degrees()
    );
    let (x, y) = walker(1, (FRAMES - 1) as f64 * FRAME_US as f64 / 1e6);
    assert!(
        (holder.floor[0] - x).hypot(holder.floor[1] - y) < 0.1,
        "{:?} against ({x:.2}, {y:.2})",
        holder.floor
    );
    // The map's pose of this photo (the office's real one) is nowhere near person 1, who
    // this test says holds the phone: the track rules it out, and the query is refused (one
    // of the two is wrong), never given either pose.
    assert_eq!(
        reply.status,
        LocalizeStatus::NotLocalized as u32,
        "{}",
        reply.reason.as_str()
    );
    let reason = reply.reason.as_str();
    assert!(reason.contains("from the box's track 41"), "{reason}");
    assert_eq!(reply.position, [0.0; 3]);
    // A blank image the map cannot place at all: with `holder_use = "place"` (the default)
    // the track places it, at its floor position and a phone's height, with its accuracy.
    let blank = vec![128u8; gray.len()];
    let reply = ask(request(4, &held), &blank);
    assert_eq!(
        reply.status,
        LocalizeStatus::Localized as u32,
        "{}",
        reply.reason.as_str()
    );
    let reason = reply.reason.as_str();
    assert!(
        reason.starts_with("placed by the box's track 41"),
        "{reason}"
    );
    assert_eq!(reply.winner, FusionWinner::HolderTrack as u32);
    assert!(
        (reply.position[0] - x).hypot(reply.position[1] - y) < 0.1 && reply.position[2] == 1.3,
        "{:?}",
        reply.position
    );
    assert!(reply.accuracy_position_m >= 0.4);
    // A path nobody walked (its holder unseen by the box): refused, saying why.
    let nobody = |t: f64| (t * 0.9, (t * 2.7).cos() * 1.5);
    let unseen = ask(request(2, &nobody), &gray);
    assert_eq!(unseen.holder.status, HolderStatus::Refused as u32);
    assert!(
        unseen.holder.reason.as_str().contains("no track moved"),
        "{}",
        unseen.holder.reason.as_str()
    );
    // No motion, no holder.
    let alone = ask(request(3, &held), &gray);
    assert_eq!(alone.holder.status, HolderStatus::NotAsked as u32);
    // The unseen holder's query is answered from the map alone, exactly as one without
    // motion: the photo is localized, at the same pose.
    assert_eq!(
        alone.status,
        LocalizeStatus::Localized as u32,
        "{}",
        alone.reason.as_str()
    );
    assert_eq!(unseen.status, alone.status, "{}", unseen.reason.as_str());
    assert_eq!(unseen.position, alone.position);
    assert_eq!(unseen.winner, alone.winner);
    // The counters reach the status with the optimizer's next heartbeat, not with its reply.
    let counted = |s: &serde_json::Value| {
        (
            metric(s, "holder_associated"),
            metric(s, "holder_refused"),
            metric(s, "tracks_followed"),
        )
    };
    wait_until(PATIENCE, || {
        let s = domain.status_of("optimizer");
        counted(&s) == (2.0, 1.0, 3.0) && metric(&s, "placed_by_track") == 1.0
    });
    let optimizer = domain.status_of("optimizer");
    assert_eq!(counted(&optimizer), (2.0, 1.0, 3.0), "{optimizer}");
    assert_eq!(metric(&optimizer, "placed_by_track"), 1.0, "{optimizer}");
    assert_eq!(
        metric(&optimizer, "unplaced_with_track"),
        1.0,
        "{optimizer}"
    );
    assert_eq!(metric(&optimizer, "refused_by_track"), 1.0, "{optimizer}");
}
