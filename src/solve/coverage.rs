//! Which observations to keep, when the set is good enough, and what pose to ask for next.
//!
//! The information about the extrinsic is additive over observations once each board pose is
//! marginalised (each board is its own nuisance), so every observation carries a 6×6 information
//! `I_i = L_i − L_i (C_i + L_i)⁻¹ L_i` (see [`super::ml`]) and the predicted covariance of the set is
//! `(Σ I_i)⁻¹`. Acceptance asks that a candidate both adds information (shrinks the predicted
//! covariance, measured in units of the targets) and is consistent with the noise and the rest;
//! otherwise it is quarantined with a [`QuarantineReason`].

use crate::board::Board;
use crate::camera::Projection;
use crate::geometry::rotation_angle_between;
use nalgebra::{Isometry3, Matrix3, Matrix6, SMatrix, Vector2, Vector3, Vector4};
use serde::{Deserialize, Serialize};

use super::closed_form::closed_form;
use super::ml::{
    HoldDisagreement, MeasuredTremor, MlConfig, marginal_information, observation_blocks,
    pad_variances, schur_information, solve_ml,
};
use super::model::{corner_in_board, corner_residual};
use super::{
    Axis, Observation, PlaneFit, Targets, WeakDirection, spd_inverse6, weak_directions,
    weak_directions_from_normals,
};

/// Thresholds of acceptance and of the stop rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CoverageConfig {
    /// 1σ targets of the stop rule.
    pub targets: Targets,
    /// Normals that must be pairwise separated by at least `min_normal_separation_rad`.
    pub min_separated_normals: usize,
    /// Separation that makes two board normals "different", radians.
    pub min_normal_separation_rad: f64,
    /// A candidate must shrink the trace of the target-scaled predicted covariance by this fraction.
    pub min_relative_gain: f64,
    /// A board pose within this angle of an accepted one …, radians.
    pub duplicate_angle_rad: f64,
    /// … and this distance is a near duplicate, metres.
    pub duplicate_distance_m: f64,
    /// Fewest LiDAR returns on the board.
    pub min_lidar_points: usize,
    /// Largest reprojection error of the PnP pose (robust σ per coordinate, from the median), in
    /// units of the corner σ.
    pub max_reprojection_rms_sigmas: f64,
    /// Largest RMS of the LiDAR plane fit, in units of the range σ.
    pub max_plane_rms_sigmas: f64,
    /// Largest Mahalanobis distance² (3 dof) between the camera's and the LiDAR's plane under the
    /// current extrinsic (16.27 = the 99.9 % point of χ²₃).
    pub max_plane_mismatch_chi2: f64,
    /// Largest |camera distance / LiDAR distance − 1| before the board is taken to be printed at
    /// the wrong scale.
    pub max_scale_error: f64,
    /// Largest constant range bias tolerated, metres.
    pub max_range_bias_m: f64,
}

impl Default for CoverageConfig {
    fn default() -> Self {
        CoverageConfig {
            targets: Targets::default(),
            min_separated_normals: 3,
            min_normal_separation_rad: 15_f64.to_radians(),
            min_relative_gain: 0.02,
            duplicate_angle_rad: 2_f64.to_radians(),
            duplicate_distance_m: 0.03,
            min_lidar_points: 30,
            max_reprojection_rms_sigmas: 3.0,
            max_plane_rms_sigmas: 3.0,
            max_plane_mismatch_chi2: 16.27,
            max_scale_error: 0.02,
            max_range_bias_m: 0.02,
        }
    }
}

/// Why an observation was not kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, thiserror::Error)]
pub enum QuarantineReason {
    /// The data is malformed (field and expectation).
    #[error("invalid data: {0}")]
    InvalidData(String),
    /// Too few LiDAR returns on the board.
    #[error("{points} LiDAR points on the board, need {needed}")]
    TooFewPoints {
        /// Returns on the board.
        points: usize,
        /// Returns needed.
        needed: usize,
    },
    /// The same board pose as an accepted observation (index into the accepted set).
    #[error("near duplicate of accepted observation {of}")]
    NearDuplicate {
        /// Index into the accepted set.
        of: usize,
    },
    /// It would not shrink the predicted covariance enough.
    #[error("adds too little information (covariance shrinks by {relative_gain:.3})")]
    NoInformation {
        /// Relative shrink of the target-scaled covariance trace it would give.
        relative_gain: f64,
    },
    /// The corners do not fit the board pose within the pixel noise.
    #[error("corner reprojection error is {rms_sigmas:.1} σ (median-based)")]
    PixelsInconsistent {
        /// RMS reprojection error in units of the corner σ.
        rms_sigmas: f64,
    },
    /// The LiDAR returns are not a plane within the range noise (a bent board, mixed returns).
    #[error("LiDAR plane fit RMS is {rms_sigmas:.1} σ")]
    RangesInconsistent {
        /// RMS of the plane fit in units of the range σ.
        rms_sigmas: f64,
    },
    /// Camera and LiDAR disagree about where the board is, beyond their uncertainties.
    #[error("camera and LiDAR planes disagree (χ² = {chi2:.1} for 3 dof)")]
    PlaneMismatch {
        /// Mahalanobis distance² of the plane difference (3 dof).
        chi2: f64,
    },
    /// The angles between this board's normal and the other accepted boards' normals differ
    /// between the camera and the LiDAR (an extrinsic keeps angles): the LiDAR took another
    /// plate. Judged before the set has an estimate, when the first boards are taken on trust.
    #[error(
        "its LiDAR normal is off the angles the camera sees to most other accepted boards (by {angle_deg:.1}° or more): another plate?"
    )]
    NormalsInconsistent {
        /// The smallest disagreement of its angle to another accepted board, degrees.
        angle_deg: f64,
    },
    /// The camera puts the board at a different distance than the LiDAR by a ratio that is not 1:
    /// the board is printed at another scale than `board.toml` says.
    #[error("board distance camera/LiDAR = {ratio:.3}: board printed at the wrong scale?")]
    BoardScale {
        /// Camera distance over LiDAR distance to the board plane.
        ratio: f64,
    },
}

