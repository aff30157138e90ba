//! What a stopped domain leaves behind, and its removal.
//!
//! iceoryx2 keeps a domain's management file (`…_node.0_10_0.global_mgmt`) and event files
//! after its last node ends, and a killed daemon leaves its data segments until the next node
//! of the domain cleans them; the mapserver's copy of the static map (184 MB for a 1 M-point
//! map) stays in `/dev/shm` too. On a stopped box that is memory nobody uses, and a test run
//! that makes a domain per test leaves thousands of files. `evsbox stop`, the supervisor after
//! its daemons exit, and the end-to-end tests call [`remove_domain_leftovers`].
//!
//! Owns: recognising a domain's files. Never: removes anything while a node of the domain is
//! alive, nor a file whose name is not one evsbox or iceoryx2 makes for that exact domain.

use std::path::{Path, PathBuf};
use std::time::Duration;

use iceoryx2::node::{Node, NodeState};
use iceoryx2::prelude::*;

use crate::config::EvsboxConfig;
use crate::ipc::{iceoryx2_config, NodeError};

/// Why leftovers were not removed.
#[derive(Debug, thiserror::Error)]
pub enum LeftoverError {
    /// The domain's iceoryx2 settings.
    #[error(transparent)]
    Config(#[from] NodeError),
    /// Nodes of the domain still run.
    #[error("{alive} node(s) of domain {domain:?} still run; stop them first ({dead_nodes} dead node(s) cleaned)")]
    Busy {
        /// The domain.
        domain: String,
        /// Live nodes.
        alive: usize,
        /// Dead nodes whose resources were cleaned all the same.
        dead_nodes: usize,
    },
    /// The node list could not be read.
    #[error("listing the nodes of domain {domain:?}: {message}")]
    List {
        /// The domain.
        domain: String,
        /// iceoryx2's reason.
        message: String,
    },
}

/// What [`remove_domain_leftovers`] removed.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Removed {
    /// Dead nodes whose resources iceoryx2 cleaned.
    pub dead_nodes: usize,
    /// Files removed.
    pub files: Vec<PathBuf>,
}

/// Whether `name` is a file of `domain`: `evsbox_<domain>_` then an iceoryx2 name (a 40-digit
/// hex hash and `_`, or a decimal id and `.`) or the mapserver's `static_map_v…` copy. The
/// shape after the prefix keeps domain `t1` from matching the files of domain `t1_x`.
pub fn is_domain_file(name: &str, domain: &str) -> bool {
    let Some(rest) = name.strip_prefix(&format!("evsbox_{domain}_")) else {
        return false;
    };
    let hashed = rest.len() > 41
        && rest.as_bytes()[..40].iter().all(u8::is_ascii_hexdigit)
        && rest.as_bytes()[40] == b'_';
    let numbered = rest
        .split_once('.')
        .is_some_and(|(id, _)| !id.is_empty() && id.bytes().all(|b| b.is_ascii_digit()));
    hashed || numbered || rest.starts_with("static_map_v")
}

/// The directories a domain's files live in: `/dev/shm`, iceoryx2's root path and its node
/// and service directories, and `extra` (the mapserver's `shared_dir`). A node killed outright
/// leaves its monitor files in the node directory; iceoryx2's dead-node clean-up removes them
/// unless it times out on a loaded machine, and then only their names tell whose they are.
fn directories(iox: &iceoryx2::config::Config, extra: &[&Path]) -> Vec<PathBuf> {
    let mut dirs = vec![PathBuf::from("/dev/shm")];
    for dir in [
        iox.global.root_path().to_string(),
        iox.global.node_dir().to_string(),
        iox.global.service_dir().to_string(),
    ] {
        dirs.push(PathBuf::from(dir.trim_end_matches('/')));
    }
    dirs.extend(extra.iter().map(|p| p.to_path_buf()));
    dirs.sort();
    dirs.dedup();
    dirs
}

