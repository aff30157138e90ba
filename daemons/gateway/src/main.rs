//! gateway daemon: wires config, the HTTP server (tokio, on its own threads) and the bridge
//! to the optimizer (a thread with its own iceoryx2 node: queries from the bounded queue go
//! out one at a time, each answer or its absence comes back to the waiting HTTP request), and
//! the admin listener's monitor (a thread with its own node: heartbeats, frame pairs, tracks
//! and map snapshots for the operator's page and `/metrics`).

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use evsbox_gateway::api::{router, AppState, Job};
use evsbox_gateway::discovery;
use evsbox_gateway::operator::{
    admin_router, encode_frame, CalibrationStatus, FrameTracks, LiveLayers, OperatorView,
    StaticTopDown, TOP_DOWN_DYNAMIC_POINTS,
};
use evsbox_gateway::serve::{serve, ServeCounters};
use evsbox_gateway::{GatewayConfig, Transport};
use evsbox_runtime::config::EvsboxConfig;
use evsbox_runtime::ipc::{create_node, FixedInbox};
use evsbox_runtime::prelude::*;
use evsbox_runtime::rpc;
use evsbox_schemas::prelude::*;
use evsbox_tls::server::ReloadingCertificate;

/// How often the page's slower data is refreshed: an encoded frame pair and the mapserver's
/// dynamic points each second, the calibration files every five.
const FRAME_EVERY: Duration = Duration::from_secs(1);
const CALIBRATION_EVERY: Duration = Duration::from_secs(5);
/// The page's data is gathered while a browser asked for it this recently.
const WATCHED_WITHIN: Duration = Duration::from_secs(10);

