//! Removal of services (and shared-memory segments, see [`remove_half_created_segments`]) a
//! killed process left half-created.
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
//!
//! # Killed while dropping a service
//!
//! The last owner's drop of a service (`ServiceState::drop`) deregisters its node from the dynamic
//! config (the last deregistration locks it: no node can register again), removes the node's
//! service tag, then the dynamic config (shared memory), then the static config. A kill after the
//! tag removal leaves a finished (0400) static config that no node's tag points to — iceoryx2's
//! dead-node cleanup works from the tags and never sees it — with either no dynamic config (every
//! open waits for one and fails with `HangsInCreation`) or a locked one with no node in it (every
//! open fails with `IsMarkedForDestruction`). [`remove_orphaned_services`] removes such a service.
//!
//! ## Why removing an orphan never disturbs a live process
//!
//! An orphan here is a finished static config of this instance (exact name
//! `<prefix><hash>.service`) with (a) no dynamic config, or one that no node is registered in,
//! (b) no service tag `<prefix><hash>.service_tag` in any node directory, (c) last written more
//! than [`STALE_CREATION_AGE`] ago, and (d) seen so twice, [`ORPHAN_SETTLE`] apart, as the same
//! file (device, inode, modification time). Checked against every way iceoryx2 0.10 touches a
//! service:
//!
//! - A creator creates its service tag *first*, then the static config, then the dynamic config
//!   (with itself registered); on failure it removes the static config before the tag. So while a
//!   static config is being created or finished without a dynamic config, its creator's tag exists
//!   and (b) fails (the tags are listed after the static config is seen). (c) covers it again.
//! - An opener reads the static config, creates its tag, then opens the dynamic config. With none
//!   (or a locked one) the open cannot succeed whatever we do; once the orphan is gone its next
//!   attempt finds no service and creates a fresh one. A service a live node is registered in has a
//!   non-empty dynamic config, so (a) fails. A node is registered only while its monitor exists
//!   (registration after node creation, deregistration before its removal), so every registered
//!   node is listed.
//! - A live last owner dropping the service passes through the same states, for the microseconds
//!   between its steps; (d) waits for it to finish: a live dropper is long done after
//!   [`ORPHAN_SETTLE`], a dead one never is. Removing the file first would only make its own
//!   removal find nothing (a logged warning).
//! - A newer generation of the same service (same static config name) is a new file: the identity
//!   check just before the removal refuses it, and (c) refuses it besides (it is new). The dynamic
//!   config is named after the service's unique id, so removing it by name cannot hit another
//!   generation.
//! - Two starting processes cleaning at once: a lock file of the instance serialises this cleanup,
//!   so one cannot remove the newer generation the other just created.
//!
//! What remains is one system call between the last identity check and the removal, hit only if
//! in that instant the old file were removed by someone else and a new generation created; with
//! the cleanups serialised, only a live dropper descheduled for longer than [`ORPHAN_SETTLE`]
//! could do the first.

use iceoryx2::config::Config;
use iceoryx2::prelude::CallbackProgression;
use iceoryx2::service::Service as _;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

/// How many times iceoryx2's `creation_timeout` a static config must have been "being created"
/// before it counts as abandoned. A live creator needs one write and one fsync; five timeouts is
/// far beyond what any open waits for it, so a live creation is never disturbed.
const STALE_CREATION_TIMEOUTS: u32 = 5;

/// Age after which a static config still "being created" counts as abandoned by a killed process.
pub(crate) const STALE_CREATION_AGE: Duration =
    Duration::from_secs(super::CREATION_TIMEOUT.as_secs() * STALE_CREATION_TIMEOUTS as u64);

/// Mode iceoryx2 gives a static storage file while it is being created (owner read-write).
const IN_CREATION_MODE: u32 = 0o600;

/// Mode of a finished static storage file (iceoryx2-cal 0.10 without `dev_permissions`: owner read).
const FINISHED_MODE: u32 = 0o400;

