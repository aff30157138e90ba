//! The versioned map store of a lifelong map (issue #23): every version of the static map a
//! box has served, which one is current, and where each came from, so that an operator can
//! see a refresh and undo it.
//!
//! ```text
//! <store>/versions/v000001.evsmap   one map file per version (format.rs), never rewritten
//! <store>/versions.json             the log: version, parent, origin, time, sizes, note
//! <store>/current                   the version served now ("3\n")
//! <store>/flagged.json              the devices the last refresh left out (evsbox status)
//! <store>/.lock                     held while the store changes
//! ```
//!
//! Every change writes the new map file first, then the log, then `current`, each atomically:
//! a crash leaves the old current version serving, at worst beside an unlisted file that the
//! next change overwrites. Writers (the mapserver's refresh, `evsbox map rollback`) take the
//! lock; readers never need it.
//!
//! Owns: the layout, version numbers, the log and the current pointer. Never: building or
//! refreshing maps (build.rs, refresh.rs), or serving them.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::format::{self, MapFileError, MappedMap};
use crate::model::StaticMap;

/// Why the store could not be read or changed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// I/O on a store file.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// A map file of the store.
    #[error(transparent)]
    Map(#[from] MapFileError),
    /// Not a store (no log).
    #[error("{0}: not a map store (no versions.json); create one with `evsbox map versions --store DIR --add MAP`")]
    NotAStore(PathBuf),
    /// The log or the pointer does not parse.
    #[error("{path}: {what}")]
    Corrupt {
        /// File.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// A version that the store does not hold.
    #[error("map version {version} is not in the store (it holds {held})")]
    NoSuchVersion {
        /// Asked for.
        version: u64,
        /// What it holds, e.g. "1–4".
        held: String,
    },
}

/// How a version came to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Origin {
    /// Built or imported by an operator (`evsbox map build`, `import`).
    Added,
    /// Made by a lifelong refresh from the observations since its parent.
    Refresh,
}

/// One line of the log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VersionEntry {
    /// The map's content version (its file's header says the same).
    pub version: u64,
    /// The version it was made from (None for the first, or one added by hand).
    pub parent: Option<u64>,
    /// How it came to be.
    pub origin: Origin,
    /// When, seconds since the Unix epoch.
    pub created_unix_s: u64,
    /// Points.
    pub points: usize,
    /// Appearance sets besides the built descriptors.
    pub appearances: usize,
    /// File size, bytes.
    pub file_bytes: u64,
    /// What the refresh did, or the operator's note.
    pub note: String,
}

/// A contributor the last refresh left out: its views did not agree with the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlaggedContributor {
    /// Device id.
    pub contributor: String,
    /// When the refresh flagged it, seconds since the Unix epoch.
    pub flagged_unix_s: u64,
    /// Its observations in that refresh.
    pub observations: usize,
    /// Map points looked for in its views.
    pub looks: usize,
    /// Of those, matched.
    pub matched: usize,
}

/// What `versions.json` holds.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Log {
    versions: Vec<VersionEntry>,
    /// Rollbacks, in order: (time, from, to).
    #[serde(default)]
    rollbacks: Vec<(u64, u64, u64)>,
    /// The highest version ever added (pruned ones included): numbers are never reused.
    #[serde(default)]
    highest: u64,
}

/// A map store on disk.
#[derive(Debug, Clone)]
pub struct MapStore {
    dir: PathBuf,
}

/// The most versions a store keeps; older ones (never the current one) are deleted when a new
/// one is added, so that a box refreshing daily does not fill its disk.
pub const DEFAULT_KEEP_VERSIONS: usize = 30;

fn now_unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

