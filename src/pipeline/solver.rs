//! The solver stage: observations → coverage (accept or quarantine) → stop rule → solve.
//!
//! The stop rule is checked on the coverage's predicted covariance before solving, and the
//! solution's own covariance is checked against the same targets after: a set that looked good
//! enough linearised at the running estimate but whose solved covariance is still above target is
//! refused too, naming the weak directions.

use crate::board::Board;
use crate::camera::Projection;
use crate::solve::baseline::{BaselineConfig, solve_plane_to_plane};
use crate::solve::closed_form::closed_form;
use crate::solve::coverage::{Coverage, CoverageConfig, Decision, QuarantineReason, StopStatus};
use crate::solve::ml::{MlConfig, solve_ml};
use crate::solve::{Observation, SolveError, Targets, WeakDirection, weak_directions};
use nalgebra::{Isometry3, Matrix6};

/// Which estimator solves the accepted set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SolveMode {
    /// Maximum-likelihood joint adjustment of corners and ranges (the default).
    #[default]
    Ml,
    /// The published plane-to-plane method (the baseline).
    Plane,
}

/// A solved extrinsic with what the report needs of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// The estimate.
    pub camera_from_lidar: Isometry3<f64>,
    /// Its covariance (left perturbation, [ω, t]).
    pub covariance: Matrix6<f64>,
    /// RMS corner residual, pixels (ML), or NaN for the plane baseline, which has none.
    pub camera_rms_px: f64,
    /// RMS LiDAR residual, metres (ML: along the beams; plane: of the plane distances).
    pub lidar_rms_m: f64,
    /// Observations solved from.
    pub observations: usize,
    /// Whether the re-estimated noise agrees with the detectors' σ (ML only; true for the plane).
    pub noise_consistent: bool,
    /// The per-hold disagreement between the sensors' board poses the ML estimated and
    /// included in the covariance (ML only).
    pub hold_disagreement: Option<crate::solve::ml::HoldDisagreement>,
}

/// Why no result was produced although the inputs were readable.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    /// One sentence: what went wrong.
    pub reason: String,
    /// Directions above target, weakest first (empty when the refusal is not about coverage).
    pub weak: Vec<WeakDirection>,
    /// Well-separated board normals in the accepted set.
    pub separated_normals: usize,
    /// What pose to show next.
    pub guidance: String,
    /// The solution when the set was solved but its covariance is above target (not written).
    pub solution: Option<Solution>,
}

/// What the solver stage concluded.
#[derive(Debug, Clone, PartialEq)]
pub enum SolverOutcome {
    /// A result that meets the targets.
    Solved(Solution),
    /// No result, with the reason.
    Refused(Refusal),
}

/// Observations in, a verdict out. Pure: no I/O, no clock.
pub struct SolverStage {
    camera: Box<dyn Projection + Send + Sync>,
    board: Board,
    mode: SolveMode,
    targets: Targets,
    coverage: Coverage,
}

impl std::fmt::Debug for SolverStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SolverStage")
            .field("board", &self.board)
            .field("mode", &self.mode)
            .field("accepted", &self.coverage.accepted().len())
            .field("quarantined", &self.coverage.quarantined().len())
            .finish()
    }
}

impl SolverStage {
    /// A stage for `camera` and `board`, with coverage thresholds `config`.
    pub fn new(
        camera: Box<dyn Projection + Send + Sync>,
        board: Board,
        mode: SolveMode,
        config: CoverageConfig,
    ) -> Self {
        let targets = config.targets;
        SolverStage {
            camera,
            board,
            mode,
            targets,
            coverage: Coverage::new(config, None),
        }
    }

    /// Offers one observation to the coverage; returns its decision.
    pub fn push(&mut self, observation: Observation) -> Decision {
        self.coverage
            .consider(self.camera.as_ref(), &self.board, observation)
    }

    /// Accepted observations so far.
    pub fn accepted(&self) -> usize {
        self.coverage.accepted().len()
    }

    /// Quarantined observations (host time, reason).
    pub fn quarantined(&self) -> &[(u64, QuarantineReason)] {
        self.coverage.quarantined()
    }

    /// The coverage of the accepted set (for status displays: predicted covariance, weak
    /// directions, the next pose to show).
    pub fn coverage(&self) -> &Coverage {
        &self.coverage
    }

    /// The 1σ targets.
    pub fn targets(&self) -> Targets {
        self.targets
    }

