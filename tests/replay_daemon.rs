//! `planecal replay`: the four processes on simulated recordings give what `calibrate` gives (the
//! same decision for every observation in the same order, the same extrinsic and covariance), also
//! after kill -9 of the detector or the solver mid-run; bad recordings are refused naming the file
//! and write nothing; two instances side by side do not interfere.
//!
//! The recordings are small (640×400 frames, 32 beams, few holds) with every simulator option
//! given explicitly, and the assertions compare with `calibrate` on the same recording rather than
//! with a particular accuracy, so fixes elsewhere in the pipeline do not break them.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod common;
use common::a3_board as board;
use common::child_pid;

use planecal::output::extrinsic::read_extrinsic;
use planecal::output::obslog::{ObsLog, Record};
use planecal::pipeline::{CalibrateOptions, CalibrationReport, SolverOutcome, calibrate};
use planecal::sim::recording::{Settings, simulate};
use planecal::solve::coverage::Decision;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

const META_32: &str = include_str!("../config/ouster/os1-32_v2.1.1_1024x10.json");
const EXE: &str = env!("CARGO_BIN_EXE_planecal");

fn settings(seed: u64, holds: usize) -> Settings {
    Settings {
        seed,
        holds,
        fps: 10.0,
        size: [640, 400],
        person: false,
        clutter: false,
        lidar_window_s: Some(0.3),
        range_sigma_m: 0.01,
        image_noise: 2.0,
        ..Settings::default()
    }
}

/// A simulated recording and what `calibrate` makes of it, shared by the tests of this binary.
struct Case {
    _dir: tempfile::TempDir,
    rec: PathBuf,
    report: CalibrationReport,
}

fn make_case(seed: u64, holds: usize) -> Case {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    simulate(&settings(seed, holds), META_32, "os1-32", &board(), &rec).unwrap();
    let report = calibrate(&rec, &CalibrateOptions::default()).unwrap();
    Case {
        _dir: dir,
        rec,
        report,
    }
}

fn case() -> &'static Case {
    static CASE: OnceLock<Case> = OnceLock::new();
    CASE.get_or_init(|| make_case(11, 7))
}

fn second_case() -> &'static Case {
    static CASE: OnceLock<Case> = OnceLock::new();
    CASE.get_or_init(|| make_case(23, 5))
}

fn exit_of(report: &CalibrationReport) -> i32 {
    match report.outcome {
        SolverOutcome::Solved(_) => 0,
        SolverOutcome::Refused(_) => 2,
    }
}

fn unique(tag: &str) -> String {
    format!("t{}{tag}", std::process::id())
}

