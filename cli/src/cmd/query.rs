//! `evsbox query`: one phone-like query to a gateway.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

use super::{verdict, Context, MethodArg};

/// Sends one phone-like query to a gateway and prints the answer.
#[derive(Args)]
pub struct QueryArgs {
    /// Gateway URL, e.g. https://evsbox.local:8870 (http:// only to a loopback gateway or
    /// one with allow_plaintext).
    #[arg(long)]
    url: String,
    /// For https: trust the box certificates this CA signed (the box's `ca.pem`).
    #[arg(long, value_name = "FILE", conflicts_with = "pin")]
    ca: Option<PathBuf>,
    /// For https: trust exactly the certificate with this SHA-256 fingerprint
    /// (`evsbox tls show`), whatever its name.
    #[arg(long, value_name = "SHA-256 FP")]
    pin: Option<String>,
    /// Device token.
    #[arg(long)]
    token: String,
    /// JPEG or PNG image.
    #[arg(long)]
    image: PathBuf,
    /// Camera: MODEL:width,height,params… (COLMAP model names), a COLMAP camera JSON file or
    /// a COLMAP cameras.txt (its first camera).
    #[arg(long)]
    camera: String,
    /// Capture time on the box clock, µs (0 = now).
    #[arg(long, default_value_t = 0)]
    timestamp: u64,
    /// Method (default: the optimizer's).
    #[arg(long, value_enum)]
    method: Option<MethodArg>,
    /// The phone's own pose estimate, camera-to-world in the map frame:
    /// X,Y,Z,QW,QX,QY,QZ[,SIGMA_M,SIGMA_DEG]. An answer it rules out is refused (422).
    #[arg(long, value_name = "X,Y,Z,QW,QX,QY,QZ[,SIGMA_M,SIGMA_DEG]")]
    prior: Option<String>,
    /// The phone's recent VIO trajectory, a CSV with the header t_us,x,y,z,qw,qx,qy,qz
    /// (box-clock µs; odometry frame, y up as ARKit/ARCore): at most 200 rows over 10 s.
    #[arg(long, value_name = "FILE.csv")]
    motion: Option<PathBuf>,
}

impl QueryArgs {
    /// Sends the query; exit 1 unless the gateway answered 200.
    pub fn run(self, _ctx: &Context) -> anyhow::Result<ExitCode> {
        let camera = evsbox_cli::localize::camera_arg(&self.camera)?;
        let prior = self
            .prior
            .as_deref()
            .map(evsbox_cli::query::parse_prior)
            .transpose()?;
        let motion = self
            .motion
            .as_deref()
            .map(evsbox_cli::query::read_motion_csv)
            .transpose()?;
        let trust = evsbox_tls::client::trust_of(self.ca.as_deref(), self.pin.as_deref())?;
        let gateway = evsbox_cli::query::Gateway {
            url: &self.url,
            trust: trust.as_ref(),
            token: &self.token,
        };
        let (status, answer) = evsbox_cli::query::query(
            &gateway,
            &self.image,
            &camera,
            self.timestamp,
            self.method.map(|m| m.id().name()),
            prior.as_ref(),
            motion.as_ref(),
        )?;
        println!("{}", serde_json::to_string_pretty(&answer)?);
        if status != 200 {
            eprintln!("HTTP {status}");
        }
        Ok(verdict(status == 200))
    }
}
