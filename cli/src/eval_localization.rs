//! `evsbox eval --dataset DIR [--map MAP] [--methods static,direct,cvpo,joint] [--json]`: the
//! paper's Tables 2–3 on a dataset. The static map is the one given, or built from the
//! dataset's reference images; the dynamic map at each query's time comes from running the
//! perception stages (the same code as `evsbox eval perception`) over the session; each phone
//! query is localized with each method by the optimizer's own code and scored by equations
//! 11–12: APE = ‖x − x̂‖ (m), AOE = 2·acos|⟨q, q̂⟩| (deg), means over the localized queries,
//! with the share localized.
//!
//! Owns: the localization evaluation. Never: the solvers (evsbox-optimizer, evsbox-vision).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::Serialize;

use evsbox_dataset::frames::{read_index, FrameRow};
use evsbox_dataset::layout::{read_manifest, read_poses, ColmapCamera};
use evsbox_mapserver::dynamic_map::{DynamicMap, DynamicMapConfig};
use evsbox_optimizer::holder::{FloorAnchor, TrackFloorHistory};
use evsbox_optimizer::localize::{
    localize_features, localize_features_with, DynamicSearch, LayerPoints, LocalizeSettings,
    ViewNormalization,
};
use evsbox_optimizer::normalized::ObjectCrop;
use evsbox_optimizer::prior::{Prior, PriorSource};
use evsbox_optimizer::{answer, MapView, Method, QueryBackends};
use evsbox_schemas::depth_to_mapserver::DynamicFeature;
use evsbox_schemas::gateway_to_optimizer::{HolderStatus, LocalizeStatus};
use evsbox_schemas::optimizer_to_mapserver::layers;
use evsbox_schemas::optimizer_to_mapserver::TrackFloor;
use evsbox_static_map::build::load_rgb;
use evsbox_static_map::model::Appearance;
use evsbox_static_map::refresh::{MapObservation, RefreshSettings, BOX_CONTRIBUTOR};
use evsbox_static_map::store::{MapStore, Origin};
use evsbox_static_map::MappedMap;
use evsbox_vision::features::{rgb_to_gray, GrayImage};
use evsbox_vision::holder::AssociationSettings;
use evsbox_vision::stats::median;

use crate::eval::{evaluate_session_collecting, EvalSettings, ViewNormalizationMode};
use crate::localize::request_header;
use crate::query::{read_motion_samples, CameraArg};

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// Scene.
    pub scene: String,
    /// Session.
    pub session: String,
    /// Method.
    pub method: String,
    /// Mean APE over localized queries, m (None when none was localized).
    pub ape_m: Option<f64>,
    /// Mean AOE, deg.
    pub aoe_deg: Option<f64>,
    /// Median APE over localized queries, m (a few far-off fixes move the mean, not this).
    pub median_ape_m: Option<f64>,
    /// Queries localized.
    pub localized: usize,
    /// Queries.
    pub queries: usize,
    /// Queries localized within 0.5 m of the truth (AR content lands on the right object).
    pub within_half_m: usize,
    /// Median over localized queries of the true position error divided by the claimed
    /// `accuracy.position_m` (the largest position σ). A claim that means what it says gives
    /// 0.67–1.54: the median of |e| is 0.67 σ for an error along one axis and 1.54 σ for one
    /// spread evenly over three. Above that the answer claims more than it has.
    pub error_over_claimed: Option<f64>,
    /// Each localized query's true error / claimed σ, in query order (pooled over sessions by
    /// [`pooled_error_over_claimed`]; six or eight queries a session say little alone).
    #[serde(skip)]
    pub claim_ratios: Vec<f64>,
    /// Why the method was not run on this session (it needs the box's recording, which an
    /// imported photo dataset has none of).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub not_applicable: Option<String>,
    /// `joint+box`: what the holder's track did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub holder: Option<HolderCounts>,
    /// `--lifelong`: `frozen` (the map as built) or `living` (refreshed after every session
    /// from the sessions before it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub map: Option<String>,
    /// `--lifelong`: the map version the session was localized against.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub map_version: Option<u64>,
    /// `--lifelong`: that version's points.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub map_points: Option<usize>,
    /// The swept setting it ran with (`--alpha`, `--blur`, `--layers`), as fields of the row
    /// in JSON.
    #[serde(flatten)]
    pub swept: Swept,
}

/// The setting a sweep of `evsbox eval` ran a row with; all empty without a sweep.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Swept {
    /// `--alpha` (Table 5): the weight α of the dynamic estimate.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    /// `--blur` (Table 4): the event image's Gaussian kernel the perception ran with (0:
    /// none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub blur_kernel: Option<u32>,
    /// `--layers` (Table 6): the dynamic layers the queries saw, `short`, `long` or
    /// `short,long`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub layers: Option<String>,
}

impl Swept {
    /// How a table names the setting after the method: ` blur=none α=1.5 layers=short`.
    fn suffix(&self) -> String {
        let mut out = String::new();
        match self.blur_kernel {
            Some(0) => out.push_str(" blur=none"),
            Some(k) => out.push_str(&format!(" blur={k}")),
            None => {}
        }
        if let Some(alpha) = self.alpha {
            out.push_str(&format!(" α={alpha}"));
        }
        if let Some(layers) = &self.layers {
            out.push_str(&format!(" layers={layers}"));
        }
        out
    }
}

impl Row {
    /// The method as the table names it: `joint`, `joint:living` under `--lifelong`, and the
    /// swept setting after it (`cvpo α=1.5`, `cvpo blur=none`, `cvpo layers=short`).
    pub fn label(&self) -> String {
        let map = self
            .map
            .as_ref()
            .map(|m| format!(":{m}"))
            .unwrap_or_default();
        format!("{}{map}{}", self.method, self.swept.suffix())
    }
}

/// `joint+box`: the association of each query with a tracked person, and its use.
#[derive(Debug, Clone, Default, Serialize)]
pub struct HolderCounts {
    /// Queries associated with a track.
    pub associated: usize,
    /// Associated with a track more than [`WRONG_ASSOCIATION_M`] from the phone's true floor
    /// position at the query time: someone else.
    pub wrong_associations: usize,
    /// Refused (ambiguous, too little motion, no track covering the motion, none fitting).
    pub refused: usize,
    /// Answered from the track: the map could not place them, or the track ruled the map's
    /// pose out.
    pub placed_by_track: usize,
}

