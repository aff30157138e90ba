//! Optimizer stage (a *task*): localizes a phone query against the static and dynamic maps and
//! fuses the two estimates (paper §5.4, eq. 6–10; `shared/docs/cvpo.md`): the request is
//! checked, the global map at its time comes from the mapserver (the static map file mapped
//! read-only, the dynamic points in the reply), and `localize.rs` answers — with a pose and its
//! uncertainty, or an explicit status and reason, never a guessed pose.
//!
//! Owns: the `[optimizer]` section and request validation. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod crops;
pub mod guided;
pub mod holder;
pub mod layer;
pub mod localize;
pub mod normalized;
pub mod observe;
pub mod prior;
pub mod retrieval;

use evsbox_runtime::config::{ConfigError, Validate};
use evsbox_schemas::fixed_str::FixedStr;
use evsbox_schemas::gateway_to_optimizer::{
    FusionWinner, HolderReply, LocalizeReply, LocalizeRequestHeader, LocalizeStatus, MethodId,
    QueryCamera, MAX_QUERY_PIXELS,
};
use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{DescriptorKind, FeatureExtractor, GrayImage};
use evsbox_vision::fusion::Kept;

use crate::localize::{LayerPoints, LocalizeSettings};
use crate::prior::PriorSource;
use serde::Deserialize;

/// Localization method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Static map only.
    Static,
    /// DirectEVS-like alignment on the global point cloud.
    Direct,
    /// Cross-view pose optimization.
    Cvpo,
    /// Our improvement: one covariance-weighted refinement over both layers' inliers.
    Joint,
}

impl Method {
    /// Its id on the wire and name in the API (the one mapping between the two).
    pub fn id(self) -> MethodId {
        match self {
            Method::Static => MethodId::Static,
            Method::Direct => MethodId::Direct,
            Method::Cvpo => MethodId::Cvpo,
            Method::Joint => MethodId::Joint,
        }
    }

    /// The method a request names; None for the configured default.
    pub fn of_id(id: MethodId) -> Option<Self> {
        [Method::Static, Method::Direct, Method::Cvpo, Method::Joint]
            .into_iter()
            .find(|m| m.id() == id)
    }
}

/// `[optimizer]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerConfig {
    /// Default method.
    pub method: Method,
    /// Weight α of the dynamic estimate in eq. 10.
    pub alpha: f64,
    /// Fewest PnP inliers of an accepted pose.
    pub min_inliers: usize,
    /// RANSAC threshold, px.
    pub ransac_px: f64,
    /// A pose is refused as ambiguous when the matches it leaves out agree on a contradicting
    /// pose with at least this share of its inliers (0: never).
    pub ambiguity_ratio: f64,
    /// How long to wait for the mapserver's snapshot, ms.
    pub snapshot_timeout_ms: u64,
    /// Static maps with more points are searched through covisibility retrieval.
    pub retrieval_above_points: usize,
    /// Best-voted reference images whose points a query is matched against.
    pub retrieval_images: usize,
    /// Answers farther from the phone's prior than this many combined σ are refused (0: the
    /// prior is not used).
    pub prior_gate_sigma: f64,
    /// σ of a prior sent without one, m.
    pub prior_sigma_position_m: f64,
    /// σ of a prior sent without one, degrees.
    pub prior_sigma_orientation_deg: f64,
    /// What the track of the phone's holder is used for: off, gate, place.
    pub holder_use: holder::HolderUse,
    /// Height of a held phone above the floor, m.
    pub holder_phone_height_m: f64,
    /// 1-σ of the phone's position against its holder's floor position, m.
    pub holder_hand_sigma_m: f64,
    /// How the dynamic layer is searched inside the guided windows.
    pub dynamic_matcher: DynamicMatcher,
    /// Match the box's people by view normalization, from the crops the depth stage sends.
    pub view_normalization: bool,
    /// The strongest this many keypoints of each side of an object are matched.
    pub view_normalization_max_keypoints: usize,
    /// An object's region in the phone longer than this is matched a whole factor smaller, px
    /// (0: at the phone's resolution).
    pub view_normalization_max_region_px: u32,
    /// Where localized queries are kept for the lifelong map (absent: none are kept).
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub observations_dir: Option<std::path::PathBuf>,
    /// Largest claimed position σ of a kept query, m.
    pub observe_max_sigma_m: f64,
    /// Fewest static inliers of a kept query.
    pub observe_min_inliers: usize,
    /// Observations kept per device; its oldest go first.
    pub observations_per_device: usize,
    /// From this hour (UTC) queries are taken under night lighting…
    pub night_from_utc_hour: u32,
    /// …until this hour (UTC).
    pub night_until_utc_hour: u32,
}

