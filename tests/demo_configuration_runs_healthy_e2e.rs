//! Promise: the configuration `make demo` runs (config/demo.toml, its paths moved to a
//! temporary directory: a synthetic office session, its static map built with XFeat, the XFeat
//! model that `make test` installs into .evsbox/models) brings every daemon up `running` —
//! none `degraded` — and after 20 s of the session every daemon still runs with no error
//! reported, no error counted, while the pipeline did its work: dynamic features reached the
//! mapserver. Start-up transients (tracks of a frame pair published before depth subscribed)
//! are counted as start-up drops, not as errors.
//!
//! Then the operator's page of that running demo, in a real browser (Debian's `chromium`,
//! headless, driven over the DevTools protocol): it shows each daemon's state, draws the
//! tracker's boxes on the event image, draws the static map from above, and lists a phone
//! query that `evsbox query` just sent, with its result. Its screenshot is saved
//! (`target/tmp/operator-page.png`; the README's picture is one of these).

use std::path::Path;
use std::time::{Duration, Instant};

use evsbox_dataset::layout::{read_poses, ColmapCamera};
use evsbox_e2e::{
    build_map, camera_arg, evsbox_ok, free_port, issue_token, metric, synthetic_week, wait_until,
    Domain, PATIENCE,
};
use evsbox_schemas::services::DAEMONS;

fn repo() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

#[test]
fn the_demo_configuration_runs_every_daemon_healthy() {
    let models = repo().join(".evsbox/models");
    assert!(
        models.join("xfeat/xfeat.onnx").is_file(),
        "{} has no XFeat model: run `evsbox models install xfeat --models-dir .evsbox/models` (make test does)",
        models.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let demo = dir.path();
    let dataset = synthetic_week(demo, "office", 8.0, None);
    assert_eq!(dataset, demo.join("office"));
    let map = demo.join("office-xfeat.evsmap");
    build_map(
        &dataset.join("reference"),
        &map,
        &[
            "--features",
            "xfeat",
            "--models-dir",
            models.to_str().unwrap(),
        ],
    );

    // The demo's own file, with only what must differ on a test machine changed: where its
    // files are, the port, no mDNS announcement, shared memory apart, and a looping replay so
    // that the session lasts the 20 s.
    let shipped = std::fs::read_to_string(repo().join("config/demo.toml")).unwrap();
    let (port, admin) = (free_port(), free_port());
    let moved = shipped
        .replace("\".evsbox/demo/", &format!("\"{}/", demo.display()))
        .replace(
            "\".evsbox/models\"",
            &format!("{:?}", models.display().to_string()),
        )
        .replace("127.0.0.1:8870", &format!("127.0.0.1:{port}"))
        .replace("127.0.0.1:8871", &format!("127.0.0.1:{admin}"))
        .replace("mdns_instance = \"evsbox-demo\"", "mdns_instance = \"\"")
        .replace(
            "[mapserver]\n",
            &format!(
                "[mapserver]\nshared_dir = {:?}\n",
                demo.join("shm").display().to_string()
            ),
        )
        .replace(
            "replay_pacing = \"realtime\"\n",
            "replay_pacing = \"realtime\"\nreplay_loop = true\n",
        );
    let unmoved: Vec<&str> = moved
        .lines()
        .filter(|l| !l.trim_start().starts_with('#') && l.contains("\".evsbox/"))
        .collect();
    assert!(unmoved.is_empty(), "demo paths not moved: {unmoved:?}");
    std::fs::create_dir_all(demo.join("shm")).unwrap();
    let mut domain = Domain::new("demo");
    let config = domain.config_file("demo.toml", &moved);
    let supervisor = domain.spawn_supervisor(&["--config", config.to_str().unwrap()]);

    let everyone_running = |statuses: &[serde_json::Value]| {
        DAEMONS.iter().all(|d| {
            statuses
                .iter()
                .any(|s| s["daemon"] == *d && s["alive"] == true && s["state"] == "running")
        })
    };
    assert!(
        wait_until(PATIENCE, || everyone_running(&domain.status())),
        "not every daemon came up running: {:#?}",
        domain.status()
    );
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_secs(1));
        let statuses = domain.status();
        assert!(everyone_running(&statuses), "{statuses:#?}");
    }
    let statuses = domain.status();
    for s in &statuses {
        let daemon = s["daemon"].as_str().unwrap();
        assert_eq!(s["last_error"], "", "{daemon}: {s}");
        assert_eq!(metric(s, "errors"), 0.0, "{daemon}: {s}");
        assert!(
            !s["note"].as_str().unwrap_or("").contains("fallback"),
            "{daemon}: {s}"
        );
    }
    let mapserver = statuses
        .iter()
        .find(|s| s["daemon"] == "mapserver")
        .unwrap();
    assert!(metric(mapserver, "feature_msgs_in") > 0.0, "{mapserver}");
    let depth = statuses.iter().find(|s| s["daemon"] == "depth").unwrap();
    // A busy machine may make depth shed a frame now and then (counted, not an error), but it
    // keeps up with the stream: most pairs become features.
    assert!(metric(depth, "frame_pairs_in") > 0.0, "{depth}");
    assert!(
        metric(depth, "shed_frames") <= 0.25 * metric(depth, "frame_pairs_in"),
        "depth is behind the stream: {depth}"
    );
    assert!(
        depth["note"].as_str().unwrap().contains("XFeat"),
        "the demo runs XFeat: {depth}"
    );
    operator_page_in_a_browser(admin, port, demo, &dataset);

    // Stopped as an operator stops it: every daemon with it.
    assert_eq!(
        domain.signal_and_wait(supervisor, nix::sys::signal::Signal::SIGTERM, PATIENCE),
        Some(0)
    );
}

