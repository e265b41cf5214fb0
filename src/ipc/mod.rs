//! Inter-process communication of the four processes over iceoryx2 0.10 (zero-copy shared memory).
//! This is the only module that touches iceoryx2; nothing of it leaks out of the public API.
//!
//! # Services
//!
//! | service | from → to | payload |
//! | --- | --- | --- |
//! | `CameraFrame` | camera → detector | [`CameraFrameHeader`] + byte slice sized exactly for the frame |
//! | `LidarScan` | lidar → detector | [`LidarScanHeader`] + byte slice sized exactly for the scan |
//! | `Observation` | detector → solver | [`ObservationHeader`] + postcard-encoded [`WireMessage`] |
//! | `Status` | solver → anyone | [`StatusHeader`] + postcard-encoded [`WireMessage`], history 1 |
//! | `Control` | supervisor → all | event only: stop |
//!
//! Each data service has an event service of the same name: a publisher notifies after every send,
//! and a [`Waiter`] blocks on the listeners of any number of subscriptions (an iceoryx2 `WaitSet`,
//! i.e. epoll) — no process polls.
//!
//! # Isolation and configuration
//!
//! The iceoryx2 config is built here in code from [`IpcConfig`], never looked up in the working
//! directory or the user's home. Every file and shared-memory object of an instance carries the
//! prefix `planecal_<instance>_` and lives under the instance's root directory, so two instances (or
//! two tests) on one machine never see each other.
//!
//! # Delivery
//!
//! [`Delivery::Live`]: a slow subscriber loses the oldest samples, the newest wins (a live sensor
//! must never be stalled by the detector). [`Delivery::Lossless`]: for replay "as fast as possible";
//! a publisher waits until the subscriber has room, up to [`LOSSLESS_DELIVERY_TIMEOUT`], then fails
//! with [`IpcError::DeliveryTimeout`] rather than dropping silently. All processes of an instance
//! must use the same mode (the service refuses to open otherwise).
//!
//! # Lifecycle
//!
//! [`Ipc::open`] removes the stale resources of dead processes of the same instance (a process
//! killed with SIGKILL leaves its shared memory behind; one killed while it created a service leaves
//! that service "being created", which is removed once older than [`STALE_CREATION_AGE`]; one
//! killed while it dropped a service leaves it without users, removed under the same age rule once
//! seen unchanged over [`ORPHAN_SETTLE`]), installs the SIGTERM/SIGINT handling, and
//! creates the node. A termination request ends [`Waiter::run`] and sets the [`StopFlag`] that the
//! process main loop checks.

mod bench;
mod channel;
mod payload;
mod stale;
mod wait;

pub use bench::{HopBenchmark, HopStats, bench_hop};
pub use channel::{
    CameraPublisher, CameraSubscriber, LidarPublisher, LidarSubscriber, MessagePublisher,
    MessageSubscriber, ReceivedMessage, SlicePublisher, SliceSample, SliceSubscriber,
};
pub use payload::{
    CODEC_POSTCARD, CameraFrameHeader, FLAG_END_OF_STREAM, LidarScanHeader, LidarScanView,
    LidarScanViewMut, MessageHeader, ObservationHeader, PAYLOAD_ALIGNMENT_BYTES, SliceHeader,
    StatusHeader, WireMessage,
};
pub use wait::{
    CONTROL_SERVICE, Flow, RunEnd, SIGNAL_CHECK_INTERVAL, StopSender, Waiter, WakeSource, Woken,
};

