//! Promise: a phone query works over TLS with the per-box certificate — trusted through the
//! box's local CA, or pinned by the fingerprint `evsbox tls show` prints — and a client that
//! trusts neither, or speaks plain HTTP to the TLS port, gets no answer. The real mapserver,
//! optimizer and gateway serve the shared office map; the real `evsbox query` is the phone.

use std::path::Path;
use std::process::Command;

use evsbox_dataset::layout::{read_poses, ColmapCamera};
use evsbox_e2e::{
    bin, camera_arg, evsbox_ok, free_port, issue_token, shared_office_with_map, text, Domain,
};

fn query(
    url: &str,
    token: &str,
    camera: &str,
    image: &Path,
    trust: &[&str],
) -> std::process::Output {
    Command::new(bin("evsbox"))
        .args([
            "query", "--url", url, "--token", token, "--camera", camera, "--image",
        ])
        .arg(image)
        .args(trust)
        .output()
        .unwrap()
}

#[test]
fn a_phone_query_works_over_tls_with_the_box_ca_or_a_pinned_fingerprint() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, map) = shared_office_with_map(4.0);
    let tls = dir.path().join("tls");
    let made = evsbox_ok(&[
        "tls",
        "init",
        "--dir",
        tls.to_str().unwrap(),
        "--name",
        "box.local",
        "--name",
        "localhost",
    ]);
    let shown = evsbox_ok(&["tls", "show", "--dir", tls.to_str().unwrap()]);
    assert_eq!(
        made.trim(),
        shown.trim(),
        "init and show print the same fingerprint"
    );
    let fingerprint = shown.trim().to_string();
    assert!(fingerprint.starts_with("SHA-256 "), "{fingerprint}");

    let tokens = dir.path().join("tokens.json");
    let token = issue_token(&tokens, "phone-tls");
    let shm = dir.path().join("shm");
    std::fs::create_dir_all(&shm).unwrap();
    let port = free_port();
    let mut domain = Domain::new("tls");
    let config = domain.config_file(
        "tls.toml",
        &format!(
            "[mapserver]\nstatic_map = {:?}\nshared_dir = {:?}\nstate_dir = \"\"\n[features]\nbackend = \"orb\"\n[optimizer]\nmethod = \"static\"\n[gateway]\nlisten = \"127.0.0.1:{port}\"\ntls_cert = {:?}\ntls_key = {:?}\nadmin_listen = \"\"\ntokens_file = {:?}\nmdns_instance = \"\"\n",
            map.display().to_string(),
            shm.display().to_string(),
            tls.join("box.pem").display().to_string(),
            tls.join("box.key").display().to_string(),
            tokens.display().to_string(),
        ),
    );
    domain.start_phone_api(&["mapserver", "optimizer", "gateway"], &config, port);
    let note = domain.status_of("gateway")["note"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    // The heartbeat names the certificate by the head of its fingerprint.
    assert!(
        note.contains("https://") && note.contains(&fingerprint[..31]),
        "{note}"
    );

    let phone = dataset.join("sessions/week1/phone");
    let colmap: ColmapCamera =
        serde_json::from_str(&std::fs::read_to_string(phone.join("camera.json")).unwrap()).unwrap();
    let camera = camera_arg(&colmap);
    let queries = read_poses(&phone.join("queries.csv")).unwrap();
    let image = phone.join(&queries[0].name);
    let answered = |output: &std::process::Output| -> serde_json::Value {
        serde_json::from_slice(&output.stdout).unwrap_or_default()
    };

    // Through the CA, by a name the certificate carries.
    let ca = tls.join("ca.pem");
    let by_ca = query(
        &format!("https://localhost:{port}"),
        &token,
        &camera,
        &image,
        &["--ca", ca.to_str().unwrap()],
    );
    let answer = answered(&by_ca);
    assert!(
        answer["pose"]["frame"] == "map" || answer["error"]["code"] == "not_localized",
        "over TLS with the CA: {answer} {}",
        text(&by_ca)
    );
    // Pinned, by an address and whatever the name.
    let pinned = query(
        &format!("https://127.0.0.1:{port}"),
        &token,
        &camera,
        &image,
        &["--pin", &fingerprint],
    );
    let answer = answered(&pinned);
    assert!(
        answer["pose"]["frame"] == "map" || answer["error"]["code"] == "not_localized",
        "over TLS pinned: {answer} {}",
        text(&pinned)
    );
    // A wrong pin, no trust at all, and plain HTTP to the TLS port: no answer, and why.
    let mut wrong = fingerprint.clone();
    let last = wrong.pop().unwrap();
    wrong.push(if last == '0' { '1' } else { '0' });
    let refused = query(
        &format!("https://127.0.0.1:{port}"),
        &token,
        &camera,
        &image,
        &["--pin", &wrong],
    );
    assert!(!refused.status.success());
    assert!(text(&refused).contains("TLS"), "{}", text(&refused));
    let untrusted = query(
        &format!("https://127.0.0.1:{port}"),
        &token,
        &camera,
        &image,
        &[],
    );
    assert!(!untrusted.status.success());
    assert!(
        text(&untrusted).contains("--ca") && text(&untrusted).contains("--pin"),
        "{}",
        text(&untrusted)
    );
    let plain = query(
        &format!("http://127.0.0.1:{port}"),
        &token,
        &camera,
        &image,
        &[],
    );
    assert!(
        !plain.status.success(),
        "plain HTTP to the TLS port: {}",
        text(&plain)
    );
    assert!(answered(&plain)["pose"].is_null());
}
