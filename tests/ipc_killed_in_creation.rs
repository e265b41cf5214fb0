//! A process SIGKILLed while it creates or drops the instance's iceoryx2 services must not block
//! every later start (issue 6).
//!
//! iceoryx2 0.10 writes a service's static config `<root>/services/<prefix><hash>.service` with
//! mode 0600, fsyncs it and then sets it to 0400; a kill in between leaves a 0600 file and nothing
//! else of that service (its dynamic config is created after the mode change), and every later
//! open fails with `HangsInCreation`. The window is one write and one fsync, far too narrow to
//! hit by a timed kill on an idle disk, so the main test reproduces the exact on-disk state: it
//! takes the real static configs a real child created (names and bytes), and puts each back the
//! way a kill leaves it — mode 0600, empty (killed in the fsync of the create) or complete (killed
//! before the mode change), old. A second test kills a child at varied moments of its creation
//! and checks the next start works either way (it reports how often the window was hit).
//!
//! A service's drop (iceoryx2 0.10 `ServiceState::drop`, last owner) deregisters the node from the
//! dynamic config (which locks it: nobody can register again), removes the node's service tag,
//! then the dynamic config, then the static config. A kill after the tag is gone leaves a finished
//! static config that no node's tag points to, so iceoryx2's dead-node cleanup never looks at it,
//! and every later open waits for a dynamic config that never comes (or is locked) and fails with
//! `HangsInCreation`. The drop test kills a real child with SIGKILL *inside* that real drop: the
//! child's tracing layer sees iceoryx2's own trace line of the step just done and raises SIGKILL,
//! so each kill point is hit every run.

// Test code: failing loudly is the point (clippy.toml allows this only inside #[test] fns).
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use planecal::ipc::{
    CameraFrameHeader, Delivery, Ipc, IpcConfig, IpcError, Role, STALE_CREATION_AGE,
};
use std::io::Write;
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant, SystemTime};

const CHILD_ROLE_ENV: &str = "PLANECAL_IPC_CHILD";
const INSTANCE_ENV: &str = "PLANECAL_IPC_INSTANCE";
const ROOT_ENV: &str = "PLANECAL_IPC_ROOT";
const OUT_ENV: &str = "PLANECAL_IPC_OUT";
/// Where in a service's drop the `drop_killed_at` child kills itself (see [`KillPoint`]).
const KILL_AT_ENV: &str = "PLANECAL_IPC_KILL_AT";

/// Upper bound for anything a child waits for; only reached when something is broken.
const CHILD_DEADLINE: Duration = Duration::from_secs(30);