/// An associated track this far from the phone's true floor position is someone else's: the
/// holder's body is 0.35 m behind the phone and the depth's floor error about 0.3 m.
pub const WRONG_ASSOCIATION_M: f64 = 1.0;

/// Parses `--prior METRES,DEGREES` (both > 0).
pub fn parse_prior_sigmas(text: &str) -> anyhow::Result<(f64, f64)> {
    let parsed: Option<(f64, f64)> = text
        .split_once(',')
        .and_then(|(m, d)| Some((m.trim().parse().ok()?, d.trim().parse().ok()?)));
    match parsed {
        Some((m, d)) if m > 0.0 && d > 0.0 && m.is_finite() && d.is_finite() => Ok((m, d)),
        _ => bail!("--prior `{text}`: expected METRES,DEGREES, both above 0 (e.g. 0.3,3)"),
    }
}

/// APE (m) and AOE (deg) of `estimate` against `truth` (camera-to-world), eqs. 11–12.
pub fn errors(estimate: &nalgebra::Isometry3<f64>, truth: &nalgebra::Isometry3<f64>) -> (f64, f64) {
    let ape = (estimate.translation.vector - truth.translation.vector).norm();
    let dot = estimate
        .rotation
        .coords
        .dot(&truth.rotation.coords)
        .abs()
        .min(1.0);
    (ape, 2.0 * dot.acos().to_degrees())
}