/// What [`Coverage::consider`] decided.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Decision {
    /// Kept; the relative shrink of the predicted covariance (None before an estimate exists).
    Accepted {
        /// Relative shrink of the target-scaled covariance trace (None before an estimate).
        relative_gain: Option<f64>,
    },
    /// Not kept, with the reason.
    Quarantined(QuarantineReason),
}

/// The stop rule's verdict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum StopStatus {
    /// Every axis below target with enough separated normals: solve now.
    Ready,
    /// Keep collecting: the weak directions (weakest first) and the count of separated normals.
    NotYet {
        /// Directions above target, weakest first.
        weak: Vec<WeakDirection>,
        /// Pairwise well-separated board normals so far.
        separated_normals: usize,
    },
    /// The set is inconsistent as a whole (scale or range bias); more poses will not help.
    Inconsistent(SetCheck),
}

/// Set-level checks: a common scale error of the camera distances (wrong print scale) and a
/// common range bias of the LiDAR, estimated jointly with a translation correction from all
/// plane pairs: `d_l + n·t − d_c = n·δt + α d_c + b ∂y/∂b`, weighted by the distance variances.
/// `∂y/∂b` is the response of the LiDAR plane fit to all ranges lengthened together (a bias
/// shifts and tilts each fitted plane), which is what separates a bias from a forward shift.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SetCheck {
    /// Estimated relative distance error of the camera, α (0 = correct scale).
    pub scale_error: f64,
    /// Its 1σ.
    pub scale_error_sigma: f64,
    /// Estimated range bias, metres.
    pub range_bias_m: f64,
    /// Its 1σ.
    pub range_bias_sigma_m: f64,
    /// Whether the scale error is significant (> 3σ) and above the tolerance.
    pub scale_wrong: bool,
    /// Whether the range bias is significant (> 3σ) and above the tolerance.
    pub range_biased: bool,
}

/// Regularising prior on the scaled information (σ of 100 targets per axis), so that the gain of
/// a candidate is defined while some directions are still unobserved.
const GAIN_PRIOR_SCALED_INFORMATION: f64 = 1e-4;
/// How many σ of the four normals the camera's and the LiDAR's angle between two boards may
/// differ by before the pair is inconsistent.
const NORMAL_ANGLE_SIGMAS: f64 = 5.0;
/// What the angles may differ by beyond the normals' σ: the hold's tilt disagreement, well above
/// a hand's tremor (mrad), well below a wrong plate's usual tens of degrees.
const NORMAL_ANGLE_FLOOR_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;
/// Boards accepted without the information test when no estimate is given: the fewest among
/// which one wrong plate shows by its normal's angles to the others (see
/// `Coverage::drop_inconsistent_normals`).
const TRUSTED_BOARDS: usize = 4;
/// Fewest observations for the set-level scale and range-bias check (5 unknowns).
const SET_CHECK_MIN_OBSERVATIONS: usize = 7;

/// An accepted observation with what coverage needs of it.
#[derive(Debug, Clone)]
struct Kept {
    observation: Observation,
    information: Matrix6<f64>,
    /// The same without the border returns: what the ML adjustment's degeneracy check (on the
    /// planes alone) sees.
    planes_information: Matrix6<f64>,
}

/// The accepted set and its predicted covariance.
#[derive(Debug, Clone)]
pub struct Coverage {
    config: CoverageConfig,
    kept: Vec<Kept>,
    quarantined: Vec<(u64, QuarantineReason)>,
    estimate: Option<Isometry3<f64>>,
    /// Covariance of `estimate` (the ML solve's, or the predicted one about an explicit estimate).
    estimate_covariance: Option<Matrix6<f64>>,
    explicit_estimate: bool,
    /// The hold disagreement the last ML solve of the set estimated (beyond the measured
    /// tremor): it enters every observation's information, as in the solve's covariance.
    disagreement: HoldDisagreement,
    /// The tremor measured inside the accepted holds.
    tremor: MeasuredTremor,
}