impl OptimizerConfig {
    /// The observation gate's thresholds.
    pub fn observe(&self) -> observe::ObserveSettings {
        observe::ObserveSettings {
            max_sigma_m: self.observe_max_sigma_m,
            min_inliers: self.observe_min_inliers,
        }
    }

    /// The lighting at `unix_s` by the configured night hours.
    pub fn lighting_at(&self, unix_s: u64) -> evsbox_static_map::model::Appearance {
        evsbox_static_map::model::Appearance::at(
            unix_s,
            (self.night_from_utc_hour, self.night_until_utc_hour),
        )
    }
}

/// How the dynamic layer is matched once P_s guides the search (`[optimizer] dynamic_matcher`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DynamicMatcher {
    /// The closest descriptor inside each point's window, with a ratio test.
    #[default]
    Window,
    /// LighterGlue over the points in view and the keypoints inside their windows (XFeat
    /// maps; `evsbox models install lighterglue`). Without the model the daemon runs
    /// `window`, degraded, and says why.
    LighterGlue,
}

impl Validate for OptimizerConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        use evsbox_runtime::config::invalid;
        // Every key that must be a positive number up to a bound.
        let positive = |key: &str, value: f64, max: f64| {
            if value > 0.0 && value <= max {
                Ok(())
            } else {
                Err(invalid(key, value, &format!("within (0, {max}]")))
            }
        };
        positive("optimizer.alpha", self.alpha, 100.0)?;
        positive("optimizer.ransac_px", self.ransac_px, 50.0)?;
        if !(0.0..=1.0).contains(&self.ambiguity_ratio) {
            return Err(invalid(
                "optimizer.ambiguity_ratio",
                self.ambiguity_ratio,
                "within 0..=1 (0 = off)",
            ));
        }
        positive(
            "optimizer.prior_sigma_position_m",
            self.prior_sigma_position_m,
            1000.0,
        )?;
        positive(
            "optimizer.prior_sigma_orientation_deg",
            self.prior_sigma_orientation_deg,
            180.0,
        )?;
        positive(
            "optimizer.holder_hand_sigma_m",
            self.holder_hand_sigma_m,
            10.0,
        )?;
        if !(6..=10_000).contains(&self.min_inliers) {
            return Err(invalid(
                "optimizer.min_inliers",
                self.min_inliers,
                "6..=10000",
            ));
        }
        let most = evsbox_vision::lighterglue::MAX_KEYPOINTS;
        if !(16..=most).contains(&self.view_normalization_max_keypoints) {
            return Err(invalid(
                "optimizer.view_normalization_max_keypoints",
                self.view_normalization_max_keypoints,
                &format!("16..={most}"),
            ));
        }
        let region = self.view_normalization_max_region_px;
        if region != 0 && !(64..=4096).contains(&region) {
            return Err(invalid(
                "optimizer.view_normalization_max_region_px",
                region,
                "0 (off) or 64..=4096",
            ));
        }
        if !(1..=10_000).contains(&self.snapshot_timeout_ms) {
            return Err(invalid(
                "optimizer.snapshot_timeout_ms",
                self.snapshot_timeout_ms,
                "1..=10000",
            ));
        }
        if !(0.0..=100.0).contains(&self.prior_gate_sigma) {
            return Err(invalid(
                "optimizer.prior_gate_sigma",
                self.prior_gate_sigma,
                "within 0..=100 (0 = off)",
            ));
        }
        positive(
            "optimizer.observe_max_sigma_m",
            self.observe_max_sigma_m,
            10.0,
        )?;
        if !(6..=10_000).contains(&self.observe_min_inliers) {
            return Err(invalid(
                "optimizer.observe_min_inliers",
                self.observe_min_inliers,
                "6..=10000",
            ));
        }
        if !(1..=100_000).contains(&self.observations_per_device) {
            return Err(invalid(
                "optimizer.observations_per_device",
                self.observations_per_device,
                "1..=100000",
            ));
        }
        for (key, hour) in [
            ("optimizer.night_from_utc_hour", self.night_from_utc_hour),
            ("optimizer.night_until_utc_hour", self.night_until_utc_hour),
        ] {
            if hour > 23 {
                return Err(invalid(key, hour, "0..=23"));
            }
        }
        if !(0.0..=3.0).contains(&self.holder_phone_height_m) {
            return Err(invalid(
                "optimizer.holder_phone_height_m",
                self.holder_phone_height_m,
                "within 0..=3",
            ));
        }
        self.localize()
            .retrieval
            .check()
            .map_err(|why| invalid(why.key, why.value, &why.allowed))?;
        Ok(())
    }
}

