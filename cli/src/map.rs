//! `evsbox map`: import a COLMAP model, build a map from posed images, inspect and export it.
//!
//! Owns: argument handling and reports. Never: map logic (evsbox-mapserver's `static_map`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use evsbox_dataset::layout::{read_poses, ColmapCamera};
use evsbox_static_map::build::{
    attach_descriptors, build_with, load_rgb, BuildOptions, BuildReport, PosedInput,
};
use evsbox_static_map::{colmap, format, info, MapInfo, MappedMap};
use evsbox_vision::camera::PinholeCamera;
use nalgebra::Isometry3;

use crate::progress::Progress;

/// One posed image of an import: its path (under the images directory), camera and
/// world-from-camera.
pub type PosedFile = (String, PinholeCamera, Isometry3<f64>);

fn now_version() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(1)
}

/// `evsbox map import --colmap DIR [--images DIR] --out MAP`; returns the summary.
pub fn import(colmap_dir: &Path, images: Option<&Path>, out: &Path) -> anyhow::Result<MapInfo> {
    let mut map = colmap::read_model(colmap_dir)?;
    map.version = now_version();
    if let Some(dir) = images {
        let dropped = attach_descriptors(&mut map, dir, 4000, &mut |w| eprintln!("warning: {w}"))?;
        if dropped > 0 {
            eprintln!("note: {dropped} points had no ORB detection near any observation and were left out");
        }
    }
    let claims = evsbox_static_map::claims::calibrate(&mut map, &Default::default());
    eprintln!("{}", render_claims(claims.as_ref()));
    format::write(&map, out)?;
    Ok(info(out)?)
}

/// `evsbox map export MAP --colmap-txt DIR`.
pub fn export(map_path: &Path, dir: &Path) -> anyhow::Result<()> {
    let map = MappedMap::open(map_path, true)?.to_model()?;
    colmap::write_text(&map, dir)?;
    Ok(())
}

/// `evsbox map info MAP`.
pub fn show(map_path: &Path) -> anyhow::Result<MapInfo> {
    Ok(info(map_path)?)
}

pub(crate) fn pinhole_of(camera: &ColmapCamera, path: &Path) -> anyhow::Result<PinholeCamera> {
    use evsbox_vision::colmap_camera::{camera_from_colmap, model_by_name, CONVERTIBLE};
    let model = model_by_name(&camera.model).with_context(|| {
        format!(
            "{}: unknown camera model {}; use one of {}",
            path.display(),
            camera.model,
            CONVERTIBLE.join(", ")
        )
    })?;
    camera_from_colmap(model, camera.width, camera.height, &camera.params)
        .with_context(|| format!("{}: camera", path.display()))
}

/// `evsbox map build --images DIR --poses FILE [--camera FILE] --out MAP`.
pub fn build_map(
    images: &Path,
    poses: &Path,
    camera: Option<&Path>,
    out: &Path,
    options: &BuildOptions,
) -> anyhow::Result<(BuildReport, MapInfo)> {
    build_map_with(images, poses, camera, out, options, None)
}

/// [`build_map`] with the features of `extractor` (None or ORB: ORB on every core).
pub fn build_map_with(
    images: &Path,
    poses: &Path,
    camera: Option<&Path>,
    out: &Path,
    options: &BuildOptions,
    extractor: Option<&mut dyn evsbox_vision::features::FeatureExtractor>,
) -> anyhow::Result<(BuildReport, MapInfo)> {
    let table = read_poses(poses)?;
    let camera_path: PathBuf = camera
        .map(Path::to_path_buf)
        .unwrap_or_else(|| poses.with_file_name("camera.json"));
    let colmap_camera: ColmapCamera =
        serde_json::from_str(&std::fs::read_to_string(&camera_path).with_context(|| {
            format!(
                "reading the camera {} (pass --camera)",
                camera_path.display()
            )
        })?)
        .with_context(|| format!("parsing {}", camera_path.display()))?;
    let camera = pinhole_of(&colmap_camera, &camera_path)?;
    let posed: Vec<PosedFile> = table
        .into_iter()
        .map(|row| (row.name, camera, row.world_from_camera))
        .collect();
    build_posed(images, &posed, out, options, extractor)
}