impl Coverage {
    /// An empty set. `prior` is an extrinsic to linearise about until the set gives its own (the
    /// stored calibration, or a nominal mounting); without one the closed-form start of the
    /// accepted set is used once it exists.
    pub fn new(config: CoverageConfig, prior: Option<Isometry3<f64>>) -> Self {
        Coverage {
            config,
            kept: Vec::new(),
            quarantined: Vec::new(),
            estimate: prior,
            estimate_covariance: None,
            explicit_estimate: prior.is_some(),
            disagreement: HoldDisagreement::default(),
            tremor: MeasuredTremor::default(),
        }
    }

    /// The accepted observations.
    pub fn accepted(&self) -> Vec<&Observation> {
        self.kept.iter().map(|k| &k.observation).collect()
    }

    /// Quarantined observations (host time, reason).
    pub fn quarantined(&self) -> &[(u64, QuarantineReason)] {
        &self.quarantined
    }

    /// The extrinsic the information is linearised about.
    pub fn estimate(&self) -> Option<Isometry3<f64>> {
        self.estimate
    }

    /// Replaces the linearisation point (e.g. after an ML solve) and recomputes the information.
    pub fn set_estimate(
        &mut self,
        camera: &dyn Projection,
        board: &Board,
        camera_from_lidar: Isometry3<f64>,
    ) {
        self.estimate = Some(camera_from_lidar);
        self.explicit_estimate = true;
        self.refresh(camera, board);
    }

    fn refresh(&mut self, camera: &dyn Projection, board: &Board) {
        if !self.explicit_estimate {
            // The linearisation point and the reference of the consistency tests: the ML solve
            // of the accepted set (the closed form alone is not efficient, and its error would
            // exceed the predicted covariance the tests use).
            let obs: Vec<Observation> = self.kept.iter().map(|k| k.observation.clone()).collect();
            let start = closed_form(&obs).ok();
            let ml =
                start.and_then(|s| solve_ml(camera, board, &obs, &s, &MlConfig::default()).ok());
            self.estimate = ml.as_ref().map(|m| m.camera_from_lidar).or(start);
            if let Some(m) = &ml {
                self.disagreement = m.hold_disagreement;
            }
            self.estimate_covariance = ml.map(|m| m.covariance);
        }
        let obs: Vec<Observation> = self.kept.iter().map(|k| k.observation.clone()).collect();
        self.tremor = MeasuredTremor::pooled(&obs);
        if let Some(t) = self.estimate {
            let (disagreement, tremor) = (self.disagreement, self.tremor);
            for k in &mut self.kept {
                let variances = disagreement.full_variances()
                    + pad_variances(&tremor.hold_variances(&k.observation));
                k.information = observation_information_with_disagreement(
                    camera,
                    board,
                    &k.observation,
                    &t,
                    &variances,
                )
                .unwrap_or_else(|_| Matrix6::zeros());
                k.planes_information =
                    planes_information(camera, board, &k.observation, &t, &variances);
            }
        }
        if self.explicit_estimate {
            self.estimate_covariance = self.predicted_covariance();
        }
    }

    /// The first boards are accepted before there is an estimate to judge them by, and one wrong
    /// plate among them makes the set's estimate wrong, so that every later board's beams miss
    /// the board it predicts and add no information: nothing could be accepted again. Without an
    /// estimate given, an accepted board whose angles to most of the others disagree between the
    /// camera and the LiDAR is quarantined (one at a time, the worst first). Three boards cannot
    /// tell which one is wrong (a wrong normal can keep its angle to one of two others), so the
    /// first `TRUSTED_BOARDS` are accepted without the information test.
    fn drop_inconsistent_normals(&mut self) {
        while self.kept.len() >= TRUSTED_BOARDS {
            let planes: Vec<(PlaneFit, &PlaneFit)> = self
                .kept
                .iter()
                .map(|k| (k.observation.camera_plane(), &k.observation.lidar_plane))
                .collect();
            // Per board: how many others it disagrees with, and its smallest disagreement.
            let judged = planes.iter().enumerate().map(|(i, a)| {
                planes.iter().enumerate().filter(|(j, _)| *j != i).fold(
                    (0usize, f64::INFINITY),
                    |(n, min), (_, b)| {
                        let (diff, gate) = normal_angle_disagreement(a, b);
                        (n + usize::from(diff > gate), min.min(diff))
                    },
                )
            });
            let others = planes.len() - 1;
            let worst = judged
                .enumerate()
                .filter(|(_, (n, _))| 2 * n > others)
                .max_by(|(_, (n, a)), (_, (m, b))| n.cmp(m).then(a.total_cmp(b)));
            let Some((i, (_, diff))) = worst else {
                return;
            };
            let removed = self.kept.remove(i);
            let reason = QuarantineReason::NormalsInconsistent {
                angle_deg: diff.to_degrees(),
            };
            tracing::info!(
                host_time_ns = removed.observation.host_time_ns,
                %reason,
                "accepted observation quarantined"
            );
            self.quarantined
                .push((removed.observation.host_time_ns, reason));
        }
    }

