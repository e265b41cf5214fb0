//! Multi-process tests of `planecal::ipc`: real processes (this test binary re-spawned with a child
//! role), real shared memory, each test on its own instance prefix and root directory.

// Test code: failing loudly is the point (clippy.toml allows this only inside #[test] fns).
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use planecal::ipc::{
    CameraFrameHeader, Delivery, Flow, Ipc, IpcConfig, IpcError, RunEnd, WireMessage, Woken,
};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

const CHILD_ROLE_ENV: &str = "PLANECAL_IPC_CHILD";
const INSTANCE_ENV: &str = "PLANECAL_IPC_INSTANCE";
const ROOT_ENV: &str = "PLANECAL_IPC_ROOT";
const OUT_ENV: &str = "PLANECAL_IPC_OUT";
const SEED_ENV: &str = "PLANECAL_IPC_SEED";

/// 3072 × 2048 grey: a 6 MB frame, plus a small native plane to exercise the split.
const FRAME_W: u32 = 3072;
const FRAME_H: u32 = 2048;
const NATIVE_LEN: usize = 4096;
const FRAMES_6MB: u64 = 12;

/// Upper bound for anything a child waits for; only reached when something is broken.
const CHILD_DEADLINE: Duration = Duration::from_secs(30);

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct TestStatus {
    coverage: [f64; 6],
    next_pose: String,
    accepted: u32,
}

impl WireMessage for TestStatus {
    const SCHEMA_VERSION: u32 = 1;
}

fn status(i: u32) -> TestStatus {
    TestStatus {
        coverage: [0.1 * f64::from(i); 6],
        next_pose: format!("tilt the board left, pose {i}"),
        accepted: i,
    }
}

