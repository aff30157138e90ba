//! Gateway (a *bridge*): the phones' HTTP API on the LAN (design.md §5), forwarding to the
//! optimizer. This release validates its section and holds a client of the localization
//! service; the HTTP server comes with issue #9.
//!
//! Owns: the `[gateway]` section. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

use std::net::SocketAddr;

use evsbox_runtime::config::{invalid, ConfigError, Validate};
use serde::Deserialize;

/// `[gateway]` section.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GatewayConfig {
    /// Listen address, `IP:PORT`.
    pub listen: String,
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
        self.listen_addr().map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listen_address_is_checked() {
        assert!(GatewayConfig {
            listen: "0.0.0.0:8870".into()
        }
        .validate()
        .is_ok());
        let err = GatewayConfig {
            listen: "localhost".into(),
        }
        .validate()
        .unwrap_err();
        assert!(err.to_string().contains("gateway.listen"));
    }
}
