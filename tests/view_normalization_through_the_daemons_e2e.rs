//! Promise (issue #21 item 2): with `[optimizer] view_normalization` on, the box's crops of its
//! tracked objects, sent as the depth daemon sends them (its own message code), reach the
//! running optimizer over iceoryx2; a `cvpo` query at their time matches them in the phone's
//! image and P_d forms from them; a query far from every crop's time is answered without them;
//! a malformed crop message is counted and refused and the optimizer keeps serving.
//!
//! The crop is cut from the phone's own photo, with the phone's camera at its true pose for the
//! box's: what a box would see of a surface that the phone sees too, made to match. Whether
//! the box's real crops survive the change of viewpoint is measured by `evsbox eval
//! appearance`, not here; this test is about where the crops travel and what the optimizer
//! does with them.

use std::time::Duration;

use evsbox_dataset::layout::read_poses;
use evsbox_e2e::{
    first_phone_query, metric, motion_request, shared_office_with_map,
    start_mapserver_and_optimizer_with, wait_until, Domain, OptimizerClient, PATIENCE,
};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, Outbox};
use evsbox_schemas::prelude::*;
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::object_crop::{crop_camera, ObjectCrop};
use nalgebra::{Matrix3, Point2};

#[test]
fn the_boxs_crops_reach_the_optimizer_and_form_p_d() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, map) = shared_office_with_map(4.0);
    let mut domain = Domain::new("viewnorm");
    start_mapserver_and_optimizer_with(
        &mut domain,
        dir.path(),
        &map,
        "[optimizer]\nview_normalization = true\n",
    );
    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let node = create_node(&EvsboxConfig::defaults().unwrap(), "e2e-viewnorm").unwrap();
    let optimizer = OptimizerClient::open(&node);
    let mut crops_out: Outbox<u8, ObjectCropsHeader> = Outbox::open(&node, &OBJECT_CROPS).unwrap();

    let (colmap, gray) = first_phone_query(&dataset);
    let phone = dataset.join("sessions/week1/phone");
    let query = &read_poses(&phone.join("queries.csv")).unwrap()[0];
    let t_us = query.timestamp_us.expect("a timed query");
    let p = &colmap.params;
    let camera = PinholeCamera {
        distortion: [p[4], p[5], p[6], p[7], 0.0],
        ..PinholeCamera::ideal(colmap.width, colmap.height, p[0], p[1], p[2], p[3])
    };
    // A person-sized part of the photo's middle, within the message's size bound.
    let (w, h) = (200u32, 320u32.min(colmap.height - 1));
    let x0 = colmap.width / 2 - w / 2;
    let y0 = (colmap.height - h) / 2;
    let rect = [x0, y0, x0 + w - 1, y0 + h - 1];
    let (pixels, _, _) = evsbox_vision::view_warp::cut(&gray, colmap.width as usize, rect);
    let crop_cam = crop_camera(&camera, rect);
    let centre_ray = crop_cam
        .ray(&Point2::new(w as f64 / 2.0, h as f64 / 2.0))
        .normalize();
    let crop = ObjectCrop {
        track_id: 7,
        t_us,
        camera: crop_cam,
        world_from_camera: query.world_from_camera,
        pixels,
        centre: query.world_from_camera * nalgebra::Point3::from(centre_ray * 3.0),
        covariance: Matrix3::identity() * 0.05f64.powi(2),
    };
    let (header, payload) = evsbox_depth::stage::object_crops_message(1, t_us, &[crop]);
    crops_out.send_copy(header, &payload).unwrap();
    assert!(
        wait_until(PATIENCE, || metric(
            &domain.status_of("optimizer"),
            "object_crops_held"
        ) >= 1.0),
        "{}",
        domain.status_of("optimizer")
    );

    // cvpo at the crop's time: the box's crop is matched and P_d forms.
    let mut ask = motion_request(1, t_us, &colmap, None);
    ask.method = MethodId::Cvpo as u32;
    let reply = optimizer.ask(ask, &gray);
    assert_eq!(
        reply.status,
        LocalizeStatus::Localized as u32,
        "{}",
        reply.reason.as_str()
    );
    assert!(
        reply.inliers_dynamic >= 12,
        "{} dynamic inliers: {}",
        reply.inliers_dynamic,
        reply.reason.as_str()
    );
    let truth = query.world_from_camera.translation.vector;
    let off = (nalgebra::Vector3::from(reply.position) - truth).norm();
    assert!(off < 0.15, "{off:.3} m off: {}", reply.reason.as_str());

    // Five seconds later no crop is of the query's time: the static map alone.
    let mut later = motion_request(2, t_us + 5_000_000, &colmap, None);
    later.method = MethodId::Cvpo as u32;
    let reply = optimizer.ask(later, &gray);
    assert_eq!(reply.inliers_dynamic, 0, "{}", reply.reason.as_str());
    let status = domain.status_of("optimizer");
    assert_eq!(metric(&status, "view_normalized_queries"), 1.0, "{status}");

    // A crop whose pixels run past the payload: refused, counted, and the optimizer serves on.
    let mut bad = header;
    bad.crops[0].offset = payload.len() as u32;
    crops_out.send_copy(bad, &payload).unwrap();
    assert!(
        wait_until(PATIENCE, || metric(
            &domain.status_of("optimizer"),
            "object_crops_refused"
        ) >= 1.0),
        "{}",
        domain.status_of("optimizer")
    );
    std::thread::sleep(Duration::from_millis(50));
    let reply = optimizer.ask(motion_request(3, t_us, &colmap, None), &gray);
    assert_eq!(
        reply.status,
        LocalizeStatus::Localized as u32,
        "{}",
        reply.reason.as_str()
    );
    assert!(domain.status_of("optimizer")["alive"] == true);
}
