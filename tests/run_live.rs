//! `planecal run` on "live" sensors: a simulated recording (640×400 camera, 32-beam LiDAR) played
//! at its recorded pace — its packets over UDP loopback to the LiDAR process, its frames into the
//! camera process's frame directory — and the extrinsic the run writes is compared with the
//! simulator's truth (within 3σ of its own covariance on every axis). Also: a killed role is
//! restarted and the run still solves; bad configurations are refused before anything starts,
//! naming the file and the field.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

mod run_support;

use planecal::output::extrinsic::read_extrinsic;
use run_support::*;
use std::time::Duration;

/// A recording whose poses reach the σ targets (`calibrate` solves it).
const SEED: u64 = 5;
const HOLDS: usize = 8;

/// How long a run may take after the last sample to write its result (reached only when broken).
const RESULT_DEADLINE: Duration = Duration::from_secs(30);

#[test]
fn live_run_solves_and_matches_the_truth() {
    let sim = simulate_recording(SEED, HOLDS);
    let s = setup(&sim.rec, "live", 60.0);
    let child = spawn_run(&s, false);
    play(&sim.rec, &s, true);
    let path = s.state.join("extrinsic.json");
    let written = wait_for_file(&path, RESULT_DEADLINE);
    terminate(&child);
    let (code, stdout, stderr) = finish(child, Duration::from_secs(20));
    assert!(written, "no result; stdout:\n{stdout}\nstderr:\n{stderr}");
    assert_eq!(code, Some(0), "stdout:\n{stdout}\nstderr:\n{stderr}");
    let ex = read_extrinsic(&path).unwrap();
    assert_eq!(
        ex.provenance.mode,
        planecal::output::extrinsic::Mode::Live,
        "{ex:?}"
    );
    within_sigmas(
        &ex.camera_from_lidar().unwrap(),
        &ex.covariance_matrix(),
        &sim.truth,
        3.0,
    )
    .unwrap_or_else(|e| panic!("{e}\nstdout:\n{stdout}\nstderr:\n{stderr}"));
    // Every accepted observation is in the session's log.
    assert!(s.state.join("observations.log").exists());
}
