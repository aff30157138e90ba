//! Promise (issue #21 item 5): `evsbox eval` sweeps the paper's Tables 4–6 — `--blur` (the event
//! image's kernel, perception run again), `--alpha` (the fusion's weight) and `--layers` (the
//! dynamic layers a query sees) — with one row per session, method and setting, each carrying
//! its setting in the JSON; `--plot` draws APE and AOE over the sessions into a PNG; a value
//! outside what the daemons accept is refused with the choices named.

use std::process::Command;

use evsbox_e2e::{bin, shared_office_with_map, text};

#[test]
fn blur_alpha_and_layers_are_swept_and_plotted() {
    let (dataset, map) = shared_office_with_map(4.0);
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("orb.toml");
    std::fs::write(&config, "[features]\nbackend = \"orb\"\n").unwrap();
    let plot = dir.path().join("sessions.png");
    let eval = |extra: &[&str]| {
        Command::new(bin("evsbox"))
            .arg("--config")
            .arg(&config)
            .args(["eval", "--json", "--methods", "static,cvpo", "--dataset"])
            .arg(&dataset)
            .arg("--map")
            .arg(&map)
            .args(extra)
            .output()
            .unwrap()
    };
    let swept = eval(&[
        "--blur",
        "none,5",
        "--alpha",
        "0.5,2",
        "--layers",
        "short",
        "--plot",
        plot.to_str().unwrap(),
    ]);
    assert!(swept.status.success(), "{}", text(&swept));
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&swept.stdout).unwrap();
    // One session, two methods, two kernels, two weights.
    assert_eq!(rows.len(), 8, "{rows:#?}");
    for blur in [0, 5] {
        for alpha in [0.5, 2.0] {
            for method in ["static", "cvpo"] {
                let row = rows
                    .iter()
                    .find(|r| {
                        r["blur_kernel"] == blur && r["alpha"] == alpha && r["method"] == method
                    })
                    .unwrap_or_else(|| {
                        panic!("no {method} row for blur {blur}, α {alpha}: {rows:#?}")
                    });
                assert_eq!(row["layers"], "short", "{row}");
                assert_eq!(row["session"], "week1", "{row}");
                assert!(row["localized"].as_u64().unwrap() > 0, "{row}");
            }
        }
    }
    // The static map's answers do not depend on the fusion's weight.
    let static_ape = |blur: u64, alpha: f64| {
        rows.iter()
            .find(|r| r["blur_kernel"] == blur && r["alpha"] == alpha && r["method"] == "static")
            .unwrap()["ape_m"]
            .as_f64()
            .unwrap()
    };
    assert_eq!(static_ape(0, 0.5), static_ape(0, 2.0));
    let stderr = String::from_utf8_lossy(&swept.stderr);
    assert!(stderr.contains("run 4 of 4, blur 5, α 2"), "{stderr}");
    let (w, h, _, _) = evsbox_dataset::frames::read_png(&plot).unwrap();
    assert_eq!((w, h), (1400, 420));

    // The daemons accept no other kernel, and a weight must be positive.
    for (bad, named) in [
        (vec!["--blur", "4"], "choose none, 3, 5, 7 or 9"),
        (vec!["--alpha=-1"], "--alpha -1: give weights"),
    ] {
        let refused = eval(&bad);
        assert!(!refused.status.success(), "{bad:?} accepted");
        assert!(
            text(&refused).contains(named),
            "{bad:?}: {}",
            text(&refused)
        );
    }
}