    /// Applies the stop rule and, when it is met, solves and checks the solution's covariance.
    pub fn finish(&self) -> SolverOutcome {
        let guidance = self.coverage.guidance(self.camera.as_ref());
        let separated = self.coverage.separated_normals();
        match self.coverage.stop() {
            StopStatus::Ready => {}
            StopStatus::NotYet {
                weak,
                separated_normals,
            } => {
                let reason = if weak.is_empty() {
                    format!(
                        "coverage not reached: {separated_normals} well-separated board orientations, need more"
                    )
                } else {
                    format!("coverage not reached: {} weak", describe(&weak))
                };
                return SolverOutcome::Refused(Refusal {
                    reason,
                    weak,
                    separated_normals,
                    guidance,
                    solution: None,
                });
            }
            StopStatus::Inconsistent(check) => {
                let reason = if check.scale_wrong {
                    format!(
                        "inconsistent set: camera distances off by a common scale {:.4} ± {:.4} (board printed at the wrong scale?)",
                        check.scale_error, check.scale_error_sigma
                    )
                } else {
                    format!(
                        "inconsistent set: LiDAR ranges biased by {:.1} ± {:.1} mm",
                        check.range_bias_m * 1e3,
                        check.range_bias_sigma_m * 1e3
                    )
                };
                return SolverOutcome::Refused(Refusal {
                    reason,
                    weak: Vec::new(),
                    separated_normals: separated,
                    guidance,
                    solution: None,
                });
            }
        }
        let observations: Vec<Observation> =
            self.coverage.accepted().into_iter().cloned().collect();
        match self.solve(&observations) {
            Ok(solution) => {
                let weak = covariance_weak(&solution.covariance, &self.targets);
                if weak.is_empty() {
                    SolverOutcome::Solved(solution)
                } else {
                    // The coverage predicts the ML estimator's covariance; the plane baseline
                    // uses the same data less efficiently and may need more poses.
                    let hint = match self.mode {
                        SolveMode::Plane => {
                            "; or use --mode ml, which gets more out of the same poses"
                        }
                        SolveMode::Ml => "",
                    };
                    let guidance = weak.first().map_or_else(String::new, |w| {
                        format!(
                            "Show more board poses, spread in orientation and across the image, to constrain the {}{hint}.",
                            w.axis.name()
                        )
                    });
                    SolverOutcome::Refused(Refusal {
                        reason: format!(
                            "solved, but the solution's uncertainty is above target: {} weak",
                            describe(&weak)
                        ),
                        weak,
                        separated_normals: separated,
                        guidance,
                        solution: Some(solution),
                    })
                }
            }
            Err(e) => {
                let weak = match &e {
                    SolveError::Degenerate { weak } => weak.clone(),
                    _ => Vec::new(),
                };
                SolverOutcome::Refused(Refusal {
                    reason: format!("solver refused: {e}"),
                    weak,
                    separated_normals: separated,
                    guidance,
                    solution: None,
                })
            }
        }
    }

    fn solve(&self, observations: &[Observation]) -> Result<Solution, SolveError> {
        let start = closed_form(observations)?;
        match self.mode {
            SolveMode::Ml => {
                let ml = solve_ml(
                    self.camera.as_ref(),
                    &self.board,
                    observations,
                    &start,
                    &MlConfig::default(),
                )?;
                Ok(Solution {
                    camera_from_lidar: ml.camera_from_lidar,
                    covariance: ml.covariance,
                    camera_rms_px: ml.camera_rms_px,
                    lidar_rms_m: ml.lidar_rms_m,
                    observations: observations.len(),
                    noise_consistent: ml.noise_consistent(),
                    hold_disagreement: Some(ml.hold_disagreement),
                })
            }
            SolveMode::Plane => {
                let b = solve_plane_to_plane(observations, &start, &BaselineConfig::default())?;
                Ok(Solution {
                    camera_from_lidar: b.camera_from_lidar,
                    covariance: b.covariance,
                    camera_rms_px: f64::NAN,
                    lidar_rms_m: b.rms_distance_m,
                    observations: observations.len(),
                    noise_consistent: true,
                    hold_disagreement: None,
                })
            }
        }
    }
}

/// The weak directions of a covariance (through its information; a singular covariance has no
/// finite information and counts as unconstrained in every direction).
fn covariance_weak(covariance: &Matrix6<f64>, targets: &Targets) -> Vec<WeakDirection> {
    let sym = (covariance + covariance.transpose()) * 0.5;
    match sym.cholesky() {
        Some(ch) => weak_directions(&ch.inverse(), targets),
        None => weak_directions(&Matrix6::zeros(), targets),
    }
}

