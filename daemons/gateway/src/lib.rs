//! Gateway (a *bridge*): the phones' HTTP API on the LAN (design.md §5, `api.rs`; its JSON
//! shapes and the token file are `evsbox-api`'s), discovery by mDNS/DNS-SD (`discovery.rs`), forwarding each query to
//! the optimizer through a bounded queue.
//!
//! Owns: the `[gateway]` section. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod api;
pub mod discovery;
pub mod metrics;
pub mod operator;
pub mod serve;
pub use evsbox_api::tokens;

use std::net::SocketAddr;
use std::path::PathBuf;

use evsbox_runtime::config::{invalid, ConfigError, Validate};
use serde::Deserialize;

/// `[gateway]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GatewayConfig {
    /// Listen address, `IP:PORT`.
    pub listen: String,
    /// Device token file (`evsbox token issue` writes it).
    pub tokens_file: String,
    /// Largest request body, MiB.
    pub max_body_mib: usize,
    /// Sustained queries per second per device.
    pub rate_per_s: f64,
    /// Burst above the rate.
    pub burst: u32,
    /// Queries waiting for the optimizer before new ones get 503.
    pub queue: usize,
    /// Longest wait for the optimizer, ms.
    pub optimizer_timeout_ms: u64,
    /// Longest wait for a request's header, ms (slowloris).
    pub header_read_timeout_ms: u64,
    /// Connections served at once; more are closed at accept.
    pub max_connections: usize,
    /// The certificate chain (PEM) the phone API serves, with `tls_key`; re-read when it
    /// changes. Absent: plain HTTP, allowed on loopback or with `allow_plaintext`.
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub tls_cert: Option<PathBuf>,
    /// The certificate's private key (PEM).
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub tls_key: Option<PathBuf>,
    /// Serve plain HTTP on a LAN address (a warning in the log and the heartbeat).
    pub allow_plaintext: bool,
    /// The admin listener (the operator's page, `GET /metrics` for Prometheus); absent = off.
    /// On loopback it is open; on a LAN address it needs TLS (or `allow_plaintext`) and takes
    /// an admin token.
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub admin_listen: Option<String>,
    /// DNS-SD instance name announced on the LAN (absent = no announcement).
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub mdns_instance: Option<String>,
}

/// How the phone API is served.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transport {
    /// TLS with this certificate chain and key.
    Tls {
        /// Certificate chain, PEM.
        cert: PathBuf,
        /// Key, PEM.
        key: PathBuf,
    },
    /// Plain HTTP: on loopback, or on the LAN because the operator allowed it.
    Plain {
        /// On a LAN address (tokens cross the network in the clear).
        exposed: bool,
    },
}

impl GatewayConfig {
    /// TLS or plain, as configured (validated: a LAN address without TLS needs
    /// `allow_plaintext`).
    pub fn transport(&self) -> Transport {
        match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Transport::Tls {
                cert: cert.clone(),
                key: key.clone(),
            },
            _ => Transport::Plain {
                exposed: !self.listen_addr().is_ok_and(|a| a.ip().is_loopback()),
            },
        }
    }

    /// The admin listener's address, validated: off loopback only with TLS or
    /// `allow_plaintext` (it then takes admin tokens, which must not cross the LAN in the clear).
    pub fn admin_addr(&self) -> Result<Option<SocketAddr>, ConfigError> {
        let Some(text) = &self.admin_listen else {
            return Ok(None);
        };
        let address: SocketAddr = text
            .parse()
            .map_err(|_| invalid("gateway.admin_listen", text, "IP:PORT, e.g. 127.0.0.1:8871"))?;
        let tls = matches!(self.transport(), Transport::Tls { .. });
        if !address.ip().is_loopback() && !tls && !self.allow_plaintext {
            return Err(invalid(
                "gateway.admin_listen",
                text,
                "a loopback address, or TLS (tls_cert and tls_key) for a LAN address: it takes \
                 admin tokens (reach a loopback page with `ssh -L 8871:127.0.0.1:8871 box`)",
            ));
        }
        Ok(Some(address))
    }

    /// Who may use the admin listener at `address`: anyone on loopback, admin tokens on the
    /// LAN (served over TLS when the phone API is).
    pub fn admin_access(&self, address: SocketAddr) -> operator::AdminAccess {
        if address.ip().is_loopback() {
            operator::AdminAccess::Open
        } else {
            operator::AdminAccess::Token {
                tokens_file: PathBuf::from(&self.tokens_file),
                tls: matches!(self.transport(), Transport::Tls { .. }),
            }
        }
    }

    /// How connections are held.
    pub fn serve_settings(&self) -> serve::ServeSettings {
        serve::ServeSettings {
            header_read_timeout: std::time::Duration::from_millis(self.header_read_timeout_ms),
            max_connections: self.max_connections,
        }
    }

    /// The API's limits.
    pub fn limits(&self) -> api::Limits {
        api::Limits {
            max_body_bytes: self.max_body_mib << 20,
            rate_per_s: self.rate_per_s,
            burst: self.burst as f64,
            optimizer_timeout: std::time::Duration::from_millis(self.optimizer_timeout_ms),
            ..Default::default()
        }
    }
}

