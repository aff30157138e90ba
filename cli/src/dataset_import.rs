//! `evsbox dataset import`: an operator's posed photos — a COLMAP model, a nerfstudio /
//! instant-ngp `transforms.json` or a kapture dataset, the readers `evsbox map build` uses —
//! split into reference images and held-out queries, written as the dataset layout
//! (docs/dataset.md) so that `evsbox eval` scores the static localizer on them. The dataset
//! has no box recordings: its one session holds only `phone/`, and no `calibration/`.
//!
//! The dataset is assembled in a hidden sibling directory and renamed into place when
//! complete, as `evsbox sim` does; an existing `--out` is never overwritten.
//!
//! Owns: the split and the layout's files of an import. Never: feature extraction or maps.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};

use evsbox_dataset::durable::commit_rename;
use evsbox_dataset::layout::{
    write_json, write_poses, ColmapCamera, DatasetManifest, PosedImage, SessionEntry,
    SessionManifest, DATASET_FORMAT, DATASET_VERSION,
};
use evsbox_vision::camera::PinholeCamera;

use crate::map::{read_colmap_posed, read_kapture, read_transforms, PosedFile};

/// Where the posed photos come from.
#[derive(Debug, Clone, Copy)]
pub enum PosedSource<'a> {
    /// A COLMAP model (cameras, images; points are not read) and its images' directory.
    Colmap {
        /// The model's directory.
        model: &'a Path,
        /// The directory its image names are relative to.
        images: &'a Path,
    },
    /// A `transforms.json`; images relative to `images` or to the file's directory.
    Transforms {
        /// The file.
        file: &'a Path,
        /// The directory its `file_path`s are relative to, when not the file's.
        images: Option<&'a Path>,
    },
    /// A kapture dataset's root.
    Kapture {
        /// Its root (holding `sensors/`).
        root: &'a Path,
    },
}

impl PosedSource<'_> {
    /// The posed photos and the directory their names are relative to.
    fn read(&self) -> anyhow::Result<(Vec<PosedFile>, PathBuf)> {
        Ok(match *self {
            Self::Colmap { model, images } => (read_colmap_posed(model)?, images.to_path_buf()),
            Self::Transforms { file, images } => (
                read_transforms(file)?,
                images
                    .map(Path::to_path_buf)
                    .unwrap_or_else(|| file.parent().map(Path::to_path_buf).unwrap_or_default()),
            ),
            Self::Kapture { root } => {
                let (posed, skipped) = read_kapture(root)?;
                if skipped > 0 {
                    eprintln!(
                        "note: {skipped} image(s) of {} have no camera or pose and were left out",
                        root.display()
                    );
                }
                (posed, root.join("sensors"))
            }
        })
    }
}

/// Which photos are held out as queries.
#[derive(Debug, Clone, PartialEq)]
pub enum QuerySplit {
    /// Every n-th photo in name order (those whose index % n == n − 1), as benchmarks hold
    /// them out.
    Every(usize),
    /// The photos of these names.
    Names(BTreeSet<String>),
}

impl QuerySplit {
    /// Reads `--queries FILE`: one image name a line (as the source names them), `#`
    /// comments and blank lines skipped.
    pub fn from_list(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the query list {}", path.display()))?;
        let names: BTreeSet<String> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(str::to_string)
            .collect();
        if names.is_empty() {
            bail!("{}: no image names", path.display());
        }
        Ok(Self::Names(names))
    }
}

/// What an import wrote.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ImportReport {
    /// The dataset directory.
    pub dataset: PathBuf,
    /// Reference images.
    pub reference: usize,
    /// Query images.
    pub queries: usize,
    /// The session holding the queries.
    pub session: String,
}

/// The one camera of `photos`, or why there is none.
fn one_camera(photos: &[&PosedFile], what: &str) -> anyhow::Result<PinholeCamera> {
    let first = photos
        .first()
        .map(|p| p.1)
        .with_context(|| format!("no {what} images"))?;
    if let Some(other) = photos.iter().find(|p| p.1 != first) {
        bail!(
            "the {what} images have more than one camera ({} differs from {}): the dataset layout holds one camera per image folder; import each camera's photos apart",
            other.0,
            photos[0].0
        );
    }
    Ok(first)
}

