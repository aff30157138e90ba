//! Promise (issue #22): two people walking side by side, in step, move alike up to a rigid
//! transform, so the phone one of them holds could be either's: through the real mapserver
//! and optimizer, its query's association is refused as ambiguous, and the photo is answered
//! from the map alone, at the pose a query without motion gets. Once the two part, the
//! holder is told apart.

use evsbox_e2e::{
    assert_answered_by_the_map_alone, assert_holder, first_phone_query, motion_request,
    office_optimizer, publish_walkers, OfficeOptimizer, OptimizerClient,
};
use evsbox_schemas::prelude::*;

const FRAMES: u64 = 300; // 10 s at 30 Hz
const FRAME_US: u64 = 33_333;

/// The walk the two share: a curve with a shape of its own.
fn curve(t: f64) -> (f64, f64) {
    (1.0 + t * 0.5, 2.0 + (t * 0.9).sin() * 1.2)
}

#[test]
fn a_phone_held_by_one_of_two_people_in_step_is_nobodys_until_they_part() {
    let OfficeOptimizer {
        dataset,
        domain,
        node,
        dir: _dir,
    } = office_optimizer("sidebyside");
    // Track 51 walks the curve; track 52 a metre to its side, in step, for the first 10 s.
    publish_walkers(&domain, &node, 0, FRAMES, &|t| {
        let (x, y) = curve(t);
        vec![(51, x, y), (52, x, y + 1.0)]
    });

    let optimizer = OptimizerClient::open(&node);
    let (colmap, gray) = first_phone_query(&dataset);
    // The phone walks the curve, in an odometry frame of its own (offset, not turned).
    let held = |t: f64| {
        let (x, y) = curve(t);
        (x - 4.0, y + 2.0)
    };
    let t_us = (FRAMES - 1) * FRAME_US;
    let reply = optimizer.ask(motion_request(1, t_us, &colmap, Some(&held)), &gray);
    assert_holder(&reply, HolderStatus::Refused);
    let reason = reply.holder.reason.as_str();
    assert!(
        reason.contains("ambiguous") && reason.contains("51") && reason.contains("52"),
        "{reason}"
    );
    let alone = optimizer.ask(motion_request(2, t_us, &colmap, None), &gray);
    assert_answered_by_the_map_alone(&reply, &alone);

    // Over the next 10 s track 52 turns off on a path of its own: the holder is 51 again.
    publish_walkers(&domain, &node, FRAMES, FRAMES, &|t| {
        let (x, y) = curve(t);
        let apart = t - 10.0;
        vec![(51, x, y), (52, x - apart * 0.6, y + 1.0 + apart * 0.5)]
    });
    let t_us = (2 * FRAMES - 1) * FRAME_US;
    let reply = optimizer.ask(motion_request(3, t_us, &colmap, Some(&held)), &gray);
    assert_holder(&reply, HolderStatus::Associated);
    assert_eq!(reply.holder.track_id, 51);
}
