//! Localizing one query image against the global map at its time (paper §5.4): features of
//! the query → descriptor matches against the static points (through covisibility retrieval
//! in large maps, `retrieval.rs`) and against the dynamic points (guided by P_s for cvpo and
//! joint, `guided.rs`; or, given the box's crops of its objects, the crops warped into the
//! query's view and matched there, `normalized.rs`) → P_s and P_d by PnP → the method's
//! answer:
//! - `static`: P_s alone;
//! - `direct` (DirectEVS-like): one PnP on the global point cloud, static and dynamic points
//!   alike, no uncertainty model;
//! - `cvpo`: P_s and P_d fused by the circle/ellipse models and eq. 10;
//! - `joint` (our improvement): one robust refinement over both inlier sets, each point
//!   weighted by its covariance.
//!
//! With a pose prior from the phone (`prior.rs`), an answer the prior rules out is refused,
//! and a query the map alone could not place is tried again with the static layer matched
//! near the prior's projections.
//!
//! A query that cannot be localized gets the reason, never a pose.
//!
//! Owns: the per-query pipeline. Never: IPC, image decoding.

use nalgebra::{Isometry3, Matrix3, Matrix6, Point2, Point3};

use evsbox_vision::camera::PinholeCamera;
use evsbox_vision::features::{
    DescriptorKind, DescriptorMatcher, Descriptors, FeatureError, FeatureExtractor, Features,
    GrayImage, HammingMatcher, MatchError,
};
use evsbox_vision::fusion::{
    cvpo, joint_refine, FusionSettings, JointSettings, Kept, PoseEstimate, WeightedMatch,
};
use evsbox_vision::lighterglue::LighterGlueMatcher;
use evsbox_vision::pnp::{solve_pnp, PnpError, PnpSettings, PnpSolution};
use evsbox_vision::xfeat::CosineMatcher;

use crate::guided::{glued_matches, guided_matches, GuidedSettings};
pub use crate::layer::LayerPoints;
use crate::normalized::{normalized_matches, NormalizedSettings, ObjectCrop};
use crate::prior::{Prior, PriorSettings};
use crate::retrieval::{strongest, subset, RetrievalSettings};
use crate::Method;

