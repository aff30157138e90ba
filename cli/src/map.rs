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
    let posed: Vec<(String, PinholeCamera, Isometry3<f64>)> = table
        .into_iter()
        .map(|row| (row.name, camera, row.world_from_camera))
        .collect();
    build_posed(images, &posed, out, options, extractor)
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
    build_posed(images, &posed, out, options, extractor)
}

/// Loads the posed images (name, camera, world-from-camera) from `images` and builds the map.
fn build_posed(
    images: &Path,
    posed: &[(String, PinholeCamera, Isometry3<f64>)],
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

/// Human text of a map summary.
pub fn render_info(info: &MapInfo) -> String {
    format!(
        "map version {} (format {})\n  {} points, {} images, {} cameras, {} observations, mean track {:.2}\n  descriptors: {}\n  bounds: [{:.2}, {:.2}, {:.2}] .. [{:.2}, {:.2}, {:.2}] m\n  file: {} bytes\n",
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
        info.file_bytes
    )
}