/// Runs the evaluation.
pub fn evaluate(
    dataset: &Path,
    map: Option<&Path>,
    methods: &[Method],
    settings: &EvalSettings,
    localize_settings: &LocalizeSettings,
) -> anyhow::Result<Vec<Row>> {
    let manifest = read_manifest(dataset)?;
    // One extractor for the map (when built here) and every query: the map's features are the
    // configured backend's, so that the queries (and the dynamic features) match against it.
    let (backend, models_dir, max_features, threads) = &settings.features;
    let mut chosen =
        evsbox_vision::backend::choose_configured(backend, models_dir, *max_features, *threads)?;
    // The dynamic layer's matcher as configured: an evaluation that asks for LighterGlue and
    // cannot run it stops, rather than measuring the other matcher under its name.
    let mut dynamic_glue = match evsbox_optimizer::open_dynamic_matcher(
        settings.dynamic_matcher,
        Path::new(models_dir),
        *threads,
    ) {
        None => None,
        Some(Ok(glue)) => Some(glue),
        Some(Err(why)) => bail!("{}", why.reason),
    };
    // The envelope runs LighterGlue whenever it is installed, whatever the optimizer uses.
    let mut envelope_glue = if settings.crossview && dynamic_glue.is_none() {
        evsbox_vision::backend::open_lighterglue(Path::new(models_dir), *threads).ok()
    } else {
        None
    };
    let mut envelope = crate::eval_crossview::Envelope::default();
    let mut _built_map = None;
    let map_path: PathBuf = match map {
        Some(m) => m.to_path_buf(),
        None => {
            let Some(reference) = manifest.reference.as_ref().map(|r| dataset.join(r)) else {
                bail!(
                    "{}: the dataset has no reference images; pass --map",
                    dataset.display()
                );
            };
            // A directory of its own per evaluation: two in one process (the tests run them
            // in parallel, a sweep one after another) must not build into one file.
            let dir = tempfile::Builder::new()
                .prefix("evsbox-eval-")
                .tempdir()
                .context("a temporary directory for the map built from the reference images")?;
            let out = dir.path().join("reference.evsmap");
            let (report, _) = crate::map::build_map_with(
                &reference,
                &reference.join("poses.csv"),
                None,
                &out,
                // The configured feature budget for the map as for the queries: ORB maps are
                // extracted on every core by the builder, at its own `max_features`.
                &evsbox_static_map::build::BuildOptions {
                    max_features: *max_features,
                    ..Default::default()
                },
                Some(&mut *chosen.extractor),
            )
            .context("building the static map from the reference images (or pass --map)")?;
            eprintln!(
                "evsbox eval: {}",
                crate::map::render_claims(report.claims.as_ref())
            );
            _built_map = Some(dir);
            out
        }
    };
    let mapped = MappedMap::open(&map_path, true)?;
    let static_layer = LayerPoints::from_static_map(&mapped, &localize_settings.retrieval)
        .with_context(|| format!("{}: the map has no descriptors", map_path.display()))?;
    let kind = static_layer.descriptors.kind;
    // A session without a box recording (photos only, `evsbox dataset import`) has no
    // dynamic layer: static and joint run on the map alone, the box's methods do not apply.
    let recorded = |dir: &Path| dir.join("events.raw").is_file();
    let calibration = if manifest
        .sessions
        .iter()
        .any(|s| recorded(&dataset.join(&s.dir)))
    {
        Some(evsbox_depth::load_calibration(
            &dataset.join(&manifest.calibration),
        )?)
    } else {
        None
    };
    // --lifelong: a real map store in a temporary directory, refreshed after each session.
    let mut living = if settings.lifelong {
        Some(Living::start(
            &mapped,
            localize_settings,
            settings.observe,
            settings.lifelong_max_points,
        )?)
    } else {
        None
    };
    // The method whose localized queries the living map learns from: the optimizer's
    // configured default when it is evaluated, else the first.
    let observe_method = methods
        .iter()
        .copied()
        .find(|m| *m == Method::Joint)
        .or(methods.first().copied());
    let mut rows = Vec::new();
    for session in &manifest.sessions {
        let dir = dataset.join(&session.dir);
        let condition = Appearance::parse(&session.lighting).unwrap_or(Appearance::Day);
        let observe_gate = living.as_ref().map(|l| l.observe);
        let mut kept_now: Vec<(f64, MapObservation)> = Vec::new();
        let mut frames: Vec<(u64, Vec<DynamicFeature>)> = Vec::new();
        let calibration = calibration.as_ref().filter(|_| recorded(&dir));
        if let Some(calibration) = calibration {
            evaluate_session_collecting(
                &session.name,
                &dir,
                calibration,
                settings,
                &mut |t, f| frames.push((t, f.to_vec())),
            )?;
        }
        // The mapserver's own layers, so that the query sees what the daemon would serve.
        let mut dynamic_map = DynamicMap::new(
            DynamicMapConfig {
                max_dynamic_features: 10_000_000,
                ..DynamicMapConfig::default()
            },
            Vec::new(),
        );
        for (t, features) in &frames {
            dynamic_map.insert(*t, features);
        }
        let mut snapshot = Vec::new();
        let phone = dir.join("phone");
        let camera_path = phone.join("camera.json");
        let colmap: ColmapCamera = serde_json::from_str(&std::fs::read_to_string(&camera_path)?)
            .with_context(|| format!("parsing {}", camera_path.display()))?;
        let camera = crate::map::pinhole_of(&colmap, &camera_path)?;
        let queries = read_poses(&phone.join("queries.csv"))?;
        if let Some(calibration) = calibration.filter(|_| settings.crossview) {
            for query in &queries {
                dynamic_map.snapshot(
                    query.timestamp_us.unwrap_or(0),
                    layers::DYNAMIC | layers::SCENE_UPDATE,
                    usize::MAX,
                    &mut snapshot,
                );
                let layer = LayerPoints::from_map_points(&snapshot, kind);
                let (w, h, rgb) = load_rgb(&phone.join(&query.name))?;
                let gray = rgb_to_gray(&rgb);
                let features = chosen
                    .extractor
                    .extract(&GrayImage::new(w as usize, h as usize, &gray)?)?;
                envelope.add_query(
                    &layer,
                    &features,
                    &camera,
                    &query.world_from_camera,
                    &calibration.rgb,
                    &calibration.world_from_rgb(),
                    dynamic_glue.as_mut().or(envelope_glue.as_mut()),
                )?;
            }
        }
        // --view-normalization: the box's crop of each tracked object at the frame nearest
        // each query, cut once per query for every method.
        // The session's frame index (and ground truth) are read once, not once per query.
        let crops: Vec<Vec<ObjectCrop>> = match (calibration, settings.view_normalization) {
            (Some(calibration), ViewNormalizationMode::Tracked) => {
                let index = read_index(&dir.join("rgb").join("frames.csv"))?;
                queries
                    .iter()
                    .map(|q| {
                        let t = q.timestamp_us.unwrap_or(0);
                        box_crops_at(&dir, calibration, &index, &frames, t)
                    })
                    .collect::<anyhow::Result<_>>()?
            }
            (Some(calibration), ViewNormalizationMode::Truth) => {
                let objects = dir.join("gt").join("objects.csv");
                anyhow::ensure!(
                    objects.is_file(),
                    "{}: --view-normalization truth needs the ground truth of a synthetic session",
                    objects.display()
                );
                let truth = evsbox_dataset::objects::read_objects(&objects)?;
                let index = read_index(&dir.join("rgb").join("frames.csv"))?;
                queries
                    .iter()
                    .map(|q| {
                        let t = q.timestamp_us.unwrap_or(0);
                        true_crops_at(&dir, calibration, &index, &truth, t)
                    })
                    .collect::<anyhow::Result<_>>()?
            }
            _ => vec![Vec::new(); queries.len()],
        };
        for &method in methods {
            if calibration.is_none() && matches!(method, Method::Direct | Method::Cvpo) {
                rows.push(Row {
                    scene: manifest.scene.clone(),
                    session: session.name.clone(),
                    method: method.id().name().into(),
                    ape_m: None,
                    aoe_deg: None,
                    median_ape_m: None,
                    localized: 0,
                    queries: queries.len(),
                    within_half_m: 0,
                    error_over_claimed: None,
                    claim_ratios: Vec::new(),
                    not_applicable: Some("no box recording in this session".into()),
                    holder: None,
                    map: None,
                    map_version: None,
                    map_points: None,
                    swept: Swept::default(),
                });
                continue;
            }
            // Under --lifelong every method runs on the frozen map and on the living one.
            let maps: Vec<(Option<&str>, &LayerPoints)> = match &living {
                None => vec![(None, &static_layer)],
                Some(l) => vec![(Some("frozen"), &static_layer), (Some("living"), &l.layer)],
            };
            for (map_name, static_layer) in maps {
                let (mut ape, mut aoe, mut localized, mut within) = (0.0, 0.0, 0usize, 0usize);
                let (mut apes, mut over_claimed) = (Vec::new(), Vec::new());
                let observing = map_name == Some("living") && Some(method) == observe_method;
                for (query_index, query) in queries.iter().enumerate() {
                    let t = query.timestamp_us.unwrap_or(0);
                    dynamic_map.snapshot(t, settings.layers, usize::MAX, &mut snapshot);
                    let dynamic_layer = LayerPoints::from_map_points(&snapshot, kind);
                    let (w, h, rgb) = load_rgb(&phone.join(&query.name))?;
                    let gray = rgb_to_gray(&rgb);
                    let image = GrayImage::new(w as usize, h as usize, &gray)?;
                    let prior = settings
                        .prior
                        .zip(query.prior)
                        .map(|((m, deg), pose)| Prior {
                            source: PriorSource::Phone,
                            world_from_camera: pose,
                            sigma_position_m: m,
                            sigma_orientation_deg: deg,
                        });
                    let features = chosen.extractor.extract(&image)?;
                    let normalization = (settings.view_normalization != ViewNormalizationMode::Off)
                        .then_some(ViewNormalization {
                            image,
                            crops: &crops[query_index],
                            extractor: &mut *chosen.extractor,
                        });
                    let answer = localize_features_with(
                        &features,
                        DynamicSearch {
                            glue: dynamic_glue.as_mut(),
                            normalization,
                        },
                        &camera,
                        static_layer,
                        &dynamic_layer,
                        method,
                        prior.as_ref(),
                        localize_settings,
                    );
                    if let (true, Ok(a), Some(gate)) = (observing, &answer, observe_gate.as_ref()) {
                        // Each session's phone is another visitor: its own device.
                        let device = format!("phone-{}", session.name);
                        let context = evsbox_optimizer::observe::QueryContext {
                            device: &device,
                            allowed: true,
                            condition,
                            taken_unix_s: taken_unix_s(session.day, t),
                            claim_scale: static_layer.claim_scale,
                        };
                        if let Ok(o) =
                            evsbox_optimizer::observe::keep(a, &features, &camera, &context, gate)
                        {
                            kept_now.push((session.day, o));
                        }
                    }
                    if settings.per_query {
                        let in_view = crate::eval_crossview::points_in_view(
                            &dynamic_layer,
                            &camera,
                            &query.world_from_camera,
                        )
                        .len();
                        let affinity = dynamic_affinity(
                            &dynamic_layer,
                            &camera,
                            &query.world_from_camera,
                            &features,
                        );
                        let outcome = match &answer {
                            Ok(a) => {
                                let (p, o) = errors(&a.world_from_camera, &query.world_from_camera);
                                let (claimed_m, claimed_deg) =
                                    evsbox_vision::pnp::accuracy(&a.covariance);
                                format!(
                                "{p:.3} m {o:.2}° (claimed ±{claimed_m:.3} m ±{claimed_deg:.2}°), inliers {}+{}, kept {:?}: {}",
                                a.inliers_static, a.inliers_dynamic, a.kept, a.reason
                            )
                            }
                            Err(e) => e.to_string(),
                        };
                        eprintln!(
                        "{} {}{} {} {}: {} dynamic points, {in_view} in view{affinity}; {outcome}",
                        session.name,
                        method.id().name(),
                        map_name.map(|m| format!(":{m}")).unwrap_or_default(),
                        query.name,
                        t,
                        dynamic_layer.len()
                    );
                    }
                    if let Ok(answer) = answer {
                        let (p, o) = errors(&answer.world_from_camera, &query.world_from_camera);
                        let (claimed_m, _) = evsbox_vision::pnp::accuracy(&answer.covariance);
                        over_claimed.push(p / claimed_m.max(f64::MIN_POSITIVE));
                        apes.push(p);
                        ape += p;
                        aoe += o;
                        localized += 1;
                        within += usize::from(p <= 0.5);
                    }
                }
                let living_now = living.as_ref().filter(|_| map_name == Some("living"));
                rows.push(Row {
                    scene: manifest.scene.clone(),
                    session: session.name.clone(),
                    method: method.id().name().into(),
                    ape_m: (localized > 0).then(|| ape / localized as f64),
                    aoe_deg: (localized > 0).then(|| aoe / localized as f64),
                    median_ape_m: median(&mut apes),
                    localized,
                    queries: queries.len(),
                    within_half_m: within,
                    error_over_claimed: median(&mut over_claimed.clone()),
                    claim_ratios: over_claimed,
                    not_applicable: None,
                    holder: None,
                    map: map_name.map(String::from),
                    map_version: living_now.map(|l| l.version),
                    map_points: living_now.map(|l| l.layer.len()),
                    swept: Swept::default(),
                });
            }
        }
        if let (Some(l), Some(method)) = (living.as_ref(), observe_method) {
            // The venue's other visitors (`evsbox sim --visitors`): observations, not scores.
            let inputs = VisitorInputs {
                session: &session.name,
                day: session.day,
                condition,
                dynamic_map: &dynamic_map,
                method,
                prior: settings.prior,
                layers: settings.layers,
            };
            kept_now.extend(visitor_observations(
                &dir,
                &inputs,
                l,
                &mut *chosen.extractor,
                localize_settings,
            )?);
        }
        if let Some(l) = living.as_mut() {
            l.observations.append(&mut kept_now);
            l.refresh_after(
                session,
                &dir,
                calibration,
                &mut *chosen.extractor,
                condition,
            )?;
        }
        if settings.motion && calibration.is_some() {
            let floors: Vec<(u64, Vec<TrackFloor>)> = frames
                .iter()
                .map(|(t, f)| (*t, evsbox_mapserver::dynamic_map::track_floors(f)))
                .collect();
            let inputs = BoxQueries {
                phone: &phone,
                colmap: &colmap,
                queries: &queries,
                floors: &floors,
                dynamic_map: &dynamic_map,
                static_layer: &static_layer,
            };
            let mut row = joint_with_box(
                &inputs,
                QueryBackends {
                    extractor: &mut *chosen.extractor,
                    dynamic_glue: dynamic_glue.as_mut(),
                    crops: &[],
                },
                settings,
                localize_settings,
            )?;
            row.scene = manifest.scene.clone();
            row.session = session.name.clone();
            rows.push(row);
        }
    }
    if settings.crossview {
        eprint!("{}", envelope.render());
    }
    Ok(rows)
}