impl GatewayConfig {
    /// The parsed listen address (validated).
    pub fn listen_addr(&self) -> Result<SocketAddr, ConfigError> {
        self.listen.parse().map_err(|_| {
            invalid(
                "gateway.listen",
                &self.listen,
                "must be IP:PORT, e.g. 0.0.0.0:8870",
            )
        })
    }
}

impl Validate for GatewayConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        self.listen_addr()?;
        if !(1..=256).contains(&self.max_body_mib) {
            return Err(invalid(
                "gateway.max_body_mib",
                self.max_body_mib,
                "1..=256",
            ));
        }
        if !(self.rate_per_s > 0.0 && self.rate_per_s <= 1000.0) || self.burst == 0 {
            return Err(invalid(
                "gateway.rate_per_s",
                self.rate_per_s,
                "within (0, 1000], burst ≥ 1",
            ));
        }
        if !(1..=1024).contains(&self.queue) || !(1..=120_000).contains(&self.optimizer_timeout_ms)
        {
            return Err(invalid(
                "gateway.queue",
                self.queue,
                "1..=1024, optimizer_timeout_ms 1..=120000",
            ));
        }
        self.admin_addr()?;
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            return Err(invalid(
                "gateway.tls_key",
                format!("{:?}", self.tls_key),
                "tls_cert and tls_key go together",
            ));
        }
        if self.transport() == (Transport::Plain { exposed: true }) && !self.allow_plaintext {
            return Err(invalid(
                "gateway.tls_cert",
                "(none)",
                &format!(
                    "the phone API would listen on {} without TLS, and phones refuse cleartext \
                     HTTP: set tls_cert and tls_key (`evsbox tls init` makes them), listen on \
                     loopback, or set allow_plaintext = true",
                    self.listen
                ),
            ));
        }
        if !(100..=120_000).contains(&self.header_read_timeout_ms) {
            return Err(invalid(
                "gateway.header_read_timeout_ms",
                self.header_read_timeout_ms,
                "100..=120000",
            ));
        }
        // The unit's LimitNOFILE is 4096; the rest is for the daemon's own files.
        if !(1..=3072).contains(&self.max_connections) {
            return Err(invalid(
                "gateway.max_connections",
                self.max_connections,
                "1..=3072 (the unit allows 4096 descriptors)",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(listen: &str) -> GatewayConfig {
        GatewayConfig {
            listen: listen.into(),
            tokens_file: "/tmp/tokens.json".into(),
            max_body_mib: 16,
            rate_per_s: 4.0,
            burst: 8,
            queue: 8,
            optimizer_timeout_ms: 5000,
            header_read_timeout_ms: 10_000,
            max_connections: 512,
            tls_cert: None,
            tls_key: None,
            allow_plaintext: false,
            admin_listen: Some("127.0.0.1:8871".into()),
            mdns_instance: None,
        }
    }

    #[test]
    fn a_lan_address_needs_tls_or_an_explicit_plaintext_setting() {
        assert_eq!(
            config("127.0.0.1:8870").transport(),
            Transport::Plain { exposed: false }
        );
        let lan = config("0.0.0.0:8870");
        let e = lan.validate().unwrap_err().to_string();
        assert!(
            e.contains("allow_plaintext") && e.contains("evsbox tls init"),
            "{e}"
        );
        let mut allowed = lan.clone();
        allowed.allow_plaintext = true;
        assert!(allowed.validate().is_ok());
        assert_eq!(allowed.transport(), Transport::Plain { exposed: true });
        let mut tls = lan.clone();
        tls.tls_cert = Some("/t/box.pem".into());
        assert!(tls.validate().is_err(), "a certificate without its key");
        tls.tls_key = Some("/t/box.key".into());
        assert!(tls.validate().is_ok());
        assert!(matches!(tls.transport(), Transport::Tls { .. }));
    }

    #[test]
    fn listen_address_and_limits_are_checked() {
        assert!(config("127.0.0.1:8870").validate().is_ok());
        let err = config("localhost").validate().unwrap_err();
        assert!(err.to_string().contains("gateway.listen"));
        let mut lan_admin = config("127.0.0.1:8870");
        lan_admin.admin_listen = Some("0.0.0.0:8871".into());
        let e = lan_admin.validate().unwrap_err().to_string();
        assert!(
            e.contains("gateway.admin_listen") && e.contains("TLS"),
            "{e}"
        );
        // With TLS the admin listener may be on the LAN, and then takes admin tokens.
        lan_admin.tls_cert = Some("/t/box.pem".into());
        lan_admin.tls_key = Some("/t/box.key".into());
        assert!(lan_admin.validate().is_ok());
        let lan: SocketAddr = "192.168.1.5:8871".parse().unwrap();
        assert!(matches!(
            lan_admin.admin_access(lan),
            operator::AdminAccess::Token { tls: true, .. }
        ));
        let local: SocketAddr = "127.0.0.1:8871".parse().unwrap();
        assert!(matches!(
            lan_admin.admin_access(local),
            operator::AdminAccess::Open
        ));
        let mut c = config("0.0.0.0:8870");
        c.queue = 0;
        assert!(c.validate().is_err());
    }
}
