//! The box's own certificates: a local CA (made once, kept), and a box certificate it signs
//! for the names and addresses phones use to reach the box. A phone app trusts the CA (or
//! pins the box certificate's fingerprint) once, at enrolment.
//!
//! Files, in one directory (`/var/lib/evsbox/tls` on a box): `ca.pem`, `ca.key`,
//! `box.pem` (the box certificate, then the CA), `box.key`. Keys are written mode 0600 and
//! every file atomically. Re-running [`init`] keeps the CA and issues a new box certificate,
//! so phones that trust the CA keep working.
//!
//! Owns: making and writing the certificates. Never: serves them.

use std::net::IpAddr;
use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose, SanType,
};

use crate::TlsError;

/// The CA certificate.
pub const CA_CERT: &str = "ca.pem";
/// The CA key.
pub const CA_KEY: &str = "ca.key";
/// The box certificate chain (box, then CA).
pub const BOX_CERT: &str = "box.pem";
/// The box key.
pub const BOX_KEY: &str = "box.key";
/// Days a box certificate is valid (Apple's limit for TLS server certificates is 398).
pub const BOX_DAYS: i64 = 397;
/// Days the CA is valid.
pub const CA_DAYS: i64 = 3650;

/// What [`init`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Issued {
    /// The CA certificate a phone trusts.
    pub ca: PathBuf,
    /// The box certificate chain (`[gateway] tls_cert`).
    pub cert: PathBuf,
    /// Its key (`[gateway] tls_key`).
    pub key: PathBuf,
    /// The box certificate's fingerprint, `SHA-256 AA:BB:…`.
    pub fingerprint: String,
    /// Whether the CA was made now (false: an existing one signed).
    pub new_ca: bool,
}

/// The CA's name; the same every time, so that a kept CA key re-creates the issuer the box
/// certificate names.
fn ca_params() -> Result<CertificateParams, TlsError> {
    let mut params = CertificateParams::new(Vec::<String>::new())?;
    let mut name = DistinguishedName::new();
    name.push(DnType::OrganizationName, "evsbox");
    name.push(DnType::CommonName, "evsbox local CA");
    params.distinguished_name = name;
    params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let now = rcgen::date_time_ymd(2026, 1, 1);
    params.not_before = now;
    params.not_after = now + time_days(CA_DAYS);
    Ok(params)
}

fn time_days(days: i64) -> std::time::Duration {
    std::time::Duration::from_secs(days as u64 * 86_400)
}

fn write(path: &Path, text: &str, secret: bool) -> Result<(), TlsError> {
    let io = |source| TlsError::Io {
        path: path.to_path_buf(),
        source,
    };
    evsbox_dataset::durable::write_atomic(path, text.as_bytes()).map_err(io)?;
    if secret {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).map_err(io)?;
    }
    Ok(())
}

/// Makes (or keeps) the CA in `dir` and issues a box certificate for `names` (DNS names) and
/// `addresses`. `now` is the start of validity (the caller's clock).
pub fn init(
    dir: &Path,
    names: &[String],
    addresses: &[IpAddr],
    now: std::time::SystemTime,
) -> Result<Issued, TlsError> {
    std::fs::create_dir_all(dir).map_err(|source| TlsError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let (ca_cert_path, ca_key_path) = (dir.join(CA_CERT), dir.join(CA_KEY));
    let kept = ca_cert_path.exists() && ca_key_path.exists();
    let ca_key = if kept {
        let pem = std::fs::read_to_string(&ca_key_path).map_err(|source| TlsError::Io {
            path: ca_key_path.clone(),
            source,
        })?;
        KeyPair::from_pem(&pem)?
    } else {
        let key = KeyPair::generate()?;
        let cert = ca_params()?.self_signed(&key)?;
        write(&ca_key_path, &key.serialize_pem(), true)?;
        write(&ca_cert_path, &cert.pem(), false)?;
        key
    };
    let ca_pem = std::fs::read_to_string(&ca_cert_path).map_err(|source| TlsError::Io {
        path: ca_cert_path.clone(),
        source,
    })?;
    let issuer = Issuer::new(ca_params()?, ca_key);

    let mut params = CertificateParams::new(Vec::<String>::new())?;
    let mut name = DistinguishedName::new();
    name.push(DnType::OrganizationName, "evsbox");
    name.push(
        DnType::CommonName,
        names.first().map_or("evsbox", String::as_str),
    );
    params.distinguished_name = name;
    for n in names {
        params
            .subject_alt_names
            .push(SanType::DnsName(n.as_str().try_into()?));
    }
    for a in addresses {
        params.subject_alt_names.push(SanType::IpAddress(*a));
    }
    params.is_ca = IsCa::ExplicitNoCa;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
    // A day of slack for phones whose clocks run behind.
    let start = now - time_days(1);
    params.not_before = start.into();
    params.not_after = (start + time_days(BOX_DAYS)).into();
    let key = KeyPair::generate()?;
    let cert = params.signed_by(&key, &issuer)?;
    let (cert_path, key_path) = (dir.join(BOX_CERT), dir.join(BOX_KEY));
    write(&key_path, &key.serialize_pem(), true)?;
    write(&cert_path, &format!("{}{ca_pem}", cert.pem()), false)?;
    Ok(Issued {
        ca: ca_cert_path,
        cert: cert_path,
        key: key_path,
        fingerprint: crate::pem::fingerprint(cert.der()),
        new_ca: !kept,
    })
}

/// The names a box answers to by default: its host name, `<host>.local` (mDNS), and
/// `localhost`; with 127.0.0.1 and ::1.
pub fn default_names(host: &str) -> (Vec<String>, Vec<IpAddr>) {
    let host = host.trim().trim_end_matches('.').trim_end_matches(".local");
    let mut names = Vec::new();
    if !host.is_empty() && host != "localhost" {
        names.push(host.to_string());
        names.push(format!("{host}.local"));
    }
    names.push("localhost".into());
    let addresses = vec![
        IpAddr::from([127, 0, 0, 1]),
        IpAddr::from(std::net::Ipv6Addr::LOCALHOST),
    ];
    (names, addresses)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_makes_a_ca_once_and_a_box_certificate_each_time() {
        let dir = tempfile::tempdir().unwrap();
        let (names, addresses) = default_names("nuc-7");
        assert_eq!(names, ["nuc-7", "nuc-7.local", "localhost"]);
        let now = std::time::SystemTime::now();
        let first = init(dir.path(), &names, &addresses, now).unwrap();
        assert!(first.new_ca);
        let ca = std::fs::read(&first.ca).unwrap();
        let chain = crate::pem::read_chain(&first.cert).unwrap();
        assert_eq!(chain.len(), 2, "box certificate, then the CA");
        assert_eq!(first.fingerprint, crate::pem::fingerprint(&chain[0]));
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&first.key).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "the key is the box's alone");
        let second = init(dir.path(), &names, &addresses, now).unwrap();
        assert!(!second.new_ca);
        assert_eq!(std::fs::read(&second.ca).unwrap(), ca, "the CA is kept");
        assert_ne!(
            second.fingerprint, first.fingerprint,
            "a new box certificate"
        );
    }
}