/// `--lifelong`: the living map, its store and what it learns from.
struct Living {
    /// Keeps the temporary store alive.
    _dir: tempfile::TempDir,
    store: MapStore,
    version: u64,
    layer: LayerPoints,
    /// (the session's day, the observation): the retention limit counts in days.
    observations: Vec<(f64, MapObservation)>,
    observe: evsbox_optimizer::observe::ObserveSettings,
    refresh: RefreshSettings,
    retrieval: evsbox_optimizer::retrieval::RetrievalSettings,
}

/// When a synthetic observation was taken: its session's day after an epoch of the
/// evaluation's own, plus its time in the session (the refresh compares times, never dates).
fn taken_unix_s(day: f64, t_us: u64) -> u64 {
    1_700_000_000 + (day * 86_400.0) as u64 + t_us / 1_000_000
}

/// Observations older than this are not used, days (`evsbox map refresh`'s default).
const RETENTION_DAYS: f64 = 30.0;
/// Box frames of a session that become observations (the box's camera does not move: a few
/// frames differ only in who walks past).
const BOX_FRAMES_PER_SESSION: usize = 3;

impl Living {
    fn start(
        map: &MappedMap,
        localize: &LocalizeSettings,
        observe: evsbox_optimizer::observe::ObserveSettings,
        max_points: usize,
    ) -> anyhow::Result<Self> {
        let dir = tempfile::tempdir()?;
        let store = MapStore::at(dir.path());
        let entry = store.add(
            &map.to_model()?,
            None,
            Origin::Added,
            "eval: the map as built",
        )?;
        let opened = store.open(entry.version)?;
        let layer = LayerPoints::from_static_map(&opened, &localize.retrieval)
            .context("the living map has no descriptors")?;
        Ok(Self {
            _dir: dir,
            store,
            version: entry.version,
            layer,
            observations: Vec::new(),
            observe,
            refresh: RefreshSettings {
                max_points,
                ..RefreshSettings::default()
            },
            retrieval: localize.retrieval,
        })
    }

