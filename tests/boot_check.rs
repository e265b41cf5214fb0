//! `planecal run --boot-check` on "live" sensors (a simulated recording played at its recorded
//! pace over UDP loopback and a frame directory, as in `tests/run_live.rs`), against the
//! simulator's truth:
//!
//! - stored = truth (small covariance): exit 0, "verified" recorded with its time, the stored
//!   extrinsic byte-identical, nothing in history;
//! - stored = truth moved by 2 cm and 1° (small covariance): exit 0, the drift logged in mm and
//!   degrees, the new extrinsic within 3σ of the truth, the old one byte-identical in history/;
//! - no camera frames: exit 2 after the configured (short) timeout, a clear "no board in view",
//!   the stored extrinsic byte-identical, no "verified";
//! - nothing stored: the check calibrates normally and writes a result within 3σ of the truth;
//! - stored = truth with a board-sized box face in view the whole recording (`Settings::decoy`):
//!   the detector predicts the board from the stored extrinsic (`--prior`), exit 0, "verified".
//!
//! The tests share one recording and run one at a time (a live-paced pipeline each: run side by
//! side on a shared 2-core machine they would compete for the CPU the detector needs in time).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod common;
use common::child_pid;

mod run_support;

use nalgebra::Vector6;
use planecal::daemon::live::{BOOT_CHECK_FILE_NAME, BootCheckRecord, VERIFIED_FILE_NAME};
use planecal::output::extrinsic::{Mode, read_extrinsic};
use run_support::*;
use std::path::Path;
use std::sync::OnceLock;
use std::time::{Duration, Instant, SystemTime};

/// A recording whose poses reach the σ targets (`calibrate` solves it).
const SEED: u64 = 5;
const HOLDS: usize = 8;
/// The boot check's timeout in the tests that expect a verdict: longer than the recording (19 s)
/// plus the solve, so reaching it means the check failed to conclude.
const VERDICT_TIMEOUT_S: f64 = 60.0;
/// The timeout of the no-board test: short, so the test is quick.
const NO_BOARD_TIMEOUT_S: f64 = 4.0;

fn recording() -> &'static Sim {
    static SIM: OnceLock<Sim> = OnceLock::new();
    SIM.get_or_init(|| simulate_recording(SEED, HOLDS))
}

/// Writes `camera_from_lidar` with a small covariance (0.02°, 0.5 mm per axis) as the stored
/// calibration of `state`, and returns the file's bytes.
fn store(state: &Path, camera_from_lidar: &nalgebra::Isometry3<f64>) -> Vec<u8> {
    let path = state.join("extrinsic.json");
    // A day old, as a calibration stored at an earlier boot.
    common::write_small_covariance_extrinsic(
        &path,
        camera_from_lidar,
        SystemTime::now() - Duration::from_secs(86_400),
    );
    std::fs::read(&path).unwrap()
}

fn boot_record(state: &Path, name: &str) -> BootCheckRecord {
    serde_json::from_str(&std::fs::read_to_string(state.join(name)).unwrap()).unwrap()
}

fn history(state: &Path) -> Vec<Vec<u8>> {
    match std::fs::read_dir(state.join("history")) {
        Ok(d) => d
            .flatten()
            .map(|e| std::fs::read(e.path()).unwrap())
            .collect(),
        Err(_) => Vec::new(),
    }
}

/// Plays the recording into a boot check and returns its exit status and output.
fn boot_check(
    s: &Setup,
    frames: bool,
    play_for: Option<Duration>,
) -> (Option<i32>, String, String) {
    let child = spawn_run(s, true);
    let start = Instant::now();
    play_limited(&recording().rec, s, frames, play_for);
    let left = Duration::from_secs_f64(VERDICT_TIMEOUT_S + 30.0).saturating_sub(start.elapsed());
    finish(child, left)
}

#[test]
fn stored_truth_is_verified_and_left_untouched() {
    let _one = serial();
    let sim = recording();
    let s = setup(&sim.rec, "bv", VERDICT_TIMEOUT_S);
    let before = store(&s.state, &sim.truth);
    let t0 = SystemTime::now();
    let (code, out, err) = boot_check(&s, true, None);
    assert_eq!(code, Some(0), "stdout:\n{out}\nstderr:\n{err}");
    assert!(out.contains("verified"), "stdout:\n{out}\nstderr:\n{err}");
    assert_eq!(
        std::fs::read(s.state.join("extrinsic.json")).unwrap(),
        before
    );
    assert!(history(&s.state).is_empty());
    let r = boot_record(&s.state, VERIFIED_FILE_NAME);
    assert_eq!(r.outcome, "verified");
    assert!(r.chi2.unwrap() <= r.chi2_threshold.unwrap(), "{r:?}");
    assert!(r.observations >= 3, "{r:?}");
    // The record's time is this check's.
    let finished = planecal::output::extrinsic::parse_rfc3339_utc(&r.finished_utc).unwrap();
    let t0 = t0.duration_since(SystemTime::UNIX_EPOCH).unwrap().as_secs() as i64;
    assert!(finished >= t0 - 1, "{} vs {t0}", r.finished_utc);
    assert_eq!(boot_record(&s.state, BOOT_CHECK_FILE_NAME), r);
}

