//! `planecal status` as the technician runs it, against a real publisher in another process: this
//! test binary re-spawned as the solver's stand-in, publishing `planecal::status::Status` on the
//! status service of its own instance prefix and root. The status tool (the real binary) must print
//! exactly what was published, follow a stream of statuses until Ctrl-C, and say clearly that no
//! daemon runs when none does.

// Test code: failing loudly is the point (clippy.toml allows this only inside #[test] fns).
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use planecal::ipc::{Delivery, Flow, Ipc, IpcConfig, Role, Woken};
use planecal::solve::Axis;
use planecal::status::{AxisProgress, Phase, RejectCount, ResultSummary, Status};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const CHILD_ROLE_ENV: &str = "PLANECAL_STATUS_TEST_CHILD";
const INSTANCE_ENV: &str = "PLANECAL_STATUS_TEST_INSTANCE";
const ROOT_ENV: &str = "PLANECAL_STATUS_TEST_ROOT";
const READY_ENV: &str = "PLANECAL_STATUS_TEST_READY";
const SEED_ENV: &str = "PLANECAL_STATUS_TEST_SEED";

/// Upper bound for anything awaited; reached only when something is broken.
const DEADLINE: Duration = Duration::from_secs(30);
/// The publisher's housekeeping tick (serving late joiners, and the next status when streaming).
const PUBLISH_TICK: Duration = Duration::from_millis(50);

/// A status whose every field depends on `seed` and `k`, so a mix-up of two shows.
fn status_for(instance: &str, seed: u64, k: u32) -> Status {
    let phases = [
        Phase::Starting,
        Phase::Collecting,
        Phase::Solving,
        Phase::Solved,
        Phase::Refused,
        Phase::BootChecking,
        Phase::Verified,
        Phase::Recalibrated,
        Phase::GaveUp,
        Phase::Failed,
    ];
    let s = seed as u32;
    let axes = Axis::ALL
        .iter()
        .map(|a| {
            let rot = a.index() < 3;
            let target = if rot { 0.1 } else { 3.0 };
            let i = a.index() as u32;
            AxisProgress {
                axis: a.name().to_owned(),
                sigma: (!(s + k + i).is_multiple_of(4))
                    .then(|| target * (0.5 + f64::from((s * 7 + k * 3 + i) % 9) * 0.25)),
                target,
                unit: if rot { "deg" } else { "mm" }.to_owned(),
            }
        })
        .collect();
    Status {
        instance: instance.to_owned(),
        phase: phases[((s + k) % 10) as usize].clone(),
        time_ns: 1_772_445_631_000_000_000 + u64::from(k) * 500_000_000 + seed,
        observations_seen: 10 + k * 2 + s % 5,
        accepted: k,
        rejected: vec![RejectCount {
            reason: "near duplicate".into(),
            count: k / 2 + s % 3,
        }],
        axes,
        separated_normals: [k % 4, 3],
        weak: vec![Axis::TranslationZ.name().to_owned()],
        next_pose: format!(
            "tilt the board to the left, about {} degrees",
            10 + (s + k) % 30
        ),
        message: format!("seed {seed} status {k}"),
        result: (k % 3 == 2).then(|| ResultSummary {
            path: "/var/lib/planecal/extrinsic.json".into(),
            sigma_rotation_deg: [0.05, 0.06, 0.07 + f64::from(k) * 1e-3],
            sigma_translation_mm: [1.0, 2.0, 2.5],
            observations: k,
            drift_mm_deg: k.is_multiple_of(2).then_some([4.5, 0.2]),
        }),
    }
}

