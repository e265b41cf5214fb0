//! kill -9 of each of the four processes of `planecal replay` (camera, lidar, detector, solver)
//! at a random moment of the run, over several seeds: the supervisor restarts, and the result is
//! the unkilled run's — `calibrate`'s on the same recording: the same decision for every
//! observation in the same order (no accepted observation lost or doubled), the same extrinsic —
//! and no file is torn (the observation log scans, `extrinsic.json` validates).
//!
//! A kill lands anywhere: in a driver's or the detector's service creation or drop, in the
//! solver's log append or result write, in the middle of the supervisor's own restart (which
//! SIGKILLs the upstream processes itself). The moment is drawn uniformly over [`KILL_WINDOW`] of
//! the unkilled run's duration (seeded, printed), so over the seeds and roles the kills cover
//! start-up and the steady state.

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
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const META_32: &str = include_str!("../config/ouster/os1-32_v2.1.1_1024x10.json");
const EXE: &str = env!("CARGO_BIN_EXE_planecal");
const ROLES: [&str; 4] = ["camera", "lidar", "detector", "solver"];

/// Part of the unkilled run's duration the kill moments are drawn from: (start, end) fractions.
/// All four processes run until the solver is done, but the length of a run varies by a factor
/// of about two on the loaded 2-core VM (1.0-2.8 s seen for the same recording): later moments
/// would often come after the run.
const KILL_WINDOW: (f64, f64) = (0.0, 0.5);

/// Upper bound of one replay; only reached when something hangs.
const REPLAY_DEADLINE: Duration = Duration::from_secs(300);

/// A small recording (640×400 frames, 32 beams, a few holds), every simulator option explicit.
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
        .arg(root)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