impl MapStore {
    /// The store in `dir` (it need not exist yet: [`MapStore::add`] creates it).
    pub fn at(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
        }
    }

    /// Whether `dir` holds a store (a log).
    pub fn is_store(dir: &Path) -> bool {
        dir.join("versions.json").is_file()
    }

    /// The store's directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn io(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
        move |source| StoreError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// The file of `version`.
    pub fn path_of(&self, version: u64) -> PathBuf {
        self.dir
            .join("versions")
            .join(format!("v{version:06}.evsmap"))
    }

    fn read_log(&self) -> Result<Log, StoreError> {
        let path = self.dir.join("versions.json");
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(StoreError::NotAStore(self.dir.clone()))
            }
            Err(e) => return Err(Self::io(&path)(e)),
        };
        serde_json::from_str(&text).map_err(|e| StoreError::Corrupt {
            path,
            what: e.to_string(),
        })
    }

    fn write_log(&self, log: &Log) -> Result<(), StoreError> {
        let path = self.dir.join("versions.json");
        let text = serde_json::to_string_pretty(log).map_err(|e| StoreError::Corrupt {
            path: path.clone(),
            what: e.to_string(),
        })?;
        evsbox_dataset::durable::write_atomic(&path, text.as_bytes()).map_err(Self::io(&path))
    }

    fn set_current(&self, version: u64) -> Result<(), StoreError> {
        let path = self.dir.join("current");
        evsbox_dataset::durable::write_atomic(&path, format!("{version}\n").as_bytes())
            .map_err(Self::io(&path))
    }

    /// Holds the store's lock while `change` runs (the mapserver's refresh and an operator's
    /// rollback never interleave).
    fn locked<T>(
        &self,
        change: impl FnOnce(&Self) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        std::fs::create_dir_all(self.dir.join("versions")).map_err(Self::io(&self.dir))?;
        let path = self.dir.join(".lock");
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(Self::io(&path))?;
        lock.lock().map_err(Self::io(&path))?;
        let result = change(self);
        let _ = lock.unlock();
        result
    }

    /// Every version held, oldest first.
    pub fn versions(&self) -> Result<Vec<VersionEntry>, StoreError> {
        Ok(self.read_log()?.versions)
    }

    /// Replaces the list of flagged contributors (`flagged.json`; what `evsbox status` shows).
    pub fn set_flagged(&self, flagged: &[FlaggedContributor]) -> Result<(), StoreError> {
        let path = self.dir.join("flagged.json");
        let text = serde_json::to_string_pretty(flagged).map_err(|e| StoreError::Corrupt {
            path: path.clone(),
            what: e.to_string(),
        })?;
        evsbox_dataset::durable::write_atomic(&path, text.as_bytes()).map_err(Self::io(&path))
    }

    /// The contributors the last refresh flagged (none when it flagged none, or never ran).
    pub fn flagged(&self) -> Result<Vec<FlaggedContributor>, StoreError> {
        let path = self.dir.join("flagged.json");
        match std::fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text).map_err(|e| StoreError::Corrupt {
                path,
                what: e.to_string(),
            }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
            Err(e) => Err(Self::io(&path)(e)),
        }
    }

    /// Rollbacks so far: (time, from, to).
    pub fn rollbacks(&self) -> Result<Vec<(u64, u64, u64)>, StoreError> {
        Ok(self.read_log()?.rollbacks)
    }

    /// The version served now.
    pub fn current(&self) -> Result<u64, StoreError> {
        let path = self.dir.join("current");
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound && !Self::is_store(&self.dir) => {
                return Err(StoreError::NotAStore(self.dir.clone()))
            }
            Err(e) => return Err(Self::io(&path)(e)),
        };
        text.trim().parse().map_err(|_| StoreError::Corrupt {
            path,
            what: format!("`{}` is not a version number", text.trim()),
        })
    }

    /// The file of the version served now.
    pub fn current_path(&self) -> Result<PathBuf, StoreError> {
        Ok(self.path_of(self.current()?))
    }

    /// Opens `version` (checksum verified).
    pub fn open(&self, version: u64) -> Result<MappedMap, StoreError> {
        self.check_held(version)?;
        Ok(MappedMap::open(&self.path_of(version), true)?)
    }

    fn check_held(&self, version: u64) -> Result<(), StoreError> {
        let versions = self.versions()?;
        if versions.iter().any(|v| v.version == version) {
            return Ok(());
        }
        let held = match (versions.first(), versions.last()) {
            (Some(a), Some(b)) if a.version == b.version => a.version.to_string(),
            (Some(a), Some(b)) => format!("{}–{}", a.version, b.version),
            _ => "none".into(),
        };
        Err(StoreError::NoSuchVersion { version, held })
    }

    /// Adds `map` as the next version and makes it current. Its content version becomes one
    /// above every version the store has held (1 for the first), whatever it was: the store's
    /// numbers are the ones an operator rolls back to. Returns the new entry.
    pub fn add(
        &self,
        map: &StaticMap,
        parent: Option<u64>,
        origin: Origin,
        note: &str,
    ) -> Result<VersionEntry, StoreError> {
        self.locked(|store| {
            let mut log = match store.read_log() {
                Ok(log) => log,
                Err(StoreError::NotAStore(_)) => Log::default(),
                Err(e) => return Err(e),
            };
            let version = log
                .versions
                .iter()
                .map(|v| v.version)
                .chain(log.rollbacks.iter().map(|r| r.1.max(r.2)))
                .max()
                .unwrap_or(0)
                .max(log.highest)
                + 1;
            let mut map = map.clone();
            map.version = version;
            let path = store.path_of(version);
            format::write(&map, &path)?;
            let entry = VersionEntry {
                version,
                parent,
                origin,
                created_unix_s: now_unix_s(),
                points: map.points.len(),
                appearances: map.appearances.len(),
                file_bytes: std::fs::metadata(&path).map_err(Self::io(&path))?.len(),
                note: note.to_string(),
            };
            log.versions.push(entry.clone());
            log.highest = version;
            store.write_log(&log)?;
            store.set_current(version)?;
            store.prune(&mut log, DEFAULT_KEEP_VERSIONS)?;
            Ok(entry)
        })
    }

    /// Deletes the oldest versions beyond `keep`, never the current one.
    fn prune(&self, log: &mut Log, keep: usize) -> Result<(), StoreError> {
        let current = self.current()?;
        while log.versions.len() > keep.max(1) {
            let Some(k) = log.versions.iter().position(|v| v.version != current) else {
                break;
            };
            let old = log.versions.remove(k);
            self.write_log(log)?;
            let _ = std::fs::remove_file(self.path_of(old.version));
        }
        Ok(())
    }

    /// Makes `version` current again. Its file is served as it was: the answers are those of
    /// that version. Returns the version that was current.
    pub fn rollback(&self, version: u64) -> Result<u64, StoreError> {
        self.locked(|store| {
            store.check_held(version)?;
            // The file must still be whole before it is served.
            MappedMap::open(&store.path_of(version), true)?;
            let from = store.current()?;
            let mut log = store.read_log()?;
            log.rollbacks.push((now_unix_s(), from, version));
            store.write_log(&log)?;
            store.set_current(version)?;
            Ok(from)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    fn map_with(points: usize) -> StaticMap {
        StaticMap::from_positions((0..points).map(|i| [i as f64, 0.0, 0.0]))
    }

    #[test]
    fn versions_grow_rollback_serves_the_old_file_and_unknown_versions_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let store = MapStore::at(&dir.path().join("store"));
        assert!(matches!(store.current(), Err(StoreError::NotAStore(_))));
        let first = store
            .add(&map_with(3), None, Origin::Added, "survey")
            .unwrap();
        // The store numbers its versions from 1, whatever the map's own number was.
        assert_eq!(first.version, 1);
        let second = store
            .add(&map_with(5), Some(1), Origin::Refresh, "3 added")
            .unwrap();
        assert_eq!((second.version, second.points), (2, 5));
        assert_eq!(store.current().unwrap(), 2);
        let bytes_before = std::fs::read(store.path_of(1)).unwrap();
        assert_eq!(store.rollback(1).unwrap(), 2);
        assert_eq!(store.current().unwrap(), 1);
        assert_eq!(
            std::fs::read(store.current_path().unwrap()).unwrap(),
            bytes_before
        );
        assert_eq!(store.open(1).unwrap().points().len(), 3);
        assert_eq!(store.rollbacks().unwrap().len(), 1);
        let e = store.rollback(9).unwrap_err();
        assert_eq!(
            e.to_string(),
            "map version 9 is not in the store (it holds 1–2)"
        );
        // A version added after a rollback is still above every version held.
        let third = store
            .add(&map_with(4), Some(1), Origin::Refresh, "")
            .unwrap();
        assert_eq!(third.version, 3);
        assert_eq!(store.open(3).unwrap().version(), 3);
    }

    #[test]
    fn old_versions_are_pruned_but_never_the_current_one() {
        let dir = tempfile::tempdir().unwrap();
        let store = MapStore::at(dir.path());
        for k in 0..(DEFAULT_KEEP_VERSIONS + 3) {
            store
                .add(&map_with(k + 1), None, Origin::Added, "")
                .unwrap();
        }
        let versions = store.versions().unwrap();
        assert_eq!(versions.len(), DEFAULT_KEEP_VERSIONS);
        assert!(!store.path_of(1).exists());
        assert_eq!(versions[0].version, 4);
        assert!(store.path_of(versions[0].version).exists());
        let files = std::fs::read_dir(dir.path().join("versions"))
            .unwrap()
            .count();
        assert_eq!(files, DEFAULT_KEEP_VERSIONS);
        // With the oldest current, pruning removes the next oldest instead.
        let oldest = versions[0].version;
        store.rollback(oldest).unwrap();
        let mut log = store.read_log().unwrap();
        store.prune(&mut log, 2).unwrap();
        let kept: Vec<u64> = store
            .versions()
            .unwrap()
            .iter()
            .map(|v| v.version)
            .collect();
        assert_eq!(kept, vec![oldest, versions.last().unwrap().version]);
        assert!(store.path_of(oldest).exists());
    }

    #[test]
    fn a_damaged_pointer_is_an_error_that_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let store = MapStore::at(dir.path());
        store.add(&map_with(1), None, Origin::Added, "").unwrap();
        std::fs::write(dir.path().join("current"), "three").unwrap();
        let e = store.current().unwrap_err().to_string();
        assert!(e.contains("current") && e.contains("three"), "{e}");
    }
}