/// How long a service must stay orphaned, unchanged, before it is removed. A live process dropping
/// a service goes from removing its dynamic config to removing its static config in microseconds
/// (milliseconds if descheduled on a loaded machine); only a dead one leaves it so for this long.
/// Waited only when an orphan candidate was found, i.e. after a kill.
pub(crate) const ORPHAN_SETTLE: Duration = Duration::from_millis(200);

/// How long a start waits for another process of the instance to finish its cleanup (which takes
/// about [`ORPHAN_SETTLE`] at most) before it skips its own removals and reports them pending.
const CLEANUP_LOCK_WAIT: Duration = Duration::from_secs(3);

/// Directory of POSIX shared memory objects on Linux (where iceoryx2's dynamic configs live).
const SHM_DIR: &str = "/dev/shm";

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

impl HalfCreated {
    /// Removes an abandoned half-created `what` (`age` since it was last written), counting it
    /// as removed or failed; one already gone (another start removed it) counts as neither.
    fn remove(&mut self, path: &Path, age: Duration, what: &str) {
        match std::fs::remove_file(path) {
            Ok(()) => {
                tracing::warn!(
                    file = %path.display(),
                    age_s = age.as_secs_f64(),
                    "removed a {what} a killed process left half-created"
                );
                self.removed += 1;
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                tracing::warn!(file = %path.display(), error = %e, "could not remove a half-created {what}");
                self.failed += 1;
            }
        }
    }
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
    let (prefix, suffix) = static_config_affixes(config);
    let files = match files_in_creation(
        &dir,
        IN_CREATION_MODE,
        |name| is_own_static_config(name, &prefix, &suffix),
        now,
    ) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return found,
        Err(e) => {
            tracing::warn!(dir = %dir.display(), error = %e, "could not scan for half-created services");
            return found;
        }
    };
    // Never below what this config's opens wait for a creator.
    let threshold =
        STALE_CREATION_AGE.max(config.global.creation_timeout * STALE_CREATION_TIMEOUTS);
    for (path, age) in files {
        if age <= threshold {
            tracing::info!(file = %path.display(), age_s = age.as_secs_f64(), "service being created; left alone");
            found.pending += 1;
            continue;
        }
        found.remove(&path, age, "service static config");
    }
    found
}

/// Mode iceoryx2-cal 0.10 gives a shared-memory segment while it is being initialised (owner write
/// only; owner read is added once it is initialised). No finished segment has it.
const SHM_IN_CREATION_MODE: u32 = 0o200;

/// How often a start looks again at a segment still being created.
const SEGMENT_POLL: Duration = Duration::from_millis(20);

/// Removes this instance's shared-memory segments a killed process left half-created.
///
/// iceoryx2 0.10 creates each shared-memory segment of an instance — the node-id counter
/// (`<prefix><type hash>_node.<version>.global_mgmt`, by the instance's first node), a service's
/// dynamic config, a connection's or a publisher's management segment — write-only
/// ([`SHM_IN_CREATION_MODE`]) and empty, then sizes and initialises it and only then makes it
/// readable. A process SIGKILLed in that window leaves a segment that stays unreadable, and every
/// later opener waits on it: a sized one for `creation_timeout` (a node then fails with
/// `UnableToGenerateUniqueNodeId`), an empty one forever (iceoryx2-cal 0.10 retries a zero-size
/// mapping without checking its timeout). iceoryx2's own dead-node cleanup is such an opener: it
/// opens a dead node's dynamic configs to deregister it, so it hangs on an empty one, and it never
/// runs for a counter (no node was created). Until the next reboot empties `/dev/shm`, no process
/// of the instance could start.
///
/// So a start first waits, polling every [`SEGMENT_POLL`], until no segment of the instance is
/// both unreadable and young (a live creator finishes in microseconds); then, under the cleanup
/// lock and after a fresh look, removes those still unreadable and last written more than the
/// stale-creation threshold ago. An unreadable segment is mapped by no one. What a removal leaves
/// iceoryx2 handles, or the orphan cleanup does: a fresh node-id counter (a node id also holds the
/// process id and the creation time to the nanosecond, so restarting the count repeats none); a
/// service without a dynamic config (an orphan once its dead creator's tag is gone). The wait is
/// bounded by the threshold ([`STALE_CREATION_AGE`]) and one poll.
pub(crate) fn remove_half_created_segments(root_dir: &Path, config: &Config) -> HalfCreated {
    remove_half_created_segments_in(Path::new(SHM_DIR), root_dir, config)
}

