//! Configuration: the embedded defaults (`config/evsbox.toml`), overlaid by the operator's file,
//! validated with messages that say which key is wrong and what is allowed.
//!
//! Owns: the [runtime] and [logging] sections, file lookup, merging, and the [`Validate`]
//! contract each daemon's own section implements. Never: reads a section it does not know how
//! to validate without telling (unknown keys are errors).

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Deserialize;

/// The defaults, documented key by key, as shipped in `config/evsbox.toml`.
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../../../config/evsbox.toml");
/// The operator's file, when it exists and nothing else is named.
pub const SYSTEM_CONFIG_PATH: &str = "/etc/evsbox/evsbox.toml";
/// Environment variable naming a config file (below `--config`).
pub const CONFIG_ENV: &str = "EVSBOX_CONFIG";
/// Environment variable overriding `runtime.domain`.
pub const DOMAIN_ENV: &str = "EVSBOX_DOMAIN";

/// What went wrong with the configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The named file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// file
        path: PathBuf,
        /// cause
        source: std::io::Error,
    },
    /// The file is not valid TOML, or a key has the wrong type or is unknown.
    #[error("config {origin}: {message}")]
    Parse {
        /// file or "defaults"
        origin: String,
        /// parser's explanation (names the key and line)
        message: String,
    },
    /// A value is out of its allowed range.
    #[error("config key {key} = {value}: {allowed}")]
    Invalid {
        /// dotted key, e.g. `preprocess.blur_kernel`
        key: String,
        /// the value found
        value: String,
        /// what is allowed
        allowed: String,
    },
}

/// Reads an optional setting: a missing key is `None`. So is `""`, the form that meant
/// "none" before optional keys (config/evsbox.toml up to 0.1); it is still read, so that an
/// operator's older overlay keeps working, but new files leave the key out.
pub fn optional<'de, D, T>(deserializer: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: From<String>,
{
    let text: Option<String> = Option::deserialize(deserializer)?;
    Ok(text.filter(|t| !t.is_empty()).map(T::from))
}

/// A configuration section that checks its own values.
pub trait Validate {
    /// Returns the first invalid key, with what is allowed.
    fn validate(&self) -> Result<(), ConfigError>;
}

/// Shorthand for an [`ConfigError::Invalid`].
pub fn invalid(key: &str, value: impl std::fmt::Display, allowed: &str) -> ConfigError {
    ConfigError::Invalid {
        key: key.to_string(),
        value: value.to_string(),
        allowed: allowed.to_string(),
    }
}

/// Where log records go.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogOutput {
    /// Journal under systemd when reachable, else stderr.
    Auto,
    /// Always the journal (falls back to stderr with a warning when unreachable).
    Journal,
    /// Always stderr.
    Stderr,
}

/// `[runtime]`
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeSection {
    /// Isolation domain.
    pub domain: String,
    /// iceoryx2 config file (absent = the embedded one).
    #[serde(default, deserialize_with = "optional")]
    pub iceoryx2_config: Option<PathBuf>,
    /// Shared-memory directory to check.
    pub shm_dir: PathBuf,
    /// Free-space margin, MiB.
    pub shm_headroom_mib: u64,
    /// Stop timeout, s.
    pub stop_timeout_s: u64,
}

impl Validate for RuntimeSection {
    fn validate(&self) -> Result<(), ConfigError> {
        validate_domain(&self.domain, "runtime.domain")?;
        if self.stop_timeout_s == 0 || self.stop_timeout_s > 300 {
            return Err(invalid(
                "runtime.stop_timeout_s",
                self.stop_timeout_s,
                "must be 1..=300 seconds",
            ));
        }
        if self.shm_headroom_mib > 1 << 20 {
            return Err(invalid(
                "runtime.shm_headroom_mib",
                self.shm_headroom_mib,
                "must be at most 1048576 (1 TiB)",
            ));
        }
        Ok(())
    }
}

/// Checks that `domain` is usable in iceoryx2 file names.
pub fn validate_domain(domain: &str, key: &str) -> Result<(), ConfigError> {
    let ok = !domain.is_empty()
        && domain.len() <= 32
        && domain
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(invalid(
            key,
            format!("{domain:?}"),
            "letters, digits, '-' and '_' only, 1 to 32 characters",
        ))
    }
}

/// `[logging]`
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoggingSection {
    /// Destination.
    pub output: LogOutput,
    /// EnvFilter directive.
    pub level: String,
}

impl Validate for LoggingSection {
    fn validate(&self) -> Result<(), ConfigError> {
        tracing_subscriber::EnvFilter::try_new(&self.level)
            .map(|_| ())
            .map_err(|e| invalid("logging.level", &self.level, &format!("not a filter: {e}")))
    }
}