impl OptimizerConfig {
    /// The solvers' settings.
    pub fn localize(&self) -> localize::LocalizeSettings {
        let mut settings = localize::LocalizeSettings::default();
        settings.fusion.alpha = self.alpha;
        settings.pnp.min_inliers = self.min_inliers;
        settings.pnp.reprojection_px = self.ransac_px;
        settings.pnp.ambiguity_ratio = self.ambiguity_ratio;
        settings.retrieval.brute_force_max_points = self.retrieval_above_points;
        settings.retrieval.images = self.retrieval_images;
        settings.prior = prior::PriorSettings {
            gate_sigma: self.prior_gate_sigma,
            default_sigma_position_m: self.prior_sigma_position_m,
            default_sigma_orientation_deg: self.prior_sigma_orientation_deg,
        };
        settings.holder = holder::HolderPriorSettings {
            use_track: self.holder_use,
            phone_height_m: self.holder_phone_height_m,
            hand_sigma_m: self.holder_hand_sigma_m,
            ..holder::HolderPriorSettings::default()
        };
        settings.normalized.max_keypoints = self.view_normalization_max_keypoints;
        settings.normalized.max_region_side_px = self.view_normalization_max_region_px;
        settings
    }
}

/// Why a query cannot be answered, from its header and pixels alone. The optimizer checks
/// again what the gateway checked: it must not trust its peer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RequestError {
    /// A camera model id that COLMAP does not define.
    #[error("unknown camera model id {0}")]
    UnknownModel(u32),
    /// A COLMAP camera that does not convert.
    #[error(transparent)]
    Camera(#[from] evsbox_vision::colmap_camera::ColmapCameraError),
    /// An image size of zero or above the limit.
    #[error("image size {width}x{height} outside 1..={MAX_QUERY_PIXELS} pixels")]
    ImageSize {
        /// Width, px.
        width: u32,
        /// Height, px.
        height: u32,
    },
    /// Pixels that do not fill the image.
    #[error("image has {bytes} bytes, {width}x{height} gray needs {}", *width as usize * *height as usize)]
    PixelCount {
        /// Bytes sent.
        bytes: usize,
        /// Width, px.
        width: u32,
        /// Height, px.
        height: u32,
    },
    /// A parameter count of zero or above the wire's room.
    #[error("camera has {0} parameters")]
    ParameterCount(u32),
    /// A parameter that is not a finite number.
    #[error("camera parameters must be finite")]
    NotFinite,
}

/// The query camera as a camera model; COLMAP models without an exact equivalent are
/// refused with their name (`evsbox_vision::colmap_camera`, the one conversion).
pub fn camera_of(camera: &QueryCamera) -> Result<PinholeCamera, RequestError> {
    let params = &camera.params[..(camera.param_count as usize).min(camera.params.len())];
    let model = evsbox_vision::colmap_camera::model_by_id(camera.model)
        .ok_or(RequestError::UnknownModel(camera.model))?;
    Ok(evsbox_vision::colmap_camera::camera_from_colmap(
        model,
        camera.width,
        camera.height,
        params,
    )?)
}

/// Why a request is unusable, if it is.
pub fn check_request(header: &LocalizeRequestHeader, pixels: &[u8]) -> Result<(), RequestError> {
    let camera = &header.camera;
    let area = camera.width as usize * camera.height as usize;
    if camera.width == 0 || camera.height == 0 || area > MAX_QUERY_PIXELS {
        return Err(RequestError::ImageSize {
            width: camera.width,
            height: camera.height,
        });
    }
    if pixels.len() != area {
        return Err(RequestError::PixelCount {
            bytes: pixels.len(),
            width: camera.width,
            height: camera.height,
        });
    }
    if camera.param_count == 0 || camera.param_count as usize > camera.params.len() {
        return Err(RequestError::ParameterCount(camera.param_count));
    }
    if camera.params[..camera.param_count as usize]
        .iter()
        .any(|p| !p.is_finite())
    {
        return Err(RequestError::NotFinite);
    }
    camera_of(camera).map(|_| ())
}

/// The map as the optimizer sees it for one query.
pub struct MapView<'a> {
    /// The static layer (from the mapped file), None when no static map is loaded.
    pub static_layer: Option<&'a LayerPoints>,
    /// Dynamic and scene-update points at the query's time.
    pub dynamic_layer: &'a LayerPoints,
    /// Static map version, for the answer.
    pub map_version: u64,
}