/// Evaluates `expression` in the page; its value as a string (numbers and booleans too).
fn page_value(tab: &headless_chrome::Tab, expression: &str) -> String {
    let value = tab
        .evaluate(&format!("String({expression})"), false)
        .unwrap_or_else(|e| panic!("evaluating {expression}: {e}"))
        .value;
    value
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

/// The page's checks, on the admin listener at `admin`, the phone API at `port`.
fn operator_page_in_a_browser(admin: u16, port: u16, demo: &Path, dataset: &Path) {
    let chromium = Path::new("/usr/bin/chromium");
    assert!(
        chromium.is_file(),
        "no {}: deploy/test-prereqs.sh installs Debian's chromium (make test runs it)",
        chromium.display()
    );
    let browser = headless_chrome::Browser::new(
        headless_chrome::LaunchOptions::default_builder()
            .path(Some(chromium.to_path_buf()))
            .headless(true)
            // Tests run as root in CI, where chromium's sandbox cannot start.
            .sandbox(false)
            .window_size(Some((1400, 1700)))
            .idle_browser_timeout(Duration::from_secs(120))
            .build()
            .unwrap(),
    )
    .expect("start headless chromium");
    let tab = browser.new_tab().unwrap();
    tab.set_default_timeout(PATIENCE);
    tab.navigate_to(&format!("http://127.0.0.1:{admin}/"))
        .unwrap()
        .wait_until_navigated()
        .unwrap();
    let rows = "[...document.querySelectorAll('#daemons tr[data-daemon]')].map(r => r.dataset.daemon + '=' + r.dataset.state).join(' ')";
    let mut shown = String::new();
    assert!(
        wait_until(PATIENCE, || {
            shown = page_value(&tab, rows);
            DAEMONS
                .iter()
                .all(|d| shown.split(' ').any(|r| r == format!("{d}=running")))
        }),
        "the page does not show every daemon running: {shown:?}"
    );
    assert_eq!(
        page_value(&tab, "document.getElementById('link').textContent"),
        "live",
        "the SSE feed is connected"
    );
    // The event image, with the tracker's boxes drawn on it in the image's own pixels.
    let mut boxes = String::new();
    assert!(
        wait_until(PATIENCE, || {
            boxes = page_value(
                &tab,
                "document.querySelectorAll('#event-boxes rect.track').length",
            );
            boxes.parse::<u32>().unwrap_or(0) > 0
                && page_value(&tab, "document.getElementById('event-image').naturalWidth") == "320"
        }),
        "no boxes on a loaded 320-px event image: {boxes} boxes, image {}",
        page_value(&tab, "document.getElementById('event-image').naturalWidth")
    );
    assert_eq!(
        page_value(
            &tab,
            "document.getElementById('event-boxes').getAttribute('viewBox')"
        ),
        "0 0 320 180"
    );
    let box_x: f64 = page_value(
        &tab,
        "document.querySelector('#event-boxes rect.track').getAttribute('x')",
    )
    .parse()
    .unwrap();
    assert!(
        (0.0..320.0).contains(&box_x),
        "a box inside the image: x {box_x}"
    );
    // The static map from above, thinned but there.
    assert!(
        wait_until(PATIENCE, || page_value(
            &tab,
            "document.getElementById('topdown').dataset.staticPoints"
        )
        .parse::<u32>()
        .unwrap_or(0)
            > 100),
        "no static map drawn from above: {}",
        page_value(&tab, "document.getElementById('venue-info').textContent")
    );
    // A phone query appears with its result.
    let token = issue_token(&demo.join("tokens.json"), "browser-test-phone");
    let phone = dataset.join("sessions/week1/phone");
    let camera: ColmapCamera =
        serde_json::from_str(&std::fs::read_to_string(phone.join("camera.json")).unwrap()).unwrap();
    let query = &read_poses(&phone.join("queries.csv")).unwrap()[0];
    let answer = evsbox_ok(&[
        "query",
        "--url",
        &format!("http://127.0.0.1:{port}"),
        "--token",
        &token,
        "--image",
        phone.join(&query.name).to_str().unwrap(),
        "--camera",
        &camera_arg(&camera),
        "--timestamp",
        &query.timestamp_us.unwrap_or(0).to_string(),
    ]);
    let answer: serde_json::Value = serde_json::from_str(&answer).unwrap();
    let expected = if answer.get("pose").is_some() {
        "localized".to_string()
    } else {
        answer["error"]["code"].as_str().unwrap().to_string()
    };
    let listed =
        "[...document.querySelectorAll('#queries tr.query')].map(r => r.dataset.code).join(' ')";
    let mut codes = String::new();
    assert!(
        wait_until(PATIENCE, || {
            codes = page_value(&tab, listed);
            codes.split(' ').next() == Some(expected.as_str())
        }),
        "the query answered {expected} is not listed first: {codes:?}"
    );
    if expected == "localized" {
        assert!(
            wait_until(PATIENCE, || page_value(
                &tab,
                "document.getElementById('topdown').dataset.fixes"
            ) == "1"),
            "the fix is not drawn from above"
        );
    }
    // The calibration the demo's dataset ships.
    let calibration = page_value(&tab, "document.getElementById('calibration').textContent");
    assert!(
        calibration.contains("event_intrinsics.json") && calibration.contains("present"),
        "{calibration}"
    );
    let png = tab
        .capture_screenshot(
            headless_chrome::protocol::cdp::Page::CaptureScreenshotFormatOption::Png,
            None,
            None,
            true,
        )
        .unwrap();
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("operator-page.png");
    std::fs::write(&out, &png).unwrap();
    // The window's width; its height less the browser's own bars.
    let picture = image_size(&png);
    assert!(
        picture.is_some_and(|(w, h)| w == 1400 && h > 1000),
        "a screenshot of the window: {picture:?}"
    );
    eprintln!("operator page: {} ({} bytes)", out.display(), png.len());
}

/// Width and height from a PNG's IHDR.
fn image_size(png: &[u8]) -> Option<(u32, u32)> {
    (png.len() > 24 && &png[1..4] == b"PNG").then(|| {
        let be = |i: usize| u32::from_be_bytes([png[i], png[i + 1], png[i + 2], png[i + 3]]);
        (be(16), be(20))
    })
}