/// The posed images of a COLMAP model (cameras and poses; points, if any, are not read):
/// (image name, camera, world-from-camera), at least two.
pub fn read_colmap_posed(colmap_dir: &Path) -> anyhow::Result<Vec<PosedFile>> {
    let model = colmap::read_model(colmap_dir)?;
    let mut posed = Vec::with_capacity(model.images.len());
    for image in &model.images {
        let camera = model
            .cameras
            .iter()
            .find(|c| c.id == image.camera_id)
            .with_context(|| {
                format!(
                    "{}: image {} names camera {}, which cameras.txt does not have",
                    colmap_dir.display(),
                    image.name,
                    image.camera_id
                )
            })?;
        let pinhole = camera.pinhole().with_context(|| {
            format!(
                "{}: camera {} ({:?}) has no pinhole equivalent; use PINHOLE, SIMPLE_PINHOLE or an OpenCV model",
                colmap_dir.display(),
                camera.id,
                camera.model
            )
        })?;
        posed.push((
            image.name.clone(),
            pinhole,
            evsbox_static_map::build::image_world_from_camera(image),
        ));
    }
    if posed.len() < 2 {
        bail!(
            "{}: {} posed image(s); a map needs at least two",
            colmap_dir.display(),
            posed.len()
        );
    }
    Ok(posed)
}

/// `evsbox map build --colmap DIR --images DIR --out MAP`: a map from a COLMAP model's posed
/// images (its cameras and poses; its points, if any, are not used: the map is triangulated
/// again with our features), as photogrammetry tools and surveys export them.
pub fn build_map_from_colmap(
    colmap_dir: &Path,
    images: &Path,
    out: &Path,
    options: &BuildOptions,
    extractor: Option<&mut dyn evsbox_vision::features::FeatureExtractor>,
) -> anyhow::Result<(BuildReport, MapInfo)> {
    let posed = read_colmap_posed(colmap_dir)?;
    build_posed(images, &posed, out, options, extractor)
}

