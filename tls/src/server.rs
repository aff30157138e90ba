//! The gateway's TLS: a rustls server configuration whose certificate is re-read when its
//! files change. An operator who renews the certificate (their own, or `evsbox tls init`)
//! needs no restart: the next handshake after the change uses it, checked at most once a
//! second. A renewal that does not load (a half-copied file, a key of another certificate)
//! is logged and the previous certificate kept.
//!
//! Owns: the server side of TLS. Never: accepts connections (the gateway's serve loop does).

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use rustls::server::{ClientHello, ResolvesServerCert};
use rustls::sign::CertifiedKey;

use crate::TlsError;

/// How often the files' modification times are looked at.
const RECHECK: Duration = Duration::from_secs(1);

/// Loads a certificate chain and its key, checked to be a pair.
pub fn load(cert: &Path, key: &Path) -> Result<CertifiedKey, TlsError> {
    let chain = crate::pem::read_chain(cert)?;
    let key_der = crate::pem::read_key(key)?;
    CertifiedKey::from_der(chain, key_der, &crate::provider()).map_err(|source| TlsError::Rustls {
        path: cert.to_path_buf(),
        source,
    })
}

fn modified(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

struct Current {
    key: Arc<CertifiedKey>,
    stamps: (Option<SystemTime>, Option<SystemTime>),
    checked: Instant,
}

/// The certificate of `cert` and `key`, re-read when either file changes.
pub struct ReloadingCertificate {
    cert: PathBuf,
    key: PathBuf,
    recheck: Duration,
    current: Mutex<Current>,
}

impl std::fmt::Debug for ReloadingCertificate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReloadingCertificate")
            .field("cert", &self.cert)
            .field("key", &self.key)
            .finish()
    }
}

impl ReloadingCertificate {
    /// Loads the files once; an error here is the daemon's start-up error.
    pub fn open(cert: &Path, key: &Path) -> Result<Self, TlsError> {
        let stamps = (modified(cert), modified(key));
        let loaded = load(cert, key)?;
        Ok(Self {
            cert: cert.to_path_buf(),
            key: key.to_path_buf(),
            recheck: RECHECK,
            current: Mutex::new(Current {
                key: Arc::new(loaded),
                stamps,
                checked: Instant::now(),
            }),
        })
    }

    /// Looks at the files every `recheck` instead of every second.
    pub fn recheck_every(mut self, recheck: Duration) -> Self {
        self.recheck = recheck;
        self
    }

    /// The certificate now in use, re-read first if its files changed.
    pub fn current(&self) -> Arc<CertifiedKey> {
        // Nothing below panics while holding the lock; a poisoned one still holds a whole key.
        let mut current = self
            .current
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if current.checked.elapsed() >= self.recheck {
            current.checked = Instant::now();
            let stamps = (modified(&self.cert), modified(&self.key));
            if stamps != current.stamps {
                match load(&self.cert, &self.key) {
                    Ok(loaded) => {
                        tracing::info!(cert = %self.cert.display(), fingerprint = %self.fingerprint_of(&loaded), "TLS certificate re-read");
                        current.key = Arc::new(loaded);
                        current.stamps = stamps;
                    }
                    // Half-written, or a key that does not match yet: try again next second.
                    Err(e) => {
                        tracing::warn!(error = %e, "TLS certificate changed but does not load; keeping the previous one")
                    }
                }
            }
        }
        Arc::clone(&current.key)
    }

    /// The fingerprint of the certificate now in use.
    pub fn fingerprint(&self) -> String {
        self.fingerprint_of(&self.current())
    }

    fn fingerprint_of(&self, key: &CertifiedKey) -> String {
        key.cert
            .first()
            .map(|c| crate::pem::fingerprint(c))
            .unwrap_or_default()
    }
}

impl ResolvesServerCert for ReloadingCertificate {
    fn resolve(&self, _hello: ClientHello<'_>) -> Option<Arc<CertifiedKey>> {
        Some(self.current())
    }
}

/// The server configuration: TLS 1.2 and 1.3, ALPN `h2` then `http/1.1`.
pub fn server_config(
    certificate: Arc<ReloadingCertificate>,
) -> Result<rustls::ServerConfig, TlsError> {
    let mut config = rustls::ServerConfig::builder_with_provider(crate::provider())
        .with_safe_default_protocol_versions()
        .map_err(|source| TlsError::Rustls {
            path: certificate.cert.clone(),
            source,
        })?
        .with_no_client_auth()
        .with_cert_resolver(certificate);
    config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(config)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_renewed_certificate_is_used_without_a_restart_and_a_bad_one_is_not() {
        let dir = tempfile::tempdir().unwrap();
        let (names, addresses) = crate::authority::default_names("box");
        let now = SystemTime::now();
        let first = crate::authority::init(dir.path(), &names, &addresses, now).unwrap();
        let served = ReloadingCertificate::open(&first.cert, &first.key)
            .unwrap()
            .recheck_every(Duration::ZERO);
        assert_eq!(served.fingerprint(), first.fingerprint);
        // Renewed: the files rewritten (a new modification time).
        let second = crate::authority::init(dir.path(), &names, &addresses, now).unwrap();
        assert_eq!(served.fingerprint(), second.fingerprint);
        // A key that is not the certificate's: the renewal is refused, the old one kept.
        std::fs::copy(dir.path().join(crate::authority::CA_KEY), &second.key).unwrap();
        assert_eq!(served.fingerprint(), second.fingerprint);
        assert!(load(&second.cert, &second.key).is_err());
    }
}