fn remove_half_created_segments_in(
    shm_dir: &Path,
    root_dir: &Path,
    config: &Config,
) -> HalfCreated {
    let threshold =
        STALE_CREATION_AGE.max(config.global.creation_timeout * STALE_CREATION_TIMEOUTS);
    let deadline = Instant::now() + threshold + SEGMENT_POLL;
    let mut logged = false;
    loop {
        let young = scan_unreadable_segments(shm_dir, config, SystemTime::now())
            .into_iter()
            .filter(|(_, age)| *age <= threshold)
            .collect::<Vec<_>>();
        let Some((path, age)) = young.first() else {
            break;
        };
        if Instant::now() >= deadline {
            // Young ones keep appearing: a live process creating many; leave them to it.
            break;
        }
        if !logged {
            tracing::info!(file = %path.display(), age_s = age.as_secs_f64(), segments = young.len(), "shared-memory segment being created; waiting for it");
            logged = true;
        }
        std::thread::sleep(SEGMENT_POLL);
    }
    let mut found = HalfCreated::default();
    let abandoned = |now| {
        scan_unreadable_segments(shm_dir, config, now)
            .into_iter()
            .filter(|(_, age)| *age > threshold)
            .collect::<Vec<_>>()
    };
    if abandoned(SystemTime::now()).is_empty() {
        return found;
    }
    let Some(_lock) = CleanupLock::acquire(root_dir, config) else {
        found.pending += 1;
        return found;
    };
    for (path, age) in abandoned(SystemTime::now()) {
        found.remove(&path, age, "shared-memory segment");
    }
    found
}

/// This instance's unreadable (being created) segments in `shm_dir`, with how long ago each was
/// last written (a modification time in the future, the clock stepped back, counts as zero).
fn scan_unreadable_segments(
    shm_dir: &Path,
    config: &Config,
    now: SystemTime,
) -> Vec<(PathBuf, Duration)> {
    let prefix = config.global.prefix.to_string();
    files_in_creation(
        shm_dir,
        SHM_IN_CREATION_MODE,
        |name| is_own_segment(name, &prefix),
        now,
    )
    .unwrap_or_else(|e| {
        tracing::warn!(dir = %shm_dir.display(), error = %e, "could not scan for half-created shared-memory segments");
        Vec::new()
    })
}

/// The regular files (links not followed) in `dir` whose name `is_own` accepts and whose mode is
/// `mode` (an iceoryx2 file being created), with how long ago each was last written (a
/// modification time in the future, the clock stepped back, counts as zero: young).
fn files_in_creation(
    dir: &Path,
    mode: u32,
    is_own: impl Fn(&str) -> bool,
    now: SystemTime,
) -> std::io::Result<Vec<(PathBuf, Duration)>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir)?.flatten() {
        let name = entry.file_name();
        if !name.to_str().is_some_and(&is_own) {
            continue;
        }
        let path = entry.path();
        let Ok(meta) = std::fs::symlink_metadata(&path) else {
            continue;
        };
        if !meta.file_type().is_file() || meta.permissions().mode() & 0o777 != mode {
            continue;
        }
        let age = meta
            .modified()
            .ok()
            .and_then(|m| now.duration_since(m).ok())
            .unwrap_or(Duration::ZERO);
        out.push((path, age));
    }
    Ok(out)
}

