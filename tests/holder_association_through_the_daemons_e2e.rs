//! Promise (issue #22): the box's dynamic features of people walking reach
//! the mapserver, which publishes where each tracked person stands; a phone query that
//! carries its VIO path is answered by the optimizer with the track holding the phone — the
//! track whose floor path the phone's path is, up to the yaw and offset of the phone's own
//! odometry frame, which the answer gives — and a path nobody walked is refused with the
//! reason. The holder's track refuses a map pose it rules out, and places a query the map
//! cannot place. A query without motion gets no holder. All over iceoryx2 between the real
//! daemons.

use evsbox_e2e::{
    assert_answered_by_the_map_alone, first_phone_query, metric, motion_request, office_optimizer,
    publish_walkers, wait_until, OfficeOptimizer, OptimizerClient, PATIENCE,
};
use evsbox_schemas::prelude::*;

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
    let OfficeOptimizer {
        dataset,
        domain,
        node,
        dir: _dir,
    } = office_optimizer("holder");

    // What the depth stage would publish: three people, a dozen features each, 10 s.
    publish_walkers(&domain, &node, 0, FRAMES, &|t| {
        (0..3u64)
            .map(|k| {
                let (x, y) = walker(k, t);
                (40 + k, x, y)
            })
            .collect()
    });

    let optimizer = OptimizerClient::open(&node);
    let ask = |header: LocalizeRequestHeader, pixels: &[u8]| optimizer.ask(header, pixels);
    let (colmap, gray) = first_phone_query(&dataset);
    let t_us = (FRAMES - 1) * FRAME_US;
    let request = |id: u64, motion: &dyn Fn(f64) -> (f64, f64)| {
        motion_request(id, t_us, &colmap, (id != 3).then_some(motion))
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
    // The unseen holder's query is answered from the map alone, exactly as one without
    // motion: the photo is localized, at the same pose.
    assert_answered_by_the_map_alone(&unseen, &alone);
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
