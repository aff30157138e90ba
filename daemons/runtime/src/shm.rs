//! Shared-memory capacity check before any service is created.
//!
//! iceoryx2 reserves each publisher's worst case as a sparse file in /dev/shm; when the pages
//! are touched and the file system is full, the process dies with SIGBUS instead of getting an
//! error. So a daemon adds up what its services can take and refuses to start, with a message
//! that says how to fix it, when the space is not there.
//! Owns: that arithmetic and the statvfs call. Never: creates or removes files.

use std::path::{Path, PathBuf};

use evsbox_schemas::services::PubSubSpec;

/// Why the check failed.
#[derive(Debug, thiserror::Error)]
pub enum ShmCheckError {
    /// Not enough free space.
    #[error("{dir} has {free_mib} MiB free, but this daemon's services need up to {needed_mib} MiB (incl. {headroom_mib} MiB headroom): enlarge it (e.g. `mount -o remount,size=2G {dir}`), or stop what fills it")]
    TooSmall {
        /// directory checked
        dir: PathBuf,
        /// free MiB
        free_mib: u64,
        /// MiB needed
        needed_mib: u64,
        /// configured headroom
        headroom_mib: u64,
    },
    /// The directory could not be inspected.
    #[error("cannot inspect {dir}: {source}; is it mounted?")]
    Inaccessible {
        /// directory checked
        dir: PathBuf,
        /// cause
        source: nix::Error,
    },
}

/// Worst-case bytes that publishing on `services` reserves.
pub fn required_bytes(services: &[PubSubSpec]) -> u64 {
    services.iter().map(|s| s.worst_case_bytes() as u64).sum()
}

/// Free bytes available to this process in `dir`.
pub fn free_bytes(dir: &Path) -> Result<u64, ShmCheckError> {
    let stat = nix::sys::statvfs::statvfs(dir).map_err(|source| ShmCheckError::Inaccessible {
        dir: dir.to_path_buf(),
        source,
    })?;
    Ok(stat.blocks_available() as u64 * stat.fragment_size() as u64)
}

/// Compares needs with what is free.
pub fn check_capacity(
    dir: &Path,
    free: u64,
    needed: u64,
    headroom_mib: u64,
) -> Result<(), ShmCheckError> {
    let mib = 1u64 << 20;
    let total = needed + headroom_mib * mib;
    if free < total {
        return Err(ShmCheckError::TooSmall {
            dir: dir.to_path_buf(),
            free_mib: free / mib,
            needed_mib: total.div_ceil(mib),
            headroom_mib,
        });
    }
    Ok(())
}

/// The check a daemon runs at start.
pub fn check(dir: &Path, services: &[PubSubSpec], headroom_mib: u64) -> Result<(), ShmCheckError> {
    check_capacity(
        dir,
        free_bytes(dir)?,
        required_bytes(services),
        headroom_mib,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_schemas::services::{EVENTS, RGB_FRAMES};

    #[test]
    fn refuses_when_needs_exceed_free() {
        let needed = required_bytes(&[EVENTS, RGB_FRAMES]);
        assert!(needed > 0);
        let dir = Path::new("/dev/shm");
        assert!(check_capacity(dir, needed + (64 << 20), needed, 64).is_ok());
        let err = check_capacity(dir, needed, needed, 64).unwrap_err();
        assert!(matches!(err, ShmCheckError::TooSmall { .. }));
        assert!(err.to_string().contains("enlarge it"), "{err}");
    }

    #[test]
    fn missing_directory_is_reported() {
        let err = check(Path::new("/nonexistent-shm"), &[EVENTS], 0).unwrap_err();
        assert!(matches!(err, ShmCheckError::Inaccessible { .. }), "{err}");
    }
}
