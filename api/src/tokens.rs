//! Per-device bearer tokens: issued by the operator (`evsbox token issue NAME`), stored only as
//! SHA-256 hashes in one versioned JSON file written atomically, revocable, listed without
//! their secrets. A token is `evsbox_<id>_<secret>`; the id names the device in logs and rate
//! limits, the secret is 32 random bytes from the OS. A token has a role: a *device* token
//! queries the phone API, an *admin* token (`evsbox token issue NAME --admin`) opens the
//! operator's page and `/metrics` when the admin listener is on the LAN; neither does the
//! other's work.
//!
//! Owns: the token file. Never: HTTP.

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Token file format version.
pub const TOKENS_VERSION: u32 = 1;

/// What a token may do.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// A phone: the phone API only.
    #[default]
    Device,
    /// An operator: the admin listener (page, `/metrics`) only.
    Admin,
}

impl Role {
    /// Its name in the file and in `evsbox token list`.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Device => "device",
            Role::Admin => "admin",
        }
    }
}

/// One device's token, as stored.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StoredToken {
    /// Public id (in the token and the logs).
    pub id: String,
    /// Device name given at issue.
    pub name: String,
    /// SHA-256 of the whole token, hex.
    pub sha256: String,
    /// Seconds since the Unix epoch.
    pub issued_unix_s: u64,
    /// Revoked tokens stay listed.
    pub revoked: bool,
    /// Its role (files of version 1 without it hold device tokens).
    #[serde(default)]
    pub role: Role,
    /// Its device's localized queries may refresh the lifelong map (off unless an operator
    /// turns it on: `evsbox token contribute ID`).
    #[serde(default)]
    pub contributes: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct TokenFile {
    version: u32,
    tokens: Vec<StoredToken>,
}

/// Why the token file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    /// Reading or writing the file failed.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// The OS's reason.
        #[source]
        source: std::io::Error,
    },
    /// Not a token file.
    #[error("{path}: not a token file: {source}")]
    Format {
        /// File.
        path: PathBuf,
        /// The parser's reason.
        #[source]
        source: serde_json::Error,
    },
    /// A file written by a newer evsbox.
    #[error("{path}: version {version} is newer than {TOKENS_VERSION}; update evsbox")]
    Newer {
        /// File.
        path: PathBuf,
        /// Its version.
        version: u32,
    },
    /// The OS gave no random bytes for a secret.
    #[error("no random bytes from /dev/urandom: {0}")]
    Random(#[source] std::io::Error),
    /// No such token id.
    #[error("no token with id {0} (see `evsbox token list`)")]
    Unknown(String),
    /// A device name that is empty or too long.
    #[error("device name must be 1–64 printable characters")]
    BadName,
}

/// The token file.
#[derive(Debug)]
pub struct TokenStore {
    path: PathBuf,
    tokens: Vec<StoredToken>,
}

fn hash(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

fn random_bytes(n: usize) -> Result<Vec<u8>, std::io::Error> {
    let mut bytes = vec![0u8; n];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut bytes)?;
    Ok(bytes)
}

impl TokenStore {
    /// Opens the file at `path` (a missing file is an empty store).
    pub fn open(path: &Path) -> Result<Self, TokenError> {
        let tokens = match std::fs::read_to_string(path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(source) => {
                return Err(TokenError::Io {
                    path: path.to_path_buf(),
                    source,
                })
            }
            Ok(text) => {
                let file: TokenFile =
                    serde_json::from_str(&text).map_err(|source| TokenError::Format {
                        path: path.to_path_buf(),
                        source,
                    })?;
                if file.version > TOKENS_VERSION {
                    return Err(TokenError::Newer {
                        path: path.to_path_buf(),
                        version: file.version,
                    });
                }
                file.tokens
            }
        };
        Ok(Self {
            path: path.to_path_buf(),
            tokens,
        })
    }