/// The stored result reaches the detector as its prior (`planecal run --boot-check` passes
/// `--prior <state>/extrinsic.json`): with a box face of the board's size beside the board's
/// poses, the check still verifies the stored truth.
#[test]
fn stored_truth_is_verified_with_a_box_face_in_view() {
    let _one = serial();
    let sim = simulate_recording_with(SEED, HOLDS, |s| s.decoy = true);
    let s = setup(&sim.rec, "bx", VERDICT_TIMEOUT_S);
    let before = store(&s.state, &sim.truth);
    let child = spawn_run_logged(&s, true, "warn,planecal::daemon::detector=info");
    let start = Instant::now();
    play_limited(&sim.rec, &s, true, None);
    let left = Duration::from_secs_f64(VERDICT_TIMEOUT_S + 30.0).saturating_sub(start.elapsed());
    let (code, out, err) = finish(child, left);
    assert_eq!(code, Some(0), "stdout:\n{out}\nstderr:\n{err}");
    assert!(out.contains("verified"), "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        err.contains("predicting the board in each scan"),
        "the detector got the stored extrinsic as its prior: stderr:\n{err}"
    );
    assert_eq!(
        std::fs::read(s.state.join("extrinsic.json")).unwrap(),
        before
    );
    let r = boot_record(&s.state, VERIFIED_FILE_NAME);
    assert_eq!(r.outcome, "verified");
    assert!(r.observations >= 3, "{r:?}");
}

#[test]
fn drift_of_2cm_and_1deg_is_recalibrated_with_history() {
    let _one = serial();
    let sim = recording();
    let s = setup(&sim.rec, "bd", VERDICT_TIMEOUT_S);
    let w = nalgebra::Vector3::new(1.0, -2.0, 0.5).normalize() * 1_f64.to_radians();
    let t = nalgebra::Vector3::new(-0.5, 1.0, 2.0).normalize() * 0.02;
    let moved =
        planecal::geometry::perturb_left(&sim.truth, &Vector6::new(w.x, w.y, w.z, t.x, t.y, t.z));
    let before = store(&s.state, &moved);
    let (code, out, err) = boot_check(&s, true, None);
    assert_eq!(code, Some(0), "stdout:\n{out}\nstderr:\n{err}");
    assert!(out.contains("drift"), "stdout:\n{out}\nstderr:\n{err}");
    let ex = read_extrinsic(&s.state.join("extrinsic.json")).unwrap();
    assert_eq!(ex.provenance.mode, Mode::BootCheck);
    within_sigmas(
        &ex.camera_from_lidar().unwrap(),
        &ex.covariance_matrix(),
        &sim.truth,
        3.0,
    )
    .unwrap_or_else(|e| panic!("{e}\nstdout:\n{out}\nstderr:\n{err}"));
    assert_eq!(
        history(&s.state),
        vec![before],
        "the old result is kept in history/"
    );
    let r = boot_record(&s.state, BOOT_CHECK_FILE_NAME);
    assert_eq!(r.outcome, "recalibrated");
    assert!(r.chi2.unwrap() > r.chi2_threshold.unwrap(), "{r:?}");
    // The drift logged is the one applied, to the new estimate's uncertainty (a few mm, 0.1°),
    // plus the lever arm of the rotation on the translation (|t| · 1°).
    let lever_mm = sim.truth.translation.vector.norm() * 1_f64.to_radians() * 1e3;
    let drift_deg = r.drift_deg.unwrap();
    let drift_mm = r.drift_mm.unwrap();
    assert!((drift_deg - 1.0).abs() < 0.3, "{r:?}");
    assert!((drift_mm - 20.0).abs() < lever_mm + 10.0, "{r:?}");
    assert!(!s.state.join(VERIFIED_FILE_NAME).exists());
}