/// The publisher child: `once` publishes status 0 and then only serves late joiners; `stream`
/// publishes status k on the k-th tick. Runs until SIGTERM.
#[test]
fn child_entry() {
    let Ok(role) = std::env::var(CHILD_ROLE_ENV) else {
        return;
    };
    let instance = std::env::var(INSTANCE_ENV).unwrap();
    let root = PathBuf::from(std::env::var(ROOT_ENV).unwrap());
    let seed: u64 = std::env::var(SEED_ENV).unwrap().parse().unwrap();
    let ready = PathBuf::from(std::env::var(READY_ENV).unwrap());
    let cfg = IpcConfig::new(&instance)
        .with_root(&root)
        .with_delivery(Delivery::Live);
    let ipc = Ipc::open(&cfg, Role::Solver).unwrap();
    let mut publisher = ipc.status_publisher::<Status>().unwrap();
    publisher.publish(&status_for(&instance, seed, 0)).unwrap();
    std::fs::write(&ready, "ready").unwrap();
    let mut k = 0;
    let waiter = ipc.waiter().unwrap();
    waiter
        .run(&[], Some(PUBLISH_TICK), |w| {
            if w == Woken::Tick {
                if role == "stream" {
                    k += 1;
                    publisher.publish(&status_for(&instance, seed, k)).unwrap();
                }
                publisher.serve_late_joiners().unwrap();
            }
            Flow::Continue
        })
        .unwrap();
}

