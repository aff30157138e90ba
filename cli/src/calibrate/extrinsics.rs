//! `evsbox calibrate extrinsics --recording DIR --tag-size M [--world-tags FILE]`: the RGB
//! camera's pose in the event camera's frame, and with tags of known world pose the box's
//! pose in the world, from AprilTag 36h11 detections in a recording (`evsbox record`) of a
//! blinking tag (`evsbox calibrate pattern --tag ID`) held at several places in front of the
//! box. The event camera sees the tag in its blinking-pixel frames, the RGB camera in the
//! frames of the same windows (the dark phase); printed tags on the venue's walls, still, are
//! seen by the RGB camera only and give the box↔world registration.
//!
//! Writes `extrinsics.json` (what the daemons read), `extrinsics.yaml` (OpenCV FileStorage:
//! `R`, `T` as stereoCalibrate gives them, event → RGB) and `extrinsics.report.json`, each
//! atomically; a better event↔RGB solve already there is kept without `--force`.
//!
//! Owns: reading the recording and the tag list, writing the files. Never: the solves
//! (`evsbox_vision::extrinsics`).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context};
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use evsbox_vision::apriltag::{detect, TagDetection};
use evsbox_vision::calibration::{
    ExtrinsicsFile, IntrinsicsFile, StoredPose, CALIBRATION_VERSION, EVENT_INTRINSICS, EXTRINSICS,
    RGB_INTRINSICS,
};
use evsbox_vision::extrinsics::{
    register_with_tags, solve_event_from_rgb, ExtrinsicsSettings, StereoTagView,
};
use evsbox_vision::features::GrayImage;

use super::{blink_frames, read_gray, soften, write_atomic};

/// `--world-tags FILE`: tags fixed in the venue at surveyed poses.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct WorldTags {
    /// File version.
    pub version: u32,
    /// The tags.
    pub tags: Vec<WorldTag>,
}

/// One tag of known pose.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct WorldTag {
    /// 36h11 id.
    pub id: u32,
    /// The tag frame (x right, y up, z out of the face; origin at its centre) in the world.
    pub world_from_tag: StoredPose,
}

/// What `--json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct ExtrinsicsResult {
    /// RGB camera in the event camera's frame.
    pub event_from_rgb: StoredPose,
    /// Baseline between the cameras, m.
    pub baseline_m: f64,
    /// RMS reprojection error of the event↔RGB solve over both cameras, px.
    pub rms_px: f64,
    /// Views (windows) used.
    pub views_used: usize,
    /// Views rejected as outliers (window names).
    pub views_rejected: Vec<String>,
    /// Windows with no tag seen by both cameras.
    pub views_without_common_tag: usize,
    /// The box (event camera) in the world, when tags of known pose were seen.
    pub world_from_event: Option<StoredPose>,
    /// RMS of the registration's tag corners in the RGB camera, px.
    pub registration_rms_px: Option<f64>,
    /// Position and orientation standard deviations of the registration (m, deg).
    pub registration_accuracy: Option<(f64, f64)>,
    /// World tags used.
    pub world_tags_seen: Vec<u32>,
    /// Files written (empty when a better calibration was kept).
    pub written: Vec<String>,
}

#[derive(Serialize)]
struct ViewReport {
    window: String,
    event_tags: Vec<u32>,
    rgb_tags: Vec<u32>,
    rgb_frame: Option<String>,
    rms_px: Option<(f64, f64)>,
    used: bool,
}

/// One row of `rgb/frames.csv`: event-clock time and file.
fn frame_index(recording: &Path) -> anyhow::Result<Vec<(u64, String)>> {
    let path = recording
        .join(evsbox_dataset::RGB_DIR)
        .join(evsbox_dataset::frames::INDEX_FILE);
    let index = evsbox_dataset::frames::read_index(&path)
        .with_context(|| "the recording's RGB index (record with evsbox record --out DIR)")?;
    let mut rows = Vec::new();
    for row in index {
        let t = row.event_t_us.with_context(|| {
            format!(
                "{}: frame {} was never paired with a trigger edge",
                path.display(),
                row.frame_id
            )
        })?;
        rows.push((t, row.file));
    }
    Ok(rows)
}

