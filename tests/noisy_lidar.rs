//! A LiDAR noisier than configured, end to end: recordings simulated at σ_r = 2–3 cm, calibrated
//! with the shipped configuration (1 cm). The extractor measures each scan's range noise and
//! works in units of it; the observations must carry that noise, not the configured one, or the
//! hold's plane covariance, its measured tremor and the solver's plane-RMS gate are all off by
//! the ratio (at 3 cm every hold failed the gate: `planecal bench accuracy --recordings 20
//! --range-sigma-m 0.03` solved 0 of 20 with no observation accepted).
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing,
    clippy::print_stderr
)]

use planecal::pipeline::{CalibrateOptions, calibrate};
use planecal::sim::recording::{LensKind, Settings, simulate};
use planecal::solve::coverage::QuarantineReason;

mod common;
use common::a3_board as board;

const META_32: &str = include_str!("../config/ouster/os1-32_v2.1.1_1024x10.json");

/// Least and largest ratio of an observation's range σ to the simulated one: the estimate from
/// second differences is within 10 % on simulated scans (`src/lidar/extract.rs`).
const SIGMA_RATIO_RANGE: std::ops::RangeInclusive<f64> = 0.85..=1.15;

fn settings(seed: u64, holds: usize, range_sigma_m: f64) -> Settings {
    Settings {
        seed,
        holds,
        fps: 5.0,
        size: [640, 400],
        lens: LensKind::Pinhole,
        lidar_window_s: Some(0.4),
        range_sigma_m,
        ..Settings::default()
    }
}

/// Per recording: the observations' σ_r over the truth (least, largest) and the holds
/// quarantined because their ranges were "not a plane within the range noise".
fn run(seed: u64, holds: usize, range_sigma_m: f64) -> ((f64, f64), usize, usize) {
    let dir = tempfile::tempdir().unwrap();
    simulate(
        &settings(seed, holds, range_sigma_m),
        META_32,
        "os1-32",
        &board(),
        dir.path(),
    )
    .unwrap();
    let report = calibrate(dir.path(), &CalibrateOptions::default()).unwrap();
    let ratios: Vec<f64> = report
        .observations
        .iter()
        .map(|o| o.sigma_range_m / range_sigma_m)
        .collect();
    let lo = ratios.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = ratios.iter().copied().fold(0.0, f64::max);
    let rms_quarantined = report
        .quarantined
        .iter()
        .filter(|(_, r)| matches!(r, QuarantineReason::RangesInconsistent { .. }))
        .count();
    ((lo, hi), report.observations.len(), rms_quarantined)
}

/// CI-sized: one four-hold recording at 3 cm. Each observation carries the scan's own noise,
/// and no hold is refused for a plane RMS that is only the noise.
#[test]
fn observations_carry_the_measured_range_noise() {
    let ((lo, hi), n, rms_quarantined) = run(1, 4, 0.03);
    assert!(n >= 3, "{n} observations from 4 holds");
    assert!(
        SIGMA_RATIO_RANGE.contains(&lo) && SIGMA_RATIO_RANGE.contains(&hi),
        "σ_r / truth from {lo:.2} to {hi:.2}"
    );
    assert_eq!(rms_quarantined, 0, "holds quarantined on their plane RMS");
}

/// The sweep: `NOISY_SEEDS` (default 10) twelve-hold recordings per noise level, 1, 2 and 3 cm.
/// `cargo test --release --test noisy_lidar -- --ignored --nocapture`. With `NOISY_SEEDS=5`
/// (150 s release): 1 cm 50 observations at 1.00 × the noise (the configured value, the estimate
/// being within 25 % of it); 2 cm 51 at 0.94–1.04 ×; 3 cm 46 at 0.94–1.04 ×; none quarantined on
/// its plane RMS. Before the estimate read more rows on sparse scans, 2 cm gave 48 at 0.50–1.04 ×.
#[test]
#[ignore = "sweep: cargo test --release --test noisy_lidar -- --ignored --nocapture"]
fn observations_carry_the_measured_range_noise_sweep() {
    let seeds: u64 = std::env::var("NOISY_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    for sigma in [0.01, 0.02, 0.03] {
        let (mut lo, mut hi, mut obs, mut quarantined) = (f64::INFINITY, 0.0_f64, 0, 0);
        for k in 0..seeds {
            let ((l, h), n, q) = run(10_000 + k, 12, sigma);
            lo = lo.min(l);
            hi = hi.max(h);
            obs += n;
            quarantined += q;
        }
        eprintln!(
            "σ_r {:.0} mm: {obs} observations, σ_r/truth {lo:.2}..{hi:.2}, {quarantined} quarantined on plane RMS",
            sigma * 1e3
        );
        assert!(
            SIGMA_RATIO_RANGE.contains(&lo) && SIGMA_RATIO_RANGE.contains(&hi),
            "σ_r {sigma}: σ_r / truth from {lo:.2} to {hi:.2}"
        );
    }
}
