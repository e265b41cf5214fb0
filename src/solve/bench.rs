//! Accuracy trials over simulated seeds, for tests and for `planecal bench accuracy`: per mode the
//! error against truth, the Cramér–Rao bound, their ratio, the reported σ, the NEES and the solve
//! time.

use crate::camera::Projection;
use crate::geometry::left_delta;
use nalgebra::{Matrix6, Vector6};
use std::fmt::Write as _;

use super::SolveError;
use super::baseline::{BaselineConfig, solve_plane_to_plane};
use super::bound::cramer_rao_bound;
use super::closed_form::closed_form;
use super::ml::{MlConfig, solve_ml};
use super::synth::{SceneConfig, SynthError, SynthRng, random_extrinsic, simulate};

/// Why a trial failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrialError {
    /// The scene could not be simulated.
    #[error("simulating the scene: {0}")]
    Synth(#[from] SynthError),
    /// A solver failed.
    #[error("solving: {0}")]
    Solve(#[from] SolveError),
}

/// One estimator's result in a trial.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModeResult {
    /// `left_delta(truth, estimate)`: [ω (rad), t (m)].
    pub error: Vector6<f64>,
    /// The covariance the estimator reported.
    pub covariance: Matrix6<f64>,
    /// CPU time of the solve on the calling thread, seconds (excluding the closed-form start):
    /// on a shared machine wall time measures the neighbours.
    pub seconds: f64,
}

/// One seed: the scene's bound and each mode's result.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    /// The Cramér–Rao bound at the truth.
    pub bound: Matrix6<f64>,
    /// The closed-form start's error.
    pub closed_form_error: Vector6<f64>,
    /// Maximum-likelihood adjustment (default).
    pub ml: ModeResult,
    /// The bound with the board's border returns (`MlConfig::board_edges`).
    pub bound_edges: Matrix6<f64>,
    /// Maximum-likelihood adjustment with the border returns.
    pub ml_edges: ModeResult,
    /// Plane-to-plane baseline.
    pub baseline: ModeResult,
    /// Observations in the scene.
    pub observations: usize,
}

/// Simulates one seed and runs both modes from the closed-form start.
pub fn run_trial(
    cfg: &SceneConfig,
    camera: &dyn Projection,
    seed: u64,
) -> Result<Trial, TrialError> {
    let mut rng = SynthRng::new(seed);
    let truth = random_extrinsic(&mut rng);
    let scene = simulate(cfg, camera, &truth, &mut rng)?;
    let bound_with = |board_edges: bool| {
        cramer_rao_bound(
            camera,
            &cfg.board,
            &scene.observations,
            &truth,
            &scene.camera_from_board,
            cfg.sigma_px,
            cfg.sigma_range_m,
            board_edges,
        )
    };
    let bound = bound_with(MlConfig::default().board_edges)?;
    let bound_edges = bound_with(true)?;
    let start = closed_form(&scene.observations)?;
    let t0 = crate::cpu_time::thread_cpu_s();
    let ml = solve_ml(
        camera,
        &cfg.board,
        &scene.observations,
        &start,
        &MlConfig::default(),
    )?;
    let ml_s = crate::cpu_time::thread_cpu_s() - t0;
    let t2 = crate::cpu_time::thread_cpu_s();
    let ml_edges = solve_ml(
        camera,
        &cfg.board,
        &scene.observations,
        &start,
        &MlConfig {
            board_edges: true,
            ..MlConfig::default()
        },
    )?;
    let ml_edges_s = crate::cpu_time::thread_cpu_s() - t2;
    let t1 = crate::cpu_time::thread_cpu_s();
    let base = solve_plane_to_plane(&scene.observations, &start, &BaselineConfig::default())?;
    let base_s = crate::cpu_time::thread_cpu_s() - t1;
    Ok(Trial {
        bound: bound.covariance,
        closed_form_error: left_delta(&truth, &start),
        ml: ModeResult {
            error: left_delta(&truth, &ml.camera_from_lidar),
            covariance: ml.covariance,
            seconds: ml_s,
        },
        bound_edges: bound_edges.covariance,
        ml_edges: ModeResult {
            error: left_delta(&truth, &ml_edges.camera_from_lidar),
            covariance: ml_edges.covariance,
            seconds: ml_edges_s,
        },
        baseline: ModeResult {
            error: left_delta(&truth, &base.camera_from_lidar),
            covariance: base.covariance,
            seconds: base_s,
        },
        observations: scene.observations.len(),
    })
}

/// Summary of one mode over trials.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModeSummary {
    /// RMS error per axis over trials ([ω rad, t m]).
    pub rms_error: Vector6<f64>,
    /// RMS of the bound's σ per axis over trials.
    pub rms_bound: Vector6<f64>,
    /// RMS of the reported σ per axis over trials.
    pub rms_reported_sigma: Vector6<f64>,
    /// √(Σ‖e_rot‖² / Σ tr(bound_rot)): rotation error relative to the bound.
    pub rotation_ratio_to_bound: f64,
    /// The same for translation.
    pub translation_ratio_to_bound: f64,
    /// Mean NEES eᵀ Σ⁻¹ e / 6 with the reported covariance (1 when it is right).
    pub mean_nees_per_dof: f64,
    /// Median solve CPU time, seconds.
    pub median_seconds: f64,
}

/// Summarises trials for one mode, against the default's bound.
pub fn summarise(trials: &[Trial], mode: impl Fn(&Trial) -> &ModeResult) -> ModeSummary {
    summarise_against(trials, mode, |t| &t.bound)
}

