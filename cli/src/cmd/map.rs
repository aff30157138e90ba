//! `evsbox map`: static maps — import, build, show, export, and a lifelong map's versions.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Subcommand, ValueEnum};
use evsbox_cli::{lifelong, map};

use super::{print_json_or, Context};

/// The local features a map is built with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FeaturesArg {
    /// ORB (always available).
    Orb,
    /// XFeat (needs `evsbox models install xfeat`).
    Xfeat,
    /// XFeat when installed, ORB otherwise.
    Auto,
    /// SIFT through OpenCV (always available; sub-pixel keypoints, the most accurate on real
    /// photos).
    Sift,
}

impl FeaturesArg {
    fn name(self) -> &'static str {
        match self {
            Self::Orb => "orb",
            Self::Xfeat => "xfeat",
            Self::Auto => "auto",
            Self::Sift => "sift",
        }
    }
}

/// Static maps: import a COLMAP model, build from posed images, show, export.
#[derive(Subcommand)]
pub enum MapCommand {
    /// Imports a COLMAP sparse model (cameras, images, points3D; .txt or .bin).
    Import {
        /// Directory of the model.
        #[arg(long)]
        colmap: PathBuf,
        /// Directory of the model's images: each 3D point then gets an ORB descriptor.
        #[arg(long)]
        images: Option<PathBuf>,
        /// Map file to write.
        #[arg(long)]
        out: PathBuf,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Builds a map from posed images (extract, match, verify, triangulate, filter): a pose
    /// table, or a COLMAP model's cameras and poses (points, if any, are triangulated again).
    Build {
        /// Directory the image names of the pose table (or model, or transforms file) are
        /// relative to (with --transforms, default: the file's directory).
        #[arg(long, required_unless_present_any = ["transforms", "kapture"])]
        images: Option<PathBuf>,
        /// Pose table (docs/dataset.md: name + wfc_* or cfw_* columns).
        #[arg(long, required_unless_present_any = ["colmap", "transforms", "kapture"], conflicts_with_all = ["colmap", "transforms", "kapture"])]
        poses: Option<PathBuf>,
        /// A kapture dataset (sensors/sensors.txt, records_camera.txt, trajectories.txt).
        #[arg(long, conflicts_with_all = ["colmap", "transforms"])]
        kapture: Option<PathBuf>,
        /// A nerfstudio / instant-ngp transforms.json (phone scanning apps export it; OpenGL
        /// axes, converted).
        #[arg(long, conflicts_with = "colmap")]
        transforms: Option<PathBuf>,
        /// A COLMAP model (cameras, images; .txt or .bin) whose poses to build from, e.g. one
        /// with poses and no points, as a survey or a photogrammetry tool exports it.
        #[arg(long)]
        colmap: Option<PathBuf>,
        /// COLMAP camera JSON (default: camera.json beside the pose table).
        #[arg(long)]
        camera: Option<PathBuf>,
        /// Map file to write.
        #[arg(long)]
        out: PathBuf,
        /// Features per image.
        #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u32).range(1..=100_000))]
        max_features: u32,
        /// Local features of the map. Phone queries are matched with the map's kind.
        #[arg(long, value_enum, default_value = "orb")]
        features: FeaturesArg,
        /// Models directory for --features xfeat|auto (default: $EVSBOX_MODELS_DIR or
        /// /var/lib/evsbox/models).
        #[arg(long)]
        models_dir: Option<PathBuf>,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Summarizes a map file (checksum verified).
    Info {
        /// Map file.
        map: PathBuf,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Checks how far a map's claimed accuracy can be believed: holds out up to 40 of its
    /// surveyed images in turn, places each again without its own observations, and prints
    /// each one's true error against its claim. With --out, writes a copy that keeps the
    /// measured scale (a new content version), for maps built before the check existed.
    Claims {
        /// Map file.
        map: PathBuf,
        /// Write the map with its measured claim scale here (atomically; the input is left
        /// as it is).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Writes a map as a COLMAP text model.
    Export {
        /// Map file.
        map: PathBuf,
        /// Output directory.
        #[arg(long)]
        colmap_txt: PathBuf,
    },
    /// Lists the versions of a lifelong map store (the current one marked *); with --add,
    /// first adds a map file as a new version and makes it current.
    Versions {
        /// The store directory (`[mapserver] static_map` names it).
        #[arg(long)]
        store: PathBuf,
        /// A map file to add as the next version (a survey, a rebuild).
        #[arg(long)]
        add: Option<PathBuf>,
        /// The note stored with an added version.
        #[arg(long, default_value = "", requires = "add")]
        note: String,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Serves an earlier version again (its file as it was: the same answers).
    Rollback {
        /// The store directory.
        #[arg(long)]
        store: PathBuf,
        /// The version to serve.
        version: u64,
    },
    /// What changed between two versions: points added, re-described, retired, per region.
    Diff {
        /// The store directory.
        #[arg(long)]
        store: PathBuf,
        /// The earlier version.
        from: u64,
        /// The later version.
        to: u64,
        /// Side of the floor squares changes are counted in, m.
        #[arg(long, default_value_t = 5.0, value_parser = super::number_within(0.0, 1000.0, true))]
        region_m: f64,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Refreshes the current version from the observations the optimizer kept: new points,
    /// night looks, retired points; the result is a new version, made current.
    Refresh {
        /// The store directory.
        #[arg(long)]
        store: PathBuf,
        /// The observations directory (`[optimizer] observations_dir`).
        #[arg(long)]
        observations: PathBuf,
        /// Observations older than this are deleted and not used, days (default:
        /// `[mapserver] observations_retention_days`).
        #[arg(long, value_parser = super::number_within(0.0, 3650.0, true))]
        retention_days: Option<f64>,
        /// Points the map may hold; the least matched go first (default: `[mapserver]
        /// lifelong_max_points`).
        #[arg(long)]
        max_points: Option<usize>,
        /// Changes need two contributors whose observations lie this far apart, s: what two
        /// phones saw at one moment may be a person walking past.
        #[arg(long, default_value_t = 3600)]
        min_span_s: u64,
        /// The most observations one refresh reads (the newest): its memory stays bounded.
        #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
        max_observations: u64,
        /// Report what would change; write nothing, delete nothing.
        #[arg(long)]
        dry_run: bool,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
}

fn print_info(info: &evsbox_static_map::MapInfo, json: bool) -> anyhow::Result<()> {
    print_json_or(json, info, || map::render_info(info))
}

impl MapCommand {
    /// Imports, builds, shows or exports.
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        match self {
            MapCommand::Import {
                colmap,
                images,
                out,
                json,
            } => print_info(&map::import(&colmap, images.as_deref(), &out)?, json)?,
            MapCommand::Build {
                images,
                poses,
                kapture,
                transforms,
                colmap,
                camera,
                out,
                max_features,
                features,
                models_dir,
                json,
            } => {
                let max_features = max_features as usize;
                let options = evsbox_static_map::build::BuildOptions {
                    max_features,
                    ..Default::default()
                };
                let models_dir = models_dir.unwrap_or_else(evsbox_cli::models::default_dir);
                let mut chosen = evsbox_vision::backend::choose_configured(
                    features.name(),
                    &models_dir.to_string_lossy(),
                    max_features,
                    1,
                )?;
                if features == FeaturesArg::Auto {
                    chosen.log();
                }
                let extractor: Option<&mut dyn evsbox_vision::features::FeatureExtractor> =
                    Some(&mut *chosen.extractor);
                let (report, info) = match (&poses, &colmap, &transforms, &images, &kapture) {
                    (_, _, _, _, Some(root)) => {
                        map::build_map_from_kapture(root, &out, &options, extractor)?
                    }
                    (_, _, Some(file), _, None) => map::build_map_from_transforms(
                        file,
                        images.as_deref(),
                        &out,
                        &options,
                        extractor,
                    )?,
                    (_, Some(model), None, Some(images), None) => {
                        map::build_map_from_colmap(model, images, &out, &options, extractor)?
                    }
                    (Some(poses), None, None, Some(images), None) => map::build_map_with(
                        images,
                        poses,
                        camera.as_deref(),
                        &out,
                        &options,
                        extractor,
                    )?,
                    _ => anyhow::bail!(
                        "give --images DIR with --poses FILE or --colmap DIR, or --transforms FILE, or --kapture DIR"
                    ),
                };
                if json {
                    let both = serde_json::json!({"build": report, "map": info});
                    println!("{}", serde_json::to_string_pretty(&both)?);
                } else {
                    eprintln!(
                        "{} images, {} features, {} pairs, {} matches, {} verified, {} tracks → {} points (mean error {:.2} px)",
                        report.images, report.features, report.pairs, report.matches, report.verified, report.tracks, report.points, report.mean_error_px
                    );
                    eprintln!("{}", map::render_claims(report.claims.as_ref()));
                    print!("{}", map::render_info(&info));
                }
            }
            MapCommand::Info { map: path, json } => print_info(&map::show(&path)?, json)?,
            MapCommand::Claims {
                map: path,
                out,
                json,
            } => {
                let check = map::claims(&path, out.as_deref())?;
                print_json_or(json, &check, || map::render_claims_report(&check))?;
            }
            MapCommand::Export {
                map: path,
                colmap_txt,
            } => {
                map::export(&path, &colmap_txt)?;
                println!("COLMAP text model written to {}", colmap_txt.display());
            }
            MapCommand::Versions {
                store,
                add,
                note,
                json,
            } => {
                if let Some(map) = add {
                    let entry = lifelong::add(&store, &map, &note)?;
                    eprintln!(
                        "{} added as version {} and made current",
                        map.display(),
                        entry.version
                    );
                }
                let versions = lifelong::versions(&store)?;
                print_json_or(json, &versions, || lifelong::render_versions(&versions))?;
            }
            MapCommand::Rollback { store, version } => {
                let from = lifelong::rollback(&store, version)?;
                println!(
                    "map version {version} is current again (was {from}); the mapserver switches to it within seconds"
                );
            }
            MapCommand::Diff {
                store,
                from,
                to,
                region_m,
                json,
            } => {
                let d = lifelong::diff_versions(&store, from, to, region_m)?;
                print_json_or(json, &d, || lifelong::render_diff(&d))?;
            }
            MapCommand::Refresh {
                store,
                observations,
                retention_days,
                max_points,
                min_span_s,
                max_observations,
                dry_run,
                json,
            } => {
                let mapserver: evsbox_mapserver::MapServerConfig =
                    ctx.config.section("mapserver")?;
                let retention_days =
                    retention_days.unwrap_or(mapserver.observations_retention_days);
                let settings = evsbox_static_map::refresh::RefreshSettings {
                    max_points: max_points.unwrap_or(mapserver.lifelong_max_points),
                    min_span_s,
                    ..Default::default()
                };
                let outcome = lifelong::refresh_store(
                    &store,
                    &observations,
                    retention_days,
                    max_observations as usize,
                    &settings,
                    dry_run,
                )?;
                print_json_or(json, &outcome, || lifelong::render_refresh(&outcome))?;
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