pub(super) fn read_intrinsics(
    dir: &Path,
    file: &str,
    command: &str,
) -> anyhow::Result<IntrinsicsFile> {
    let path = dir.join(file);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "reading {} (calibrate the camera first: evsbox calibrate {command})",
            path.display()
        )
    })?;
    let file: IntrinsicsFile =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if file.version > CALIBRATION_VERSION {
        bail!(
            "{}: version {} is newer than this build reads; update evsbox",
            path.display(),
            file.version
        );
    }
    Ok(file)
}

/// Reads `--world-tags FILE`.
pub fn read_world_tags(path: &Path) -> anyhow::Result<BTreeMap<u32, Isometry3<f64>>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let tags: WorldTags = serde_json::from_str(&text).with_context(|| {
        format!(
            "parsing {}: expected {{\"version\": 1, \"tags\": [{{\"id\": 7, \"world_from_tag\": {{\"rotation_wxyz\": [..], \"translation\": [..]}}}}]}}",
            path.display()
        )
    })?;
    if tags.version > CALIBRATION_VERSION {
        bail!(
            "{}: version {} is newer than this build reads; update evsbox",
            path.display(),
            tags.version
        );
    }
    let mut map = BTreeMap::new();
    for tag in &tags.tags {
        if map
            .insert(tag.id, tag.world_from_tag.to_isometry())
            .is_some()
        {
            bail!("{}: tag {} is listed twice", path.display(), tag.id);
        }
    }
    Ok(map)
}

