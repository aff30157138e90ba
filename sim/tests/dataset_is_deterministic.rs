//! Promise: the same options and seed give the same dataset byte for byte; another seed gives
//! another world; an existing dataset is never overwritten without `force`, and a failed run
//! leaves nothing behind.

use std::collections::BTreeMap;
use std::path::Path;

use evsbox_sim::dataset::{generate, parse_sessions, SimError, SimOptions};
use evsbox_sim::venue::ScenePreset;

fn options(out: &Path, seed: u64) -> SimOptions {
    SimOptions {
        duration_s: Some(0.4),
        reference_images: Some(2),
        ..SimOptions::new(
            ScenePreset::Atrium,
            parse_sessions("week1,month3").unwrap(),
            out.to_path_buf(),
            seed,
        )
    }
}

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let rel = path.strip_prefix(dir).unwrap().display().to_string();
                out.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_other_seed_other_world() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    generate(&options(&a, 11), &mut |_, _, _| {}).unwrap();
    generate(&options(&b, 11), &mut |_, _, _| {}).unwrap();
    generate(&options(&c, 12), &mut |_, _, _| {}).unwrap();
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert!(fa.contains_key("dataset.json") && fa.contains_key("sessions/month3/events.raw"));
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (name, bytes) in &fa {
        assert!(
            bytes == &fb[name],
            "{name} differs between two runs with one seed"
        );
    }
    assert_ne!(
        fa["sessions/week1/events.raw"],
        fc["sessions/week1/events.raw"]
    );
    assert_ne!(fa["venue.json"], fc["venue.json"]);
    // Nothing but the dataset in the parent: the partial directory was renamed away.
    let names: Vec<String> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 3, "{names:?}");
}

#[test]
fn existing_output_needs_force_and_bad_options_leave_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("d");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("precious.txt"), b"keep").unwrap();
    let err = generate(&options(&out, 1), &mut |_, _, _| {}).unwrap_err();
    assert!(matches!(err, SimError::OutputExists(_)), "{err}");
    assert!(err.to_string().contains("--force"));
    assert_eq!(std::fs::read(out.join("precious.txt")).unwrap(), b"keep");

    let mut bad = options(&tmp.path().join("e"), 1);
    bad.duration_s = Some(0.0);
    let err = generate(&bad, &mut |_, _, _| {}).unwrap_err();
    assert!(err.to_string().contains("--duration"), "{err}");
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1);

    let mut forced = options(&out, 1);
    forced.force = true;
    generate(&forced, &mut |_, _, _| {}).unwrap();
    assert!(!out.join("precious.txt").exists() && out.join("dataset.json").is_file());
}