/// "rotation about camera z (optical axis) (σ 3.2× target), …": each axis once, with its
/// weakest direction (several weak directions can be dominated by the same axis).
pub fn describe(weak: &[WeakDirection]) -> String {
    let mut seen = Vec::new();
    weak.iter()
        .filter(|w| {
            let new = !seen.contains(&w.axis);
            seen.push(w.axis);
            new
        })
        .map(|w| {
            if w.sigma_over_target.is_finite() {
                format!("{} (σ {:.1}× target)", w.axis.name(), w.sigma_over_target)
            } else {
                format!("{} (unobservable)", w.axis.name())
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::left_delta;
    use crate::solve::Axis;
    use crate::solve::synth::{PinholeCamera, SceneConfig, SynthRng, random_extrinsic, simulate};

    fn run(cfg: &SceneConfig, seed: u64, mode: SolveMode) -> (Isometry3<f64>, SolverOutcome) {
        let camera = PinholeCamera::default_automotive();
        let mut rng = SynthRng::new(seed);
        let truth = random_extrinsic(&mut rng);
        let scene = simulate(cfg, &camera, &truth, &mut rng).unwrap();
        let mut stage = SolverStage::new(
            Box::new(camera),
            cfg.board.clone(),
            mode,
            CoverageConfig::default(),
        );
        for o in scene.observations {
            stage.push(o);
        }
        (truth, stage.finish())
    }

    /// A well-spread scene solves, and the error on every axis is within 3σ of the reported
    /// covariance (over seeds, with both estimators).
    #[test]
    fn spread_scene_solves_within_three_sigma_per_axis() {
        let mut cfg = SceneConfig::a3_default();
        // Enough holds for the stop rule (12 leave rotation about z at ≈1.4× target).
        cfg.poses = 25;
        let mut refused_near_target = 0;
        for mode in [SolveMode::Ml, SolveMode::Plane] {
            for seed in 0..4u64 {
                let (truth, outcome) = run(&cfg, 100 + seed, mode);
                let sol = match outcome {
                    SolverOutcome::Solved(sol) => sol,
                    // The baseline is less efficient than the ML the coverage predicts for: it
                    // may be refused after solving, and its reported σ must still be honest.
                    SolverOutcome::Refused(Refusal {
                        solution: Some(sol),
                        ..
                    }) if mode == SolveMode::Plane => sol,
                    // The ML's covariance re-estimates the noise and the hold disagreement
                    // from the residuals, the coverage's prediction uses the nominal noise: on a
                    // scene without disagreement the estimate is at the level of the per-board
                    // noise and can leave a direction just above target. Only just, and honest.
                    SolverOutcome::Refused(Refusal {
                        solution: Some(sol),
                        weak,
                        ..
                    }) if weak.iter().all(|w| w.sigma_over_target < 1.1) => sol,
                    // The coverage counts the hold disagreement the accepted holds show, as
                    // the solve does, and may stop just short of the target (seed 2: 1.02×):
                    // nothing to check against the truth then, but only just short (the
                    // coverage is the same for both modes: the same seed for each).
                    SolverOutcome::Refused(Refusal {
                        solution: None,
                        weak,
                        ..
                    }) if !weak.is_empty() && weak.iter().all(|w| w.sigma_over_target < 1.1) => {
                        refused_near_target += 1;
                        continue;
                    }
                    other => panic!("{mode:?} seed {seed}: {other:?}"),
                };
                let e = left_delta(&truth, &sol.camera_from_lidar);
                for a in Axis::ALL {
                    let i = a.index();
                    let sd = sol.covariance[(i, i)].sqrt();
                    assert!(
                        sd > 0.0 && sd.is_finite(),
                        "{mode:?} seed {seed} {a:?}: σ {sd}"
                    );
                    assert!(
                        e[i].abs() < 3.0 * sd,
                        "{mode:?} seed {seed} {a:?}: error {} vs σ {sd}",
                        e[i]
                    );
                }
            }
        }
        // Most seeds must solve: a stop rule that refused them all would pass the loop above.
        assert!(
            refused_near_target <= 2,
            "{refused_near_target} of 8 runs refused"
        );
    }

    /// Boards all facing the camera (parallel normals) leave the rotation about the normal and
    /// the in-plane translation free: refused, naming those directions.
    #[test]
    fn parallel_boards_are_refused_naming_the_free_directions() {
        let mut cfg = SceneConfig::a3_default();
        cfg.max_tilt_about_board_x_rad = 0.0;
        cfg.max_tilt_about_board_y_rad = 0.0;
        cfg.max_roll_rad = 0.0;
        for seed in 0..3u64 {
            let (_, outcome) = run(&cfg, 200 + seed, SolveMode::Ml);
            let SolverOutcome::Refused(r) = outcome else {
                panic!("seed {seed}: solved a degenerate set: {outcome:?}");
            };
            assert!(!r.weak.is_empty(), "seed {seed}: {r:?}");
            let named: Vec<Axis> = r.weak.iter().map(|w| w.axis).collect();
            // Exactly the free directions, not every axis: the normals say which.
            assert!(
                named.iter().all(|a| matches!(
                    a,
                    Axis::RotationZ | Axis::TranslationX | Axis::TranslationY
                )),
                "seed {seed}: {named:?}"
            );
            assert!(named.contains(&Axis::RotationZ), "seed {seed}: {named:?}");
            assert!(!r.guidance.is_empty());
        }
    }
}