/// Kills and reaps the child when the test ends, however it ends.
struct ChildGuard(Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl ChildGuard {
    fn wait_exit(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(s) = self.0.try_wait().unwrap() {
                return s;
            }
            assert!(
                start.elapsed() < timeout,
                "child did not exit within {timeout:?}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn signal(&self, sig: i32) {
        let pid = i32::try_from(self.0.id()).unwrap();
        // SAFETY: plain kill(2) on our own child's pid.
        assert_eq!(unsafe { libc::kill(pid, sig) }, 0);
    }
}

struct Fixture {
    instance: String,
    root: tempfile::TempDir,
}

impl Drop for Fixture {
    fn drop(&mut self) {
        remove_shm_of(&self.instance);
    }
}

/// iceoryx2 keeps a 16-byte global management segment per prefix in /dev/shm after the last node
/// is gone; a test's instance name is unique per run, so remove what the run left.
fn remove_shm_of(instance: &str) {
    let prefix = format!("planecal_{instance}_");
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

impl Fixture {
    fn new(tag: &str) -> Self {
        Self {
            instance: format!("t{}{}", std::process::id(), tag),
            root: tempfile::tempdir().unwrap(),
        }
    }

    fn config(&self, delivery: Delivery) -> IpcConfig {
        IpcConfig::new(&self.instance)
            .with_root(self.root.path())
            .with_delivery(delivery)
    }

    fn out(&self) -> PathBuf {
        self.root.path().join("child.out")
    }

    fn spawn(&self, role: &str, seed: u64) -> ChildGuard {
        self.spawn_to(role, seed, &self.out())
    }

    fn spawn_to(&self, role: &str, seed: u64, out: &Path) -> ChildGuard {
        let _ = std::fs::remove_file(out);
        let child = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "child_entry", "--nocapture", "--test-threads=1"])
            .env(CHILD_ROLE_ENV, role)
            .env(INSTANCE_ENV, &self.instance)
            .env(ROOT_ENV, self.root.path())
            .env(OUT_ENV, out)
            .env(SEED_ENV, seed.to_string())
            .spawn()
            .unwrap();
        ChildGuard(child)
    }

    fn child_output(&self) -> String {
        std::fs::read_to_string(self.out()).unwrap_or_default()
    }
}

/// Deterministic frame content: every byte depends on seed, frame and position (splitmix64).
fn fill_frame(seed: u64, seq: u64, bytes: &mut [u8]) {
    let mut chunks = bytes.chunks_exact_mut(8);
    let mut k = 0u64;
    for c in &mut chunks {
        c.copy_from_slice(&mix(seed, seq, k).to_le_bytes());
        k += 1;
    }
    let tail = mix(seed, seq, k).to_le_bytes();
    let rem = chunks.into_remainder();
    let n = rem.len();
    rem.copy_from_slice(&tail[..n]);
}

fn mix(seed: u64, seq: u64, k: u64) -> u64 {
    let mut z =
        seed ^ seq.wrapping_mul(0xD6E8_FEB8_6659_FD93) ^ k.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn frame_header(seq: u64) -> CameraFrameHeader {
    CameraFrameHeader {
        capture_time_ns: 1_700_000_000_000_000_000 + seq * 33_333_333,
        sequence: seq,
        native_len: NATIVE_LEN as u64,
        width: FRAME_W,
        height: FRAME_H,
        grey_stride: FRAME_W,
        native_format: u32::from_le_bytes(*b"YUYV"),
        native_stride: 0,
        flags: 0,
    }
}

fn frame_len() -> usize {
    (FRAME_W * FRAME_H) as usize + NATIVE_LEN
}

fn wait_for_subscriber(count: impl Fn() -> usize, child: &mut ChildGuard) {
    let start = Instant::now();
    while count() == 0 {
        assert!(
            child.0.try_wait().unwrap().is_none(),
            "child exited before subscribing"
        );
        assert!(start.elapsed() < CHILD_DEADLINE, "child never subscribed");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn cpu_time() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid out-pointer; CLOCK_PROCESS_CPUTIME_ID is always available on Linux.
    assert_eq!(
        unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) },
        0
    );
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// Removes the instances' shared-memory leftovers when dropped; declare it before the `Ipc`s.
struct ShmCleanup(Vec<String>);

impl Drop for ShmCleanup {
    fn drop(&mut self) {
        for i in &self.0 {
            remove_shm_of(i);
        }
    }
}

// ---------------------------------------------------------------- tests ----

#[test]
fn six_mb_frames_cross_processes_byte_exact_and_lossless() {
    let fx = Fixture::new("big");
    for seed in [0x5eed_0001u64, 0xfeed_beef_cafe] {
        let ipc = Ipc::open(&fx.config(Delivery::Lossless), planecal::ipc::Role::Camera).unwrap();
        let mut publisher = ipc.camera_publisher(frame_len()).unwrap();
        let mut child = fx.spawn("check_frames", seed);
        wait_for_subscriber(|| publisher.subscriber_count(), &mut child);
        for seq in 0..FRAMES_6MB {
            publisher
                .publish_with(frame_len(), |h, bytes| {
                    *h = frame_header(seq);
                    fill_frame(seed, seq, bytes);
                    Ok::<(), IpcError>(())
                })
                .unwrap();
        }
        let status = child.wait_exit(CHILD_DEADLINE);
        let out = fx.child_output();
        assert!(status.success(), "child failed: {out}");
        // Lossless with a 4-deep queue and 12 frames: every frame arrived, in order, intact.
        let expected: Vec<String> = (0..FRAMES_6MB).map(|s| s.to_string()).collect();
        assert_eq!(out.trim(), format!("ok {}", expected.join(",")));
    }
}

#[test]
fn waitset_blocks_without_spinning_and_sigterm_stops_gracefully() {
    let fx = Fixture::new("cpu");
    let ipc = Ipc::open(&fx.config(Delivery::Live), planecal::ipc::Role::Camera).unwrap();
    let mut publisher = ipc.camera_publisher(64).unwrap();
    let mut child = fx.spawn("idle_subscriber", 0);
    wait_for_subscriber(|| publisher.subscriber_count(), &mut child);
    const EVENTS: u64 = 5;
    for seq in 0..EVENTS {
        // Long gaps: a spinning subscriber would burn CPU through them.
        std::thread::sleep(Duration::from_millis(200));
        publisher
            .publish_with(64, |h, bytes| {
                *h = CameraFrameHeader {
                    sequence: seq,
                    width: 8,
                    height: 8,
                    grey_stride: 8,
                    ..Default::default()
                };
                bytes.fill(seq as u8);
                Ok::<(), IpcError>(())
            })
            .unwrap();
    }
    std::thread::sleep(Duration::from_millis(200));
    child.signal(libc::SIGTERM);
    let status = child.wait_exit(CHILD_DEADLINE);
    let out = fx.child_output();
    assert!(
        status.success(),
        "child did not stop gracefully: {status:?} {out}"
    );
    let fields: Vec<&str> = out.split_whitespace().collect();
    assert_eq!(fields.first(), Some(&"stopped"), "{out}");
    assert_eq!(
        fields.get(1),
        Some(&"0,1,2,3,4"),
        "every event woke the child: {out}"
    );
    eprintln!("idle subscriber: {out}");
    let cpu_ns: u64 = fields[2].parse().unwrap();
    let wall_ns: u64 = fields[3].parse().unwrap();
    assert!(wall_ns > 1_000_000_000, "{out}");
    // A blocked process uses well under 1 % of its wall time; a spinning one, even starved on a
    // loaded 2-core machine, gets tens of percent.
    assert!(
        cpu_ns * 20 < wall_ns,
        "subscriber used {cpu_ns} ns CPU in {wall_ns} ns waiting: it spins"
    );
}

#[test]
fn late_joiner_gets_only_the_latest_status() {
    let fx = Fixture::new("late");
    let ipc = Ipc::open(&fx.config(Delivery::Live), planecal::ipc::Role::Solver).unwrap();
    let mut publisher = ipc.status_publisher::<TestStatus>().unwrap();
    for i in 1..=3 {
        publisher.publish(&status(i)).unwrap();
    }
    assert_eq!(publisher.subscriber_count(), 0);
    let mut child = fx.spawn("late_status", 0);
    // The solver's housekeeping tick.
    let start = Instant::now();
    while child.0.try_wait().unwrap().is_none() {
        publisher.serve_late_joiners().unwrap();
        assert!(start.elapsed() < CHILD_DEADLINE);
        std::thread::sleep(Duration::from_millis(10));
    }
    let status3 = serde_json::to_string(&status(3)).unwrap();
    let out = fx.child_output();
    // History 1: exactly the third status (sequence 2), nothing older, nothing repeated.
    assert_eq!(out.trim(), format!("got 2 {status3}"));
}

#[test]
fn two_instances_side_by_side_do_not_see_each_other() {
    // Same root directory, different instance names: only the prefix separates them.
    let root = tempfile::tempdir().unwrap();
    let pid = std::process::id();
    let cfg = |name: &str| IpcConfig::new(&format!("t{pid}{name}")).with_root(root.path());
    // Declared first, so dropped last, after every node of the two instances is gone.
    let _cleanup = ShmCleanup(vec![format!("t{pid}iso_a"), format!("t{pid}iso_b")]);
    let a = Ipc::open(&cfg("iso_a"), planecal::ipc::Role::Camera).unwrap();
    let b = Ipc::open(&cfg("iso_b"), planecal::ipc::Role::Camera).unwrap();
    let mut pub_a = a.camera_publisher(16).unwrap();
    let mut pub_b = b.camera_publisher(16).unwrap();
    let sub_a = a.camera_subscriber().unwrap();
    let sub_b = b.camera_subscriber().unwrap();
    let obs_b = b.observation_subscriber::<TestStatus>().unwrap();
    let mut obs_a = a.observation_publisher::<TestStatus>().unwrap();
    // Each publisher sees only its own instance's subscriber (max_publishers is 1 per instance,
    // so creating both at all already shows the services are distinct).
    assert_eq!(pub_a.subscriber_count(), 1);
    assert_eq!(pub_b.subscriber_count(), 1);
    let send = |p: &mut planecal::ipc::CameraPublisher, value: u8| {
        p.publish_with(16, |h, bytes| {
            *h = CameraFrameHeader {
                sequence: u64::from(value),
                width: 4,
                height: 4,
                grey_stride: 4,
                ..Default::default()
            };
            bytes.fill(value);
            Ok::<(), IpcError>(())
        })
        .unwrap();
    };
    send(&mut pub_a, 0xAA);
    send(&mut pub_a, 0xAB);
    send(&mut pub_b, 0xBB);
    obs_a.publish(&status(7)).unwrap();
    let drain = |s: &planecal::ipc::CameraSubscriber| {
        let mut got = Vec::new();
        while let Some(x) = s.receive().unwrap() {
            got.push(x.bytes().to_vec());
        }
        got
    };
    assert_eq!(drain(&sub_a), vec![vec![0xAA; 16], vec![0xAB; 16]]);
    assert_eq!(drain(&sub_b), vec![vec![0xBB; 16]]);
    assert!(
        obs_b.receive().unwrap().is_none(),
        "instance b saw a's observation"
    );
}

#[test]
fn sigkilled_publisher_is_cleaned_at_next_start_and_service_recreated() {
    let fx = Fixture::new("kill");
    let mut child = fx.spawn("publish_then_hang", 0);
    let start = Instant::now();
    while fx.child_output().trim() != "ready" {
        assert!(child.0.try_wait().unwrap().is_none(), "child died early");
        assert!(start.elapsed() < CHILD_DEADLINE, "child never got ready");
        std::thread::sleep(Duration::from_millis(10));
    }
    child.signal(libc::SIGKILL);
    let status = child.wait_exit(CHILD_DEADLINE);
    assert!(!status.success());

    // The restarted process: cleans the dead node, then takes over the publisher slot (the camera
    // service allows one publisher, so without the cleanup this creation fails).
    let ipc = Ipc::open(&fx.config(Delivery::Live), planecal::ipc::Role::Camera).unwrap();
    assert_eq!(
        ipc.cleanup_report().removed,
        1,
        "{:?}",
        ipc.cleanup_report()
    );
    assert_eq!(ipc.cleanup_report().failed, 0);
    let mut publisher = ipc.camera_publisher(16).unwrap();
    let subscriber = ipc.camera_subscriber().unwrap();
    publisher
        .publish_with(16, |h, bytes| {
            *h = CameraFrameHeader {
                sequence: 99,
                width: 4,
                height: 4,
                grey_stride: 4,
                ..Default::default()
            };
            bytes.fill(9);
            Ok::<(), IpcError>(())
        })
        .unwrap();
    let got = subscriber.receive().unwrap().unwrap();
    assert_eq!(got.header().sequence, 99);
    assert_eq!(got.bytes(), &[9u8; 16]);
    // A second start finds nothing left to clean.
    drop((got, subscriber, publisher, ipc));
    let again = Ipc::open(&fx.config(Delivery::Live), planecal::ipc::Role::Camera).unwrap();
    assert_eq!(again.cleanup_report().removed, 0);
}

#[test]
fn publisher_rejects_a_header_that_does_not_describe_the_slice() {
    let fx = Fixture::new("bad");
    let ipc = Ipc::open(&fx.config(Delivery::Live), planecal::ipc::Role::Camera).unwrap();
    let mut publisher = ipc.camera_publisher(64).unwrap();
    let subscriber = ipc.camera_subscriber().unwrap();
    let r = publisher.publish_with(64, |h, bytes| {
        *h = CameraFrameHeader {
            width: 8,
            height: 7, // 56 bytes, not 64
            grey_stride: 8,
            ..Default::default()
        };
        bytes.fill(0);
        Ok::<(), IpcError>(())
    });
    assert!(matches!(r, Err(IpcError::Malformed { .. })), "{r:?}");
    let r = publisher.publish_with(64, |_, _| {
        Err(IpcError::Malformed {
            service: "driver",
            detail: "conversion failed".into(),
        })
    });
    assert!(r.is_err());
    assert!(
        subscriber.receive().unwrap().is_none(),
        "nothing may be sent"
    );
    assert_eq!(publisher.sent(), 0);
}

fn wait_for_file(path: &Path, text: &str, child: &mut ChildGuard) {
    let start = Instant::now();
    while std::fs::read_to_string(path).unwrap_or_default().trim() != text {
        assert!(child.0.try_wait().unwrap().is_none(), "child died early");
        assert!(
            start.elapsed() < CHILD_DEADLINE,
            "child never wrote {text:?}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn camera_killed_mid_run_and_restarted_reaches_the_running_detector() {
    let fx = Fixture::new("restart");
    let dir = fx.root.path();
    let (sub_out, p1_out, p2_out) = (dir.join("sub.out"), dir.join("p1.out"), dir.join("p2.out"));
    let mut detector = fx.spawn_to("counting_subscriber", 0, &sub_out);
    wait_for_file(&sub_out, "subscribed", &mut detector);

    let mut camera1 = fx.spawn_to("looping_publisher", 1, &p1_out);
    wait_for_file(&p1_out, "ready removed=0", &mut camera1);
    std::thread::sleep(Duration::from_millis(150));
    camera1.signal(libc::SIGKILL);
    assert!(!camera1.wait_exit(CHILD_DEADLINE).success());

    // The restarted camera cleans its dead predecessor and takes the single publisher slot.
    let mut camera2 = fx.spawn_to("looping_publisher", 2, &p2_out);
    wait_for_file(&p2_out, "ready removed=1", &mut camera2);
    std::thread::sleep(Duration::from_millis(150));
    detector.signal(libc::SIGTERM);
    let status = detector.wait_exit(CHILD_DEADLINE);
    let out = std::fs::read_to_string(&sub_out).unwrap();
    assert!(status.success(), "{out}");
    let counts: Vec<u64> = out
        .trim()
        .strip_prefix("generations ")
        .unwrap_or_else(|| panic!("{out}"))
        .split(',')
        .map(|c| c.parse().unwrap())
        .collect();
    assert_eq!(counts.len(), 3, "{out}");
    assert!(counts[1] > 0, "no frames from the first camera: {out}");
    assert!(counts[2] > 0, "no frames from the restarted camera: {out}");
    assert_eq!(counts[0], 0, "frames of an unknown generation: {out}");
}

// ------------------------------------------------------------ children ----

/// Entry point of the child processes: does nothing unless spawned by a test with a role.
#[test]
fn child_entry() {
    let Ok(role) = std::env::var(CHILD_ROLE_ENV) else {
        return;
    };
    let out = PathBuf::from(std::env::var(OUT_ENV).unwrap());
    let result = run_child(&role);
    match result {
        Ok(text) => {
            write_atomic(&out, &text);
            std::process::exit(0);
        }
        Err(e) => {
            write_atomic(&out, &format!("ERR {e}"));
            std::process::exit(2);
        }
    }
}

fn write_atomic(path: &Path, text: &str) {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).unwrap();
    std::fs::rename(&tmp, path).unwrap();
}

fn child_config(delivery: Delivery) -> IpcConfig {
    IpcConfig::new(&std::env::var(INSTANCE_ENV).unwrap())
        .with_root(std::env::var(ROOT_ENV).unwrap())
        .with_delivery(delivery)
}

fn run_child(role: &str) -> Result<String, String> {
    let seed: u64 = std::env::var(SEED_ENV).unwrap().parse().unwrap();
    match role {
        "check_frames" => child_check_frames(seed).map_err(|e| e.to_string()),
        "idle_subscriber" => child_idle_subscriber().map_err(|e| e.to_string()),
        "late_status" => child_late_status(),
        "publish_then_hang" => child_publish_then_hang().map_err(|e| e.to_string()),
        "counting_subscriber" => child_counting_subscriber().map_err(|e| e.to_string()),
        "looping_publisher" => child_looping_publisher(seed).map_err(|e| e.to_string()),
        other => Err(format!("unknown role {other}")),
    }
}

fn child_check_frames(seed: u64) -> Result<String, IpcError> {
    let ipc = Ipc::open(
        &child_config(Delivery::Lossless),
        planecal::ipc::Role::Detector,
    )?;
    let sub = ipc.camera_subscriber()?;
    let waiter = ipc.waiter()?;
    let mut seqs = Vec::new();
    let mut problem: Option<String> = None;
    let mut expected = vec![0u8; frame_len()];
    let start = Instant::now();
    waiter.run(&[&sub], Some(Duration::from_millis(200)), |_| {
        loop {
            match sub.receive() {
                Ok(Some(sample)) => {
                    let h = *sample.header();
                    let seq = h.sequence;
                    if h != frame_header(seq) {
                        problem = Some(format!("header of frame {seq} differs: {h:?}"));
                        return Flow::Stop;
                    }
                    fill_frame(seed, seq, &mut expected);
                    let (grey, native) = match sample.planes() {
                        Ok(p) => p,
                        Err(e) => {
                            problem = Some(e.to_string());
                            return Flow::Stop;
                        }
                    };
                    if grey.len() != (FRAME_W * FRAME_H) as usize
                        || native.len() != NATIVE_LEN
                        || sample.bytes() != expected.as_slice()
                    {
                        problem = Some(format!("content of frame {seq} differs"));
                        return Flow::Stop;
                    }
                    seqs.push(seq);
                }
                Ok(None) => break,
                Err(e) => {
                    problem = Some(e.to_string());
                    return Flow::Stop;
                }
            }
        }
        if seqs.len() as u64 == FRAMES_6MB || start.elapsed() > CHILD_DEADLINE {
            Flow::Stop
        } else {
            Flow::Continue
        }
    })?;
    if let Some(p) = problem {
        return Err(IpcError::Malformed {
            service: "test",
            detail: p,
        });
    }
    let list: Vec<String> = seqs.iter().map(|s| s.to_string()).collect();
    Ok(format!("ok {}", list.join(",")))
}

fn child_idle_subscriber() -> Result<String, IpcError> {
    let ipc = Ipc::open(&child_config(Delivery::Live), planecal::ipc::Role::Detector)?;
    let sub = ipc.camera_subscriber()?;
    let waiter = ipc.waiter()?;
    let mut seqs = Vec::new();
    let cpu0 = cpu_time();
    let t0 = Instant::now();
    let end = waiter.run(&[&sub], None, |woken| {
        if let Woken::Ready(0) = woken {
            while let Ok(Some(s)) = sub.receive() {
                seqs.push(s.header().sequence.to_string());
            }
        }
        if t0.elapsed() > CHILD_DEADLINE {
            Flow::Stop
        } else {
            Flow::Continue
        }
    })?;
    let cpu = cpu_time() - cpu0;
    let wall = t0.elapsed();
    if end != RunEnd::StopRequested || !waiter.stop_flag().is_set() || ipc.keep_running() {
        return Err(IpcError::Wait {
            detail: format!("run ended with {end:?}, stop flag not set"),
        });
    }
    Ok(format!(
        "stopped {} {} {}",
        seqs.join(","),
        cpu.as_nanos(),
        wall.as_nanos()
    ))
}

fn child_late_status() -> Result<String, String> {
    let ipc = Ipc::open(&child_config(Delivery::Live), planecal::ipc::Role::Tool)
        .map_err(|e| e.to_string())?;
    let sub = ipc
        .status_subscriber::<TestStatus>()
        .map_err(|e| e.to_string())?;
    let waiter = ipc.waiter().map_err(|e| e.to_string())?;
    let mut got = Vec::new();
    let mut first_at: Option<Instant> = None;
    let start = Instant::now();
    waiter
        .run(&[&sub], Some(Duration::from_millis(50)), |_| {
            while let Ok(Some(m)) = sub.receive() {
                got.push(format!(
                    "{} {}",
                    m.sequence,
                    serde_json::to_string(&m.value).unwrap_or_default()
                ));
                first_at.get_or_insert_with(Instant::now);
            }
            // After the first status, linger to catch any extra (older) one.
            let lingered = first_at.is_some_and(|t| t.elapsed() > Duration::from_millis(300));
            if lingered || start.elapsed() > CHILD_DEADLINE {
                Flow::Stop
            } else {
                Flow::Continue
            }
        })
        .map_err(|e| e.to_string())?;
    Ok(format!("got {}", got.join(" | ")))
}

fn child_publish_then_hang() -> Result<String, IpcError> {
    let ipc = Ipc::open(&child_config(Delivery::Live), planecal::ipc::Role::Camera)?;
    let mut publisher = ipc.camera_publisher(16)?;
    let _sub = ipc.camera_subscriber()?;
    publisher.publish_with(16, |h, bytes| {
        *h = CameraFrameHeader {
            width: 4,
            height: 4,
            grey_stride: 4,
            ..Default::default()
        };
        bytes.fill(1);
        Ok::<(), IpcError>(())
    })?;
    write_atomic(&PathBuf::from(std::env::var(OUT_ENV).unwrap()), "ready");
    std::thread::sleep(CHILD_DEADLINE);
    Ok("not killed".into())
}

/// Counts frames per publisher generation (carried in `capture_time_ns`) until SIGTERM.
fn child_counting_subscriber() -> Result<String, IpcError> {
    let ipc = Ipc::open(&child_config(Delivery::Live), planecal::ipc::Role::Detector)?;
    let sub = ipc.camera_subscriber()?;
    let waiter = ipc.waiter()?;
    write_atomic(
        &PathBuf::from(std::env::var(OUT_ENV).unwrap()),
        "subscribed",
    );
    let mut counts = [0u64; 3];
    let start = Instant::now();
    let mut error = None;
    waiter.run(&[&sub], None, |_| {
        loop {
            match sub.receive() {
                Ok(Some(s)) => {
                    let g = usize::try_from(s.header().capture_time_ns).unwrap_or(0);
                    counts[if g < 3 { g } else { 0 }] += 1;
                }
                Ok(None) => break,
                Err(e) => {
                    error = Some(e);
                    return Flow::Stop;
                }
            }
        }
        if start.elapsed() > CHILD_DEADLINE {
            Flow::Stop
        } else {
            Flow::Continue
        }
    })?;
    if let Some(e) = error {
        return Err(e);
    }
    let c: Vec<String> = counts.iter().map(|c| c.to_string()).collect();
    Ok(format!("generations {}", c.join(",")))
}

/// Publishes a small frame every 5 ms, tagged with its generation, until killed.
fn child_looping_publisher(generation: u64) -> Result<String, IpcError> {
    let ipc = Ipc::open(&child_config(Delivery::Live), planecal::ipc::Role::Camera)?;
    let removed = ipc.cleanup_report().removed;
    let mut publisher = ipc.camera_publisher(16)?;
    let out = PathBuf::from(std::env::var(OUT_ENV).unwrap());
    let start = Instant::now();
    let mut seq = 0u64;
    while start.elapsed() < CHILD_DEADLINE && ipc.keep_running() {
        publisher.publish_with(16, |h, bytes| {
            *h = CameraFrameHeader {
                capture_time_ns: generation,
                sequence: seq,
                width: 4,
                height: 4,
                grey_stride: 4,
                ..Default::default()
            };
            bytes.fill(generation as u8);
            Ok::<(), IpcError>(())
        })?;
        if seq == 3 {
            write_atomic(&out, &format!("ready removed={removed}"));
        }
        seq += 1;
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok("not killed".into())
}
