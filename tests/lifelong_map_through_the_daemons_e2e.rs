//! Promise (issue #23): the mapserver serves a lifelong map store's current version; the
//! optimizer keeps the localized queries of devices allowed to contribute as observations
//! (features and pose, no image), and no others; `evsbox map refresh` turns them into a new
//! version that the running mapserver switches to and the optimizer answers from; `evsbox map
//! diff` says what changed; `evsbox map rollback` brings the old version back, and a query
//! is answered exactly as it was before. All over iceoryx2 between the real daemons, with
//! the real commands.

use evsbox_e2e::{
    metric, motion_request, shared_office_with_map, wait_until, Domain, OptimizerClient, PATIENCE,
};
use evsbox_schemas::prelude::*;

/// A static-method request for query `k` of the office's week1 photos, from `device`.
fn request(
    k: u64,
    camera: &evsbox_dataset::layout::ColmapCamera,
    device: &str,
    contributes: bool,
) -> LocalizeRequestHeader {
    let mut header = motion_request(k, 1_000_000 + k, camera, None);
    header.client_id = evsbox_schemas::fixed_str::FixedStr::new(device);
    header.contributes = u32::from(contributes);
    header
}

fn run_json(domain: &Domain, args: &[&str]) -> serde_json::Value {
    serde_json::from_str(&domain.evsbox_ok(args)).expect("JSON on stdout")
}

