//! Promise (issue #25): three boxes of one venue, each with its own mapserver, optimizer and
//! bridge in its own iceoryx2 domain, joined over Zenoh on loopback. A person only box 3
//! sees reaches box 1's map: a phone query to box 1 that carries that person's path is
//! answered with box 3's track as its holder, and box 2 holds box 3's points too. When box
//! 3's bridge is killed, box 1 and box 2 drop its layer after `short_term_s`, report it
//! silent, and keep answering, and nothing of box 1's own layer is lost (the optimizer's own
//! history of where people walked is its own, and stays); when the bridge
//! comes back, box 3 rejoins in the same slot. The depth stage of each box is played by this
//! test (people walking, at the camera's pace); everything after it is the real daemons.

use std::time::{Duration, Instant};

use evsbox_e2e::{
    bridge_section, features_in_view_of_first_query, first_phone_query, free_port, metric,
    motion_request, shared_office_with_map, start_mapserver_and_optimizer, wait_until,
    walker_features, Domain, OptimizerClient, PATIENCE,
};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::Outbox;
use evsbox_schemas::bridge_to_mapserver::{venue_slot, VENUE_SLOT_SHIFT};
use evsbox_schemas::message_header::wall_clock_ns;
use evsbox_schemas::prelude::*;
use iceoryx2::node::Node;
use iceoryx2::service::ipc::Service;
use nix::sys::signal::Signal;

const FRAME_US: u64 = 33_333;

/// What this test publishes in place of a box's depth stage.
type DepthStage = Outbox<DynamicFeature, DynamicFeaturesHeader>;

/// Box `k`'s only person: track 7 on box 3, track 5 on box 1 (box 2 sees nobody).
fn walker(k: u64, t: f64) -> (f64, f64) {
    let k = k as f64;
    (
        1.0 + k * 1.5 + t * 0.4,
        2.0 + (t * (0.6 + 0.35 * k)).sin() * (0.8 + 0.4 * k),
    )
}

/// The person's path in a phone's odometry frame (turned 40°, offset).
fn held(k: u64) -> impl Fn(f64) -> (f64, f64) {
    move |t| {
        let yaw = 40f64.to_radians();
        let (x, y) = walker(k, t);
        let (dx, dy) = (x - 3.0, y + 1.0);
        (
            yaw.cos() * dx + yaw.sin() * dy,
            -yaw.sin() * dx + yaw.cos() * dy,
        )
    }
}

/// One box of the venue.
struct BoxUnderTest {
    domain: Domain,
    _dir: tempfile::TempDir,
    bridge_config: String,
    netns: Option<String>,
    clock_ahead_s: Option<f64>,
    bridge_pid: u32,
}

fn node_in(domain: &Domain, name: &str) -> Node<Service> {
    let mut config = EvsboxConfig::defaults().expect("default config");
    config.runtime.domain = domain.name.clone();
    evsbox_runtime::ipc::create_node(&config, name).expect("node")
}

/// What one box's depth stage sees: its person (track id, walker index), if any, and
/// features of things that stand still.
struct Seen<'a> {
    out: &'a mut DepthStage,
    person: Option<(u64, u64)>,
    still: &'a [DynamicFeature],
}

/// Box `out`'s depth stage seeing only `person`.
fn seen(out: &mut DepthStage, person: Option<(u64, u64)>) -> Seen<'_> {
    Seen {
        out,
        person,
        still: &[],
    }
}

