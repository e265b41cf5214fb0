//! Removal of services a killed process left half-created.
//!
//! iceoryx2 0.10 creates a service's static config `<root>/services/<prefix><hash>.service` with
//! mode 0600 ("being created"), writes and fsyncs it, and only then sets it to 0400. A process
//! SIGKILLed in that window leaves a 0600 file behind: every later open or create of that service
//! then waits `creation_timeout` and fails with `HangsInCreation`, and iceoryx2's dead-node cleanup
//! does not remove it (it reads the file as "service does not exist", drops the dead node's service
//! tag and leaves the file; the removal function is `pub(crate)`, eclipse-iceoryx/iceoryx2#1584).
//! The dynamic config and the data segments are created only after the file is set to 0400, so a
//! 0600 static config is the whole of what such a kill leaves for that service (a kill after the
//! mode change leaves a complete service whose dead-node cleanup iceoryx2 does itself).

use iceoryx2::config::Config;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

/// How many times iceoryx2's `creation_timeout` a static config must have been "being created"
/// before it counts as abandoned. A live creator needs one write and one fsync; five timeouts is
/// far beyond what any open waits for it, so a live creation is never disturbed.
const STALE_CREATION_TIMEOUTS: u32 = 5;

/// Age after which a static config still "being created" counts as abandoned by a killed process.
pub(crate) const STALE_CREATION_AGE: Duration =
    Duration::from_secs(super::CREATION_TIMEOUT.as_secs() * STALE_CREATION_TIMEOUTS as u64);

/// Mode iceoryx2 gives a static storage file while it is being created (owner read-write).
const IN_CREATION_MODE: u32 = 0o600;

/// Length of a service hash in a file name (iceoryx2 0.10: SHA-1, 40 hex digits).
const SERVICE_HASH_LEN: usize = 40;

/// What the scan found.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct HalfCreated {
    /// Abandoned half-created static configs removed.
    pub removed: u64,
    /// Static configs still being created but younger than the threshold (left alone).
    pub pending: u64,
    /// Abandoned ones that could not be removed.
    pub failed: u64,
}

/// Removes this instance's abandoned half-created static service configs under `root_dir`.
///
/// Only files named `<prefix><service hash>.service` whose remainder after the prefix is exactly
/// one service hash count: another instance sharing the root has a different prefix, and when one
/// prefix extends another (`planecal_a_` and `planecal_a_b_`) the longer one leaves more than a
/// hash after the shorter.
pub(crate) fn remove_half_created_services(
    root_dir: &Path,
    config: &Config,
    now: SystemTime,
) -> HalfCreated {
    let mut found = HalfCreated::default();
    let dir = services_dir(root_dir, config);
    let entries = match std::fs::read_dir(&dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return found,
        Err(e) => {
            tracing::warn!(dir = %dir.display(), error = %e, "could not scan for half-created services");
            return found;
        }
    };
    let prefix = config.global.prefix.to_string();
    let suffix = config
        .global
        .service
        .static_config_storage_suffix
        .to_string();
    // Never below what this config's opens wait for a creator.
    let threshold =
        STALE_CREATION_AGE.max(config.global.creation_timeout * STALE_CREATION_TIMEOUTS);
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if !is_own_static_config(name, &prefix, &suffix) {
            continue;
        }
        let path = entry.path();
        // symlink_metadata: never follow a link out of the root.
        let Ok(meta) = std::fs::symlink_metadata(&path) else {
            continue;
        };
        if !meta.file_type().is_file() || meta.permissions().mode() & 0o777 != IN_CREATION_MODE {
            continue;
        }
        // A modification time in the future (clock stepped back) counts as young.
        let age = meta
            .modified()
            .ok()
            .and_then(|m| now.duration_since(m).ok())
            .unwrap_or(Duration::ZERO);
        if age <= threshold {
            tracing::info!(file = %path.display(), age_s = age.as_secs_f64(), "service being created; left alone");
            found.pending += 1;
            continue;
        }
        match std::fs::remove_file(&path) {
            Ok(()) => {
                tracing::warn!(
                    file = %path.display(),
                    age_s = age.as_secs_f64(),
                    "removed a service static config a killed process left half-created"
                );
                found.removed += 1;
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                tracing::warn!(file = %path.display(), error = %e, "could not remove a half-created service");
                found.failed += 1;
            }
        }
    }
    found
}