use iceoryx2::config::Config;
use iceoryx2::node::{NodeView, NodeWaitFailure};
use iceoryx2::prelude::{
    CallbackProgression, FileName, Node, NodeBuilder, NodeName, NodeState, Path, SemanticString,
    ipc,
};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The iceoryx2 service flavour: inter-process, single-threaded ports (cheaper than the thread-safe
/// flavour; each process owns its ports on one thread).
type Svc = ipc::Service;

/// Root directory of the node and service files in production (systemd `RuntimeDirectory=planecal`).
pub const DEFAULT_ROOT_DIR: &str = "/run/planecal";

/// Default of how long a lossless publisher waits for a full subscriber before it gives up. A
/// healthy detector takes tens of milliseconds per frame; ten seconds means it is stuck or dead.
pub const LOSSLESS_DELIVERY_TIMEOUT: Duration = Duration::from_secs(10);

/// Longest instance name: it becomes part of shared-memory object names, whose length is limited.
pub const MAX_INSTANCE_NAME_LEN: usize = 32;

/// What a caller can act on when IPC fails.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The instance name cannot be used as part of a file name.
    #[error(
        "invalid IPC instance name {name:?}: expected 1–{MAX_INSTANCE_NAME_LEN} characters of [A-Za-z0-9_-]"
    )]
    InvalidInstance {
        /// The rejected name.
        name: String,
    },
    /// The root directory is unusable.
    #[error("IPC root directory {path}: {detail}")]
    RootDir {
        /// The directory.
        path: PathBuf,
        /// What is wrong with it.
        detail: String,
    },
    /// The iceoryx2 node could not be created.
    #[error("creating the iceoryx2 node for role {role}: {detail}")]
    Node {
        /// The process role.
        role: &'static str,
        /// The iceoryx2 failure.
        detail: String,
    },
    /// A service could not be opened or created — typically because a process of a different
    /// build (another payload version) or another delivery mode already runs the instance.
    #[error("opening service {service}: {detail}")]
    ServiceOpen {
        /// The service.
        service: &'static str,
        /// The iceoryx2 failure.
        detail: String,
    },
    /// A publisher, subscriber, notifier or listener could not be created (e.g. too many).
    #[error("creating a port of service {service}: {detail}")]
    Port {
        /// The service.
        service: &'static str,
        /// The iceoryx2 failure.
        detail: String,
    },
    /// No sample memory could be loaned (all in use, or larger than the segment allows).
    #[error("loaning {len} bytes on service {service}: {detail}")]
    Loan {
        /// The service.
        service: &'static str,
        /// Requested slice length in bytes.
        len: usize,
        /// The iceoryx2 failure.
        detail: String,
    },
    /// A sample could not be sent or its event not notified.
    #[error("sending on service {service}: {detail}")]
    Send {
        /// The service.
        service: &'static str,
        /// The iceoryx2 failure.
        detail: String,
    },
    /// Lossless delivery gave up: a subscriber did not make room in time (or a stop was requested
    /// while waiting). The sample was not delivered to that subscriber.
    #[error(
        "sending on service {service}: a subscriber did not take a sample within {timeout:?} (lossless delivery)"
    )]
    DeliveryTimeout {
        /// The service.
        service: &'static str,
        /// The time waited.
        timeout: Duration,
    },
    /// A sample could not be received.
    #[error("receiving on service {service}: {detail}")]
    Receive {
        /// The service.
        service: &'static str,
        /// The iceoryx2 failure.
        detail: String,
    },
    /// A received sample (from another process: untrusted) does not match its header, or a
    /// publisher's header does not match the slice it wrote.
    #[error("malformed sample on service {service}: {detail}")]
    Malformed {
        /// The service.
        service: &'static str,
        /// What does not match.
        detail: String,
    },
    /// A message could not be encoded or decoded.
    #[error("{op} a message of service {service}: {detail}")]
    Codec {
        /// "encoding" or "decoding".
        op: &'static str,
        /// The service.
        service: &'static str,
        /// The codec failure.
        detail: String,
    },
    /// Waiting on the WaitSet failed.
    #[error("waiting for events: {detail}")]
    Wait {
        /// The iceoryx2 failure.
        detail: String,
    },
}

/// The role of a process; names its iceoryx2 node (visible in `iox2 node list`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Camera driver (V4L2 or frame replay).
    Camera,
    /// LiDAR driver (Ouster UDP or pcap replay).
    Lidar,
    /// Board detector.
    Detector,
    /// Extrinsic solver.
    Solver,
    /// `planecal status` and other short-lived tools.
    Tool,
    /// `planecal run`, which starts and stops the others.
    Supervisor,
}

impl Role {
    /// The node name.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Camera => "planecal-camera",
            Role::Lidar => "planecal-lidar",
            Role::Detector => "planecal-detector",
            Role::Solver => "planecal-solver",
            Role::Tool => "planecal-tool",
            Role::Supervisor => "planecal-supervisor",
        }
    }
}

/// How samples are delivered when a subscriber falls behind. See the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Newest wins: the oldest unread sample is overwritten.
    Live,
    /// Nothing is dropped: the publisher waits for room (bounded by [`IpcConfig::lossless_timeout`]).
    Lossless,
}

