//! Promise: a synthetic session with walking people, replayed through the real daemons
//! (capture → preprocess → tracker → depth → mapserver over iceoryx2), gives DynamicFeatures
//! that lie on the people: most features are within 0.5 m of where the RGB ray through them
//! meets a person's true 3D box, each carries a covariance elongated along the box camera's
//! viewing ray, and the mapserver takes them into its dynamic layer. With view normalization
//! on, depth also sends each placed person's crop: within its size bound, decodable by the
//! optimizer's own code, and its camera sees the true person inside it.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use evsbox_e2e::{evsbox_ok, metric, wait_until, Domain, PATIENCE};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, Inbox};
use evsbox_schemas::prelude::*;
use evsbox_sim::solid::{Solid, SolidKind};
use evsbox_sim::texture::Texture;
use nalgebra::{Point3, Vector3};

/// Every person's true box per frame, from gt/objects.csv.
fn people(path: &std::path::Path) -> HashMap<u64, Vec<Solid>> {
    let mut out: HashMap<u64, Vec<Solid>> = HashMap::new();
    for line in std::fs::read_to_string(path).unwrap().lines().skip(1) {
        let f: Vec<f64> = line
            .split(',')
            .take(11)
            .enumerate()
            .filter(|(i, _)| *i != 3)
            .map(|(_, v)| v.parse().unwrap())
            .collect();
        out.entry(f[0] as u64).or_default().push(Solid {
            id: f[2] as u32,
            kind: SolidKind::Person,
            center: [f[3], f[4], f[5]],
            half_extents: [f[6], f[7], f[8]],
            yaw_rad: f[9],
            texture: Texture::plain([0.5; 3]),
        });
    }
    out
}

