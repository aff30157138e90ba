//! Discovery on the LAN by mDNS/DNS-SD (RFC 6762/6763): the gateway announces itself as
//! `<instance>._evsbox._tcp.local.` with its port and a TXT record (`path=/v1`, `api=1`, the
//! OpenAPI version, `tls=1` with the certificate's `fp=SHA-256 AA:…` when the API is
//! served over TLS, and `venue=` and `box=`, which venue of several boxes it is part of), so that a phone app finds the box, and what to pin, without typing an
//! address.
//!
//! Owns: the service record. Never: the HTTP server. A network without multicast only loses
//! discovery — the caller logs it and keeps serving.

use std::collections::HashMap;

use mdns_sd::{ServiceDaemon, ServiceInfo};

/// Why the box could not announce itself; the mDNS library's error is kept as the source.
#[derive(Debug, thiserror::Error)]
pub enum DiscoveryError {
    /// The instance or host name makes no valid record.
    #[error("mDNS service record")]
    Record(#[source] mdns_sd::Error),
    /// The responder could not start (no multicast socket).
    #[error("mDNS responder")]
    Responder(#[source] mdns_sd::Error),
    /// The responder refused the record.
    #[error("mDNS registration")]
    Registration(#[source] mdns_sd::Error),
}

/// DNS-SD service type of the phone API.
pub const SERVICE_TYPE: &str = "_evsbox._tcp.local.";

/// The venue a box belongs to and its name in it (`[bridge] venue` and `box`, issue #25): in
/// the TXT record, so that a phone app tells the boxes of one venue from another's.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct VenueRecord {
    /// The venue's name.
    pub venue: String,
    /// This box's name in it ("" = the host name).
    #[serde(rename = "box")]
    pub box_name: String,
}

impl evsbox_runtime::config::Validate for VenueRecord {
    fn validate(&self) -> Result<(), evsbox_runtime::config::ConfigError> {
        // The bridge checks these keys; here they are only announced.
        Ok(())
    }
}

/// The service record for an instance named `instance` on host `host` listening on `port`,
/// over TLS with the certificate of `fingerprint` (`SHA-256 AA:…`) when given, in `venue`.
pub fn service_info(
    instance: &str,
    host: &str,
    port: u16,
    fingerprint: Option<&str>,
    venue: &VenueRecord,
) -> Result<ServiceInfo, DiscoveryError> {
    let mut properties: HashMap<String, String> = [
        ("path", "/v1"),
        ("api", "1"),
        ("openapi", "3.1.0"),
        ("auth", "bearer"),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect();
    properties.insert(
        "tls".into(),
        if fingerprint.is_some() { "1" } else { "0" }.into(),
    );
    if let Some(fp) = fingerprint {
        properties.insert("fp".into(), fp.to_string());
    }
    properties.insert("venue".into(), venue.venue.clone());
    let box_name = if venue.box_name.is_empty() {
        host
    } else {
        &venue.box_name
    };
    properties.insert("box".into(), box_name.to_string());
    let host_name = format!(
        "{}.local.",
        host.trim_end_matches('.').trim_end_matches(".local")
    );
    ServiceInfo::new(SERVICE_TYPE, instance, &host_name, (), port, properties)
        .map(ServiceInfo::enable_addr_auto)
        .map_err(DiscoveryError::Record)
}

/// Announces the record; the returned daemon keeps announcing until dropped or shut down.
pub fn announce(info: ServiceInfo) -> Result<ServiceDaemon, DiscoveryError> {
    let daemon = ServiceDaemon::new().map_err(DiscoveryError::Responder)?;
    daemon
        .register(info)
        .map_err(DiscoveryError::Registration)?;
    Ok(daemon)
}

/// This host's name (`/etc/hostname`, else "evsbox").
pub use evsbox_runtime::daemon::host_name;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_record_names_the_api_and_its_port() {
        let venue = VenueRecord {
            venue: "terminal-b".into(),
            box_name: "".into(),
        };
        let info = service_info("lobby box", "nuc-7", 8870, Some("SHA-256 AB:CD"), &venue).unwrap();
        // Several boxes of one venue: each says which venue and which box it is.
        assert_eq!(info.get_property_val_str("venue"), Some("terminal-b"));
        assert_eq!(info.get_property_val_str("box"), Some("nuc-7"));
        assert_eq!(info.get_type(), SERVICE_TYPE);
        assert_eq!(info.get_fullname(), "lobby box._evsbox._tcp.local.");
        assert_eq!(info.get_hostname(), "nuc-7.local.");
        assert_eq!(info.get_port(), 8870);
        assert_eq!(info.get_property_val_str("path"), Some("/v1"));
        assert_eq!(info.get_property_val_str("auth"), Some("bearer"));
        assert_eq!(info.get_property_val_str("tls"), Some("1"));
        assert_eq!(info.get_property_val_str("fp"), Some("SHA-256 AB:CD"));
        assert!(info.is_addr_auto());
        assert_eq!(
            service_info("x", "nuc-7.local.", 1, None, &venue)
                .unwrap()
                .get_hostname(),
            "nuc-7.local."
        );
    }
}