/// Kills and reaps the child when the test ends, however it ends.
struct ChildGuard(Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl ChildGuard {
    /// Waits for the child to end by itself (bounded by [`CHILD_DEADLINE`]).
    fn wait_exit(&mut self) -> std::process::ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(status) = self.0.try_wait().unwrap() {
                return status;
            }
            assert!(start.elapsed() < CHILD_DEADLINE, "child did not end");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn kill9(&mut self) {
        let pid = i32::try_from(self.0.id()).unwrap();
        // SAFETY: signalling our own child, which is not reaped yet (its pid cannot be reused).
        assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
        let start = Instant::now();
        while self.0.try_wait().unwrap().is_none() {
            assert!(start.elapsed() < CHILD_DEADLINE, "child survived SIGKILL");
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

struct Fixture {
    instance: String,
    root: tempfile::TempDir,
}

impl Drop for Fixture {
    fn drop(&mut self) {
        let prefix = format!("planecal_{}_", self.instance);
        if let Ok(dir) = std::fs::read_dir("/dev/shm") {
            for e in dir.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

impl Fixture {
    fn new(tag: &str) -> Self {
        Self {
            instance: format!("k{}{}", std::process::id(), tag),
            root: tempfile::tempdir().unwrap(),
        }
    }

    fn config(&self) -> IpcConfig {
        IpcConfig::new(&self.instance)
            .with_root(self.root.path())
            .with_delivery(Delivery::Live)
    }

    fn out(&self) -> PathBuf {
        self.root.path().join("child.out")
    }

    fn services_dir(&self) -> PathBuf {
        self.root.path().join("services")
    }

    fn spawn(&self, role: &str) -> ChildGuard {
        self.spawn_env(role, &[])
    }

    fn spawn_env(&self, role: &str, env: &[(&str, &str)]) -> ChildGuard {
        let _ = std::fs::remove_file(self.out());
        let child = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "child_entry", "--nocapture", "--test-threads=1"])
            .env(CHILD_ROLE_ENV, role)
            .env(INSTANCE_ENV, &self.instance)
            .env(ROOT_ENV, self.root.path())
            .env(OUT_ENV, self.out())
            .envs(env.iter().copied())
            .spawn()
            .unwrap();
        ChildGuard(child)
    }

    /// The file whose existence tells a waiting child to go on.
    fn go_file(&self) -> PathBuf {
        self.root.path().join("go")
    }

    /// The instance's dynamic configs in shared memory (`<prefix><type hash>_<id>.dynamic`).
    fn dynamic_configs(&self) -> std::collections::BTreeSet<String> {
        let prefix = format!("planecal_{}_", self.instance);
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(&prefix) && n.ends_with(".dynamic"))
            .collect()
    }

    /// The service tags of all nodes of the instance (`nodes/<id>/<prefix><hash>.service_tag`).
    fn service_tags(&self) -> std::collections::BTreeSet<String> {
        let prefix = format!("planecal_{}_", self.instance);
        let mut tags = std::collections::BTreeSet::new();
        for node in std::fs::read_dir(self.root.path().join("nodes"))
            .into_iter()
            .flatten()
            .flatten()
        {
            for e in std::fs::read_dir(node.path())
                .into_iter()
                .flatten()
                .flatten()
            {
                let n = e.file_name().to_string_lossy().into_owned();
                if n.starts_with(&prefix) && n.ends_with(".service_tag") {
                    tags.insert(n);
                }
            }
        }
        tags
    }

    /// Sets every static config of the instance to `age` old (no process of it may be alive).
    fn age_static_configs(&self, age: Duration) -> u64 {
        let mut n = 0;
        for (name, _, _) in self.static_configs() {
            // Read-only is enough: setting the times needs ownership, not write access (0400).
            std::fs::File::open(self.services_dir().join(name))
                .unwrap()
                .set_modified(SystemTime::now() - age)
                .unwrap();
            n += 1;
        }
        n
    }

    /// The instance's node-id counter segment in shared memory (iceoryx2 0.10:
    /// `<prefix><type hash>_node.<version>.global_mgmt`), if one exists.
    fn node_counter(&self) -> Option<PathBuf> {
        let prefix = format!("planecal_{}_", self.instance);
        std::fs::read_dir("/dev/shm").ok()?.flatten().find_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            (name.starts_with(&prefix) && name.ends_with(".global_mgmt")).then(|| e.path())
        })
    }

    /// Sets the node-id counter segment to `age` old if it is still "being created" (0200, as a
    /// kill in its creation leaves it); returns how many (0 or 1).
    fn age_half_created_node_counter(&self, age: Duration) -> u64 {
        let Some(path) = self.node_counter() else {
            return 0;
        };
        if std::fs::metadata(&path).unwrap().permissions().mode() & 0o777 != 0o200 {
            return 0;
        }
        std::fs::File::options()
            .write(true)
            .open(&path)
            .unwrap()
            .set_modified(SystemTime::now() - age)
            .unwrap();
        1
    }

    fn wait_ready(&self, child: &mut ChildGuard) {
        let start = Instant::now();
        while std::fs::read_to_string(self.out())
            .unwrap_or_default()
            .trim()
            != "ready"
        {
            assert!(child.0.try_wait().unwrap().is_none(), "child died early");
            assert!(start.elapsed() < CHILD_DEADLINE, "child never got ready");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// The static service configs of this instance: (file name, bytes, mode).
    fn static_configs(&self) -> Vec<(String, Vec<u8>, u32)> {
        let prefix = format!("planecal_{}_", self.instance);
        let Ok(dir) = std::fs::read_dir(self.services_dir()) else {
            return vec![];
        };
        let mut v: Vec<_> = dir
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                (name.starts_with(&prefix) && name.ends_with(".service")).then(|| {
                    let mode = e.metadata().unwrap().permissions().mode() & 0o777;
                    (name, std::fs::read(e.path()).unwrap(), mode)
                })
            })
            .collect();
        v.sort();
        v
    }

    /// Puts a static config back the way a kill during its creation leaves it: mode 0600 with
    /// `bytes`, last modified `age` ago.
    fn plant_in_creation(&self, name: &str, bytes: &[u8], age: Duration) -> PathBuf {
        let path = self.services_dir().join(name);
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&path)
            .unwrap();
        f.write_all(bytes).unwrap();
        f.set_modified(SystemTime::now() - age).unwrap();
        assert_eq!(
            std::fs::metadata(&path).unwrap().permissions().mode() & 0o777,
            0o600
        );
        path
    }
}

/// Opens the instance and uses the camera service both ways (what the restarted process does).
fn open_and_use(config: &IpcConfig, seq: u64) -> Result<planecal::ipc::CleanupReport, IpcError> {
    let ipc = Ipc::open(config, Role::Camera)?;
    let report = ipc.cleanup_report();
    let mut publisher = ipc.camera_publisher(16)?;
    let subscriber = ipc.camera_subscriber()?;
    publisher.publish_with(16, |h, bytes| {
        *h = CameraFrameHeader {
            sequence: seq,
            width: 4,
            height: 4,
            grey_stride: 4,
            ..Default::default()
        };
        bytes.fill(7);
        Ok::<(), IpcError>(())
    })?;
    let got = subscriber.receive()?.expect("a sample was just published");
    assert_eq!(got.header().sequence, seq);
    assert_eq!(got.bytes(), &[7u8; 16]);
    Ok(report)
}

#[test]
fn node_counter_left_half_created_by_a_killed_first_node_is_removed_at_next_start() {
    let fx = Fixture::new("ctr");
    // The instance's first node creates the node-id counter: its real name and bytes.
    open_and_use(&fx.config(), 1).unwrap();
    let path = fx
        .node_counter()
        .expect("the first node created the node counter");
    let finished = std::fs::read(&path).unwrap();
    assert!(!finished.is_empty());
    let plant = |content: &[u8], age: Duration| {
        std::fs::remove_file(&path).unwrap();
        std::fs::write(&path, content).unwrap();
        std::fs::File::options()
            .write(true)
            .open(&path)
            .unwrap()
            .set_modified(SystemTime::now() - age)
            .unwrap();
        // iceoryx2-cal's "being initialised" mode: write-only.
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o200)).unwrap();
    };
    let mode = || std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;

    // What a first node SIGKILLed between the exclusive create and the chmod leaves: empty (iceoryx2
    // alone then waits forever) or sized (it fails after its creation timeout). The next start
    // waits until it is old enough to count as abandoned, removes it and works.
    let wait = Duration::from_millis(700);
    for content in [&[][..], &finished[..]] {
        plant(content, STALE_CREATION_AGE - wait);
        let start = Instant::now();
        let r = open_and_use(&fx.config(), 2)
            .unwrap_or_else(|e| panic!("{} bytes: {e}", content.len()));
        assert!(start.elapsed() >= wait / 2, "{:?}", start.elapsed());
        assert_eq!((r.half_created_removed, r.failed), (1, 0), "{r:?}");
        // A fresh, finished counter was created by that start.
        assert_ne!(mode(), 0o200);
        assert!(fx.static_configs().is_empty(), "left after a clean exit");
    }

    // A live creator finishing it while the start waits: left alone, and used.
    plant(&[], Duration::ZERO);
    let creator = {
        let (path, finished) = (path.clone(), finished.clone());
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            std::fs::write(&path, &finished).unwrap();
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        })
    };
    let r = open_and_use(&fx.config(), 3).unwrap();
    creator.join().unwrap();
    assert_eq!((r.half_created_removed, r.failed), (0, 0), "{r:?}");
    assert_eq!(mode(), 0o600);
}