/// The posed images of a nerfstudio / instant-ngp `transforms.json` (what phone scanning apps
/// export): per-file `transform_matrix` camera-to-world in OpenGL axes (x right, y up, z
/// backwards), intrinsics `fl_x fl_y cx cy w h` with optional OpenCV distortion `k1 k2 p1 p2`
/// at the top or per frame, in COLMAP's pixel convention (centres at +0.5), `file_path`
/// relative to the file's directory. Returns (file path, camera, world-from-camera in
/// OpenCV axes).
pub fn read_transforms(path: &Path) -> anyhow::Result<Vec<PosedFile>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let frames = json["frames"]
        .as_array()
        .with_context(|| format!("{}: no `frames` array", path.display()))?;
    let number = |frame: &serde_json::Value, key: &str| -> Option<f64> {
        frame[key].as_f64().or_else(|| json[key].as_f64())
    };
    let mut posed = Vec::with_capacity(frames.len());
    for (k, frame) in frames.iter().enumerate() {
        let what = |field: &str| format!("{}: frame {k}: {field}", path.display());
        let file = frame["file_path"]
            .as_str()
            .with_context(|| what("no file_path"))?
            .trim_start_matches("./")
            .to_string();
        let need = |key: &str| number(frame, key).with_context(|| what(&format!("no {key}")));
        let (w, h) = (need("w")?, need("h")?);
        let (fx, fy, cx, cy) = (
            need("fl_x")?,
            number(frame, "fl_y").unwrap_or(need("fl_x")?),
            need("cx")?,
            need("cy")?,
        );
        let distortion: Vec<f64> = ["k1", "k2", "p1", "p2"]
            .iter()
            .map(|key| number(frame, key).unwrap_or(0.0))
            .collect();
        let fisheye = json["camera_model"].as_str() == Some("OPENCV_FISHEYE");
        if fisheye {
            bail!("{}: camera_model OPENCV_FISHEYE is not supported by map build; undistort the images first", path.display());
        }
        // nerfstudio samples pixel i at i + 0.5 (COLMAP's convention); evsbox's cameras put
        // pixel centres at integers (OpenCV's).
        let (cx, cy) = (cx - 0.5, cy - 0.5);
        let colmap = ColmapCamera {
            model: if distortion.iter().any(|d| *d != 0.0) {
                "OPENCV"
            } else {
                "PINHOLE"
            }
            .into(),
            width: w as u32,
            height: h as u32,
            params: if distortion.iter().any(|d| *d != 0.0) {
                [vec![fx, fy, cx, cy], distortion].concat()
            } else {
                vec![fx, fy, cx, cy]
            },
        };
        let camera = pinhole_of(&colmap, path)?;
        let rows: Vec<Vec<f64>> = serde_json::from_value(frame["transform_matrix"].clone())
            .with_context(|| what("transform_matrix must be a 4×4 array of numbers"))?;
        if rows.len() < 3 || rows.iter().take(3).any(|r| r.len() != 4) {
            bail!("{}", what("transform_matrix must be 4×4"));
        }
        let m = nalgebra::Matrix3::from_fn(|r, c| rows[r][c]);
        // OpenGL to OpenCV camera axes: y and z flipped.
        let m = m * nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, -1.0, -1.0));
        let orthonormal = (m.transpose() * m - nalgebra::Matrix3::identity())
            .abs()
            .max()
            < 1e-3
            && m.determinant() > 0.0;
        if !orthonormal {
            bail!(
                "{}",
                what("transform_matrix's rotation is not orthonormal (scaled scenes are not supported)")
            );
        }
        let world_from_camera = Isometry3::from_parts(
            nalgebra::Translation3::new(rows[0][3], rows[1][3], rows[2][3]),
            nalgebra::UnitQuaternion::from_rotation_matrix(
                &nalgebra::Rotation3::from_matrix_unchecked(m),
            ),
        );
        posed.push((file, camera, world_from_camera));
    }
    if posed.len() < 2 {
        bail!(
            "{}: {} frame(s); a map needs at least two",
            path.display(),
            posed.len()
        );
    }
    Ok(posed)
}

/// `evsbox map build --transforms FILE --out MAP`: a map from a `transforms.json`
/// ([`read_transforms`]); the images are found relative to `images` (default: the file's
/// directory).
pub fn build_map_from_transforms(
    transforms: &Path,
    images: Option<&Path>,
    out: &Path,
    options: &BuildOptions,
    extractor: Option<&mut dyn evsbox_vision::features::FeatureExtractor>,
) -> anyhow::Result<(BuildReport, MapInfo)> {
    let posed = read_transforms(transforms)?;
    let dir = match images {
        Some(d) => d.to_path_buf(),
        None => transforms
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default(),
    };
    build_posed(&dir, &posed, out, options, extractor)
}