/// Why a query was not localized.
#[derive(Debug, thiserror::Error)]
pub enum LocalizeError {
    /// Feature extraction failed.
    #[error(transparent)]
    Features(#[from] FeatureError),
    /// The query's and the map's descriptors differ.
    #[error(transparent)]
    Match(#[from] MatchError),
    /// Too few matches or no consistent pose.
    #[error("not localized: {0}")]
    NotLocalized(String),
    /// A pose was found, but the phone's prior rules it out (and no pose near the prior).
    #[error("not localized: {0}")]
    RefusedByPrior(String),
}

/// A localized query.
#[derive(Debug, Clone)]
pub struct Localization {
    /// Camera-to-world.
    pub world_from_camera: Isometry3<f64>,
    /// Covariance of (position, rotation vector).
    pub covariance: Matrix6<f64>,
    /// Static inliers used.
    pub inliers_static: usize,
    /// Dynamic inliers used.
    pub inliers_dynamic: usize,
    /// Which estimate(s) the answer rests on.
    pub kept: Kept,
    /// Why, in words.
    pub reason: String,
    /// Placed by the retry near the phone's prior (the map alone gave no acceptable pose).
    pub near_prior: bool,
}

/// Knobs (`[optimizer]` keys).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LocalizeSettings {
    /// PnP.
    pub pnp: PnpSettings,
    /// Fusion.
    pub fusion: FusionSettings,
    /// Joint refinement.
    pub joint: JointSettings,
    /// Retrieval in large static maps.
    pub retrieval: RetrievalSettings,
    /// Guided matching of the dynamic layer.
    pub guided: GuidedSettings,
    /// Use of the phone's pose prior.
    pub prior: PriorSettings,
    /// Use of the phone holder's track (issue #22).
    pub holder: crate::holder::HolderPriorSettings,
    /// View-normalized matching of the box's crops (issue #21), when crops are given.
    pub normalized: NormalizedSettings,
}

fn match_descriptors(
    query: &Descriptors,
    train: &Descriptors,
) -> Result<Vec<(u32, u32)>, MatchError> {
    Ok(matched(query, train)?
        .iter()
        .map(|m| (m.query, m.train))
        .collect())
}

/// The matcher of the descriptors' kind over `query` and `train` (none when either is empty).
fn matched(
    query: &Descriptors,
    train: &Descriptors,
) -> Result<Vec<evsbox_vision::features::Match>, MatchError> {
    if train.is_empty() || query.is_empty() {
        return Ok(Vec::new());
    }
    match query.kind {
        DescriptorKind::Orb => HammingMatcher::default().match_sets(query, train),
        kind @ (DescriptorKind::XFeat | DescriptorKind::Sift) => {
            CosineMatcher::for_kind(kind).match_sets(query, train)
        }
    }
}

/// The points of `layer` a query is matched against: all of them (None), or for a layer with a
/// covisibility index those of the reference images its strongest features vote for.
fn candidate_points(
    features: &Features,
    layer: &LayerPoints,
    retrieval: &RetrievalSettings,
) -> Result<Option<Vec<u32>>, MatchError> {
    let Some(index) = &layer.covisibility else {
        return Ok(None);
    };
    let responses: Vec<f32> = features.keypoints.iter().map(|k| k.response).collect();
    let (_, voters) = strongest(&responses, &features.descriptors, retrieval.vote_features);
    // The vote does not need mutual nearest neighbours (a wrong vote only spreads), and the
    // reverse search over the summary would double its cost.
    let vote = |q: &Descriptors, t: &Descriptors| -> Result<Vec<(u32, u32)>, MatchError> {
        if q.kind != DescriptorKind::Orb {
            return match_descriptors(q, t);
        }
        let matcher = HammingMatcher {
            mutual: false,
            ..HammingMatcher::default()
        };
        Ok(matcher
            .match_sets(q, t)?
            .iter()
            .map(|m| (m.query, m.train))
            .collect())
    };
    Ok(Some(index.candidates(&voters, retrieval, &vote)?.points))
}

/// Query ↔ layer matches (query index, layer index); a layer with a covisibility index is
/// matched only on the points of the images its vote picks.
fn matches(
    features: &Features,
    layer: &LayerPoints,
    retrieval: &RetrievalSettings,
) -> Result<Vec<(u32, u32)>, MatchError> {
    let picked = candidate_points(features, layer, retrieval)?;
    matches_among(features, layer, picked.as_deref())
}

/// Query ↔ layer matches over the `picked` points of `layer` (all of them when None).
fn matches_among(
    features: &Features,
    layer: &LayerPoints,
    picked: Option<&[u32]>,
) -> Result<Vec<(u32, u32)>, MatchError> {
    // Each descriptor set (the built one, then a lifelong map's appearances) is matched on
    // its own, so that the ratio test compares different points and never a point's day
    // look with its night one; a query feature matched under several keeps its closest point.
    let mut best: Vec<Option<(f32, u32)>> = vec![None; features.descriptors.len()];
    for set in layer.descriptor_sets() {
        let part;
        let train = match picked {
            None => set,
            Some(points) => {
                part = subset(set, points);
                &part
            }
        };
        for m in matched(&features.descriptors, train)? {
            let slot = &mut best[m.query as usize];
            if slot.is_none_or(|(d, _)| m.distance < d) {
                *slot = Some((m.distance, m.train));
            }
        }
    }
    Ok(best
        .iter()
        .enumerate()
        .filter_map(|(q, b)| {
            b.map(|(_, t)| (q as u32, picked.map_or(t, |points| points[t as usize])))
        })
        .collect())
}

/// Matches of `layer` near where `prior` projects each point (its windows widened by the
/// prior's own σ). A large layer is searched only on the points retrieval picks: guided over a
/// million points, one query took 16 s.
fn matches_near_prior(
    query: &Query<'_>,
    layer: &LayerPoints,
    picked: Option<&[u32]>,
    prior: &Prior,
    settings: &LocalizeSettings,
) -> Vec<(u32, u32)> {
    let guided = GuidedSettings {
        pose_sigma_m: prior.sigma_position_m,
        pose_sigma_rad: prior.sigma_orientation_deg.to_radians(),
        max_radius_px: settings.guided.max_radius_px * 2.0,
        ..settings.guided
    };
    let search = |points: &LayerPoints| {
        guided_matches(
            query.camera,
            &prior.world_from_camera,
            &query.keypoints,
            &query.features.descriptors,
            points,
            &guided,
        )
    };
    let Some(picked) = picked else {
        return search(layer);
    };
    search(&layer.subset(picked))
        .into_iter()
        .map(|(q, t)| (q, picked[t as usize]))
        .collect()
}

struct LayerFit {
    solution: Option<PnpSolution>,
    points: Vec<Point3<f64>>,
    covariances: Vec<Matrix3<f64>>,
    pixels: Vec<Point2<f64>>,
    failure: String,
    /// The layer's claim scale (its covariance already carries it).
    claim_scale: f64,
}

fn fit(
    camera: &PinholeCamera,
    keypoints: &[Point2<f64>],
    layer: &LayerPoints,
    pairs: &[(u32, u32)],
    settings: &PnpSettings,
    name: &str,
) -> LayerFit {
    let points: Vec<Point3<f64>> = pairs
        .iter()
        .map(|&(_, t)| layer.positions[t as usize])
        .collect();
    let covariances: Vec<Matrix3<f64>> = pairs
        .iter()
        .map(|&(_, t)| layer.covariances[t as usize])
        .collect();
    let pixels: Vec<Point2<f64>> = pairs.iter().map(|&(q, _)| keypoints[q as usize]).collect();
    let (solution, failure) = match solve_pnp(camera, &points, &pixels, settings) {
        Ok(mut s) => {
            // The residuals do not see an error the layer's points share (claims.rs).
            s.covariance *= layer.claim_scale * layer.claim_scale;
            (Some(s), String::new())
        }
        Err(
            e @ (PnpError::TooFewCorrespondences { .. }
            | PnpError::NoConsensus { .. }
            | PnpError::Degenerate(_)),
        ) => (None, format!("{name}: {e}")),
        Err(e) => (None, format!("{name}: {e}")),
    };
    LayerFit {
        solution,
        points,
        covariances,
        pixels,
        failure,
        claim_scale: layer.claim_scale,
    }
}

/// The `direct` method's one cloud: static and dynamic points as if they were the same kind,
/// and the pairs (query feature, point) into it. Only the matched points enter the fit, so the
/// cloud holds just those: copying the whole static layer per query cost more than the fit on
/// a large map. Static pairs come first.
fn global_cloud(
    static_layer: &LayerPoints,
    static_pairs: &[(u32, u32)],
    dynamic_layer: &LayerPoints,
    dynamic_pairs: &[(u32, u32)],
) -> (LayerPoints, Vec<(u32, u32)>) {
    let mut union = LayerPoints::empty(static_layer.descriptors.kind);
    let mut pairs = Vec::with_capacity(static_pairs.len() + dynamic_pairs.len());
    for (layer, layer_pairs) in [(static_layer, static_pairs), (dynamic_layer, dynamic_pairs)] {
        for &(q, t) in layer_pairs {
            pairs.push((q, union.positions.len() as u32));
            union.positions.push(layer.positions[t as usize]);
            union.covariances.push(layer.covariances[t as usize]);
        }
    }
    (union, pairs)
}

fn estimate(s: &PnpSolution) -> PoseEstimate {
    PoseEstimate {
        world_from_camera: s.world_from_camera,
        covariance: s.covariance,
        inliers: s.inliers.len(),
    }
}

/// Localizes the query `image` seen by `camera` against `static_layer` and `dynamic_layer`,
/// checked against the phone's `prior` when it sent one. With `dynamic_glue`, the dynamic
/// layer is matched by LighterGlue inside the guided windows (`guided::glued_matches`).
#[allow(clippy::too_many_arguments)] // one query's inputs; a struct would only rename them
pub fn localize(
    extractor: &mut dyn FeatureExtractor,
    dynamic_glue: Option<&mut LighterGlueMatcher>,
    image: &GrayImage<'_>,
    camera: &PinholeCamera,
    static_layer: &LayerPoints,
    dynamic_layer: &LayerPoints,
    method: Method,
    prior: Option<&Prior>,
    settings: &LocalizeSettings,
) -> Result<Localization, LocalizeError> {
    let features = extractor.extract(image)?;
    localize_features(
        &features,
        dynamic_glue,
        camera,
        static_layer,
        dynamic_layer,
        method,
        prior,
        settings,
    )
}

/// [`localize`] of a query whose features are already extracted (the lifelong map keeps them
/// as the query's observation: `observe.rs`).
#[allow(clippy::too_many_arguments)] // as localize
pub fn localize_features(
    features: &Features,
    dynamic_glue: Option<&mut LighterGlueMatcher>,
    camera: &PinholeCamera,
    static_layer: &LayerPoints,
    dynamic_layer: &LayerPoints,
    method: Method,
    prior: Option<&Prior>,
    settings: &LocalizeSettings,
) -> Result<Localization, LocalizeError> {
    localize_features_with(
        features,
        DynamicSearch {
            glue: dynamic_glue,
            normalization: None,
        },
        camera,
        static_layer,
        dynamic_layer,
        method,
        prior,
        settings,
    )
}

/// How cvpo and joint search the box's objects once P_s is known.
pub struct DynamicSearch<'a> {
    /// LighterGlue (XFeat maps): the guided search's matcher, and the normalized one's.
    pub glue: Option<&'a mut LighterGlueMatcher>,
    /// The box's crops of its objects, matched after view normalization instead of the
    /// dynamic layer's descriptors (`normalized.rs`).
    pub normalization: Option<ViewNormalization<'a>>,
}

