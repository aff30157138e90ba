//! `evsbox calibrate register --map MAP --images DIR`: the box's pose in the static map (the
//! box↔map registration) from its own RGB images localized against the map by the
//! optimizer's code (static layer only), the stationary box's per-image poses combined into
//! one, with their spread. The event camera follows through the stored event↔RGB extrinsics.
//!
//! Updates `extrinsics.json` (world_from_event, world_from_rgb, the registration's quality)
//! and writes `registration.report.json`, atomically; a registration with a smaller stated
//! position σ already there is kept without `--force`.
//!
//! Owns: choosing the images, combining their poses, the files. Never: matching or PnP (the
//! optimizer's `localize`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

use evsbox_optimizer::localize::{localize, LayerPoints, LocalizeSettings};
use evsbox_optimizer::Method;
use evsbox_static_map::MappedMap;
use evsbox_vision::calibration::{ExtrinsicsFile, StoredPose, CALIBRATION_VERSION, EXTRINSICS};
use evsbox_vision::features::GrayImage;

use super::{images_in, read_gray, write_atomic};

/// Images localized at most (evenly spread over the input).
pub const MAX_IMAGES: usize = 20;
/// A per-image pose farther than this from the medoid is left out, m and degrees.
const AGREE_M: f64 = 0.10;
const AGREE_DEG: f64 = 3.0;

/// Feature extraction as configured (`[features]`); the backend follows the map's descriptors.
#[derive(Debug, Clone)]
pub struct FeatureSettings {
    /// Where the models are.
    pub models_dir: String,
    /// Features per image.
    pub max_features: usize,
    /// ONNX Runtime intra-op threads.
    pub intra_threads: usize,
}

/// What `--json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct RegisterResult {
    /// The box (event camera) in the map.
    pub world_from_event: StoredPose,
    /// The RGB camera in the map.
    pub world_from_rgb: StoredPose,
    /// Images localized and agreeing with the others.
    pub images_used: usize,
    /// Images localized but disagreeing (names).
    pub images_disagreeing: Vec<String>,
    /// Images not localized, with why.
    pub images_failed: Vec<(String, String)>,
    /// RMS distance of the used images' positions from the combined one, m.
    pub spread_m: f64,
    /// Largest angle of a used image's orientation from the combined one, deg.
    pub spread_deg: f64,
    /// Median position σ an image's pose states, m (what is stored as the quality).
    pub sigma_m: f64,
    /// Median static inliers per used image.
    pub median_inliers: usize,
    /// Files written (empty when a better registration was kept).
    pub written: Vec<String>,
}

fn angle_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b).to_degrees()
}

/// The poses' combination: the medoid, then the mean of the poses that agree with it.
fn combine(poses: &[Isometry3<f64>]) -> (Isometry3<f64>, Vec<usize>) {
    let cost = |i: usize| -> f64 {
        poses
            .iter()
            .map(|p| {
                (p.translation.vector - poses[i].translation.vector).norm()
                    + angle_deg(&p.rotation, &poses[i].rotation) / 30.0
            })
            .sum()
    };
    let medoid = (0..poses.len())
        .min_by(|&a, &b| cost(a).total_cmp(&cost(b)))
        .unwrap_or(0);
    let m = poses[medoid];
    let agreeing: Vec<usize> = (0..poses.len())
        .filter(|&i| {
            (poses[i].translation.vector - m.translation.vector).norm() <= AGREE_M
                && angle_deg(&poses[i].rotation, &m.rotation) <= AGREE_DEG
        })
        .collect();
    let n = agreeing.len().max(1) as f64;
    let t: Vector3<f64> = agreeing
        .iter()
        .map(|&i| poses[i].translation.vector)
        .sum::<Vector3<f64>>()
        / n;
    // Quaternions on the medoid's hemisphere, summed and normalized: the mean of nearby
    // rotations to second order.
    let reference = m.rotation.into_inner();
    let q: Quaternion<f64> = agreeing
        .iter()
        .map(|&i| {
            let q = poses[i].rotation.into_inner();
            if q.dot(&reference) < 0.0 {
                -q
            } else {
                q
            }
        })
        .fold(Quaternion::new(0.0, 0.0, 0.0, 0.0), |a, b| a + b);
    (
        Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_quaternion(q)),
        agreeing,
    )
}