/// The posed images of a kapture dataset (NAVER LABS' format, v1.x): cameras from
/// `sensors/sensors.txt` (`id, name, camera, MODEL, w, h, params…`, COLMAP model names and
/// parameters, as stored — the same convention as `--colmap`), images from
/// `sensors/records_camera.txt` (`timestamp, device_id, image_path`, under
/// `sensors/records_data/`), poses from `sensors/trajectories.txt` (`timestamp, device_id, qw,
/// qx, qy, qz, tx, ty, tz`, world to device). Images without a pose are skipped and counted.
/// Returns (path under records_data, camera, world-from-camera) and the skipped count.
pub fn read_kapture(root: &Path) -> anyhow::Result<(Vec<PosedFile>, usize)> {
    let sensors = root.join("sensors");
    // Rows of a kapture CSV: comma-separated, spaces trimmed, `#` comments.
    let rows = |file: &str| -> anyhow::Result<Vec<Vec<String>>> {
        let path = sensors.join(file);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "reading {} (is {} a kapture dataset?)",
                path.display(),
                root.display()
            )
        })?;
        Ok(text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(|l| l.split(',').map(|f| f.trim().to_string()).collect())
            .collect())
    };
    let mut cameras = std::collections::HashMap::new();
    for (k, row) in rows("sensors.txt")?.into_iter().enumerate() {
        if row.get(2).map(String::as_str) != Some("camera") {
            continue;
        }
        let what = || {
            format!(
                "{}: camera line {}",
                sensors.join("sensors.txt").display(),
                k + 1
            )
        };
        if row.len() < 7 {
            bail!(
                "{}: expected id, name, camera, MODEL, width, height, params…",
                what()
            );
        }
        let number = |f: &String| {
            f.parse::<f64>()
                .with_context(|| format!("{}: `{f}` is not a number", what()))
        };
        let params: Vec<f64> = row[6..].iter().map(number).collect::<Result<_, _>>()?;
        let colmap = ColmapCamera {
            model: row[3].to_uppercase(),
            width: number(&row[4])? as u32,
            height: number(&row[5])? as u32,
            params,
        };
        cameras.insert(
            row[0].clone(),
            pinhole_of(&colmap, &sensors.join("sensors.txt"))?,
        );
    }
    let mut poses = std::collections::HashMap::new();
    for (k, row) in rows("trajectories.txt")?.into_iter().enumerate() {
        if row.len() != 9 {
            bail!(
                "{}: line {}: expected timestamp, device_id, qw, qx, qy, qz, tx, ty, tz",
                sensors.join("trajectories.txt").display(),
                k + 1
            );
        }
        let v: Vec<f64> = row[2..]
            .iter()
            .map(|f| f.parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| {
                format!(
                    "{}: line {}: not a number",
                    sensors.join("trajectories.txt").display(),
                    k + 1
                )
            })?;
        let camera_from_world = Isometry3::from_parts(
            nalgebra::Translation3::new(v[4], v[5], v[6]),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                v[0], v[1], v[2], v[3],
            )),
        );
        poses.insert(
            (row[0].clone(), row[1].clone()),
            camera_from_world.inverse(),
        );
    }
    let mut posed = Vec::new();
    let mut skipped = 0;
    for row in rows("records_camera.txt")? {
        if row.len() < 3 {
            continue;
        }
        let (Some(camera), Some(world_from_camera)) = (
            cameras.get(&row[1]),
            poses.get(&(row[0].clone(), row[1].clone())),
        ) else {
            skipped += 1;
            continue;
        };
        posed.push((
            format!("records_data/{}", row[2]),
            *camera,
            *world_from_camera,
        ));
    }
    if posed.len() < 2 {
        bail!(
            "{}: {} posed image(s); a map needs at least two",
            root.display(),
            posed.len()
        );
    }
    Ok((posed, skipped))
}

/// `evsbox map build --kapture DIR --out MAP`: a map from a kapture dataset's posed images
/// ([`read_kapture`]).
pub fn build_map_from_kapture(
    root: &Path,
    out: &Path,
    options: &BuildOptions,
    extractor: Option<&mut dyn evsbox_vision::features::FeatureExtractor>,
) -> anyhow::Result<(BuildReport, MapInfo)> {
    let (posed, skipped) = read_kapture(root)?;
    if skipped > 0 {
        eprintln!(
            "note: {skipped} image(s) of {} have no camera or pose and were left out",
            root.display()
        );
    }
    build_posed(&root.join("sensors"), &posed, out, options, extractor)
}

