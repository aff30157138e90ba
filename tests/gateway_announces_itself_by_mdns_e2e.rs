//! Promise: the running gateway daemon announces the phone API on the LAN by mDNS/DNS-SD, so
//! that a phone app in another process finds it by browsing `_evsbox._tcp.local.`: the record
//! resolves to the gateway's port with the TXT keys the app needs, the API answers there, and
//! when the gateway stops it says goodbye (the record is removed at once, not at its TTL).

use std::time::{Duration, Instant};

use evsbox_e2e::{free_port, Domain, PATIENCE};
use mdns_sd::{ServiceDaemon, ServiceEvent};
use nix::sys::signal::Signal;

#[test]
fn a_browsing_phone_finds_the_gateway_and_sees_it_leave() {
    let mut domain = Domain::new("mdns");
    let port = free_port();
    let instance = format!("evsbox-e2e-{}", std::process::id());
    let tokens = domain.config_file("tokens.json", "");
    std::fs::remove_file(&tokens).unwrap();
    let config = domain.config_file(
        "gateway.toml",
        &format!(
            "[gateway]\nlisten = \"127.0.0.1:{port}\"\ntls_cert = \"\"\ntls_key = \"\"\nadmin_listen = \"\"\nmdns_instance = \"{instance}\"\ntokens_file = {:?}\n[bridge]\nvenue = \"terminal-b\"\nbox = \"gate-12\"\n",
            tokens.display().to_string()
        ),
    );
    let phone = ServiceDaemon::new().unwrap();
    let events = phone.browse("_evsbox._tcp.local.").unwrap();
    let gateway = domain.spawn_daemon("gateway", &["--config", config.to_str().unwrap()]);

    let fullname = format!("{instance}._evsbox._tcp.local.");
    let deadline = Instant::now() + PATIENCE;
    let resolved = loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match events.recv_timeout(left) {
            Ok(ServiceEvent::ServiceResolved(service)) if service.get_fullname() == fullname => {
                break service
            }
            Ok(_) => {}
            Err(e) => panic!("{fullname} not resolved in 20 s: {e}"),
        }
    };
    assert_eq!(resolved.get_port(), port);
    assert_eq!(resolved.get_property_val_str("path"), Some("/v1"));
    assert_eq!(resolved.get_property_val_str("api"), Some("1"));
    assert_eq!(resolved.get_property_val_str("auth"), Some("bearer"));
    // Which venue of several boxes, and which box of it (issue #25).
    assert_eq!(resolved.get_property_val_str("venue"), Some("terminal-b"));
    assert_eq!(resolved.get_property_val_str("box"), Some("gate-12"));
    assert!(
        !resolved.get_addresses().is_empty(),
        "no address in {resolved:?}"
    );

    // What the record points at is the phone API.
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(10)))
        .build()
        .into();
    let mut health = agent
        .get(format!(
            "http://127.0.0.1:{}{}/health",
            resolved.get_port(),
            resolved.get_property_val_str("path").unwrap()
        ))
        .call()
        .unwrap();
    assert_eq!(health.status().as_u16(), 200);
    let body = health.body_mut().read_to_string().unwrap();
    assert!(body.contains("\"status\""), "{body}");

    // A clean stop says goodbye.
    assert_eq!(
        domain.signal_and_wait(gateway, Signal::SIGTERM, Duration::from_secs(10)),
        Some(0)
    );
    let deadline = Instant::now() + PATIENCE;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match events.recv_timeout(left) {
            Ok(ServiceEvent::ServiceRemoved(_, name)) if name == fullname => break,
            Ok(_) => {}
            Err(e) => panic!("{fullname} still announced 10 s after the gateway stopped: {e}"),
        }
    }
    let _ = phone.shutdown();
}