/// Stops (SIGTERM, then SIGKILL) and reaps a child however the test ends.
struct ChildGuard(Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            self.signal(libc::SIGTERM);
            let start = Instant::now();
            while matches!(self.0.try_wait(), Ok(None)) && start.elapsed() < Duration::from_secs(3)
            {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl ChildGuard {
    fn signal(&self, sig: i32) {
        let pid = i32::try_from(self.0.id()).unwrap();
        // SAFETY: plain kill(2) on our own child's pid.
        unsafe { libc::kill(pid, sig) };
    }

    fn wait_exit(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(s) = self.0.try_wait().unwrap() {
                return s;
            }
            assert!(start.elapsed() < timeout, "did not exit within {timeout:?}");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// One instance: its name, an iceoryx2 root outside /tmp (the config refuses /tmp, see
/// `config.rs`; /dev/shm is short enough for the unix-socket path limit wherever the checkout is),
/// and a config file naming both.
struct Fixture {
    instance: String,
    root: tempfile::TempDir,
    files: tempfile::TempDir,
}

impl Drop for Fixture {
    fn drop(&mut self) {
        // iceoryx2 leaves a small management segment per prefix in /dev/shm after the last node.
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
        let fx = Self {
            instance: format!("s{}{tag}", std::process::id()),
            root: tempfile::Builder::new()
                .prefix("pcst")
                .tempdir_in("/dev/shm")
                .unwrap(),
            files: tempfile::tempdir().unwrap(),
        };
        std::fs::write(
            fx.config(),
            format!(
                "[ipc]\ninstance = \"{}\"\nroot_dir = \"{}\"\n",
                fx.instance,
                fx.root.path().display()
            ),
        )
        .unwrap();
        fx
    }

    fn config(&self) -> PathBuf {
        self.files.path().join("planecal.toml")
    }

    fn spawn_publisher(&self, role: &str, seed: u64) -> ChildGuard {
        let ready = self.files.path().join(format!("ready-{role}-{seed}"));
        let _ = std::fs::remove_file(&ready);
        let child = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "child_entry", "--nocapture", "--test-threads=1"])
            .env(CHILD_ROLE_ENV, role)
            .env(INSTANCE_ENV, &self.instance)
            .env(ROOT_ENV, self.root.path())
            .env(READY_ENV, &ready)
            .env(SEED_ENV, seed.to_string())
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let mut guard = ChildGuard(child);
        let start = Instant::now();
        while !ready.exists() {
            assert!(
                guard.0.try_wait().unwrap().is_none(),
                "publisher exited before publishing"
            );
            assert!(start.elapsed() < DEADLINE, "publisher never became ready");
            std::thread::sleep(Duration::from_millis(5));
        }
        guard
    }

    fn status_command(&self, extra: &[&str]) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_planecal"));
        c.arg("status")
            .args(extra)
            .arg("--config")
            .arg(self.config());
        c
    }
}

fn run(mut c: Command) -> (Output, Duration) {
    let start = Instant::now();
    let out = c.output().unwrap();
    (out, start.elapsed())
}

#[test]
fn status_prints_exactly_the_published_status_as_json_and_as_text() {
    let fx = Fixture::new("once");
    for seed in [3u64, 8, 1_000_003] {
        let expected = status_for(&fx.instance, seed, 0);
        // A fresh publisher per invocation: the solver's `serve_late_joiners` counts subscribers,
        // so a second tool joining before the publisher's tick noticed the first one leave would
        // not be served (see the report); each run here is a first join.
        let publisher = fx.spawn_publisher("once", seed);
        let (out, _) = run(fx.status_command(&["--json"]));
        let stdout = String::from_utf8(out.stdout).unwrap();
        assert!(
            out.status.success(),
            "{:?}: {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        let lines: Vec<&str> = stdout.lines().collect();
        assert_eq!(lines.len(), 1, "one JSON object: {stdout}");
        let got: Status = serde_json::from_str(lines[0]).unwrap();
        assert_eq!(got, expected);
        drop(publisher);

        let publisher = fx.spawn_publisher("once", seed);
        let (out, _) = run(fx.status_command(&[]));
        assert!(
            out.status.success(),
            "{:?}: {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(
            String::from_utf8(out.stdout).unwrap(),
            expected.render_human()
        );
        drop(publisher);
    }
}

#[test]
fn follow_prints_each_new_status_until_ctrl_c() {
    let fx = Fixture::new("follow");
    let seed = 11;
    let _publisher = fx.spawn_publisher("stream", seed);
    for json in [true, false] {
        let mut c = fx.status_command(if json {
            &["--follow", "--json"]
        } else {
            &["--follow"]
        });
        let mut follower = ChildGuard(c.stdout(Stdio::piped()).spawn().unwrap());
        let mut lines = BufReader::new(follower.0.stdout.take().unwrap()).lines();
        let mut last_k: Option<u32> = None;
        for _ in 0..5 {
            let line = lines.next().unwrap().unwrap();
            // Not a terminal: plain lines, no escape codes.
            assert!(!line.contains('\x1b'), "{line:?}");
            let k = if json {
                let got: Status = serde_json::from_str(&line).unwrap();
                assert_eq!(got, status_for(&fx.instance, seed, got.accepted));
                got.accepted
            } else {
                // The line of the status it names (its message says which one it is).
                let k: u32 = line
                    .rsplit_once(&format!("seed {seed} status "))
                    .unwrap()
                    .1
                    .split(|c: char| !c.is_ascii_digit())
                    .next()
                    .unwrap()
                    .parse()
                    .unwrap();
                assert_eq!(line, status_for(&fx.instance, seed, k).render_line());
                k
            };
            // Newer each time, never a repeat.
            assert!(last_k.is_none_or(|l| k > l), "{k} after {last_k:?}");
            last_k = Some(k);
        }
        follower.signal(libc::SIGINT);
        let exit = follower.wait_exit(DEADLINE);
        assert!(exit.success(), "Ctrl-C is a normal end: {exit:?}");
    }
}

#[test]
fn no_daemon_is_one_clear_line_and_a_nonzero_exit_within_a_bounded_wait() {
    let fx = Fixture::new("none");
    let expect = format!("no planecal daemon (instance {}) is running", fx.instance);
    // The root exists (a daemon ran once) but nothing publishes; then a root that never existed.
    let gone = Fixture::new("gone");
    let gone_root = gone.root.path().to_path_buf();
    std::fs::remove_dir_all(&gone_root).unwrap();
    for (config, instance_line) in [
        (fx.config(), expect.clone()),
        (
            gone.config(),
            format!("no planecal daemon (instance {}) is running", gone.instance),
        ),
    ] {
        // The three modes at once (each waits the full no-daemon time).
        let start = Instant::now();
        let runs: Vec<_> = [&[][..], &["--json"], &["--follow"]]
            .into_iter()
            .map(|args| {
                let child = Command::new(env!("CARGO_BIN_EXE_planecal"))
                    .arg("status")
                    .args(args)
                    .arg("--config")
                    .arg(&config)
                    .stdout(Stdio::piped())
                    .stderr(Stdio::piped())
                    .spawn()
                    .unwrap();
                (args, child)
            })
            .collect();
        for (args, child) in runs {
            let out = child.wait_with_output().unwrap();
            let stderr = String::from_utf8(out.stderr).unwrap();
            assert_eq!(out.status.code(), Some(3), "{args:?}: {stderr}");
            assert!(out.stdout.is_empty());
            assert_eq!(stderr.lines().count(), 1, "{stderr}");
            assert!(stderr.contains(&instance_line), "{stderr}");
        }
        let took = start.elapsed();
        assert!(took < Duration::from_secs(15), "took {took:?}");
    }
    assert!(!Path::new(&gone_root).exists());
}
