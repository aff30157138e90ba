//! `evsbox eval`: localization accuracy per scene, session and method, and `eval perception`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Subcommand};

use super::{print_json_or, Context, MethodArg};

/// Evaluates the pipeline on a dataset with ground truth: phone localization (APE, AOE per
/// scene, session and method, as the paper's Tables 2–3), or `perception`.
#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct EvalArgs {
    #[command(subcommand)]
    command: Option<EvalCommand>,
    /// Dataset directory (docs/dataset.md).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Static map (.evsmap); default: built from the dataset's reference images.
    #[arg(long)]
    map: Option<PathBuf>,
    /// Methods, comma-separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "static,direct,cvpo,joint"
    )]
    methods: Vec<MethodArg>,
    /// Machine-readable output: a list of rows {scene, session, method, ape_m, aoe_deg,
    /// localized, queries}.
    #[arg(long)]
    json: bool,
    /// One line per query and method on stderr: inliers per layer, the dynamic points in
    /// view of the phone's true pose, which estimate was kept and why.
    #[arg(long)]
    per_query: bool,
    /// Send each query's prior (the dataset's drifting VIO-like pose) with this 1-σ
    /// uncertainty, `METRES,DEGREES` (e.g. 0.3,3): the optimizer refuses answers it rules
    /// out and retries near it ([optimizer] prior_gate_sigma). Default: no prior.
    #[arg(long, value_name = "METRES,DEGREES")]
    prior: Option<String>,
    /// Add the method joint+box: each query carries the phone's VIO motion
    /// (phone/motion/<image>.csv, `evsbox sim` writes it) and is answered as the optimizer
    /// answers it, with the tracked person it is associated with ([optimizer] holder_use).
    /// Its rows count the associations and the wrong ones (the track more than 1 m from the
    /// phone's true floor position).
    #[arg(long)]
    motion: bool,
    /// Measure the cross-view envelope: for every dynamic point in view of each query's true
    /// pose, the angle between the box's and the phone's rays and the scale ratio, and
    /// whether the guided search finds it, by descriptor distance and by LighterGlue (when
    /// installed in [features] models_dir); two tables on stderr.
    #[arg(long)]
    crossview: bool,
    /// cvpo and joint match the box's crop of each object warped into the phone's view (view
    /// normalization, issue #21) instead of the dynamic layer's descriptors: `tracked` (the
    /// default) cuts them from the session's RGB frames around the tracker's and the depth
    /// stage's points, as the mapserver would hold them (it does not hold crops yet);
    /// `truth` around the ground truth's people (synthetic only: the upper bound with a
    /// perfect tracker and depth).
    #[arg(long, value_enum, num_args = 0..=1, default_missing_value = "tracked")]
    view_normalization: Option<ViewNormalizationArg>,
    /// Lifelong map: every method on the map as built (`frozen`) and on a living map that
    /// is refreshed after each session from its localized queries (those the optimizer's
    /// observation gate keeps) and three of the box's frames, observations within 30 days;
    /// each row carries `map` (JSON) and the table names it `method:frozen|living`.
    #[arg(long)]
    lifelong: bool,
    /// The paper's Table 5: every method once per weight α of the dynamic estimate (eq. 10),
    /// comma-separated (e.g. 0.5,1,1.5,2); each row carries its `alpha` and the table names
    /// it `cvpo α=1.5`. Default: `[optimizer] alpha` alone.
    #[arg(long, value_delimiter = ',', value_name = "A,…")]
    alpha: Vec<f64>,
    /// The paper's Table 4: the perception and every method once per Gaussian kernel of the
    /// event image, comma-separated from none,3,5,7,9; each row carries its `blur_kernel`
    /// (0: none). Default: `[preprocess] blur_kernel` alone.
    #[arg(long, value_delimiter = ',', value_name = "K,…", value_parser = parse_blur)]
    blur: Vec<u32>,
    /// The paper's Table 6: the dynamic layers each query sees, `short` (the dynamic features
    /// alive at its time), `long` (the scene-update layer) or `short,long` (both, the
    /// optimizer's own request). Rows carry `layers` when given.
    #[arg(long, value_delimiter = ',', value_enum, value_name = "LAYER,…")]
    layers: Vec<LayerArg>,
    /// Draw APE and AOE over the sessions into this PNG, one line per method (and per swept
    /// setting), one panel per scene.
    #[arg(long, value_name = "FILE.png")]
    plot: Option<PathBuf>,
}

