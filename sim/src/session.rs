//! One session of the box: the event stream (ESIM over the rendered event camera, with an
//! EXT_TRIGGER rising edge at each RGB exposure start and a falling edge at its end) streamed
//! into an EVT 3.0 RAW file, the RGB frames with motion blur and sensor noise plus their index,
//! the phone queries with ground truth and a drifting prior, and the per-frame ground truth of
//! the people.
//!
//! Owns: the session timeline. Never: holds a whole session's events in memory.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use evsbox_dataset::frames::{write_png_rgb, FrameRow, INDEX_HEADER};
use evsbox_dataset::objects;
use evsbox_evt::codec::evt3::Evt3Encoder;
use evsbox_evt::codec::{Event, EventFormat, TriggerEdge, TriggerEvent};
use evsbox_evt::raw_file::{RawHeader, RawWriter};

use crate::esim::{log_intensity, EsimConfig, EventSimulator};
use crate::exposure::{auto_exposure, develop};
use crate::lighting::{luminance, Lighting, LightingKind};
use crate::render::{render, Layer, MoversInView, Overlay, Rays, Shot};
use crate::rig::{phone_camera, BoxRig};
use crate::rng::stream;
use crate::solid::Solid;
use crate::spec::{QualitySettings, SessionSpec, SimError};
use crate::venue::Venue;
use crate::walkers::{people, PhoneTrace, Walker};
use evsbox_dataset::layout::{
    write_atomic, write_json, write_poses, ColmapCamera, PosedImage, SessionManifest,
};
use evsbox_vision::holder::{arkit_from_opencv_camera, z_up_from_odometry};

/// RGB frame period at 30 Hz, µs.
pub const FRAME_PERIOD_US: u64 = 33_333;
/// First exposure start on the box clock, µs.
pub const FIRST_EXPOSURE_US: u64 = 10_000;
/// Offset of the RGB camera's own clock from the box clock, ns, and its drift (20 ppm).
const RGB_CLOCK_OFFSET_NS: u64 = 5_000_000_000;
const RGB_CLOCK_DRIFT: f64 = 20e-6;
/// Adaptive time step: at most this many pixels of image motion between two samples.
const MAX_MOTION_PX: f64 = 0.5;
/// Time slot over which the step is chosen, µs.
const SLOT_US: u64 = 5_000;

/// Everything a session needs.
pub struct SessionInputs<'a> {
    /// The venue.
    pub venue: &'a Venue,
    /// The box.
    pub rig: &'a BoxRig,
    /// Which session.
    pub spec: &'a SessionSpec,
    /// Quality.
    pub settings: &'a QualitySettings,
    /// Dataset seed.
    pub seed: u64,
}

/// Rendered views of the box cameras over the static scene of a session.
struct BoxViews {
    event_rays: Rays,
    rgb_rays: Rays,
    event_base: Layer,
    rgb_base: Layer,
}

struct Frame {
    id: u64,
    start_us: u64,
    end_us: u64,
}

/// Pixel bounds and count of one object in one camera.
#[derive(Default, Clone, Copy)]
struct Footprint {
    bounds: Option<[usize; 4]>,
    pixels: u64,
}

impl Footprint {
    fn add(&mut self, x: usize, y: usize) {
        self.pixels += 1;
        self.bounds = Some(match self.bounds {
            None => [x, y, x, y],
            Some(b) => [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)],
        });
    }

    /// The file's form (gt/objects.csv); a camera is far below 2³² pixels.
    fn row(&self) -> objects::Footprint {
        objects::Footprint {
            bounds: self.bounds.map(|b| b.map(|v| v as u32)),
            pixels: self.pixels as u32,
        }
    }
}

/// Every person's drawn parts at `t_us` (several solids per person, sharing its id).
fn movers_at(walkers: &[Walker], t_us: u64) -> Vec<Solid> {
    walkers
        .iter()
        .flat_map(|w| w.parts_at(t_us as f64 * 1e-6))
        .collect()
}