fn fill_pose(reply: &mut LocalizeReply, l: &localize::Localization) {
    let t = l.world_from_camera.translation.vector;
    let q = l.world_from_camera.rotation;
    reply.position = [t.x, t.y, t.z];
    reply.orientation = [q.w, q.i, q.j, q.k];
    reply.covariance.copy_from_slice(l.covariance.as_slice());
    let (position_m, orientation_deg) = evsbox_vision::pnp::accuracy(&l.covariance);
    reply.accuracy_position_m = position_m;
    reply.accuracy_orientation_deg = orientation_deg;
    reply.inliers_static = l.inliers_static as u32;
    reply.inliers_dynamic = l.inliers_dynamic as u32;
    reply.winner = match l.kept {
        Kept::Static => FusionWinner::Static,
        Kept::Dynamic => FusionWinner::Dynamic,
        Kept::Both => FusionWinner::Joint,
    } as u32;
}

/// What a request's prior did, for the optimizer's counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PriorOutcome {
    /// No usable prior was sent (or `prior_gate_sigma` is 0).
    NotUsed,
    /// The answer agreed with the prior.
    Admitted,
    /// The map alone gave no acceptable pose; matched near the prior, it did.
    PlacedNearIt,
    /// A pose was found, but the prior ruled it out.
    Refused,
    /// Nothing placed the query, near the prior or not.
    Unplaced,
}

/// A query the static map placed, with what the lifelong map may keep of it (`observe.rs`).
#[derive(Debug, Clone)]
pub struct MapFix {
    /// The map's answer.
    pub localization: localize::Localization,
    /// The query's features.
    pub features: evsbox_vision::features::Features,
    /// Its camera.
    pub camera: PinholeCamera,
    /// The static map's claim scale, which the answer's covariance carries.
    pub claim_scale: f64,
}

/// What one query's answer came to, for the optimizer's counters.
#[derive(Debug, Clone)]
pub struct Answered {
    /// The reply (its `holder` is the association it was given).
    pub reply: LocalizeReply,
    /// What the phone's prior did.
    pub prior: PriorOutcome,
    /// What the holder's track did as a prior (`Unplaced` with `placed_by_track` when the
    /// track then placed the query itself).
    pub holder: PriorOutcome,
    /// The map gave no pose at all, near the track or not: placed by the track.
    pub placed_by_track: bool,
    /// The map's own fix, when it placed the query (not the track).
    pub map_fix: Option<Box<MapFix>>,
}

impl Answered {
    /// `reply` (given the association `holder`) that no prior shaped.
    fn without_prior(mut reply: LocalizeReply, holder: &HolderReply) -> Self {
        reply.holder = *holder;
        Self {
            reply,
            prior: PriorOutcome::NotUsed,
            holder: PriorOutcome::NotUsed,
            placed_by_track: false,
            map_fix: None,
        }
    }
}

/// Why the configured LighterGlue does not run: a heartbeat-sized `note` (the heartbeat's
/// note holds 96 bytes) and the whole `reason`, for the log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MatcherFallback {
    /// For the heartbeat: what runs instead and what to do.
    pub note: String,
    /// For the log and for `evsbox eval`: everything that is known.
    pub reason: String,
}

/// The dynamic layer's learned matcher that `[optimizer] dynamic_matcher` asks for: None for
/// `window`; for `lighterglue`, the matcher, or why it cannot run (the daemon falls back to
/// `window`, degraded, and says so).
pub fn open_dynamic_matcher(
    wanted: DynamicMatcher,
    models_dir: &std::path::Path,
    intra_threads: usize,
) -> Option<Result<evsbox_vision::lighterglue::LighterGlueMatcher, MatcherFallback>> {
    match wanted {
        DynamicMatcher::Window => None,
        DynamicMatcher::LighterGlue => Some(
            evsbox_vision::backend::open_lighterglue(models_dir, intra_threads).map_err(|e| {
                let installed = models_dir.join("lighterglue/lighterglue.onnx").is_file();
                MatcherFallback {
                    note: if installed {
                        "dynamic matcher: window fallback, LighterGlue did not open (see the log)"
                            .into()
                    } else {
                        "dynamic matcher: window fallback, run `evsbox models install lighterglue`"
                            .into()
                    },
                    reason: format!("dynamic matcher: window fallback: {e}"),
                }
            }),
        ),
    }
}

/// Query extractors that follow the served map's descriptor kind under `[features] backend =
/// "auto"`: a map built with ORB is queried with ORB even where XFeat is installed, and one
/// built with SIFT with SIFT, rather than refusing every query. Each is made when a map of its
/// kind is first served.
pub struct MapKindExtractors {
    max_features: usize,
    orb: Option<evsbox_vision::features::OrbExtractor>,
    sift: Option<evsbox_vision::sift::SiftExtractor>,
}

impl MapKindExtractors {
    /// Extractors of `max_features` per image (`[features] max_features`).
    pub fn new(max_features: usize) -> Self {
        Self {
            max_features,
            orb: None,
            sift: None,
        }
    }

