//! `evsbox localize --map MAP --camera CAMERA IMG…`: phone images placed against a static map
//! without daemons, by the optimizer's own step (`evsbox_optimizer::answer`, what the daemon
//! runs for a phone query), one answer per image in the phone API's shape.
//!
//! Owns: reading the camera argument (a string, a COLMAP camera JSON or a COLMAP
//! `cameras.txt`), picking the extractor of the map's descriptor kind, the answer's JSON.
//! Never: localization logic (evsbox-optimizer), or a pose without a localized status.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use evsbox_optimizer::layer::LayerPoints;
use evsbox_optimizer::localize::LocalizeSettings;
use evsbox_optimizer::{answer, MapView, Method};
use evsbox_schemas::gateway_to_optimizer::{LocalizeRequestHeader, LocalizeStatus};
use evsbox_static_map::build::load_rgb;
use evsbox_static_map::MappedMap;
use evsbox_vision::features::FeatureExtractor;
use serde::Serialize;

use crate::query::{parse_camera, CameraArg};

/// The optimizer's request for a photo of `camera` localized by `method` (no prior, no
/// motion); None for a camera model COLMAP does not define.
pub fn request_header(camera: &CameraArg, method: Method) -> Option<LocalizeRequestHeader> {
    let model = evsbox_vision::colmap_camera::model_by_name(&camera.model)?;
    let mut header = LocalizeRequestHeader::zeroed();
    header.camera.model = model.id;
    header.camera.width = camera.width;
    header.camera.height = camera.height;
    let n = camera.params.len().min(header.camera.params.len());
    header.camera.param_count = camera.params.len() as u32;
    header.camera.params[..n].copy_from_slice(&camera.params[..n]);
    header.method = method.id() as u32;
    Some(header)
}

/// A camera from `text`: a file (COLMAP camera JSON `{model, width, height, params}`, or a
/// COLMAP `cameras.txt`, whose first camera is taken) or `MODEL:w,h,params…`.
pub fn camera_arg(text: &str) -> anyhow::Result<CameraArg> {
    let path = Path::new(text);
    if !path.is_file() {
        return parse_camera(text);
    }
    let content =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    if content.trim_start().starts_with('{') {
        let camera: evsbox_dataset::layout::ColmapCamera = serde_json::from_str(&content)
            .with_context(|| format!("{}: a COLMAP camera JSON", path.display()))?;
        return Ok(CameraArg::from(&camera));
    }
    // cameras.txt: the map importer's own reader; its first camera.
    let cameras = evsbox_static_map::colmap::read_cameras_text(path).with_context(|| {
        format!(
            "{}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS… lines",
            path.display()
        )
    })?;
    let camera = cameras
        .first()
        .with_context(|| format!("{}: no camera line", path.display()))?;
    Ok(CameraArg {
        model: camera.model.name.to_string(),
        width: camera.width as u32,
        height: camera.height as u32,
        params: camera.params.clone(),
    })
}

/// One image's answer: the phone API's fields (`pose`, `accuracy`, `inliers`, `timings_ms`,
/// `method_note`), or `error` {code, message}.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct OfflineAnswer {
    /// The image file.
    pub image: String,
    /// Camera-to-world in the map frame, when localized.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pose: Option<evsbox_api::answer::PoseJson>,
    /// Claimed 1-σ accuracy.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accuracy: Option<evsbox_api::answer::AccuracyJson>,
    /// Inliers.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub inliers: Option<evsbox_api::answer::InliersJson>,
    /// Static map version.
    pub map_version: u64,
    /// Time spent: total (decode included) and in the optimizer's step, ms.
    pub timings_ms: evsbox_api::answer::TimingsJson,
    /// Why it was placed this way.
    #[serde(skip_serializing_if = "String::is_empty")]
    pub method_note: String,
    /// Why it was not placed: the phone API's codes (`not_localized`, `malformed`, `map_unavailable`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<evsbox_api::answer::ErrorBody>,
}

/// The map, its layers and the extractor of its descriptor kind, loaded once for many images.
pub struct OfflineLocalizer {
    static_layer: LayerPoints,
    empty: LayerPoints,
    map_version: u64,
    extractor: Box<dyn FeatureExtractor>,
    method: Method,
    settings: LocalizeSettings,
    next_id: u64,
}

impl OfflineLocalizer {
    /// Opens `map` (checksum verified) with the optimizer's `settings`; the extractor follows
    /// the map's descriptor kind (XFeat from `models_dir`, else ORB with `max_features`).
    pub fn open(
        map: &Path,
        method: Method,
        settings: LocalizeSettings,
        models_dir: &Path,
        max_features: usize,
    ) -> anyhow::Result<Self> {
        let mapped = MappedMap::open(map, true)?;
        let static_layer = LayerPoints::from_static_map(&mapped, &settings.retrieval)
            .with_context(|| format!("{}: the map has no descriptors", map.display()))?;
        let kind = static_layer.descriptors.kind;
        // A map's descriptor kind names the backend that makes its queries' features.
        let backend = kind.name();
        let chosen = evsbox_vision::backend::choose_configured(
            backend,
            &models_dir.to_string_lossy(),
            max_features,
            1,
        )
        .with_context(|| {
            format!(
                "{}: its descriptors are {kind:?}; queries need the same extractor",
                map.display()
            )
        })?;
        Ok(Self {
            static_layer,
            empty: LayerPoints::from_map_points(&[], kind),
            map_version: mapped.version(),
            extractor: chosen.extractor,
            method,
            settings,
            next_id: 1,
        })
    }