/// Loads the posed images (name, camera, world-from-camera) from `images` and builds the map.
fn build_posed(
    images: &Path,
    posed: &[PosedFile],
    out: &Path,
    options: &BuildOptions,
    extractor: Option<&mut dyn evsbox_vision::features::FeatureExtractor>,
) -> anyhow::Result<(BuildReport, MapInfo)> {
    let mut progress = Progress::new("evsbox map build");
    let mut inputs = Vec::with_capacity(posed.len());
    for (k, (name, camera, world_from_camera)) in posed.iter().enumerate() {
        let (w, h, rgb) = load_rgb(&images.join(name))?;
        if (w, h) != (camera.width, camera.height) {
            bail!(
                "{name}: {w}×{h}, the camera is {}×{}",
                camera.width,
                camera.height
            );
        }
        inputs.push(PosedInput {
            name: name.clone(),
            camera: *camera,
            world_from_camera: *world_from_camera,
            rgb,
        });
        progress.update_stage("loading images", k as u64 + 1, posed.len() as u64);
    }
    let (mut map, report) = build_with(&inputs, options, extractor, &mut |stage, done, total| {
        progress.update_stage(stage, done, total)
    })?;
    progress.finish();
    map.version = now_version();
    format::write(&map, out)?;
    Ok((report, info(out)?))
}

/// `evsbox map claims MAP [--out NEW]`: the held-out check of `map`; with `out`, the map is
/// written there with the measured scale, as a new content version.
pub fn claims(
    map_path: &Path,
    out: Option<&Path>,
) -> anyhow::Result<evsbox_static_map::claims::ClaimCheck> {
    let mut map = MappedMap::open(map_path, true)?.to_model()?;
    let check = evsbox_static_map::claims::calibrate(&mut map, &Default::default())
        .with_context(|| {
            format!(
                "{}: fewer than 3 of its {} images could be placed again without their own observations (too few images or points to check)",
                map_path.display(),
                map.images.len()
            )
        })?;
    if let Some(out) = out {
        map.version = now_version().max(map.version + 1);
        format::write(&map, out)?;
    }
    Ok(check)
}

/// Human text of `evsbox map claims`: each held-out image, then the summary.
pub fn render_claims_report(check: &evsbox_static_map::claims::ClaimCheck) -> String {
    let mut s =
        String::from("image                      points   error m  claimed m  error/claimed\n");
    for p in &check.placed {
        s.push_str(&format!(
            "{:<26} {:>6}  {:>8.4}  {:>9.4}  {:>13.2}\n",
            p.name,
            p.points,
            p.error_m,
            p.claimed_m,
            p.error_m / p.claimed_m.max(f64::MIN_POSITIVE)
        ));
    }
    s.push_str(&render_claims(Some(check)));
    s.push('\n');
    s
}

/// Human text of a map's held-out check of claimed accuracy.
pub fn render_claims(claims: Option<&evsbox_static_map::claims::ClaimCheck>) -> String {
    match claims {
        Some(c) => format!(
            "claimed accuracy: {} reference images placed again without their own observations, true error / claimed σ median {:.2}; claims on this map widened ×{:.2}",
            c.placed.len(),
            c.median_error_over_claimed,
            c.scale
        ),
        None => "claimed accuracy: not measured (fewer than 3 reference images could be placed again without their own observations); claims are the solver's".into(),
    }
}