    /// The extractor a map of `kind` is queried with; None where the configured backend serves
    /// it (XFeat, which only `auto`'s choice opens).
    pub fn for_map(
        &mut self,
        kind: DescriptorKind,
    ) -> Result<Option<&mut dyn FeatureExtractor>, evsbox_vision::features::FeatureError> {
        use evsbox_vision::features::OrbExtractor;
        use evsbox_vision::sift::SiftExtractor;
        Ok(match kind {
            DescriptorKind::Orb => {
                if self.orb.is_none() {
                    self.orb = Some(OrbExtractor::new(self.max_features)?);
                }
                self.orb.as_mut().map(|e| e as &mut dyn FeatureExtractor)
            }
            DescriptorKind::Sift => {
                if self.sift.is_none() {
                    self.sift = Some(SiftExtractor::new(self.max_features)?);
                }
                self.sift.as_mut().map(|e| e as &mut dyn FeatureExtractor)
            }
            DescriptorKind::XFeat => None,
        })
    }
}

/// What a query runs on: the feature extractor and, where `[optimizer] dynamic_matcher =
/// "lighterglue"` and the model is installed, the learned matcher of the dynamic layer.
pub struct QueryBackends<'a> {
    /// Extracts the query's features (of the map's kind).
    pub extractor: &'a mut dyn FeatureExtractor,
    /// LighterGlue for the guided search of the dynamic layer (None: descriptor distance).
    pub dynamic_glue: Option<&'a mut evsbox_vision::lighterglue::LighterGlueMatcher>,
    /// The box's crops of its objects at the query's time: with some, `cvpo` and `joint`
    /// match the box's people by view normalization instead of the dynamic layer's
    /// descriptors (`normalized.rs`).
    pub crops: &'a [normalized::ObjectCrop],
}

impl<'a> QueryBackends<'a> {
    /// The extractor alone: the dynamic layer is searched by descriptor distance.
    pub fn features_only(extractor: &'a mut dyn FeatureExtractor) -> Self {
        Self {
            extractor,
            dynamic_glue: None,
            crops: &[],
        }
    }
}

/// The reply to a request — a pose with its accuracy, or a status with the reason, never a
/// guessed pose — and what the request's prior and its holder's track (`holder`: which
/// tracked person holds the phone, already associated) did.
///
/// Of the phone's prior and the holder's track, the tighter in position is the prior that
/// gates and guides the map's answer. With `holder_use = "place"`, a query the map cannot
/// place at all is placed by the track: its floor position at a phone's height, the VIO's
/// orientation turned by the fitted yaw, with the track's (larger) accuracy and the reason.
/// A map pose the track rules out is refused, not replaced: one of the two is wrong, and
/// nothing here tells which (`evsbox eval --motion` measured wrong associations that would
/// have replaced right map poses).
pub fn answer(
    header: &LocalizeRequestHeader,
    pixels: &[u8],
    map: Option<&MapView<'_>>,
    backends: QueryBackends<'_>,
    default_method: Method,
    settings: &LocalizeSettings,
    holder: &HolderReply,
) -> Answered {
    let started = std::time::Instant::now();
    let mut reply = LocalizeReply::zeroed();
    reply.query_id = header.query_id;
    let fail = |reply: &mut LocalizeReply, status: LocalizeStatus, reason: &str| {
        reply.status = status as u32;
        reply.reason = FixedStr::new(reason);
    };
    if let Err(reason) = check_request(header, pixels) {
        fail(
            &mut reply,
            LocalizeStatus::InvalidRequest,
            &reason.to_string(),
        );
        return Answered::without_prior(reply, holder);
    }
    let Some(map) = map else {
        fail(
            &mut reply,
            LocalizeStatus::MapUnavailable,
            "the mapserver did not answer in time",
        );
        return Answered::without_prior(reply, holder);
    };
    let Some(static_layer) = map.static_layer else {
        fail(
            &mut reply,
            LocalizeStatus::MapUnavailable,
            "no static map loaded (mapserver.static_map)",
        );
        return Answered::without_prior(reply, holder);
    };
    reply.map_version = map.map_version;
    let method = MethodId::from_u32(header.method)
        .and_then(Method::of_id)
        .unwrap_or(default_method);
    // Checked above: the camera converts and the pixels are width × height.
    let camera = match camera_of(&header.camera) {
        Ok(c) => c,
        Err(reason) => {
            fail(
                &mut reply,
                LocalizeStatus::InvalidRequest,
                &reason.to_string(),
            );
            return Answered::without_prior(reply, holder);
        }
    };
    let image = match GrayImage::new(camera.width as usize, camera.height as usize, pixels) {
        Ok(i) => i,
        Err(e) => {
            fail(&mut reply, LocalizeStatus::InvalidRequest, &e.to_string());
            return Answered::without_prior(reply, holder);
        }
    };
    let phone_prior = prior::Prior::from_wire(&header.prior, &settings.prior);
    let track_prior = holder::holder_prior(holder, &header.motion, header.t_us, &settings.holder);
    // The tighter of the two in position gates and guides the answer.
    let prior = match (phone_prior, track_prior) {
        (Some(p), Some(t)) if t.sigma_position_m < p.sigma_position_m => Some(t),
        (Some(p), _) => Some(p),
        (None, t) => t,
    };
    let mut map_fix = None;
    let localized = backends
        .extractor
        .extract(&image)
        .map_err(localize::LocalizeError::from)
        .and_then(|features| {
            let normalization =
                (!backends.crops.is_empty()).then_some(localize::ViewNormalization {
                    image,
                    crops: backends.crops,
                    extractor: &mut *backends.extractor,
                });
            localize::localize_features_with(
                &features,
                localize::DynamicSearch {
                    glue: backends.dynamic_glue,
                    normalization,
                },
                &camera,
                static_layer,
                map.dynamic_layer,
                method,
                prior.as_ref(),
                settings,
            )
            .map(|l| (l, features))
        });
    let outcome = match localized {
        Ok((l, features)) => {
            reply.status = LocalizeStatus::Localized as u32;
            fill_pose(&mut reply, &l);
            reply.reason = FixedStr::new(&l.reason);
            let near_prior = l.near_prior;
            map_fix = Some(Box::new(MapFix {
                localization: l,
                features,
                camera,
                claim_scale: static_layer.claim_scale,
            }));
            if near_prior {
                PriorOutcome::PlacedNearIt
            } else {
                PriorOutcome::Admitted
            }
        }
        Err(e) => {
            fail(&mut reply, LocalizeStatus::NotLocalized, &e.to_string());
            if matches!(e, localize::LocalizeError::RefusedByPrior(_)) {
                PriorOutcome::Refused
            } else {
                PriorOutcome::Unplaced
            }
        }
    };
    let in_use = settings.prior.in_use(prior.as_ref());
    let track = in_use.filter(|p| matches!(p.source, PriorSource::HolderTrack(_)));
    let placed_by_track = track.is_some_and(|track| {
        let place = settings.holder.use_track == holder::HolderUse::Place
            && outcome == PriorOutcome::Unplaced;
        if place {
            place_by_track(&mut reply, track);
        }
        place
    });
    reply.timings_ms[0] = started.elapsed().as_secs_f32() * 1e3;
    let mut answered = Answered::without_prior(reply, holder);
    answered.placed_by_track = placed_by_track;
    answered.map_fix = map_fix;
    match in_use.map(|p| p.source) {
        Some(PriorSource::Phone) => answered.prior = outcome,
        Some(PriorSource::HolderTrack(_)) => answered.holder = outcome,
        None => {}
    }
    answered
}

