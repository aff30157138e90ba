//! Promise: a COLMAP sparse model that evsbox did not make — written by COLMAP's own code
//! (pycolmap 4.2.1's synthetic reconstruction, in both the text and the binary format) —
//! survives `evsbox map import` → `evsbox map export --colmap-txt` with every camera, image
//! pose, 2D point and 3D point (position, colour, error, track) bit-identical, as COLMAP itself
//! reads the export back; and a changed export is caught.

use std::path::Path;
use std::process::Command;

use evsbox_e2e::{evsbox_ok as evsbox, python, text};

fn script() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("independent/colmap_models.py")
}

fn compare(a: &Path, b: &Path) -> (bool, serde_json::Value) {
    let output = Command::new(python())
        .arg(script())
        .args(["compare".as_ref(), a.as_os_str(), b.as_os_str()])
        .output()
        .expect("run pycolmap");
    let report = serde_json::from_slice(&output.stdout)
        .unwrap_or_else(|_| panic!("pycolmap compare printed no report: {}", text(&output)));
    (output.status.success(), report)
}

#[test]
fn colmap_models_round_trip_through_the_map_file() {
    let dir = tempfile::tempdir().unwrap();
    let made = Command::new(python())
        .arg(script())
        .arg("make")
        .arg(dir.path())
        .output()
        .expect("run pycolmap");
    assert!(
        made.status.success(),
        "pycolmap make failed: {}",
        text(&made)
    );
    let original = dir.path().join("txt");
    for format in ["txt", "bin"] {
        let map = dir.path().join(format!("{format}.evsmap"));
        let out = dir.path().join(format!("export-{format}"));
        let info: serde_json::Value = serde_json::from_str(&evsbox::<&std::ffi::OsStr>(&[
            "map".as_ref(),
            "import".as_ref(),
            "--colmap".as_ref(),
            dir.path().join(format).as_os_str(),
            "--out".as_ref(),
            map.as_os_str(),
            "--json".as_ref(),
        ]))
        .unwrap();
        assert_eq!(
            (
                info["cameras"].as_u64(),
                info["images"].as_u64(),
                info["points"].as_u64()
            ),
            (Some(2), Some(8), Some(60)),
            "{format}: {info}"
        );
        assert_eq!(info["descriptor_kind"], "none");
        for key in ["bbox_min", "bbox_max", "version"] {
            assert!(!info[key].is_null(), "map info lacks {key}");
        }
        evsbox(&[
            "map".as_ref(),
            "export".as_ref(),
            map.as_os_str(),
            "--colmap-txt".as_ref(),
            out.as_os_str(),
        ]);
        let (equal, report) = compare(&original, &out);
        assert!(
            equal,
            "{format}: the export differs from COLMAP's model: {report}"
        );
        assert_eq!(report["points"], 60);
    }
    // The comparison can fail: move one point by a millimetre.
    let out = dir.path().join("export-txt");
    let points = std::fs::read_to_string(out.join("points3D.txt")).unwrap();
    let mut lines: Vec<String> = points.lines().map(String::from).collect();
    let i = lines.iter().position(|l| !l.starts_with('#')).unwrap();
    let mut fields: Vec<String> = lines[i].split(' ').map(String::from).collect();
    fields[1] = format!("{}", fields[1].parse::<f64>().unwrap() + 0.001);
    lines[i] = fields.join(" ");
    std::fs::write(out.join("points3D.txt"), lines.join("\n") + "\n").unwrap();
    let (equal, report) = compare(&original, &out);
    assert!(
        !equal && report["differences"].to_string().contains("point"),
        "{report}"
    );
}
