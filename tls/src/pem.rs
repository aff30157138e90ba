//! PEM files and fingerprints. A fingerprint is the SHA-256 of the certificate's DER,
//! written as OpenSSL writes it (`openssl x509 -fingerprint -sha256`): `SHA-256 AA:BB:…`.
//!
//! Owns: parsing PEM and writing fingerprints. Never: trusts anything.

use std::path::Path;

use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer};
use sha2::{Digest, Sha256};

use crate::TlsError;

/// The certificates of a PEM file, leaf first.
pub fn read_chain(path: &Path) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let bytes = std::fs::read(path).map_err(|source| TlsError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let chain: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(&bytes)
        .collect::<Result<_, _>>()
        .map_err(|e| TlsError::Pem {
            path: path.to_path_buf(),
            what: format!("not a PEM certificate file: {e}"),
        })?;
    if chain.is_empty() {
        return Err(TlsError::Pem {
            path: path.to_path_buf(),
            what: "no CERTIFICATE in it".into(),
        });
    }
    Ok(chain)
}

/// The private key of a PEM file (PKCS#8, PKCS#1 or SEC1).
pub fn read_key(path: &Path) -> Result<PrivateKeyDer<'static>, TlsError> {
    let bytes = std::fs::read(path).map_err(|source| TlsError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    PrivateKeyDer::from_pem_slice(&bytes).map_err(|e| TlsError::Pem {
        path: path.to_path_buf(),
        what: format!("no private key in it: {e}"),
    })
}

/// The SHA-256 of `der`.
pub fn digest(der: &[u8]) -> [u8; 32] {
    Sha256::digest(der).into()
}

/// `SHA-256 AA:BB:…` of a certificate.
pub fn fingerprint(der: &[u8]) -> String {
    format!("SHA-256 {}", colon_hex(&digest(der)))
}

/// `AA:BB:…`.
pub fn colon_hex(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02X}"))
        .collect::<Vec<_>>()
        .join(":")
}

/// Reads a fingerprint as an operator copies it: with or without the `SHA-256 ` prefix and
/// the colons, in either case.
pub fn parse_fingerprint(text: &str) -> Result<[u8; 32], TlsError> {
    let hex: String = text
        .trim()
        .trim_start_matches("SHA-256")
        .trim_start_matches("sha256")
        .trim_start_matches([' ', '='])
        .chars()
        .filter(|c| *c != ':')
        .collect();
    let mut out = [0u8; 32];
    hex::decode_to_slice(&hex, &mut out).map_err(|_| TlsError::Fingerprint(text.to_string()))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fingerprint_reads_back_in_the_forms_operators_paste() {
        let written = fingerprint(b"certificate");
        assert!(written.starts_with("SHA-256 "), "{written}");
        assert_eq!(written.len(), "SHA-256 ".len() + 32 * 3 - 1);
        let d = digest(b"certificate");
        assert_eq!(parse_fingerprint(&written).unwrap(), d);
        let bare = written
            .trim_start_matches("SHA-256 ")
            .replace(':', "")
            .to_lowercase();
        assert_eq!(parse_fingerprint(&bare).unwrap(), d);
        assert!(parse_fingerprint("AA:BB").is_err());
        assert!(parse_fingerprint(&"zz".repeat(32)).is_err());
    }
}
