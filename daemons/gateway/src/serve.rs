//! Serving the phone API: one task per TCP connection, over TLS (rustls, ALPN h2 and
//! http/1.1) or plain, HTTP/1.1 and HTTP/2 (hyper-util's automatic builder), WebSocket
//! upgrades, and the limits a LAN service needs against clients that hold resources without
//! sending requests:
//! - a request's header must arrive within `header_read_timeout` (slowloris: a socket
//!   trickling a byte a second is closed instead of kept), and so must a TLS handshake;
//! - at most `max_connections` connections are served at once; one over it is closed at
//!   accept (and counted), so that descriptors stay within the unit's `LimitNOFILE`.
//!
//! Owns: the accept loop and the per-connection limits. Never: routes or answers (`api.rs`).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;

/// How connections are held.
#[derive(Debug, Clone, Copy)]
pub struct ServeSettings {
    /// Longest wait for a request's whole header on an HTTP/1.1 connection.
    pub header_read_timeout: Duration,
    /// Connections served at once.
    pub max_connections: usize,
}

impl Default for ServeSettings {
    fn default() -> Self {
        Self {
            header_read_timeout: Duration::from_secs(10),
            max_connections: 512,
        }
    }
}

/// What the accept loop refused.
#[derive(Debug, Default)]
pub struct ServeCounters {
    /// Connections closed at accept because `max_connections` were open.
    pub refused_connections: AtomicU64,
    /// Accepts that failed (out of descriptors, a reset before accept).
    pub accept_errors: AtomicU64,
    /// TLS handshakes that failed or did not finish in time (plain HTTP sent to the TLS
    /// port, a client that does not trust the certificate).
    pub tls_failures: AtomicU64,
}

/// Serves one connection's requests until it closes.
async fn serve_connection<I>(io: I, app: axum::Router, settings: ServeSettings)
where
    I: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let service = TowerToHyperService::new(app);
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(settings.header_read_timeout);
    builder.http2().timer(TokioTimer::new());
    // A client that goes away mid-request is its own business: nothing to report.
    let _ = builder
        .serve_connection_with_upgrades(TokioIo::new(io), service)
        .await;
}

/// Serves `app` on `listener` until the runtime stops, over TLS when `tls` is given.
pub async fn serve(
    listener: TcpListener,
    app: axum::Router,
    settings: ServeSettings,
    counters: Arc<ServeCounters>,
    tls: Option<tokio_rustls::TlsAcceptor>,
) {
    let open = Arc::new(Semaphore::new(settings.max_connections));
    loop {
        let stream = match listener.accept().await {
            Ok((stream, _peer)) => stream,
            Err(e) => {
                // Out of descriptors (EMFILE) repeats at once: pause instead of spinning.
                counters.accept_errors.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(error = %e, "accept failed");
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let Ok(permit) = Arc::clone(&open).try_acquire_owned() else {
            counters.refused_connections.fetch_add(1, Ordering::Relaxed);
            drop(stream);
            continue;
        };
        let (app, tls, counters) = (app.clone(), tls.clone(), Arc::clone(&counters));
        tokio::spawn(async move {
            let _permit = permit;
            let Some(acceptor) = tls else {
                serve_connection(stream, app, settings).await;
                return;
            };
            let handshake =
                tokio::time::timeout(settings.header_read_timeout, acceptor.accept(stream)).await;
            match handshake {
                Ok(Ok(stream)) => serve_connection(stream, app, settings).await,
                Ok(Err(e)) => {
                    counters.tls_failures.fetch_add(1, Ordering::Relaxed);
                    tracing::debug!(error = %e, "TLS handshake failed");
                }
                Err(_) => {
                    counters.tls_failures.fetch_add(1, Ordering::Relaxed);
                }
            }
        });
    }
}
