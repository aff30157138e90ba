//! Promise: `evsbox eval --dataset` localizes the phone queries of a synthetic session with the
//! optimizer's own code and scores them against the ground truth (equations 11–12).
//!
//! Where it stands (issue #9 is open): against the map built from the reference images, the
//! static method localizes most office queries within decimetres; the joint refinement (robust,
//! covariance-weighted) is at least as good. The phone matches few of the box's dynamic
//! features yet, so `cvpo` falls back to the static estimate; the bounds hold today's level.

use evsbox_cli::eval::{EvalSettings, ViewNormalizationMode};
use evsbox_cli::eval_localization::{
    errors, evaluate, parse_prior_sigmas, pooled_error_over_claimed,
};
use evsbox_optimizer::Method;
use evsbox_sim::dataset::{generate, parse_sessions, SimOptions};
use evsbox_sim::venue::ScenePreset;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

#[test]
fn phone_queries_are_localized_and_scored() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("office");
    generate(
        &SimOptions {
            duration_s: Some(6.0),
            // The phone's holder walks among the people the box sees (issue #22); the phone's
            // own images are the same without it.
            holder: true,
            ..SimOptions::new(
                ScenePreset::Office,
                parse_sessions("week1").unwrap(),
                out.clone(),
                1,
            )
        },
        &mut |_, _, _| {},
    )
    .unwrap();
    let methods = [Method::Static, Method::Cvpo, Method::Joint];
    let rows = evaluate(
        &out,
        None,
        &methods,
        &EvalSettings::default(),
        &Default::default(),
    )
    .unwrap();
    eprintln!("{}", evsbox_cli::eval_localization::render(&rows));
    assert_eq!(rows.len(), 3);
    let row = |m: &str| rows.iter().find(|r| r.method == m).unwrap();
    let s = row("static");
    assert_eq!(s.queries, 12);
    assert!(s.localized * 2 >= s.queries, "{s:?}");
    assert!(s.ape_m.unwrap() < 0.3, "{s:?}");
    assert!(s.aoe_deg.unwrap() < 5.0, "{s:?}");
    let j = row("joint");
    assert!(
        j.ape_m.unwrap() <= s.ape_m.unwrap() + 0.01,
        "{j:?} vs {s:?}"
    );

    // With the queries' drifting priors (σ 0.3 m, 3°), every right answer of this daytime
    // session is admitted: a prior read in the wrong convention, or a gate too tight, would
    // refuse them.
    let with_prior = EvalSettings {
        prior: Some(parse_prior_sigmas("0.3,3").unwrap()),
        ..EvalSettings::default()
    };
    let static_only = [Method::Static];
    let gated = evaluate(&out, None, &static_only, &with_prior, &Default::default()).unwrap();
    assert!(gated[0].localized >= s.localized, "{:?} vs {s:?}", gated[0]);
    assert!(
        gated[0].ape_m.unwrap() <= s.ape_m.unwrap() + 1e-9,
        "{:?}",
        gated[0]
    );
    // joint+box: every query carries its motion and is answered as the optimizer answers it.
    // However many the box can associate (this short session: none today, the holder's
    // track is not whole for 80 % of a motion window), it never takes someone else for the
    // holder, and answers at least the queries joint does, as well.
    let with_motion = EvalSettings {
        motion: true,
        ..EvalSettings::default()
    };
    let rows = evaluate(
        &out,
        None,
        &[Method::Joint],
        &with_motion,
        &Default::default(),
    )
    .unwrap();
    eprintln!("{}", evsbox_cli::eval_localization::render(&rows));
    let joint = rows.iter().find(|r| r.method == "joint").unwrap();
    let boxed = rows.iter().find(|r| r.method == "joint+box").unwrap();
    let holder = boxed.holder.as_ref().unwrap();
    assert_eq!(boxed.queries, joint.queries);
    assert!(
        holder.associated + holder.refused <= boxed.queries,
        "{holder:?}"
    );
    assert_eq!(holder.wrong_associations, 0, "{holder:?}");
    assert!(boxed.localized >= joint.localized, "{boxed:?} vs {joint:?}");
    assert!(
        boxed.within_half_m >= joint.within_half_m,
        "{boxed:?} vs {joint:?}"
    );
    assert!(joint.within_half_m <= joint.localized);
    for bad in ["0.3", "0,3", "a,b", "0.3,-1", "inf,3"] {
        assert!(parse_prior_sigmas(bad).is_err(), "{bad}");
    }

    // View normalization (issue #21): cvpo and joint match the box's crops of its tracked
    // people warped into the phone's view, through the optimizer's own step. It leaves
    // static alone, and where it finds no consensus of its own the answer is the one
    // without it.
    for mode in [ViewNormalizationMode::Tracked, ViewNormalizationMode::Truth] {
        let normalized = EvalSettings {
            view_normalization: mode,
            ..EvalSettings::default()
        };
        let rows = evaluate(&out, None, &methods, &normalized, &Default::default()).unwrap();
        eprintln!("{mode:?}\n{}", evsbox_cli::eval_localization::render(&rows));
        let row = |m: &str| rows.iter().find(|r| r.method == m).unwrap();
        assert_eq!(row("static").ape_m, s.ape_m, "{mode:?}");
        let c = row("cvpo");
        assert!(c.localized >= s.localized, "{mode:?} {c:?} vs {s:?}");
        assert!(
            c.within_half_m >= s.within_half_m,
            "{mode:?} {c:?} vs {s:?}"
        );
    }
}

