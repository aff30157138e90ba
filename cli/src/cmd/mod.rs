//! The `evsbox` subcommands, one module each: its arguments (`#[derive(Args)]`) and its
//! `run`, which wires them to the library (`evsbox_cli`) and returns the exit code.
//!
//! Owns: argument shapes, value checks clap can make (ranges, value enums), printing, exit
//! codes. Never: logic a test would want to call (that lives in the library), or
//! `process::exit` (codes are returned so that destructors run and output is flushed).

pub mod calibrate;
pub mod dataset;
pub mod eval;
pub mod events;
pub mod localize;
pub mod map;
pub mod models;
pub mod query;
pub mod record;
pub mod run;
pub mod status;
pub mod tls;
pub mod token;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context as _};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_schemas::gateway_to_optimizer::MethodId;
use evsbox_schemas::services::{DAEMONS, OPTIONAL_DAEMONS};

/// What every subcommand gets: the loaded configuration and where it came from.
pub struct Context {
    /// The configuration (`--config`, `$EVSBOX_CONFIG`, /etc/evsbox/evsbox.toml or defaults).
    pub config: EvsboxConfig,
    /// `--config` as given, for the processes a command starts.
    pub config_path: Option<PathBuf>,
    /// The iceoryx2 domain of the configuration.
    pub domain: String,
}

impl Context {
    /// Removes what the stopped domain left in /dev/shm and iceoryx2's directory (the static
    /// map's shared copy included), unless a node of the domain still runs: `evsbox run`,
    /// `stop` and `status` all leave a stopped domain clean.
    pub fn domain_leftovers(
        &self,
    ) -> Result<evsbox_runtime::leftovers::Removed, evsbox_runtime::leftovers::LeftoverError> {
        let shared_dir: Option<PathBuf> = self
            .config
            .value::<String>("mapserver.shared_dir")
            .ok()
            .filter(|d| !d.is_empty())
            .map(Into::into);
        let extra: Vec<&std::path::Path> = shared_dir.iter().map(PathBuf::as_path).collect();
        evsbox_runtime::leftovers::remove_domain_leftovers(&self.config, &extra)
    }
}

/// The exit code of a check: success when it passed.
pub fn verdict(passed: bool) -> ExitCode {
    if passed {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

/// Prints `value` as pretty JSON when `json`, else `text()`.
pub fn print_json_or<T: serde::Serialize + ?Sized>(
    json: bool,
    value: &T,
    text: impl FnOnce() -> String,
) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(value)?);
    } else {
        print!("{}", text());
    }
    Ok(())
}

/// A clap value parser for a number within `[low, high]` (`low_open`: within `(low, high]`).
pub fn number_within(
    low: f64,
    high: f64,
    low_open: bool,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |text: &str| {
        let value: f64 = text
            .parse()
            .map_err(|_| format!("`{text}` is not a number"))?;
        let above_low = if low_open { value > low } else { value >= low };
        if above_low && value <= high {
            Ok(value)
        } else {
            let open = if low_open { '(' } else { '[' };
            Err(format!("must be within {open}{low}, {high}], not {value}"))
        }
    }
}

/// A localization method, by its API name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    /// The static map only.
    Static,
    /// DirectEVS-like: one PnP over static and dynamic points alike.
    Direct,
    /// Cross-view pose optimization (paper eq. 8–10).
    Cvpo,
    /// One covariance-weighted refinement over both layers' inliers.
    Joint,
}

impl MethodArg {
    /// The wire/API method.
    pub fn id(self) -> MethodId {
        match self {
            Self::Static => MethodId::Static,
            Self::Direct => MethodId::Direct,
            Self::Cvpo => MethodId::Cvpo,
            Self::Joint => MethodId::Joint,
        }
    }

    /// The optimizer's method.
    pub fn method(self) -> evsbox_optimizer::Method {
        evsbox_optimizer::Method::of_id(self.id()).expect("every named method is the optimizer's")
    }
}

/// `--bin-dir`, or the directory of this executable.
pub fn bin_dir_or_here(bin_dir: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    match bin_dir {
        Some(dir) => Ok(dir),
        None => std::env::current_exe()
            .context("locating this executable")?
            .parent()
            .map(PathBuf::from)
            .context("this executable has no directory"),
    }
}

/// `--only` checked against the known daemons (empty = every daemon of a box), plus the
/// bridge when `bridge` is set (a venue of several boxes, issue #25).
pub fn daemons_of(only: Vec<String>, bridge: bool) -> anyhow::Result<Vec<String>> {
    let mut daemons: Vec<String> = if only.is_empty() {
        DAEMONS.iter().map(|s| s.to_string()).collect()
    } else {
        for name in &only {
            if !DAEMONS.contains(&name.as_str()) && !OPTIONAL_DAEMONS.contains(&name.as_str()) {
                bail!(
                    "unknown daemon {name:?}; known: {}, {}",
                    DAEMONS.join(", "),
                    OPTIONAL_DAEMONS.join(", ")
                );
            }
        }
        only
    };
    if bridge && !daemons.iter().any(|d| d == "bridge") {
        daemons.push("bridge".into());
    }
    Ok(daemons)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_checked_against_their_range() {
        let closed = number_within(0.0, 1.0, false);
        assert_eq!(closed("0"), Ok(0.0));
        assert_eq!(closed("1"), Ok(1.0));
        assert!(closed("1.01").unwrap_err().contains("[0, 1]"));
        let open = number_within(0.0, 600.0, true);
        assert!(open("0").unwrap_err().contains("(0, 600]"));
        assert!(open("x").unwrap_err().contains("not a number"));
        assert!(open("NaN").is_err());
    }

    #[test]
    fn method_names_are_the_apis() {
        use clap::ValueEnum;
        for m in MethodArg::value_variants() {
            let name = m.to_possible_value().unwrap().get_name().to_string();
            assert_eq!(MethodId::from_name(&name), Some(m.id()));
        }
    }
}