fn io_error(path: &Path, e: impl std::fmt::Display) -> SimError {
    SimError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Largest image displacement of any mover corner between `t0` and `t1`, px.
fn max_motion_px(
    rays: &Rays,
    camera_from_world: &Isometry3<f64>,
    walkers: &[Walker],
    t0: u64,
    t1: u64,
) -> f64 {
    let mut worst: f64 = 0.0;
    for w in walkers {
        // The parts, not the body's box: a swinging limb moves faster than the body.
        let (a, b) = (
            w.parts_at(t0 as f64 * 1e-6).map(|p| p.corners()),
            w.parts_at(t1 as f64 * 1e-6).map(|p| p.corners()),
        );
        for (pa, pb) in a.as_flattened().iter().zip(b.as_flattened()) {
            let (ca, cb) = (camera_from_world * pa, camera_from_world * pb);
            if let (Some(ua), Some(ub)) = (rays.camera.project(&ca), rays.camera.project(&cb)) {
                worst = worst.max((ua - ub).norm());
            } else if ca.z > 0.0 || cb.z > 0.0 {
                // Crossing the image plane: take many small steps.
                worst = worst.max(50.0);
            }
        }
    }
    worst
}

/// Log intensity of the pixels of `tiles` with `movers` in the scene.
fn levels(overlay: &Overlay<'_>, tiles: &[usize], movers: &MoversInView<'_>) -> Vec<(usize, f32)> {
    let width = overlay.base.width;
    tiles
        .par_iter()
        .flat_map_iter(|&tile| {
            overlay.rays.tile_pixels(tile).map(move |(x, y)| {
                let (rgb, _) = overlay.pixel(x, y, movers);
                (y * width + x, log_intensity(luminance(rgb)))
            })
        })
        .collect()
}

fn footprints(overlay: &Overlay<'_>, movers: &[Solid]) -> BTreeMap<u32, Footprint> {
    let mut out: BTreeMap<u32, Footprint> = BTreeMap::new();
    let placed = overlay.place(movers);
    for &tile in placed.tiles() {
        for (x, y) in overlay.rays.tile_pixels(tile) {
            let (_, id) = overlay.pixel(x, y, &placed);
            if movers.iter().any(|m| m.id == id) {
                out.entry(id).or_default().add(x, y);
            }
        }
    }
    out
}

/// Writes the session into `dir` (which exists and is empty).
pub fn write_session(
    inputs: &SessionInputs<'_>,
    dir: &Path,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<SessionManifest, SimError> {
    let SessionInputs {
        venue,
        rig,
        spec,
        settings,
        seed,
    } = *inputs;
    let scene = venue.static_scene(spec.day);
    let lighting = venue.lighting(spec.lighting);
    let mut walkers = people(venue, &scene, seed, &spec.name);
    let phone = PhoneTrace::new(venue, &scene, seed, &spec.name);
    if settings.holder {
        walkers.push(phone.holder(holder_id(venue), seed, &spec.name));
    }
    let duration_us = (settings.duration_s * 1e6).round() as u64;
    for sub in [evsbox_dataset::RGB_DIR, "phone/images", "gt"] {
        std::fs::create_dir_all(dir.join(sub)).map_err(|e| io_error(&dir.join(sub), e))?;
    }

    let views = render_box_views(rig, &scene, &lighting);
    let world_from_rgb = rig.world_from_rgb();
    let event_overlay = Overlay {
        rays: &views.event_rays,
        world_from_camera: rig.world_from_event,
        base: &views.event_base,
        lighting: &lighting,
    };
    let rgb_overlay = Overlay {
        rays: &views.rgb_rays,
        world_from_camera: world_from_rgb,
        base: &views.rgb_base,
        lighting: &lighting,
    };
    let exposure = auto_exposure(&views.rgb_base.radiance, 200, 25_000);
    let frames: Vec<Frame> = {
        let mut rng = stream(seed, &format!("vsync/{}", spec.name));
        (0u64..)
            .map(|k| {
                // VSync → trigger input jitter of a few µs.
                let start = FIRST_EXPOSURE_US + k * FRAME_PERIOD_US + rng.random_range(0..8);
                Frame {
                    id: k,
                    start_us: start,
                    end_us: start + exposure.time_us as u64,
                }
            })
            .take_while(|f| f.end_us < duration_us)
            .collect()
    };

    // Event stream.
    let raw_path = dir.join(evsbox_dataset::EVENTS_FILE);
    let mut header = RawHeader::new(
        EventFormat::Evt3,
        rig.event_camera.width as u16,
        rig.event_camera.height as u16,
    );
    header.set("date", &spec.start_local().replace('T', " "));
    header.set("camera_integrator_name", "evsbox-sim");
    header.set(
        "serial_number",
        &format!("sim-{}-{seed}", venue.preset.name()),
    );
    let mut writer = RawWriter::create(&raw_path, &header).map_err(|e| io_error(&raw_path, e))?;
    let mut encoder = Evt3Encoder::new(rig.event_camera.width as u16);
    let esim_config = EsimConfig {
        noise_rate_hz: match spec.lighting {
            LightingKind::Day => 0.05,
            LightingKind::Night => 0.5,
        },
        ..EsimConfig::default()
    };
    let (w, h) = (views.event_base.width, views.event_base.height);
    let mut initial: Vec<f32> = views
        .event_base
        .radiance
        .iter()
        .map(|&r| log_intensity(luminance(r)))
        .collect();
    let movers0 = movers_at(&walkers, 0);
    let placed0 = event_overlay.place(&movers0);
    let tiles0 = placed0.tiles().to_vec();
    for (i, level) in levels(&event_overlay, &tiles0, &placed0) {
        initial[i] = level;
    }
    let mut esim = EventSimulator::new(
        w,
        h,
        esim_config,
        &initial,
        0,
        stream(seed, &format!("esim/{}", spec.name)).random(),
    );
    let mut triggers: Vec<Event> = frames
        .iter()
        .flat_map(|f| {
            [
                (f.start_us, TriggerEdge::Rising),
                (f.end_us, TriggerEdge::Falling),
            ]
        })
        .map(|(t_us, edge)| {
            Event::Trigger(TriggerEvent {
                t_us,
                channel: 0,
                edge,
            })
        })
        .collect();
    triggers.reverse(); // popped from the back in time order
    let camera_from_event_world = rig.world_from_event.inverse();
    let mut cd = Vec::new();
    let mut batch: Vec<Event> = Vec::new();
    let mut bytes = Vec::new();
    let (mut cd_count, mut trigger_count) = (0u64, 0u64);
    let mut previous_tiles = tiles0;
    let mut t_prev = 0u64;
    let mut frame_index = FrameWriter::new(
        dir,
        evsbox_dataset::RGB_DIR,
        exposure,
        settings.rgb_blur_samples,
    )?;
    // The frames nearest the queries again at the sensor's resolution (issue #21 item 4):
    // the static venue rendered once more at that size, the people over it per frame, with
    // the same exposure and a noise stream of their own (the cheap frames stay as they were).
    let sensor_views = settings.sensor_frames.then(|| {
        let rays = Rays::new(rig.rgb_sensor_camera(), 1);
        let base = render(&Shot {
            rays: &rays,
            world_from_camera: world_from_rgb,
            solids: &scene,
            lighting: &lighting,
        });
        (rays, base)
    });
    let sensor_overlay = sensor_views.as_ref().map(|(rays, base)| Overlay {
        rays,
        world_from_camera: world_from_rgb,
        base,
        lighting: &lighting,
    });
    let mut sensor_index = match &sensor_overlay {
        Some(_) => {
            let folder = dir.join(evsbox_dataset::RGB_SENSOR_DIR);
            std::fs::create_dir_all(&folder).map_err(|e| io_error(&folder, e))?;
            Some(FrameWriter::new(
                dir,
                evsbox_dataset::RGB_SENSOR_DIR,
                exposure,
                settings.rgb_blur_samples,
            )?)
        }
        None => None,
    };
    let sensor_frame_ids: std::collections::BTreeSet<u64> = query_times_s(settings)
        .iter()
        .filter_map(|&t_s| {
            let t_us = (t_s * 1e6).round() as u64;
            frames
                .iter()
                .min_by_key(|f| ((f.start_us + f.end_us) / 2).abs_diff(t_us))
                .map(|f| f.id)
        })
        .collect();
    let mut sensor_rng = stream(seed, &format!("rgb-sensor-noise/{}", spec.name));
    let mut next_frame = 0usize;
    let mut objects_csv = format!("{}\n", objects::OBJECTS_HEADER);
    let mut develop_rng = stream(seed, &format!("rgb-noise/{}", spec.name));
    let mut slot_start = 0u64;
    while slot_start < duration_us {
        let slot_end = (slot_start + SLOT_US).min(duration_us);
        let motion = max_motion_px(
            &views.event_rays,
            &camera_from_event_world,
            &walkers,
            slot_start,
            slot_end,
        );
        let steps = ((motion / MAX_MOTION_PX).ceil() as u64).clamp(1, SLOT_US);
        for s in 1..=steps {
            let t = slot_start + (slot_end - slot_start) * s / steps;
            let movers = movers_at(&walkers, t);
            let placed = event_overlay.place(&movers);
            let tiles = placed.tiles().to_vec();
            let mut dirty = previous_tiles.clone();
            dirty.extend_from_slice(&tiles);
            dirty.sort_unstable();
            dirty.dedup();
            let samples = levels(&event_overlay, &dirty, &placed);
            cd.clear();
            esim.step(t, &samples, &mut cd);
            batch.extend(cd.iter().copied().map(Event::Cd));
            cd_count += cd.len() as u64;
            while triggers.last().is_some_and(|e| e.t_us() <= t) {
                if let Some(e) = triggers.pop() {
                    batch.push(e);
                    trigger_count += 1;
                }
            }
            previous_tiles = tiles;
            t_prev = t;
        }
        batch.sort_by_key(|e| e.t_us());
        bytes.clear();
        encoder
            .encode(&batch, &mut bytes)
            .map_err(|e| io_error(&raw_path, e))?;
        // A monitoring block per slot, as a real IMX636 interleaves its ERC counts (and the
        // bare OTHERS 0x0FF after them) with the events: nothing is dropped, in = out.
        let in_slot = batch.iter().filter(|e| matches!(e, Event::Cd(_))).count() as u32;
        encoder
            .monitoring_block(t_prev.max(slot_start), in_slot, in_slot, &mut bytes)
            .map_err(|e| io_error(&raw_path, e))?;
        writer
            .write_payload(&bytes)
            .map_err(|e| io_error(&raw_path, e))?;
        batch.clear();
        // RGB frames whose exposure has ended.
        while next_frame < frames.len() && frames[next_frame].end_us <= t_prev {
            let frame = &frames[next_frame];
            frame_index.write(frame, &rgb_overlay, &walkers, &mut develop_rng)?;
            if let (Some(writer), Some(overlay)) = (sensor_index.as_mut(), &sensor_overlay) {
                if sensor_frame_ids.contains(&frame.id) {
                    writer.write(frame, overlay, &walkers, &mut sensor_rng)?;
                }
            }
            let mid = (frame.start_us + frame.end_us) / 2;
            let movers = movers_at(&walkers, mid);
            let in_rgb = footprints(&rgb_overlay, &movers);
            let in_event = footprints(&event_overlay, &movers);
            for w in &walkers {
                let m = &w.solid_at(mid as f64 * 1e-6);
                let (a, b) = (
                    in_rgb.get(&m.id).copied().unwrap_or_default(),
                    in_event.get(&m.id).copied().unwrap_or_default(),
                );
                if a.pixels == 0 && b.pixels == 0 {
                    continue;
                }
                let row = objects::ObjectRow {
                    frame_id: frame.id,
                    t_us: mid,
                    object_id: m.id,
                    kind: "person".into(),
                    center: m.center,
                    half: m.half_extents,
                    yaw_rad: m.yaw_rad,
                    rgb: a.row(),
                    event: b.row(),
                };
                objects_csv.push_str(&row.line());
            }
            next_frame += 1;
        }
        progress(&format!("{} events", spec.name), slot_end, duration_us);
        slot_start = slot_end;
    }
    writer.finish().map_err(|e| io_error(&raw_path, e))?;
    frame_index.finish()?;
    if let Some(writer) = sensor_index {
        writer.finish()?;
    }
    let objects_path = dir.join(objects::OBJECTS_FILE);
    write_atomic(&objects_path, objects_csv.as_bytes()).map_err(|e| io_error(&objects_path, e))?;
    let changes_path = dir.join("gt/changes.json");
    write_json(&changes_path, &venue.changes_until(spec.day))
        .map_err(|e| io_error(&changes_path, e))?;

    let query_count = write_queries(
        inputs, &phone, &scene, &lighting, &walkers, dir, "phone", progress,
    )?;
    // A busy venue's other visitors (issue #23): their own walks, their own queries.
    let mut visitors = Vec::new();
    for k in 1..=settings.visitors {
        let folder = format!("visitors/{k}");
        let visitor = PhoneTrace::new(venue, &scene, seed, &format!("{}/visitor{k}", spec.name));
        write_queries(
            inputs, &visitor, &scene, &lighting, &walkers, dir, &folder, progress,
        )?;
        visitors.push(folder);
    }
    Ok(SessionManifest {
        name: spec.name.clone(),
        day: spec.day,
        lighting: spec.lighting_name().to_string(),
        start_local: spec.start_local(),
        duration_us,
        events: evsbox_dataset::EVENTS_FILE.into(),
        cd_events: cd_count,
        event_noise_rate_hz: Some(esim_config.noise_rate_hz),
        trigger_pairs: trigger_count / 2,
        rgb: "rgb".into(),
        rgb_frames: frames.len() as u64,
        rgb_exposure_us: exposure.time_us,
        rgb_gain: exposure.gain,
        queries: "phone/queries.csv".into(),
        query_count,
        people: walkers.len() as u64,
        objects: Some(objects::OBJECTS_FILE.into()),
        changes: Some("gt/changes.json".into()),
        visitors,
        rgb_sensor: settings
            .sensor_frames
            .then(|| evsbox_dataset::RGB_SENSOR_DIR.into()),
    })
}

/// The phone's query times in a session, s (the main phone's and every visitor's).
fn query_times_s(settings: &QualitySettings) -> Vec<f64> {
    (0..)
        .map(|k| 0.25 + k as f64 / settings.phone_rate_hz)
        .take_while(|&t| t < settings.duration_s)
        .collect()
}

fn render_box_views(rig: &BoxRig, scene: &[Solid], lighting: &Lighting) -> BoxViews {
    let event_rays = Rays::new(rig.event_camera, 1);
    let rgb_rays = Rays::new(rig.rgb_camera, 1);
    let event_base = render(&Shot {
        rays: &event_rays,
        world_from_camera: rig.world_from_event,
        solids: scene,
        lighting,
    });
    let rgb_base = render(&Shot {
        rays: &rgb_rays,
        world_from_camera: rig.world_from_rgb(),
        solids: scene,
        lighting,
    });
    BoxViews {
        event_rays,
        rgb_rays,
        event_base,
        rgb_base,
    }
}

/// RGB frames and their `frames.csv`, in one folder of the session.
struct FrameWriter<'a> {
    dir: &'a Path,
    folder: &'static str,
    index: String,
    exposure: crate::exposure::Exposure,
    blur_samples: usize,
}

impl<'a> FrameWriter<'a> {
    fn new(
        dir: &'a Path,
        folder: &'static str,
        exposure: crate::exposure::Exposure,
        blur_samples: usize,
    ) -> Result<Self, SimError> {
        Ok(Self {
            dir,
            folder,
            index: format!("{INDEX_HEADER}\n"),
            exposure,
            blur_samples: blur_samples.max(1),
        })
    }

    fn write(
        &mut self,
        frame: &Frame,
        overlay: &Overlay<'_>,
        walkers: &[Walker],
        rng: &mut impl Rng,
    ) -> Result<(), SimError> {
        let base = overlay.base;
        let mut radiance = base.radiance.clone();
        let n = self.blur_samples;
        let mut delta: Vec<[f32; 3]> = vec![[0.0; 3]; radiance.len()];
        let mut touched = vec![false; radiance.len()];
        for k in 0..n {
            let t = frame.start_us
                + ((frame.end_us - frame.start_us) as f64 * (k as f64 + 0.5) / n as f64) as u64;
            let movers = movers_at(walkers, t);
            let placed = overlay.place(&movers);
            for &tile in placed.tiles() {
                for (x, y) in overlay.rays.tile_pixels(tile) {
                    let i = y * base.width + x;
                    let (rgb, _) = overlay.pixel(x, y, &placed);
                    for c in 0..3 {
                        delta[i][c] += rgb[c] - base.radiance[i][c];
                    }
                    touched[i] = true;
                }
            }
        }
        for i in 0..radiance.len() {
            if touched[i] {
                for c in 0..3 {
                    radiance[i][c] += delta[i][c] / n as f32;
                }
            }
        }
        let pixels = develop(&radiance, self.exposure, rng);
        let name = format!("{:06}.png", frame.id);
        let path = self.dir.join(self.folder).join(&name);
        write_png_rgb(&path, base.width as u32, base.height as u32, &pixels)
            .map_err(|e| io_error(&path, e))?;
        let device_ns = RGB_CLOCK_OFFSET_NS
            + (frame.start_us as f64 * 1000.0 * (1.0 + RGB_CLOCK_DRIFT)).round() as u64;
        let row = FrameRow {
            frame_id: frame.id,
            device_timestamp_ns: device_ns,
            event_t_us: Some(frame.start_us),
            exposure_us: self.exposure.time_us,
            file: name,
        };
        self.index.push_str(&row.line());
        Ok(())
    }

    fn finish(self) -> Result<(), SimError> {
        let path = self
            .dir
            .join(self.folder)
            .join(evsbox_dataset::frames::INDEX_FILE);
        write_atomic(&path, self.index.as_bytes()).map_err(|e| io_error(&path, e))
    }
}

/// Solid id of the phone's holder (after the venue's people).
fn holder_id(venue: &Venue) -> u32 {
    crate::walkers::FIRST_PERSON_ID + venue.people as u32
}

/// VIO samples per query: 8 s at 10 Hz, ending at the query.
const MOTION_SPAN_S: f64 = 8.0;
const MOTION_STEP_S: f64 = 0.1;

/// The phone's VIO trajectory for a query at `t_s`, as `phone/motion/<image>.csv` holds it:
/// the true camera poses with the prior's drift (interpolated between the queries' drift
/// values in `drifts`, zero before the first), in an odometry frame that starts at the
/// phone's first pose, gravity-aligned, with y up and a yaw of its own, as ARKit gives it.
fn motion_csv(
    phone: &PhoneTrace,
    map_from_odometry: &Isometry3<f64>,
    drifts: &[(f64, Vector3<f64>, f64)],
    t_s: f64,
) -> String {
    let drift_at = |t: f64| -> (Vector3<f64>, f64) {
        let after = drifts.iter().position(|d| d.0 >= t);
        match after {
            None => drifts
                .last()
                .map_or((Vector3::zeros(), 0.0), |d| (d.1, d.2)),
            Some(0) => (Vector3::zeros(), 0.0),
            Some(i) => {
                let (a, b) = (drifts[i - 1], drifts[i]);
                let f = ((t - a.0) / (b.0 - a.0)).clamp(0.0, 1.0);
                (a.1 + (b.1 - a.1) * f, a.2 + (b.2 - a.2) * f)
            }
        }
    };
    let odometry_from_map = map_from_odometry.inverse();
    let mut csv = String::from("t_us,x,y,z,qw,qx,qy,qz\n");
    let steps = (MOTION_SPAN_S / MOTION_STEP_S).round() as i64;
    for j in (0..=steps).rev() {
        let t = t_s - j as f64 * MOTION_STEP_S;
        if t < 0.0 {
            continue;
        }
        let truth = phone.world_from_camera(t);
        let (drift, yaw_drift) = drift_at(t);
        let seen = Isometry3::from_parts(
            (truth.translation.vector + drift).into(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_drift) * truth.rotation,
        );
        let odometry = odometry_from_map * seen;
        let p = odometry.translation.vector;
        // The simulator's cameras have OpenCV axes; ARKit gives its camera's.
        let q = odometry.rotation * arkit_from_opencv_camera().inverse();
        csv.push_str(&format!(
            "{},{:.5},{:.5},{:.5},{:.6},{:.6},{:.6},{:.6}\n",
            (t * 1e6).round() as u64,
            p.x,
            p.y,
            p.z,
            q.w,
            q.i,
            q.j,
            q.k
        ));
    }
    csv
}

/// Renders the phone queries; returns their number.
#[allow(clippy::too_many_arguments)] // one phone's session: the world, its walk, its folder
fn write_queries(
    inputs: &SessionInputs<'_>,
    phone: &PhoneTrace,
    scene: &[Solid],
    lighting: &Lighting,
    walkers: &[Walker],
    dir: &Path,
    folder: &str,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<u64, SimError> {
    // The main phone keeps the streams it always had (the same seed, the same dataset); a
    // visitor's are its own.
    let streams = if folder == "phone" {
        String::new()
    } else {
        format!("/{folder}")
    };
    let SessionInputs {
        venue,
        spec,
        settings,
        seed,
        ..
    } = *inputs;
    // The holder's own body is behind the phone: its camera never sees it.
    let walkers: Vec<Walker> = walkers
        .iter()
        .filter(|w| w.id != holder_id(venue))
        .cloned()
        .collect();
    // The VIO's odometry frame: where the phone's session started, y up, a yaw of its own
    // (its own stream: the images' noise stays what it was before motion was written).
    let start = phone.world_from_camera(0.0).translation.vector;
    let odometry_yaw = stream(seed, &format!("vio/{}{streams}", spec.name))
        .random_range(0.0..std::f64::consts::TAU);
    let map_from_odometry = Isometry3::from_parts(
        start.into(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), odometry_yaw) * z_up_from_odometry(),
    );
    let motion_dir = dir.join(folder).join("motion");
    for sub in [motion_dir.clone(), dir.join(folder).join("images")] {
        std::fs::create_dir_all(&sub).map_err(|e| io_error(&sub, e))?;
    }
    let mut drifts: Vec<(f64, Vector3<f64>, f64)> = Vec::new();
    let camera = phone_camera(settings.resolution);
    let rays = Rays::new(camera, settings.phone_supersample);
    let times = query_times_s(settings);
    let mut rng = stream(seed, &format!("phone-noise/{}{streams}", spec.name));
    let step_noise = Normal::new(0.0, 0.03).map_err(|e| SimError::Internal(e.to_string()))?;
    let yaw_noise =
        Normal::new(0.0, 0.3f64.to_radians()).map_err(|e| SimError::Internal(e.to_string()))?;
    let (mut drift, mut yaw_drift) = (Vector3::zeros(), 0.0);
    let mut table = Vec::new();
    for (k, &t_s) in times.iter().enumerate() {
        let pose = phone.world_from_camera(t_s);
        let t_us = (t_s * 1e6).round() as u64;
        let mut solids = scene.to_vec();
        solids.extend(movers_at(&walkers, t_us));
        let layer = render(&Shot {
            rays: &rays,
            world_from_camera: pose,
            solids: &solids,
            lighting,
        });
        let exposure = auto_exposure(&layer.radiance, 100, 33_000);
        let pixels = develop(&layer.radiance, exposure, &mut rng);
        let name = format!("images/{k:06}.png");
        let path = dir.join(folder).join(&name);
        write_png_rgb(&path, camera.width, camera.height, &pixels)
            .map_err(|e| io_error(&path, e))?;
        // VIO-like prior: a random walk in position and heading since the first query.
        if k > 0 {
            drift += Vector3::new(
                step_noise.sample(&mut rng),
                step_noise.sample(&mut rng),
                0.0,
            );
            yaw_drift += yaw_noise.sample(&mut rng);
        }
        let prior = Isometry3::from_parts(
            (pose.translation.vector + drift).into(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_drift) * pose.rotation,
        );
        drifts.push((t_s, drift, yaw_drift));
        let motion_path = motion_dir.join(format!("{k:06}.csv"));
        write_atomic(
            &motion_path,
            motion_csv(phone, &map_from_odometry, &drifts, t_s).as_bytes(),
        )
        .map_err(|e| io_error(&motion_path, e))?;
        table.push(PosedImage {
            name,
            timestamp_us: Some(t_us),
            world_from_camera: pose,
            prior: Some(prior),
        });
        progress(
            &format!("{} {folder}", spec.name),
            k as u64 + 1,
            times.len() as u64,
        );
    }
    let path = dir.join(folder).join("queries.csv");
    write_poses(&path, &table).map_err(|e| io_error(&path, e))?;
    let camera_path = dir.join(folder).join("camera.json");
    write_json(&camera_path, &ColmapCamera::from(&camera))
        .map_err(|e| io_error(&camera_path, e))?;
    Ok(table.len() as u64)
}

/// Renders reference images of the static scene (the map's training split) into `dir`.
pub fn write_reference(
    venue: &Venue,
    settings: &QualitySettings,
    seed: u64,
    dir: &Path,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<usize, SimError> {
    std::fs::create_dir_all(dir.join("images")).map_err(|e| io_error(dir, e))?;
    let scene = venue.static_scene(0.0);
    let lighting = venue.lighting(LightingKind::Day);
    let camera = phone_camera(settings.resolution);
    let rays = Rays::new(camera, settings.phone_supersample);
    let mut rng = stream(seed, "reference");
    let poster = venue.poster_corners();
    let poster_centre = poster
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        / poster.len() as f64;
    let mut poses = Vec::new();
    // A few views of the poster from in front, then views from all over the floor.
    for k in 0..4 {
        let distance = 1.4 + 0.4 * k as f64;
        let side = (k as f64 - 1.5) * 0.35;
        let eye = Point3::new(
            poster_centre.x + distance,
            poster_centre.y + side,
            1.4 + 0.05 * k as f64,
        );
        poses.push(crate::rig::camera_looking(
            &eye,
            &(Point3::from(poster_centre) - eye),
        ));
    }
    let mut tries = 0;
    while poses.len() < settings.reference_images && tries < 100_000 {
        tries += 1;
        let x = rng.random_range(0.0..venue.size[0]);
        let y = rng.random_range(0.0..venue.size[1]);
        if !venue.is_free(x, y, &scene, 0.8) {
            continue;
        }
        let yaw: f64 = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let pitch: f64 = rng.random_range(-0.25..0.05);
        let eye = Point3::new(x, y, rng.random_range(1.2..1.8));
        let forward = Vector3::new(
            yaw.cos() * pitch.cos(),
            yaw.sin() * pitch.cos(),
            pitch.sin(),
        );
        poses.push(crate::rig::camera_looking(&eye, &forward));
    }
    let mut table = Vec::new();
    for (k, pose) in poses.iter().enumerate() {
        let layer = render(&Shot {
            rays: &rays,
            world_from_camera: *pose,
            solids: &scene,
            lighting: &lighting,
        });
        let exposure = auto_exposure(&layer.radiance, 100, 33_000);
        let pixels = develop(&layer.radiance, exposure, &mut rng);
        let name = format!("images/{k:06}.png");
        let path = dir.join(&name);
        write_png_rgb(&path, camera.width, camera.height, &pixels)
            .map_err(|e| io_error(&path, e))?;
        table.push(PosedImage {
            name,
            timestamp_us: None,
            world_from_camera: *pose,
            prior: None,
        });
        progress("reference images", k as u64 + 1, poses.len() as u64);
    }
    let path = dir.join("poses.csv");
    write_poses(&path, &table).map_err(|e| io_error(&path, e))?;
    let camera_path = dir.join("camera.json");
    write_json(&camera_path, &ColmapCamera::from(&camera))
        .map_err(|e| io_error(&camera_path, e))?;
    Ok(table.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::venue::ScenePreset;

    #[test]
    fn the_vio_motion_is_the_phones_path_in_an_odometry_frame_with_y_up() {
        let venue = Venue::new(ScenePreset::Office, 3);
        let scene = venue.static_scene(0.0);
        let phone = PhoneTrace::new(&venue, &scene, 3, "week1");
        let map_from_odometry = Isometry3::from_parts(
            phone.world_from_camera(0.0).translation.vector.into(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.0) * z_up_from_odometry(),
        );
        let csv = motion_csv(&phone, &map_from_odometry, &[], 9.0);
        let rows: Vec<Vec<f64>> = csv
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), 81, "8 s at 10 Hz, both ends");
        assert_eq!(rows.last().unwrap()[0], 9e6);
        for row in &rows {
            let t = row[0] / 1e6;
            let truth = phone.world_from_camera(t);
            let back = map_from_odometry * Point3::new(row[1], row[2], row[3]);
            assert!((back - Point3::from(truth.translation.vector)).norm() < 1e-4);
            // ARKit's camera looks along its −z; up in the odometry frame is +y.
            let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                row[4], row[5], row[6], row[7],
            ));
            let forward_odometry = q * -Vector3::z();
            let forward_map = map_from_odometry.rotation * forward_odometry;
            assert!((forward_map - truth.rotation * Vector3::z()).norm() < 1e-4);
        }
        // The odometry starts at the phone's first pose.
        let first = motion_csv(&phone, &map_from_odometry, &[], 0.0);
        let row: Vec<f64> = first
            .lines()
            .nth(1)
            .unwrap()
            .split(',')
            .map(|v| v.parse().unwrap())
            .collect();
        assert!(row[1].abs() + row[2].abs() + row[3].abs() < 1e-4, "{row:?}");
    }

    #[test]
    fn the_holder_walks_the_phones_path_behind_the_phone() {
        let venue = Venue::new(ScenePreset::Office, 3);
        let scene = venue.static_scene(0.0);
        let phone = PhoneTrace::new(&venue, &scene, 3, "week1");
        let holder = phone.holder(holder_id(&venue), 3, "week1");
        for k in 0..30 {
            let t = 1.0 + k as f64 * 0.3;
            let eye = phone.world_from_camera(t).translation.vector;
            let body = holder.solid_at(t);
            let apart = (body.center[0] - eye.x).hypot(body.center[1] - eye.y);
            assert!((apart - PhoneTrace::HOLD_AHEAD_M).abs() < 0.1, "{apart}");
        }
    }
}