#[test]
fn errors_follow_equations_11_and_12() {
    let truth = Isometry3::from_parts(Translation3::new(1.0, 2.0, 3.0), UnitQuaternion::identity());
    let estimate = Isometry3::from_parts(
        Translation3::new(1.3, 2.4, 3.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, 10f64.to_radians()),
    );
    let (ape, aoe) = errors(&estimate, &truth);
    assert!((ape - 0.5).abs() < 1e-12);
    assert!((aoe - 10.0).abs() < 1e-9, "{aoe}");
    // q and −q are the same rotation.
    let flipped = Isometry3::from_parts(
        estimate.translation,
        UnitQuaternion::new_unchecked(-estimate.rotation.into_inner()),
    );
    assert!((errors(&flipped, &truth).1 - 10.0).abs() < 1e-9);
}

/// Promise (issue #23): `--lifelong` runs each method on the map as built and on a living map
/// that the sessions before refresh — from the queries the optimizer's gate keeps (the
/// phone's and a visitor's) and the box's frames — through a real map store. The first
/// session has nothing to learn from, and what one session saw at one moment changes
/// nothing (a person walking past is not the venue): the second is answered by the map as
/// built too. The third is answered by a refreshed version holding what both sessions saw.
#[test]
fn the_living_map_learns_from_one_session_for_the_next() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("office");
    generate(
        &SimOptions {
            duration_s: Some(3.0),
            visitors: 1,
            ..SimOptions::new(
                ScenePreset::Office,
                parse_sessions("week1,week2:day,week3:day").unwrap(),
                out.clone(),
                2,
            )
        },
        &mut |_, _, _| {},
    )
    .unwrap();
    let settings = EvalSettings {
        lifelong: true,
        prior: Some(parse_prior_sigmas("0.3,3").unwrap()),
        ..EvalSettings::default()
    };
    let rows = evaluate(
        &out,
        None,
        &[Method::Static],
        &settings,
        &Default::default(),
    )
    .unwrap();
    eprintln!("{}", evsbox_cli::eval_localization::render(&rows));
    let row = |session: &str, map: &str| {
        rows.iter()
            .find(|r| r.session == session && r.map.as_deref() == Some(map))
            .unwrap_or_else(|| panic!("no {session} {map} row"))
    };
    assert_eq!(rows.len(), 6);
    let (frozen, living) = (row("week1", "frozen"), row("week1", "living"));
    assert_eq!(living.map_version, Some(1));
    assert_eq!(
        (frozen.ape_m, frozen.localized),
        (living.ape_m, living.localized)
    );
    assert!(frozen.localized > 0, "{frozen:?}");
    let second = row("week2", "living");
    assert_eq!(second.map_version, Some(1), "{second:?}");
    assert_eq!(second.ape_m, row("week2", "frozen").ape_m);
    // After week2 the living map is a refreshed version: what two of the phone, the visitor
    // and the box confirmed a week apart (the points' looks now; new points once three
    // views agree).
    let third = row("week3", "living");
    assert_eq!(third.map_version, Some(2), "{third:?}");
    assert!(
        third.map_points >= living.map_points,
        "{third:?} vs {living:?}"
    );
    let json = serde_json::to_value(&rows).unwrap();
    assert_eq!(json[0]["map"], "frozen");
    assert_eq!(json[1]["map"], "living");
}

/// Promise (issue #20): an answer's claimed accuracy means what it says. Over three office
/// worlds (seeds 3, 8 and 10, which the measurements in the README did not use) and two
/// sessions each, the median of true error / claimed σ over every answer lies within 0.7–1.5
/// for the static and the joint method. Before each map measured its own claims on its
/// held-out surveyed images (`evsbox_static_map::claims`), the residuals alone claimed 1.6×
/// too little (README, Maps: seeds 2–13, pooled 1.57); measured here 0.93 and 0.86.
#[test]
fn claimed_accuracy_means_what_it_says_over_three_worlds() {
    let tmp = tempfile::tempdir().unwrap();
    let mut rows = Vec::new();
    for seed in [3, 8, 10] {
        let out = tmp.path().join(format!("office{seed}"));
        generate(
            &SimOptions {
                duration_s: Some(4.0),
                ..SimOptions::new(
                    ScenePreset::Office,
                    parse_sessions("week1,month3").unwrap(),
                    out.clone(),
                    seed,
                )
            },
            &mut |_, _, _| {},
        )
        .unwrap();
        rows.extend(
            evaluate(
                &out,
                None,
                &[Method::Static, Method::Joint],
                &EvalSettings::default(),
                &Default::default(),
            )
            .unwrap(),
        );
    }
    eprintln!("{}", evsbox_cli::eval_localization::render(&rows));
    let pooled = pooled_error_over_claimed(&rows);
    assert_eq!(pooled.len(), 2, "{pooled:?}");
    for (method, ratio, answers) in pooled {
        assert!(answers >= 24, "{method}: {answers} answers of 48 queries");
        assert!(
            (0.7..=1.5).contains(&ratio),
            "{method}: true error / claimed σ median {ratio:.2} over {answers} answers"
        );
    }
}