/// Settings of one IPC instance.
///
/// The instance name is what separates instances: shared-memory objects live in `/dev/shm`
/// whatever the root directory, named with the prefix `planecal_<instance>_`. Two instances on one
/// machine need different names; a different root alone is not enough.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcConfig {
    /// Instance name; part of every resource name (`planecal_<instance>_`).
    pub instance: String,
    /// Directory for node and service files; created if missing.
    pub root_dir: PathBuf,
    /// Delivery mode shared by all processes of the instance.
    pub delivery: Delivery,
    /// How long a lossless publisher waits for a full subscriber ([`LOSSLESS_DELIVERY_TIMEOUT`]).
    pub lossless_timeout: Duration,
}

impl IpcConfig {
    /// Production settings for an instance: root [`DEFAULT_ROOT_DIR`], live delivery.
    pub fn new(instance: &str) -> Self {
        Self {
            instance: instance.to_owned(),
            root_dir: PathBuf::from(DEFAULT_ROOT_DIR),
            delivery: Delivery::Live,
            lossless_timeout: LOSSLESS_DELIVERY_TIMEOUT,
        }
    }

    /// The same with another root directory (tests: a temporary directory).
    pub fn with_root(mut self, root_dir: impl Into<PathBuf>) -> Self {
        self.root_dir = root_dir.into();
        self
    }

    /// The same with another delivery mode.
    pub fn with_delivery(mut self, delivery: Delivery) -> Self {
        self.delivery = delivery;
        self
    }

    /// The same with another lossless delivery timeout.
    pub fn with_lossless_timeout(mut self, timeout: Duration) -> Self {
        self.lossless_timeout = timeout;
        self
    }

    /// The resource-name prefix of this instance.
    pub fn prefix(&self) -> String {
        format!("planecal_{}_", self.instance)
    }

    fn validate(&self) -> Result<(), IpcError> {
        let ok = !self.instance.is_empty()
            && self.instance.len() <= MAX_INSTANCE_NAME_LEN
            && self
                .instance
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        if ok {
            Ok(())
        } else {
            Err(IpcError::InvalidInstance {
                name: self.instance.clone(),
            })
        }
    }

    /// Builds the explicit iceoryx2 config of this instance.
    fn iceoryx2_config(&self) -> Result<Config, IpcError> {
        self.validate()?;
        let root_err = |detail: String| IpcError::RootDir {
            path: self.root_dir.clone(),
            detail,
        };
        let root = self
            .root_dir
            .to_str()
            .ok_or_else(|| root_err("not valid UTF-8".into()))?;
        if !self.root_dir.is_absolute() {
            return Err(root_err("must be an absolute path".into()));
        }
        // iceoryx2 joins entries onto the root as a directory path.
        let root = if root.ends_with('/') {
            root.to_owned()
        } else {
            format!("{root}/")
        };
        let mut config = Config::default();
        config.global.set_root_path(
            &Path::new(root.as_bytes())
                .map_err(|e| root_err(format!("rejected by iceoryx2: {e:?}")))?,
        );
        config.global.prefix =
            FileName::new(self.prefix().as_bytes()).map_err(|_| IpcError::InvalidInstance {
                name: self.instance.clone(),
            })?;
        // Dead-node cleanup is done explicitly in `Ipc::open` (and reported). iceoryx2's automatic
        // variants fall back to the global config — found by a working-directory lookup — for a
        // dead node whose details are unreadable, which this module never allows.
        config.global.creation_timeout = CREATION_TIMEOUT;
        config.global.node.cleanup_dead_nodes_on_creation = false;
        config.global.node.cleanup_dead_nodes_on_destruction = false;
        config.global.service.cleanup_dead_nodes_on_open = false;
        Ok(config)
    }
}

/// How long an open waits for another process to finish creating a service (iceoryx2's
/// `creation_timeout`, set explicitly so the stale-creation threshold below follows it).
pub const CREATION_TIMEOUT: Duration = Duration::from_secs(1);

/// Age after which [`Ipc::open`] removes a service still "being created" as abandoned by a killed
/// process: several [`CREATION_TIMEOUT`]s, so a live creator is never disturbed.
pub const STALE_CREATION_AGE: Duration = stale::STALE_CREATION_AGE;

/// How long [`Ipc::open`] watches a service found without users before it removes it: a live
/// process dropping the service is done long before, one killed in the drop never is.
pub const ORPHAN_SETTLE: Duration = stale::ORPHAN_SETTLE;