/// The images of `input`: a directory of PNG/JPEG, or a recording (its `rgb/`).
fn inputs(input: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let rgb = input.join(evsbox_dataset::RGB_DIR);
    let dir = if rgb.join(evsbox_dataset::frames::INDEX_FILE).is_file() {
        rgb
    } else {
        input.to_path_buf()
    };
    let all = images_in(&dir)?;
    if all.len() <= MAX_IMAGES {
        return Ok(all);
    }
    Ok((0..MAX_IMAGES)
        .map(|k| all[k * all.len() / MAX_IMAGES].clone())
        .collect())
}

/// Runs `evsbox calibrate register`.
pub fn register(
    map: &Path,
    images: &Path,
    out: &Path,
    force: bool,
    features: &FeatureSettings,
) -> anyhow::Result<RegisterResult> {
    let extrinsics_path = out.join(EXTRINSICS);
    let text = std::fs::read_to_string(&extrinsics_path).with_context(|| {
        format!(
            "reading {} (the event↔RGB extrinsics come first: evsbox calibrate extrinsics)",
            extrinsics_path.display()
        )
    })?;
    let mut extrinsics: ExtrinsicsFile = serde_json::from_str(&text)
        .with_context(|| format!("parsing {}", extrinsics_path.display()))?;
    if extrinsics.version > CALIBRATION_VERSION {
        bail!(
            "{}: version {} is newer than this build reads; update evsbox",
            extrinsics_path.display(),
            extrinsics.version
        );
    }
    let rgb = super::extrinsics::read_intrinsics(
        out,
        evsbox_vision::calibration::RGB_INTRINSICS,
        "rgb-intrinsics",
    )?;
    let mapped =
        MappedMap::open(map, true).with_context(|| format!("opening {}", map.display()))?;
    let settings = LocalizeSettings::default();
    let static_layer = LayerPoints::from_static_map(&mapped, &settings.retrieval)
        .with_context(|| format!("{}: the map has no descriptors", map.display()))?;
    let kind = static_layer.descriptors.kind;
    // A map's descriptor kind names the backend that makes its queries' features.
    let backend = kind.name();
    let mut chosen = evsbox_vision::backend::choose_configured(
        backend,
        &features.models_dir,
        features.max_features,
        features.intra_threads,
    )?;
    let empty = LayerPoints::empty(kind);
    let files = inputs(images)?;
    let mut poses = Vec::new();
    let mut names = Vec::new();
    let mut sigmas = Vec::new();
    let mut inliers = Vec::new();
    let mut failed = Vec::new();
    for (k, file) in files.iter().enumerate() {
        let name = file
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("?")
            .to_string();
        let (w, h, gray) = read_gray(file)?;
        if (w, h) != (rgb.camera.width, rgb.camera.height) {
            bail!(
                "{}: {w}×{h}, the RGB intrinsics are for {}×{}",
                file.display(),
                rgb.camera.width,
                rgb.camera.height
            );
        }
        let image = GrayImage::new(w as usize, h as usize, &gray)?;
        match localize(
            &mut *chosen.extractor,
            None,
            &image,
            &rgb.camera,
            &static_layer,
            &empty,
            Method::Static,
            None,
            &settings,
        ) {
            Ok(answer) => {
                let (sigma_m, _) = evsbox_vision::pnp::accuracy(&answer.covariance);
                eprintln!(
                    "evsbox calibrate: {}/{} {name}: localized, {} inliers, σ {:.3} m",
                    k + 1,
                    files.len(),
                    answer.inliers_static,
                    sigma_m
                );
                poses.push(answer.world_from_camera);
                names.push(name);
                sigmas.push(sigma_m);
                inliers.push(answer.inliers_static);
            }
            Err(e) => {
                eprintln!("evsbox calibrate: {}/{} {name}: {e}", k + 1, files.len());
                failed.push((name, e.to_string()));
            }
        }
    }
    if poses.is_empty() {
        bail!(
            "none of the {} images localized against {}: is the map of this venue, and does the RGB camera see mapped parts of it?",
            files.len(),
            map.display()
        );
    }
    let (world_from_rgb, used) = combine(&poses);
    let spread_m = (used
        .iter()
        .map(|&i| (poses[i].translation.vector - world_from_rgb.translation.vector).norm_squared())
        .sum::<f64>()
        / used.len() as f64)
        .sqrt();
    let spread_deg = used
        .iter()
        .map(|&i| angle_deg(&poses[i].rotation, &world_from_rgb.rotation))
        .fold(0.0, f64::max);
    let mut used_sigmas: Vec<f64> = used.iter().map(|&i| sigmas[i]).collect();
    used_sigmas.sort_by(f64::total_cmp);
    let sigma_m = used_sigmas[used_sigmas.len() / 2];
    let mut used_inliers: Vec<usize> = used.iter().map(|&i| inliers[i]).collect();
    used_inliers.sort_unstable();
    let event_from_rgb = extrinsics.event_from_rgb.to_isometry();
    let world_from_event = world_from_rgb * event_from_rgb.inverse();
    let mut result = RegisterResult {
        world_from_event: StoredPose::from_isometry(&world_from_event),
        world_from_rgb: StoredPose::from_isometry(&world_from_rgb),
        images_used: used.len(),
        images_disagreeing: (0..poses.len())
            .filter(|i| !used.contains(i))
            .map(|i| names[i].clone())
            .collect(),
        images_failed: failed,
        spread_m,
        spread_deg,
        sigma_m,
        median_inliers: used_inliers[used_inliers.len() / 2],
        written: Vec::new(),
    };
    let existing = extrinsics.registration_sigma_m;
    if existing > 0.0 && existing < sigma_m && !force {
        eprintln!(
            "evsbox calibrate: kept the registration in {} (σ {existing:.3} m beats this one's {sigma_m:.3} m); pass --force to replace it",
            extrinsics_path.display()
        );
        return Ok(result);
    }
    extrinsics.version = CALIBRATION_VERSION;
    extrinsics.world_from_event = result.world_from_event;
    extrinsics.world_from_rgb = result.world_from_rgb;
    extrinsics.registration_sigma_m = sigma_m;
    extrinsics.registration_rms_px = 0.0;
    extrinsics.source = format!(
        "{}; box↔map registered by evsbox calibrate register against {} from {} of {} images",
        extrinsics.source.split("; box↔").next().unwrap_or_default(),
        map.display(),
        used.len(),
        files.len()
    );
    write_atomic(
        &extrinsics_path,
        serde_json::to_string_pretty(&extrinsics)?.as_bytes(),
    )?;
    let report_path = out.join("registration.report.json");
    let report = serde_json::json!({
        "version": CALIBRATION_VERSION,
        "command": "evsbox calibrate register",
        "map": map.display().to_string(),
        "images": images.display().to_string(),
        "result": &result,
        "per_image": names.iter().zip(&poses).zip(&sigmas).map(|((n, p), s)| serde_json::json!({
            "image": n,
            "world_from_rgb": StoredPose::from_isometry(p),
            "sigma_m": s,
        })).collect::<Vec<_>>(),
    });
    write_atomic(
        &report_path,
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    result.written = [extrinsics_path, report_path]
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    Ok(result)
}

/// The technician's summary.
pub fn render(result: &RegisterResult) -> String {
    let t = result.world_from_event.translation;
    let mut s = format!(
        "Box in the map: t = [{:.3}, {:.3}, {:.3}] m, q = {:?}\n{} images agree (spread {:.1} mm, {:.2}°; σ {:.1} mm each, median {} inliers)",
        t[0], t[1], t[2], result.world_from_event.rotation_wxyz, result.images_used,
        result.spread_m * 1000.0, result.spread_deg, result.sigma_m * 1000.0, result.median_inliers
    );
    if !result.images_disagreeing.is_empty() {
        s.push_str(&format!(
            "; disagreeing: {}",
            result.images_disagreeing.join(", ")
        ));
    }
    if !result.images_failed.is_empty() {
        s.push_str(&format!("; {} not localized", result.images_failed.len()));
    }
    s.push('\n');
    if result.spread_m > 0.05 {
        s.push_str("The images disagree by more than 5 cm: was the box moved while they were taken, or is the map outdated here?\n");
    }
    if result.written.is_empty() {
        s.push_str("Nothing written: the existing registration is better (--force replaces it).\n");
    } else {
        s.push_str(&format!("Written: {}\n", result.written.join(", ")));
    }
    s
}
