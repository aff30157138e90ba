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
    let mut progress = Progress::new("evsbox map build");
    let mut inputs = Vec::with_capacity(table.len());
    for (k, row) in table.iter().enumerate() {
        let (w, h, rgb) = load_rgb(&images.join(&row.name))?;
        if (w, h) != (camera.width, camera.height) {
            bail!(
                "{}: {w}×{h}, the camera is {}×{}",
                row.name,
                camera.width,
                camera.height
            );
        }
        inputs.push(PosedInput {
            name: row.name.clone(),
            camera,
            world_from_camera: row.world_from_camera,
            rgb,
        });
        progress.update_stage("loading images", k as u64 + 1, table.len() as u64);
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