    /// Sets the hold disagreement the set's observations are weighed with (an explicit
    /// estimate's caller has it from its own ML solve; without one the set's solve gives it).
    pub fn set_hold_disagreement(
        &mut self,
        camera: &dyn Projection,
        board: &Board,
        disagreement: HoldDisagreement,
    ) {
        self.disagreement = disagreement;
        self.refresh(camera, board);
    }

    /// The disagreement variances (board frame) an observation's range block is integrated
    /// over: the estimated one plus what its hold's tremor leaves.
    fn disagreement_variances(&self, o: &Observation) -> nalgebra::Vector6<f64> {
        self.disagreement.full_variances() + pad_variances(&self.tremor.hold_variances(o))
    }

    /// Information about the extrinsic of the accepted set.
    pub fn information(&self) -> Matrix6<f64> {
        self.kept.iter().map(|k| k.information).sum()
    }

    /// Predicted covariance of the extrinsic, if every direction is observed.
    pub fn predicted_covariance(&self) -> Option<Matrix6<f64>> {
        spd_inverse6(&self.information())
    }

    /// Decides about a candidate and keeps it when accepted.
    pub fn consider(
        &mut self,
        camera: &dyn Projection,
        board: &Board,
        observation: Observation,
    ) -> Decision {
        let decision = self.judge(camera, board, &observation);
        match &decision {
            Decision::Accepted { .. } => {
                let variances = self.disagreement_variances(&observation);
                let information = self
                    .estimate
                    .and_then(|t| {
                        observation_information_with_disagreement(
                            camera,
                            board,
                            &observation,
                            &t,
                            &variances,
                        )
                        .ok()
                    })
                    .unwrap_or_else(Matrix6::zeros);
                let planes_information = self.estimate.map_or_else(Matrix6::zeros, |t| {
                    planes_information(camera, board, &observation, &t, &variances)
                });
                self.kept.push(Kept {
                    observation,
                    information,
                    planes_information,
                });
                if !self.explicit_estimate {
                    self.drop_inconsistent_normals();
                }
                self.refresh(camera, board);
            }
            Decision::Quarantined(reason) => {
                tracing::debug!(%reason, "observation quarantined");
                self.quarantined
                    .push((observation.host_time_ns, reason.clone()));
            }
        }
        decision
    }

    fn judge(&self, camera: &dyn Projection, board: &Board, o: &Observation) -> Decision {
        let q = Decision::Quarantined;
        if let Err(reason) = validate(board, o) {
            return q(reason);
        }
        if o.lidar_points.len() < self.config.min_lidar_points {
            return q(QuarantineReason::TooFewPoints {
                points: o.lidar_points.len(),
                needed: self.config.min_lidar_points,
            });
        }
        let rms = reprojection_rms_px(camera, board, o);
        if rms / o.sigma_px > self.config.max_reprojection_rms_sigmas {
            return q(QuarantineReason::PixelsInconsistent {
                rms_sigmas: rms / o.sigma_px,
            });
        }
        if o.lidar_plane.rms_m / o.sigma_range_m > self.config.max_plane_rms_sigmas {
            return q(QuarantineReason::RangesInconsistent {
                rms_sigmas: o.lidar_plane.rms_m / o.sigma_range_m,
            });
        }
        for (i, k) in self.kept.iter().enumerate() {
            let a = &k.observation.camera_from_board;
            if rotation_angle_between(a, &o.camera_from_board) < self.config.duplicate_angle_rad
                && (a.translation.vector - o.camera_from_board.translation.vector).norm()
                    < self.config.duplicate_distance_m
            {
                return q(QuarantineReason::NearDuplicate { of: i });
            }
        }
        let Some(t) = self.estimate else {
            return Decision::Accepted {
                relative_gain: None,
            };
        };
        if !self.explicit_estimate && self.kept.len() < TRUSTED_BOARDS {
            // Not yet enough boards to find a wrong plate among them: judging this one by an
            // estimate that may rest on one could quarantine every later board.
            return Decision::Accepted {
                relative_gain: None,
            };
        }
        // Consistency with the set needs the set's estimate to be known well enough to judge.
        if let Some(cov) = self.estimate_covariance {
            let (ratio, chi2) = plane_agreement(o, &t, Some(&cov));
            // The scale check first: a wrongly printed board also fails the plane test, but this
            // names the cause. It needs the disagreement to be both large and significant.
            if (ratio - 1.0).abs() > self.config.max_scale_error
                && chi2 > self.config.max_plane_mismatch_chi2
            {
                return q(QuarantineReason::BoardScale { ratio });
            }
            if chi2 > self.config.max_plane_mismatch_chi2 {
                return q(QuarantineReason::PlaneMismatch { chi2 });
            }
        }
        let variances = self.disagreement_variances(o);
        let Ok(info) = observation_information_with_disagreement(camera, board, o, &t, &variances)
        else {
            return q(QuarantineReason::InvalidData(
                "corner index outside the board".into(),
            ));
        };
        let gain = relative_gain(&self.information(), &info, &self.config.targets);
        if gain < self.config.min_relative_gain {
            return q(QuarantineReason::NoInformation {
                relative_gain: gain,
            });
        }
        Decision::Accepted {
            relative_gain: Some(gain),
        }
    }

