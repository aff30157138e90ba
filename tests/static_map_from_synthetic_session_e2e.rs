//! Promise: `evsbox map build` on the reference images of a synthetic session gives a map
//! whose points land where they belong in images the build never saw: in the session's phone
//! queries (ground-truth poses), map points matched by descriptor reproject onto their matched
//! keypoints with a median error under 1.5 px. The build measures its claimed accuracy on
//! held-out reference images and keeps the scale; `evsbox map claims` measures it again.

use evsbox_dataset::layout::{read_poses, ColmapCamera};
use evsbox_e2e::evsbox_ok;
use evsbox_static_map::MappedMap;
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{
    DescriptorKind, DescriptorMatcher, Descriptors, FeatureExtractor, GrayImage, HammingMatcher,
    OrbExtractor,
};
use nalgebra::Point3;

fn run(args: &[&str], out: &std::path::Path) -> String {
    let mut all: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_ref()).collect();
    all.push(out.as_os_str());
    evsbox_ok(&all)
}

#[test]
fn built_map_reprojects_into_held_out_phone_images() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("office");
    run(
        &[
            "sim",
            "--scene",
            "office",
            "--sessions",
            "week1",
            "--duration",
            "3",
            "--seed",
            "3",
            "--out",
        ],
        &dataset,
    );
    let map_path = dir.path().join("office.evsmap");
    let reference = dataset.join("reference");
    let summary: serde_json::Value = serde_json::from_str(&run(
        &[
            "map",
            "build",
            "--images",
            reference.to_str().unwrap(),
            "--poses",
            reference.join("poses.csv").to_str().unwrap(),
            "--json",
            "--out",
        ],
        &map_path,
    ))
    .unwrap();
    let points = summary["map"]["points"].as_u64().unwrap();
    assert!(points >= 300, "only {points} points: {summary}");
    assert!(
        summary["build"]["mean_error_px"].as_f64().unwrap() < 1.0,
        "{summary}"
    );

    let map = MappedMap::open(&map_path, true).unwrap();
    let mut descriptors = Descriptors::empty(DescriptorKind::Orb);
    for i in 0..map.points().len() {
        descriptors.push(map.descriptor(i));
    }
    let positions: Vec<Point3<f64>> = map.points().iter().map(|p| Point3::from(p.xyz)).collect();

    let phone = dataset.join("sessions/week1/phone");
    let camera: ColmapCamera =
        serde_json::from_str(&std::fs::read_to_string(phone.join("camera.json")).unwrap()).unwrap();
    let p = &camera.params;
    let camera = PinholeCamera {
        distortion: [p[4], p[5], p[6], p[7], 0.0],
        ..PinholeCamera::ideal(camera.width, camera.height, p[0], p[1], p[2], p[3])
    };
    let mut orb = OrbExtractor::new(2000).unwrap();
    let matcher = HammingMatcher {
        ratio: 0.8,
        mutual: true,
        max_distance: 64,
    };
    let mut errors = Vec::new();
    let mut matched = 0;
    for query in read_poses(&phone.join("queries.csv")).unwrap() {
        let (w, h, rgb) = evsbox_static_map::build::load_rgb(&phone.join(&query.name)).unwrap();
        let gray = evsbox_vision::features::rgb_to_gray(&rgb);
        let features = orb
            .extract(&GrayImage::new(w as usize, h as usize, &gray).unwrap())
            .unwrap();
        let camera_from_world = query.world_from_camera.inverse();
        for m in matcher
            .match_sets(&features.descriptors, &descriptors)
            .unwrap()
        {
            matched += 1;
            let k = features.keypoints[m.query as usize];
            if let Some(uv) = camera.project(&(camera_from_world * positions[m.train as usize])) {
                errors.push(((uv.x - k.x as f64).powi(2) + (uv.y - k.y as f64).powi(2)).sqrt());
            }
        }
    }
    // Wrong descriptor matches land anywhere; right ones on the keypoint. Judge the ones within
    // 10 px (a wrong match lands there with a probability of about 1 %).
    let mut close: Vec<f64> = errors.iter().copied().filter(|&e| e < 10.0).collect();
    close.sort_by(f64::total_cmp);
    assert!(
        close.len() >= 30,
        "only {} of {matched} matches reproject within 10 px",
        close.len()
    );
    let median = close[close.len() / 2];
    eprintln!(
        "held-out reprojection: {} of {matched} matches within 10 px, median {median:.2} px",
        close.len()
    );
    assert!(median < 1.5, "median reprojection error {median:.2} px");

    // The same map through COLMAP's format and back, with descriptors recomputed from the
    // images (`map import --images`): most points find their descriptor again.
    let colmap = dir.path().join("colmap");
    evsbox_ok(&[
        "map".as_ref(),
        "export".as_ref(),
        map_path.as_os_str(),
        "--colmap-txt".as_ref(),
        colmap.as_os_str(),
    ]);
    let reimported = dir.path().join("reimported.evsmap");
    let info: serde_json::Value = serde_json::from_str(&evsbox_ok(&[
        "map".as_ref(),
        "import".as_ref(),
        "--colmap".as_ref(),
        colmap.as_os_str(),
        "--images".as_ref(),
        reference.as_os_str(),
        "--json".as_ref(),
        "--out".as_ref(),
        reimported.as_os_str(),
    ]))
    .unwrap();
    assert_eq!(info["descriptor_kind"], "orb");
    let kept = info["points"].as_u64().unwrap();
    assert!(
        kept as f64 >= 0.9 * points as f64,
        "{kept} of {points} points got a descriptor"
    );

    // The build checked its claims on held-out reference images and the file keeps the
    // scale; `map claims` measures the same again and writes it into a new version.
    let scale = summary["build"]["claims"]["scale"].as_f64().unwrap();
    let placed = summary["build"]["claims"]["placed"]
        .as_array()
        .unwrap()
        .len();
    assert!(
        scale >= 1.0 && placed >= 10,
        "{}",
        summary["build"]["claims"]
    );
    assert_eq!(summary["map"]["claim_scale"].as_f64(), Some(scale));
    let copy = dir.path().join("claimed.evsmap");
    let check: serde_json::Value = serde_json::from_str(&evsbox_ok(&[
        "map".as_ref(),
        "claims".as_ref(),
        map_path.as_os_str(),
        "--out".as_ref(),
        copy.as_os_str(),
        "--json".as_ref(),
    ]))
    .unwrap();
    assert_eq!(check["scale"].as_f64(), Some(scale));
    let copied = MappedMap::open(&copy, true).unwrap();
    assert_eq!(copied.claim_scale(), scale);
    assert!(copied.version() > summary["map"]["version"].as_u64().unwrap());
}