/// `--layers` values.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LayerArg {
    /// Dynamic features alive at the query's time (paper: short-term).
    Short,
    /// The scene-update layer (paper: long-term).
    Long,
}

/// A `--blur` value: `none` or an odd kernel that preprocess accepts.
fn parse_blur(text: &str) -> Result<u32, String> {
    match text.trim() {
        "none" | "0" => Ok(0),
        k => match k.parse::<u32>() {
            Ok(k @ (3 | 5 | 7 | 9)) => Ok(k),
            _ => Err(format!("{k}: choose none, 3, 5, 7 or 9")),
        },
    }
}

/// `--view-normalization` values.
#[derive(Clone, Copy, clap::ValueEnum)]
enum ViewNormalizationArg {
    Tracked,
    Truth,
}

#[derive(Subcommand)]
enum EvalCommand {
    /// Tracking precision/recall at IoU ≥ 0.5 and id switches of the classical tracker, and
    /// the 3D error of the dynamic points of the depth stage.
    Perception {
        /// Dataset directory (docs/dataset.md) with gt/objects.csv per session.
        #[arg(long)]
        dataset: PathBuf,
        /// Static map (.evsmap) for the depth's foot-line source.
        #[arg(long)]
        map: Option<PathBuf>,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Whether what the box sees can be found in the phone's images at all (synthetic
    /// datasets: the ground truth judges): each person in the box's frame nearest a query,
    /// matched into the phone's image by ORB, XFeat and LighterGlue, raw and warped into the
    /// phone's view, with the share of right matches per ray angle and scale; and static
    /// surfaces likewise.
    Appearance {
        /// Dataset directory with gt/objects.csv per session.
        #[arg(long)]
        dataset: PathBuf,
        /// A match is right within this many pixels of the geometry in the phone's image.
        #[arg(long, default_value_t = 3.0)]
        tolerance_px: f64,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
}

impl EvalArgs {
    /// Runs the evaluation with the stages configured as the daemons are.
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        let config = &ctx.config;
        let prior = self
            .prior
            .as_deref()
            .map(evsbox_cli::eval_localization::parse_prior_sigmas)
            .transpose()?;
        let optimizer: evsbox_optimizer::OptimizerConfig = config.section("optimizer")?;
        let mapserver: evsbox_mapserver::MapServerConfig = config.section("mapserver")?;
        let tracker: evsbox_tracker::TrackerConfig = config.section("tracker")?;
        let preprocess: evsbox_preprocess::PreprocessConfig = config.section("preprocess")?;
        let depth: evsbox_depth::DepthConfig = config.section("depth")?;
        let features: evsbox_runtime::config::FeaturesSection = config.section("features")?;
        let settings = |static_map: Option<PathBuf>| evsbox_cli::eval::EvalSettings {
            preprocess: preprocess.clone(),
            detector: tracker.detector(),
            tracking: tracker.tracking(),
            rgb_confirm: tracker.rgb_confirm.then(|| tracker.confirm()),
            person_scale: (tracker.person_height_m > 0.0)
                .then_some((depth.floor_z_m, tracker.person_height_m)),
            depth: depth.geometric(),
            stage: depth.stage(),
            features: (
                features.backend.clone(),
                features.models_dir.clone(),
                features.max_features,
                features.intra_threads,
            ),
            static_map,
            per_query: self.per_query,
            prior,
            motion: self.motion,
            dynamic_matcher: optimizer.dynamic_matcher,
            crossview: self.crossview,
            view_normalization: match self.view_normalization {
                None => evsbox_cli::eval::ViewNormalizationMode::Off,
                Some(ViewNormalizationArg::Tracked) => {
                    evsbox_cli::eval::ViewNormalizationMode::Tracked
                }
                Some(ViewNormalizationArg::Truth) => evsbox_cli::eval::ViewNormalizationMode::Truth,
            },
            lifelong: self.lifelong,
            observe: optimizer.observe(),
            lifelong_max_points: mapserver.lifelong_max_points,
            layers: evsbox_schemas::optimizer_to_mapserver::layers::DYNAMIC
                | evsbox_schemas::optimizer_to_mapserver::layers::SCENE_UPDATE,
        };
        match self.command {
            Some(EvalCommand::Perception { dataset, map, json }) => {
                let report = evsbox_cli::eval::evaluate(&dataset, &settings(map))?;
                print_json_or(json, &report, || evsbox_cli::eval::render(&report))?;
            }
            Some(EvalCommand::Appearance {
                dataset,
                tolerance_px,
                json,
            }) => {
                anyhow::ensure!(
                    tolerance_px.is_finite() && tolerance_px > 0.0,
                    "--tolerance-px must be a positive number of pixels, got {tolerance_px}"
                );
                let report = evsbox_cli::eval_appearance::evaluate(
                    &dataset,
                    &evsbox_cli::eval_appearance::AppearanceSettings {
                        tolerance_px,
                        models_dir: PathBuf::from(&features.models_dir),
                        intra_threads: features.intra_threads,
                        min_box_pixels: 400,
                    },
                )?;
                print_json_or(json, &report, || {
                    evsbox_cli::eval_appearance::render(&report)
                })?;
            }
            None => {
                let Some(dataset) = &self.dataset else {
                    anyhow::bail!(
                        "evsbox eval needs --dataset DIR (or a subcommand: perception, appearance)"
                    );
                };
                let methods: Vec<_> = self.methods.iter().map(|m| m.method()).collect();
                for &alpha in &self.alpha {
                    anyhow::ensure!(
                        alpha.is_finite() && alpha > 0.0 && alpha <= 100.0,
                        "--alpha {alpha}: give weights within (0, 100]"
                    );
                }
                use evsbox_schemas::optimizer_to_mapserver::layers;
                let (short, long) = (
                    self.layers.contains(&LayerArg::Short),
                    self.layers.contains(&LayerArg::Long),
                );
                let layer_bits = match (short, long) {
                    (true, false) => layers::DYNAMIC,
                    (false, true) => layers::SCENE_UPDATE,
                    _ => layers::DYNAMIC | layers::SCENE_UPDATE,
                };
                let layer_name = (!self.layers.is_empty()).then_some(match (short, long) {
                    (true, false) => "short",
                    (false, true) => "long",
                    _ => "short,long",
                });
                // A sweep runs the whole evaluation once per value: the blur changes what the
                // perception sees, α only the fusion, and each run is the daemons' own code
                // with that one setting changed.
                let blurs: Vec<Option<u32>> = if self.blur.is_empty() {
                    vec![None]
                } else {
                    self.blur.iter().copied().map(Some).collect()
                };
                let alphas: Vec<Option<f64>> = if self.alpha.is_empty() {
                    vec![None]
                } else {
                    self.alpha.iter().copied().map(Some).collect()
                };
                if !self.blur.is_empty() {
                    // Measured (stop 41): the same dynamic points for every kernel. The paper
                    // blurs the event image for its learned detector; here the classical
                    // tracker and the depth stage read the frame pair's event counts.
                    eprintln!(
                        "evsbox eval: --blur changes the blurred event image only, which the learned tracker reads; this evaluation runs the classical tracker and the depth stage, which read the event counts, so every kernel gives the same dynamic points"
                    );
                }
                let runs = blurs.len() * alphas.len();
                let mut rows = Vec::new();
                for (k, blur) in blurs.iter().enumerate() {
                    for (j, alpha) in alphas.iter().enumerate() {
                        let mut eval_settings = settings(self.map.clone());
                        eval_settings.layers = layer_bits;
                        if let Some(kernel) = blur {
                            eval_settings.preprocess.blur_kernel = *kernel;
                        }
                        let mut localize = optimizer.localize();
                        if let Some(alpha) = alpha {
                            localize.fusion.alpha = *alpha;
                        }
                        if runs > 1 {
                            eprintln!(
                                "evsbox eval: run {} of {runs}{}{}",
                                k * alphas.len() + j + 1,
                                blur.map(|b| format!(", blur {b}")).unwrap_or_default(),
                                alpha.map(|a| format!(", α {a}")).unwrap_or_default(),
                            );
                        }
                        let mut run = evsbox_cli::eval_localization::evaluate(
                            dataset,
                            self.map.as_deref(),
                            &methods,
                            &eval_settings,
                            &localize,
                        )?;
                        for row in &mut run {
                            row.swept = evsbox_cli::eval_localization::Swept {
                                alpha: *alpha,
                                blur_kernel: *blur,
                                layers: layer_name.map(str::to_string),
                            };
                        }
                        rows.extend(run);
                    }
                }
                if let Some(plot) = &self.plot {
                    evsbox_cli::eval_plot::write_plot(plot, &rows)?;
                    eprintln!("evsbox eval: wrote {}", plot.display());
                }
                print_json_or(self.json, &rows, || {
                    evsbox_cli::eval_localization::render(&rows)
                })?;
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