#[test]
fn service_left_half_created_by_a_killed_process_is_removed_at_next_start() {
    let fx = Fixture::new("half");
    // A real child creates the services (the control event service, the camera pub-sub and its
    // event service) and is SIGKILLed: their real names and bytes.
    let mut child = fx.spawn("create_then_hang");
    fx.wait_ready(&mut child);
    let created = fx.static_configs();
    child.kill9();
    assert!(created.len() >= 3, "{created:?}");
    assert!(
        created.iter().all(|(_, b, m)| !b.is_empty() && *m == 0o400),
        "finished static configs are 0400 and non-empty"
    );
    // The dead node's own cleanup (iceoryx2) removes the finished services.
    drop(Ipc::open(&fx.config(), Role::Tool).unwrap());
    assert!(fx.static_configs().is_empty(), "{:?}", fx.static_configs());

    let old = STALE_CREATION_AGE + Duration::from_secs(2);
    let mut seq = 0;
    for (name, bytes, _) in &created {
        // Killed right after the exclusive create (empty) or after the write, before the chmod.
        for content in [&[][..], &bytes[..]] {
            seq += 1;
            let path = fx.plant_in_creation(name, content, old);
            let report = open_and_use(&fx.config(), seq)
                .unwrap_or_else(|e| panic!("{name} ({} bytes): {e}", content.len()));
            assert_eq!(report.half_created_removed, 1, "{name}: {report:?}");
            assert_eq!(report.failed, 0, "{name}: {report:?}");
            // The service is there again, created by this start, finished.
            assert!(
                !path.exists()
                    || std::fs::metadata(&path).unwrap().permissions().mode() & 0o777 == 0o400
            );
            assert!(fx.static_configs().is_empty(), "left after a clean exit");
        }
    }
}