/// Whether `name` is a segment of this instance: `<prefix><40 hex digits>_<anything>` (iceoryx2-cal
/// 0.10 puts the hash of the segment's type after the prefix). Another instance whose prefix
/// extends this one's (`planecal_a_b_` against `planecal_a_`) leaves no hash after it.
fn is_own_segment(name: &str, prefix: &str) -> bool {
    name.strip_prefix(prefix)
        .and_then(|rest| rest.split_at_checked(SERVICE_HASH_LEN))
        .is_some_and(|(hash, rest)| {
            is_service_hash(hash) && rest.starts_with('_') && rest.len() > 1
        })
}

/// What the scan for orphaned services found.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Orphaned {
    /// Orphaned services removed.
    pub removed: u64,
    /// Orphans too young, or not yet seen unchanged for [`ORPHAN_SETTLE`]: left alone.
    pub pending: u64,
    /// Orphans (or services that might be) that could not be checked or removed.
    pub failed: u64,
}

/// A file as it was seen: a different file at the same path (a newer generation) differs here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FileIdentity {
    dev: u64,
    ino: u64,
    mtime_s: i64,
    mtime_ns: i64,
}

impl FileIdentity {
    fn of(meta: &std::fs::Metadata) -> Self {
        Self {
            dev: meta.dev(),
            ino: meta.ino(),
            mtime_s: meta.mtime(),
            mtime_ns: meta.mtime_nsec(),
        }
    }
}

/// A service found without users, with what is needed to recheck and remove it.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Orphan {
    /// Service name (for the log).
    name: String,
    /// Its static config file.
    static_path: PathBuf,
    /// The static config as seen.
    identity: FileIdentity,
    /// Age of the static config (since last written) when seen.
    age: Duration,
    /// Its dynamic config in [`SHM_DIR`], if one exists (locked, no node in it).
    dynamic_path: Option<PathBuf>,
}

impl Orphan {
    /// Whether `other` is the same service in the same state (same files).
    fn is_same(&self, other: &Orphan) -> bool {
        self.static_path == other.static_path
            && self.identity == other.identity
            && self.dynamic_path == other.dynamic_path
    }
}

/// One scan: orphans old enough, and how many services were left alone or could not be checked.
#[derive(Debug, Default)]
struct OrphanScan {
    orphans: Vec<Orphan>,
    young: u64,
    failed: u64,
}

/// Removes this instance's services that a process killed while it dropped them left without any
/// user (see the module docs for the rule and why it never disturbs a live process). Call after
/// the dead-node cleanup, which handles every service a dead node still has a tag of.
pub(crate) fn remove_orphaned_services(root_dir: &Path, config: &Config) -> Orphaned {
    let threshold =
        STALE_CREATION_AGE.max(config.global.creation_timeout * STALE_CREATION_TIMEOUTS);
    let first = scan_orphans(root_dir, config, threshold);
    let mut found = Orphaned {
        pending: first.young,
        failed: first.failed,
        ..Orphaned::default()
    };
    if first.orphans.is_empty() {
        return found;
    }
    std::thread::sleep(ORPHAN_SETTLE);
    let second = scan_orphans(root_dir, config, threshold);
    // The second scan decides; the first only says which of its orphans have lasted.
    found = Orphaned {
        pending: second.young,
        failed: second.failed,
        ..Orphaned::default()
    };
    for orphan in second.orphans {
        if !first.orphans.iter().any(|o| o.is_same(&orphan)) {
            // New since the first look, or changed: look again at the next start.
            found.pending += 1;
            continue;
        }
        match remove_orphan(&orphan) {
            Ok(true) => found.removed += 1,
            Ok(false) => {}
            Err(e) => {
                tracing::warn!(service = %orphan.name, file = %orphan.static_path.display(), error = %e, "could not remove an orphaned service");
                found.failed += 1;
            }
        }
    }
    found
}