/// Summarises trials for one mode against the given bound.
pub fn summarise_against(
    trials: &[Trial],
    mode: impl Fn(&Trial) -> &ModeResult,
    bound: impl Fn(&Trial) -> &Matrix6<f64>,
) -> ModeSummary {
    let k = trials.len().max(1) as f64;
    let mut e2 = Vector6::zeros();
    let mut b2 = Vector6::zeros();
    let mut s2 = Vector6::zeros();
    let (mut er, mut et, mut br, mut bt, mut nees) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut times = Vec::new();
    for t in trials {
        let m = mode(t);
        let tb = bound(t);
        e2 += m.error.component_mul(&m.error);
        b2 += tb.diagonal();
        s2 += m.covariance.diagonal();
        er += m.error.fixed_rows::<3>(0).norm_squared();
        et += m.error.fixed_rows::<3>(3).norm_squared();
        br += tb.fixed_view::<3, 3>(0, 0).trace();
        bt += tb.fixed_view::<3, 3>(3, 3).trace();
        if let Some(inv) = super::spd_inverse6(&m.covariance) {
            nees += m.error.dot(&(inv * m.error)) / 6.0;
        }
        times.push(m.seconds);
    }
    times.sort_by(f64::total_cmp);
    ModeSummary {
        rms_error: (e2 / k).map(f64::sqrt),
        rms_bound: (b2 / k).map(f64::sqrt),
        rms_reported_sigma: (s2 / k).map(f64::sqrt),
        rotation_ratio_to_bound: (er / br).sqrt(),
        translation_ratio_to_bound: (et / bt).sqrt(),
        mean_nees_per_dof: nees / k,
        median_seconds: times.get(times.len() / 2).copied().unwrap_or(0.0),
    }
}

/// The accuracy table: rows per mode, errors in degrees and millimetres.
pub fn accuracy_table(trials: &[Trial]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{} seeds, {} observations each",
        trials.len(),
        trials.first().map_or(0, |t| t.observations)
    );
    let _ = writeln!(
        s,
        "{:<16} {:>26} {:>26} {:>26} {:>8} {:>8} {:>6} {:>9}",
        "mode",
        "rms err rot x,y,z (deg)",
        "bound rot (deg)",
        "reported σ rot (deg)",
        "rot/crb",
        "tr/crb",
        "NEES",
        "CPU ms"
    );
    for (name, sm) in [
        ("ml (default)", summarise(trials, |t| &t.ml)),
        (
            "ml + board edges",
            summarise_against(trials, |t| &t.ml_edges, |t| &t.bound_edges),
        ),
        ("plane-to-plane", summarise(trials, |t| &t.baseline)),
    ] {
        let deg = |v: &Vector6<f64>| {
            format!(
                "{:.4},{:.4},{:.4}",
                v[0].to_degrees(),
                v[1].to_degrees(),
                v[2].to_degrees()
            )
        };
        let mm =
            |v: &Vector6<f64>| format!("{:.2},{:.2},{:.2}", v[3] * 1e3, v[4] * 1e3, v[5] * 1e3);
        let _ = writeln!(
            s,
            "{:<16} {:>26} {:>26} {:>26} {:>8.3} {:>8.3} {:>6.2} {:>9.2}",
            name,
            deg(&sm.rms_error),
            deg(&sm.rms_bound),
            deg(&sm.rms_reported_sigma),
            sm.rotation_ratio_to_bound,
            sm.translation_ratio_to_bound,
            sm.mean_nees_per_dof,
            sm.median_seconds * 1e3
        );
        let _ = writeln!(
            s,
            "{:<16} {:>26} {:>26} {:>26}   (translation, mm)",
            "",
            mm(&sm.rms_error),
            mm(&sm.rms_bound),
            mm(&sm.rms_reported_sigma)
        );
    }
    s
}

/// The budget for one solve of 30 observations, seconds.
pub const SOLVE_BUDGET_30_OBSERVATIONS_S: f64 = 0.050;

/// The full accuracy report: `seeds` trials of the default scene (10 holds) and of a 30-hold
/// scene (for the solve-time budget), as text.
pub fn accuracy_report(camera: &dyn Projection, seeds: u64) -> Result<String, TrialError> {
    let mut out = String::new();
    for poses in [10usize, 30] {
        let cfg = SceneConfig {
            poses,
            ..SceneConfig::a3_default()
        };
        let trials = (0..seeds)
            .map(|s| run_trial(&cfg, camera, 10_000 + s))
            .collect::<Result<Vec<_>, _>>()?;
        out += &accuracy_table(&trials);
        let ml = summarise(&trials, |t| &t.ml);
        let base = summarise(&trials, |t| &t.baseline);
        let _ = writeln!(
            out,
            "ML median solve {:.2} ms CPU = {:.2}× the plane-to-plane baseline{}\n",
            ml.median_seconds * 1e3,
            ml.median_seconds / base.median_seconds.max(1e-12),
            if poses == 30 {
                format!(
                    ", {:.2}× the {:.0} ms budget",
                    ml.median_seconds / SOLVE_BUDGET_30_OBSERVATIONS_S,
                    SOLVE_BUDGET_30_OBSERVATIONS_S * 1e3
                )
            } else {
                String::new()
            }
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    /// The benchmark table; run in release:
    /// `cargo test --release --lib solve::bench -- --ignored --nocapture`.
    #[test]
    #[ignore = "benchmark: run in release with --ignored"]
    fn accuracy_benchmark() {
        let cam = super::super::synth::PinholeCamera::default_automotive();
        println!("{}", super::accuracy_report(&cam, 50).unwrap());
    }
}