    /// After `session`: the box's frames of it join the observations, and the living map is
    /// refreshed from those within the retention limit into its next version.
    fn refresh_after(
        &mut self,
        session: &evsbox_dataset::layout::SessionEntry,
        dir: &Path,
        calibration: Option<&evsbox_vision::calibration::CalibrationSet>,
        extractor: &mut dyn evsbox_vision::features::FeatureExtractor,
        condition: Appearance,
    ) -> anyhow::Result<()> {
        if let Some(calibration) = calibration {
            let rgb_dir = dir.join("rgb");
            let frames = evsbox_dataset::frames::read_index(
                &rgb_dir.join(evsbox_dataset::frames::INDEX_FILE),
            )?;
            let step = (frames.len() / BOX_FRAMES_PER_SESSION).max(1);
            for row in frames.iter().step_by(step).take(BOX_FRAMES_PER_SESSION) {
                let (w, h, rgb) = load_rgb(&rgb_dir.join(&row.file))?;
                let gray = rgb_to_gray(&rgb);
                let features =
                    extractor.extract(&GrayImage::new(w as usize, h as usize, &gray)?)?;
                self.observations.push((
                    session.day,
                    MapObservation {
                        contributor: BOX_CONTRIBUTOR.into(),
                        condition,
                        camera: calibration.rgb,
                        world_from_camera: calibration.world_from_rgb(),
                        keypoints: features
                            .keypoints
                            .iter()
                            .map(|k| nalgebra::Point2::new(k.x as f64, k.y as f64))
                            .collect(),
                        descriptors: features.descriptors,
                        taken_unix_s: taken_unix_s(
                            session.day,
                            row.event_t_us.unwrap_or(row.device_timestamp_ns / 1000),
                        ),
                    },
                ));
            }
        }
        let recent: Vec<MapObservation> = self
            .observations
            .iter()
            .filter(|(day, _)| session.day - day <= RETENTION_DAYS)
            .map(|(_, o)| o.clone())
            .collect();
        let current = self.store.open(self.version)?.to_model()?;
        let (next, report) = evsbox_static_map::refresh::refresh(&current, &recent, &self.refresh)?;
        let changed = report.added + report.redescribed + report.retired + report.evicted > 0;
        eprintln!(
            "living map after {}: {}{}",
            session.name,
            report.summary(),
            if changed { "" } else { " (no new version)" }
        );
        if changed {
            let entry = self.store.add(
                &next,
                Some(self.version),
                Origin::Refresh,
                &report.summary(),
            )?;
            self.version = entry.version;
            let opened = self.store.open(entry.version)?;
            self.layer = LayerPoints::from_static_map(&opened, &self.retrieval)
                .context("the refreshed map has no descriptors")?;
        }
        Ok(())
    }
}

/// What a session's visitors are localized with.
struct VisitorInputs<'a> {
    session: &'a str,
    day: f64,
    condition: Appearance,
    dynamic_map: &'a DynamicMap,
    method: Method,
    prior: Option<(f64, f64)>,
    /// The dynamic layers its queries see (`--layers`).
    layers: u32,
}

/// The observations the optimizer's gate keeps of the queries of `session_dir/visitors/*`,
/// localized against the living map as the daemon would (each visitor its own device).
fn visitor_observations(
    session_dir: &Path,
    inputs: &VisitorInputs<'_>,
    living: &Living,
    extractor: &mut dyn evsbox_vision::features::FeatureExtractor,
    localize_settings: &LocalizeSettings,
) -> anyhow::Result<Vec<(f64, MapObservation)>> {
    let root = session_dir.join("visitors");
    let Ok(entries) = std::fs::read_dir(&root) else {
        return Ok(Vec::new());
    };
    let mut folders: Vec<PathBuf> = entries.flatten().map(|e| e.path()).collect();
    folders.sort();
    let kind = living.layer.descriptors.kind;
    let mut kept = Vec::new();
    let mut snapshot = Vec::new();
    for folder in folders {
        let camera_path = folder.join("camera.json");
        let colmap: ColmapCamera = serde_json::from_str(&std::fs::read_to_string(&camera_path)?)
            .with_context(|| format!("parsing {}", camera_path.display()))?;
        let camera = crate::map::pinhole_of(&colmap, &camera_path)?;
        let device = format!(
            "phone-{}-visitor{}",
            inputs.session,
            folder
                .file_name()
                .map(|n| n.to_string_lossy())
                .unwrap_or_default()
        );
        for query in read_poses(&folder.join("queries.csv"))? {
            let t = query.timestamp_us.unwrap_or(0);
            inputs
                .dynamic_map
                .snapshot(t, inputs.layers, usize::MAX, &mut snapshot);
            let dynamic_layer = LayerPoints::from_map_points(&snapshot, kind);
            let (w, h, rgb) = load_rgb(&folder.join(&query.name))?;
            let gray = rgb_to_gray(&rgb);
            let features = extractor.extract(&GrayImage::new(w as usize, h as usize, &gray)?)?;
            let prior = inputs.prior.zip(query.prior).map(|((m, deg), pose)| Prior {
                source: PriorSource::Phone,
                world_from_camera: pose,
                sigma_position_m: m,
                sigma_orientation_deg: deg,
            });
            let Ok(answer) = localize_features(
                &features,
                None,
                &camera,
                &living.layer,
                &dynamic_layer,
                inputs.method,
                prior.as_ref(),
                localize_settings,
            ) else {
                continue;
            };
            let context = evsbox_optimizer::observe::QueryContext {
                device: &device,
                allowed: true,
                condition: inputs.condition,
                taken_unix_s: taken_unix_s(inputs.day, t),
                claim_scale: living.layer.claim_scale,
            };
            if let Ok(o) = evsbox_optimizer::observe::keep(
                &answer,
                &features,
                &camera,
                &context,
                &living.observe,
            ) {
                kept.push((inputs.day, o));
            }
        }
    }
    Ok(kept)
}

/// One session's queries and what the box saw, for `joint+box`.
struct BoxQueries<'a> {
    phone: &'a Path,
    colmap: &'a ColmapCamera,
    queries: &'a [evsbox_dataset::layout::PosedImage],
    /// Each frame's track floor positions, as the mapserver publishes them.
    floors: &'a [(u64, Vec<TrackFloor>)],
    dynamic_map: &'a DynamicMap,
    static_layer: &'a LayerPoints,
}