/// Removes the service and port tags a dead node left "being created" (mode 0600) in its node
/// directory `<root>/nodes/<id>/`; returns how many. iceoryx2 lists only finished tags, so its
/// dead-node cleanup skips these, then fails to remove the non-empty node directory, and the node
/// stays "dead, not cleaned" at every later start. No age threshold is needed: the node is dead
/// (its monitor says so), and a tag is the first thing iceoryx2 creates for a port or a service,
/// so an unfinished tag has nothing else behind it.
pub(crate) fn remove_half_created_tags(root_dir: &Path, config: &Config, node_id: u128) -> u64 {
    let dir = nodes_dir(root_dir, config).join(node_id.to_string());
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return 0;
    };
    let prefix = config.global.prefix.to_string();
    let service_tag = config.global.node.service_tag_suffix.to_string();
    let port_tag = config.global.node.port_tag_suffix.to_string();
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        let Some(rest) = name.strip_prefix(&prefix) else {
            continue;
        };
        let is_tag = rest.strip_suffix(&service_tag).is_some_and(is_service_hash)
            || rest
                .strip_suffix(&port_tag)
                .is_some_and(|id| !id.is_empty() && id.bytes().all(|b| b.is_ascii_digit()));
        if !is_tag || !is_in_creation(&entry.path()) {
            continue;
        }
        match std::fs::remove_file(entry.path()) {
            Ok(()) => {
                tracing::warn!(file = %entry.path().display(), "removed a tag a killed process left half-created");
                removed += 1;
            }
            Err(e) => {
                tracing::warn!(file = %entry.path().display(), error = %e, "could not remove a half-created tag")
            }
        }
    }
    removed
}

/// Removes the monitor files of a dead node that has no node directory left; returns whether it
/// did. A node removes its directory (details, tags) on drop and its monitor last, so a process
/// killed in between leaves only the monitor: iceoryx2 then lists the node as dead without
/// details, which this module does not clean through iceoryx2 (it would fall back to the global
/// config). With no directory there is no tag, hence no service or port of it to clean.
pub(crate) fn remove_orphaned_monitor(root_dir: &Path, config: &Config, node_id: u128) -> bool {
    let nodes = nodes_dir(root_dir, config);
    if std::fs::symlink_metadata(nodes.join(node_id.to_string())).is_ok() {
        return false;
    }
    let monitor = format!(
        "{}{node_id}{}",
        config.global.prefix, config.global.node.monitor_suffix
    );
    // The file-lock monitor of iceoryx2-cal 0.10: the lock file and its two companions.
    let mut removed_any = false;
    for companion in ["", "_owner_lock", "_context"] {
        let path = nodes.join(format!("{monitor}{companion}"));
        match std::fs::remove_file(&path) {
            Ok(()) => removed_any = true,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                tracing::warn!(file = %path.display(), error = %e, "could not remove a dead node's monitor");
                return false;
            }
        }
    }
    if removed_any {
        tracing::warn!(
            node = node_id,
            "removed the monitor of a node killed while it shut down"
        );
    }
    removed_any
}

/// Whether `path` is a regular file (not followed if a link) with the "being created" mode.
fn is_in_creation(path: &Path) -> bool {
    std::fs::symlink_metadata(path).is_ok_and(|m| {
        m.file_type().is_file() && m.permissions().mode() & 0o777 == IN_CREATION_MODE
    })
}

/// `<root>/<node directory>`, the directory of the node monitors and node directories.
fn nodes_dir(root_dir: &Path, config: &Config) -> PathBuf {
    root_dir.join(config.global.node.directory.to_string())
}

/// `<root>/<service directory>`, the directory of the static service configs.
fn services_dir(root_dir: &Path, config: &Config) -> PathBuf {
    root_dir.join(config.global.service.directory.to_string())
}

/// Whether `name` is `<prefix><one service hash><suffix>`.
fn is_own_static_config(name: &str, prefix: &str, suffix: &str) -> bool {
    name.strip_prefix(prefix)
        .and_then(|rest| rest.strip_suffix(suffix))
        .is_some_and(is_service_hash)
}

/// Whether `s` is exactly one service hash.
fn is_service_hash(s: &str) -> bool {
    s.len() == SERVICE_HASH_LEN
        && s.bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_this_instances_hash_names_match() {
        let h = "a".repeat(SERVICE_HASH_LEN);
        assert!(is_own_static_config(
            &format!("planecal_a_{h}.service"),
            "planecal_a_",
            ".service"
        ));
        // Another instance whose prefix extends this one's.
        assert!(!is_own_static_config(
            &format!("planecal_a_b_{h}.service"),
            "planecal_a_",
            ".service"
        ));
        assert!(!is_own_static_config(
            &format!("planecal_b_{h}.service"),
            "planecal_a_",
            ".service"
        ));
        assert!(!is_own_static_config(
            &format!("planecal_a_{h}.dynamic"),
            "planecal_a_",
            ".service"
        ));
        assert!(!is_own_static_config(
            &format!("planecal_a_{}.service", "a".repeat(SERVICE_HASH_LEN - 1)),
            "planecal_a_",
            ".service"
        ));
    }
}