#[test]
fn service_being_created_is_left_alone_until_it_is_old() {
    let fx = Fixture::new("young");
    let mut child = fx.spawn("create_then_hang");
    fx.wait_ready(&mut child);
    let created = fx.static_configs();
    child.kill9();
    drop(Ipc::open(&fx.config(), Role::Tool).unwrap());
    // Any one that is not the control service (which every open needs): a camera service.
    let ctl_hash = {
        // Another start with only the control service alive, kept open while listing.
        let ipc = Ipc::open(&fx.config(), Role::Tool).unwrap();
        let names = fx.static_configs();
        drop(ipc);
        assert_eq!(names.len(), 1, "only the control service: {names:?}");
        names[0].0.clone()
    };
    let (name, bytes, _) = created.iter().find(|(n, _, _)| *n != ctl_hash).unwrap();

    // Fresh (a live process may be writing it): not touched, at open after open.
    let path = fx.plant_in_creation(name, bytes, Duration::ZERO);
    for _ in 0..2 {
        let ipc = Ipc::open(&fx.config(), Role::Tool).unwrap();
        let r = ipc.cleanup_report();
        assert_eq!((r.half_created_removed, r.half_created_pending), (0, 1));
        assert_eq!(
            std::fs::metadata(&path).unwrap().permissions().mode() & 0o777,
            0o600
        );
    }
    // Just under the threshold: still left alone.
    std::fs::File::options()
        .write(true)
        .open(&path)
        .unwrap()
        .set_modified(SystemTime::now() - (STALE_CREATION_AGE - Duration::from_millis(500)))
        .unwrap();
    let r = Ipc::open(&fx.config(), Role::Tool)
        .unwrap()
        .cleanup_report();
    assert_eq!((r.half_created_removed, r.half_created_pending), (0, 1));
    assert!(path.exists());
    // Past it: removed, and the service works.
    std::fs::File::options()
        .write(true)
        .open(&path)
        .unwrap()
        .set_modified(SystemTime::now() - (STALE_CREATION_AGE + Duration::from_millis(500)))
        .unwrap();
    let r = open_and_use(&fx.config(), 1).unwrap();
    assert_eq!((r.half_created_removed, r.half_created_pending), (1, 0));
}

#[test]
fn old_services_of_a_live_process_are_never_removed() {
    let fx = Fixture::new("live");
    let mut child = fx.spawn("create_then_hang");
    fx.wait_ready(&mut child);
    let created = fx.static_configs();
    // In use for long: written long ago, each with the live node's tag and registration.
    fx.age_static_configs(STALE_CREATION_AGE * 10);
    for _ in 0..2 {
        let r = Ipc::open(&fx.config(), Role::Tool)
            .unwrap()
            .cleanup_report();
        assert_eq!(
            (r.removed, r.half_created_removed, r.orphaned_removed),
            (0, 0, 0),
            "{r:?}"
        );
        assert!(!r.has_pending(), "{r:?}");
    }
    assert_eq!(
        fx.static_configs().iter().map(|s| &s.0).collect::<Vec<_>>(),
        created.iter().map(|s| &s.0).collect::<Vec<_>>()
    );
    assert!(child.0.try_wait().unwrap().is_none(), "child died");
}