/// Copies `photos` into `dir/images/` and writes `dir/camera.json` and the pose table
/// `dir/<table>`; the names in the table are `images/<source name>`.
fn write_folder(
    source_dir: &Path,
    photos: &[&PosedFile],
    camera: &PinholeCamera,
    dir: &Path,
    table: &str,
) -> anyhow::Result<()> {
    let mut rows = Vec::with_capacity(photos.len());
    for (name, _, world_from_camera) in photos {
        let relative = Path::new(name);
        if relative.is_absolute()
            || relative
                .components()
                .any(|c| matches!(c, std::path::Component::ParentDir))
        {
            bail!("{name}: image names must be relative paths inside the image directory");
        }
        let target = dir.join("images").join(relative);
        if let Some(parent) = target.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
        }
        let from = source_dir.join(relative);
        std::fs::copy(&from, &target)
            .with_context(|| format!("copying {} into the dataset", from.display()))?;
        rows.push(PosedImage {
            name: format!("images/{name}"),
            timestamp_us: None,
            world_from_camera: *world_from_camera,
            prior: None,
        });
    }
    let path = dir.join("camera.json");
    write_json(&path, &ColmapCamera::from(camera))
        .with_context(|| format!("writing {}", path.display()))?;
    let path = dir.join(table);
    write_poses(&path, &rows).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Imports `source` into a new dataset at `out`, holding out `split` as the queries of one