    /// Board normals (camera frame) of the accepted set that are pairwise separated: a greedy count.
    pub fn separated_normals(&self) -> usize {
        let mut reps: Vec<Vector3<f64>> = Vec::new();
        for k in &self.kept {
            let n = k.observation.camera_plane().normal;
            if reps
                .iter()
                .all(|r| r.angle(&n) >= self.config.min_normal_separation_rad)
            {
                reps.push(n);
            }
        }
        reps.len()
    }

    /// The stop rule: predicted 1σ below target on every axis (in every direction, in fact), with
    /// at least `min_separated_normals` well-separated board normals, and a consistent set.
    pub fn stop(&self) -> StopStatus {
        if let (Some(t), true) = (self.estimate, self.kept.len() >= SET_CHECK_MIN_OBSERVATIONS) {
            let obs: Vec<&Observation> = self.kept.iter().map(|k| &k.observation).collect();
            if let Some(check) = set_check(&obs, &t, &self.config)
                && (check.scale_wrong || check.range_biased)
            {
                return StopStatus::Inconsistent(check);
            }
        }
        let weak = match self.estimate {
            // The ML adjustment refuses a set whose planes leave a direction unobservable (its
            // first round is the planes'), however well the border returns pin it: those
            // directions are named too.
            Some(_) => {
                let mut weak = weak_directions(&self.information(), &self.config.targets);
                if MlConfig::default().board_edges {
                    let planes: Matrix6<f64> = self.kept.iter().map(|k| k.planes_information).sum();
                    weak.extend(super::unobservable_directions(
                        &planes,
                        &self.config.targets,
                    ));
                }
                weak.sort_by(|a, b| b.sigma_over_target.total_cmp(&a.sigma_over_target));
                weak
            }
            // No estimate to linearise about (the closed form needs three non-parallel
            // planes): the board normals alone say which directions are missing.
            None => weak_directions_from_normals(
                &self
                    .kept
                    .iter()
                    .map(|k| k.observation.camera_plane().normal)
                    .collect::<Vec<_>>(),
                self.config.min_normal_separation_rad,
            ),
        };
        let separated = self.separated_normals();
        if weak.is_empty() && separated >= self.config.min_separated_normals {
            StopStatus::Ready
        } else {
            StopStatus::NotYet {
                weak,
                separated_normals: separated,
            }
        }
    }

    /// One sentence for the technician: what pose to show next.
    pub fn guidance(&self, camera: &dyn Projection) -> String {
        let normals: Vec<Vector3<f64>> = self
            .kept
            .iter()
            .map(|k| k.observation.camera_plane().normal)
            .collect();
        let weak = match self.stop() {
            StopStatus::Ready => return "Coverage is complete; hold still while it solves.".into(),
            StopStatus::Inconsistent(c) if c.scale_wrong => {
                return "The board seems printed at the wrong scale; measure a square and fix board.toml.".into();
            }
            StopStatus::Inconsistent(_) => {
                return "The LiDAR ranges look biased; check the sensor before calibrating.".into();
            }
            StopStatus::NotYet { weak, .. } => weak,
        };
        // Before an estimate exists the information is empty: ask for the normal spread the
        // closed form needs.
        let axis = if self.estimate.is_none() {
            None
        } else {
            weak.first().map(|w| w.axis)
        };
        let action = action_for(axis, &normals);
        let region = least_covered_region(camera, &self.kept);
        let closer = match axis {
            Some(Axis::TranslationX | Axis::TranslationY | Axis::TranslationZ) => "closer, ",
            _ => "",
        };
        format!("{action}, held {closer}in the {region} of the image.")
    }
}

/// The action that adds information about `axis`, given the normals seen so far.
fn action_for(axis: Option<Axis>, normals: &[Vector3<f64>]) -> String {
    let mean_abs = |f: fn(&Vector3<f64>) -> f64| {
        normals.iter().map(f).map(f64::abs).sum::<f64>() / normals.len().max(1) as f64
    };
    let (nx, ny) = (mean_abs(|n| n.x), mean_abs(|n| n.y));
    // Tilting about the board's vertical axis gives the normal an x component (seen by
    // translation x and rotations about y and z); about its horizontal axis, a y component.
    let about_vertical = "Tilt the board about its vertical axis (turn it to face left or right)";
    let about_horizontal =
        "Tilt the board about its horizontal axis (top towards or away from the camera)";
    match axis {
        Some(Axis::TranslationX | Axis::RotationY) => about_vertical.into(),
        Some(Axis::TranslationY | Axis::RotationX) => about_horizontal.into(),
        Some(Axis::TranslationZ) => "Hold the board facing the camera".into(),
        Some(Axis::RotationZ) | None => {
            if nx <= ny {
                about_vertical.into()
            } else {
                about_horizontal.into()
            }
        }
    }
}