/// Runs `evsbox calibrate extrinsics`; intrinsics are read from, and results written to, `out`.
pub fn extrinsics(
    recording: &Path,
    tag_size_m: f64,
    world_tags: Option<&Path>,
    window_ms: u64,
    out: &Path,
    force: bool,
) -> anyhow::Result<ExtrinsicsResult> {
    if !(tag_size_m > 0.0 && tag_size_m < 5.0) {
        bail!("--tag-size {tag_size_m}: the side of the tag's black square in metres, e.g. 0.12");
    }
    if !(50..=10_000).contains(&window_ms) {
        bail!("--window-ms must be within 50..10000, not {window_ms}");
    }
    let event = read_intrinsics(out, EVENT_INTRINSICS, "event-intrinsics")?;
    let rgb = read_intrinsics(out, RGB_INTRINSICS, "rgb-intrinsics")?;
    let known = match world_tags {
        Some(path) => read_world_tags(path)?,
        None => BTreeMap::new(),
    };
    let raw = recording.join(evsbox_dataset::EVENTS_FILE);
    let (w, h, windows) = blink_frames(&raw, window_ms)?;
    if (w, h) != (event.camera.width, event.camera.height) {
        bail!(
            "{}: {w}×{h} events, but the event intrinsics are for {}×{}",
            raw.display(),
            event.camera.width,
            event.camera.height
        );
    }
    let index = frame_index(recording)?;
    let mut views = Vec::with_capacity(windows.len());
    let mut reports = Vec::with_capacity(windows.len());
    let mut rgb_frames: Vec<Vec<TagDetection>> = Vec::new();
    for (k, (start, frame)) in windows.iter().enumerate() {
        let name = format!(
            "{:.2}–{:.2} s",
            *start as f64 / 1e6,
            (*start + window_ms * 1000) as f64 / 1e6
        );
        let frame = soften(frame, w as usize, h as usize)?;
        let event_tags = detect(&GrayImage::new(w as usize, h as usize, &frame)?)?;
        // The RGB frames of the window, nearest its centre first: the first one with every
        // tag the event camera saw (the screen's dark phase) is the view's.
        let centre = start + window_ms * 500;
        let mut candidates: Vec<&(u64, String)> = index
            .iter()
            .filter(|(t, _)| *t >= *start && *t < start + window_ms * 1000)
            .collect();
        candidates.sort_by_key(|(t, _)| t.abs_diff(centre));
        let mut chosen: Option<(String, Vec<TagDetection>)> = None;
        if !event_tags.is_empty() || !known.is_empty() {
            for (_, file) in candidates {
                let path = recording.join(evsbox_dataset::RGB_DIR).join(file);
                let (fw, fh, gray) = read_gray(&path)?;
                if (fw, fh) != (rgb.camera.width, rgb.camera.height) {
                    bail!(
                        "{}: {fw}×{fh}, the RGB intrinsics are for {}×{}",
                        path.display(),
                        rgb.camera.width,
                        rgb.camera.height
                    );
                }
                let found = detect(&GrayImage::new(fw as usize, fh as usize, &gray)?)?;
                if found.iter().any(|d| known.contains_key(&d.id)) {
                    rgb_frames.push(found.clone());
                }
                let has_all = event_tags
                    .iter()
                    .all(|e| found.iter().any(|r| r.id == e.id));
                if has_all && !event_tags.is_empty() {
                    chosen = Some((file.clone(), found));
                    break;
                }
            }
        }
        let rgb_tags = chosen.as_ref().map(|c| c.1.clone()).unwrap_or_default();
        eprintln!(
            "evsbox calibrate: window {}/{} {name}: event camera sees tags {:?}, RGB {:?}",
            k + 1,
            windows.len(),
            event_tags.iter().map(|d| d.id).collect::<Vec<_>>(),
            rgb_tags.iter().map(|d| d.id).collect::<Vec<_>>()
        );
        reports.push(ViewReport {
            window: name,
            event_tags: event_tags.iter().map(|d| d.id).collect(),
            rgb_tags: rgb_tags.iter().map(|d| d.id).collect(),
            rgb_frame: chosen.as_ref().map(|c| c.0.clone()),
            rms_px: None,
            used: false,
        });
        views.push(StereoTagView {
            event: event_tags,
            rgb: rgb_tags,
        });
    }
    let solution = solve_event_from_rgb(
        &views,
        tag_size_m,
        &event.camera,
        &rgb.camera,
        &ExtrinsicsSettings::default(),
    )?;
    for (k, report) in reports.iter_mut().enumerate() {
        report.rms_px = solution.view_rms_px[k];
        report.used = solution.used.contains(&k);
    }
    let registration = if known.is_empty() {
        None
    } else {
        Some(register_with_tags(
            &rgb_frames,
            &known,
            tag_size_m,
            &rgb.camera,
        )?)
    };
    let event_from_rgb = solution.event_from_rgb;
    let json_path = out.join(EXTRINSICS);
    let existing: Option<ExtrinsicsFile> = std::fs::read_to_string(&json_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let world_from_event = match (&registration, &existing) {
        (Some(r), _) => r.world_from_camera * event_from_rgb.inverse(),
        (None, Some(e)) => e.world_from_event.to_isometry(),
        (None, None) => Isometry3::identity(),
    };
    let mut result = ExtrinsicsResult {
        event_from_rgb: StoredPose::from_isometry(&event_from_rgb),
        baseline_m: event_from_rgb.translation.vector.norm(),
        rms_px: solution.rms_px,
        views_used: solution.used.len(),
        views_rejected: solution
            .rejected
            .iter()
            .map(|&k| reports[k].window.clone())
            .collect(),
        views_without_common_tag: solution.view_rms_px.iter().filter(|v| v.is_none()).count(),
        world_from_event: registration
            .as_ref()
            .map(|_| StoredPose::from_isometry(&world_from_event)),
        registration_rms_px: registration.as_ref().map(|r| r.rms_px),
        registration_accuracy: registration.as_ref().map(|r| r.accuracy),
        world_tags_seen: registration
            .as_ref()
            .map(|r| r.tags.clone())
            .unwrap_or_default(),
        written: Vec::new(),
    };
    if let Some(e) = &existing {
        if e.rms_px > 0.0 && e.rms_px < solution.rms_px && !force {
            eprintln!(
                "evsbox calibrate: kept {} (RMS {:.3} px beats this one's {:.3} px); pass --force to replace it",
                json_path.display(),
                e.rms_px,
                solution.rms_px
            );
            return Ok(result);
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let registration_source = match &registration {
        Some(r) => format!("box↔world from world tags {:?}", r.tags),
        None if existing.is_some() => "box↔world kept from the previous file".into(),
        None => "box↔world not registered (identity): run evsbox calibrate register --map MAP or pass --world-tags".into(),
    };
    let file = ExtrinsicsFile {
        version: CALIBRATION_VERSION,
        event_from_rgb: StoredPose::from_isometry(&event_from_rgb),
        world_from_event: StoredPose::from_isometry(&world_from_event),
        world_from_rgb: StoredPose::from_isometry(&(world_from_event * event_from_rgb)),
        rms_px: solution.rms_px,
        registration_rms_px: match (&registration, &existing) {
            (Some(r), _) => r.rms_px,
            (None, Some(e)) => e.registration_rms_px,
            (None, None) => 0.0,
        },
        registration_sigma_m: match (&registration, &existing) {
            (Some(r), _) => r.accuracy.0,
            (None, Some(e)) => e.registration_sigma_m,
            (None, None) => 0.0,
        },
        source: format!(
            "evsbox calibrate extrinsics: {} of {} windows of {window_ms} ms of {}, AprilTag 36h11 of {tag_size_m} m; {registration_source}",
            solution.used.len(),
            windows.len(),
            recording.display()
        ),
    };
    write_atomic(&json_path, serde_json::to_string_pretty(&file)?.as_bytes())?;
    let yaml_path = out.join("extrinsics.yaml");
    write_atomic(
        &yaml_path,
        opencv_yaml(&event_from_rgb, solution.rms_px)?.as_bytes(),
    )?;
    let report_path = out.join("extrinsics.report.json");
    let report = serde_json::json!({
        "version": CALIBRATION_VERSION,
        "command": "evsbox calibrate extrinsics",
        "recording": recording.display().to_string(),
        "tag_size_m": tag_size_m,
        "window_ms": window_ms,
        "rms_px": solution.rms_px,
        "views": reports,
        "registration": registration.as_ref().map(|r| serde_json::json!({
            "tags": r.tags,
            "corners": r.corners,
            "rms_px": r.rms_px,
            "position_sigma_m": r.accuracy.0,
            "orientation_sigma_deg": r.accuracy.1,
            "rgb_frames": rgb_frames.len(),
        })),
    });
    write_atomic(
        &report_path,
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    result.written = [json_path, yaml_path, report_path]
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    Ok(result)
}

/// OpenCV FileStorage of the extrinsics as `stereoCalibrate` writes them (first camera the
/// event camera): `R`, `T` map event-camera points into the RGB camera.
fn opencv_yaml(event_from_rgb: &Isometry3<f64>, rms_px: f64) -> anyhow::Result<String> {
    use super::StorageEntry;
    let rgb_from_event = event_from_rgb.inverse();
    let m = rgb_from_event.rotation.to_rotation_matrix().into_inner();
    // nalgebra stores columns first; FileStorage wants rows.
    let r: Vec<f64> = (0..3)
        .flat_map(|i| (0..3).map(move |j| m[(i, j)]))
        .collect();
    let t = rgb_from_event.translation.vector;
    super::opencv_storage_yaml(&[
        StorageEntry::Matrix("R", 3, 3, &r),
        StorageEntry::Matrix("T", 3, 1, &[t.x, t.y, t.z]),
        StorageEntry::Real("rms_px", rms_px),
    ])
}

/// The technician's summary.
pub fn render(result: &ExtrinsicsResult) -> String {
    let t = result.event_from_rgb.translation;
    let mut s = format!(
        "RGB camera in the event camera's frame: t = [{:.4}, {:.4}, {:.4}] m (baseline {:.1} mm), q = {:?}\nRMS {:.3} px over {} views",
        t[0], t[1], t[2], result.baseline_m * 1000.0, result.event_from_rgb.rotation_wxyz, result.rms_px, result.views_used
    );
    if !result.views_rejected.is_empty() {
        s.push_str(&format!(
            "; rejected (disagree with the others): {}",
            result.views_rejected.join(", ")
        ));
    }
    s.push('\n');
    if result.rms_px > 1.5 {
        s.push_str("RMS above 1.5 px: hold the tag still for each window and check both intrinsics (evsbox calibrate verify).\n");
    }
    match (&result.world_from_event, result.registration_rms_px) {
        (Some(p), Some(rms)) => s.push_str(&format!(
            "Box in the world: t = [{:.3}, {:.3}, {:.3}] m, from tags {:?}, RMS {rms:.3} px\n",
            p.translation[0], p.translation[1], p.translation[2], result.world_tags_seen
        )),
        _ => s.push_str("Box↔world not registered here (no --world-tags).\n"),
    }
    if result.written.is_empty() {
        s.push_str(
            "Nothing written: the existing extrinsics are better (--force replaces them).\n",
        );
    } else {
        s.push_str(&format!("Written: {}\n", result.written.join(", ")));
    }
    s
}