    fn save(&self) -> Result<(), TokenError> {
        let io = |source: std::io::Error| TokenError::Io {
            path: self.path.clone(),
            source,
        };
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let text = serde_json::to_string_pretty(&TokenFile {
            version: TOKENS_VERSION,
            tokens: self.tokens.clone(),
        })
        .map_err(|e| io(std::io::Error::other(e)))?;
        evsbox_dataset::durable::write_atomic(&self.path, text.as_bytes()).map_err(io)
    }

    /// Issues a device token for `name`; returns it (shown once) and its record.
    pub fn issue(&mut self, name: &str) -> Result<(String, StoredToken), TokenError> {
        self.issue_with_role(name, Role::Device)
    }

    /// Issues a token of `role` for `name`; returns it (shown once) and its record.
    pub fn issue_with_role(
        &mut self,
        name: &str,
        role: Role,
    ) -> Result<(String, StoredToken), TokenError> {
        if name.is_empty() || name.len() > 64 || name.chars().any(|c| c.is_control()) {
            return Err(TokenError::BadName);
        }
        let id = hex::encode(random_bytes(6).map_err(TokenError::Random)?);
        let secret = hex::encode(random_bytes(32).map_err(TokenError::Random)?);
        let token = format!("evsbox_{id}_{secret}");
        let record = StoredToken {
            id,
            name: name.to_string(),
            sha256: hash(&token),
            issued_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            revoked: false,
            role,
            contributes: false,
        };
        self.tokens.push(record.clone());
        self.save()?;
        Ok((token, record))
    }

    /// Whether the live device token `id` may contribute to the lifelong map.
    pub fn contributes(&self, id: &str) -> bool {
        self.tokens
            .iter()
            .any(|t| t.id == id && !t.revoked && t.role == Role::Device && t.contributes)
    }

    /// Lets the device token `id` contribute to the lifelong map, or stops it.
    pub fn set_contributes(&mut self, id: &str, on: bool) -> Result<(), TokenError> {
        let token = self
            .tokens
            .iter_mut()
            .find(|t| t.id == id && t.role == Role::Device)
            .ok_or_else(|| TokenError::Unknown(id.to_string()))?;
        token.contributes = on;
        self.save()
    }

    /// Revokes the token `id`.
    pub fn revoke(&mut self, id: &str) -> Result<(), TokenError> {
        let token = self
            .tokens
            .iter_mut()
            .find(|t| t.id == id)
            .ok_or_else(|| TokenError::Unknown(id.to_string()))?;
        token.revoked = true;
        self.save()
    }

    /// Every token, revoked ones included.
    pub fn list(&self) -> &[StoredToken] {
        &self.tokens
    }

    /// The id of the live device token `bearer`, if it is one (an admin token is not).
    pub fn verify(&self, bearer: &str) -> Option<&str> {
        self.verify_role(bearer, Role::Device)
    }

    /// The id of the live token `bearer` of `role`, if it is one.
    pub fn verify_role(&self, bearer: &str, role: Role) -> Option<&str> {
        let id = bearer.strip_prefix("evsbox_")?.split('_').next()?;
        let digest = hash(bearer);
        self.tokens
            .iter()
            .find(|t| t.id == id && !t.revoked && t.role == role && t.sha256 == digest)
            .map(|t| t.id.as_str())
    }

    /// Live device tokens.
    pub fn live(&self) -> usize {
        self.live_of(Role::Device)
    }

    /// Live tokens of `role`.
    pub fn live_of(&self, role: Role) -> usize {
        self.tokens
            .iter()
            .filter(|t| !t.revoked && t.role == role)
            .count()
    }
}

/// The token of an `Authorization` header value with the Bearer scheme (the scheme's name is
/// case-insensitive, RFC 9110 §11.1: `bearer` and `BEARER` too).
pub fn bearer(authorization: &str) -> Option<&str> {
    authorization
        .trim_start()
        .split_once(' ')
        .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
        .map(|(_, token)| token.trim())
}