/// The 3×3 image cell with the fewest board centres so far, named ("lower left", "centre").
fn least_covered_region(camera: &dyn Projection, kept: &[Kept]) -> &'static str {
    const NAMES: [[&str; 3]; 3] = [
        ["upper left", "top middle", "upper right"],
        ["left middle", "centre", "right middle"],
        ["lower left", "bottom middle", "lower right"],
    ];
    let [w, h] = camera.image_size();
    let mut counts = [[0usize; 3]; 3];
    for k in kept {
        let centre = k
            .observation
            .corners
            .iter()
            .map(|c| c.pixel)
            .sum::<Vector2<f64>>()
            / k.observation.corners.len().max(1) as f64;
        let col = ((centre.x / f64::from(w.max(1)) * 3.0)
            .floor()
            .clamp(0.0, 2.0)) as usize;
        let row = ((centre.y / f64::from(h.max(1)) * 3.0)
            .floor()
            .clamp(0.0, 2.0)) as usize;
        if let Some(c) = counts.get_mut(row).and_then(|r| r.get_mut(col)) {
            *c += 1;
        }
    }
    // Corners first: they add the most lever arm; the centre last.
    let order = [
        (2, 0),
        (0, 2),
        (0, 0),
        (2, 2),
        (1, 0),
        (1, 2),
        (0, 1),
        (2, 1),
        (1, 1),
    ];
    let mut best = (usize::MAX, "centre");
    for (r, c) in order {
        let n = counts.get(r).and_then(|x| x.get(c)).copied().unwrap_or(0);
        let name = NAMES
            .get(r)
            .and_then(|x| x.get(c))
            .copied()
            .unwrap_or("centre");
        if n < best.0 {
            best = (n, name);
        }
    }
    best.1
}

/// Checks that an observation is well formed.
pub fn validate(board: &Board, o: &Observation) -> Result<(), QuarantineReason> {
    let bad = |s: &str| Err(QuarantineReason::InvalidData(s.to_string()));
    if !(o.sigma_px.is_finite() && o.sigma_px > 0.0) {
        return bad("sigma_px: expected a positive pixel noise");
    }
    if !(o.sigma_range_m.is_finite() && o.sigma_range_m > 0.0) {
        return bad("sigma_range_m: expected a positive range noise");
    }
    if o.corners.len() < 4 {
        return bad("corners: expected at least 4 corners");
    }
    if o.corners.iter().any(|c| {
        corner_in_board(board, c.index).is_none() || !c.pixel.iter().all(|v| v.is_finite())
    }) {
        return bad("corners: expected finite pixels with indices inside the board");
    }
    if o.lidar_points.iter().any(|p| {
        !(p.range_m.is_finite() && p.beam_origin_in_lidar.iter().all(|v| v.is_finite()))
            || (p.beam_direction_in_lidar.norm() - 1.0).abs() > 1e-6
    }) {
        return bad("lidar_points: expected finite ranges and unit beam directions");
    }
    if !(o.lidar_plane.d_m.is_finite() && (o.lidar_plane.normal.norm() - 1.0).abs() < 1e-6) {
        return bad("lidar_plane: expected a unit normal and a finite distance");
    }
    Ok(())
}

/// Median of χ²₂: a corner's squared residual norm is σ²·χ²₂ for σ per coordinate.
const MEDIAN_CHI2_2DOF: f64 = 1.386;

/// Reprojection error of the corners under the observation's own board pose, as a robust σ per
/// coordinate in pixels (from the median squared residual norm). The check it feeds is for an
/// observation whose corners do not fit its pose or its σ at all (a mislabelled grid, a σ that
/// is not the corners'); a few corners near a finger, tenths of a pixel off, are the robust
/// adjustment's to down-weight and would otherwise dominate an RMS.
fn reprojection_rms_px(camera: &dyn Projection, board: &Board, o: &Observation) -> f64 {
    let mut sq: Vec<f64> = o
        .corners
        .iter()
        .filter_map(|c| {
            corner_in_board(board, c.index)
                .and_then(|x| corner_residual(camera, &o.camera_from_board, &x, &c.pixel))
                .map(|(r, _)| r.norm_squared())
        })
        .collect();
    sq.sort_unstable_by(f64::total_cmp);
    sq.get(sq.len() / 2)
        .map_or(f64::INFINITY, |m| (m / MEDIAN_CHI2_2DOF).sqrt())
}

/// The corner and range information blocks of one observation at its own board pose and nominal
/// noise.
fn own_blocks(
    camera: &dyn Projection,
    board: &Board,
    o: &Observation,
    camera_from_lidar: &Isometry3<f64>,
) -> Result<(Matrix6<f64>, Matrix6<f64>), super::SolveError> {
    own_blocks_with(
        camera,
        board,
        o,
        camera_from_lidar,
        MlConfig::default().board_edges,
    )
}

/// [`own_blocks`] with or without the border returns.
fn own_blocks_with(
    camera: &dyn Projection,
    board: &Board,
    o: &Observation,
    camera_from_lidar: &Isometry3<f64>,
    board_edges: bool,
) -> Result<(Matrix6<f64>, Matrix6<f64>), super::SolveError> {
    observation_blocks(
        camera,
        board,
        o,
        camera_from_lidar,
        &o.camera_from_board,
        o.sigma_px,
        o.sigma_range_m,
        board_edges,
    )
}