/// `[features]`: the local-feature backend every stage that extracts features uses.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FeaturesSection {
    /// "auto" (XFeat when installed, else ORB), "orb", "xfeat" (refuse to start without it) or
    /// "sift" (OpenCV's SIFT: sub-pixel keypoints, the most accurate static localization on
    /// real photos; README, Real photos).
    pub backend: String,
    /// Where `evsbox models install` puts models.
    pub models_dir: String,
    /// Features per image.
    pub max_features: usize,
    /// ONNX Runtime intra-op threads per inference.
    pub intra_threads: usize,
}

impl Validate for FeaturesSection {
    fn validate(&self) -> Result<(), ConfigError> {
        if !["auto", "orb", "xfeat", "sift"].contains(&self.backend.as_str()) {
            return Err(invalid(
                "features.backend",
                &self.backend,
                "\"auto\", \"orb\", \"xfeat\" or \"sift\"",
            ));
        }
        if self.max_features == 0 || self.max_features > 100_000 {
            return Err(invalid(
                "features.max_features",
                self.max_features,
                "1..=100000",
            ));
        }
        if self.intra_threads == 0 || self.intra_threads > 64 {
            return Err(invalid(
                "features.intra_threads",
                self.intra_threads,
                "1..=64",
            ));
        }
        Ok(())
    }
}

/// The whole configuration: typed common sections plus the raw table for daemon sections.
#[derive(Debug, Clone)]
pub struct EvsboxConfig {
    /// `[runtime]`
    pub runtime: RuntimeSection,
    /// `[logging]`
    pub logging: LoggingSection,
    /// Where the overlay came from ("defaults" or a path).
    pub origin: String,
    merged: toml::Table,
}

impl EvsboxConfig {
    /// The embedded defaults alone.
    pub fn defaults() -> Result<Self, ConfigError> {
        Self::from_overlay("defaults", None)
    }

    /// Finds the file to use: `explicit` (from `--config`), else `$EVSBOX_CONFIG`, else
    /// `/etc/evsbox/evsbox.toml` when it exists, else the defaults alone.
    pub fn load(explicit: Option<&Path>) -> Result<Self, ConfigError> {
        let chosen = explicit
            .map(Path::to_path_buf)
            .or_else(|| std::env::var_os(CONFIG_ENV).map(PathBuf::from))
            .or_else(|| {
                let system = PathBuf::from(SYSTEM_CONFIG_PATH);
                system.exists().then_some(system)
            });
        match chosen {
            None => Self::defaults(),
            Some(path) => {
                let text = std::fs::read_to_string(&path).map_err(|source| ConfigError::Read {
                    path: path.clone(),
                    source,
                })?;
                Self::from_overlay(&path.display().to_string(), Some(&text))
            }
        }
    }

    /// Defaults overlaid by `overlay` (TOML text); `origin` names it in errors.
    pub fn from_overlay(origin: &str, overlay: Option<&str>) -> Result<Self, ConfigError> {
        let mut merged = parse_table("defaults", DEFAULT_CONFIG_TOML)?;
        if let Some(text) = overlay {
            let over = parse_table(origin, text)?;
            for (section, _) in over.iter() {
                if !merged.contains_key(section) {
                    return Err(ConfigError::Parse {
                        origin: origin.to_string(),
                        message: format!(
                            "unknown section [{section}]; known: {}",
                            merged.keys().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    });
                }
            }
            merge_tables(&mut merged, over);
        }
        if let Ok(domain) = std::env::var(DOMAIN_ENV) {
            if let Some(toml::Value::Table(runtime)) = merged.get_mut("runtime") {
                runtime.insert("domain".into(), toml::Value::String(domain));
            }
        }
        let runtime: RuntimeSection = section_of(&merged, origin, "runtime")?;
        let logging: LoggingSection = section_of(&merged, origin, "logging")?;
        runtime.validate()?;
        logging.validate()?;
        Ok(Self {
            runtime,
            logging,
            origin: origin.to_string(),
            merged,
        })
    }

    /// The whole merged configuration (defaults and overlay), e.g. to write a derived overlay.
    pub fn merged(&self) -> &toml::Table {
        &self.merged
    }

    /// One setting by its dotted key (`gateway.tokens_file`), for a tool that needs one value
    /// of a daemon's section without linking that daemon. A missing key is an error that
    /// names it.
    pub fn value<T: DeserializeOwned>(&self, key: &str) -> Result<T, ConfigError> {
        let mut value: Option<&toml::Value> = None;
        for (i, part) in key.split('.').enumerate() {
            value = match (i, value) {
                (0, _) => self.merged.get(part),
                (_, Some(toml::Value::Table(t))) => t.get(part),
                _ => None,
            };
        }
        let value = value.cloned().ok_or_else(|| ConfigError::Parse {
            origin: self.origin.clone(),
            message: format!("no key {key}"),
        })?;
        value
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Parse {
                origin: self.origin.clone(),
                message: format!("{key}: {}", e.message()),
            })
    }

    /// A daemon's own section, deserialized and validated.
    pub fn section<T: DeserializeOwned + Validate>(&self, name: &str) -> Result<T, ConfigError> {
        let value: T = section_of(&self.merged, &self.origin, name)?;
        value.validate()?;
        Ok(value)
    }
}