#[test]
fn a_refreshed_version_is_served_and_a_rollback_answers_as_before() {
    let (dataset, map) = shared_office_with_map(4.0);
    let mut domain = Domain::new("lifelong");
    let dir = tempfile::tempdir().expect("temporary directory");
    let (store, observations, shm) = (
        dir.path().join("store"),
        dir.path().join("observations"),
        dir.path().join("shm"),
    );
    std::fs::create_dir_all(&shm).expect("shm dir");
    let s = |p: &std::path::Path| p.to_str().expect("path").to_string();
    // The operator's survey becomes version 1 of the store.
    let versions = run_json(
        &domain,
        &[
            "map",
            "versions",
            "--store",
            &s(&store),
            "--add",
            &s(&map),
            "--note",
            "survey",
            "--json",
        ],
    );
    assert_eq!(versions["current"], 1);
    let config = domain.config_file(
        "lifelong.toml",
        &format!(
            "[mapserver]\nstatic_map = {:?}\nshared_dir = {:?}\nstate_dir = {:?}\nstore_poll_s = 0.5\n\
             [optimizer]\nobservations_dir = {:?}\nobserve_min_inliers = 20\nobserve_max_sigma_m = 0.05\n\
             [features]\nbackend = \"orb\"\n",
            s(&store),
            s(&shm),
            s(&dir.path().join("state")),
            s(&observations),
        ),
    );
    let config = config.to_str().expect("config path");
    domain.spawn_daemon("mapserver", &["--config", config]);
    domain.spawn_daemon("optimizer", &["--config", config]);
    assert!(wait_until(PATIENCE, || {
        domain.status_of("mapserver")["alive"] == true
            && domain.status_of("optimizer")["alive"] == true
    }));
    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let node_config = evsbox_runtime::config::EvsboxConfig::defaults().expect("default config");
    let node = evsbox_runtime::ipc::create_node(&node_config, "e2e-lifelong").expect("node");
    let optimizer = OptimizerClient::open(&node);

    let phone = dataset.join("sessions/week1/phone");
    let camera: evsbox_dataset::layout::ColmapCamera = serde_json::from_str(
        &std::fs::read_to_string(phone.join("camera.json")).expect("camera.json"),
    )
    .expect("a COLMAP camera");
    let queries = evsbox_dataset::layout::read_poses(&phone.join("queries.csv")).expect("queries");
    let photos: Vec<Vec<u8>> = queries
        .iter()
        .map(|q| {
            let (_, _, rgb) =
                evsbox_static_map::build::load_rgb(&phone.join(&q.name)).expect("photo");
            evsbox_vision::features::rgb_to_gray(&rgb)
        })
        .collect();
    assert!(photos.len() >= 6, "{} photos", photos.len());
    // Two devices that may contribute take turns; a third, not allowed, sends them all too.
    let mut first_answers = Vec::new();
    for (k, photo) in photos.iter().enumerate() {
        let device = if k % 2 == 0 { "phone-a" } else { "phone-b" };
        let reply = optimizer.ask(request(k as u64, &camera, device, true), photo);
        assert_eq!(reply.map_version, 1);
        first_answers.push(reply);
        optimizer.ask(request(100 + k as u64, &camera, "visitor", false), photo);
    }
    // A liar allowed to contribute sends photos of another place (mirrored: no descriptor
    // of this venue) with one consistent false prior, where the first photo was taken: the
    // optimizer places none of them, so none becomes an observation (the refresh's own
    // defence, for what gets past this, is the next test).
    let truth = &queries[0].world_from_camera;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut lies = 0;
    for (k, photo) in photos.iter().enumerate().take(12) {
        let mirrored: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).rev().map(move |x| y * w + x))
            .map(|i| photo[i])
            .collect();
        let mut header = request(400 + k as u64, &camera, "liar", true);
        header.prior.valid = 1;
        header.prior.position = truth.translation.vector.into();
        let q = truth.rotation;
        header.prior.orientation = [q.w, q.i, q.j, q.k];
        header.prior.sigma_position_m = 0.3;
        header.prior.sigma_orientation_deg = 3.0;
        let reply = optimizer.ask(header, &mirrored);
        lies += usize::from(reply.status == LocalizeStatus::Localized as u32);
    }
    let placed = first_answers
        .iter()
        .filter(|r| r.status == LocalizeStatus::Localized as u32)
        .count();
    assert!(placed >= 4, "{placed} of {} localized", photos.len());
    // Only the allowed devices' confident fixes are kept, as observations without images.
    assert!(wait_until(PATIENCE, || {
        metric(&domain.status_of("optimizer"), "observations_kept") >= 4.0
    }));
    let status = domain.status_of("optimizer");
    assert!(
        metric(&status, "observe_device_not_allowed") >= placed as f64,
        "{status}"
    );
    assert!(!observations.join("visitor").exists());
    assert_eq!(lies, 0, "mirrored photos of the office were placed");
    assert!(!observations.join("liar").exists());
    let kept: usize = ["phone-a", "phone-b"]
        .iter()
        .map(|d| {
            std::fs::read_dir(observations.join(d))
                .map(|r| r.count())
                .unwrap_or(0)
        })
        .sum();
    assert_eq!(kept as f64, metric(&status, "observations_kept"));

    // The refresh makes version 2; the running mapserver switches to it, the optimizer
    // answers from it.
    let refresh = run_json(
        &domain,
        // The queries came seconds apart: this test takes them at once (`--min-span-s 0`).
        &[
            "map",
            "refresh",
            "--store",
            &s(&store),
            "--observations",
            &s(&observations),
            "--min-span-s",
            "0",
            "--json",
        ],
    );
    let report = &refresh["report"];
    assert_eq!(refresh["version"]["version"], 2, "{refresh}");
    let count = |key: &str| report[key].as_u64().expect("a count");
    let added = count("added");
    assert!(
        added + count("redescribed") + count("retired") > 0,
        "{refresh}"
    );
    let points = report["points"].as_f64().expect("points");
    assert!(wait_until(PATIENCE, || {
        let mapserver = domain.status_of("mapserver");
        metric(&mapserver, "map_switches") >= 1.0 && metric(&mapserver, "static_points") == points
    }));
    let first = first_answers
        .iter()
        .position(|r| r.status == LocalizeStatus::Localized as u32)
        .expect("a localized query");
    let again = optimizer.ask(request(200, &camera, "phone-a", false), &photos[first]);
    assert_eq!(again.map_version, 2);
    assert_eq!(
        again.status,
        LocalizeStatus::Localized as u32,
        "{}",
        again.reason.as_str()
    );

    // What changed, by the store's own account.
    let diff = run_json(
        &domain,
        &["map", "diff", "--store", &s(&store), "1", "2", "--json"],
    );
    assert_eq!(diff["added"].as_u64(), Some(added));
    assert_eq!(diff["retired"], report["retired"]);
    assert_eq!(diff["redescribed"], report["redescribed"]);

    // Rollback: version 1 again, and the same photo gets the very same answer.
    domain.evsbox_ok(&["map", "rollback", "--store", &s(&store), "1"]);
    assert!(wait_until(PATIENCE, || {
        let mapserver = domain.status_of("mapserver");
        metric(&mapserver, "map_switches") >= 2.0
    }));
    let back = optimizer.ask(request(300, &camera, "phone-a", false), &photos[first]);
    assert_eq!(back.map_version, 1);
    assert_eq!(back.status, first_answers[first].status);
    assert_eq!(back.position, first_answers[first].position);
    assert_eq!(back.orientation, first_answers[first].orientation);
    assert_eq!(back.inliers_static, first_answers[first].inliers_static);
    let versions = run_json(
        &domain,
        &["map", "versions", "--store", &s(&store), "--json"],
    );
    assert_eq!(versions["current"], 1);
    assert_eq!(versions["rollbacks"].as_array().map(Vec::len), Some(1));
}

