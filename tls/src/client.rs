//! How a client (`evsbox query`, the tests) trusts the box:
//! - [`Trust::Authority`]: the local CA's certificate (`ca.pem`), with the usual checks of
//!   name and validity — what a phone app does after enrolment;
//! - [`Trust::Pinned`]: exactly one box certificate, by its SHA-256 fingerprint
//!   (`evsbox tls show`), whatever its name or issuer — what an app that pins does. The
//!   handshake's signature is still verified against that certificate's key, so only the
//!   holder of its private key passes.
//!
//! Owns: the client's rustls configuration. Never: sends requests.

use std::path::Path;
use std::sync::Arc;

use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::crypto::{verify_tls12_signature, verify_tls13_signature, CryptoProvider};
use rustls::{DigitallySignedStruct, SignatureScheme};
use rustls_pki_types::{CertificateDer, ServerName, UnixTime};

use crate::TlsError;

/// What the client trusts.
#[derive(Debug, Clone)]
pub enum Trust {
    /// Certificates signed by the CA of this PEM file.
    Authority(std::path::PathBuf),
    /// The one certificate with this SHA-256.
    Pinned([u8; 32]),
}

/// The client configuration for `trust`, ALPN `http/1.1`.
pub fn client_config(trust: &Trust) -> Result<rustls::ClientConfig, TlsError> {
    let provider = crate::provider();
    let builder = rustls::ClientConfig::builder_with_provider(Arc::clone(&provider))
        .with_safe_default_protocol_versions()
        .map_err(|source| TlsError::Rustls {
            path: "(protocol versions)".into(),
            source,
        })?;
    let mut config = match trust {
        Trust::Authority(ca) => {
            let mut roots = rustls::RootCertStore::empty();
            for cert in crate::pem::read_chain(ca)? {
                roots.add(cert).map_err(|source| TlsError::Rustls {
                    path: ca.clone(),
                    source,
                })?;
            }
            builder.with_root_certificates(roots).with_no_client_auth()
        }
        Trust::Pinned(digest) => builder
            .dangerous()
            .with_custom_certificate_verifier(Arc::new(Pinned {
                digest: *digest,
                provider,
            }))
            .with_no_client_auth(),
    };
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(config)
}

/// Reads `--ca FILE` or `--pin FP` as the CLI takes them.
pub fn trust_of(ca: Option<&Path>, pin: Option<&str>) -> Result<Option<Trust>, TlsError> {
    Ok(match (pin, ca) {
        (Some(fp), _) => Some(Trust::Pinned(crate::pem::parse_fingerprint(fp)?)),
        (None, Some(ca)) => Some(Trust::Authority(ca.to_path_buf())),
        (None, None) => None,
    })
}

#[derive(Debug)]
struct Pinned {
    digest: [u8; 32],
    provider: Arc<CryptoProvider>,
}

impl ServerCertVerifier for Pinned {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp_response: &[u8],
        _now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        if crate::pem::digest(end_entity) == self.digest {
            Ok(ServerCertVerified::assertion())
        } else {
            Err(rustls::Error::General(format!(
                "the box presented {}, not the pinned certificate",
                crate::pem::fingerprint(end_entity)
            )))
        }
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        verify_tls12_signature(
            message,
            cert,
            dss,
            &self.provider.signature_verification_algorithms,
        )
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        verify_tls13_signature(
            message,
            cert,
            dss,
            &self.provider.signature_verification_algorithms,
        )
    }

    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.provider
            .signature_verification_algorithms
            .supported_schemes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One in-memory handshake between the box's server config and `client`.
    fn handshake(
        server: rustls::ServerConfig,
        client: rustls::ClientConfig,
        name: &str,
    ) -> Result<(), rustls::Error> {
        let mut server = rustls::ServerConnection::new(Arc::new(server))?;
        let mut client = rustls::ClientConnection::new(
            Arc::new(client),
            ServerName::try_from(name.to_string()).unwrap(),
        )?;
        let mut buffer = Vec::new();
        for _ in 0..10 {
            buffer.clear();
            while client.wants_write() {
                client.write_tls(&mut buffer).unwrap();
            }
            server.read_tls(&mut &buffer[..]).unwrap();
            server.process_new_packets()?;
            buffer.clear();
            while server.wants_write() {
                server.write_tls(&mut buffer).unwrap();
            }
            client.read_tls(&mut &buffer[..]).unwrap();
            client.process_new_packets()?;
            if !client.is_handshaking() && !server.is_handshaking() {
                return Ok(());
            }
        }
        Err(rustls::Error::General("handshake did not finish".into()))
    }

    #[test]
    fn the_box_is_trusted_through_its_ca_or_its_pinned_fingerprint_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let (names, addresses) = crate::authority::default_names("nuc-7");
        let issued =
            crate::authority::init(dir.path(), &names, &addresses, std::time::SystemTime::now())
                .unwrap();
        let served =
            Arc::new(crate::server::ReloadingCertificate::open(&issued.cert, &issued.key).unwrap());
        let server = || crate::server::server_config(Arc::clone(&served)).unwrap();
        let by_ca = client_config(&Trust::Authority(issued.ca.clone())).unwrap();
        handshake(server(), by_ca.clone(), "nuc-7.local").unwrap();
        assert!(
            handshake(server(), by_ca, "other-box.local").is_err(),
            "a name the certificate does not carry"
        );
        let pin = crate::pem::parse_fingerprint(&issued.fingerprint).unwrap();
        let pinned = client_config(&Trust::Pinned(pin)).unwrap();
        handshake(server(), pinned, "any-name").unwrap();
        let mut wrong = pin;
        wrong[0] ^= 1;
        let e =
            handshake(server(), client_config(&Trust::Pinned(wrong)).unwrap(), "x").unwrap_err();
        assert!(e.to_string().contains("not the pinned certificate"), "{e}");
        // Another box's CA does not vouch for this one.
        let elsewhere = tempfile::tempdir().unwrap();
        let other = crate::authority::init(
            elsewhere.path(),
            &names,
            &addresses,
            std::time::SystemTime::now(),
        )
        .unwrap();
        let by_other_ca = client_config(&Trust::Authority(other.ca)).unwrap();
        assert!(handshake(server(), by_other_ca, "nuc-7.local").is_err());
    }
}