/// What view normalization needs besides the query.
pub struct ViewNormalization<'a> {
    /// The query's image (gray, the camera's size): each object's region is described again.
    pub image: GrayImage<'a>,
    /// The box's crops of the objects at (about) the query's time.
    pub crops: &'a [ObjectCrop],
    /// Describes the warped crops (the query's own extractor: the same kind).
    pub extractor: &'a mut dyn FeatureExtractor,
}

/// [`localize_features`] with the dynamic search spelled out.
#[allow(clippy::too_many_arguments)] // as localize
pub fn localize_features_with<'a>(
    features: &'a Features,
    dynamic: DynamicSearch<'a>,
    camera: &'a PinholeCamera,
    static_layer: &LayerPoints,
    dynamic_layer: &LayerPoints,
    method: Method,
    prior: Option<&Prior>,
    settings: &LocalizeSettings,
) -> Result<Localization, LocalizeError> {
    let DynamicSearch {
        glue: dynamic_glue,
        normalization,
    } = dynamic;
    let query = Query {
        camera,
        keypoints: features
            .keypoints
            .iter()
            .map(|k| Point2::new(k.x as f64, k.y as f64))
            .collect(),
        features,
        // Once per query: the retry near a prior searches the same retrieved points.
        static_candidates: candidate_points(features, static_layer, &settings.retrieval)?,
        dynamic_glue: std::cell::RefCell::new(dynamic_glue),
        normalization: std::cell::RefCell::new(normalization),
    };
    let first = solve(&query, static_layer, dynamic_layer, method, None, settings);
    let Some(prior) = settings.prior.in_use(prior) else {
        return first;
    };
    let gate = settings.prior.gate_sigma;
    // Whether the map alone found a pose that the prior then ruled out: a refusal, rather than
    // a query nothing could place.
    let (map_alone, refused) = match first {
        Ok(answer) => match prior.admits(&answer.world_from_camera, &answer.covariance, gate) {
            Ok(()) => return Ok(answer),
            Err(why) => (why.to_string(), true),
        },
        Err(LocalizeError::NotLocalized(why)) => (why, false),
        Err(e) => return Err(e),
    };
    let source = prior.source;
    let near_prior = |why: String, refused: bool| {
        let why = format!("{map_alone}; matched near {source}: {why}");
        if refused {
            LocalizeError::RefusedByPrior(why)
        } else {
            LocalizeError::NotLocalized(why)
        }
    };
    match solve(
        &query,
        static_layer,
        dynamic_layer,
        method,
        Some(prior),
        settings,
    ) {
        Ok(mut answer) => {
            prior
                .admits(&answer.world_from_camera, &answer.covariance, gate)
                .map_err(|why| near_prior(why.to_string(), true))?;
            answer.reason = format!(
                "{}, matched near {source} (the map alone: {map_alone})",
                answer.reason
            );
            answer.near_prior = true;
            Ok(answer)
        }
        Err(LocalizeError::NotLocalized(why)) => Err(near_prior(why, refused)),
        Err(e) => Err(e),
    }
}