/// Stop request shared between the signal handling, the control event and the process main loop.
/// Sticky: once set it stays set (iceoryx2 reports a signal only once).
#[derive(Debug, Clone, Default)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    /// Whether a stop was requested.
    pub fn is_set(&self) -> bool {
        self.0.load(Ordering::Acquire)
    }

    /// Requests a stop.
    pub fn set(&self) {
        self.0.store(true, Ordering::Release);
    }
}

/// Outcome of the stale-resource cleanup at start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Dead nodes of the instance whose resources were removed.
    pub removed: u64,
    /// Dead nodes that could not be removed (permissions, unreadable details); their resources stay.
    pub failed: u64,
    /// Resources a killed process left half-created that were removed: service static configs and
    /// shared-memory segments (the node-id counter, dynamic configs) still "being created" for
    /// longer than [`STALE_CREATION_AGE`], and a dead node's unfinished service and port tags.
    pub half_created_removed: u64,
    /// Services still being created but not yet old enough to count as abandoned: left alone, since
    /// a live process may be creating them. A caller that needs them gone retries later.
    pub half_created_pending: u64,
    /// Services a process killed while it dropped them left without users (a finished static
    /// config with no dynamic config, or a locked one with no node in it, and no node's tag),
    /// written more than [`STALE_CREATION_AGE`] ago and unchanged over [`ORPHAN_SETTLE`]: removed.
    pub orphaned_removed: u64,
    /// Such services not yet old or settled enough (or the cleanup lock was busy): left alone. A
    /// caller that needs them gone retries later.
    pub orphaned_pending: u64,
}

impl CleanupReport {
    /// Whether something stale was left alone for now and a later start may remove it (see
    /// [`CleanupReport::half_created_pending`] and [`CleanupReport::orphaned_pending`]).
    pub fn has_pending(&self) -> bool {
        self.half_created_pending > 0 || self.orphaned_pending > 0
    }
}

/// One process's connection to an IPC instance. Not `Send`: iceoryx2's single-threaded port
/// flavour is used (cheaper); a thread that needs IPC opens its own.
#[derive(Debug)]
pub struct Ipc {
    // Field order is drop order: ports before the node that owns them.
    control: iceoryx2::port::listener::Listener<Svc>,
    _control_service: iceoryx2::service::port_factory::event::PortFactory<Svc>,
    node: Node<Svc>,
    config: IpcConfig,
    role: Role,
    stop: StopFlag,
    cleanup: CleanupReport,
}