/// Human text of a map summary.
pub fn render_info(info: &MapInfo) -> String {
    format!(
        "map version {} (format {})\n  {} points, {} images, {} cameras, {} observations, mean track {:.2}\n  descriptors: {}\n  bounds: [{:.2}, {:.2}, {:.2}] .. [{:.2}, {:.2}, {:.2}] m\n  claimed accuracy widened ×{:.2}\n  file: {} bytes\n",
        info.version,
        info.format_version,
        info.points,
        info.images,
        info.cameras,
        info.observations,
        info.mean_track_length,
        info.descriptor_kind,
        info.bbox_min[0],
        info.bbox_min[1],
        info.bbox_min[2],
        info.bbox_max[0],
        info.bbox_max[1],
        info.bbox_max[2],
        info.claim_scale,
        info.file_bytes
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_transforms_json_gives_opencv_poses_and_colmap_centred_intrinsics() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("transforms.json");
        // An OpenGL camera at (1, 2, 3) with identity rotation looks down the world's −z.
        let frame = |m: serde_json::Value| serde_json::json!({"file_path": "./images/a.png", "transform_matrix": m});
        let identity = serde_json::json!([[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]]);
        let text = serde_json::json!({
            "fl_x": 500.0, "fl_y": 510.0, "cx": 320.5, "cy": 240.5, "w": 640, "h": 480,
            "frames": [frame(identity.clone()), frame(identity)],
        });
        std::fs::write(&path, text.to_string()).unwrap();
        let posed = read_transforms(&path).unwrap();
        let (file, camera, wfc) = &posed[0];
        assert_eq!(file, "images/a.png");
        assert_eq!((camera.fx, camera.fy), (500.0, 510.0));
        assert!((camera.cx - 320.0).abs() < 1e-12 && (camera.cy - 240.0).abs() < 1e-12);
        let forward = wfc.rotation * nalgebra::Vector3::new(0.0, 0.0, 1.0);
        assert!((forward - nalgebra::Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        let down = wfc.rotation * nalgebra::Vector3::new(0.0, 1.0, 0.0);
        assert!(
            (down - nalgebra::Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12,
            "image y is down"
        );
        assert_eq!(
            wfc.translation.vector,
            nalgebra::Vector3::new(1.0, 2.0, 3.0)
        );
        // A scaled rotation, and a file without frames, are refused with the reason.
        let scaled = serde_json::json!([[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]);
        let text = serde_json::json!({"fl_x": 500.0, "cx": 320.5, "cy": 240.5, "w": 640, "h": 480,
            "frames": [frame(scaled.clone()), frame(scaled)]});
        std::fs::write(&path, text.to_string()).unwrap();
        let e = format!("{:#}", read_transforms(&path).unwrap_err());
        assert!(e.contains("orthonormal"), "{e}");
        std::fs::write(&path, "{}").unwrap();
        let e = format!("{:#}", read_transforms(&path).unwrap_err());
        assert!(e.contains("frames"), "{e}");
    }

    #[test]
    fn a_kapture_dataset_gives_its_posed_images_or_says_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let e = format!("{:#}", read_kapture(dir.path()).unwrap_err());
        assert!(
            e.contains("sensors.txt") && e.contains("kapture dataset"),
            "{e}"
        );
        let sensors = dir.path().join("sensors");
        std::fs::create_dir_all(&sensors).unwrap();
        std::fs::write(
            sensors.join("sensors.txt"),
            "# kapture format: 1.1\ncam0, , camera, PINHOLE, 640, 480, 500, 500, 319.5, 239.5\nimu, , accelerometer\n",
        )
        .unwrap();
        std::fs::write(
            sensors.join("records_camera.txt"),
            "0, cam0, a.jpg\n1, cam0, b.jpg\n2, cam0, unposed.jpg\n",
        )
        .unwrap();
        // World to device: a camera 2 m along world x has t = −2 along its own x.
        std::fs::write(
            sensors.join("trajectories.txt"),
            "0, cam0, 1, 0, 0, 0, -2, 0, 0\n1, cam0, 1, 0, 0, 0, 0, 0, 0\n",
        )
        .unwrap();
        let (posed, skipped) = read_kapture(dir.path()).unwrap();
        assert_eq!((posed.len(), skipped), (2, 1));
        assert_eq!(posed[0].0, "records_data/a.jpg");
        assert_eq!(
            posed[0].2.translation.vector,
            nalgebra::Vector3::new(2.0, 0.0, 0.0)
        );
        assert_eq!((posed[0].1.cx, posed[0].1.width), (319.5, 640));
        std::fs::write(sensors.join("trajectories.txt"), "0, cam0, 1, 0, 0\n").unwrap();
        let e = format!("{:#}", read_kapture(dir.path()).unwrap_err());
        assert!(
            e.contains("trajectories.txt") && e.contains("line 1"),
            "{e}"
        );
    }
}