#[test]
fn no_camera_frames_gives_up_after_the_timeout_with_the_stored_untouched() {
    let _one = serial();
    let sim = recording();
    let s = setup(&sim.rec, "bn", NO_BOARD_TIMEOUT_S);
    let before = store(&s.state, &sim.truth);
    let start = Instant::now();
    // Meanwhile the technician's view shows the boot check in progress.
    let config = s.config.clone();
    let status = std::thread::spawn(move || {
        std::thread::sleep(LEAD_IN);
        std::process::Command::new(EXE)
            .args(["status", "--json", "--config"])
            .arg(&config)
            .output()
            .unwrap()
    });
    let (code, out, err) = boot_check(&s, false, Some(Duration::from_secs(6)));
    let took = start.elapsed();
    let status = status.join().unwrap();
    let status_out = String::from_utf8_lossy(&status.stdout);
    let st: planecal::status::Status =
        serde_json::from_str(status_out.lines().next().unwrap_or("")).unwrap_or_else(|e| {
            panic!(
                "{e}: {status_out} {}",
                String::from_utf8_lossy(&status.stderr)
            )
        });
    assert_eq!(st.phase, planecal::status::Phase::BootChecking, "{st:?}");
    assert_eq!(code, Some(2), "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        out.contains("no board in view"),
        "stdout:\n{out}\nstderr:\n{err}"
    );
    assert!(
        took >= Duration::from_secs_f64(NO_BOARD_TIMEOUT_S),
        "{took:?}"
    );
    assert_eq!(
        std::fs::read(s.state.join("extrinsic.json")).unwrap(),
        before
    );
    assert!(history(&s.state).is_empty());
    assert!(!s.state.join(VERIFIED_FILE_NAME).exists());
    let r = boot_record(&s.state, BOOT_CHECK_FILE_NAME);
    assert_eq!(r.outcome, "gave_up");
    assert_eq!(r.observations, 0);
}

#[test]
fn with_nothing_stored_the_check_calibrates() {
    let _one = serial();
    let sim = recording();
    let s = setup(&sim.rec, "bc", VERDICT_TIMEOUT_S);
    let (code, out, err) = boot_check(&s, true, None);
    assert_eq!(code, Some(0), "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        out.contains("no stored calibration"),
        "stdout:\n{out}\nstderr:\n{err}"
    );
    let ex = read_extrinsic(&s.state.join("extrinsic.json")).unwrap();
    within_sigmas(
        &ex.camera_from_lidar().unwrap(),
        &ex.covariance_matrix(),
        &sim.truth,
        3.0,
    )
    .unwrap_or_else(|e| panic!("{e}\nstdout:\n{out}\nstderr:\n{err}"));
    assert_eq!(
        boot_record(&s.state, BOOT_CHECK_FILE_NAME).outcome,
        "calibrated"
    );
}

/// The timeout of the restart test: long enough that the kill lands well inside it.
const RESTART_TIMEOUT_S: f64 = 8.0;

/// kill -9 of the boot check's solver half-way to the timeout, with no board in view: the
/// supervisor restarts it, and the restarted solver gives up at the check's deadline, counted
/// from the check's start (kept in the state directory), not a whole timeout after its own start
/// (which would be at ≥ 12 s: kill at 4 s, then 8 s; measured 12.2 s with the resume disabled,
/// the test failing as it should). The stored
/// calibration is untouched and the clock file is gone once the check concluded.
#[test]
fn a_restarted_solver_keeps_the_boot_checks_deadline() {
    let _one = serial();
    let sim = recording();
    let s = setup(&sim.rec, "bk", RESTART_TIMEOUT_S);
    let before = store(&s.state, &sim.truth);
    let start = Instant::now();
    let child = spawn_run(&s, true);
    std::thread::sleep(Duration::from_secs_f64(RESTART_TIMEOUT_S / 2.0));
    let old = child_pid(child.id(), "solver").expect("the solver is running");
    // SAFETY: kill has no memory preconditions; old is a child of our child.
    assert_eq!(unsafe { libc::kill(old, libc::SIGKILL) }, 0);
    let mut restarted = None;
    while restarted.is_none() && start.elapsed() < Duration::from_secs(20) {
        restarted = child_pid(child.id(), "solver").filter(|p| *p != old);
        std::thread::sleep(Duration::from_millis(20));
    }
    let (code, out, err) = finish(child, Duration::from_secs(30));
    let took = start.elapsed();
    assert!(
        restarted.is_some(),
        "the solver was not restarted\nstderr:\n{err}"
    );
    assert_eq!(code, Some(2), "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        out.contains("no board in view"),
        "stdout:\n{out}\nstderr:\n{err}"
    );
    assert!(
        took >= Duration::from_secs_f64(RESTART_TIMEOUT_S)
            && took < Duration::from_secs_f64(RESTART_TIMEOUT_S * 1.4),
        "gave up after {took:?}: the deadline did not survive the restart\nstderr:\n{err}"
    );
    assert_eq!(
        std::fs::read(s.state.join("extrinsic.json")).unwrap(),
        before
    );
    assert!(history(&s.state).is_empty());
    assert_eq!(
        boot_record(&s.state, BOOT_CHECK_FILE_NAME).outcome,
        "gave_up"
    );
    assert!(
        !s.state
            .join(planecal::daemon::live::BOOT_CHECK_CLOCK_FILE_NAME)
            .exists()
    );
}