/// Frames of what each box sees at 30 Hz and the camera's pace, as each box's depth stage
/// would publish them; times on one clock shared by the boxes (`t0_us`).
fn publish(outs: &mut [Seen<'_>], t0_us: u64, frames: u64) -> u64 {
    let mut last = 0;
    for _ in 0..frames {
        let t_us = wall_clock_ns() / 1000 - t0_us;
        for Seen { out, person, still } in outs.iter_mut() {
            let mut features: Vec<DynamicFeature> = match *person {
                Some((track_id, k)) => {
                    let (x, y) = walker(k, t_us as f64 / 1e6);
                    walker_features(track_id, x, y).collect()
                }
                None => Vec::new(),
            };
            features.extend_from_slice(still);
            let mut header = DynamicFeaturesHeader::zeroed();
            header.frame_id = t_us / FRAME_US;
            header.t_us = t_us;
            header.count = features.len() as u32;
            header.descriptor_kind = 1;
            out.send_copy(header, &features).expect("send features");
        }
        last = t_us;
        std::thread::sleep(Duration::from_micros(FRAME_US));
    }
    last
}

/// Where box `k`'s bridge listens, the network namespace it runs in (None: this one), and
/// its clock.
struct Endpoint {
    netns: Option<String>,
    address: String,
    /// Find the others by Zenoh's multicast scouting instead of connecting to them.
    scouting: bool,
    /// Its wall clock runs this far ahead of the others', s (libfaketime; None: it is right).
    clock_ahead_s: Option<f64>,
}

/// On loopback: box `k` listens on `ports[k]` and connects to the others' ports.
fn on_loopback(ports: [u16; 3], k: usize) -> Endpoint {
    Endpoint {
        netns: None,
        address: format!("tcp/127.0.0.1:{}", ports[k]),
        scouting: false,
        clock_ahead_s: None,
    }
}

/// libfaketime, which moves the wall clock of a process it is preloaded into (Debian's
/// package faketime, installed by deploy/test-prereqs.sh).
fn libfaketime() -> &'static str {
    const PATHS: [&str; 2] = [
        "/usr/lib/x86_64-linux-gnu/faketime/libfaketimeMT.so.1",
        "/usr/lib/aarch64-linux-gnu/faketime/libfaketimeMT.so.1",
    ];
    PATHS
        .into_iter()
        .find(|p| std::path::Path::new(p).exists())
        .expect("libfaketime: install Debian's faketime (bash deploy/test-prereqs.sh)")
}

/// Three boxes of one venue, each with its mapserver and optimizer on `map` and a bridge at
/// `endpoint(k)` that connects to the other two; returns once every box hears the others.
/// [`start_venue`] with box k in namespace k of `lan`, listening on its address there, and
/// finding the others by `scouting` or by connecting to their addresses.
fn start_lan_venue(
    tag: &str,
    map: &std::path::Path,
    lan: &Lan,
    scouting: bool,
) -> Vec<BoxUnderTest> {
    start_venue(tag, map, &|k| Endpoint {
        netns: Some(lan.netns(k)),
        address: format!("tcp/{}:7447", lan.address(k)),
        scouting,
        clock_ahead_s: None,
    })
}

fn start_venue(
    tag: &str,
    map: &std::path::Path,
    endpoint: &dyn Fn(usize) -> Endpoint,
) -> Vec<BoxUnderTest> {
    // Each test its own domains and venue: the tests of this file run side by side.
    let venue = format!("{tag}{}", std::process::id());
    let boxes: Vec<BoxUnderTest> = (0..3)
        .map(|k| {
            let dir = tempfile::tempdir().expect("temporary directory");
            let mut domain = Domain::new(&format!("{tag}{}", k + 1));
            start_mapserver_and_optimizer(&mut domain, dir.path(), map);
            let own = endpoint(k);
            let others: Vec<String> = if own.scouting {
                Vec::new()
            } else {
                (0..3)
                    .filter(|&j| j != k)
                    .map(|j| endpoint(j).address)
                    .collect()
            };
            let bridge_config = domain
                .config_file(
                    "bridge.toml",
                    &bridge_section(
                        &venue,
                        &format!("b{}", k + 1),
                        own.scouting,
                        &own.address,
                        &others,
                    ),
                )
                .display()
                .to_string();
            let mut b = BoxUnderTest {
                domain,
                _dir: dir,
                bridge_config,
                netns: own.netns,
                clock_ahead_s: own.clock_ahead_s,
                bridge_pid: 0,
            };
            b.start_bridge();
            b
        })
        .collect();
    // Every box hears the other two.
    assert!(
        wait_until(PATIENCE, || boxes
            .iter()
            .all(|b| metric(&b.mapserver(), "remote_boxes") == 2.0)),
        "{:#?}",
        boxes
            .iter()
            .map(BoxUnderTest::mapserver)
            .collect::<Vec<_>>()
    );
    boxes
}

impl BoxUnderTest {
    fn start_bridge(&mut self) {
        let args = ["--config", self.bridge_config.as_str()];
        let mut command = self.domain.daemon_command("bridge", self.netns.as_deref());
        if let Some(ahead_s) = self.clock_ahead_s {
            // Only the wall clock: the monotonic one stays, as on a box whose time sync
            // failed.
            command
                .env("LD_PRELOAD", libfaketime())
                .env("FAKETIME", format!("+{ahead_s}"))
                .env("FAKETIME_DONT_FAKE_MONOTONIC", "1");
        }
        self.bridge_pid = self.domain.spawn_command(command, &args);
    }

