//! Promise: a phone query sent to the running optimizer over iceoryx2 is localized against the
//! static map the mapserver shares (built from the synthetic venue's reference images), with
//! the pose in the map frame and its accuracy; unusable requests get InvalidRequest with the
//! reason and the optimizer keeps serving the next one.

use evsbox_dataset::layout::{read_poses, ColmapCamera};
use evsbox_e2e::{
    metric, shared_office_with_map, start_mapserver_and_optimizer, wait_until, Domain,
    OptimizerClient, PATIENCE,
};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::create_node;
use evsbox_schemas::prelude::*;
use evsbox_static_map::build::load_rgb;
use evsbox_vision::features::rgb_to_gray;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

#[test]
fn phone_queries_are_answered_with_poses_and_bad_ones_with_reasons() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, map) = shared_office_with_map(4.0);
    let mut domain = Domain::new("localize");
    start_mapserver_and_optimizer(&mut domain, dir.path(), &map);
    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let node = create_node(&EvsboxConfig::defaults().unwrap(), "e2e-phone").unwrap();
    let optimizer = OptimizerClient::open(&node);
    let ask = |header: LocalizeRequestHeader, pixels: &[u8]| optimizer.ask(header, pixels);

    let phone = dataset.join("sessions/week1/phone");
    let colmap: ColmapCamera =
        serde_json::from_str(&std::fs::read_to_string(phone.join("camera.json")).unwrap()).unwrap();
    assert_eq!(colmap.model, "OPENCV");
    let queries = read_poses(&phone.join("queries.csv")).unwrap();
    let request_for = |id: u64, t_us: u64, w: u32, h: u32| {
        let mut header = LocalizeRequestHeader::zeroed();
        header.query_id = id;
        header.t_us = t_us;
        header.camera.model = 4;
        header.camera.width = w;
        header.camera.height = h;
        header.camera.param_count = 8;
        header.camera.params[..8].copy_from_slice(&colmap.params);
        header.method = 1; // static: the dynamic layer is empty without the perception daemons
        header
    };
    let (mut localized, mut errors) = (0, Vec::new());
    for (k, query) in queries.iter().enumerate() {
        let (w, h, rgb) = load_rgb(&phone.join(&query.name)).unwrap();
        let gray = rgb_to_gray(&rgb);
        let reply = ask(
            request_for(k as u64 + 1, query.timestamp_us.unwrap_or(0), w, h),
            &gray,
        );
        assert_eq!(reply.query_id, k as u64 + 1);
        if reply.status == LocalizeStatus::Localized as u32 {
            localized += 1;
            let truth = query.world_from_camera;
            let position = Vector3::from(reply.position);
            let [qw, qx, qy, qz] = reply.orientation;
            let q = UnitQuaternion::from_quaternion(Quaternion::new(qw, qx, qy, qz));
            let error = (position - truth.translation.vector).norm();
            errors.push(error);
            // A pose, not a guess: near the truth, and no further from it than four times the
            // σ it claims. Query 5 of this session (a person just in front of the phone) is
            // placed 0.55 m and 6.5° off claiming ±0.26 m: before people had limbs the same
            // person's one box hid the whole view and it was not placed at all.
            let turned = q.angle_to(&truth.rotation).to_degrees();
            assert!(turned < 10.0, "query {k}: {turned:.1}° off");
            assert!(
                error <= 4.0 * reply.accuracy_position_m,
                "query {k}: {error:.3} m off, claiming ±{:.3} m",
                reply.accuracy_position_m
            );
            assert!(reply.accuracy_position_m > 0.0 && reply.inliers_static >= 12);
            assert!(reply.map_version > 0);
        } else {
            assert_eq!(
                reply.status,
                LocalizeStatus::NotLocalized as u32,
                "{}",
                reply.reason.as_str()
            );
            assert!(!reply.reason.as_str().is_empty());
            assert_eq!(reply.position, [0.0; 3], "never a guessed pose");
        }
    }
    let mean = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
    eprintln!(
        "{localized}/{} localized, mean position error {mean:.3} m",
        queries.len()
    );
    assert!(
        localized * 2 >= queries.len(),
        "{localized}/{}",
        queries.len()
    );
    assert!(mean < 0.3, "mean position error {mean:.3} m");

    // Bad requests: a reason each, and the next good one is still served.
    let good_query = &queries[0];
    let (w, h, rgb) = load_rgb(&phone.join(&good_query.name)).unwrap();
    let gray = rgb_to_gray(&rgb);
    let short = ask(request_for(100, 0, w, h), &gray[..gray.len() - 10]);
    assert_eq!(short.status, LocalizeStatus::InvalidRequest as u32);
    assert!(
        short.reason.as_str().contains("bytes"),
        "{}",
        short.reason.as_str()
    );
    // OPENCV_FISHEYE with a pinhole's four parameters (it takes eight).
    let mut fisheye = request_for(101, 0, w, h);
    fisheye.camera.model = 5;
    fisheye.camera.param_count = 4;
    assert_eq!(
        ask(fisheye, &gray).status,
        LocalizeStatus::InvalidRequest as u32
    );
    let mut nan = request_for(102, 0, w, h);
    nan.camera.params[0] = f64::NAN;
    assert_eq!(
        ask(nan, &gray).status,
        LocalizeStatus::InvalidRequest as u32
    );
    let again = ask(
        request_for(103, good_query.timestamp_us.unwrap_or(0), w, h),
        &gray,
    );
    assert_ne!(again.status, LocalizeStatus::InvalidRequest as u32);

    // A prior: the truth is admitted; one 3 m off refuses the same image's answer, saying why.
    let with_prior = |id: u64, pose: &nalgebra::Isometry3<f64>| {
        let mut header = request_for(id, good_query.timestamp_us.unwrap_or(0), w, h);
        let (t, q) = (pose.translation.vector, pose.rotation);
        header.prior.valid = 1;
        header.prior.position = [t.x, t.y, t.z];
        header.prior.orientation = [q.w, q.i, q.j, q.k];
        header.prior.sigma_position_m = 0.3;
        header.prior.sigma_orientation_deg = 3.0;
        header
    };
    assert_eq!(
        again.status,
        LocalizeStatus::Localized as u32,
        "the poster query localizes: {}",
        again.reason.as_str()
    );
    {
        let truth = good_query.world_from_camera;
        let admitted = ask(with_prior(104, &truth), &gray);
        assert_eq!(
            admitted.status,
            LocalizeStatus::Localized as u32,
            "{}",
            admitted.reason.as_str()
        );
        let off = nalgebra::Isometry3::translation(3.0, 0.0, 0.0) * truth;
        let refused = ask(with_prior(105, &off), &gray);
        assert_eq!(refused.status, LocalizeStatus::NotLocalized as u32);
        assert!(
            refused.reason.as_str().contains("from the prior"),
            "{}",
            refused.reason.as_str()
        );
        assert_eq!(refused.position, [0.0; 3], "never a guessed pose");
    }
    // Counted in the optimizer's next heartbeat, not with its reply.
    wait_until(PATIENCE, || {
        metric(&domain.status_of("optimizer"), "invalid_requests") >= 3.0
    });
    let status = domain.status_of("optimizer");
    assert_eq!(metric(&status, "invalid_requests"), 3.0, "{status}");
    // The prior's counters, as the next heartbeat reports them.
    assert!(
        wait_until(PATIENCE, || {
            let status = domain.status_of("optimizer");
            metric(&status, "prior_admitted") == 1.0 && metric(&status, "refused_by_prior") == 1.0
        }),
        "{}",
        domain.status_of("optimizer")
    );
    assert_eq!(status["alive"], true);
}
