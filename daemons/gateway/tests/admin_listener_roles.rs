//! Promise: the admin listener on a LAN address opens only to admin tokens — a bearer header
//! (Prometheus' `authorization`) or the cookie that `POST /login` sets for a browser — while a
//! device token, a wrong token or none gets the login form (the page) or a JSON 401 (the data);
//! and the phone API refuses an admin token. On loopback the listener is open.

use std::sync::Arc;
use std::time::Duration;

use evsbox_gateway::api::{router, AppState, Limits};
use evsbox_gateway::operator::{admin_router, AdminAccess, OperatorView, RecentQueries};
use evsbox_gateway::serve::{serve, ServeSettings};
use evsbox_gateway::tokens::{Role, TokenStore};
use serde_json::Value;

fn start(app: axum::Router) -> (tokio::runtime::Runtime, String) {
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .unwrap();
    let address = listener.local_addr().unwrap();
    let settings = ServeSettings {
        header_read_timeout: Duration::from_secs(2),
        max_connections: 16,
    };
    runtime.spawn(serve(listener, app, settings, Arc::default(), None));
    (runtime, format!("http://{address}"))
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .max_redirects(0)
        .build()
        .into()
}

#[test]
fn a_lan_admin_listener_opens_to_admin_tokens_only() {
    let dir = tempfile::tempdir().unwrap();
    let tokens_file = dir.path().join("tokens.json");
    let mut store = TokenStore::open(&tokens_file).unwrap();
    let (admin, _) = store.issue_with_role("operator", Role::Admin).unwrap();
    let (device, _) = store.issue("phone").unwrap();
    let view = OperatorView::new(Arc::new(RecentQueries::default()));
    // The access a LAN address gets (the address itself is loopback here: the test machine's
    // LAN is not the test's to use).
    let access = AdminAccess::Token {
        tokens_file: tokens_file.clone(),
        tls: true,
    };
    let (_runtime, base) = start(admin_router(Arc::clone(&view), access));
    let agent = agent();
    let get = |path: &str, auth: Option<&str>, cookie: Option<&str>| {
        let mut r = agent.get(format!("{base}{path}"));
        if let Some(t) = auth {
            r = r.header("Authorization", &format!("Bearer {t}"));
        }
        if let Some(c) = cookie {
            r = r.header("Cookie", c);
        }
        let mut response = r.call().unwrap();
        let status = response.status().as_u16();
        (status, response.body_mut().read_to_string().unwrap())
    };
    // Without a token: the page is the login form, the data a JSON 401.
    let (status, page) = get("/", None, None);
    assert_eq!(status, 401);
    assert!(page.contains("action=\"/login\""), "{page}");
    for path in ["/api/state", "/metrics", "/api/frame/event.png"] {
        for token in [None, Some(device.as_str()), Some("evsbox_00_11")] {
            let (status, body) = get(path, token, None);
            assert_eq!(status, 401, "{path} {token:?}");
            let error: Value = serde_json::from_str(&body).unwrap();
            assert_eq!(error["error"]["code"], "unauthorized", "{body}");
        }
    }
    // An admin token as a bearer (Prometheus).
    let (status, metrics) = get("/metrics", Some(&admin), None);
    assert_eq!(status, 200, "{metrics}");
    let (status, state) = get("/api/state", Some(&admin), None);
    assert_eq!(status, 200);
    let state: Value = serde_json::from_str(&state).unwrap();
    assert_eq!(state["queries_total"], 0);
    // A browser signs in: a wrong token gets the form again, the admin token a cookie.
    let login = |token: &str| {
        agent
            .post(format!("{base}/login"))
            .header("Content-Type", "application/x-www-form-urlencoded")
            .send(format!("token={token}"))
            .unwrap()
    };
    assert_eq!(login(&device).status().as_u16(), 401);
    let signed_in = login(&admin);
    assert_eq!(signed_in.status().as_u16(), 303);
    let cookie = signed_in
        .headers()
        .get("set-cookie")
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    assert!(
        cookie.contains("HttpOnly")
            && cookie.contains("Secure")
            && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    let pair = cookie.split(';').next().unwrap();
    let (status, page) = get("/", None, Some(pair));
    assert_eq!(status, 200);
    assert!(page.contains("id=\"daemons\""), "the page itself: {page}");
    // Revoked, the cookie no longer opens it.
    let id = admin.split('_').nth(1).unwrap();
    TokenStore::open(&tokens_file).unwrap().revoke(id).unwrap();
    // The token file is re-read when its modification time changes.
    std::thread::sleep(Duration::from_millis(20));
    let (status, _) = get("/api/state", None, Some(pair));
    assert_eq!(status, 401);

    // Loopback: open.
    let (_open_runtime, open) = start(admin_router(view, AdminAccess::Open));
    let mut r = agent.get(format!("{open}/api/state")).call().unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let state: Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
    assert!(state["daemons"].is_array());

    // The phone API refuses an admin token.
    let (jobs, _jobs_out) = tokio::sync::mpsc::channel(1);
    let mut store = TokenStore::open(&tokens_file).unwrap();
    let (admin, _) = store.issue_with_role("operator-2", Role::Admin).unwrap();
    let state = AppState::new(tokens_file, Limits::default(), jobs);
    let (_api_runtime, api) = start(router(state));
    let mut r = agent
        .post(format!("{api}/v1/localize"))
        .header("Authorization", &format!("Bearer {admin}"))
        .header("Content-Type", "multipart/form-data; boundary=x")
        .send("--x--\r\n")
        .unwrap();
    assert_eq!(r.status().as_u16(), 401);
    let error: Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
    assert_eq!(error["error"]["code"], "unauthorized");
}
