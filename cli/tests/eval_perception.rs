//! Promise: `evsbox eval perception` scores the classical tracker on synthetic sessions with
//! walking people against the ground truth, through the daemons' own stage code.
//!
//! Where it stands, on people drawn with head, torso, swinging arms and legs (since stop 39;
//! README, Tracker): in a venue with people spread over the floor (the concourse) the
//! classical backend finds ≥ 80 % of the people at IoU ≥ 0.5 (0.84 here) at a precision of
//! 0.60; on the one-box people of before, the same session gave 0.91 / 0.84 (both under
//! today's don't-care rule). At this test's event resolution a far person is 4–6 px wide,
//! and a box that carries a few pixels of motion trail or a limb's swing misses IoU 0.5. In a
//! small office where four people stand close to the camera and occlude each other for
//! seconds, blobs of touching people cannot be cut by event density alone: recall is 0.51
//! there at precision 0.65 (0.30 / 0.62 on one-box people: limbs that swing fire events where
//! a box's flat front did not). Both levels are held so that a regression shows.
//!
//! Dynamic points (concourse, people 8–25 m from the box): median 0.27 m (0.23 on one-box
//! people), p90 1.9 m — the tail is features of a far person merged into a near person's box
//! above the height gate, and background inside a box.

use evsbox_cli::eval::{evaluate, EvalSettings, PerceptionReport};
use evsbox_sim::dataset::{generate, parse_sessions, SimOptions};
use evsbox_sim::venue::ScenePreset;

fn score(scene: ScenePreset, sessions: &str, seed: u64) -> PerceptionReport {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("dataset");
    generate(
        &SimOptions {
            duration_s: Some(3.0),
            reference_images: Some(1),
            ..SimOptions::new(scene, parse_sessions(sessions).unwrap(), out.clone(), seed)
        },
        &mut |_, _, _| {},
    )
    .unwrap();
    let report = evaluate(&out, &EvalSettings::default()).unwrap();
    eprintln!("{scene:?}\n{}", evsbox_cli::eval::render(&report));
    for s in &report.sessions {
        assert!(
            s.true_positives + s.false_negatives > 80,
            "too few ground-truth boxes: {s:?}"
        );
    }
    report
}

#[test]
fn classical_tracker_finds_the_people_walking_through_a_concourse() {
    let report = score(ScenePreset::Concourse, "week1,month3", 1);
    assert!(report.recall >= 0.8, "recall {:.3}", report.recall);
    assert!(
        report.precision >= 0.55,
        "precision {:.3}",
        report.precision
    );
    assert!(
        report.id_switches <= 3,
        "{} id switches",
        report.id_switches
    );
    let median = report.dynamic_median_m.unwrap();
    assert!(median <= 0.29, "dynamic points' median error {median:.3} m");
}

#[test]
fn occluding_people_close_to_the_camera_stay_a_known_limit() {
    let report = score(ScenePreset::Office, "week1", 9);
    assert!(report.recall >= 0.45, "recall {:.3}", report.recall);
    assert!(report.precision >= 0.6, "precision {:.3}", report.precision);
}