    fn mapserver(&self) -> serde_json::Value {
        self.domain.status_of("mapserver")
    }
}

#[test]
fn a_query_to_one_box_is_answered_with_what_another_box_saw() {
    let (dataset, map) = shared_office_with_map(4.0);
    let ports = [free_port(), free_port(), free_port()];
    let mut boxes = start_venue("loop", &map, &|k| on_loopback(ports, k));
    let mapserver = BoxUnderTest::mapserver;

    let node1 = node_in(&boxes[0].domain, "e2e-venue-box1");
    let node3 = node_in(&boxes[2].domain, "e2e-venue-box3");
    let mut depth1 = Outbox::open(&node1, &DYNAMIC_FEATURES).expect("box 1 features");
    let mut depth3 = Outbox::open(&node3, &DYNAMIC_FEATURES).expect("box 3 features");
    // Box 3 alone also sees something standing in front of the phone (track 9), in view of
    // the query photo.
    let in_view = features_in_view_of_first_query(&dataset, 9, 24);
    let t0_us = wall_clock_ns() / 1000;
    // 9 s: the phone's path is 8 s long.
    let last = publish(
        &mut [
            seen(&mut depth1, Some((5, 1))),
            Seen {
                out: &mut depth3,
                person: Some((7, 3)),
                still: &in_view,
            },
        ],
        t0_us,
        270,
    );
    assert!(
        wait_until(PATIENCE, || boxes
            .iter()
            .take(2)
            .all(|b| metric(&mapserver(b), "remote_points") > 0.0)),
        "box 3's points did not reach boxes 1 and 2: {:#?}",
        boxes.iter().map(mapserver).collect::<Vec<_>>()
    );

    // A phone held by box 3's person asks box 1.
    let optimizer = OptimizerClient::open(&node1);
    let (colmap, gray) = first_phone_query(&dataset);
    let ask = |id: u64, k: u64| {
        let path = held(k);
        optimizer.ask(motion_request(id, last, &colmap, Some(&path)), &gray)
    };
    let reply = ask(1, 3);
    assert_eq!(
        reply.holder.status,
        HolderStatus::Associated as u32,
        "{}",
        reply.holder.reason.as_str()
    );
    let track = reply.holder.track_id;
    assert_ne!(
        venue_slot(track),
        0,
        "track {track:#x} is not another box's"
    );
    assert_eq!(track & ((1 << VENUE_SLOT_SHIFT) - 1), 7, "track {track:#x}");
    // And one held by box 1's own person: its own track, slot 0.
    let own = ask(2, 1);
    assert_eq!(own.holder.track_id, 5, "{}", own.holder.reason.as_str());
    // The joint method's answer at box 1 rests on dynamic points that only box 3 saw (box
    // 1's own person is out of the photo's view, and its features describe nothing).
    let joint = |id: u64, t_us: u64| {
        let mut request = motion_request(id, t_us, &colmap, None);
        request.method = MethodId::Joint as u32;
        optimizer.ask(request, &gray)
    };
    let with_box3 = joint(10, last);
    eprintln!(
        "joint at box 1 with box 3's layer: {} static and {} dynamic inliers ({})",
        with_box3.inliers_static,
        with_box3.inliers_dynamic,
        with_box3.reason.as_str()
    );
    assert_eq!(
        with_box3.status,
        LocalizeStatus::Localized as u32,
        "{}",
        with_box3.reason.as_str()
    );
    assert!(
        with_box3.inliers_dynamic >= 12 && with_box3.inliers_static > 0,
        "{} static and {} dynamic inliers: {}",
        with_box3.inliers_static,
        with_box3.inliers_dynamic,
        with_box3.reason.as_str()
    );
    let own_points = metric(&mapserver(&boxes[0]), "dynamic_points");
    assert!(own_points > 0.0);

    // Box 3's bridge dies: boxes 1 and 2 drop its layer and say so; box 1 keeps answering.
    let killed_at = Instant::now();
    let pid = boxes[2].bridge_pid;
    boxes[2]
        .domain
        .signal_and_wait(pid, Signal::SIGKILL, Duration::from_secs(10));
    // (Box 2 still holds box 1's person; box 1 held only box 3's.)
    assert!(
        wait_until(PATIENCE, || {
            let (one, two) = (mapserver(&boxes[0]), mapserver(&boxes[1]));
            metric(&one, "remote_silent") == 1.0
                && metric(&one, "remote_points") == 0.0
                && metric(&two, "remote_silent") == 1.0
        }),
        "{:#?}",
        boxes.iter().map(mapserver).collect::<Vec<_>>()
    );
    // Not before short_term_s (2 s) of silence.
    assert!(killed_at.elapsed() >= Duration::from_secs(2));
    let bridge1 = boxes[0].domain.status_of("bridge");
    assert_eq!(metric(&bridge1, "venue_silent"), 1.0, "{bridge1}");
    assert_eq!(bridge1["state"], "degraded", "{bridge1}");
    assert!(
        bridge1["note"].as_str().unwrap_or("").contains("b3 SILENT"),
        "{bridge1}"
    );
    assert_eq!(metric(&mapserver(&boxes[0]), "dynamic_points"), own_points);
    let after = ask(3, 1);
    assert_eq!(after.holder.track_id, 5, "{}", after.holder.reason.as_str());
    // Without box 3's layer the same photo is placed by the static map alone.
    let without_box3 = joint(11, last);
    eprintln!(
        "joint at box 1 without it: {} static and {} dynamic inliers ({})",
        without_box3.inliers_static,
        without_box3.inliers_dynamic,
        without_box3.reason.as_str()
    );
    assert_eq!(
        without_box3.status,
        LocalizeStatus::Localized as u32,
        "{}",
        without_box3.reason.as_str()
    );
    assert_eq!(
        without_box3.inliers_dynamic,
        0,
        "{}",
        without_box3.reason.as_str()
    );

    // It comes back: heard again, in the same slot.
    boxes[2].start_bridge();
    assert!(
        wait_until(PATIENCE, || {
            publish(&mut [seen(&mut depth3, Some((7, 3)))], t0_us, 15);
            let m = mapserver(&boxes[0]);
            metric(&m, "remote_silent") == 0.0 && metric(&m, "remote_points") > 0.0
        }),
        "{:#?}",
        mapserver(&boxes[0])
    );
    let last = publish(&mut [seen(&mut depth3, Some((7, 3)))], t0_us, 30);
    let path = held(3);
    let back = optimizer.ask(motion_request(4, last, &colmap, Some(&path)), &gray);
    // The path is 8 s long and box 3's track was cut by its silence: associated again or
    // refused for too little overlap, but never another box's track.
    if back.holder.status == HolderStatus::Associated as u32 {
        assert_eq!(back.holder.track_id, track);
    }
    assert!(wait_until(PATIENCE, || metric(
        &boxes[0].domain.status_of("bridge"),
        "venue_silent"
    ) == 0.0));
}