    /// The answer for the image at `path`, seen by `camera`.
    pub fn localize(&mut self, path: &Path, camera: &CameraArg) -> OfflineAnswer {
        let started = Instant::now();
        let image = path.display().to_string();
        let fail = |code: &str, message: String, total: f64| OfflineAnswer {
            image: image.clone(),
            pose: None,
            accuracy: None,
            inliers: None,
            map_version: self.map_version,
            timings_ms: evsbox_api::answer::TimingsJson {
                total,
                optimizer: 0.0,
            },
            method_note: String::new(),
            error: Some(evsbox_api::answer::ErrorBody {
                code: code.to_string(),
                message,
            }),
        };
        let (w, h, rgb) = match load_rgb(path) {
            Ok(x) => x,
            Err(e) => return fail("malformed", e.to_string(), 0.0),
        };
        if (w, h) != (camera.width, camera.height) {
            return fail(
                "malformed",
                format!(
                    "the image is {w}×{h}, the camera says {}×{}",
                    camera.width, camera.height
                ),
                0.0,
            );
        }
        let Some(mut header) = request_header(camera, self.method) else {
            return fail(
                "malformed",
                format!("unknown camera model {}", camera.model),
                0.0,
            );
        };
        let gray = evsbox_vision::features::rgb_to_gray(&rgb);
        header.query_id = self.next_id;
        self.next_id += 1;
        let view = MapView {
            static_layer: Some(&self.static_layer),
            dynamic_layer: &self.empty,
            map_version: self.map_version,
        };
        // Offline: no box tracks anyone, so no holder.
        let reply = answer(
            &header,
            &gray,
            Some(&view),
            evsbox_optimizer::QueryBackends::features_only(&mut *self.extractor),
            self.method,
            &self.settings,
            &evsbox_schemas::gateway_to_optimizer::HolderReply::default(),
        )
        .reply;
        let total = started.elapsed().as_secs_f64() * 1e3;
        let reason = reply.reason.as_str().to_string();
        if reply.status != LocalizeStatus::Localized as u32 {
            let code = match reply.status {
                s if s == LocalizeStatus::NotLocalized as u32 => "not_localized",
                s if s == LocalizeStatus::InvalidRequest as u32 => "malformed",
                _ => "map_unavailable",
            };
            return fail(code, reason, total);
        }
        OfflineAnswer {
            image,
            pose: Some(evsbox_api::answer::PoseJson {
                position: reply.position,
                orientation: reply.orientation,
                frame: "map".into(),
            }),
            accuracy: Some(evsbox_api::answer::AccuracyJson {
                position_m: reply.accuracy_position_m,
                orientation_deg: reply.accuracy_orientation_deg,
            }),
            inliers: Some(evsbox_api::answer::InliersJson {
                static_map: reply.inliers_static,
                dynamic: reply.inliers_dynamic,
            }),
            map_version: self.map_version,
            timings_ms: evsbox_api::answer::TimingsJson {
                total,
                optimizer: reply.timings_ms[0] as f64,
            },
            method_note: reason,
            error: None,
        }
    }
}

/// The images of `paths`: files as given, directories as their JPEG and PNG files by name.
pub fn image_files(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for path in paths {
        if path.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(path)
                .with_context(|| format!("reading {}", path.display()))?
                .flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                        ["jpg", "jpeg", "png"].contains(&e.to_lowercase().as_str())
                    })
                })
                .collect();
            found.sort();
            files.extend(found);
        } else {
            files.push(path.clone());
        }
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_camera_comes_from_a_string_a_json_file_or_cameras_txt() {
        let dir = tempfile::tempdir().unwrap();
        let json = dir.path().join("camera.json");
        std::fs::write(
            &json,
            r#"{"model": "pinhole", "width": 768, "height": 512, "params": [690.0, 690.5, 383.5, 255.5]}"#,
        )
        .unwrap();
        let txt = dir.path().join("cameras.txt");
        std::fs::write(
            &txt,
            "# Camera list\n# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n1 PINHOLE 768 512 690 690.5 383.5 255.5\n",
        )
        .unwrap();
        let expected = CameraArg {
            model: "PINHOLE".into(),
            width: 768,
            height: 512,
            params: vec![690.0, 690.5, 383.5, 255.5],
        };
        assert_eq!(camera_arg(json.to_str().unwrap()).unwrap(), expected);
        assert_eq!(camera_arg(txt.to_str().unwrap()).unwrap(), expected);
        assert_eq!(
            camera_arg("PINHOLE:768,512,690,690.5,383.5,255.5").unwrap(),
            expected
        );
        std::fs::write(&txt, "1 PINHOLE 768\n").unwrap();
        let e = format!("{:#}", camera_arg(txt.to_str().unwrap()).unwrap_err());
        assert!(e.contains("CAMERA_ID MODEL WIDTH HEIGHT"), "{e}");
    }
}