/// session named `session`, for a venue named `scene`.
pub fn import(
    source: &PosedSource<'_>,
    split: &QuerySplit,
    scene: &str,
    session: &str,
    out: &Path,
) -> anyhow::Result<ImportReport> {
    if out.exists() {
        bail!(
            "{} exists; choose another --out or remove it",
            out.display()
        );
    }
    if session.is_empty() || session.contains(['/', '\\']) || session.starts_with('.') {
        bail!("--session `{session}`: a plain directory name is needed");
    }
    let (mut posed, source_dir) = source.read()?;
    posed.sort_by(|a, b| a.0.cmp(&b.0));
    if let QuerySplit::Every(0) = split {
        bail!("--query-every must be at least 1");
    }
    let is_query = |index: usize, name: &str| match split {
        QuerySplit::Every(n) => index % n == n - 1,
        QuerySplit::Names(names) => names.contains(name),
    };
    if let QuerySplit::Names(names) = split {
        let known: BTreeSet<&str> = posed.iter().map(|p| p.0.as_str()).collect();
        if let Some(missing) = names.iter().find(|n| !known.contains(n.as_str())) {
            bail!("query `{missing}` is not a posed image of the source");
        }
    }
    let (mut queries, mut reference): (Vec<&PosedFile>, Vec<&PosedFile>) = (Vec::new(), Vec::new());
    for (index, photo) in posed.iter().enumerate() {
        if is_query(index, &photo.0) {
            queries.push(photo);
        } else {
            reference.push(photo);
        }
    }
    if reference.len() < 2 {
        bail!(
            "{} reference image(s) left after holding out the queries; a map needs at least two",
            reference.len()
        );
    }
    if queries.is_empty() {
        bail!("no image was held out as a query");
    }
    let reference_camera = one_camera(&reference, "reference")?;
    let query_camera = one_camera(&queries, "query")?;

    let partial = evsbox_dataset::durable::temporary_beside(out);
    let _ = std::fs::remove_dir_all(&partial);
    let written = (|| -> anyhow::Result<()> {
        write_folder(
            &source_dir,
            &reference,
            &reference_camera,
            &partial.join("reference"),
            "poses.csv",
        )?;
        let session_dir = partial.join("sessions").join(session);
        write_folder(
            &source_dir,
            &queries,
            &query_camera,
            &session_dir.join("phone"),
            "queries.csv",
        )?;
        let manifest = SessionManifest {
            name: session.into(),
            day: 0.0,
            lighting: "day".into(),
            start_local: String::new(),
            duration_us: 0,
            events: String::new(),
            cd_events: 0,
            event_noise_rate_hz: None,
            trigger_pairs: 0,
            rgb: String::new(),
            rgb_frames: 0,
            rgb_exposure_us: 0,
            rgb_gain: 0.0,
            queries: "phone/queries.csv".into(),
            query_count: queries.len() as u64,
            people: 0,
            objects: None,
            changes: None,
            visitors: Vec::new(),
            rgb_sensor: None,
        };
        write_json(&session_dir.join("session.json"), &manifest)?;
        let dataset = DatasetManifest {
            format: DATASET_FORMAT.into(),
            version: DATASET_VERSION,
            generator: format!("evsbox dataset import {}", env!("CARGO_PKG_VERSION")),
            scene: scene.into(),
            seed: None,
            quality: None,
            reference: Some("reference".into()),
            calibration: "calibration".into(),
            sessions: vec![SessionEntry {
                name: session.into(),
                dir: format!("sessions/{session}"),
                day: 0.0,
                lighting: "day".into(),
            }],
        };
        write_json(&partial.join("dataset.json"), &dataset)?;
        commit_rename(&partial, out).with_context(|| format!("renaming into {}", out.display()))
    })();
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&partial);
    }
    written?;
    Ok(ImportReport {
        dataset: out.to_path_buf(),
        reference: reference.len(),
        queries: queries.len(),
        session: session.into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A COLMAP text model of `n` images 0000.png… in a row, and the images (8×6 PNG).
    fn colmap_fixture(dir: &Path, n: usize) -> (PathBuf, PathBuf) {
        let model = dir.join("model");
        let images = dir.join("images");
        std::fs::create_dir_all(&model).unwrap();
        std::fs::create_dir_all(&images).unwrap();
        std::fs::write(
            model.join("cameras.txt"),
            "1 PINHOLE 8 6 10 10 4 3\n2 PINHOLE 8 6 12 12 4 3\n",
        )
        .unwrap();
        let mut lines = String::new();
        for i in 0..n {
            // The last image was taken with another camera.
            let camera = if i == n - 1 { 2 } else { 1 };
            lines.push_str(&format!(
                "{} 1 0 0 0 {} 0 0 {camera} {i:04}.png\n\n",
                i + 1,
                -(i as f64)
            ));
            evsbox_dataset::frames::write_png_rgb(
                &images.join(format!("{i:04}.png")),
                8,
                6,
                &[i as u8; 8 * 6 * 3],
            )
            .unwrap();
        }
        std::fs::write(model.join("images.txt"), lines).unwrap();
        std::fs::write(model.join("points3D.txt"), "").unwrap();
        (model, images)
    }

    #[test]
    fn a_colmap_model_becomes_a_dataset_with_held_out_queries() {
        let dir = tempfile::tempdir().unwrap();
        let (model, images) = colmap_fixture(dir.path(), 10);
        let source = PosedSource::Colmap {
            model: &model,
            images: &images,
        };
        let out = dir.path().join("dataset");
        // Every 4th of the first nine: 0003 and 0007 (0009 has the other camera and stays a
        // reference image … which then has two cameras: refused, naming it).
        let e = import(&source, &QuerySplit::Every(4), "facade", "photos", &out).unwrap_err();
        assert!(e.to_string().contains("0009.png"), "{e}");
        assert!(!out.exists(), "nothing is left of a refused import");
        let names: BTreeSet<String> = ["0003.png", "0007.png", "0009.png"]
            .map(String::from)
            .into();
        let e = import(&source, &QuerySplit::Names(names), "facade", "photos", &out).unwrap_err();
        assert!(e.to_string().contains("query images"), "{e}");
        let names: BTreeSet<String> = ["0003.png", "0009.png"].map(String::from).into();
        let e = import(&source, &QuerySplit::Names(names), "f", "p", &out).unwrap_err();
        assert!(e.to_string().contains("more than one camera"), "{e}");
        // Queries with their own camera are fine.
        let names: BTreeSet<String> = ["0009.png"].map(String::from).into();
        let report = import(&source, &QuerySplit::Names(names), "facade", "photos", &out).unwrap();
        assert_eq!((report.reference, report.queries), (9, 1));
        let manifest = evsbox_dataset::layout::read_manifest(&out).unwrap();
        assert_eq!(manifest.scene, "facade");
        assert_eq!(manifest.sessions[0].dir, "sessions/photos");
        let reference =
            evsbox_dataset::layout::read_poses(&out.join("reference/poses.csv")).unwrap();
        assert_eq!(reference.len(), 9);
        assert_eq!(reference[2].name, "images/0002.png");
        // camera_from_world t = (-2, 0, 0): the camera centre is at x = 2.
        assert!((reference[2].world_from_camera.translation.vector.x - 2.0).abs() < 1e-9);
        assert!(out.join("reference/images/0002.png").is_file());
        let phone = out.join("sessions/photos/phone");
        let queries = evsbox_dataset::layout::read_poses(&phone.join("queries.csv")).unwrap();
        assert_eq!(queries[0].name, "images/0009.png");
        let camera: ColmapCamera =
            serde_json::from_str(&std::fs::read_to_string(phone.join("camera.json")).unwrap())
                .unwrap();
        assert_eq!(camera.params[..2], [12.0, 12.0]);
        assert!(!out.join("sessions/photos/events.raw").exists());
        // An existing dataset is never overwritten; an unknown query name is named.
        let e = import(&source, &QuerySplit::Every(4), "f", "p", &out).unwrap_err();
        assert!(e.to_string().contains("exists"), "{e}");
        let names: BTreeSet<String> = ["nope.png".to_string()].into();
        let other = dir.path().join("other");
        let e = import(&source, &QuerySplit::Names(names), "f", "p", &other).unwrap_err();
        assert!(e.to_string().contains("nope.png"), "{e}");
        let e = import(&source, &QuerySplit::Every(4), "f", "../up", &other).unwrap_err();
        assert!(e.to_string().contains("--session"), "{e}");
    }
}
