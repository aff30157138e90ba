//! `evsbox tls`: the phone API's certificate.

use std::net::IpAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Args, Subcommand};

use super::Context;

/// The phone API's TLS certificate: make the per-box one under a local CA, or show what to pin.
#[derive(Args)]
pub struct TlsArgs {
    #[command(subcommand)]
    command: TlsCommand,
}

#[derive(Subcommand)]
enum TlsCommand {
    /// Makes the local CA (once; kept when it exists) and a box certificate it signs, for the
    /// names and addresses phones reach the box by. Prints where they went and the
    /// fingerprint.
    Init {
        /// Directory (default: the folder of `[gateway] tls_cert`).
        #[arg(long)]
        dir: Option<PathBuf>,
        /// A DNS name the box answers to (repeatable; default: this host's name, its
        /// `.local` name and localhost).
        #[arg(long = "name")]
        names: Vec<String>,
        /// An IP address the box answers to (repeatable; 127.0.0.1 and ::1 are always in).
        #[arg(long = "ip")]
        addresses: Vec<IpAddr>,
    },
    /// Prints the box certificate's SHA-256 fingerprint for pinning: `SHA-256 AA:BB:…`.
    Show {
        /// Directory (default: the folder of `[gateway] tls_cert`).
        #[arg(long)]
        dir: Option<PathBuf>,
    },
}

fn directory(dir: Option<PathBuf>, ctx: &Context) -> anyhow::Result<PathBuf> {
    if let Some(dir) = dir {
        return Ok(dir);
    }
    let cert: PathBuf = ctx.config.value("gateway.tls_cert").context(
        "no --dir and no [gateway] tls_cert in the config: say where the certificate goes",
    )?;
    Ok(cert
        .parent()
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(".")))
}

impl TlsArgs {
    /// Makes or shows the certificate.
    pub fn run(self, ctx: &Context) -> anyhow::Result<ExitCode> {
        match self.command {
            TlsCommand::Init {
                dir,
                names,
                addresses,
            } => {
                let dir = directory(dir, ctx)?;
                let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
                let (mut default_names, mut all_addresses) =
                    evsbox_tls::authority::default_names(&host);
                if !names.is_empty() {
                    default_names = names;
                }
                all_addresses.extend(addresses);
                all_addresses.dedup();
                let issued = evsbox_tls::authority::init(
                    &dir,
                    &default_names,
                    &all_addresses,
                    std::time::SystemTime::now(),
                )?;
                eprintln!(
                    "{} local CA {} (phones that trust it accept the box)",
                    if issued.new_ca {
                        "made the"
                    } else {
                        "kept the"
                    },
                    issued.ca.display()
                );
                eprintln!(
                    "box certificate {} and key {} for {}",
                    issued.cert.display(),
                    issued.key.display(),
                    default_names.join(", ")
                );
                println!("{}", issued.fingerprint);
            }
            TlsCommand::Show { dir } => {
                let dir = directory(dir, ctx)?;
                let chain =
                    evsbox_tls::pem::read_chain(&dir.join(evsbox_tls::authority::BOX_CERT))?;
                println!("{}", evsbox_tls::pem::fingerprint(&chain[0]));
            }
        }
        Ok(ExitCode::SUCCESS)
    }
}
