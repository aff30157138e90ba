//! `evsbox dataset`: datasets from what operators have.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Subcommand;
use evsbox_cli::dataset_import::{import, PosedSource, QuerySplit};

use super::{print_json_or, Context};

/// Datasets (docs/dataset.md) from what operators have.
#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Turns posed photos (a COLMAP model, a transforms.json or a kapture dataset) into a
    /// dataset: reference images for the map and held-out queries with their poses as ground
    /// truth, for `evsbox eval` (static and joint; there are no box recordings).
    Import {
        /// A COLMAP model (cameras, images; .txt or .bin); needs --images.
        #[arg(long, required_unless_present_any = ["transforms", "kapture"], conflicts_with_all = ["transforms", "kapture"], requires = "images")]
        colmap: Option<PathBuf>,
        /// A nerfstudio / instant-ngp transforms.json (OpenGL axes, converted).
        #[arg(long, conflicts_with = "kapture")]
        transforms: Option<PathBuf>,
        /// A kapture dataset's root.
        #[arg(long)]
        kapture: Option<PathBuf>,
        /// Directory the image names are relative to (--colmap; for --transforms, default:
        /// the file's directory).
        #[arg(long)]
        images: Option<PathBuf>,
        /// Hold out every N-th image in name order as a query (index % N == N − 1).
        #[arg(long, value_name = "N", conflicts_with = "queries", value_parser = clap::value_parser!(u32).range(2..))]
        query_every: Option<u32>,
        /// Hold out the images named in this file (one name a line) as queries.
        #[arg(long, value_name = "FILE")]
        queries: Option<PathBuf>,
        /// Venue name for the tables.
        #[arg(long, default_value = "imported")]
        scene: String,
        /// Name of the session holding the queries.
        #[arg(long, default_value = "photos")]
        session: String,
        /// Dataset directory to create (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
}

impl DatasetCommand {
    /// Runs the subcommand.
    pub fn run(self, _ctx: &Context) -> anyhow::Result<ExitCode> {
        match self {
            DatasetCommand::Import {
                colmap,
                transforms,
                kapture,
                images,
                query_every,
                queries,
                scene,
                session,
                out,
                json,
            } => {
                let source = match (&colmap, &transforms, &kapture) {
                    (Some(model), _, _) => PosedSource::Colmap {
                        model,
                        images: images
                            .as_deref()
                            .ok_or_else(|| anyhow::anyhow!("--colmap needs --images"))?,
                    },
                    (_, Some(file), _) => PosedSource::Transforms {
                        file,
                        images: images.as_deref(),
                    },
                    (_, _, Some(root)) => PosedSource::Kapture { root },
                    _ => anyhow::bail!("give --colmap, --transforms or --kapture"),
                };
                let split = match (query_every, &queries) {
                    (Some(n), _) => QuerySplit::Every(n as usize),
                    (_, Some(list)) => QuerySplit::from_list(list)?,
                    _ => anyhow::bail!("give --query-every N or --queries FILE"),
                };
                let report = import(&source, &split, &scene, &session, &out)?;
                print_json_or(json, &report, || {
                    format!(
                        "{}: {} reference images, {} queries in session {} (evaluate with `evsbox eval --dataset {}`)\n",
                        report.dataset.display(),
                        report.reference,
                        report.queries,
                        report.session,
                        report.dataset.display()
                    )
                })?;
                Ok(ExitCode::SUCCESS)
            }
        }
    }
}