/// Box 3's wall clock runs 0.3 s ahead of the others' (its time sync failed). Its heartbeats
/// still come, so it is not silent, but every box measures the offset, reports it, and
/// refuses its features, naming the box; and box 3 refuses theirs. Boxes 1 and 2, whose
/// clocks agree, take each other's.
#[test]
fn a_box_whose_clock_is_off_has_its_features_refused_and_named() {
    let (_, map) = shared_office_with_map(4.0);
    let ports = [free_port(), free_port(), free_port()];
    let boxes = start_venue("skew", &map, &|k| Endpoint {
        clock_ahead_s: (k == 2).then_some(0.3),
        ..on_loopback(ports, k)
    });
    let node1 = node_in(&boxes[0].domain, "e2e-skew-box1");
    let node3 = node_in(&boxes[2].domain, "e2e-skew-box3");
    let mut depth1 = Outbox::open(&node1, &DYNAMIC_FEATURES).expect("box 1 features");
    let mut depth3 = Outbox::open(&node3, &DYNAMIC_FEATURES).expect("box 3 features");
    let t0_us = wall_clock_ns() / 1000;
    let bridge = |k: usize| boxes[k].domain.status_of("bridge");
    assert!(
        wait_until(PATIENCE, || {
            publish(
                &mut [
                    seen(&mut depth1, Some((5, 1))),
                    seen(&mut depth3, Some((7, 3))),
                ],
                t0_us,
                15,
            );
            metric(&boxes[1].mapserver(), "remote_points") > 0.0
                && (0..3).all(|k| metric(&bridge(k), "refused_clock") > 0.0)
        }),
        "{:#?}",
        (0..3).map(bridge).collect::<Vec<_>>()
    );
    for k in 0..3 {
        let status = bridge(k);
        let offset = metric(&status, "venue_max_clock_offset_ms");
        assert!((250.0..=350.0).contains(&offset), "box {}: {status}", k + 1);
        assert_eq!(metric(&status, "venue_silent"), 0.0, "{status}");
    }
    // Box 1 and box 2 name box 3 and what to do; box 3 names box 1.
    for (k, culprit) in [(0, "b3"), (1, "b3"), (2, "b1")] {
        let status = bridge(k);
        let error = status["last_error"].as_str().unwrap_or("");
        assert!(
            error.contains(&format!("box {culprit}: its clock is"))
                && error.contains("fix its time sync"),
            "box {}: {status}",
            k + 1
        );
    }
    // "box b1: b2 ok 0.1s -0.2ms, b3 ok 0.1s +299.6ms"
    let note = bridge(0)["note"].as_str().unwrap_or("").to_string();
    let b3 = note.split(", ").find(|e| e.contains("b3 ")).unwrap_or("");
    let b3_ms: f64 = b3
        .rsplit(' ')
        .next()
        .and_then(|t| t.strip_suffix("ms"))
        .and_then(|t| t.parse().ok())
        .unwrap_or(f64::NAN);
    assert!(
        b3.contains("b3 ok") && (250.0..=350.0).contains(&b3_ms),
        "{note}"
    );
    // Box 1 took nothing of box 3 (and box 2 sees nobody); box 3 nothing of box 1.
    assert_eq!(metric(&boxes[0].mapserver(), "remote_points"), 0.0);
    assert_eq!(metric(&boxes[2].mapserver(), "remote_points"), 0.0);
}