/// SplitMix64: the kill moments from the seed, reproducible from the printed seed.
fn splitmix(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// Runs a replay and, if `kill` is given, SIGKILLs that role's process at that moment after the
/// start (or as soon after as it runs). Returns the output and when the kill was sent, if it was
/// (the run may end first).
fn replay(
    rec: &Path,
    out: &Path,
    instance: &str,
    kill: Option<(&str, Duration)>,
) -> (Output, Option<Duration>) {
    let _shm = Shm(instance.to_owned());
    let root = tempfile::tempdir().unwrap();
    let start = Instant::now();
    let mut child = replay_cmd(rec, out, instance, root.path()).spawn().unwrap();
    let mut killed_at = None;
    if let Some((role, at)) = kill {
        while child.try_wait().unwrap().is_none() {
            assert!(start.elapsed() < REPLAY_DEADLINE, "the replay hangs");
            if start.elapsed() >= at
                && let Some(pid) = child_pid(child.id(), role)
            {
                // SAFETY: signalling a grandchild found by its parent pid a moment ago; its
                // parent, the supervisor, reaps it.
                assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
                killed_at = Some(start.elapsed());
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    let o = child.wait_with_output().unwrap();
    assert!(start.elapsed() < REPLAY_DEADLINE, "the replay hangs");
    (o, killed_at)
}

fn exit_of(report: &CalibrationReport) -> i32 {
    match report.outcome {
        SolverOutcome::Solved(_) => 0,
        SolverOutcome::Refused(_) => 2,
    }
}

/// The replay's decisions and result are `calibrate`'s, and nothing it wrote is torn.
fn assert_same_as_calibrate(report: &CalibrationReport, out: &Path, output: &Output, what: &str) {
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(
        output.status.code(),
        Some(exit_of(report)),
        "{what}: stdout:\n{stdout}\nstderr:\n{stderr}"
    );
    // The log scans whole (a torn record would be an error or a truncated tail).
    let path = out.join("observations.log");
    let bytes = std::fs::read(&path).unwrap();
    let records = ObsLog::scan(&bytes, &path)
        .unwrap_or_else(|e| panic!("{what}: the observation log does not scan: {e}"))
        .records;
    assert_eq!(
        records.len(),
        report.decisions.len(),
        "{what}: one log record per decision; stderr:\n{stderr}"
    );
    for (r, (t, d)) in records.iter().zip(&report.decisions) {
        match (r, d) {
            (Record::Accepted(o), Decision::Accepted { .. }) => {
                assert_eq!(o.host_time_ns, *t, "{what}")
            }
            (Record::Quarantined { observation, .. }, Decision::Quarantined(_)) => {
                assert_eq!(observation.host_time_ns, *t, "{what}")
            }
            other => panic!("{what}: decision differs at {t}: {other:?}"),
        }
    }
    let ex_path = out.join("extrinsic.json");
    match &report.outcome {
        SolverOutcome::Solved(s) => {
            let ex = read_extrinsic(&ex_path)
                .unwrap_or_else(|e| panic!("{what}: extrinsic.json does not validate: {e}"));
            let d = planecal::geometry::left_delta(
                &s.camera_from_lidar,
                &ex.camera_from_lidar().unwrap(),
            );
            assert!(d.norm() < 1e-9, "{what}: differs from calibrate by {d:?}");
            assert_eq!(ex.observations as usize, s.observations, "{what}");
        }
        SolverOutcome::Refused(_) => {
            assert!(!ex_path.exists(), "{what}: a refused run wrote a result");
        }
    }
    // No temporary file left behind by an interrupted write.
    for e in std::fs::read_dir(out).unwrap().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        assert!(!name.contains(".tmp"), "{what}: {name} left in the output");
    }
}

#[test]
fn each_process_killed_at_a_random_moment_leaves_the_result_unchanged() {
    let mut kills = 0;
    // Seed 47 with 5 holds kept only one accepted observation once the hold tracker's drift
    // test came in: a 9 Hz tremor filmed at 10 fps aliases to a 1 Hz wander of ~3.5 mm, which
    // the drift test takes for a slow move (a known weakness, README). Six holds keep the case.
    for (seed, holds) in [(11u64, 6usize), (29, 5), (47, 6)] {
        let t = Instant::now();
        let work = tempfile::tempdir().unwrap();
        let rec = work.path().join("rec");
        simulate(&settings(seed, holds), META_32, "os1-32", &board(), &rec).unwrap();
        let report = calibrate(&rec, &CalibrateOptions::default()).unwrap();
        assert!(
            report
                .decisions
                .iter()
                .filter(|(_, d)| matches!(d, Decision::Accepted { .. }))
                .count()
                >= 2,
            "seed {seed}: the case needs several accepted observations"
        );
        // The unkilled run: the reference, and the window the kill moments are drawn from.
        let out = work.path().join("out_unkilled");
        let start = Instant::now();
        let (o, _) = replay(&rec, &out, &format!("r{}s{seed}", std::process::id()), None);
        let duration = start.elapsed();
        assert_same_as_calibrate(&report, &out, &o, &format!("seed {seed} unkilled"));
        eprintln!(
            "seed {seed}: recording and calibrate {:?}, unkilled replay {duration:?}",
            t.elapsed() - duration
        );
        let mut rng = seed;
        for role in ROLES {
            let u = KILL_WINDOW.0 + (KILL_WINDOW.1 - KILL_WINDOW.0) * splitmix(&mut rng);
            let at = duration.mul_f64(u);
            let t = Instant::now();
            let out = work.path().join(format!("out_{role}"));
            let instance = format!("r{}s{seed}{}", std::process::id(), &role[..1]);
            let (o, killed) = replay(&rec, &out, &instance, Some((role, at)));
            let what =
                format!("seed {seed}, {role} killed at {killed:?} (drawn {at:?} of {duration:?})");
            eprintln!("{what}: replay {:?}", t.elapsed());
            assert_same_as_calibrate(&report, &out, &o, &what);
            if killed.is_some() {
                kills += 1;
                assert!(
                    String::from_utf8_lossy(&o.stderr).contains("crashed"),
                    "{what}: the supervisor saw the crash"
                );
            }
        }
    }
    // A role may have left just before its moment on a slow run; nearly all kills must be sent.
    assert!(kills >= 10, "only {kills} of 12 kills were sent");
}