impl Ipc {
    /// Connects a process to an instance: cleans the stale resources of dead processes, installs
    /// SIGTERM/SIGINT handling and creates the node.
    pub fn open(config: &IpcConfig, role: Role) -> Result<Self, IpcError> {
        let ice = config.iceoryx2_config()?;
        std::fs::create_dir_all(&config.root_dir).map_err(|e| IpcError::RootDir {
            path: config.root_dir.clone(),
            detail: e.to_string(),
        })?;
        // First the shared-memory segments a killed process left half-created: iceoryx2's
        // dead-node cleanup and node creation would wait on them, on an empty one forever.
        let segments = stale::remove_half_created_segments(&config.root_dir, &ice);
        let mut cleanup = remove_dead_nodes(&config.root_dir, &ice);
        cleanup.half_created_removed += segments.removed;
        cleanup.half_created_pending += segments.pending;
        cleanup.failed += segments.failed;
        // After the dead-node cleanup (which handles every service a dead node still has a tag
        // of): what iceoryx2 cannot remove itself, a static config left "being created" by a
        // killed process, and a service left without users by a process killed while dropping it.
        // Serialised between the processes of the instance (see `stale`).
        if let Some(_lock) = stale::CleanupLock::acquire(&config.root_dir, &ice) {
            let half = stale::remove_half_created_services(
                &config.root_dir,
                &ice,
                std::time::SystemTime::now(),
            );
            cleanup.half_created_removed += half.removed;
            cleanup.half_created_pending += half.pending;
            cleanup.failed += half.failed;
            let orphaned = stale::remove_orphaned_services(&config.root_dir, &ice);
            cleanup.orphaned_removed = orphaned.removed;
            cleanup.orphaned_pending = orphaned.pending;
            cleanup.failed += orphaned.failed;
        } else {
            // Another start holds it for far too long (stopped?): leave it all for a later start.
            cleanup.orphaned_pending += 1;
        }
        let name = NodeName::new(role.as_str()).map_err(|e| IpcError::Node {
            role: role.as_str(),
            detail: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&ice)
            .create::<Svc>()
            .map_err(|e| IpcError::Node {
                role: role.as_str(),
                detail: e.to_string(),
            })?;
        let control_service = wait::control_service(&node)?;
        let control = wait::control_listener(&control_service)?;
        let ipc = Self {
            control,
            _control_service: control_service,
            node,
            config: config.clone(),
            role,
            stop: StopFlag::default(),
            cleanup,
        };
        // iceoryx2 installs its SIGTERM/SIGINT handler on first use; do it now so a signal that
        // arrives before the first wait is caught instead of killing the process mid-write.
        ipc.poll_signals();
        tracing::info!(
            instance = %config.instance,
            role = role.as_str(),
            removed_dead_nodes = cleanup.removed,
            removed_half_created = cleanup.half_created_removed,
            removed_orphaned = cleanup.orphaned_removed,
            "ipc open"
        );
        Ok(ipc)
    }

    /// The instance settings.
    pub fn config(&self) -> &IpcConfig {
        &self.config
    }

    /// This process's role.
    pub fn role(&self) -> Role {
        self.role
    }

    /// What the cleanup at start removed.
    pub fn cleanup_report(&self) -> CleanupReport {
        self.cleanup
    }

    /// The stop flag (set by SIGTERM/SIGINT or a control stop event).
    pub fn stop_flag(&self) -> StopFlag {
        self.stop.clone()
    }

    /// Checks for a pending termination signal or control stop request without blocking; returns
    /// whether the process should go on. For loops that block elsewhere (a driver's `read` with a
    /// timeout) rather than in a [`Waiter`].
    pub fn keep_running(&self) -> bool {
        self.poll_signals();
        if wait::stop_requested(&self.control) {
            self.stop.set();
        }
        !self.stop.is_set()
    }

    fn poll_signals(&self) {
        match self.node.wait(Duration::ZERO) {
            Ok(()) => {}
            Err(NodeWaitFailure::TerminationRequest | NodeWaitFailure::Interrupt) => {
                self.stop.set()
            }
        }
    }

    pub(crate) fn node(&self) -> &Node<Svc> {
        &self.node
    }
}

/// Removes the resources of dead nodes of this instance (same root and prefix).
fn remove_dead_nodes(root_dir: &std::path::Path, config: &Config) -> CleanupReport {
    let mut report = CleanupReport::default();
    let listed = Node::<Svc>::list(config, |state| {
        if let NodeState::Dead(dead) = state {
            let id = *dead.id();
            // Tags it was killed while creating would make iceoryx2's cleanup of it fail.
            report.half_created_removed +=
                stale::remove_half_created_tags(root_dir, config, id.value());
            if dead.details().is_none() {
                // Without its details iceoryx2 would clean with the global config; skip instead,
                // unless only its monitor is left (killed while it shut down).
                if stale::remove_orphaned_monitor(root_dir, config, id.value()) {
                    report.removed += 1;
                } else {
                    tracing::warn!(node = %id, "dead node without readable details; not cleaned");
                    report.failed += 1;
                }
            } else {
                match dead.blocking_remove_stale_resources(config.global.creation_timeout) {
                    Ok(()) => {
                        tracing::info!(node = %id, "removed stale resources of a dead process");
                        report.removed += 1;
                    }
                    Err(e) => {
                        tracing::warn!(node = %id, error = ?e, "could not remove stale resources");
                        report.failed += 1;
                    }
                }
            }
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        tracing::warn!(error = ?e, "could not list nodes for stale-resource cleanup");
    }
    report
}

/// Host time now, ns since the unix epoch (0 if the clock is before 1970).
pub(crate) fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instance_names_are_checked() {
        for bad in ["", "a/b", "a b", "x".repeat(33).as_str(), "ä"] {
            assert!(
                matches!(
                    IpcConfig::new(bad).iceoryx2_config(),
                    Err(IpcError::InvalidInstance { .. })
                ),
                "{bad:?}"
            );
        }
        let c = IpcConfig::new("veh-01_a").iceoryx2_config().unwrap();
        assert_eq!(c.global.prefix.as_bytes(), b"planecal_veh-01_a_");
        assert_eq!(c.global.root_path().as_bytes(), b"/run/planecal/");
    }

    #[test]
    fn relative_root_is_rejected() {
        let c = IpcConfig::new("x").with_root("rel/dir");
        assert!(matches!(c.iceoryx2_config(), Err(IpcError::RootDir { .. })));
    }
}