/// Answers with the holder's track in place of the map's pose (whose failure stays in the
/// reason): the prior's pose, its σ as the accuracy and an isotropic covariance of them.
fn place_by_track(reply: &mut LocalizeReply, track: &prior::Prior) {
    let t = track.world_from_camera.translation.vector;
    let q = track.world_from_camera.rotation;
    let map_said = reply.reason.as_str().to_string();
    reply.status = LocalizeStatus::Localized as u32;
    reply.position = [t.x, t.y, t.z];
    reply.orientation = [q.w, q.i, q.j, q.k];
    let (var_m, var_rad) = (
        track.sigma_position_m.powi(2),
        track.sigma_orientation_deg.to_radians().powi(2),
    );
    let mut covariance = nalgebra::Matrix6::<f64>::zeros();
    for i in 0..3 {
        covariance[(i, i)] = var_m;
        covariance[(i + 3, i + 3)] = var_rad;
    }
    reply.covariance.copy_from_slice(covariance.as_slice());
    let (position_m, orientation_deg) = evsbox_vision::pnp::accuracy(&covariance);
    reply.accuracy_position_m = position_m;
    reply.accuracy_orientation_deg = orientation_deg;
    reply.inliers_static = 0;
    reply.inliers_dynamic = 0;
    reply.winner = FusionWinner::HolderTrack as u32;
    reply.reason = FixedStr::new(&format!("placed by {} ({map_said})", track.source));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dynamic_matcher_is_read_from_config_and_its_absence_is_explained() {
        let shipped: OptimizerConfig = evsbox_runtime::config::EvsboxConfig::defaults()
            .unwrap()
            .section("optimizer")
            .unwrap();
        assert_eq!(shipped.dynamic_matcher, DynamicMatcher::Window);
        #[derive(Deserialize)]
        struct Key {
            dynamic_matcher: DynamicMatcher,
        }
        let read = |v: &str| toml::from_str::<Key>(&format!("dynamic_matcher = \"{v}\""));
        assert_eq!(
            read("lighterglue").unwrap().dynamic_matcher,
            DynamicMatcher::LighterGlue
        );
        assert!(read("glue").is_err());
        let empty = std::env::temp_dir().join("evsbox-optimizer-no-models-here");
        assert!(open_dynamic_matcher(DynamicMatcher::Window, &empty, 1).is_none());
        let why = match open_dynamic_matcher(DynamicMatcher::LighterGlue, &empty, 1) {
            Some(Err(why)) => why,
            _ => panic!("no model, yet LighterGlue opened"),
        };
        assert!(
            why.reason.contains("no LighterGlue model at")
                && why.reason.contains("evsbox models install lighterglue"),
            "{why:?}"
        );
        // The heartbeat's note holds 96 bytes, with the method and features after it.
        assert!(why.note.len() <= 80, "{}", why.note);
        assert!(
            why.note.contains("evsbox models install lighterglue"),
            "{why:?}"
        );
    }

    #[test]
    fn the_view_normalizations_cost_keys_reach_its_step_and_are_bounded() {
        let shipped: OptimizerConfig = evsbox_runtime::config::EvsboxConfig::defaults()
            .unwrap()
            .section("optimizer")
            .unwrap();
        assert!(!shipped.view_normalization);
        let mut config = shipped.clone();
        config.view_normalization_max_keypoints = 256;
        config.view_normalization_max_region_px = 240;
        config.validate().unwrap();
        let normalized = config.localize().normalized;
        assert_eq!(
            (normalized.max_keypoints, normalized.max_region_side_px),
            (256, 240)
        );
        config.view_normalization_max_region_px = 32;
        let refused = config.validate().unwrap_err().to_string();
        assert!(
            refused.contains("view_normalization_max_region_px"),
            "{refused}"
        );
        config.view_normalization_max_region_px = 0;
        config.view_normalization_max_keypoints = 5000;
        let refused = config.validate().unwrap_err().to_string();
        assert!(
            refused.contains("view_normalization_max_keypoints"),
            "{refused}"
        );
    }

    fn request(width: u32, height: u32) -> LocalizeRequestHeader {
        let mut header = LocalizeRequestHeader::zeroed();
        header.query_id = 9;
        header.camera.width = width;
        header.camera.height = height;
        header.camera.param_count = 4;
        header.camera.params[..4].copy_from_slice(&[500.0, 500.0, 320.0, 240.0]);
        header
    }

    fn reply_to(
        header: &LocalizeRequestHeader,
        pixels: &[u8],
        map: Option<&MapView<'_>>,
    ) -> LocalizeReply {
        let mut orb = evsbox_vision::features::OrbExtractor::new(500).unwrap();
        answer(
            header,
            pixels,
            map,
            QueryBackends::features_only(&mut orb),
            Method::Cvpo,
            &LocalizeSettings::default(),
            &HolderReply::default(),
        )
        .reply
    }

    #[test]
    fn never_a_pose_and_reasons_for_bad_requests() {
        let mut good = request(64, 48);
        good.camera.model = 1;
        let empty = LayerPoints::empty(evsbox_vision::features::DescriptorKind::Orb);
        let map = MapView {
            static_layer: Some(&empty),
            dynamic_layer: &empty,
            map_version: 3,
        };
        // A blank image against an empty map: not localized, with the reason, no pose.
        let reply = reply_to(&good, &[0; 64 * 48], Some(&map));
        assert_eq!(
            reply.status,
            LocalizeStatus::NotLocalized as u32,
            "{}",
            reply.reason.as_str()
        );
        assert_eq!(reply.query_id, 9);
        assert_eq!(reply.position, [0.0; 3]);
        assert_eq!(reply.map_version, 3);
        // No map: said so.
        assert_eq!(
            reply_to(&good, &[0; 64 * 48], None).status,
            LocalizeStatus::MapUnavailable as u32
        );
        let no_static = MapView {
            static_layer: None,
            ..map
        };
        assert_eq!(
            reply_to(&good, &[0; 64 * 48], Some(&no_static)).status,
            LocalizeStatus::MapUnavailable as u32
        );
        let reply = reply_to(&good, &[0; 7], Some(&map));
        assert_eq!(reply.status, LocalizeStatus::InvalidRequest as u32);
        assert!(reply.reason.as_str().contains("7 bytes"));
        let mut nan = good;
        nan.camera.params[0] = f64::NAN;
        assert_eq!(
            reply_to(&nan, &[0; 64 * 48], Some(&map)).status,
            LocalizeStatus::InvalidRequest as u32
        );
        assert_eq!(
            reply_to(&request(0, 2), &[], Some(&map)).status,
            LocalizeStatus::InvalidRequest as u32
        );
        let mut fisheye = good;
        fisheye.camera.model = 5;
        fisheye.camera.param_count = 4;
        let reply = reply_to(&fisheye, &[0; 64 * 48], Some(&map));
        assert_eq!(reply.status, LocalizeStatus::InvalidRequest as u32);
        assert!(
            reply.reason.as_str().contains("OPENCV_FISHEYE takes 8"),
            "{}",
            reply.reason.as_str()
        );
    }

    #[test]
    fn a_query_the_map_cannot_place_is_placed_by_its_holders_track_when_asked_to() {
        let mut header = request(64, 48);
        header.camera.model = 1;
        header.t_us = 5_000_000;
        header.motion.count = 1;
        header.motion.samples[0].t_us = 5_000_000;
        header.motion.samples[0].orientation = [1.0, 0.0, 0.0, 0.0];
        let empty = LayerPoints::empty(evsbox_vision::features::DescriptorKind::Orb);
        let map = MapView {
            static_layer: Some(&empty),
            dynamic_layer: &empty,
            map_version: 3,
        };
        let holder = HolderReply {
            status: evsbox_schemas::gateway_to_optimizer::HolderStatus::Associated as u32,
            track_id: 41,
            yaw_rad: 0.0,
            yaw_sigma_rad: 0.05,
            residual_m: 0.1,
            floor: [3.0, 4.0],
            ..HolderReply::default()
        };
        let ask = |settings: &LocalizeSettings, holder: &HolderReply| {
            let mut orb = evsbox_vision::features::OrbExtractor::new(500).unwrap();
            answer(
                &header,
                &[0; 64 * 48],
                Some(&map),
                QueryBackends::features_only(&mut orb),
                Method::Joint,
                settings,
                holder,
            )
        };
        let placed = ask(&LocalizeSettings::default(), &holder);
        let reply = placed.reply;
        assert_eq!(reply.status, LocalizeStatus::Localized as u32);
        assert!(placed.placed_by_track);
        assert_eq!(placed.holder, PriorOutcome::Unplaced);
        assert_eq!(placed.prior, PriorOutcome::NotUsed);
        assert_eq!(reply.winner, FusionWinner::HolderTrack as u32);
        assert_eq!(reply.position, [3.0, 4.0, 1.3]);
        assert_eq!(reply.holder.track_id, 41);
        assert_eq!((reply.inliers_static, reply.inliers_dynamic), (0, 0));
        let reason = reply.reason.as_str();
        assert!(
            reason.starts_with("placed by the box's track 41"),
            "{reason}"
        );
        assert!(
            reason.contains("not localized"),
            "the map's failure stays: {reason}"
        );
        // The track's accuracy, not a map fix's: σ of the hand and the fit together.
        assert!(
            reply.accuracy_position_m > 0.4,
            "{}",
            reply.accuracy_position_m
        );
        // "gate": the track never places; without an association nothing does.
        let mut gate = LocalizeSettings::default();
        gate.holder.use_track = holder::HolderUse::Gate;
        let refused = ask(&gate, &holder);
        assert_eq!(refused.reply.status, LocalizeStatus::NotLocalized as u32);
        assert!(!refused.placed_by_track);
        assert_eq!(refused.reply.position, [0.0; 3]);
        let alone = ask(&LocalizeSettings::default(), &HolderReply::default());
        assert_eq!(alone.reply.status, LocalizeStatus::NotLocalized as u32);
        assert_eq!(alone.holder, PriorOutcome::NotUsed);
    }

    #[test]
    fn colmap_models_become_camera_models() {
        let mut c = request(640, 480).camera;
        c.model = 4;
        c.param_count = 8;
        c.params[..8].copy_from_slice(&[500.0, 501.0, 320.0, 240.0, -0.1, 0.02, 0.001, -0.002]);
        let k = camera_of(&c).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (500.0, 501.0, 320.0, 240.0));
        assert_eq!(k.distortion, [-0.1, 0.02, 0.001, -0.002, 0.0]);
        c.model = 5;
        let k = camera_of(&c).unwrap();
        assert_eq!(k.model, evsbox_vision::camera::LensModel::KannalaBrandt);
        assert_eq!(k.distortion, [-0.1, 0.02, 0.001, -0.002, 0.0]);
        c.model = 0;
        c.param_count = 3;
        c.params[..3].copy_from_slice(&[400.0, 320.0, 240.0]);
        assert_eq!(camera_of(&c).unwrap().fy, 400.0);
        c.param_count = 4;
        let e = camera_of(&c).unwrap_err();
        assert!(matches!(e, RequestError::Camera(_)), "{e:?}");
        assert!(e.to_string().contains("SIMPLE_PINHOLE takes 3"), "{e}");
    }
}
