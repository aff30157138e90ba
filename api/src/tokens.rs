//! Per-device bearer tokens: issued by the operator (`evsbox token issue NAME`), stored only as
//! SHA-256 hashes in one versioned JSON file written atomically, revocable, listed without
//! their secrets. A token is `evsbox_<id>_<secret>`; the id names the device in logs and rate
//! limits, the secret is 32 random bytes from the OS.
//!
//! Owns: the token file. Never: HTTP.

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Token file format version.
pub const TOKENS_VERSION: u32 = 1;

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

    /// Issues a token for device `name`; returns it (shown once) and its record.
    pub fn issue(&mut self, name: &str) -> Result<(String, StoredToken), TokenError> {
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
        };
        self.tokens.push(record.clone());
        self.save()?;
        Ok((token, record))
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

    /// The id of the live token `bearer`, if it is one.
    pub fn verify(&self, bearer: &str) -> Option<&str> {
        let id = bearer.strip_prefix("evsbox_")?.split('_').next()?;
        let digest = hash(bearer);
        self.tokens
            .iter()
            .find(|t| t.id == id && !t.revoked && t.sha256 == digest)
            .map(|t| t.id.as_str())
    }

    /// Live tokens.
    pub fn live(&self) -> usize {
        self.tokens.iter().filter(|t| !t.revoked).count()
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
        std::fs::write(&path, "{\"version\": 9, \"tokens\": []}").unwrap();
        assert!(matches!(
            TokenStore::open(&path),
            Err(TokenError::Newer { version: 9, .. })
        ));
        std::fs::write(&path, "not json").unwrap();
        let e = TokenStore::open(&path).unwrap_err();
        assert!(matches!(e, TokenError::Format { .. }), "{e}");
        assert!(std::error::Error::source(&e).is_some(), "the cause is kept");
    }
}