/// Removes what iceoryx2 leaves in /dev/shm for an instance.
struct Shm(String);
impl Drop for Shm {
    fn drop(&mut self) {
        let prefix = format!("planecal_{}_", self.0);
        if let Ok(dir) = std::fs::read_dir("/dev/shm") {
            for e in dir.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

fn replay_cmd(rec: &Path, out: &Path, instance: &str, root: &Path) -> Command {
    let mut c = Command::new(EXE);
    c.arg("replay")
        .arg(rec)
        .arg("--out")
        .arg(out)
        .arg("--instance")
        .arg(instance)
        .arg("--ipc-root")
        .arg(root);
    c
}

fn run_replay(rec: &Path, out: &Path, tag: &str) -> Output {
    let instance = unique(tag);
    let _shm = Shm(instance.clone());
    let root = tempfile::tempdir().unwrap();
    replay_cmd(rec, out, &instance, root.path())
        .output()
        .unwrap()
}

fn log_records(out: &Path) -> Vec<Record> {
    let path = out.join("observations.log");
    let bytes = std::fs::read(&path).unwrap();
    ObsLog::scan(&bytes, &path).unwrap().records
}

/// The replay's decisions and result are `calibrate`'s: the log holds one record per
/// observation `calibrate` decided on, in the same order with the same verdict, and the written
/// extrinsic is `calibrate`'s to round-off.
fn assert_same_as_calibrate(report: &CalibrationReport, out: &Path, output: &Output) {
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(
        output.status.code(),
        Some(exit_of(report)),
        "stdout:\n{stdout}\nstderr:\n{stderr}"
    );
    let records = log_records(out);
    let logged: Vec<u64> = records
        .iter()
        .map(|r| match r {
            Record::Accepted(o) => o.host_time_ns,
            Record::Quarantined { observation, .. } => observation.host_time_ns,
        })
        .collect();
    let decided: Vec<u64> = report.decisions.iter().map(|(t, _)| *t).collect();
    assert_eq!(
        logged, decided,
        "one log record per decision, in order; stdout:\n{stdout}\nstderr:\n{stderr}"
    );
    for (r, (t, d)) in records.iter().zip(&report.decisions) {
        match (r, d) {
            (Record::Accepted(o), Decision::Accepted { .. }) => assert_eq!(o.host_time_ns, *t),
            (Record::Quarantined { observation, .. }, Decision::Quarantined(_)) => {
                assert_eq!(observation.host_time_ns, *t)
            }
            other => panic!("decision differs at {t}: {other:?}"),
        }
    }
    let path = out.join("extrinsic.json");
    match &report.outcome {
        SolverOutcome::Solved(s) => {
            let ex = read_extrinsic(&path).unwrap();
            let t = ex.camera_from_lidar().unwrap();
            let d = planecal::geometry::left_delta(&s.camera_from_lidar, &t);
            assert!(d.norm() < 1e-9, "replay differs from calibrate by {d:?}");
            for i in 0..6 {
                for j in 0..6 {
                    let a = ex.covariance[i][j];
                    let b = s.covariance[(i, j)];
                    assert!(
                        (a - b).abs() <= 1e-9 * b.abs().max(1e-12),
                        "covariance ({i},{j}): {a} vs {b}"
                    );
                }
            }
            assert_eq!(ex.observations as usize, s.observations);
            // The overlay beside it: a PNG of the frame beside its coverage panel.
            let png = std::fs::read(out.join("overlay.png")).unwrap();
            let info = png::Decoder::new(std::io::Cursor::new(png))
                .read_info()
                .unwrap()
                .info()
                .clone();
            assert!(info.width > 0 && info.height > 0);
        }
        SolverOutcome::Refused(_) => {
            assert!(!path.exists(), "a refused run wrote {}", path.display());
            assert!(!out.join("overlay.png").exists());
            assert!(
                stdout.contains("no result"),
                "the refusal names the reason: {stdout}"
            );
        }
    }
}

#[test]
fn replay_gives_what_calibrate_gives() {
    for (i, c) in [solved_case(), second_case()].into_iter().enumerate() {
        assert!(
            !c.report.decisions.is_empty(),
            "case {i}: the recording must give observations for the comparison to mean anything"
        );
        let out = tempfile::tempdir().unwrap();
        let o = run_replay(&c.rec, out.path(), &format!("eq{i}"));
        assert_same_as_calibrate(&c.report, out.path(), &o);
    }
}

/// Writes `camera_from_lidar` with a covariance of 0.02° / 0.5 mm per axis as `dir/prior.json`.
fn write_prior(dir: &Path, camera_from_lidar: &nalgebra::Isometry3<f64>) -> PathBuf {
    let path = dir.join("prior.json");
    common::write_small_covariance_extrinsic(
        &path,
        camera_from_lidar,
        std::time::SystemTime::now(),
    );
    path
}

/// With a prior (the truth, as `--prior`) and a board-sized box face in view, the replay's
/// detector searches each scan where its merger releases it, with the camera detections before
/// it, as `calibrate` does: the same decisions in the same order, the same result.
#[test]
fn replay_with_a_prior_gives_what_calibrate_gives() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let s = Settings {
        decoy: true,
        ..settings(11, 7)
    };
    let truth = simulate(&s, META_32, "os1-32", &board(), &rec)
        .unwrap()
        .camera_from_lidar;
    let prior_path = write_prior(dir.path(), &truth);
    let options = CalibrateOptions {
        prior: Some(planecal::pipeline::prior::ExtrinsicPrior::read(&prior_path).unwrap()),
        ..CalibrateOptions::default()
    };
    let report = calibrate(&rec, &options).unwrap();
    assert!(!report.decisions.is_empty());
    let out = tempfile::tempdir().unwrap();
    let instance = unique("prior");
    let _shm = Shm(instance.clone());
    let root = tempfile::tempdir().unwrap();
    let o = replay_cmd(&rec, out.path(), &instance, root.path())
        .arg("--prior")
        .arg(&prior_path)
        .output()
        .unwrap();
    assert_same_as_calibrate(&report, out.path(), &o);
}

#[test]
fn two_instances_side_by_side_do_not_interfere() {
    let (a, b) = (case(), second_case());
    let root = tempfile::tempdir().unwrap();
    let (oa, ob) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (ia, ib) = (unique("sa"), unique("sb"));
    let (_sa, _sb) = (Shm(ia.clone()), Shm(ib.clone()));
    // Same root directory, different instance names, running at the same time.
    let pa = replay_cmd(&a.rec, oa.path(), &ia, root.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pb = replay_cmd(&b.rec, ob.path(), &ib, root.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (ra, rb) = (
        pa.wait_with_output().unwrap(),
        pb.wait_with_output().unwrap(),
    );
    assert_same_as_calibrate(&a.report, oa.path(), &ra);
    assert_same_as_calibrate(&b.report, ob.path(), &rb);
}

fn corrupt_copy(src: &Path, dst: &Path, edit: impl FnOnce(&Path)) {
    std::fs::create_dir_all(dst.join("camera")).unwrap();
    for e in std::fs::read_dir(src).unwrap().flatten() {
        let p = e.path();
        if p.is_file() {
            std::fs::copy(&p, dst.join(e.file_name())).unwrap();
        }
    }
    for e in std::fs::read_dir(src.join("camera")).unwrap().flatten() {
        std::fs::copy(e.path(), dst.join("camera").join(e.file_name())).unwrap();
    }
    edit(dst);
}

#[test]
fn bad_recordings_are_refused_naming_the_file_and_nothing_is_written() {
    let c = case();
    let work = tempfile::tempdir().unwrap();
    type Edit = Box<dyn FnOnce(&Path)>;
    let cases: Vec<(&str, &str, Edit)> = vec![
        (
            "truncated capture",
            "lidar.pcap",
            Box::new(|d: &Path| {
                let p = d.join("lidar.pcap");
                let len = std::fs::metadata(&p).unwrap().len();
                let f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
                f.set_len(len / 2 + 3).unwrap();
            }),
        ),
        (
            "garbage capture",
            "lidar.pcap",
            Box::new(|d: &Path| {
                let bytes: Vec<u8> = (0..50_000u32)
                    .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
                    .collect();
                std::fs::write(d.join("lidar.pcap"), bytes).unwrap();
            }),
        ),
        (
            "garbage metadata",
            "lidar.json",
            Box::new(|d: &Path| std::fs::write(d.join("lidar.json"), "{ not json").unwrap()),
        ),
        (
            "garbage intrinsics",
            "camera.yaml",
            Box::new(|d: &Path| std::fs::write(d.join("camera.yaml"), "image_width: [").unwrap()),
        ),
        (
            "no frames",
            "camera",
            Box::new(|d: &Path| {
                std::fs::remove_dir_all(d.join("camera")).unwrap();
                std::fs::create_dir(d.join("camera")).unwrap();
            }),
        ),
    ];
    for (i, (what, file, edit)) in cases.into_iter().enumerate() {
        let rec = work.path().join(format!("rec{i}"));
        corrupt_copy(&c.rec, &rec, edit);
        let out = work.path().join(format!("out{i}"));
        let o = run_replay(&rec, &out, &format!("bad{i}"));
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{what}: {stderr}");
        assert!(
            stderr.contains(file),
            "{what}: the message names {file}: {stderr}"
        );
        assert!(!out.exists(), "{what}: {} was created", out.display());
    }
}

fn kill_mid_run(role: &str) {
    let c = case();
    let accepted_total = c
        .report
        .decisions
        .iter()
        .filter(|(_, d)| matches!(d, Decision::Accepted { .. }))
        .count();
    assert!(
        accepted_total >= 2,
        "the case needs several accepted observations"
    );
    let out = tempfile::tempdir().unwrap();
    let root = tempfile::tempdir().unwrap();
    let instance = unique(&format!("k{role}"));
    let _shm = Shm(instance.clone());
    let mut child: Child = replay_cmd(&c.rec, out.path(), &instance, root.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Mid-run: once the solver has logged its first observation (the log header is 16 bytes).
    let log = out.path().join("observations.log");
    let start = Instant::now();
    loop {
        let len = std::fs::metadata(&log).map(|m| m.len()).unwrap_or(0);
        if len > 16 {
            break;
        }
        if child.try_wait().unwrap().is_some() {
            let o = child.wait_with_output().unwrap();
            panic!(
                "the replay ended before an observation was logged: {:?}\n{}",
                o.status,
                String::from_utf8_lossy(&o.stderr)
            );
        }
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no observation logged"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let pid = child_pid(child.id(), role).expect("the child is running");
    let killed = unsafe { libc::kill(pid, libc::SIGKILL) };
    assert_eq!(killed, 0);
    let before = log_records(out.path()).len();
    assert!(
        before < c.report.decisions.len(),
        "killed after the last observation: not mid-run"
    );
    let o = child.wait_with_output().unwrap();
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("crashed"),
        "the supervisor saw the crash"
    );
    assert_same_as_calibrate(&c.report, out.path(), &o);
}

#[test]
fn detector_killed_mid_run_is_restarted_and_the_result_is_unchanged() {
    kill_mid_run("detector");
}

#[test]
fn solver_killed_mid_run_is_restarted_and_loses_no_observation() {
    kill_mid_run("solver");
}

fn solved_case() -> &'static Case {
    static CASE: OnceLock<Case> = OnceLock::new();
    CASE.get_or_init(|| make_case(11, 13))
}

/// kill -9 of the solver while it replaces `extrinsic.json` (its temp file exists, or at the
/// latest once every decision is logged) never leaves a torn file: what is there validates and is
/// the old result or the new one; after the restart the final file is `calibrate`'s.
#[test]
fn solver_killed_during_the_write_never_leaves_a_torn_extrinsic() {
    let c = solved_case();
    assert!(
        matches!(c.report.outcome, SolverOutcome::Solved(_)),
        "the case must solve: {:?}",
        c.report.outcome
    );
    let out = tempfile::tempdir().unwrap();
    // A first result to be replaced.
    let first = run_replay(&c.rec, out.path(), "tw0");
    assert_same_as_calibrate(&c.report, out.path(), &first);
    let path = out.path().join("extrinsic.json");
    let old = std::fs::read(&path).unwrap();

    let root = tempfile::tempdir().unwrap();
    let instance = unique("tw1");
    let _shm = Shm(instance.clone());
    // --force: the same result is rewritten (a new file, the old one to history).
    let mut cmd = replay_cmd(&c.rec, out.path(), &instance, root.path());
    cmd.arg("--force")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let child = cmd.spawn().unwrap();
    let log = out.path().join("observations.log");
    let start = Instant::now();
    let killed_during_write;
    loop {
        // The solver first, then the files: the supervisor sets the first run's (complete) log
        // aside before it starts the solver, so only a log read after the solver exists is this
        // run's. Reading the log first let a read of the old log just before it was moved, and a
        // solver found just after it started, kill the new solver at its start (1 in 4 under
        // load) — while it was creating the instance's services, which left one half-created
        // and failed the restart (`HangsInCreation`), instead of testing a kill during the write.
        let Some(pid) = child_pid(child.id(), "solver") else {
            assert!(
                start.elapsed() < Duration::from_secs(600),
                "the solver never started"
            );
            continue;
        };
        let temp_exists = std::fs::read_dir(out.path()).unwrap().flatten().any(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with(".extrinsic.json.tmp")
        });
        let complete = std::fs::read(&log)
            .ok()
            .and_then(|b| ObsLog::scan(&b, &log).ok())
            .is_some_and(|s| s.records.len() == c.report.decisions.len());
        if temp_exists || complete {
            assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
            killed_during_write = temp_exists;
            break;
        }
        std::thread::yield_now();
        assert!(
            start.elapsed() < Duration::from_secs(600),
            "the solver never got to write"
        );
    }
    // Whatever is there now is a whole result: the old one or the new one.
    let now = std::fs::read(&path).unwrap();
    let ex = read_extrinsic(&path).unwrap();
    if now != old {
        let SolverOutcome::Solved(s) = &c.report.outcome else {
            unreachable!()
        };
        let d =
            planecal::geometry::left_delta(&s.camera_from_lidar, &ex.camera_from_lidar().unwrap());
        assert!(d.norm() < 1e-9);
    }
    let o = child.wait_with_output().unwrap();
    assert_same_as_calibrate(&c.report, out.path(), &o);
    eprintln!("killed while the temp file existed: {killed_during_write}");
}