/// `joint+box` over one session: each query, with its motion, associated with a track by the
/// optimizer's own history (fed the frames up to the query's time, as the daemon is) and
/// answered by the optimizer's own `answer`.
fn joint_with_box(
    inputs: &BoxQueries<'_>,
    mut backends: QueryBackends<'_>,
    settings: &EvalSettings,
    localize_settings: &LocalizeSettings,
) -> anyhow::Result<Row> {
    let camera = CameraArg::from(inputs.colmap);
    let Some(template) = request_header(&camera, Method::Joint) else {
        bail!("{}: unknown camera model", inputs.colmap.model);
    };
    let kind = inputs.static_layer.descriptors.kind;
    let mut history = TrackFloorHistory::new(12_000_000, 256);
    let association = AssociationSettings::default();
    let mut fed = 0;
    let mut counts = HolderCounts::default();
    let (mut ape, mut aoe, mut localized, mut within) = (0.0, 0.0, 0usize, 0usize);
    let (mut apes, mut over_claimed) = (Vec::new(), Vec::new());
    let mut snapshot = Vec::new();
    for (k, query) in inputs.queries.iter().enumerate() {
        let t = query.timestamp_us.unwrap_or(0);
        while fed < inputs.floors.len() && inputs.floors[fed].0 <= t {
            history.push(inputs.floors[fed].0, &inputs.floors[fed].1);
            fed += 1;
        }
        let mut header = template;
        header.query_id = k as u64;
        header.t_us = t;
        if let Some(((sigma_m, sigma_deg), prior)) = settings.prior.zip(query.prior) {
            header.prior.valid = 1;
            header.prior.position = prior.translation.vector.into();
            let q = prior.rotation;
            header.prior.orientation = [q.w, q.i, q.j, q.k];
            header.prior.sigma_position_m = sigma_m;
            header.prior.sigma_orientation_deg = sigma_deg;
        }
        let stem = Path::new(&query.name)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let motion_path = inputs.phone.join("motion").join(format!("{stem}.csv"));
        let motion = read_motion_samples(&motion_path)
            .context("joint+box needs the query's motion (evsbox sim writes it)")?;
        evsbox_api::request::motion_to_wire(&motion, &mut header.motion);
        let anchor = FloorAnchor::of_request(&header.prior, &localize_settings.prior);
        let holder = history.associate(&header.motion, t, &association, anchor.as_ref());
        inputs
            .dynamic_map
            .snapshot(t, settings.layers, usize::MAX, &mut snapshot);
        let dynamic_layer = LayerPoints::from_map_points(&snapshot, kind);
        let view = MapView {
            static_layer: Some(inputs.static_layer),
            dynamic_layer: &dynamic_layer,
            map_version: 0,
        };
        let (_, _, rgb) = load_rgb(&inputs.phone.join(&query.name))?;
        let gray = rgb_to_gray(&rgb);
        let answered = answer(
            &header,
            &gray,
            Some(&view),
            QueryBackends {
                extractor: &mut *backends.extractor,
                dynamic_glue: backends.dynamic_glue.as_deref_mut(),
                crops: backends.crops,
            },
            Method::Joint,
            localize_settings,
            &holder,
        );
        let truth = query.world_from_camera.translation.vector;
        let association = if holder.status == HolderStatus::Associated as u32 {
            counts.associated += 1;
            let off = (holder.floor[0] - truth.x).hypot(holder.floor[1] - truth.y);
            counts.wrong_associations += usize::from(off > WRONG_ASSOCIATION_M);
            format!("track {} ({off:.2} m from the phone)", holder.track_id)
        } else {
            counts.refused += usize::from(holder.status == HolderStatus::Refused as u32);
            // Whether the holder was tracked at all: the track nearest the phone now.
            let nearest = history
                .nearest([truth.x, truth.y], t)
                .map(|(id, d)| format!(" (nearest track to the phone: {id}, {d:.2} m)"))
                .unwrap_or_default();
            format!("no holder: {}{nearest}", holder.reason.as_str())
        };
        counts.placed_by_track += usize::from(answered.placed_by_track);
        let reply = answered.reply;
        let outcome = if reply.status == LocalizeStatus::Localized as u32 {
            let [w, x, y, z] = reply.orientation;
            let estimate = nalgebra::Isometry3::from_parts(
                nalgebra::Translation3::from(nalgebra::Vector3::from(reply.position)),
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
            );
            let (p, o) = errors(&estimate, &query.world_from_camera);
            over_claimed.push(p / reply.accuracy_position_m.max(f64::MIN_POSITIVE));
            apes.push(p);
            ape += p;
            aoe += o;
            localized += 1;
            within += usize::from(p <= 0.5);
            format!(
                "{p:.3} m {o:.2}° (claimed ±{:.3} m): {}",
                reply.accuracy_position_m,
                reply.reason.as_str()
            )
        } else {
            reply.reason.as_str().to_string()
        };
        if settings.per_query {
            eprintln!("joint+box {} {t}: {association}; {outcome}", query.name);
        }
    }
    Ok(Row {
        scene: String::new(),
        session: String::new(),
        method: "joint+box".into(),
        ape_m: (localized > 0).then(|| ape / localized as f64),
        aoe_deg: (localized > 0).then(|| aoe / localized as f64),
        median_ape_m: median(&mut apes),
        localized,
        queries: inputs.queries.len(),
        within_half_m: within,
        error_over_claimed: median(&mut over_claimed.clone()),
        claim_ratios: over_claimed,
        not_applicable: None,
        holder: Some(counts),
        map: None,
        map_version: None,
        map_points: None,
        swept: Swept::default(),
    })
}

/// For the dynamic points in view of the true pose, whether the phone could match them (ORB
/// maps only): how many have a phone keypoint within 4 px of their projection and the median
/// Hamming distance between the box's descriptor and that keypoint's (about 128 means
/// unrelated); and how many have a phone descriptor within 64 anywhere in the image, with the
/// median distance of that keypoint from the projection against the point's own σ in pixels.
fn dynamic_affinity(
    layer: &LayerPoints,
    camera: &evsbox_vision::camera::PinholeCamera,
    world_from_camera: &nalgebra::Isometry3<f64>,
    features: &evsbox_vision::features::Features,
) -> String {
    if layer.descriptors.kind != evsbox_vision::features::DescriptorKind::Orb
        || features.descriptors.kind != layer.descriptors.kind
    {
        return String::new();
    }
    let hamming = evsbox_vision::features::hamming_bits;
    let pixel_distance = |k: usize, uv: &nalgebra::Point2<f64>| {
        let kp = &features.keypoints[k];
        ((kp.x as f64 - uv.x).powi(2) + (kp.y as f64 - uv.y).powi(2)).sqrt()
    };
    let camera_from_world = world_from_camera.inverse();
    let mut at_projection = Vec::new();
    let mut strong: Vec<(f64, f64)> = Vec::new();
    for (i, p) in layer.positions.iter().enumerate() {
        let c = camera_from_world * p;
        let Some(uv) = (c.z > 0.1).then(|| camera.project(&c)).flatten() else {
            continue;
        };
        let descriptor = layer.descriptors.get(i);
        let best = (0..features.descriptors.len())
            .map(|j| (j, hamming(descriptor, features.descriptors.get(j))))
            .min_by_key(|&(_, d)| d);
        if let Some((j, _)) = best.filter(|&(_, d)| d < 64) {
            let sigma_px = layer.covariances[i].trace().sqrt() / c.z * camera.fx;
            strong.push((pixel_distance(j, &uv), sigma_px));
        }
        let nearest = (0..features.keypoints.len())
            .map(|k| (k, pixel_distance(k, &uv)))
            .filter(|&(_, d)| d < 4.0)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((k, _)) = nearest {
            at_projection.push(hamming(descriptor, features.descriptors.get(k)));
        }
    }
    at_projection.sort_unstable();
    strong.sort_by(|a, b| a.0.total_cmp(&b.0));
    let at = at_projection
        .get(at_projection.len() / 2)
        .map(|h| format!(", Hamming median {h} there"))
        .unwrap_or_default();
    let far = strong
        .get(strong.len() / 2)
        .map(|(d, s)| format!(", median {d:.0} px from the projection (σ {s:.0} px)"))
        .unwrap_or_default();
    format!(
        " ({} with a phone keypoint within 4 px{at}; {} with a phone descriptor within 64{far})",
        at_projection.len(),
        strong.len(),
    )
}