#[test]
fn dynamic_features_lie_on_the_walking_people() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("concourse");
    evsbox_ok(&[
        "sim",
        "--scene",
        "concourse",
        "--sessions",
        "week1",
        "--duration",
        "3",
        "--reference-images",
        "1",
        "--out",
        dataset.to_str().unwrap(),
    ]);
    let session = dataset.join("sessions/week1");
    let mut domain = Domain::new("dynamic");
    let config = domain.config_file(
        "dynamic.toml",
        &format!(
            "[capture]\nevent_source = \"raw-replay\"\nreplay_file = \"{}\"\nwidth = 320\nheight = 180\nrgb_source = \"folder\"\nrgb_folder = \"{}\"\n[depth]\ncalibration_dir = \"{}\"\n[features]\nbackend = \"orb\"\n[optimizer]\nview_normalization = true\n",
            session.join("events.raw").display(),
            session.join("rgb").display(),
            dataset.join("calibration").display(),
        ),
    );
    let config_arg = config.to_str().unwrap();
    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let node = create_node(&EvsboxConfig::defaults().unwrap(), "e2e-dynamic-reader").unwrap();
    let features: Inbox<DynamicFeature, DynamicFeaturesHeader> =
        Inbox::open(&node, &DYNAMIC_FEATURES).unwrap();
    let crops_in: Inbox<u8, ObjectCropsHeader> = Inbox::open(&node, &OBJECT_CROPS).unwrap();
    for daemon in ["mapserver", "depth", "tracker", "preprocess"] {
        domain.spawn_daemon(daemon, &["--config", config_arg]);
    }
    assert!(wait_until(PATIENCE, || {
        ["mapserver", "depth", "tracker", "preprocess"]
            .iter()
            .all(|d| domain.status_of(d)["alive"] == true)
    }));
    domain.spawn_daemon("capture", &["--config", config_arg]);

    let truth = people(&session.join("gt/objects.csv"));
    let calibration = evsbox_depth::load_calibration(&dataset.join("calibration")).unwrap();
    let centre = Point3::from(calibration.world_from_rgb().translation.vector);
    let mut errors = Vec::new();
    let mut off_people = 0usize;
    let mut elongated = 0usize;
    let mut frames = std::collections::BTreeSet::new();
    // (crops, those whose camera sees the nearest true person's centre inside the crop)
    let (mut crops, mut crops_on_people) = (0usize, 0usize);
    let deadline = Instant::now() + PATIENCE;
    while frames.len() < 40 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
        crops_in
            .drain(
                |header, payload| {
                    let (got, errors) = evsbox_optimizer::crops::decode(header, payload);
                    assert!(errors.is_empty(), "{errors:?}");
                    assert_eq!(got.len(), header.count as usize);
                    let people = truth
                        .get(&header.frame_id)
                        .map(Vec::as_slice)
                        .unwrap_or(&[]);
                    for crop in got {
                        crops += 1;
                        let (w, h) = (crop.camera.width, crop.camera.height);
                        assert!(w as usize * h as usize <= MAX_CROP_PIXELS, "{w} × {h}");
                        let Some(person) = people.iter().min_by(|a, b| {
                            let d = |s: &&Solid| (Point3::from(s.center) - crop.centre).norm();
                            d(a).total_cmp(&d(b))
                        }) else {
                            continue;
                        };
                        let seen = crop.camera.project(
                            &(crop.world_from_camera.inverse() * Point3::from(person.center)),
                        );
                        if seen.is_some_and(|p| {
                            p.x >= 0.0 && p.y >= 0.0 && p.x < w as f64 && p.y < h as f64
                        }) {
                            crops_on_people += 1;
                        }
                    }
                },
                |e| panic!("{e}"),
            )
            .unwrap();
        features
            .drain(
                |header, list| {
                    assert_eq!(header.count as usize, list.len());
                    assert_eq!(header.descriptor_kind, 1, "ORB configured");
                    frames.insert(header.frame_id);
                    let people = truth
                        .get(&header.frame_id)
                        .map(Vec::as_slice)
                        .unwrap_or(&[]);
                    for f in list {
                        let p = Point3::from(f.position);
                        let direction: Vector3<f64> = (p - centre).normalize();
                        match people
                            .iter()
                            .filter_map(|s| s.intersect(&centre, &direction, 1e-3, 1e3))
                            .min_by(|a, b| a.t.total_cmp(&b.t))
                        {
                            Some(hit) => errors.push((centre + direction * hit.t - p).norm()),
                            None => off_people += 1,
                        }
                        let c = evsbox_vision::depth::from_upper_triangle(&f.covariance);
                        let along = (direction.transpose() * c * direction)[0];
                        if along > 0.8 * c.trace() {
                            elongated += 1;
                        }
                    }
                },
                |e| panic!("{e}"),
            )
            .unwrap();
    }
    let status = domain.status();
    assert!(
        frames.len() >= 40,
        "features of {} frames: {status:?}",
        frames.len()
    );
    let total = errors.len() + off_people;
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    eprintln!(
        "{total} dynamic features over {} frames: median error {median:.3} m, {off_people} on no person, {elongated} elongated along the ray",
        frames.len()
    );
    assert!(median < 0.5, "median 3D error {median:.3} m");
    assert!(
        off_people * 3 < total,
        "{off_people} of {total} on no person"
    );
    assert_eq!(
        elongated, total,
        "every covariance is elongated along the viewing ray"
    );
    assert!(
        wait_until(PATIENCE, || {
            metric(&domain.status_of("mapserver"), "feature_msgs_in") > 0.0
                && metric(&domain.status_of("mapserver"), "dynamic_points") > 0.0
        }),
        "mapserver: {:?}",
        domain.status_of("mapserver")
    );
    let depth = domain.status_of("depth");
    assert!(metric(&depth, "boxes_with_depth") > 0.0, "{depth}");
    eprintln!("{crops} object crops, {crops_on_people} of them around a true person's centre");
    assert!(crops >= 20, "{crops} object crops: {depth}");
    assert!(
        crops_on_people * 10 >= crops * 8,
        "{crops_on_people} of {crops} crops around a true person's centre"
    );
}