fn parse_table(origin: &str, text: &str) -> Result<toml::Table, ConfigError> {
    text.parse::<toml::Table>().map_err(|e| ConfigError::Parse {
        origin: origin.to_string(),
        message: e.to_string(),
    })
}

fn section_of<T: DeserializeOwned>(
    merged: &toml::Table,
    origin: &str,
    name: &str,
) -> Result<T, ConfigError> {
    let value = merged
        .get(name)
        .cloned()
        .unwrap_or(toml::Value::Table(toml::Table::new()));
    value
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            origin: origin.to_string(),
            message: format!("[{name}]: {}", e.message()),
        })
}

/// Deep merge: tables merge key by key, any other value replaces.
fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            (_, v) => {
                base.insert(key, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_parse_and_validate() {
        let config = EvsboxConfig::from_overlay("defaults", None).unwrap();
        assert_eq!(config.logging.output, LogOutput::Auto);
        assert_eq!(config.runtime.stop_timeout_s, 5);
    }

    #[test]
    fn overlay_changes_only_its_keys() {
        let config =
            EvsboxConfig::from_overlay("test", Some("[runtime]\nstop_timeout_s = 9\n")).unwrap();
        assert_eq!(config.runtime.stop_timeout_s, 9);
        assert_eq!(config.runtime.shm_headroom_mib, 64);
    }

    #[test]
    fn one_setting_is_read_by_its_dotted_key() {
        let config = EvsboxConfig::from_overlay(
            "test",
            Some("[gateway]\ntokens_file = \"/var/lib/evsbox/t.json\"\n"),
        )
        .unwrap();
        let path: std::path::PathBuf = config.value("gateway.tokens_file").unwrap();
        assert_eq!(path, std::path::Path::new("/var/lib/evsbox/t.json"));
        let missing = config.value::<String>("gateway.nothing").unwrap_err();
        assert!(
            missing.to_string().contains("no key gateway.nothing"),
            "{missing}"
        );
        let wrong = config.value::<u32>("gateway.tokens_file").unwrap_err();
        assert!(wrong.to_string().contains("gateway.tokens_file"), "{wrong}");
    }

    #[test]
    fn an_optional_setting_is_none_when_left_out_or_reset_with_an_empty_value() {
        #[derive(Deserialize)]
        struct Section {
            #[serde(default, deserialize_with = "optional")]
            map: Option<PathBuf>,
        }
        let read = |text: &str| toml::from_str::<Section>(text).unwrap().map;
        assert_eq!(read(""), None);
        assert_eq!(read("map = \"\""), None);
        assert_eq!(
            read("map = \"/m.evsmap\""),
            Some(PathBuf::from("/m.evsmap"))
        );
        assert!(toml::from_str::<Section>("map = 3").is_err());
    }

    #[test]
    fn unknown_key_names_the_key() {
        let err = EvsboxConfig::from_overlay("test", Some("[runtime]\nstop_timeout = 9\n"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("stop_timeout"), "{err}");
        assert!(err.contains("[runtime]"), "{err}");
    }

    #[test]
    fn unknown_section_is_refused() {
        let err = EvsboxConfig::from_overlay("test", Some("[camera]\nx = 1\n"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown section [camera]"), "{err}");
    }

    #[test]
    fn wrong_type_and_range_are_explained() {
        let err = EvsboxConfig::from_overlay("test", Some("[runtime]\nstop_timeout_s = \"x\"\n"))
            .unwrap_err();
        assert!(matches!(err, ConfigError::Parse { .. }), "{err}");
        let err = EvsboxConfig::from_overlay("test", Some("[runtime]\nstop_timeout_s = 0\n"))
            .unwrap_err();
        assert!(
            matches!(&err, ConfigError::Invalid { key, .. } if key == "runtime.stop_timeout_s"),
            "{err}"
        );
        let err =
            EvsboxConfig::from_overlay("test", Some("[runtime]\ndomain = \"a/b\"\n")).unwrap_err();
        assert!(
            matches!(&err, ConfigError::Invalid { key, .. } if key == "runtime.domain"),
            "{err}"
        );
        let err =
            EvsboxConfig::from_overlay("test", Some("[logging]\nlevel = \"[[\"\n")).unwrap_err();
        assert!(
            matches!(&err, ConfigError::Invalid { key, .. } if key == "logging.level"),
            "{err}"
        );
    }

    #[test]
    fn broken_toml_is_a_parse_error_with_origin() {
        let err = EvsboxConfig::from_overlay("/etc/x.toml", Some("[runtime\n")).unwrap_err();
        assert!(err.to_string().starts_with("config /etc/x.toml:"), "{err}");
    }

    #[test]
    fn missing_file_is_a_read_error() {
        let err = EvsboxConfig::load(Some(Path::new("/nonexistent/evsbox.toml"))).unwrap_err();
        assert!(matches!(err, ConfigError::Read { .. }), "{err}");
    }
}
