//! Gateway (a *bridge*): the phones' HTTP API on the LAN (design.md §5, `api.rs`; its JSON
//! shapes and the token file are `evsbox-api`'s), discovery by mDNS/DNS-SD (`discovery.rs`), forwarding each query to
//! the optimizer through a bounded queue.
//!
//! Owns: the `[gateway]` section. Never: IPC (that is `main.rs`).
#![warn(missing_docs)]

pub mod api;
pub mod discovery;
pub use evsbox_api::tokens;

use std::net::SocketAddr;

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
    /// DNS-SD instance name announced on the LAN (absent = no announcement).
    #[serde(default, deserialize_with = "evsbox_runtime::config::optional")]
    pub mdns_instance: Option<String>,
}

impl GatewayConfig {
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
            mdns_instance: None,
        }
    }

    #[test]
    fn listen_address_and_limits_are_checked() {
        assert!(config("0.0.0.0:8870").validate().is_ok());
        let err = config("localhost").validate().unwrap_err();
        assert!(err.to_string().contains("gateway.listen"));
        let mut c = config("0.0.0.0:8870");
        c.queue = 0;
        assert!(c.validate().is_err());
    }
}