/// [`observation_information_with_disagreement`] of the planes alone (no border returns); zero
/// when it cannot be formed.
fn planes_information(
    camera: &dyn Projection,
    board: &Board,
    o: &Observation,
    camera_from_lidar: &Isometry3<f64>,
    variances: &nalgebra::Vector6<f64>,
) -> Matrix6<f64> {
    own_blocks_with(camera, board, o, camera_from_lidar, false).map_or_else(
        |_| Matrix6::zeros(),
        |(c, l)| marginal_information(board, &o.camera_from_board, &c, &l, variances),
    )
}

/// The Schur-complemented information of one observation about the extrinsic, at the
/// observation's own board pose and the given extrinsic, with its nominal noise.
pub fn observation_information(
    camera: &dyn Projection,
    board: &Board,
    o: &Observation,
    camera_from_lidar: &Isometry3<f64>,
) -> Result<Matrix6<f64>, super::SolveError> {
    let (c, l) = own_blocks(camera, board, o, camera_from_lidar)?;
    Ok(schur_information(&[c], &[l]))
}

/// [`observation_information`] with a disagreement between the sensors' board poses of the
/// given variances (board frame `[φ_x, φ_y, w_z, w_x, w_y, φ_z]`, as [`marginal_information`])
/// integrated out, as the ML solve's covariance has it: what the observation adds to the
/// solve's information.
pub fn observation_information_with_disagreement(
    camera: &dyn Projection,
    board: &Board,
    o: &Observation,
    camera_from_lidar: &Isometry3<f64>,
    variances: &nalgebra::Vector6<f64>,
) -> Result<Matrix6<f64>, super::SolveError> {
    let (c, l) = own_blocks(camera, board, o, camera_from_lidar)?;
    Ok(marginal_information(
        board,
        &o.camera_from_board,
        &c,
        &l,
        variances,
    ))
}

/// How far the angle between two boards' normals differs between the camera's planes and the
/// LiDAR's (radians), and the gate it is judged by: `NORMAL_ANGLE_SIGMAS` times the σ of the four
/// normals (each its whole tangent variance, on the safe side) plus `NORMAL_ANGLE_FLOOR_RAD`.
fn normal_angle_disagreement(a: &(PlaneFit, &PlaneFit), b: &(PlaneFit, &PlaneFit)) -> (f64, f64) {
    let variance = |p: &PlaneFit| p.covariance.fixed_view::<3, 3>(0, 0).trace().max(0.0);
    let camera = a.0.normal.angle(&b.0.normal);
    let lidar = a.1.normal.angle(&b.1.normal);
    let sigma = (variance(&a.0) + variance(&b.0) + variance(a.1) + variance(b.1)).sqrt();
    (
        (camera - lidar).abs(),
        NORMAL_ANGLE_SIGMAS * sigma + NORMAL_ANGLE_FLOOR_RAD,
    )
}

/// Relative shrink of the trace of the target-scaled predicted covariance when `candidate` is
/// added to `current` (a weak prior regularises unobserved directions).
pub fn relative_gain(current: &Matrix6<f64>, candidate: &Matrix6<f64>, targets: &Targets) -> f64 {
    let inv = Matrix6::from_diagonal(&targets.scale().map(|x| 1.0 / x));
    let prior = Matrix6::identity() * GAIN_PRIOR_SCALED_INFORMATION;
    let before = spd_inverse6(&(inv * current * inv + prior)).map(|m| m.trace());
    let after = spd_inverse6(&(inv * (current + candidate) * inv + prior)).map(|m| m.trace());
    match (before, after) {
        (Some(b), Some(a)) if b > 0.0 => 1.0 - a / b,
        _ => 0.0,
    }
}

/// The camera's plane against the LiDAR's mapped into the camera frame: the distance ratio
/// `d_c / d'` and the Mahalanobis distance² of the difference (normal tangent components and
/// distance) under both plane covariances and, if given, the extrinsic's.
fn plane_agreement(
    o: &Observation,
    t: &Isometry3<f64>,
    extrinsic_cov: Option<&Matrix6<f64>>,
) -> (f64, f64) {
    let cam = o.camera_plane();
    let n_pred = t.rotation * o.lidar_plane.normal;
    let d_pred = o.lidar_plane.d_m + n_pred.dot(&t.translation.vector);
    let r = Vector4::new(
        cam.normal.x - n_pred.x,
        cam.normal.y - n_pred.y,
        cam.normal.z - n_pred.z,
        cam.d_m - d_pred,
    );
    let rot = t.rotation.to_rotation_matrix().into_inner();
    let mut jl = nalgebra::Matrix4::zeros();
    jl.fixed_view_mut::<3, 3>(0, 0).copy_from(&rot);
    jl.fixed_view_mut::<1, 3>(3, 0)
        .copy_from(&(t.translation.vector.transpose() * rot));
    jl.m44 = 1.0;
    let mut cov = cam.covariance + jl * o.lidar_plane.covariance * jl.transpose();
    if let Some(ce) = extrinsic_cov {
        let mut je = SMatrix::<f64, 4, 6>::zeros();
        je.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&crate::geometry::skew(&n_pred));
        je.fixed_view_mut::<1, 3>(3, 3)
            .copy_from(&(-n_pred.transpose()));
        cov += je * ce * je.transpose();
    }
    // Reduce to the 3 dof that exist: the normal's two tangent components and the distance.
    let (e1, e2) = super::plane::tangent_basis(&cam.normal);
    let mut p = SMatrix::<f64, 3, 4>::zeros();
    p.fixed_view_mut::<1, 3>(0, 0).copy_from(&e1.transpose());
    p.fixed_view_mut::<1, 3>(1, 0).copy_from(&e2.transpose());
    p.m34 = 1.0;
    let r3 = p * r;
    let c3: Matrix3<f64> = p * cov * p.transpose();
    let chi2 = c3
        .cholesky()
        .map(|c| r3.dot(&c.solve(&r3)))
        .unwrap_or(f64::INFINITY);
    (cam.d_m / d_pred, chi2)
}

