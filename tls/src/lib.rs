//! evsbox-tls: TLS for the phone API (issue #24). Phones refuse cleartext HTTP (iOS App
//! Transport Security, Android since API 28), and a bearer token sent in the clear on venue
//! Wi-Fi can be read by anyone on it.
//! - [`authority`]: a local CA and the per-box certificate it signs (`evsbox tls init`,
//!   `deploy/install.sh`);
//! - [`pem`]: reading certificate chains and keys, and SHA-256 fingerprints for pinning;
//! - [`server`]: the gateway's rustls configuration, which re-reads the files when they
//!   change (an operator's renewed certificate needs no restart);
//! - [`client`]: `evsbox query`'s verification: against a CA file, or a pinned fingerprint.
//!
//! Owns: certificates, keys and their verification. Never: HTTP (the gateway and the CLI
//! serve and send it).
#![warn(missing_docs)]

pub mod authority;
pub mod client;
pub mod pem;
pub mod server;

use std::path::PathBuf;

/// Why TLS could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS's reason.
        #[source]
        source: std::io::Error,
    },
    /// A PEM file holds no certificate or key of the expected kind.
    #[error("{path}: {what}")]
    Pem {
        /// The file.
        path: PathBuf,
        /// What is missing or malformed.
        what: String,
    },
    /// rustls refused the certificate or key (mismatched pair, unsupported key type).
    #[error("{path}: {source}")]
    Rustls {
        /// The certificate file.
        path: PathBuf,
        /// rustls's reason.
        #[source]
        source: rustls::Error,
    },
    /// Making a key or certificate failed.
    #[error("generating the certificate: {0}")]
    Generate(#[from] rcgen::Error),
    /// A fingerprint that is not 32 hex bytes.
    #[error("`{0}` is not a SHA-256 fingerprint (64 hex digits, colons allowed)")]
    Fingerprint(String),
}

/// The crypto provider: ring. rustls 0.23.48 deprecates it for lacking post-quantum key
/// exchange (X25519MLKEM768); its replacement, aws-lc-rs, builds a C library with cmake on
/// every fresh machine. X25519 with AES-GCM/ChaCha20 is what phones negotiate today; switch
/// when the box's toolchain carries aws-lc-rs.
#[allow(deprecated)]
pub fn provider() -> std::sync::Arc<rustls::crypto::CryptoProvider> {
    std::sync::Arc::new(rustls::crypto::ring::default_provider())
}