#[test]
fn another_instance_sharing_the_root_is_never_touched() {
    // Instance names where one prefix extends the other: "<x>" and "<x>_b".
    let fx = Fixture::new("share");
    let other = IpcConfig::new(&format!("{}_b", fx.instance)).with_root(fx.root.path());
    let mut child = fx.spawn("create_then_hang");
    fx.wait_ready(&mut child);
    let created = fx.static_configs();
    child.kill9();
    drop(Ipc::open(&fx.config(), Role::Tool).unwrap());
    // The other instance's copy of a half-created service, old.
    let (name, bytes, _) = &created[0];
    let hash_part = name
        .strip_prefix(&format!("planecal_{}_", fx.instance))
        .unwrap();
    let other_name = format!("planecal_{}_b_{hash_part}", fx.instance);
    let other_path = fx.plant_in_creation(&other_name, bytes, STALE_CREATION_AGE * 2);
    // And of a finished service left without users (killed in its drop), old.
    let (name, bytes, _) = &created[1];
    let hash_part = name
        .strip_prefix(&format!("planecal_{}_", fx.instance))
        .unwrap();
    let other_orphan = fx.plant_in_creation(
        &format!("planecal_{}_b_{hash_part}", fx.instance),
        bytes,
        STALE_CREATION_AGE * 2,
    );
    let mut perm = std::fs::metadata(&other_orphan).unwrap().permissions();
    perm.set_mode(0o400);
    std::fs::set_permissions(&other_orphan, perm).unwrap();
    std::fs::File::open(&other_orphan)
        .unwrap()
        .set_modified(SystemTime::now() - STALE_CREATION_AGE * 2)
        .unwrap();
    let r = open_and_use(&fx.config(), 1).unwrap();
    assert_eq!((r.half_created_removed, r.half_created_pending), (0, 0));
    assert_eq!((r.orphaned_removed, r.orphaned_pending), (0, 0));
    assert!(other_path.exists(), "another instance's file was removed");
    assert!(other_orphan.exists(), "another instance's file was removed");
    // Its own start removes them.
    let r = Ipc::open(&other, Role::Tool).unwrap().cleanup_report();
    assert_eq!(
        (r.half_created_removed, r.orphaned_removed),
        (1, 1),
        "{r:?}"
    );
    assert!(!other_path.exists());
    assert!(!other_orphan.exists());
    let prefix = format!("planecal_{}_b_", fx.instance);
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

#[test]
fn tags_a_killed_node_left_half_created_do_not_stop_its_cleanup() {
    let fx = Fixture::new("tags");
    let mut child = fx.spawn("create_then_hang");
    fx.wait_ready(&mut child);
    // The child's node directory: <root>/nodes/<node id>/.
    let node_dirs: Vec<PathBuf> = std::fs::read_dir(fx.root.path().join("nodes"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    assert_eq!(node_dirs.len(), 1, "{}", listing(fx.root.path()));
    let prefix = format!("planecal_{}_", fx.instance);
    // Killed while creating the tag of a new port, and of a new service: an empty 0600 tag, the
    // first thing iceoryx2 creates for either (the write and fsync of `create(&[])` not finished).
    let port_tag = node_dirs[0].join(format!("{prefix}314159265358979323846.port_tag"));
    let service_tag = node_dirs[0].join(format!(
        "{prefix}{}.service_tag",
        "0123456789abcdef".repeat(3).get(..40).unwrap()
    ));
    for p in [&port_tag, &service_tag] {
        std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(p)
            .unwrap();
    }
    child.kill9();
    let r = open_and_use(&fx.config(), 1).unwrap();
    assert_eq!(
        (r.removed, r.failed),
        (1, 0),
        "{r:?}\n{}",
        listing(fx.root.path())
    );
    assert_eq!(r.half_created_removed, 2, "{r:?}");
    assert!(!node_dirs[0].exists(), "{}", listing(fx.root.path()));
    let r = Ipc::open(&fx.config(), Role::Tool)
        .unwrap()
        .cleanup_report();
    assert_eq!((r.removed, r.failed, r.half_created_removed), (0, 0, 0));
}

#[test]
fn node_killed_while_it_shut_down_leaves_only_a_monitor_that_is_removed() {
    let fx = Fixture::new("mon");
    let mut child = fx.spawn("create_then_hang");
    fx.wait_ready(&mut child);
    child.kill9();
    // Its monitor files (<root>/nodes/<prefix><id>.node_monitor*), as they are after the kill.
    let nodes = fx.root.path().join("nodes");
    let monitor: Vec<(PathBuf, Vec<u8>)> = std::fs::read_dir(&nodes)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains(".node_monitor"))
        .map(|e| (e.path(), std::fs::read(e.path()).unwrap()))
        .collect();
    assert_eq!(monitor.len(), 3, "{}", listing(fx.root.path()));
    drop(Ipc::open(&fx.config(), Role::Tool).unwrap());
    // A node removes its directory before its monitor on drop: a kill in between leaves this.
    for (p, bytes) in &monitor {
        std::fs::write(p, bytes).unwrap();
    }
    let r = open_and_use(&fx.config(), 1).unwrap();
    assert_eq!(
        (r.removed, r.failed),
        (1, 0),
        "{r:?}\n{}",
        listing(fx.root.path())
    );
    assert!(monitor.iter().all(|(p, _)| !p.exists()));
    let r = Ipc::open(&fx.config(), Role::Tool)
        .unwrap()
        .cleanup_report();
    assert_eq!((r.removed, r.failed), (0, 0), "{r:?}");
}

/// Where in the drop of a service (iceoryx2 0.10 `ServiceState::drop`, last owner) a child is
/// killed, each right after the step named, recognised by iceoryx2's own trace line of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum KillPoint {
    /// Deregistered from the dynamic config (now locked), its service tag still there.
    Deregistered,
    /// The node's service tag removed; dynamic and static config left.
    TagRemoved,
    /// The dynamic config removed too; only the finished static config left.
    DynamicRemoved,
}

impl KillPoint {
    const ALL: [KillPoint; 3] = [
        KillPoint::Deregistered,
        KillPoint::TagRemoved,
        KillPoint::DynamicRemoved,
    ];

    fn name(self) -> &'static str {
        match self {
            KillPoint::Deregistered => "deregistered",
            KillPoint::TagRemoved => "tag_removed",
            KillPoint::DynamicRemoved => "dynamic_removed",
        }
    }

    fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Whether an iceoryx2 trace message reports this step done. The messages are iceoryx2 0.10's:
    /// `ServiceState::drop()` "close and remove service: ...", `File::remove()` "\"<path>\"",
    /// `SharedMemory::remove()` "\"<name>\"".
    fn matches(self, message: &str) -> bool {
        match self {
            KillPoint::Deregistered => message.starts_with("close and remove service"),
            KillPoint::TagRemoved => message.ends_with(".service_tag\""),
            KillPoint::DynamicRemoved => message.ends_with(".dynamic\""),
        }
    }
}