/// Observations of the office photos, as the optimizer keeps them, from `device`: ORB
/// features of each photo (mirrored when `mirror`: a place that is not this venue) at `pose`.
fn observations_of(
    photos: &[(Vec<u8>, nalgebra::Isometry3<f64>)],
    camera: &evsbox_vision::camera::PinholeCamera,
    device: &dyn Fn(usize) -> String,
    mirror: bool,
    count: usize,
) -> Vec<evsbox_static_map::refresh::MapObservation> {
    use evsbox_vision::features::{FeatureExtractor, GrayImage, OrbExtractor};
    let mut orb = OrbExtractor::new(2000).expect("ORB");
    let (w, h) = (camera.width as usize, camera.height as usize);
    (0..count)
        .map(|k| {
            let (gray, pose) = &photos[k % photos.len()];
            let pixels: Vec<u8> = if mirror {
                (0..h)
                    .flat_map(|y| (0..w).rev().map(move |x| (y, x)))
                    .map(|(y, x)| gray[y * w + x])
                    .collect()
            } else {
                gray.clone()
            };
            let features = orb
                .extract(&GrayImage::new(w, h, &pixels).expect("image"))
                .expect("features");
            evsbox_static_map::refresh::MapObservation {
                contributor: device(k),
                condition: evsbox_static_map::model::Appearance::Day,
                camera: *camera,
                world_from_camera: *pose,
                keypoints: features
                    .keypoints
                    .iter()
                    .map(|p| nalgebra::Point2::new(p.x as f64, p.y as f64))
                    .collect(),
                descriptors: features.descriptors,
                // Half an hour apart, the newest a minute ago: the refresh takes what views
                // an hour apart agree on.
                taken_unix_s: now_unix_s() - 60 - 1800 * (count - k) as u64,
            }
        })
        .collect()
}

fn now_unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("clock")
        .as_secs()
}

fn write_all(dir: &std::path::Path, observations: &[evsbox_static_map::refresh::MapObservation]) {
    for (k, o) in observations.iter().enumerate() {
        let device = dir.join(&o.contributor);
        std::fs::create_dir_all(&device).expect("device dir");
        let bytes = evsbox_static_map::observation::encode(o, 1, 0.02, 80);
        evsbox_static_map::observation::write(&device.join(format!("{k:06}.evsobs")), &bytes)
            .expect("observation written");
    }
}

