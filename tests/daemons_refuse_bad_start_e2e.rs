//! Promise: a daemon refuses to start, with a message that says what to fix, when its
//! configuration is invalid, when a peer of another schema version owns a service, or when
//! /dev/shm cannot hold its services.

use std::process::Stdio;

use evsbox_e2e::{text, Domain};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, schema_attributes_for_version};
use evsbox_schemas::capture_to_preprocess::{EventChunkHeader, PackedEvent};
use evsbox_schemas::services::EVENTS;
use iceoryx2::prelude::*;

fn run_capture(domain: &Domain, args: &[&str]) -> (Option<i32>, String) {
    let output = domain
        .command("evsbox-capture")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .output()
        .expect("run capture");
    (output.status.code(), text(&output))
}

#[test]
fn invalid_config_is_refused_with_the_key() {
    let domain = Domain::new("badconfig");
    let path = domain.config_file("bad.toml", "[preprocess]\nblur_kernel = 4\n");
    let output = domain
        .command("evsbox-preprocess")
        .arg("--config")
        .arg(&path)
        .output()
        .expect("run preprocess");
    assert_ne!(output.status.code(), Some(0));
    assert!(
        text(&output).contains("preprocess.blur_kernel"),
        "{}",
        text(&output)
    );

    let path = domain.config_file("typo.toml", "[capture]\nchunk = 4\n");
    let (code, out) = run_capture(&domain, &["--config", path.to_str().unwrap()]);
    assert_ne!(code, Some(0));
    assert!(out.contains("unknown field `chunk`"), "{out}");

    let path = domain.config_file("good.toml", "[capture]\nchunk_us = 2000\n");
    let (code, out) = run_capture(
        &domain,
        &["--config", path.to_str().unwrap(), "--check-config"],
    );
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("is valid"), "{out}");
}

#[test]
fn other_schema_version_is_refused() {
    let domain = Domain::new("schema");
    // Pose as a daemon of another release: create the event service with schema version 0.
    std::env::set_var("EVSBOX_DOMAIN", &domain.name);
    let config = EvsboxConfig::defaults().unwrap();
    let node = create_node(&config, "evsbox-test-old-release").unwrap();
    let _service = node
        .service_builder(&ServiceName::new(EVENTS.name).unwrap())
        .publish_subscribe::<[PackedEvent]>()
        .user_header::<EventChunkHeader>()
        .max_publishers(EVENTS.max_publishers)
        .max_subscribers(EVENTS.max_subscribers)
        .subscriber_max_buffer_size(EVENTS.subscriber_buffer)
        .subscriber_max_borrowed_samples(EVENTS.subscriber_borrowed)
        .history_size(EVENTS.history)
        .enable_safe_overflow(EVENTS.safe_overflow)
        .max_nodes(EVENTS.max_publishers + EVENTS.max_subscribers + 4)
        .create_with_attributes(&schema_attributes_for_version("0"))
        .unwrap();
    let (code, out) = run_capture(&domain, &[]);
    assert_ne!(code, Some(0));
    assert!(out.contains("another evsbox schema version"), "{out}");
}

#[test]
fn too_small_shm_is_refused_before_any_service() {
    let domain = Domain::new("shm");
    let path = domain.config_file("shm.toml", "[runtime]\nshm_headroom_mib = 1048576\n");
    let (code, out) = run_capture(&domain, &["--config", path.to_str().unwrap()]);
    assert_ne!(code, Some(0));
    assert!(out.contains("enlarge it"), "{out}");
}
