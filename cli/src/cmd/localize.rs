//! `evsbox localize`: phone images placed against a map file, without daemons.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use evsbox_cli::localize::{camera_arg, image_files, OfflineLocalizer};
use evsbox_runtime::config::FeaturesSection;

use super::{verdict, Context, MethodArg};

/// Localizes images against a static map with the optimizer's own step (what the daemon
/// answers a phone), offline: one JSON line per image with `--json`, else one line of text.
#[derive(Args)]
pub struct LocalizeArgs {
    /// Map file (`evsbox map build` or `map import`).
    #[arg(long)]
    map: PathBuf,
    /// Camera of the images: a COLMAP camera JSON, a COLMAP cameras.txt (its first camera)
    /// or MODEL:width,height,params….
    #[arg(long)]
    camera: String,
    /// Method (default: the optimizer's; without the box's layers every method is static).
    #[arg(long, value_enum)]
    method: Option<MethodArg>,
    /// One JSON object per line, in the phone API's shape with `image`.
    #[arg(long)]
    json: bool,
    /// Images (JPEG, PNG) or directories of them.
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

impl LocalizeArgs {
    /// Localizes every image; exit 1 unless all were placed.
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        let optimizer: evsbox_optimizer::OptimizerConfig = ctx.config.section("optimizer")?;
        let features: FeaturesSection = ctx.config.section("features")?;
        let camera = camera_arg(&self.camera)?;
        let method = self
            .method
            .map(MethodArg::method)
            .unwrap_or(optimizer.method);
        let mut localizer = OfflineLocalizer::open(
            &self.map,
            method,
            optimizer.localize(),
            std::path::Path::new(&features.models_dir),
            features.max_features,
        )?;
        let files = image_files(&self.images)?;
        if files.is_empty() {
            anyhow::bail!("no JPEG or PNG images in {:?}", self.images);
        }
        let mut placed = 0;
        for file in &files {
            let answer = localizer.localize(file, &camera);
            placed += answer.pose.is_some() as usize;
            if self.json {
                println!("{}", serde_json::to_string(&answer)?);
            } else {
                match (&answer.pose, &answer.accuracy, &answer.error) {
                    (Some(pose), Some(accuracy), _) => println!(
                        "{}: at ({:.3}, {:.3}, {:.3}) m ± {:.3} m, {:.2}°, {} inliers, {:.0} ms",
                        answer.image,
                        pose.position[0],
                        pose.position[1],
                        pose.position[2],
                        accuracy.position_m,
                        accuracy.orientation_deg,
                        answer.inliers.as_ref().map_or(0, |i| i.static_map),
                        answer.timings_ms.total
                    ),
                    (_, _, Some(error)) => {
                        println!("{}: {}: {}", answer.image, error.code, error.message)
                    }
                    _ => println!("{}: no answer", answer.image),
                }
            }
        }
        eprintln!("{placed} of {} images localized", files.len());
        Ok(verdict(placed == files.len()))
    }
}
