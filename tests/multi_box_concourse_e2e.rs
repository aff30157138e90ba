//! Promise (issue #25): three simulated boxes of one concourse (`evsbox sim --boxes 3`), each
//! replaying its own recording through its own whole pipeline (capture → preprocess →
//! tracker → depth → mapserver, and its bridge) in its own iceoryx2 domain, joined over
//! Zenoh on loopback. What each box's camera sees of the people becomes, at every other box,
//! a layer of its own: box 1's mapserver holds points from the depth stages of boxes 2 and 3,
//! which box 1 does not run, next to the points of its own.
//!
//! That a phone's answer at box 1 rests on such points is `multi_box_venue_e2e`'s (the
//! points there are made to match the phone's photo: in the simulated world the phone
//! matches none of the box's dynamic points, from one box or three, issue #21).

use evsbox_e2e::{bridge_section, evsbox_ok, free_port, metric, wait_until, Domain, PATIENCE};

#[test]
fn three_simulated_boxes_share_what_their_cameras_see() {
    let dir = tempfile::tempdir().expect("temporary directory");
    let venue = dir.path().join("venue");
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
        "--boxes",
        "3",
        "--out",
        venue.to_str().expect("path"),
    ]);
    let ports = [free_port(), free_port(), free_port()];
    let venue_name = format!("conc{}", std::process::id());
    let domains: Vec<Domain> = (0..3)
        .map(|k| {
            let mut domain = Domain::new(&format!("conc{}", k + 1));
            let state = dir.path().join(format!("state{}", k + 1));
            let shm = dir.path().join(format!("shm{}", k + 1));
            std::fs::create_dir_all(&shm).expect("shared directory");
            let endpoint = |j: usize| format!("tcp/127.0.0.1:{}", ports[j]);
            let connect: Vec<String> = (0..3).filter(|&j| j != k).map(endpoint).collect();
            let config = domain.config_file(
                "box.toml",
                &format!(
                    "[features]\nbackend = \"orb\"\n[mapserver]\nstate_dir = {:?}\nshared_dir = {:?}\n{}",
                    state.display().to_string(),
                    shm.display().to_string(),
                    bridge_section(
                        &venue_name,
                        &format!("b{}", k + 1),
                        false,
                        &endpoint(k),
                        &connect
                    ),
                ),
            );
            let session = venue.join(format!("box{}/sessions/week1", k + 1));
            // Looping, so that every box keeps seeing people while the others connect.
            let mut replay = domain.command("evsbox");
            replay.args([
                "--config",
                config.to_str().expect("path"),
                "replay",
                session.to_str().expect("path"),
                "--loop",
                "--only",
                "capture,preprocess,tracker,depth,mapserver",
                "--bridge",
            ]);
            domain.spawn_command(replay, &[]);
            domain
        })
        .collect();
    let mapserver = |k: usize| domains[k].status_of("mapserver");
    // Every box holds its own points and those of both others.
    assert!(
        wait_until(PATIENCE, || (0..3).all(|k| {
            let m = mapserver(k);
            metric(&m, "remote_boxes") == 2.0
                && metric(&m, "remote_points") > 0.0
                && metric(&m, "dynamic_points") > 0.0
        })),
        "{:#?}",
        domains.iter().map(Domain::status).collect::<Vec<_>>()
    );
    // Box 1 holds points of each of the two: "venue: b2 812 points of 40 frames, b3 …; …".
    let note = mapserver(0)["note"].as_str().unwrap_or("").to_string();
    for other in ["b2", "b3"] {
        let points: f64 = note
            .split(&format!("{other} "))
            .nth(1)
            .and_then(|rest| rest.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or(0.0);
        assert!(points > 0.0, "{other} in {note:?}");
    }
    // Box 1's bridge took frames from boxes 2 and 3, whose clocks it measured, and refused
    // none.
    let bridge = domains[0].status_of("bridge");
    let note = bridge["note"].as_str().unwrap_or("");
    assert!(note.contains("b2 ok") && note.contains("b3 ok"), "{bridge}");
    assert!(metric(&bridge, "frames_in") > 0.0, "{bridge}");
    for refused in ["refused_wire", "refused_clock", "refused_other"] {
        assert_eq!(metric(&bridge, refused), 0.0, "{bridge}");
    }
    // Each of the other two boxes' depth stages made what box 1 holds of it: both publish.
    for (k, other) in domains.iter().enumerate().skip(1) {
        let depth = other.status_of("depth");
        assert!(
            metric(&depth, "boxes_with_depth") > 0.0,
            "box {}: {depth}",
            k + 1
        );
    }
    // Stopped, the three boxes leave nothing in /dev/shm (a supervisor killed outright left
    // its daemons running past `evsbox stop`, and each domain's iceoryx2 management file).
    let prefixes: Vec<String> = domains
        .iter()
        .map(|d| format!("evsbox_{}_", d.name))
        .collect();
    drop(domains);
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .expect("/dev/shm")
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|name| prefixes.iter().any(|p| name.starts_with(p.as_str())))
        .collect();
    assert!(left.is_empty(), "left in /dev/shm: {left:?}");
}