/// A query's features, ready to match.
struct Query<'a> {
    camera: &'a PinholeCamera,
    keypoints: Vec<Point2<f64>>,
    features: &'a Features,
    /// The static points retrieval picks for it (None: all of them).
    static_candidates: Option<Vec<u32>>,
    /// The learned matcher of the dynamic layer, when configured (borrowed by each solve).
    dynamic_glue: std::cell::RefCell<Option<&'a mut LighterGlueMatcher>>,
    normalization: std::cell::RefCell<Option<ViewNormalization<'a>>>,
}

/// The method's answer for `query`; with `near` the static layer is matched only near where
/// that prior projects each point (guided, as the dynamic layer is by P_s).
fn solve(
    query: &Query<'_>,
    static_layer: &LayerPoints,
    dynamic_layer: &LayerPoints,
    method: Method,
    near: Option<&Prior>,
    settings: &LocalizeSettings,
) -> Result<Localization, LocalizeError> {
    let (camera, keypoints, features) = (query.camera, &query.keypoints, query.features);
    let picked = query.static_candidates.as_deref();
    let static_pairs = match near {
        None => matches_among(features, static_layer, picked)?,
        Some(prior) => matches_near_prior(query, static_layer, picked, prior, settings),
    };
    // CVPO and joint match the dynamic layer guided by P_s when there is one (see guided.rs);
    // direct, the DirectEVS-like baseline, matches everything against everything.
    let dynamic_pairs = match method {
        Method::Static => Vec::new(),
        Method::Direct => matches(features, dynamic_layer, &settings.retrieval)?,
        Method::Cvpo | Method::Joint => Vec::new(), // after P_s, below
    };
    let not_localized = |why: String| LocalizeError::NotLocalized(why);
    match method {
        Method::Static => {
            let s = fit(
                camera,
                keypoints,
                static_layer,
                &static_pairs,
                &settings.pnp,
                "static map",
            );
            let solution = s.solution.ok_or_else(|| not_localized(s.failure))?;
            Ok(Localization {
                world_from_camera: solution.world_from_camera,
                covariance: solution.covariance,
                inliers_static: solution.inliers.len(),
                inliers_dynamic: 0,
                kept: Kept::Static,
                reason: format!(
                    "static map: {} inliers of {} matches",
                    solution.inliers.len(),
                    static_pairs.len()
                ),
                near_prior: false,
            })
        }
        Method::Direct => {
            let (union, pairs) =
                global_cloud(static_layer, &static_pairs, dynamic_layer, &dynamic_pairs);
            let fitted = fit(
                camera,
                keypoints,
                &union,
                &pairs,
                &settings.pnp,
                "global point cloud",
            );
            let solution = fitted
                .solution
                .ok_or_else(|| not_localized(fitted.failure))?;
            let inliers_dynamic = solution
                .inliers
                .iter()
                .filter(|&&i| i >= static_pairs.len())
                .count();
            Ok(Localization {
                world_from_camera: solution.world_from_camera,
                covariance: solution.covariance,
                inliers_static: solution.inliers.len() - inliers_dynamic,
                inliers_dynamic,
                kept: Kept::Both,
                reason: format!(
                    "direct alignment on the global cloud: {} inliers",
                    solution.inliers.len()
                ),
                near_prior: false,
            })
        }
        Method::Cvpo | Method::Joint => {
            let s = fit(
                camera,
                keypoints,
                static_layer,
                &static_pairs,
                &settings.pnp,
                "static map",
            );
            let mut glue = query.dynamic_glue.borrow_mut();
            // LighterGlue takes XFeat descriptors; an ORB map is searched by distance.
            let glue = glue
                .as_mut()
                .filter(|_| features.descriptors.kind == DescriptorKind::XFeat);
            let mut normalization = query.normalization.borrow_mut();
            let mut normalized_layer = None;
            let mut normalized_shared: Option<Vec<Matrix3<f64>>> = None;
            let mut normalized_pixels: Option<Vec<Point2<f64>>> = None;
            // The guess that places the box's crops in the query: P_s, or the phone's prior
            // when the retry near it runs and the static map still gave no pose.
            let guess = s
                .solution
                .as_ref()
                .map(|p_s| p_s.world_from_camera)
                .or(near.map(|prior| prior.world_from_camera));
            let dynamic_pairs = match (guess, normalization.as_mut(), &s.solution) {
                (Some(guess), Some(n), _) => {
                    let found = normalized_matches(
                        camera,
                        &guess,
                        &n.image,
                        n.crops,
                        &mut *n.extractor,
                        glue.map(|g| &mut **g),
                        &settings.normalized,
                    )?;
                    // Its own layer and pixels: the query keypoints were found inside each
                    // object's region, not among the query's features.
                    let kind = features.descriptors.kind;
                    let mut layer = LayerPoints::empty(kind);
                    let mut pairs = Vec::with_capacity(found.len());
                    let blank = vec![0u8; kind.bytes()];
                    for (i, m) in found.iter().enumerate() {
                        pairs.push((i as u32, i as u32));
                        layer.positions.push(m.point);
                        layer.covariances.push(m.covariance);
                        layer.descriptors.push(&blank);
                    }
                    normalized_pixels = Some(found.iter().map(|m| m.pixel).collect());
                    normalized_layer = Some(layer);
                    normalized_shared = Some(found.iter().map(|m| m.shared).collect());
                    pairs
                }
                (_, _, Some(p_s)) => match glue {
                    Some(glue) => glued_matches(
                        camera,
                        &p_s.world_from_camera,
                        keypoints,
                        &features.descriptors,
                        dynamic_layer,
                        &settings.guided,
                        glue,
                    )?,
                    None => guided_matches(
                        camera,
                        &p_s.world_from_camera,
                        keypoints,
                        &features.descriptors,
                        dynamic_layer,
                        &settings.guided,
                    ),
                },
                (_, _, None) => matches(features, dynamic_layer, &settings.retrieval)?,
            };
            let normalized = normalized_layer.is_some();
            let dynamic_layer = normalized_layer.as_ref().unwrap_or(dynamic_layer);
            let dynamic_keypoints = normalized_pixels.as_deref().unwrap_or(keypoints);
            let mut d = fit(
                camera,
                dynamic_keypoints,
                dynamic_layer,
                &dynamic_pairs,
                &settings.pnp,
                "dynamic map",
            );
            // A pose from the box's objects moves with the objects' own depth error, which
            // every point of an object shares and no residual shows: it adds to the pose's
            // position covariance whole (the mean over the inliers' objects).
            if let (Some(shared), Some(p_d)) = (&normalized_shared, d.solution.as_mut()) {
                let mut sum = Matrix3::zeros();
                for &i in &p_d.inliers {
                    sum += shared[dynamic_pairs[i].1 as usize];
                }
                let mean = sum / p_d.inliers.len().max(1) as f64;
                let mut position = p_d.covariance.fixed_view_mut::<3, 3>(0, 0);
                position += mean;
            }
            let (fused, inliers_static, inliers_dynamic) = match (&s.solution, &d.solution) {
                (None, None) => return Err(not_localized(format!("{}; {}", s.failure, d.failure))),
                (Some(a), None) => (
                    evsbox_vision::fusion::FusedPose {
                        world_from_camera: a.world_from_camera,
                        covariance: a.covariance,
                        kept: Kept::Static,
                        reason: format!("static map only ({})", d.failure),
                    },
                    a.inliers.len(),
                    0,
                ),
                (None, Some(b)) => (
                    evsbox_vision::fusion::FusedPose {
                        world_from_camera: b.world_from_camera,
                        covariance: b.covariance,
                        kept: Kept::Dynamic,
                        reason: format!("dynamic map only ({})", s.failure),
                    },
                    0,
                    b.inliers.len(),
                ),
                (Some(a), Some(b)) => (
                    cvpo(&estimate(a), &estimate(b), &settings.fusion),
                    a.inliers.len(),
                    b.inliers.len(),
                ),
            };
            if method == Method::Cvpo {
                return Ok(Localization {
                    world_from_camera: fused.world_from_camera,
                    covariance: fused.covariance,
                    inliers_static: if fused.kept == Kept::Dynamic {
                        0
                    } else {
                        inliers_static
                    },
                    inliers_dynamic: if fused.kept == Kept::Static {
                        0
                    } else {
                        inliers_dynamic
                    },
                    kept: fused.kept,
                    reason: fused.reason,
                    near_prior: false,
                });
            }
            // Joint: every inlier of either layer, each with its own covariance. A layer without
            // a pose of its own (too few matches for PnP) still contributes the matches that
            // agree with the fused pose within their image-space uncertainty (3 σ).
            // Matches guided by P_s agree with it by construction, so that test would let any
            // of them in: guided dynamic matches count only with a consensus (P_d) of their own.
            let guided = s.solution.is_some() || normalized;
            let mut weighted = Vec::new();
            let camera_from_world = fused.world_from_camera.inverse();
            for (fitted, unverifiable) in [(&s, false), (&d, guided)] {
                let candidates: Vec<WeightedMatch> = (0..fitted.points.len())
                    .map(|i| WeightedMatch {
                        point: fitted.points[i],
                        covariance: fitted.covariances[i],
                        pixel: fitted.pixels[i],
                        sigma_scale: fitted.claim_scale,
                    })
                    .collect();
                match &fitted.solution {
                    Some(solution) => {
                        weighted.extend(solution.inliers.iter().map(|&i| candidates[i]))
                    }
                    None if unverifiable => {}
                    None => weighted.extend(candidates.into_iter().filter(|m| {
                        evsbox_vision::fusion::whitened_residual(
                            camera,
                            &camera_from_world,
                            m,
                            settings.joint.sigma_px,
                        )
                        .is_some_and(|r| r.norm() <= 3.0)
                    })),
                }
            }
            let inliers_static = weighted
                .iter()
                .filter(|m| m.covariance == Matrix3::zeros())
                .count();
            let inliers_dynamic = weighted.len() - inliers_static;
            let (pose, covariance) =
                joint_refine(camera, &fused.world_from_camera, &weighted, &settings.joint)
                    .ok_or_else(|| not_localized("joint refinement is singular".into()))?;
            Ok(Localization {
                world_from_camera: pose,
                covariance,
                inliers_static,
                inliers_dynamic,
                kept: Kept::Both,
                reason: format!("joint refinement over {inliers_static} static and {inliers_dynamic} dynamic inliers, from {}", fused.reason),
                near_prior: false,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layer(positions: &[[f64; 3]], sigma: f64) -> LayerPoints {
        let mut layer = LayerPoints::empty(DescriptorKind::Orb);
        for p in positions {
            layer.positions.push(Point3::new(p[0], p[1], p[2]));
            layer.covariances.push(Matrix3::identity() * sigma * sigma);
        }
        layer
    }

    #[test]
    fn the_global_cloud_holds_the_matched_points_of_both_layers_in_pair_order() {
        let fixed = layer(&[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [2.0, 0.0, 1.0]], 0.0);
        let moving = layer(&[[5.0, 5.0, 5.0], [6.0, 6.0, 6.0]], 0.1);
        let (cloud, pairs) = global_cloud(&fixed, &[(7, 2), (3, 0)], &moving, &[(9, 1)]);
        assert_eq!(pairs, vec![(7, 0), (3, 1), (9, 2)]);
        assert_eq!(cloud.len(), 3);
        assert_eq!(cloud.positions[0], Point3::new(2.0, 0.0, 1.0));
        assert_eq!(cloud.positions[1], Point3::new(0.0, 0.0, 1.0));
        assert_eq!(cloud.positions[2], Point3::new(6.0, 6.0, 6.0));
        assert_eq!(cloud.covariances[0], Matrix3::zeros());
        assert!((cloud.covariances[2][(0, 0)] - 0.01).abs() < 1e-12);
    }
}