/// Removes what the stopped domain of `config` left: the resources of its dead nodes, then
/// every file of the domain (see [`is_domain_file`]) in `/dev/shm`, iceoryx2's root path and
/// `extra_dirs`. While any node of the domain is alive it cleans only the dead nodes and
/// answers [`LeftoverError::Busy`].
pub fn remove_domain_leftovers(
    config: &EvsboxConfig,
    extra_dirs: &[&Path],
) -> Result<Removed, LeftoverError> {
    let domain = config.runtime.domain.clone();
    let iox = iceoryx2_config(config)?;
    let mut alive = 0;
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(&iox, |state| {
        match state {
            NodeState::Alive(_) => alive += 1,
            NodeState::Dead(view) => dead.push(view),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => alive += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(|e| LeftoverError::List {
        domain: domain.clone(),
        message: format!("{e:?}"),
    })?;
    // A dead node's resources are its own: cleaning them is safe beside live nodes (iceoryx2
    // does it whenever a node starts). Done first, so that a live watcher (`evsbox status`,
    // a test's reader) does not keep a daemon the supervisor had to kill in /tmp/iceoryx2.
    let mut removed = Removed::default();
    for view in dead {
        if view
            .blocking_remove_stale_resources(Duration::from_secs(1))
            .is_ok()
        {
            removed.dead_nodes += 1;
        }
    }
    if alive > 0 {
        return Err(LeftoverError::Busy {
            domain,
            alive,
            dead_nodes: removed.dead_nodes,
        });
    }
    for dir in directories(&iox, extra_dirs) {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries.flatten() {
            let name = entry.file_name();
            let is_file = entry.file_type().is_ok_and(|t| !t.is_dir());
            if is_file
                && name.to_str().is_some_and(|n| is_domain_file(n, &domain))
                && std::fs::remove_file(entry.path()).is_ok()
            {
                removed.files.push(entry.path());
            }
        }
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_node_and_service_directories_are_searched_too() {
        let iox = iceoryx2::config::Config::default();
        let dirs = directories(&iox, &[Path::new("/var/lib/evsbox/shm")]);
        for wanted in [
            "/dev/shm",
            "/tmp/iceoryx2",
            "/tmp/iceoryx2/nodes",
            "/tmp/iceoryx2/services",
        ] {
            assert!(
                dirs.contains(&PathBuf::from(wanted)),
                "{wanted} not in {dirs:?}"
            );
        }
        assert!(dirs.contains(&PathBuf::from("/var/lib/evsbox/shm")));
        // A killed node's monitor file, as a loaded machine's clean-up left it.
        assert!(is_domain_file(
            "evsbox_t9951_recovery_4278320960923799538933216355258.node_monitor_context",
            "t9951_recovery"
        ));
    }

    #[test]
    fn only_the_domains_own_files_are_recognised() {
        let d = "t12_demo";
        for ours in [
            "evsbox_t12_demo_9204dd183d1c4d8e1ff592a30766ffa6765aa8b5_node.0_10_0.global_mgmt",
            "evsbox_t12_demo_0354a209029e7d094a819e2d4030ea331e6caaf0_1584563.data",
            "evsbox_t12_demo_1109194295419650432361790710755.event",
            "evsbox_t12_demo_static_map_v1797619345.evsmap",
        ] {
            assert!(is_domain_file(ours, d), "{ours}");
        }
        for theirs in [
            // Another domain whose name starts with this one's.
            "evsbox_t12_demo_x_9204dd183d1c4d8e1ff592a30766ffa6765aa8b5_node.0_10_0.global_mgmt",
            "evsbox_t12_demo_x_1109194295419650432361790710755.event",
            "evsbox_t12_demoo_1109194295419650432361790710755.event",
            "evsbox_t12_1109194295419650432361790710755.event",
            "evsbox_t12_demo_notes.txt",
            "other_t12_demo_static_map_v1.evsmap",
        ] {
            assert!(!is_domain_file(theirs, d), "{theirs}");
        }
    }
}