/// The token file as a server reads it: opened again whenever its modification time changes,
/// so that `evsbox token issue|revoke` takes effect without a restart.
#[derive(Debug)]
pub struct TokenCache {
    path: PathBuf,
    cached: std::sync::Mutex<(Option<std::time::SystemTime>, Option<TokenStore>)>,
}

impl TokenCache {
    /// A cache of the file at `path` (read at first use).
    pub fn new(path: PathBuf) -> Self {
        Self {
            path,
            cached: std::sync::Mutex::new((None, None)),
        }
    }

    /// `read` applied to the current file; None when it cannot be read.
    pub fn with<T>(&self, read: impl FnOnce(&TokenStore) -> T) -> Option<T> {
        let modified = std::fs::metadata(&self.path)
            .and_then(|m| m.modified())
            .ok();
        let mut cache = self.cached.lock().ok()?;
        if cache.1.is_none() || cache.0 != modified {
            *cache = (modified, TokenStore::open(&self.path).ok());
        }
        cache.1.as_ref().map(read)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_stored_hashed_verified_and_revoked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("gateway/tokens.json");
        let mut store = TokenStore::open(&path).unwrap();
        assert_eq!(store.live(), 0);
        let (token, record) = store.issue("lobby-tablet").unwrap();
        assert!(token.starts_with(&format!("evsbox_{}_", record.id)));
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(!text.contains(&token[20..]), "the secret is never stored");
        let reopened = TokenStore::open(&path).unwrap();
        assert_eq!(reopened.verify(&token), Some(record.id.as_str()));
        assert_eq!(reopened.verify(&format!("{token}x")), None);
        assert_eq!(reopened.verify("Bearer nonsense"), None);
        let mut store = reopened;
        store.revoke(&record.id).unwrap();
        assert_eq!(TokenStore::open(&path).unwrap().verify(&token), None);
        assert!(matches!(store.revoke("nope"), Err(TokenError::Unknown(_))));
        assert!(matches!(store.issue(""), Err(TokenError::BadName)));
        // Roles: an admin token opens the admin listener only, a device token the phone API.
        let mut store = TokenStore::open(&path).unwrap();
        let (admin, record) = store.issue_with_role("operator", Role::Admin).unwrap();
        let (device, _) = store.issue("phone").unwrap();
        let store = TokenStore::open(&path).unwrap();
        assert_eq!(
            store.verify(&admin),
            None,
            "an admin token is no device token"
        );
        assert_eq!(
            store.verify_role(&admin, Role::Admin),
            Some(record.id.as_str())
        );
        assert_eq!(store.verify_role(&device, Role::Admin), None);
        assert_eq!((store.live(), store.live_of(Role::Admin)), (1, 1));
        // A version-1 file written before roles holds device tokens.
        let old = r#"{"version": 1, "tokens": [{"id": "ab", "name": "n", "sha256": "00", "issued_unix_s": 1, "revoked": false}]}"#;
        std::fs::write(&path, old).unwrap();
        assert_eq!(
            TokenStore::open(&path).unwrap().list()[0].role,
            Role::Device
        );
        std::fs::write(&path, "{\"version\": 9, \"tokens\": []}").unwrap();
        assert!(matches!(
            TokenStore::open(&path),
            Err(TokenError::Newer { version: 9, .. })
        ));
        assert_eq!(bearer("Bearer abc "), Some("abc"));
        assert_eq!(bearer("BEARER abc"), Some("abc"));
        assert_eq!(bearer("Basic abc"), None);
        // The cache reads the file again when it changes.
        std::fs::write(&path, old).unwrap();
        let cache = TokenCache::new(path.clone());
        assert_eq!(cache.with(|s| s.live()), Some(1));
        std::fs::write(&path, "not json").unwrap();
        assert_eq!(
            cache.with(|s| s.live()),
            None,
            "an unreadable file opens nothing"
        );
        let e = TokenStore::open(&path).unwrap_err();
        assert!(matches!(e, TokenError::Format { .. }), "{e}");
        assert!(std::error::Error::source(&e).is_some(), "the cause is kept");
    }
}