/// The box's crops of its tracked objects at the frame nearest `t_us`: the depth stage's
/// features of that frame grouped by track, each track cut from the RGB frame around its
/// points by the depth daemon's own code (`evsbox_depth::stage::crops_of`), as the optimizer
/// would hold them for a query at `t_us`.
fn box_crops_at(
    dir: &Path,
    calibration: &evsbox_vision::calibration::CalibrationSet,
    index: &[FrameRow],
    frames: &[(u64, Vec<DynamicFeature>)],
    t_us: u64,
) -> anyhow::Result<Vec<ObjectCrop>> {
    let Some((t_frame, features)) = frames.iter().min_by_key(|(t, _)| t.abs_diff(t_us)) else {
        return Ok(Vec::new());
    };
    let Some(row) = index
        .iter()
        .filter_map(|r| Some((r, r.event_t_us? + u64::from(r.exposure_us) / 2)))
        .min_by_key(|(_, t)| t.abs_diff(*t_frame))
        .map(|(r, _)| r)
    else {
        return Ok(Vec::new());
    };
    let (w, h, rgb) = load_rgb(&crop_frame_path(dir, &row.file))?;
    let gray = rgb_to_gray(&rgb);
    let camera = evsbox_vision::calibration::scale_camera(&calibration.rgb, (w, h));
    let frame = evsbox_vision::object_crop::CropFrame {
        gray: &gray,
        camera: &camera,
        world_from_camera: calibration.world_from_rgb(),
        t_us: *t_frame,
    };
    Ok(evsbox_depth::stage::crops_of(
        &frame,
        features,
        &evsbox_depth::stage::object_crop_limits(),
    ))
}

/// `--view-normalization truth`: the crops of the people the ground truth says the box sees
/// at the frame nearest `t_us` (their RGB bounds grown by a tenth), each at its true centre
/// with a 5 cm uncertainty.
fn true_crops_at(
    dir: &Path,
    calibration: &evsbox_vision::calibration::CalibrationSet,
    index: &[FrameRow],
    rows: &[evsbox_dataset::objects::ObjectRow],
    t_us: u64,
) -> anyhow::Result<Vec<ObjectCrop>> {
    let Some(t_frame) = rows.iter().map(|r| r.t_us).min_by_key(|t| t.abs_diff(t_us)) else {
        return Ok(Vec::new());
    };
    let Some(frame) = rows.iter().find(|r| r.t_us == t_frame).map(|r| r.frame_id) else {
        return Ok(Vec::new());
    };
    let Some(row) = index.iter().find(|r| r.frame_id == frame) else {
        return Ok(Vec::new());
    };
    let (w, h, rgb) = load_rgb(&crop_frame_path(dir, &row.file))?;
    let gray = rgb_to_gray(&rgb);
    let camera = evsbox_vision::calibration::scale_camera(&calibration.rgb, (w, h));
    let world_from_camera = calibration.world_from_rgb();
    // The truth's pixel bounds are of the tracking frame, the calibration's size; a sensor
    // frame is the same view at more pixels (320 → 2048: 6.4).
    let scale = f64::from(w) / f64::from(calibration.rgb.width.max(1));
    Ok(rows
        .iter()
        .filter(|r| r.t_us == t_frame && r.rgb.pixels >= 400)
        .filter_map(|r| {
            let [x0, y0, x1, y1] = r.rgb.bounds?.map(|v| (f64::from(v) * scale) as u32);
            if x1 <= x0 || y1 <= y0 || x1 >= w || y1 >= h {
                return None;
            }
            let (gx, gy) = ((x1 - x0) / 10, (y1 - y0) / 10);
            let rect = [
                x0.saturating_sub(gx),
                y0.saturating_sub(gy),
                (x1 + gx).min(w - 1),
                (y1 + gy).min(h - 1),
            ];
            let (pixels, _, _) = evsbox_vision::view_warp::cut(&gray, w as usize, rect);
            Some(ObjectCrop {
                track_id: u64::from(r.object_id),
                t_us: r.t_us,
                camera: evsbox_optimizer::normalized::crop_camera(&camera, rect),
                world_from_camera,
                pixels,
                centre: nalgebra::Point3::from(r.center),
                covariance: nalgebra::Matrix3::identity() * 0.05 * 0.05,
            })
        })
        .collect())
}

/// The box's RGB frame `file` of a session as crops are cut from it: at the sensor's
/// resolution where the session has it (`evsbox sim --sensor-frames`: the frames nearest the
/// queries), else the tracking frame.
fn crop_frame_path(dir: &Path, file: &str) -> PathBuf {
    let sensor = dir.join(evsbox_dataset::RGB_SENSOR_DIR).join(file);
    if sensor.is_file() {
        sensor
    } else {
        dir.join(evsbox_dataset::RGB_DIR).join(file)
    }
}

/// Each method's true error / claimed σ, median over every localized query of every session
/// (with how many), in the order the methods first appear; a claim that means what it says
/// gives 0.67–1.54 (see [`Row::error_over_claimed`]).
pub fn pooled_error_over_claimed(rows: &[Row]) -> Vec<(String, f64, usize)> {
    let mut labels: Vec<String> = Vec::new();
    for r in rows {
        if !labels.contains(&r.label()) {
            labels.push(r.label());
        }
    }
    labels
        .into_iter()
        .filter_map(|label| {
            let mut all: Vec<f64> = rows
                .iter()
                .filter(|r| r.label() == label)
                .flat_map(|r| r.claim_ratios.iter().copied())
                .collect();
            let n = all.len();
            median(&mut all).map(|m| (label, m, n))
        })
        .collect()
}