#[test]
fn service_whose_dropper_was_killed_does_not_block_the_next_start() {
    let mut failures = vec![];
    for (i, kill_at) in KillPoint::ALL.into_iter().enumerate() {
        let fx = Fixture::new(&format!("drop{i}"));
        let mut child = fx.spawn_env("drop_killed_at", &[(KILL_AT_ENV, kill_at.name())]);
        fx.wait_ready(&mut child);
        let statics = fx.static_configs();
        let (dynamics, tags) = (fx.dynamic_configs(), fx.service_tags());
        // Control event, camera pub-sub and camera event services, each with its dynamic config
        // and the child's tag.
        assert_eq!(
            (statics.len(), dynamics.len(), tags.len()),
            (3, 3, 3),
            "{kill_at:?}"
        );
        // The camera pub-sub service is the one the child drops first (its publisher goes first).
        let camera = statics
            .iter()
            .find(|(_, b, _)| {
                let t = String::from_utf8_lossy(b);
                t.contains("service_name = \"planecal/CameraFrame\"")
                    && t.contains("[messaging_pattern.PublishSubscribe]")
            })
            .map(|(n, _, _)| n.clone())
            .unwrap();
        let camera_tag = camera.replace(".service", ".service_tag");
        assert!(tags.contains(&camera_tag));

        std::fs::write(fx.go_file(), "").unwrap();
        let status = child.wait_exit();
        assert_eq!(
            status.signal(),
            Some(libc::SIGKILL),
            "{kill_at:?}: the child did not die at its kill point ({status:?}): {}",
            std::fs::read_to_string(fx.out()).unwrap_or_default()
        );

        // The exact state the kill left: all static configs (none removed yet), and per kill point
        // the camera service's tag and dynamic config gone or not.
        let after = fx.static_configs();
        assert_eq!(
            after.iter().map(|s| &s.0).collect::<Vec<_>>(),
            statics.iter().map(|s| &s.0).collect::<Vec<_>>(),
            "{kill_at:?}"
        );
        assert!(after.iter().all(|(_, _, m)| *m == 0o400), "{kill_at:?}");
        let tags_after = fx.service_tags();
        let dynamics_after = fx.dynamic_configs();
        let tag_gone = kill_at != KillPoint::Deregistered;
        assert_eq!(!tags_after.contains(&camera_tag), tag_gone, "{kill_at:?}");
        assert_eq!(tags_after.len(), 3 - usize::from(tag_gone), "{kill_at:?}");
        let dynamic_gone = kill_at == KillPoint::DynamicRemoved;
        assert_eq!(
            dynamics_after.len(),
            3 - usize::from(dynamic_gone),
            "{kill_at:?}"
        );

        // Left without users by the kill: no node's tag points to the camera service any more.
        let orphaned = u64::from(tag_gone);
        // A start right away (the dead node's cleanup is iceoryx2's) leaves the orphan alone: it
        // was written moments ago, and a live creator or dropper may be at work on so young a one.
        let r = Ipc::open(&fx.config(), Role::Tool)
            .unwrap()
            .cleanup_report();
        assert_eq!((r.removed, r.failed), (1, 0), "{kill_at:?}: {r:?}");
        assert_eq!(
            (r.orphaned_removed, r.orphaned_pending),
            (0, orphaned),
            "{kill_at:?}: {r:?}"
        );
        assert_eq!(r.has_pending(), tag_gone);
        assert!(
            fx.services_dir().join(&camera).exists() || !tag_gone,
            "{kill_at:?}"
        );

        // No process of the instance is alive; made old, as it is when the next start comes after
        // the supervisor's retries.
        fx.age_static_configs(STALE_CREATION_AGE + Duration::from_secs(2));
        let before = listing(fx.root.path());
        match open_and_use(&fx.config(), 1) {
            Ok(r) => {
                assert_eq!(
                    (r.orphaned_removed, r.orphaned_pending, r.failed),
                    (orphaned, 0, 0),
                    "{kill_at:?}: {r:?}"
                );
            }
            Err(e) => {
                failures.push(format!("{kill_at:?}: {e}\nleft by the kill:\n{before}"));
                continue;
            }
        }
        // Everything was removed at the clean exit of that start: nothing stale was left behind.
        assert!(
            fx.static_configs().is_empty(),
            "{kill_at:?}: {}",
            listing(fx.root.path())
        );
        assert!(fx.dynamic_configs().is_empty(), "{kill_at:?}");
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn child_killed_at_varied_moments_of_creation_or_drop_does_not_block_the_next_start() {
    let fx = Fixture::new("rand");
    let mut hit = 0;
    let (mut half_created, mut orphaned) = (0, 0);
    // Delays spread over the child's start (exec, node, services) and its create-drop loop (the
    // child reaches its first service some 10-50 ms after the spawn on the loaded 2-core VM): a
    // few land inside a creation or a drop.
    for i in 0..12u64 {
        let delay = Duration::from_micros(2_000 + i * 13_331);
        let mut child = fx.spawn("create_loop");
        std::thread::sleep(delay);
        child.kill9();
        let next = match open_and_use(&fx.config(), i) {
            Ok(r) => r,
            Err(e) => {
                // Killed inside a creation or a drop: the next start after the threshold must work.
                hit += 1;
                eprintln!("kill after {delay:?} left a half-created or orphaned service: {e}");
                // Age what it left rather than sleep STALE_CREATION_AGE (keeps the test short);
                // the threshold itself is checked in the tests above. No process of the instance
                // is alive, and that failed start removed all but what it could not.
                let aged = fx.age_static_configs(STALE_CREATION_AGE * 2)
                    + fx.age_half_created_node_counter(STALE_CREATION_AGE * 2);
                let before = listing(fx.root.path());
                let r = open_and_use(&fx.config(), i)
                    .unwrap_or_else(|e| panic!("{e}; {aged} aged; before:\n{before}"));
                assert_eq!(
                    r.half_created_removed + r.orphaned_removed,
                    aged,
                    "{r:?}\nbefore:\n{before}"
                );
                half_created += r.half_created_removed;
                orphaned += r.orphaned_removed;
                r
            }
        };
        assert_eq!(next.failed, 0, "{next:?}\n{}", listing(fx.root.path()));
        assert!(
            fx.static_configs().is_empty(),
            "{}",
            listing(fx.root.path())
        );
    }
    eprintln!(
        "{hit} of 12 kills left a half-created or orphaned service \
         ({half_created} half-created and {orphaned} orphaned removed)"
    );
}

/// Every file under `dir` with its mode and size, for failure messages.
fn listing(dir: &Path) -> String {
    let mut out = String::new();
    // Shared memory of all instances of this test binary (dynamic configs, data segments).
    let pid = format!("k{}", std::process::id());
    for e in std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
    {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.contains(&pid) {
            let m = e.metadata().unwrap();
            out += &format!(
                "{:o} {:>6} /dev/shm/{name}\n",
                m.permissions().mode() & 0o777,
                m.len()
            );
        }
    }
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let m = e.metadata().unwrap();
            if m.is_dir() {
                stack.push(e.path());
            } else {
                out += &format!(
                    "{:o} {:>6} {}\n",
                    m.permissions().mode() & 0o777,
                    m.len(),
                    e.path().display()
                );
            }
        }
    }
    out
}