/// Feeds the operator's page and `/metrics` until the process ends: the latest heartbeat of
/// each daemon, a frame pair a second (encoded), every tracks message, the mapserver's live
/// layers and its static map from above, the calibration directory.
fn monitor(config: EvsboxConfig, view: Arc<OperatorView>) -> anyhow::Result<()> {
    use evsbox_runtime::ipc::Inbox;
    use evsbox_schemas::optimizer_to_mapserver::{layers, MapSnapshotRequest};
    use evsbox_schemas::preprocess_to_tracker::FramePairHeader;
    let node = create_node(&config, "gateway-monitor")?;
    let heartbeats = FixedInbox::<Heartbeat>::open(&node, &HEARTBEATS, 1)?;
    let tracks = FixedInbox::<Tracks>::open(&node, &TRACKS, 1)?;
    let pairs: Inbox<u8, FramePairHeader> = Inbox::open(&node, &FRAME_PAIRS)?;
    let snapshots = rpc::open_map_snapshot(&node)?;
    let map_client = snapshots
        .client_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("map snapshot client: {e:?}"))?;
    let map_notifier = rpc::open_wakeup(&node, &MAP_SNAPSHOT)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("map snapshot notifier: {e:?}"))?;
    let calibration_dir: Option<std::path::PathBuf> = config
        .value::<String>("depth.calibration_dir")
        .ok()
        .filter(|d| !d.is_empty())
        .map(Into::into);
    let (mut last_frame, mut last_calibration) = (None::<Instant>, None::<Instant>);
    let mut pending = None;
    let mut unreadable_map = None;
    loop {
        heartbeats.drain(|beat| {
            if let Ok(mut latest) = view.heartbeats.lock() {
                keep_latest(&mut latest, beat);
            }
        })?;
        tracks.drain(|t| view.push_tracks(FrameTracks::from(t)))?;
        // Heartbeats and tracks always (cheap, and /metrics needs them); frames, snapshots
        // and calibration only while a browser watches.
        let watched = view.watched(WATCHED_WITHIN);
        let due = watched && last_frame.is_none_or(|t| t.elapsed() >= FRAME_EVERY);
        let mut newest = None;
        pairs.drain(
            |header, payload| {
                if due {
                    newest = Some(encode_frame(header, payload));
                }
            },
            |e| tracing::debug!(error = %e, "operator page: frame pair refused"),
        )?;
        match newest {
            Some(Ok(images)) => {
                view.set_frame(images);
                last_frame = Some(Instant::now());
            }
            Some(Err(e)) => {
                tracing::debug!(error = %e, "operator page: frame pair not shown");
                last_frame = Some(Instant::now());
            }
            None => {}
        }
        // The mapserver's layers at the latest frame's time, one request at a time.
        if pending.is_none() && due {
            let mut ask = MapSnapshotRequest::zeroed();
            ask.t_us = view.latest_t_us().unwrap_or(0);
            ask.layers = layers::DYNAMIC | layers::SCENE_UPDATE;
            ask.max_points = TOP_DOWN_DYNAMIC_POINTS;
            if let Ok(p) = map_client.send_copy(ask) {
                let _ = map_notifier.notify();
                pending = Some((p, Instant::now()));
            }
            if last_frame.is_none() {
                // No frames (capture stopped): ask again in a second, not every 100 ms.
                last_frame = Some(Instant::now());
            }
        }
        if let Some((p, asked)) = &pending {
            match p.receive() {
                Ok(Some(response)) => {
                    let descriptor = *response.user_header();
                    view.set_live(LiveLayers::from_snapshot(&descriptor, response.payload()));
                    let path = descriptor.static_map_path.as_str().to_string();
                    let key = (descriptor.static_map_version, path.clone());
                    // Once per map version; a file that cannot be mapped is said once.
                    if !path.is_empty()
                        && view.static_version().as_ref() != Some(&key)
                        && unreadable_map.as_ref() != Some(&key)
                    {
                        match StaticTopDown::open(
                            std::path::Path::new(&path),
                            descriptor.static_map_version,
                        ) {
                            Ok(top) => view.set_static_map(top),
                            Err(e) => {
                                tracing::warn!(error = %e, "operator page: static map not drawn");
                                unreadable_map = Some(key);
                            }
                        }
                    }
                    pending = None;
                }
                _ if asked.elapsed() > Duration::from_secs(5) => pending = None,
                _ => {}
            }
        }
        if watched && last_calibration.is_none_or(|t| t.elapsed() >= CALIBRATION_EVERY) {
            view.set_calibration(CalibrationStatus::read(calibration_dir.as_deref()));
            last_calibration = Some(Instant::now());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Forwards jobs to the optimizer until the queue closes.
fn bridge(
    config: EvsboxConfig,
    mut jobs: tokio::sync::mpsc::Receiver<Job>,
    timeout: Duration,
) -> anyhow::Result<()> {
    let node = create_node(&config, "gateway-bridge")?;
    let service = rpc::open_localize(&node)?;
    let client = rpc::localize_client(&service)?;
    let notifier = rpc::open_wakeup(&node, &LOCALIZE)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("localize notifier: {e:?}"))?;
    while let Some(job) = jobs.blocking_recv() {
        let answer = (|| {
            let request = client.loan_slice_uninit(job.pixels.len()).ok()?;
            let mut request = request.write_from_slice(&job.pixels);
            *request.user_header_mut() = job.header;
            let pending = request.send().ok()?;
            let _ = notifier.notify();
            let deadline = Instant::now() + timeout;
            while Instant::now() < deadline {
                if let Ok(Some(response)) = pending.receive() {
                    return Some(*response.payload());
                }
                std::thread::sleep(Duration::from_micros(300));
            }
            None
        })();
        let _ = job.reply.send(answer);
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let mut daemon = match Daemon::start("gateway", DaemonArgs::from_env(), &[]) {
        Err(StartError::ConfigChecked) => return Ok(()),
        other => other?,
    };
    let config: GatewayConfig = daemon.config.section("gateway")?;
    let address = config.listen_addr()?;
    let limits = config.limits();
    let (jobs_in, jobs_out) = tokio::sync::mpsc::channel(config.queue);
    let state = AppState::new(config.tokens_file.clone().into(), limits, jobs_in);
    let bridge_config = daemon.config.clone();
    std::thread::Builder::new()
        .name("optimizer-bridge".into())
        .spawn(move || {
            if let Err(e) = bridge(bridge_config, jobs_out, limits.optimizer_timeout) {
                tracing::error!(error = %e, "optimizer bridge stopped");
            }
        })
        .context("starting the optimizer bridge")?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the HTTP runtime")?;
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind(address))
        .with_context(|| {
            format!(
                "cannot listen on {address} (gateway.listen): in use, or not this host's address"
            )
        })?;
    // The port the OS gave (listen = "…:0" in tests), for the note and the announcement.
    let address = listener.local_addr().unwrap_or(address);
    let app = router(state.clone());
    let serve_counters = Arc::new(ServeCounters::default());
    // TLS, or plain HTTP where the config allows it (validated: loopback, or allow_plaintext).
    let (tls, fingerprint) = match config.transport() {
        Transport::Tls { cert, key } => {
            let certificate = Arc::new(
                ReloadingCertificate::open(&cert, &key)
                    .context("gateway.tls_cert / tls_key (`evsbox tls init` makes them)")?,
            );
            let fingerprint = certificate.fingerprint();
            tracing::info!(cert = %cert.display(), %fingerprint, "phone API over TLS");
            let server = evsbox_tls::server::server_config(certificate)?;
            (
                Some(tokio_rustls::TlsAcceptor::from(Arc::new(server))),
                Some(fingerprint),
            )
        }
        Transport::Plain { exposed } => {
            if exposed {
                tracing::warn!(listen = %address, "phone API in plain HTTP on the LAN (gateway.allow_plaintext): device tokens cross the network in the clear, and iOS and Android apps refuse it by default");
            }
            (None, None)
        }
    };
    let scheme = if tls.is_some() { "https" } else { "http" };
    // The admin listener: the box's metrics from every daemon's heartbeat.
    if let Some(admin) = config.admin_addr()? {
        let view = OperatorView::new(Arc::clone(&state.recent));
        let (monitor_config, fed) = (daemon.config.clone(), Arc::clone(&view));
        std::thread::Builder::new()
            .name("operator-monitor".into())
            .spawn(move || {
                if let Err(e) = monitor(monitor_config, fed) {
                    tracing::error!(
                        error = format!("{e:#}"),
                        "operator page and metrics: monitor stopped"
                    );
                }
            })
            .context("starting the operator monitor")?;
        let listener = runtime
            .block_on(tokio::net::TcpListener::bind(admin))
            .with_context(|| format!("cannot listen on {admin} (gateway.admin_listen)"))?;
        let admin = listener.local_addr().unwrap_or(admin);
        let access = config.admin_access(admin);
        // On the LAN the page takes admin tokens, so it is served over the phone API's TLS.
        let admin_tls = match access {
            evsbox_gateway::operator::AdminAccess::Open => None,
            _ => tls.clone(),
        };
        let admin_scheme = if admin_tls.is_some() { "https" } else { "http" };
        tracing::info!(
            page = %format!("{admin_scheme}://{admin}/"),
            metrics = %format!("{admin_scheme}://{admin}/metrics"),
            admin_tokens = !matches!(access, evsbox_gateway::operator::AdminAccess::Open),
            "admin listener: the operator's page and Prometheus metrics"
        );
        runtime.spawn(serve(
            listener,
            admin_router(view, access),
            config.serve_settings(),
            Arc::new(ServeCounters::default()),
            admin_tls,
        ));
    }
    runtime.spawn(serve(
        listener,
        app,
        config.serve_settings(),
        Arc::clone(&serve_counters),
        tls,
    ));
    // Discovery is a convenience: without multicast the API still serves on its address.
    let venue: discovery::VenueRecord = daemon.config.section("bridge")?;
    let announcement = match &config.mdns_instance {
        None => None,
        Some(instance) => {
            match discovery::service_info(
                instance,
                &discovery::host_name(),
                address.port(),
                fingerprint.as_deref(),
                &venue,
            )
            .and_then(discovery::announce)
            {
                Ok(responder) => {
                    tracing::info!(
                        instance = %instance,
                        service = discovery::SERVICE_TYPE,
                        port = address.port(),
                        "announced on the LAN by mDNS"
                    );
                    Some(responder)
                }
                Err(e) => {
                    let e = anyhow::Error::new(e);
                    tracing::warn!(error = format!("{e:#}"), "no mDNS announcement (is multicast allowed on this network?); phones need the address");
                    None
                }
            }
        }
    };
    daemon.health.set_state(DaemonState::Running);
    daemon.health.note(&format!(
        "phone API on {scheme}://{address} ({}; tokens in {}){}",
        match (&fingerprint, config.transport()) {
            // The heartbeat's note is short: the head of it, the whole in the log and in
            // `evsbox tls show`.
            (Some(fp), _) => format!("TLS, certificate {}…", &fp[..fp.len().min(31)]),
            (None, Transport::Plain { exposed: true }) => {
                "PLAIN HTTP ON THE LAN: tokens travel in the clear (allow_plaintext)".to_string()
            }
            (None, _) => "plain HTTP, loopback only".to_string(),
        },
        config.tokens_file,
        if announcement.is_some() {
            format!(
                "; announced as {}.{}",
                config.mdns_instance.as_deref().unwrap_or_default(),
                discovery::SERVICE_TYPE
            )
        } else {
            String::new()
        }
    ));
    let stop = daemon.run(&[], |health, event| {
        if let LoopEvent::Tick = event {
            let c = &state.counters;
            health.set_counter("localized", c.localized.load(Ordering::Relaxed));
            health.set_counter("client_errors", c.client_errors.load(Ordering::Relaxed));
            health.set_counter("unavailable", c.unavailable.load(Ordering::Relaxed));
            let s = &serve_counters;
            health.set_counter(
                "refused_connections",
                s.refused_connections.load(Ordering::Relaxed),
            );
            health.set_counter("accept_errors", s.accept_errors.load(Ordering::Relaxed));
            health.set_counter("tls_failures", s.tls_failures.load(Ordering::Relaxed));
        }
    })?;
    if let Some(responder) = announcement {
        // Says goodbye on the LAN, so phones drop the box at once rather than at the TTL.
        let _ = responder.shutdown();
    }
    runtime.shutdown_timeout(Duration::from_secs(1));
    tracing::info!(?stop, "gateway stopped");
    Ok(())
}