/// A LAN of network namespaces made for one test: a switch namespace holding a Linux bridge,
/// and one namespace per box joined to it by a veth pair, on private addresses that exist
/// only inside them. No other host is ever addressed. Removed when dropped.
struct Lan {
    prefix: String,
    subnet: u32,
    boxes: usize,
}

fn ip(args: &[&str]) {
    let out = std::process::Command::new("ip")
        .args(args)
        .output()
        .expect("ip runs");
    assert!(
        out.status.success(),
        "ip {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

impl Lan {
    /// [`Lan::new`] where this process is root; else None, saying the test was not run
    /// (network namespaces need CAP_NET_ADMIN; the loopback test still runs).
    fn if_root(boxes: usize, tag: char) -> Option<Self> {
        use std::os::unix::fs::MetadataExt;
        // /proc/self belongs to this process's effective user.
        if std::fs::metadata("/proc/self")
            .map(|m| m.uid())
            .unwrap_or(1)
            != 0
        {
            eprintln!("NOT RUN: a LAN of network namespaces needs root");
            return None;
        }
        Some(Self::new(boxes, tag))
    }

    /// A LAN of `boxes` boxes; `tag` tells apart the LANs of tests running side by side
    /// (names and subnet).
    fn new(boxes: usize, tag: char) -> Self {
        let pid = std::process::id();
        let lan = Self {
            prefix: format!("ev{}{tag}", pid % 100_000),
            subnet: (pid * 7 + tag as u32) % 250,
            boxes,
        };
        let switch = lan.switch();
        ip(&["netns", "add", &switch]);
        ip(&["-n", &switch, "link", "add", "br0", "type", "bridge"]);
        ip(&["-n", &switch, "link", "set", "br0", "up"]);
        for k in 0..boxes {
            let (ns, inside, outside) = (lan.netns(k), lan.inside(k), lan.outside(k));
            ip(&["netns", "add", &ns]);
            ip(&[
                "link", "add", &inside, "type", "veth", "peer", "name", &outside,
            ]);
            ip(&["link", "set", &inside, "netns", &ns]);
            ip(&["link", "set", &outside, "netns", &switch]);
            ip(&["-n", &switch, "link", "set", &outside, "master", "br0"]);
            ip(&["-n", &switch, "link", "set", &outside, "up"]);
            let address = format!("{}/24", lan.address(k));
            ip(&["-n", &ns, "addr", "add", &address, "dev", &inside]);
            ip(&["-n", &ns, "link", "set", &inside, "up"]);
            ip(&["-n", &ns, "link", "set", "lo", "up"]);
            // Zenoh's scouting multicasts on the LAN: its group goes out of the veth.
            ip(&["-n", &ns, "route", "add", "224.0.0.0/4", "dev", &inside]);
        }
        lan
    }
    fn switch(&self) -> String {
        format!("{}sw", self.prefix)
    }
    fn netns(&self, k: usize) -> String {
        format!("{}b{}", self.prefix, k + 1)
    }
    fn inside(&self, k: usize) -> String {
        format!("{}i{}", self.prefix, k + 1)
    }
    fn outside(&self, k: usize) -> String {
        format!("{}o{}", self.prefix, k + 1)
    }
    fn address(&self, k: usize) -> String {
        format!("10.251.{}.{}", self.subnet, k + 1)
    }
    /// Unplugs box `k`'s cable at the switch, or plugs it back.
    fn plug(&self, k: usize, up: bool) {
        let state = if up { "up" } else { "down" };
        ip(&["-n", &self.switch(), "link", "set", &self.outside(k), state]);
    }
}

impl Drop for Lan {
    fn drop(&mut self) {
        for ns in (0..self.boxes)
            .map(|k| self.netns(k))
            .chain([self.switch()])
        {
            let _ = std::process::Command::new("ip")
                .args(["netns", "del", &ns])
                .status();
        }
    }
}

#[test]
fn a_box_cut_off_the_lan_is_dropped_and_rejoins_when_its_link_returns() {
    let Some(lan) = Lan::if_root(3, 'c') else {
        return;
    };
    let (dataset, map) = shared_office_with_map(4.0);
    let boxes = start_lan_venue("lan", &map, &lan, false);
    let node1 = node_in(&boxes[0].domain, "e2e-lan-box1");
    let node2 = node_in(&boxes[1].domain, "e2e-lan-box2");
    let mut depth1 = Outbox::open(&node1, &DYNAMIC_FEATURES).expect("box 1 features");
    let mut depth2 = Outbox::open(&node2, &DYNAMIC_FEATURES).expect("box 2 features");
    let t0_us = wall_clock_ns() / 1000;
    let last = publish(
        &mut [
            seen(&mut depth1, Some((5, 1))),
            seen(&mut depth2, Some((7, 3))),
        ],
        t0_us,
        270,
    );
    assert!(
        wait_until(PATIENCE, || metric(&boxes[0].mapserver(), "remote_points")
            > 0.0),
        "{}",
        boxes[0].mapserver()
    );
    let own_points = metric(&boxes[0].mapserver(), "dynamic_points");

    // Box 2's cable is pulled: boxes 1 and 3 drop its layer; box 1 keeps its own and answers.
    lan.plug(1, false);
    assert!(
        wait_until(PATIENCE, || {
            let (one, three) = (boxes[0].mapserver(), boxes[2].mapserver());
            metric(&one, "remote_silent") == 1.0
                && metric(&one, "remote_points") == 0.0
                && metric(&three, "remote_silent") == 1.0
        }),
        "{:#?}",
        boxes
            .iter()
            .map(BoxUnderTest::mapserver)
            .collect::<Vec<_>>()
    );
    assert_eq!(metric(&boxes[0].mapserver(), "dynamic_points"), own_points);
    let optimizer = OptimizerClient::open(&node1);
    let (colmap, gray) = first_phone_query(&dataset);
    let path = held(1);
    let reply = optimizer.ask(motion_request(1, last, &colmap, Some(&path)), &gray);
    assert_eq!(reply.holder.track_id, 5, "{}", reply.holder.reason.as_str());
    // Box 2 itself hears nobody now, and says so.
    assert!(wait_until(PATIENCE, || metric(
        &boxes[1].domain.status_of("bridge"),
        "venue_silent"
    ) == 2.0));

    // Plugged back: box 2 rejoins, its new frames reach box 1.
    lan.plug(1, true);
    assert!(
        wait_until(PATIENCE, || {
            publish(&mut [seen(&mut depth2, Some((7, 3)))], t0_us, 15);
            let one = boxes[0].mapserver();
            metric(&one, "remote_silent") == 0.0 && metric(&one, "remote_points") > 0.0
        }),
        "{:#?}",
        boxes
            .iter()
            .map(BoxUnderTest::mapserver)
            .collect::<Vec<_>>()
    );
}

/// Boxes given no address of each other find each other on their LAN by Zenoh's multicast
/// scouting (`[bridge] scouting = true`, `connect = []`), the default on a box.
#[test]
fn boxes_on_one_lan_find_each_other_by_scouting() {
    let Some(lan) = Lan::if_root(3, 's') else {
        return;
    };
    let (_, map) = shared_office_with_map(4.0);
    // start_venue returns once every box's mapserver hears the other two.
    let boxes = start_lan_venue("scout", &map, &lan, true);
    for b in &boxes {
        let bridge = b.domain.status_of("bridge");
        assert_eq!(metric(&bridge, "venue_boxes"), 2.0, "{bridge}");
    }
}