/// Promise (issue #23, poisoning): one device sends 200 observations of another place, all
/// claiming one pose inside this venue. The refresh flags it and leaves it out: the new
/// version is byte for byte the one the honest observations alone make (nothing added near
/// the false pose), and `evsbox status --health` names the device.
#[test]
fn a_device_sending_another_place_is_flagged_and_moves_nothing() {
    let (dataset, map) = shared_office_with_map(4.0);
    let domain = Domain::new("poison");
    let dir = tempfile::tempdir().expect("temporary directory");
    let s = |p: &std::path::Path| p.to_str().expect("path").to_string();
    let phone = dataset.join("sessions/week1/phone");
    let colmap: evsbox_dataset::layout::ColmapCamera = serde_json::from_str(
        &std::fs::read_to_string(phone.join("camera.json")).expect("camera.json"),
    )
    .expect("a COLMAP camera");
    let camera = evsbox_vision::colmap_camera::camera_from_colmap(
        evsbox_vision::colmap_camera::model_by_name(&colmap.model).expect("model"),
        colmap.width,
        colmap.height,
        &colmap.params,
    )
    .expect("camera");
    let photos: Vec<(Vec<u8>, nalgebra::Isometry3<f64>)> =
        evsbox_dataset::layout::read_poses(&phone.join("queries.csv"))
            .expect("queries")
            .iter()
            .map(|q| {
                let (_, _, rgb) =
                    evsbox_static_map::build::load_rgb(&phone.join(&q.name)).expect("photo");
                (
                    evsbox_vision::features::rgb_to_gray(&rgb),
                    q.world_from_camera,
                )
            })
            .collect();
    let honest = observations_of(
        &photos,
        &camera,
        &|k| ["phone-a", "phone-b"][k % 2].to_string(),
        false,
        photos.len(),
    );
    // The liar: mirrored photos (another place to any descriptor), every one at the first
    // photo's pose.
    let false_pose = photos[0].1;
    let mirrored: Vec<(Vec<u8>, nalgebra::Isometry3<f64>)> = photos
        .iter()
        .map(|(gray, _)| (gray.clone(), false_pose))
        .collect();
    let liar = observations_of(&mirrored, &camera, &|_| "liar".to_string(), true, 200);

    let refresh = |name: &str, observations: &[evsbox_static_map::refresh::MapObservation]| {
        let store = dir.path().join(name).join("store");
        let kept = dir.path().join(name).join("observations");
        write_all(&kept, observations);
        domain.evsbox_ok(&["map", "versions", "--store", &s(&store), "--add", &s(&map)]);
        let report = run_json(
            &domain,
            &[
                "map",
                "refresh",
                "--store",
                &s(&store),
                "--observations",
                &s(&kept),
                "--json",
            ],
        );
        (store, report)
    };
    let (honest_store, honest_report) = refresh("honest", &honest);
    // The honest views make a new version (else the comparison below would say nothing).
    assert!(
        honest_report["report"]["added"].as_u64() > Some(0),
        "{honest_report}"
    );
    let everyone: Vec<_> = honest.iter().chain(&liar).cloned().collect();
    let (store, report) = refresh("attacked", &everyone);
    let contributors = report["report"]["contributors"]
        .as_array()
        .expect("contributors");
    let flagged: Vec<&str> = contributors
        .iter()
        .filter(|c| c["flagged"] == true)
        .filter_map(|c| c["contributor"].as_str())
        .collect();
    assert_eq!(flagged, ["liar"], "{report}");
    assert_eq!(report["report"]["used"], honest.len());
    assert_eq!(report["report"]["added"], honest_report["report"]["added"]);
    let version = |store: &std::path::Path| {
        std::fs::read(store.join("versions/v000002.evsmap")).expect("version 2")
    };
    // Compared whole, reported short: the maps are megabytes.
    assert!(
        version(&store) == version(&honest_store),
        "the liar moved the map: {report} against {honest_report}"
    );
    // The operator sees it.
    let config = domain.config_file(
        "poison.toml",
        &format!("[mapserver]\nstatic_map = {:?}\n", s(&store)),
    );
    let out = domain
        .command("evsbox")
        .args(["--config", &s(&config), "status", "--health"])
        .output()
        .expect("evsbox runs");
    let health: serde_json::Value = serde_json::from_slice(&out.stdout).expect("health JSON");
    assert_eq!(
        health["flagged_devices"],
        serde_json::json!(["liar"]),
        "{health}"
    );
}