// ------------------------------------------------------------ children ----

/// Entry point of the child processes: does nothing unless spawned by a test with a role.
#[test]
fn child_entry() {
    let Ok(role) = std::env::var(CHILD_ROLE_ENV) else {
        return;
    };
    let out = PathBuf::from(std::env::var(OUT_ENV).unwrap());
    let config = IpcConfig::new(&std::env::var(INSTANCE_ENV).unwrap())
        .with_root(std::env::var(ROOT_ENV).unwrap())
        .with_delivery(Delivery::Live);
    let result = match role.as_str() {
        "create_then_hang" => child_create_then_hang(&config, &out),
        "create_loop" => child_create_loop(&config),
        "drop_killed_at" => child_drop_killed_at(&config, &out),
        other => Err(format!("unknown role {other}")),
    };
    if let Err(e) = result {
        std::fs::write(&out, format!("ERR {e}")).unwrap();
        std::process::exit(2);
    }
    std::process::exit(0);
}

fn write_atomic(path: &Path, text: &str) {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).unwrap();
    std::fs::rename(&tmp, path).unwrap();
}

fn child_create_then_hang(config: &IpcConfig, out: &Path) -> Result<(), String> {
    let ipc = Ipc::open(config, Role::Solver).map_err(|e| e.to_string())?;
    let _publisher = ipc.camera_publisher(16).map_err(|e| e.to_string())?;
    let _subscriber = ipc.camera_subscriber().map_err(|e| e.to_string())?;
    write_atomic(out, "ready");
    loop {
        std::thread::sleep(Duration::from_secs(1));
    }
}

/// Opens and creates the services over and over until killed: the camera services are created and
/// dropped several times per node, so a kill lands in a service's drop about as often as in its
/// creation, and sometimes in the node's own start or end.
fn child_create_loop(config: &IpcConfig) -> Result<(), String> {
    loop {
        let ipc = Ipc::open(config, Role::Solver).map_err(|e| e.to_string())?;
        for _ in 0..8 {
            let publisher = ipc.camera_publisher(16).map_err(|e| e.to_string())?;
            let subscriber = ipc.camera_subscriber().map_err(|e| e.to_string())?;
            drop((subscriber, publisher));
        }
        drop(ipc);
    }
}

