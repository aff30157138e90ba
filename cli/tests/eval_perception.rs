//! Promise: `evsbox eval perception` scores the classical tracker on a synthetic session with
//! walking people against the ground truth.
//!
//! Where it stands (issue #8 is open): people who overlap in the image merge into one blob;
//! splitting a blob by the predicted boxes of the confirmed tracks inside it raised recall from
//! 0.25 to 0.56 in the crowded office, at a precision of 0.33 (split boxes often overlap their
//! person by less than IoU 0.5, so they count as a miss and a false positive), 5 id switches.
//! The bounds below hold that level so that a regression shows; issue #8's target is recall
//! ≥ 0.8, which needs better splitting (per-pixel assignment, motion direction) and the RGB
//! check.

use evsbox_cli::eval::evaluate;
use evsbox_sim::dataset::{generate, parse_sessions, Quality, SimOptions};
use evsbox_sim::venue::ScenePreset;
use evsbox_tracker::detect::DetectorConfig;
use evsbox_tracker::tracking::TrackingConfig;

#[test]
fn classical_tracker_finds_the_walking_people() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("office");
    generate(
        &SimOptions {
            scene: ScenePreset::Office,
            sessions: parse_sessions("week1").unwrap(),
            out: out.clone(),
            seed: 9,
            quality: Quality::Fast,
            duration_s: Some(3.0),
            reference_images: Some(1),
            force: false,
        },
        &mut |_, _, _| {},
    )
    .unwrap();
    let report = evaluate(&out, &DetectorConfig::default(), &TrackingConfig::default()).unwrap();
    let s = &report.sessions[0];
    eprintln!("{}", evsbox_cli::eval::render(&report));
    assert!(
        s.true_positives + s.false_negatives > 100,
        "too few ground-truth boxes: {s:?}"
    );
    assert!(report.recall >= 0.45, "recall {:.3}", report.recall);
    assert!(
        report.precision >= 0.25,
        "precision {:.3}",
        report.precision
    );
    assert!(report.dynamic_point_error.contains("issue #8"));
}