/// Human text in the shape of the paper's tables.
pub fn render(rows: &[Row]) -> String {
    // The method column as wide as its longest label (a sweep's labels carry its setting).
    let width = rows
        .iter()
        .map(|r| r.label().chars().count())
        .max()
        .unwrap_or(0)
        .max(13);
    let mut s = format!(
        "scene      session   {:<width$} APE m    AOE deg  localized  ≤0.5 m  err/σ\n",
        "method"
    );
    for r in rows {
        let f =
            |v: Option<f64>, d: usize| v.map(|x| format!("{x:.d$}")).unwrap_or_else(|| "-".into());
        if let Some(why) = &r.not_applicable {
            s.push_str(&format!(
                "{:<10} {:<9} {:<width$} n/a ({why})\n",
                r.scene,
                r.session,
                r.label()
            ));
            continue;
        }
        s.push_str(&format!(
            "{:<10} {:<9} {:<width$} {:>7}  {:>7}  {:>9}  {:>6}  {:>5}",
            r.scene,
            r.session,
            r.label(),
            f(r.ape_m, 3),
            f(r.aoe_deg, 2),
            format!("{}/{}", r.localized, r.queries),
            r.within_half_m,
            f(r.error_over_claimed, 2),
        ));
        if let (Some(v), Some(n)) = (r.map_version, r.map_points) {
            s.push_str(&format!("  (map v{v}, {n} points)"));
        }
        if let Some(h) = &r.holder {
            s.push_str(&format!(
                "  (associated {}, wrong {}, refused {}, placed by the track {})",
                h.associated, h.wrong_associations, h.refused, h.placed_by_track
            ));
        }
        s.push('\n');
    }
    let pooled = pooled_error_over_claimed(rows);
    if !pooled.is_empty() {
        let each: Vec<String> = pooled
            .iter()
            .map(|(label, m, n)| format!("{label} {m:.2} ({n})"))
            .collect();
        s.push_str(&format!(
            "claimed accuracy, true error / claimed σ over every answer (0.67–1.54 means what it says): {}\n",
            each.join(", ")
        ));
    }
    let degradation = degradation(rows);
    if !degradation.is_empty() {
        s.push_str("degradation, first to last session (as the paper gives it: HLoc +85.4 % APE, EVS-CVPO +35.6 %)\n");
        for d in degradation {
            s.push_str(&format!(
                "{:<10} {:<width$} {} → {}: APE {:+.1} %, AOE {:+.1} %\n",
                d.scene, d.method, d.first, d.last, d.ape_percent, d.aoe_percent
            ));
        }
    }
    s
}

/// How much a method's mean error grows from a scene's first session to its last.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Degradation {
    /// Scene.
    pub scene: String,
    /// Method.
    pub method: String,
    /// First session (in the dataset's order) with an APE.
    pub first: String,
    /// Last session with an APE.
    pub last: String,
    /// (last − first) / first APE, %.
    pub ape_percent: f64,
    /// (last − first) / first AOE, %.
    pub aoe_percent: f64,
}

/// The degradation of every (scene, method) with an APE in at least two sessions, in the
/// rows' order.
pub fn degradation(rows: &[Row]) -> Vec<Degradation> {
    let mut out: Vec<Degradation> = Vec::new();
    let mut seen: Vec<(String, String)> = Vec::new();
    for r in rows {
        let key = (r.scene.clone(), r.label());
        if seen.contains(&key) {
            continue;
        }
        seen.push(key.clone());
        let scored: Vec<&Row> = rows
            .iter()
            .filter(|o| o.scene == key.0 && o.label() == key.1)
            .filter(|o| o.ape_m.is_some() && o.aoe_deg.is_some())
            .collect();
        let (Some(first), Some(last)) = (scored.first(), scored.last()) else {
            continue;
        };
        if scored.len() < 2 {
            continue;
        }
        let grow = |a: f64, b: f64| {
            if a > 0.0 {
                100.0 * (b - a) / a
            } else {
                f64::NAN
            }
        };
        out.push(Degradation {
            scene: r.scene.clone(),
            method: r.label(),
            first: first.session.clone(),
            last: last.session.clone(),
            ape_percent: grow(first.ape_m.unwrap_or(0.0), last.ape_m.unwrap_or(0.0)),
            aoe_percent: grow(first.aoe_deg.unwrap_or(0.0), last.aoe_deg.unwrap_or(0.0)),
        });
    }
    out
}

/// A row of `method` in `scene` and `session` with the given mean errors, for the tests of
/// this module and of the plot.
#[cfg(test)]
pub(crate) fn row_for_tests(
    scene: &str,
    session: &str,
    method: &str,
    ape: Option<f64>,
    aoe: f64,
) -> Row {
    Row {
        scene: scene.into(),
        session: session.into(),
        method: method.into(),
        ape_m: ape,
        aoe_deg: ape.map(|_| aoe),
        median_ape_m: ape,
        localized: 1,
        queries: 1,
        within_half_m: 1,
        error_over_claimed: None,
        claim_ratios: Vec::new(),
        not_applicable: None,
        holder: None,
        map: None,
        map_version: None,
        map_points: None,
        swept: Swept::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(session: &str, method: &str, ape: Option<f64>, aoe: f64) -> Row {
        row_for_tests("office", session, method, ape, aoe)
    }

    #[test]
    fn degradation_runs_from_the_first_to_the_last_scored_session() {
        let rows = vec![
            row("week1", "static", Some(0.10), 1.0),
            row("week1", "joint", Some(0.08), 2.0),
            row("month1", "static", Some(0.15), 1.5),
            row("month1", "joint", None, 0.0),
            row("month3", "static", Some(0.30), 0.5),
            row("month3", "cvpo", Some(0.2), 0.5),
        ];
        let d = degradation(&rows);
        assert_eq!(d.len(), 1, "joint has one scored session, cvpo one: {d:?}");
        assert_eq!(
            (d[0].first.as_str(), d[0].last.as_str()),
            ("week1", "month3")
        );
        assert!((d[0].ape_percent - 200.0).abs() < 1e-9, "{d:?}");
        assert!((d[0].aoe_percent + 50.0).abs() < 1e-9, "{d:?}");
        let text = render(&rows);
        assert!(
            text.contains("static        week1 → month3: APE +200.0 %, AOE -50.0 %"),
            "{text}"
        );
    }
}