/// Lists this instance's finished services without users, through iceoryx2's own reading of the
/// static and dynamic configs, then checks the files and the nodes' tags.
fn scan_orphans(root_dir: &Path, config: &Config, threshold: Duration) -> OrphanScan {
    let mut scan = OrphanScan::default();
    // (service name, hash, unique service id, has a dynamic config)
    let mut unused: Vec<(String, String, u128, bool)> = vec![];
    let listed = iceoryx2::service::ipc::Service::list(config, |details| {
        let in_use = details
            .dynamic_details
            .as_ref()
            .is_some_and(|d| !d.nodes.is_empty());
        if !in_use {
            let s = &details.static_details;
            unused.push((
                s.name().to_string(),
                s.service_hash().as_str().to_owned(),
                s.unique_service_id().value(),
                details.dynamic_details.is_some(),
            ));
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        tracing::warn!(error = ?e, "could not list services for the orphaned-service cleanup");
        scan.failed += 1;
        return scan;
    }
    if unused.is_empty() {
        return scan;
    }
    let (prefix, suffix) = static_config_affixes(config);
    let now = SystemTime::now();
    let dir = services_dir(root_dir, config);
    for (name, hash, unique_id, has_dynamic) in unused {
        let file_name = format!("{prefix}{hash}{suffix}");
        // Never anything but this instance's own file name (another instance's prefix may extend
        // this one's, and a service hash is exactly 40 hex digits).
        if !is_own_static_config(&file_name, &prefix, &suffix) {
            continue;
        }
        let static_path = dir.join(&file_name);
        let Ok(meta) = std::fs::symlink_metadata(&static_path) else {
            // Gone meanwhile (removed by its dropper or another cleanup).
            continue;
        };
        if !meta.file_type().is_file() || meta.permissions().mode() & 0o777 != FINISHED_MODE {
            continue;
        }
        // Listed after the static config was seen: a creator's tag predates its static config.
        match any_node_has_service_tag(root_dir, config, &hash) {
            Ok(false) => {}
            Ok(true) => continue,
            Err(e) => {
                tracing::warn!(service = %name, error = %e, "could not list the nodes' service tags; service left alone");
                scan.failed += 1;
                continue;
            }
        }
        let dynamic_path = match find_dynamic_config(config, unique_id) {
            Ok(p) => p,
            Err(e) => {
                tracing::warn!(service = %name, error = %e, "could not look for a dynamic config; service left alone");
                scan.failed += 1;
                continue;
            }
        };
        if has_dynamic && dynamic_path.is_none() {
            // It existed a moment ago: in flux, look again later.
            scan.young += 1;
            continue;
        }
        // A modification time in the future (clock stepped back) counts as young.
        let age = meta
            .modified()
            .ok()
            .and_then(|m| now.duration_since(m).ok())
            .unwrap_or(Duration::ZERO);
        if age <= threshold {
            tracing::info!(service = %name, file = %static_path.display(), age_s = age.as_secs_f64(), "service without users, recent; left alone");
            scan.young += 1;
            continue;
        }
        scan.orphans.push(Orphan {
            name,
            static_path,
            identity: FileIdentity::of(&meta),
            age,
            dynamic_path,
        });
    }
    scan
}

/// Removes an orphan as iceoryx2 removes a service (dynamic config, then static config last);
/// returns whether its static config was removed here.
fn remove_orphan(orphan: &Orphan) -> std::io::Result<bool> {
    if let Some(dynamic) = &orphan.dynamic_path {
        // Named after this generation's unique service id: never another generation's.
        match std::fs::remove_file(dynamic) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
    }
    // Only the very file judged orphaned, not a newer generation created at the same path.
    match std::fs::symlink_metadata(&orphan.static_path) {
        Ok(meta) if FileIdentity::of(&meta) == orphan.identity => {}
        Ok(_) => return Ok(false),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(e),
    }
    match std::fs::remove_file(&orphan.static_path) {
        Ok(()) => {
            tracing::warn!(
                service = %orphan.name,
                file = %orphan.static_path.display(),
                dynamic_config = ?orphan.dynamic_path,
                age_s = orphan.age.as_secs_f64(),
                "removed a service a process killed while it dropped it left without users"
            );
            Ok(true)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(e),
    }
}

/// Whether any node directory under `<root>/nodes/` holds this instance's service tag of `hash`
/// (finished or still being created).
fn any_node_has_service_tag(root_dir: &Path, config: &Config, hash: &str) -> std::io::Result<bool> {
    let tag = format!(
        "{}{hash}{}",
        config.global.prefix, config.global.node.service_tag_suffix
    );
    let entries = match std::fs::read_dir(nodes_dir(root_dir, config)) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(e),
    };
    for entry in entries {
        let entry = entry?;
        // Node directories; the monitor files beside them are not.
        if !entry.file_type()?.is_dir() {
            continue;
        }
        match std::fs::symlink_metadata(entry.path().join(&tag)) {
            Ok(_) => return Ok(true),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
    }
    Ok(false)
}

/// The dynamic config of the service with this unique id, if it exists: iceoryx2-cal 0.10 names
/// it `<prefix><type hash>_<unique id><suffix>` in [`SHM_DIR`] (the type hash, 40 hex digits,
/// is of the dynamic config's type).
fn find_dynamic_config(config: &Config, unique_id: u128) -> std::io::Result<Option<PathBuf>> {
    let prefix = config.global.prefix.to_string();
    let suffix = config
        .global
        .service
        .dynamic_config_storage_suffix
        .to_string();
    for entry in std::fs::read_dir(SHM_DIR)? {
        let entry = entry?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if is_own_dynamic_config(name, &prefix, unique_id, &suffix) {
            return Ok(Some(entry.path()));
        }
    }
    Ok(None)
}

/// Whether `name` is `<prefix><40 hex digits>_<unique_id><suffix>`.
fn is_own_dynamic_config(name: &str, prefix: &str, unique_id: u128, suffix: &str) -> bool {
    name.strip_prefix(prefix)
        .and_then(|rest| rest.strip_suffix(suffix))
        .and_then(|rest| rest.strip_suffix(unique_id.to_string().as_str()))
        .and_then(|rest| rest.strip_suffix('_'))
        .is_some_and(is_service_hash)
}

/// Exclusive lock of this instance's stale-resource cleanup (a lock file in the root directory,
/// `<prefix>stale_cleanup.lock`); released when dropped, or by the kernel when the holder dies.
#[derive(Debug)]
pub(crate) struct CleanupLock {
    // Held, never read: the lock lives as long as the open file.
    _file: std::fs::File,
}

impl CleanupLock {
    /// Takes the lock, waiting up to [`CLEANUP_LOCK_WAIT`] for another process's cleanup; `None`
    /// if it could not (logged): the caller then skips its own removals.
    pub(crate) fn acquire(root_dir: &Path, config: &Config) -> Option<Self> {
        use std::os::unix::fs::OpenOptionsExt;
        let path = root_dir.join(format!("{}stale_cleanup.lock", config.global.prefix));
        let file = match std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .open(&path)
        {
            Ok(f) => f,
            Err(e) => {
                tracing::warn!(file = %path.display(), error = %e, "could not open the cleanup lock");
                return None;
            }
        };
        let start = Instant::now();
        loop {
            match file.try_lock() {
                Ok(()) => return Some(Self { _file: file }),
                Err(std::fs::TryLockError::WouldBlock) if start.elapsed() < CLEANUP_LOCK_WAIT => {
                    std::thread::sleep(Duration::from_millis(10));
                }
                Err(e) => {
                    tracing::warn!(file = %path.display(), error = %e, "could not take the cleanup lock; stale services left for a later start");
                    return None;
                }
            }
        }
    }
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

/// The prefix and suffix of this config's static service config file names.
fn static_config_affixes(config: &Config) -> (String, String) {
    (
        config.global.prefix.to_string(),
        config
            .global
            .service
            .static_config_storage_suffix
            .to_string(),
    )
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
    fn only_this_instances_dynamic_config_of_this_id_matches() {
        let h = "0123456789abcdef0123456789abcdef01234567";
        let ok = |name: &str| is_own_dynamic_config(name, "planecal_a_", 42, ".dynamic");
        assert!(ok(&format!("planecal_a_{h}_42.dynamic")));
        // Another id (another generation of the service, or another service).
        assert!(!ok(&format!("planecal_a_{h}_420.dynamic")));
        assert!(!ok(&format!("planecal_a_{h}_2.dynamic")));
        // Another instance whose prefix extends this one's.
        assert!(!ok(&format!("planecal_a_b_{h}_42.dynamic")));
        assert!(!ok(&format!("planecal_a_{h}_42.dynamic_x")));
        assert!(!ok(&format!("planecal_a_{h}42.dynamic")));
    }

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

    #[test]
    fn only_this_instances_segments_match() {
        let h = "0123456789abcdef0123456789abcdef01234567";
        let ok = |name: &str| is_own_segment(name, "planecal_a_");
        assert!(ok(&format!("planecal_a_{h}_node.0_10_0.global_mgmt")));
        assert!(ok(&format!("planecal_a_{h}_42.dynamic")));
        assert!(ok(&format!("planecal_a_{h}_42__mgmt.data")));
        // Another instance whose prefix extends this one's, or another prefix.
        assert!(!ok(&format!("planecal_a_b_{h}_42.dynamic")));
        assert!(!ok(&format!("planecal_b_{h}_42.dynamic")));
        // Not a segment name: no or a short hash, nothing after it.
        assert!(!ok(&format!("planecal_a_{}_42.dynamic", &h[1..])));
        assert!(!ok(&format!("planecal_a_{h}42.dynamic")));
        assert!(!ok(&format!("planecal_a_{h}_")));
        assert!(!ok("planecal_a_"));
    }

    /// Writes a segment named as iceoryx2 0.10 names the node counter, with `mode`, last written
    /// `age` ago.
    fn segment(dir: &Path, prefix: &str, mode: u32, age: Duration) -> PathBuf {
        let path = dir.join(format!(
            "{prefix}{}_node.0_10_0.global_mgmt",
            "ab".repeat(SERVICE_HASH_LEN / 2)
        ));
        std::fs::write(&path, [0u8; 16]).unwrap();
        let file = std::fs::File::options().write(true).open(&path).unwrap();
        file.set_modified(SystemTime::now() - age).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        path
    }

    #[test]
    fn only_an_old_unreadable_segment_of_this_instance_is_removed() {
        let shm = tempfile::tempdir().unwrap();
        let root = tempfile::tempdir().unwrap();
        let mut config = Config::default();
        use iceoryx2::prelude::SemanticString as _;
        config.global.prefix = iceoryx2::prelude::FileName::new(b"planecal_t_").unwrap();
        config.global.creation_timeout = super::super::CREATION_TIMEOUT;
        let old = STALE_CREATION_AGE * 2;
        let scan = || scan_unreadable_segments(shm.path(), &config, SystemTime::now());
        let run = || remove_half_created_segments_in(shm.path(), root.path(), &config);

        // Young and unreadable: listed (a live creator may be initialising it).
        let young = segment(shm.path(), "planecal_t_", 0o200, Duration::from_millis(10));
        assert!(matches!(&scan()[..], [(p, a)] if *p == young && *a < STALE_CREATION_AGE));
        std::fs::remove_file(&young).unwrap();
        // Finished (readable) however old: in use, never touched.
        for mode in [0o600, 0o666] {
            let done = segment(shm.path(), "planecal_t_", mode, old);
            assert!(scan().is_empty(), "{mode:o}");
            assert_eq!(run(), HalfCreated::default());
            assert!(done.exists());
            std::fs::remove_file(done).unwrap();
        }
        // Another instance's, old and unreadable: not ours.
        let other = segment(shm.path(), "planecal_u_", 0o200, old);
        assert!(scan().is_empty());
        // Ours, old and still unreadable: abandoned by a killed creator.
        let abandoned = segment(shm.path(), "planecal_t_", 0o200, old);
        assert_eq!(
            run(),
            HalfCreated {
                removed: 1,
                pending: 0,
                failed: 0
            }
        );
        assert!(!abandoned.exists());
        assert!(other.exists());
    }
}