/// The set-level scale and range-bias check (see [`SetCheck`]). `None` with too few
/// observations or a singular system.
pub fn set_check(
    observations: &[&Observation],
    t: &Isometry3<f64>,
    config: &CoverageConfig,
) -> Option<SetCheck> {
    if observations.len() < SET_CHECK_MIN_OBSERVATIONS {
        return None;
    }
    let mut h = SMatrix::<f64, 5, 5>::zeros();
    let mut g = SMatrix::<f64, 5, 1>::zeros();
    let mut rows = Vec::with_capacity(observations.len());
    for o in observations {
        let cam = o.camera_plane();
        let n_pred = t.rotation * o.lidar_plane.normal;
        let y = o.lidar_plane.d_m + n_pred.dot(&t.translation.vector) - cam.d_m;
        // The effect of a unit range bias on y, through the LiDAR plane fit itself (the bias
        // moves every return along its beam, shifting and tilting the fitted plane).
        let bias_effect = range_bias_effect(o, t)?;
        let a = SMatrix::<f64, 5, 1>::from_column_slice(&[
            cam.normal.x,
            cam.normal.y,
            cam.normal.z,
            cam.d_m,
            bias_effect,
        ]);
        let var = cam.covariance.m44 + o.lidar_plane.covariance.m44;
        let w = 1.0 / var.max(1e-12);
        h += a * a.transpose() * w;
        g += a * (y * w);
        rows.push((a, y, w));
    }
    let chol = h.cholesky()?;
    let x = chol.solve(&g);
    let cov = chol.inverse();
    // Scale the covariance by the fit's χ²/dof when it exceeds 1: the plane covariances leave
    // out model errors (they are first order), and a check must not cry wolf on them.
    let dof = (rows.len() as f64 - 5.0).max(1.0);
    let chi2: f64 = rows
        .iter()
        .map(|(a, y, w)| (y - a.dot(&x)).powi(2) * w)
        .sum();
    let factor = (chi2 / dof).max(1.0);
    let alpha = x.get(3).copied()?;
    let bias = x.get(4).copied()?;
    let s_alpha = (cov.get((3, 3)).copied()? * factor).sqrt();
    let s_bias = (cov.get((4, 4)).copied()? * factor).sqrt();
    Some(SetCheck {
        scale_error: alpha,
        scale_error_sigma: s_alpha,
        range_bias_m: bias,
        range_bias_sigma_m: s_bias,
        scale_wrong: alpha.abs() > 3.0 * s_alpha && alpha.abs() > config.max_scale_error,
        range_biased: bias.abs() > 3.0 * s_bias && bias.abs() > config.max_range_bias_m,
    })
}

/// Range step of the numerical derivative in [`range_bias_effect`], metres.
const BIAS_PROBE_M: f64 = 1e-3;

/// ∂y/∂b for one observation: refit the LiDAR plane with every range longer by a probe step.
fn range_bias_effect(o: &Observation, t: &Isometry3<f64>) -> Option<f64> {
    let shifted: Vec<super::LidarPoint> = o
        .lidar_points
        .iter()
        .map(|p| super::LidarPoint {
            p_in_lidar: p.p_in_lidar + p.beam_direction_in_lidar * BIAS_PROBE_M,
            range_m: p.range_m + BIAS_PROBE_M,
            ..*p
        })
        .collect();
    // The plane as fitted (its normal and distance), before and after the probe; the fit's own
    // noise model does not matter for the derivative.
    let before = super::plane::fit_lidar_plane(&o.lidar_points, o.sigma_range_m)?;
    let after = super::plane::fit_lidar_plane(&shifted, o.sigma_range_m)?;
    let cam = o.camera_plane();
    let y_of = |pl: &super::PlaneFit| {
        let n_pred = t.rotation * pl.normal;
        pl.d_m + n_pred.dot(&t.translation.vector) - cam.d_m
    };
    Some((y_of(&after) - y_of(&before)) / BIAS_PROBE_M)
}
