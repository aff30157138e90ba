//! The shipped binaries link none of the OpenCV modules whose Debian builds drag in a hundred
//! more libraries (imgcodecs links GDAL and GDCM; videoio and highgui link FFmpeg and GTK).
//! Loading them cost every `evsbox` command and daemon start about 90 ms before `main`; images
//! are decoded by `evsbox_vision::image_codec` instead. The check reads each binary's dynamic
//! section with `readelf`, from binutils, which the Rust toolchain's linker already needs.

use std::process::Command;

use evsbox_e2e::bin;

const SHIPPED: [&str; 8] = [
    "evsbox",
    "evsbox-capture",
    "evsbox-preprocess",
    "evsbox-tracker",
    "evsbox-depth",
    "evsbox-mapserver",
    "evsbox-optimizer",
    "evsbox-gateway",
];

const HEAVY: [&str; 4] = [
    "libopencv_imgcodecs",
    "libopencv_videoio",
    "libopencv_highgui",
    "libopencv_dnn",
];

#[test]
fn no_shipped_binary_needs_a_heavy_opencv_module() {
    let mut offenders = Vec::new();
    for name in SHIPPED {
        let out = Command::new("readelf")
            .arg("--dynamic")
            .arg(bin(name))
            .output()
            .expect("readelf runs (binutils)");
        assert!(out.status.success(), "readelf failed on {name}");
        let dynamic = String::from_utf8_lossy(&out.stdout);
        let needed: Vec<&str> = dynamic.lines().filter(|l| l.contains("(NEEDED)")).collect();
        assert!(!needed.is_empty(), "{name}: no NEEDED entries read");
        for line in needed {
            if let Some(heavy) = HEAVY.iter().find(|h| line.contains(*h)) {
                offenders.push(format!("{name} needs {heavy}"));
            }
        }
    }
    assert!(offenders.is_empty(), "{offenders:?}");
}