/// Creates the camera services, waits for the go file, then drops the camera publisher and its
/// services — and SIGKILLs itself inside the first service drop at the [`KillPoint`] named in
/// [`KILL_AT_ENV`]. Ends with an error if the drop finished without reaching it.
fn child_drop_killed_at(config: &IpcConfig, out: &Path) -> Result<(), String> {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use tracing_subscriber::layer::SubscriberExt;

    /// Raises SIGKILL when armed and an iceoryx2 trace message matches the kill point.
    struct KillLayer {
        at: KillPoint,
        armed: Arc<AtomicBool>,
    }
    struct Message(String);
    impl tracing::field::Visit for Message {
        fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
            if field.name() == "message" {
                self.0 = format!("{value:?}");
            }
        }
    }
    impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for KillLayer {
        fn on_event(
            &self,
            event: &tracing::Event<'_>,
            _: tracing_subscriber::layer::Context<'_, S>,
        ) {
            if !self.armed.load(Ordering::SeqCst) {
                return;
            }
            let mut m = Message(String::new());
            event.record(&mut m);
            if self.at.matches(&m.0) {
                // SAFETY: raising a signal on this process; SIGKILL ends it here, mid-drop.
                unsafe { libc::raise(libc::SIGKILL) };
            }
        }
    }

    let at = KillPoint::from_name(&std::env::var(KILL_AT_ENV).map_err(|e| e.to_string())?)
        .ok_or("unknown kill point")?;
    let armed = Arc::new(AtomicBool::new(false));
    tracing::subscriber::set_global_default(tracing_subscriber::registry().with(KillLayer {
        at,
        armed: armed.clone(),
    }))
    .map_err(|e| e.to_string())?;
    // iceoryx2 forwards only messages at or above its own level to tracing.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Trace);

    let ipc = Ipc::open(config, Role::Solver).map_err(|e| e.to_string())?;
    let publisher = ipc.camera_publisher(16).map_err(|e| e.to_string())?;
    write_atomic(out, "ready");
    let go = out.with_file_name("go");
    let start = Instant::now();
    while !go.exists() {
        if start.elapsed() > CHILD_DEADLINE {
            return Err("no go".into());
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    armed.store(true, Ordering::SeqCst);
    drop(publisher);
    drop(ipc);
    Err(format!("dropped everything without reaching {at:?}"))
}

#[test]
fn dynamic_config_left_half_created_by_a_killed_creator_does_not_hang_the_next_start() {
    let fx = Fixture::new("dyn");
    for sized in [false, true] {
        // A real child creates its services and is SIGKILLed; one of its dynamic configs is then
        // put back as a creator killed between the exclusive create and the chmod leaves it:
        // write-only, empty (before the ftruncate: iceoryx2 alone then waits forever, in the dead
        // node's cleanup) or sized.
        let mut child = fx.spawn("create_then_hang");
        fx.wait_ready(&mut child);
        child.kill9();
        let name = fx.dynamic_configs().into_iter().next().unwrap();
        let path = Path::new("/dev/shm").join(&name);
        let bytes = if sized {
            std::fs::read(&path).unwrap()
        } else {
            vec![]
        };
        std::fs::remove_file(&path).unwrap();
        std::fs::write(&path, &bytes).unwrap();
        let wait = Duration::from_millis(500);
        std::fs::File::options()
            .write(true)
            .open(&path)
            .unwrap()
            .set_modified(SystemTime::now() - STALE_CREATION_AGE + wait)
            .unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o200)).unwrap();

        // The next start waits until it counts as abandoned, removes it, and iceoryx2 cleans the
        // dead node with everything else it had. Run on a thread: a hang fails the test.
        let (tx, rx) = std::sync::mpsc::channel();
        let config = fx.config();
        let start = Instant::now();
        std::thread::spawn(move || {
            let _ = tx.send(open_and_use(&config, 1).map_err(|e| e.to_string()));
        });
        let r = rx
            .recv_timeout(STALE_CREATION_AGE * 3)
            .unwrap_or_else(|_| panic!("sized {sized}: the start hangs"))
            .unwrap_or_else(|e| panic!("sized {sized}: {e}"));
        assert!(start.elapsed() >= wait / 2, "{:?}", start.elapsed());
        assert_eq!(
            (r.removed, r.failed, r.half_created_removed),
            (1, 0, 1),
            "sized {sized}: {r:?}"
        );
        assert!(!path.exists(), "sized {sized}");
        // Nothing of the killed child is left after that start's clean exit.
        assert!(
            fx.static_configs().is_empty() && fx.dynamic_configs().is_empty(),
            "sized {sized}: {}",
            listing(fx.root.path())
        );
    }
}
