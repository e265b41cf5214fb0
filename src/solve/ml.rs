//! The default estimator: maximum-likelihood joint adjustment of `camera_from_lidar` and every
//! board pose from corner pixels (through the lens model), LiDAR ranges along each beam and,
//! optionally, the LiDAR returns on the board's border (where the outline is; see
//! [`super::model`]).
//!
//! With [`MlConfig::board_edges`] (off by default, see there why), the border
//! returns enter as each side's offset and direction from the second noise round on (the first,
//! the planes' alone, brings the poses close enough to tell the sides); like the ranges they
//! touch the board and the extrinsic with Jacobians of opposite sign, so they add to `L_i`
//! below, with each hold's outline inflation eliminated. They tie what planes leave weak, the
//! in-plane position and the rotation about the normal of each board: on synthetic
//! observations (`planecal bench accuracy --seeds 20 --holds 10`) the translation error went
//! from 2.3, 3.5, 1.1 mm to 0.5, 0.4, 0.3 mm.
//!
//! Cost: `Σ ρ(‖(π(B_i X_j) − u_ij) / σ_px‖) + Σ ρ((ρ_k − ρ*_k(T, B_i)) / σ_r)` (see [`super::model`]
//! for the range likelihood), ρ the robust loss. Sparse structure: camera residuals touch only
//! their board, range residuals touch their board and the extrinsic with Jacobians of opposite sign,
//! so each board contributes two 6×6 blocks (`C_i` from corners, `L_i` from ranges) and the normal
//! equations
//! ```text
//! [ ΣL_i   −L_1 … −L_m ] [δT ]     [ g_T ]
//! [ −L_i  C_i + L_i    ] [δB_i] = −[ g_Bi]
//! ```
//! are solved by the Schur complement over the board poses, `S = Σ (L_i − L_i (C_i + L_i)⁻¹ L_i)`,
//! with Levenberg–Marquardt damping. `S` (undamped, at the optimum, with the re-estimated noise
//! scales) is the extrinsic's information; its inverse is the reported covariance.
//!
//! Noise scales: each sensor's σ is the nominal one (from the observations) times a factor
//! re-estimated from the inlier residuals with the degrees of freedom each sensor's residuals
//! spend on the parameters (the trace of the hat matrix per sensor), iterated with the weights.
//!
//! # The hold disagreement (a per-board random effect)
//!
//! A hand-held board is not still: the camera's frames and the LiDAR's scans sample it at
//! different instants, so within one hold the board pose the LiDAR's returns lie on differs from
//! the one the corners give by a small rigid motion. Thousands of returns pin a plane far finer
//! than that motion, so a model that shares one pose per hold between the sensors is
//! overconfident. The LiDAR is therefore taken to see board `i` at `B_i · exp(η_i)`, η_i a motion
//! in the board frame about the board's centre along the three directions a plane can show (tilt
//! about the board's x and y, offset along its normal), `η_i ~ N(0, Q)` with
//! `Q = diag(σ_tilt², σ_tilt², σ_offset²)` the same for every hold (a hand's tremor does not
//! depend on where the board is held). η_i is integrated out in closed form: with `δ = A_i η_i`
//! its left perturbation (camera frame, covariance `Q_i = A_i Q A_iᵀ`), each board's range block
//! and gradient become `L̃ = L − L K L`, `g̃ = g − L K g` with `K = (I + Q_i L)⁻¹ Q_i` (Woodbury on
//! the range residuals' covariance `I + J Q_i Jᵀ`), which adds `Q_i` to the LiDAR plane's
//! covariance; the Schur complement is then taken as before. `Q` is estimated from the data, as
//! the noise scales are: the per-hold disagreement of the two sensors' planes, with the board
//! pose integrated out (information `M_i` and score `b_i` about η_i), is `N(0, M_i⁻¹ + Q)`, and
//! `Q` is its maximum-likelihood value by EM (`Q ← mean_i(μ_i μ_iᵀ + Σ_i)` over the posterior
//! `Σ_i = (M_i + Q⁻¹)⁻¹`, `μ_i = Σ_i b_i`). Nothing about the tremor's size, frequency or kind is
//! assumed: with a still board `Q` goes to (nearly) zero and the model is the shared-pose one.
//!
//! With the border returns, η_i has three more directions, the ones only they show: the shift
//! within the plane along the board's x and y and the turn about its normal, with
//! `σ_in², σ_in², σ_spin²` in `Q`, estimated by the same EM (planes alone hold them at zero).
//! The hand moves the board within its plane as much as across it; a side's offset is pinned to
//! a fraction of a millimetre, finer than that motion, and without these directions the
//! covariance was overconfident on tremulous holds (`planecal bench accuracy --recordings 20
//! --tremor-mm 1`: mean NEES 23.7 with the three directions, against 10 without tremor).

use crate::board::Board;
use crate::camera::Projection;
use crate::geometry::perturb_left;
use nalgebra::{Isometry3, Matrix6, Point3, SMatrix, SVector, Vector3, Vector6};

use super::model::{
    EdgeSide, RangeModel, corner_in_board, corner_residual, edge_measurements, inside_outline,
};
use super::{
    Observation, SolveError, Targets, refuse_if_degenerate, spd_inverse6, weak_directions,
};

/// The robust loss on residuals normalised by their noise scale.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum RobustLoss {
    /// Plain least squares.
    None,
    /// Huber with threshold `k` (in σ).
    Huber {
        /// Threshold, σ.
        k: f64,
    },
    /// Cauchy with scale `c` (in σ).
    Cauchy {
        /// Scale, σ.
        c: f64,
    },
}

impl RobustLoss {
    /// ρ(r).
    pub fn rho(&self, r: f64) -> f64 {
        match *self {
            RobustLoss::None => 0.5 * r * r,
            RobustLoss::Huber { k } => {
                if r.abs() <= k {
                    0.5 * r * r
                } else {
                    k * r.abs() - 0.5 * k * k
                }
            }
            RobustLoss::Cauchy { c } => 0.5 * c * c * (1.0 + (r / c).powi(2)).ln(),
        }
    }

    /// IRLS weight ψ(r)/r.
    pub fn weight(&self, r: f64) -> f64 {
        match *self {
            RobustLoss::None => 1.0,
            RobustLoss::Huber { k } => {
                if r.abs() <= k {
                    1.0
                } else {
                    k / r.abs()
                }
            }
            RobustLoss::Cauchy { c } => 1.0 / (1.0 + (r / c).powi(2)),
        }
    }
}

/// Settings of the ML adjustment.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MlConfig {
    /// Robust loss on normalised residuals.
    pub loss: RobustLoss,
    /// Residuals beyond this many σ (after the first noise estimate) are outliers: weight zero.
    pub outlier_sigmas: f64,
    /// Levenberg–Marquardt iterations per noise round.
    pub max_iterations: usize,
    /// Re-estimate the noise scales from the residuals (else keep the nominal σ's).
    pub reestimate_noise: bool,
    /// Rounds of noise re-estimation.
    pub noise_rounds: usize,
    /// LiDAR returns whose hit point falls this far outside the board outline are outliers, metres.
    pub outline_margin_m: f64,
    /// Model and estimate the per-hold disagreement between the sensors' board poses (see the
    /// module docs); else one pose per hold is shared exactly.
    pub model_hold_disagreement: bool,
    /// Use the LiDAR returns on the board's border (`Observation::lidar_edge_points`, see
    /// [`super::model`]) as evidence of where the board's outline is; else planes only.
    ///
    /// Off by default. On synthetic observations (`planecal bench accuracy --seeds 20
    /// --holds 10`) they cut the translation error from 2.3, 3.5, 1.1 mm to 0.5, 0.4, 0.3 mm
    /// with an honest covariance (mean NEES 3.8). On simulated recordings through the
    /// extractor (`--recordings 20 --tremor-mm 1`, all observations) 0.53, 0.48, 0.37 mm and
    /// 0.014, 0.015, 0.019° with mean NEES 6.8 (largest 20.9), against 1.05, 1.33, 0.48 mm and
    /// 0.027, 0.014, 0.064° (NEES 3.4) with the planes only (they were at NEES 214 until the
    /// scan grid's azimuth step was read right and the hold disagreement given its in-plane
    /// directions); without a person or tremor (`--no-person --tremor-mm 0`) NEES 8.7 (largest
    /// 22.4; 11.0 and 25.3 while a row's elevation step was the median gap).
    /// Turned on, `tests/calibrate_sim.rs`'s recording at another cadence (seed 11, 3 fps,
    /// 1.2 s of scans per hold, 15 holds) solves with NEES 22.7, above χ²₆'s 99.9 % point
    /// (22.5), so they stay off. The edges are not what makes it fail: with the planes only
    /// the same 14 observations give NEES 22.0 (the rotation about camera x 2.0σ off, its
    /// translation along z 3.2σ), their LiDAR planes tilted against the truth by 0.7 mrad about
    /// camera x on average; the same recording without the person gives NEES 4.5, without the
    /// tremor 3.6 (`cargo test --release --test edge_truth nees_drivers -- --ignored`). The
    /// edges there halve the error about z (65 → 32 mdeg), raise the one about y (21 → 34),
    /// shrink σ, and leave the error about x (−52 → −32 mdeg) at 1.8σ. With
    /// 32 beams (`--recordings 20 --beams 32`) one seed of 20 (10003) is at NEES 148 with
    /// them (152 before the row-gap step; 7.0 with planes), its translation along camera y
    /// at 6.6σ and rotation about x at 3.8σ: the top and bottom sides at 32 beams' row steps.
    pub board_edges: bool,
}

impl Default for MlConfig {
    fn default() -> Self {
        MlConfig {
            loss: RobustLoss::Huber { k: 1.345 },
            outlier_sigmas: 5.0,
            max_iterations: 30,
            reestimate_noise: true,
            noise_rounds: 4,
            outline_margin_m: 0.015,
            model_hold_disagreement: true,
            // Off: one CI recording's covariance is still not honest with them (see the field's
            // docs).
            board_edges: false,
        }
    }
}

/// The result of the ML adjustment.
#[derive(Debug, Clone, PartialEq)]
pub struct MlSolution {
    /// The estimate.
    pub camera_from_lidar: Isometry3<f64>,
    /// Its covariance (left perturbation, [ω, t]).
    pub covariance: Matrix6<f64>,
    /// The Schur-complemented information about the extrinsic.
    pub information: Matrix6<f64>,
    /// The refined board poses, one per observation.
    pub camera_from_board: Vec<Isometry3<f64>>,
    /// Re-estimated noise factor of the corners (σ_px = factor × the observation's σ_px).
    pub camera_noise_factor: f64,
    /// Re-estimated noise factor of the ranges.
    pub lidar_noise_factor: f64,
    /// RMS reprojection error of inlier corners, pixels.
    pub camera_rms_px: f64,
    /// RMS range residual of inlier returns, metres.
    pub lidar_rms_m: f64,
    /// χ² of the inlier residuals under the nominal σ's, per degree of freedom (≈ 1 when the
    /// nominal noise is right).
    pub nominal_chi2_per_dof: f64,
    /// Per observation, the returns treated as outliers (outside the outline or beyond
    /// `outlier_sigmas`).
    pub lidar_outliers: Vec<usize>,
    /// LM iterations run in total.
    pub iterations: usize,
    /// The estimated per-hold disagreement between the board pose the camera sees and the one
    /// the LiDAR sees beyond what the holds' own scatter measured (zero when not modelled).
    pub hold_disagreement: HoldDisagreement,
    /// The tremor measured inside the holds (the observations' within-hold scatter, pooled).
    pub measured_tremor: MeasuredTremor,
    /// Border returns used as outline evidence (all observations).
    pub edge_returns: usize,
    /// RMS of the sides' offset and slope residuals in units of their σ (below 1 where the
    /// model's σ, conservative about the border's place in the scan grid, overstates them).
    pub edge_rms_sigmas: f64,
}

/// The hand's tremor as the data inside the holds measure it, per sample (one camera frame, one
/// LiDAR scan: the board's motion between samples, the same whichever sensor samples it) and
/// pooled over the holds (a hand shakes alike wherever it holds the board; one
/// hold's few frames would give a variance good to ±70 %): each sensor's within-hold scatter minus
/// its per-sample measurement noise, weighted by the scatter's degrees of freedom.
///
/// What enters the disagreement of hold `i`: the camera places the board at the mean of its
/// frames' poses, the LiDAR at the plane of its scans, and the two sample at different instants,
/// so the LiDAR sees the board off the camera's pose by what each mean keeps of the tremor, in
/// the directions a plane shows. A hand's tremor is narrowband (4–12 Hz) and both sensors sample
/// it below its Nyquist rate (10–20 Hz scans; the few frames a hold keeps): the samples are
/// aliased, not averaged, and the alias frequency is the same in every hold of a recording (one
/// hand, one frame rate). Averaged over alias frequencies a mean of `N` samples keeps `τ²/N`;
/// at one alias frequency near zero (a 9 Hz tremor under 10 Hz scans and 5 fps frames: 1 Hz)
/// the `N` samples of a sub-second hold follow one slow swing and the mean keeps nearly all of
/// `τ²`, in every hold alike. Measured on `planecal simulate --beams 32 --seed 3` (eight holds):
/// the camera–LiDAR offset disagreement at the true extrinsic was 1.0 mm RMS where `τ²/N + τ²/K`
/// allowed 0.5 mm, and the recording's NEES was 45. Nothing in a hold's few samples tells the
/// alias frequency, but the recording's holds together do: consecutive samples of one slow
/// swing agree beyond their noise, those of an averaged tremor do not. Each sensor's mean keeps
/// `q·τ²` of it, `q` from the sensor's lag-one correlation fitted over the holds (the
/// first-order model of [`super::averaging`], exact in the finite-`K` bias of a correlation
/// about a mean of five samples): `1/K` for independent samples, up to all of `τ²` (the bound,
/// a mean's variance never exceeds its samples') for a slow swing. Where a sensor's scatter
/// shows no tremor beyond its noise (the camera's offsets at 5 fps, the LiDAR's tilts) its own
/// correlation says nothing: it is mapped from the other sensor's when that one samples faster
/// (the safe direction, see [`super::averaging`]), else the bound is kept; likewise when the
/// observations carry no lag-one statistic (schema version 2) or no hold has three samples.
/// The two means are taken as independent (sampled at different instants; a positive
/// correlation between them would only shrink the disagreement). A tremor correlated across a
/// whole hold (a slow drift both sensors follow) cancels in the difference and is overstated
/// here; what the sensors disagree by beyond it is the REML estimate of [`HoldDisagreement`].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MeasuredTremor {
    /// The board's tilt variance per sample (frame or scan) beyond the sensors' noise, rad²: the
    /// two sensors' estimates combined by their precision (they see the same hand), clamped at
    /// zero.
    pub tilt_variance_rad2: f64,
    /// The board's offset variance per sample beyond the sensors' noise, m², combined likewise.
    pub offset_variance_m2: f64,
    /// Camera frames' tilt variance per frame beyond their PnP noise (clamped at zero), rad².
    pub camera_tilt_variance_rad2: f64,
    /// Camera frames' offset variance per frame beyond their PnP noise, m².
    pub camera_offset_variance_m2: f64,
    /// LiDAR scans' tilt variance per scan beyond their plane-fit noise, rad².
    pub lidar_tilt_variance_rad2: f64,
    /// LiDAR scans' offset variance per scan beyond their plane-fit noise, m².
    pub lidar_offset_variance_m2: f64,
    /// The lag-one correlation of consecutive samples' tremor each sensor's holds show, or that
    /// was mapped to it from the other sensor; `None` where the bound (the mean keeps all of the
    /// per-sample variance) is kept.
    pub lag_one: LagOneCorrelations,
}

/// Lag-one correlations of the tremor per sensor and direction ([`MeasuredTremor::lag_one`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LagOneCorrelations {
    /// Camera frames' tilt.
    pub camera_tilt: Option<f64>,
    /// Camera frames' offset.
    pub camera_offset: Option<f64>,
    /// LiDAR scans' tilt.
    pub lidar_tilt: Option<f64>,
    /// LiDAR scans' offset.
    pub lidar_offset: Option<f64>,
}

/// A sensor's tremor estimate below this many standard errors says nothing about the tremor's
/// correlation (its lag-one sum is the noise's): the correlation is then not fitted from it.
const MIN_TREMOR_SIGNIFICANCE: f64 = 2.0;

/// One sensor's lag-one correlations (tilt, offset) fitted over the holds that carry the
/// statistic, where its tremor estimate is significant; and its mean sample period, s.
fn sensor_lag_one(
    observations: &[Observation],
    pick: fn(&Observation) -> &super::WithinHoldScatter,
    significant: (bool, bool),
) -> (Option<f64>, Option<f64>, Option<f64>) {
    let scatters: Vec<(&super::WithinHoldScatter, &super::LagOneCovariance)> = observations
        .iter()
        .map(pick)
        .filter(|s| s.is_measured())
        .filter_map(|s| Some((s, s.lag_one.as_ref()?)))
        .collect();
    let periods: Vec<f64> = scatters
        .iter()
        .map(|(_, l)| l.sample_period_s)
        .filter(|p| p.is_finite() && *p > 0.0)
        .collect();
    let period = (!periods.is_empty()).then(|| periods.iter().sum::<f64>() / periods.len() as f64);
    let moments = |tilt: bool| -> Vec<super::averaging::HoldMoments> {
        scatters
            .iter()
            .map(|(s, l)| {
                let k = s.samples as usize;
                let (var, lag, noise) = if tilt {
                    (
                        s.tilt_variance_rad2,
                        l.tilt_sum_rad2,
                        s.noise_tilt_variance_rad2,
                    )
                } else {
                    (
                        s.offset_variance_m2,
                        l.offset_sum_m2,
                        s.noise_offset_variance_m2,
                    )
                };
                super::averaging::HoldMoments {
                    samples: k,
                    sum_squares: var * (k.saturating_sub(1)) as f64,
                    lag_one_sum: lag,
                    noise_variance: noise,
                }
            })
            .collect()
    };
    let fit = |tilt: bool, ok: bool| {
        if ok {
            super::averaging::fit_lag_one(&moments(tilt))
        } else {
            None
        }
    };
    (fit(true, significant.0), fit(false, significant.1), period)
}

/// One sensor's pooled excess variance and its standard error.
#[derive(Debug, Clone, Copy)]
struct Excess {
    value: f64,
    se: f64,
}

impl Excess {
    fn significant(&self) -> bool {
        self.se.is_finite() && self.value > MIN_TREMOR_SIGNIFICANCE * self.se
    }

    /// Precision-weighted combination of two estimates of the same variance, clamped at zero
    /// (the moment estimator of a variance component).
    fn combine(estimates: &[Excess]) -> f64 {
        let (mut num, mut den) = (0.0, 0.0);
        for e in estimates.iter().filter(|e| e.se > 0.0 && e.se.is_finite()) {
            let w = 1.0 / (e.se * e.se);
            num += w * e.value;
            den += w;
        }
        if den <= 0.0 {
            return 0.0;
        }
        (num / den).max(0.0)
    }
}

impl MeasuredTremor {
    /// Pools the observations' within-hold scatter (those that measured it): per sensor the
    /// scatter minus the noise, weighted by the holds' degrees of freedom. The excess is a
    /// difference of the scatter and the noise; a sample variance of `dof` degrees of freedom
    /// is good to √(2/dof) of itself, so the sensors' estimates are combined by that precision
    /// (at 5 fps a camera frame's PnP noise hides a millimetre of tremor that a LiDAR scan's
    /// plane offset shows; a scan's tilt noise is ten times a steady hand's tremor), and the
    /// combination is clamped at zero. It is not zeroed when insignificant: on
    /// `planecal simulate --beams 32 --seed 3` (1 mm of tremor, eight holds) the combination was
    /// 0.31 mm² at 1.6 standard errors, a two-σ test threw it away, and the covariance counted
    /// no tremor at all (NEES 45). A still board's estimate is a positive half-normal of its
    /// standard error on average: a little pessimistic, never overconfident.
    pub fn pooled(observations: &[Observation]) -> MeasuredTremor {
        let pool = |pick: fn(&Observation) -> &super::WithinHoldScatter| {
            let (mut tilt, mut offset, mut dof) = (0.0, 0.0, 0.0);
            let (mut tilt_raw, mut offset_raw) = (0.0, 0.0);
            for s in observations.iter().map(pick).filter(|s| s.is_measured()) {
                let k = f64::from(s.samples) - 1.0;
                tilt += k * (s.tilt_variance_rad2 - s.noise_tilt_variance_rad2);
                offset += k * (s.offset_variance_m2 - s.noise_offset_variance_m2);
                tilt_raw += k * s.tilt_variance_rad2;
                offset_raw += k * s.offset_variance_m2;
                dof += k;
            }
            let excess = |sum: f64, raw: f64| {
                if dof > 0.0 {
                    Excess {
                        value: sum / dof,
                        se: (2.0 / dof).sqrt() * raw / dof,
                    }
                } else {
                    Excess {
                        value: 0.0,
                        se: f64::INFINITY,
                    }
                }
            };
            (excess(tilt, tilt_raw), excess(offset, offset_raw))
        };
        let (ct, co) = pool(|o| &o.camera_scatter);
        let (lt, lo) = pool(|o| &o.lidar_scatter);
        let (c_tilt, c_offset, c_period) = sensor_lag_one(
            observations,
            |o| &o.camera_scatter,
            (ct.significant(), co.significant()),
        );
        let (l_tilt, l_offset, l_period) = sensor_lag_one(
            observations,
            |o| &o.lidar_scatter,
            (lt.significant(), lo.significant()),
        );
        // A sensor whose own scatter says nothing takes the other's, mapped to its cadence.
        let map = |own: Option<f64>, other: Option<f64>, own_p: Option<f64>, other_p| {
            own.or_else(|| super::averaging::mapped_lag_one(other?, other_p?, own_p?))
        };
        let lag_one = LagOneCorrelations {
            camera_tilt: map(c_tilt, l_tilt, c_period, l_period),
            camera_offset: map(c_offset, l_offset, c_period, l_period),
            lidar_tilt: map(l_tilt, c_tilt, l_period, c_period),
            lidar_offset: map(l_offset, c_offset, l_period, c_period),
        };
        MeasuredTremor {
            lag_one,
            tilt_variance_rad2: Excess::combine(&[ct, lt]),
            offset_variance_m2: Excess::combine(&[co, lo]),
            camera_tilt_variance_rad2: ct.value.max(0.0),
            camera_offset_variance_m2: co.value.max(0.0),
            lidar_tilt_variance_rad2: lt.value.max(0.0),
            lidar_offset_variance_m2: lo.value.max(0.0),
        }
    }

    /// The disagreement variance the tremor leaves in one hold, board frame `[φ_x, φ_y, w_z]`:
    /// `q·τ²` per sensor whose scatter the observation measured (`q` the share a mean of its
    /// samples keeps at the sensor's lag-one correlation, all of `τ²` where that is unknown; see
    /// the type's docs), nothing for a sensor it did not; plus each sensor's own excess in this
    /// hold.
    ///
    /// The pooled `τ²` is the hand's, the two sensors' estimates combined, and the camera's
    /// precise tilts pull the tilt estimate to its own (a rigid board held by one hand tilts the
    /// same for both). What one sensor's samples scatter by beyond their noise *and* beyond that
    /// common tremor is that sensor's own error (a scan's plane moving with the returns it keeps
    /// at the board's rim, under the fingers), independent from sample to sample: the hold's
    /// mean keeps `1/K` of it, the share the observation's plane covariance already carries
    /// (`hold.rs`). Without it the adjustment, which weighs the returns themselves, dropped that
    /// share: on `planecal demo`'s recording (32 beams, 13 holds) the LiDAR planes were
    /// consistent with their covariance (tilt χ² 27 on 26) while the solve reported σ below what
    /// those planes allow even with an exact camera, and its NEES was 43.
    pub fn hold_variances(&self, observation: &Observation) -> Vector3<f64> {
        let (tilt, offset) = (self.tilt_variance_rad2, self.offset_variance_m2);
        let l = &self.lag_one;
        [
            (&observation.camera_scatter, l.camera_tilt, l.camera_offset),
            (&observation.lidar_scatter, l.lidar_tilt, l.lidar_offset),
        ]
        .iter()
        .filter(|(s, _, _)| s.is_measured())
        .map(|(s, phi_tilt, phi_offset)| {
            let samples = s.samples as usize;
            let k = f64::from(s.samples);
            let share =
                |phi: Option<f64>| phi.map_or(1.0, |p| super::averaging::mean_share(p, samples));
            let own_tilt = (s.tilt_variance_rad2 - s.noise_tilt_variance_rad2 - tilt).max(0.0) / k;
            let own_offset =
                (s.offset_variance_m2 - s.noise_offset_variance_m2 - offset).max(0.0) / k;
            let tilt = tilt * share(*phi_tilt) + own_tilt;
            Vector3::new(tilt, tilt, offset * share(*phi_offset) + own_offset)
        })
        .sum()
    }
}

/// The spread of the per-hold disagreement between the board pose the camera sees and the one
/// the LiDAR sees (the random effect of the module docs), 1σ.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HoldDisagreement {
    /// Offset of the LiDAR's board plane along the board normal, metres.
    pub offset_sigma_m: f64,
    /// Tilt of the LiDAR's board plane about each in-plane axis of the board, radians.
    pub tilt_sigma_rad: f64,
    /// Shift of the LiDAR's board within its plane, along each in-plane axis, metres: what the
    /// border returns see of the hand's tremor (the planes do not). Zero without
    /// [`MlConfig::board_edges`].
    #[serde(default)]
    pub in_plane_sigma_m: f64,
    /// Turn of the LiDAR's board about its normal, radians; zero without the border returns.
    #[serde(default)]
    pub spin_sigma_rad: f64,
}

impl HoldDisagreement {
    /// `Q = diag(σ_tilt², σ_tilt², σ_offset²)` in the board-frame coordinates [φ_x, φ_y, w_z].
    pub fn variances(&self) -> Vector3<f64> {
        Vector3::new(
            self.tilt_sigma_rad.powi(2),
            self.tilt_sigma_rad.powi(2),
            self.offset_sigma_m.powi(2),
        )
    }

    /// All six: `diag(σ_tilt², σ_tilt², σ_offset², σ_in², σ_in², σ_spin²)` in the board-frame
    /// coordinates [φ_x, φ_y, w_z, w_x, w_y, φ_z] (tilts, offset along the normal, shift within
    /// the plane, turn about the normal; [`marginal_information`] takes them so).
    pub fn full_variances(&self) -> Vector6<f64> {
        pad_variances(&self.variances())
            + Vector6::new(
                0.0,
                0.0,
                0.0,
                self.in_plane_sigma_m.powi(2),
                self.in_plane_sigma_m.powi(2),
                self.spin_sigma_rad.powi(2),
            )
    }
}

/// Plane-only disagreement variances [φ_x, φ_y, w_z] as all six (nothing within the plane).
pub(crate) fn pad_variances(v: &Vector3<f64>) -> Vector6<f64> {
    Vector6::new(v.x, v.y, v.z, 0.0, 0.0, 0.0)
}

/// A re-estimated noise factor outside [1/this, this] means the nominal σ's the detector reported
/// are off by more than 2×: the χ² consistency check fails and the caller should say so.
pub const MAX_NOISE_FACTOR: f64 = 2.0;

impl MlSolution {
    /// Whether the residuals are consistent with the nominal noise within
    /// [`MAX_NOISE_FACTOR`] (the reported covariance uses the re-estimated noise either way).
    pub fn noise_consistent(&self) -> bool {
        [self.camera_noise_factor, self.lidar_noise_factor]
            .iter()
            .all(|f| (1.0 / MAX_NOISE_FACTOR..=MAX_NOISE_FACTOR).contains(f))
    }
}

/// Per-board normal-equation blocks in normalised units.
#[derive(Debug, Clone)]
struct Blocks {
    /// Corner information about the board pose.
    c: Vec<Matrix6<f64>>,
    /// Range information (about the extrinsic; about the board it is the same, coupled by −L).
    l: Vec<Matrix6<f64>>,
    /// Corner gradient wrt the board pose.
    gc: Vec<Vector6<f64>>,
    /// Range gradient wrt the extrinsic.
    gl: Vec<Vector6<f64>>,
    /// `c`, `gc`, `l` and `gl` with every inlier at weight one and without the hold
    /// disagreement integrated out: the Gaussian model the disagreement is estimated in. (The
    /// robust loss's weights depend on the residuals themselves, and its blocks' score and
    /// information do not agree the way a variance estimate needs them to: measured on synthetic
    /// scenes with a known disagreement, the EM on them found a fraction of it.)
    c_gauss: Vec<Matrix6<f64>>,
    gc_gauss: Vec<Vector6<f64>>,
    l_gauss: Vec<Matrix6<f64>>,
    gl_gauss: Vec<Vector6<f64>>,
    /// Per board, the basis `A_i` of the disagreement's left perturbation (camera frame).
    bases: Vec<Matrix6<f64>>,
    /// Per board, the disagreement's variance measured inside the hold (board frame
    /// [φ_x, φ_y, w_z], see [`MeasuredTremor`]), added to the estimated `Q`.
    measured: Vec<Vector3<f64>>,
    cost: f64,
    /// Residual statistics at these poses.
    stats: Stats,
}

/// Residual statistics in nominal units (residual / nominal σ), for the noise re-estimation.
#[derive(Debug, Clone, Default)]
struct Stats {
    cam_sq: f64,
    cam_n: usize,
    lid_sq: f64,
    lid_n: usize,
    cam_px_sq: f64,
    lid_m_sq: f64,
    outliers: Vec<usize>,
    /// The same sums over the residuals within [`NOISE_INLIER_SIGMAS`] of the current scale, for
    /// the noise re-estimation.
    cam3_sq: f64,
    cam3_n: usize,
    lid3_sq: f64,
    lid3_n: usize,
    /// Degrees of freedom the range residuals spend on the integrated-out disagreement.
    disagreement_dof: f64,
    /// Inlier border returns and the sum of their squared normalised residuals.
    edge_n: usize,
    edge_sq: f64,
    edge_returns: usize,
}

/// Residuals within this many σ (of the current scale) enter the noise re-estimation.
const NOISE_INLIER_SIGMAS: f64 = 3.0;

#[derive(Debug, Clone, Copy)]
struct Weighting {
    loss: RobustLoss,
    cam_factor: f64,
    lid_factor: f64,
    /// Zero-weight beyond this |r| (normalised); infinite in the first round.
    cutoff: f64,
    /// Cost of a residual that is excluded (outside the outline, beam missing the plane, lens
    /// undefined): ρ at `outlier_sigmas`. Without it the adjustment could lower its cost by
    /// moving returns off the board.
    penalty: f64,
    outline_margin_m: f64,
}

#[allow(clippy::too_many_arguments)]
fn accumulate(
    camera: &dyn Projection,
    board: &Board,
    observations: &[Observation],
    camera_from_lidar: &Isometry3<f64>,
    boards: &[Isometry3<f64>],
    wt: &Weighting,
    disagreement: &HoldDisagreement,
    measured: &[Vector3<f64>],
    edges: &[Vec<EdgeSide>],
    stats: Option<&mut Stats>,
) -> Result<Blocks, SolveError> {
    let m = observations.len();
    let outline = board.outline();
    let mut blocks = Blocks {
        c: vec![Matrix6::zeros(); m],
        l: vec![Matrix6::zeros(); m],
        gc: vec![Vector6::zeros(); m],
        gl: vec![Vector6::zeros(); m],
        c_gauss: vec![Matrix6::zeros(); m],
        gc_gauss: vec![Vector6::zeros(); m],
        l_gauss: vec![Matrix6::zeros(); m],
        gl_gauss: vec![Vector6::zeros(); m],
        bases: Vec::new(),
        measured: Vec::new(),
        cost: 0.0,
        stats: Stats::default(),
    };
    let mut st = Stats {
        outliers: vec![0; m],
        ..Stats::default()
    };
    for (i, ((obs, pose), ((c, l), (gc, gl)))) in observations
        .iter()
        .zip(boards)
        .zip(
            blocks
                .c
                .iter_mut()
                .zip(blocks.l.iter_mut())
                .zip(blocks.gc.iter_mut().zip(blocks.gl.iter_mut())),
        )
        .enumerate()
    {
        let s_px = obs.sigma_px * wt.cam_factor;
        for corner in &obs.corners {
            let x = corner_in_board(board, corner.index).ok_or_else(|| {
                SolveError::InvalidObservation {
                    index: i,
                    field: "corners.index",
                    expected: format!(
                        "a corner index inside the {}×{} board, got {:?}",
                        board.inner_corners[0], board.inner_corners[1], corner.index
                    ),
                }
            })?;
            let Some((r, j)) = corner_residual(camera, pose, &x, &corner.pixel) else {
                blocks.cost += 2.0 * wt.penalty;
                continue;
            };
            for (rk, jk) in r.iter().zip(j.row_iter()) {
                let rn = rk / s_px;
                let w = if rn.abs() > wt.cutoff {
                    0.0
                } else {
                    wt.loss.weight(rn)
                };
                let jn = jk.transpose() / s_px;
                *c += jn * jn.transpose() * w;
                *gc += jn * (rn * w);
                if w > 0.0
                    && let (Some(cg), Some(gcg)) =
                        (blocks.c_gauss.get_mut(i), blocks.gc_gauss.get_mut(i))
                {
                    *cg += jn * jn.transpose();
                    *gcg += jn * rn;
                }
                blocks.cost += if w > 0.0 { wt.loss.rho(rn) } else { wt.penalty };
                if rn.abs() <= NOISE_INLIER_SIGMAS {
                    st.cam3_sq += (rk / obs.sigma_px).powi(2);
                    st.cam3_n += 1;
                }
                if w > 0.0 {
                    st.cam_sq += (rk / obs.sigma_px).powi(2);
                    st.cam_px_sq += rk * rk;
                    st.cam_n += 1;
                }
            }
        }
        let s_r = obs.sigma_range_m * wt.lid_factor;
        let mut outliers = 0usize;
        let mut gauss = SymmetricSum::default();
        let mut down_weighted = SymmetricSum::default();
        let mut gl_gauss = Vector6::zeros();
        let model = RangeModel::new(camera_from_lidar, pose);
        for p in &obs.lidar_points {
            let Some(res) = model.residual(p) else {
                outliers += 1;
                blocks.cost += wt.penalty;
                continue;
            };
            if !inside_outline(&res.hit_in_board, &outline, wt.outline_margin_m) {
                outliers += 1;
                blocks.cost += wt.penalty;
                continue;
            }
            let rn = res.residual_m / s_r;
            if rn.abs() > wt.cutoff {
                outliers += 1;
                blocks.cost += wt.penalty;
                continue;
            }
            let w = wt.loss.weight(rn);
            let jn = res.d_extrinsic.transpose() / s_r;
            // One outer product per return for the Gaussian block; the robust block is it less
            // the down-weighted returns' share (Huber leaves most returns at weight one).
            gauss.add(&jn, 1.0);
            if w < 1.0 {
                down_weighted.add(&jn, 1.0 - w);
            }
            *gl += jn * (rn * w);
            gl_gauss += jn * rn;
            blocks.cost += wt.loss.rho(rn);
            if rn.abs() <= NOISE_INLIER_SIGMAS {
                st.lid3_sq += (res.residual_m / obs.sigma_range_m).powi(2);
                st.lid3_n += 1;
            }
            st.lid_sq += (res.residual_m / obs.sigma_range_m).powi(2);
            st.lid_m_sq += res.residual_m.powi(2);
            st.lid_n += 1;
        }
        let mut l_gauss = gauss.matrix();
        *l += l_gauss - down_weighted.matrix();
        if let Some(meas) = edges.get(i) {
            let e = edge_blocks(meas, &model, wt);
            *l += e.robust.0;
            *gl += e.robust.1;
            l_gauss += e.gauss.0;
            gl_gauss += e.gauss.1;
            blocks.cost += e.cost;
            outliers += e.outliers;
            st.edge_n += e.inliers;
            st.edge_sq += e.sum_sq;
            st.edge_returns += e.returns;
        }
        if let (Some(lg), Some(glg)) = (blocks.l_gauss.get_mut(i), blocks.gl_gauss.get_mut(i)) {
            *lg += l_gauss;
            *glg += gl_gauss;
        }
        if let Some(o) = st.outliers.get_mut(i) {
            *o = outliers;
        }
    }
    blocks.stats = st;
    let centre = outline_centre(board);
    blocks.bases = boards
        .iter()
        .map(|b| disagreement_basis(b, &centre))
        .collect();
    blocks.measured = (0..m)
        .map(|i| measured.get(i).copied().unwrap_or_else(Vector3::zeros))
        .collect();
    if *disagreement != HoldDisagreement::default()
        || blocks.measured.iter().any(|w| w.iter().any(|v| *v > 0.0))
    {
        marginalise_disagreement(&mut blocks, disagreement, wt.lid_factor);
    }
    if let Some(out) = stats {
        *out = blocks.stats.clone();
    }
    Ok(blocks)
}

/// IRLS rounds of the per-hold outline inflation `β` (a weighted mean: two rounds settle it
/// to far below its own uncertainty).
const EDGE_INFLATION_ROUNDS: usize = 3;

/// One board's border returns as normal-equation terms: per side its offset and slope (see
/// [`super::model`]), with the hold's outline inflation `β` eliminated. `β` moves every side's
/// offset outwards alike and no slope: with normalised residuals `z = (r − s β)/σ` (`s = 1` for
/// an offset, 0 for a slope) and weights `w`, `β̂ = Σ w s r/σ² / Σ w s²/σ²` and the Schur
/// complement of `β` takes `(Σ w s j/σ)(Σ w s j/σ)ᵀ / Σ w s²/σ²` out of the block (the part of
/// the outline's position a larger or smaller board would explain).
#[derive(Debug, Clone, Copy, Default)]
struct EdgeTerms {
    robust: (Matrix6<f64>, Vector6<f64>),
    gauss: (Matrix6<f64>, Vector6<f64>),
    cost: f64,
    /// Side residuals (offsets and slopes) inside the cutoff.
    inliers: usize,
    /// Border returns left out (off their side's line, or their side unusable).
    outliers: usize,
    /// Border returns used.
    returns: usize,
    sum_sq: f64,
}

fn edge_blocks(sides: &[EdgeSide], model: &RangeModel, wt: &Weighting) -> EdgeTerms {
    let mut out = EdgeTerms::default();
    // (r/σ, J/σ, s/σ)
    let mut res: Vec<(f64, Vector6<f64>, f64)> = Vec::with_capacity(2 * sides.len());
    for side in sides {
        let (so, sk) = (side.offset_variance_m2.sqrt(), side.slope_variance.sqrt());
        match side.residuals(model) {
            Some(r) if so > 0.0 && sk > 0.0 => {
                res.push((r.offset_m / so, r.d_offset.transpose() / so, 1.0 / so));
                res.push((r.slope / sk, r.d_slope.transpose() / sk, 0.0));
                out.returns += r.used;
                out.outliers += r.rejected;
            }
            _ => {
                out.outliers += side.returns.len();
                out.cost += 2.0 * wt.penalty;
            }
        }
    }
    // A side's offset and slope sum many returns, whose own gross errors the line fit has
    // dropped; a side a hand biases is down-weighted by the robust loss, never cut: the σ's of
    // a side are conservative about the border's place in the grid, and the residuals' cutoff
    // dropped whole sides (on the default scene with a 4 mm outline inflation the reported σ
    // of the in-plane translation doubled, 0.5 → 1.0 mm, against a 0.3 mm bound).
    let weight = |z: f64| wt.loss.weight(z);
    let mut beta = 0.0;
    for _ in 0..EDGE_INFLATION_ROUNDS {
        let (mut num, mut den) = (0.0, 0.0);
        for (rn, _, s) in &res {
            let w = weight(rn - beta * s);
            num += w * s * rn;
            den += w * s * s;
        }
        if den > 0.0 {
            beta = num / den;
        }
    }
    let mut robust = SymmetricSum::default();
    let mut gauss = SymmetricSum::default();
    let (mut g_r, mut g_g) = (Vector6::zeros(), Vector6::zeros());
    let (mut hx_r, mut hx_g) = (Vector6::zeros(), Vector6::zeros());
    let (mut hb_r, mut hb_g, mut gb_r, mut gb_g) = (0.0, 0.0, 0.0, 0.0);
    for (rn, jn, s) in &res {
        let z = rn - beta * s;
        let w = weight(z);
        if w <= 0.0 {
            out.cost += wt.penalty;
            continue;
        }
        robust.add(jn, w);
        gauss.add(jn, 1.0);
        g_r += jn * (w * z);
        g_g += jn * z;
        hx_r += jn * (w * s);
        hx_g += jn * *s;
        hb_r += w * s * s;
        hb_g += s * s;
        gb_r += w * s * z;
        gb_g += s * z;
        out.cost += wt.loss.rho(z);
        out.inliers += 1;
        out.sum_sq += z * z;
    }
    let reduce = |m: Matrix6<f64>, g: Vector6<f64>, hx: Vector6<f64>, hb: f64, gb: f64| {
        if hb > 0.0 {
            (m - hx * hx.transpose() / hb, g - hx * (gb / hb))
        } else {
            (m, g)
        }
    };
    out.robust = reduce(robust.matrix(), g_r, hx_r, hb_r, gb_r);
    out.gauss = reduce(gauss.matrix(), g_g, hx_g, hb_g, gb_g);
    out
}

/// A sum of weighted outer products `Σ w v vᵀ` of 6-vectors, kept as its upper triangle (21
/// entries instead of 36, no temporary matrices): the range blocks' accumulation is the ML
/// adjustment's inner loop over every return.
#[derive(Debug, Clone, Copy)]
struct SymmetricSum([f64; 21]);

impl Default for SymmetricSum {
    fn default() -> Self {
        SymmetricSum([0.0; 21])
    }
}

impl SymmetricSum {
    /// Adds `w v vᵀ`.
    // The indices run over the fixed 6 × 6 upper triangle: k < 21, i, j < 6.
    #[allow(clippy::indexing_slicing)]
    #[inline]
    fn add(&mut self, v: &Vector6<f64>, w: f64) {
        let mut k = 0;
        for i in 0..6 {
            let wi = w * v[i];
            for j in i..6 {
                self.0[k] += wi * v[j];
                k += 1;
            }
        }
    }

    /// The full symmetric matrix.
    // The same fixed index ranges as `add`.
    #[allow(clippy::indexing_slicing)]
    fn matrix(&self) -> Matrix6<f64> {
        let mut m = Matrix6::zeros();
        let mut k = 0;
        for i in 0..6 {
            for j in i..6 {
                m[(i, j)] = self.0[k];
                m[(j, i)] = self.0[k];
                k += 1;
            }
        }
        m
    }
}

/// The centre of the board's outline, board frame: the point the disagreement's tilts turn about
/// (so that a tilt moves the plane's offset there by nothing).
fn outline_centre(board: &Board) -> Point3<f64> {
    let [x0, y0, x1, y1] = board.outline();
    Point3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0)
}

/// The left perturbation (camera frame, [ω, t]) of a board-frame motion
/// η = [φ_x, φ_y, w_z, w_x, w_y, φ_z] of `camera_from_board` about `centre_in_board` (the two
/// tilts and the offset along the normal a plane shows, then the shift within the plane and the
/// turn about the normal only the border returns show): `B · exp(η) = exp(A η) · B` to first
/// order, with `ω = R φ` and `t = R w + p_c × ω` (`p_c` the centre in the camera frame).
fn disagreement_basis(
    camera_from_board: &Isometry3<f64>,
    centre_in_board: &Point3<f64>,
) -> Matrix6<f64> {
    let r = camera_from_board.rotation.to_rotation_matrix().into_inner();
    let pc = (camera_from_board * centre_in_board).coords;
    let mut a = Matrix6::zeros();
    for (k, axis) in [(0, Vector3::x()), (1, Vector3::y()), (5, Vector3::z())] {
        let w = r * axis;
        a.fixed_view_mut::<3, 1>(0, k).copy_from(&w);
        a.fixed_view_mut::<3, 1>(3, k).copy_from(&pc.cross(&w));
    }
    for (k, axis) in [(2, Vector3::z()), (3, Vector3::x()), (4, Vector3::y())] {
        a.fixed_view_mut::<3, 1>(3, k).copy_from(&(r * axis));
    }
    a
}

/// Integrates each board's disagreement out of its range block (module docs): `L̃ = L − L K L`,
/// `g̃ = g − L K g`, `K = (I + Q_i L)⁻¹ Q_i`. The cost drops by `½ gᵀ K g` (the cost minimised
/// over η); the range residuals' sum of squares by what the fitted η explains, and the
/// residuals spend `tr(K L)` more degrees of freedom: both enter the noise re-estimation.
fn marginalise_disagreement(blocks: &mut Blocks, q: &HoldDisagreement, lid_factor: f64) {
    let mut absorbed_sq = 0.0;
    let mut dof = 0.0;
    for (((l, g), a), w) in blocks
        .l
        .iter_mut()
        .zip(blocks.gl.iter_mut())
        .zip(&blocks.bases)
        .zip(&blocks.measured)
    {
        let Some(k) = woodbury_gain(l, a, &(q.full_variances() + pad_variances(w))) else {
            continue;
        };
        let kg = k * *g;
        // The fitted disagreement explains ‖J δ‖² − 2·(…) of the residuals: r − Jδ with δ = K g.
        absorbed_sq += (2.0 * g.dot(&kg) - kg.dot(&(*l * kg))) * lid_factor * lid_factor;
        dof += (k * *l).trace();
        blocks.cost -= 0.5 * g.dot(&kg);
        let lkl = *l * k * *l;
        *g -= *l * kg;
        *l -= (lkl + lkl.transpose()) * 0.5;
    }
    let st = &mut blocks.stats;
    st.lid3_sq = (st.lid3_sq - absorbed_sq).max(0.0);
    st.lid_sq = (st.lid_sq - absorbed_sq).max(0.0);
    st.disagreement_dof = dof;
}

/// `K = (I + Q_i L)⁻¹ Q_i` (symmetrised) with `Q_i = A diag(variances) Aᵀ`: the gain of the
/// Woodbury update that integrates a disagreement of those variances out of a range block.
fn woodbury_gain(
    l: &Matrix6<f64>,
    a: &Matrix6<f64>,
    variances: &Vector6<f64>,
) -> Option<Matrix6<f64>> {
    let qi = a * Matrix6::from_diagonal(variances) * a.transpose();
    let inv = (Matrix6::identity() + qi * l).try_inverse()?;
    let k = inv * qi;
    Some((k + k.transpose()) * 0.5)
}

/// EM iterations of [`estimate_disagreement`] per noise round.
const DISAGREEMENT_EM_ITERATIONS: usize = 60;
/// EM stops when both σ's change by less than this fraction.
const DISAGREEMENT_EM_TOLERANCE: f64 = 1e-5;
/// A change of the disagreement's σ's smaller than the noise-round tolerance times these
/// floors (or times the σ, when larger) has converged: a σ near zero need not settle to a
/// fraction of itself.
const DISAGREEMENT_OFFSET_FLOOR_M: f64 = 1e-4;
const DISAGREEMENT_TILT_FLOOR_RAD: f64 = 1e-4;
/// Where EM starts the first time: a still hand (a millimetre, a milliradian).
const DISAGREEMENT_START: HoldDisagreement = HoldDisagreement {
    offset_sigma_m: 0.001,
    tilt_sigma_rad: 0.001,
    in_plane_sigma_m: 0.001,
    spin_sigma_rad: 0.001,
};

/// The EM iterations of [`estimate_disagreement`] over the first `N` directions of the
/// disagreement (3: the plane's; 6: with the shift within the plane and the turn), `pool`
/// averaging the second moments of directions that share a variance.
fn disagreement_em<const N: usize>(
    per_board: &[(Matrix6<f64>, Vector6<f64>, SMatrix<f64, 6, N>)],
    mut q: SVector<f64, N>,
    pool: impl Fn(&SVector<f64, N>) -> SVector<f64, N>,
) -> SVector<f64, N> {
    let k = per_board.len() as f64;
    for _ in 0..DISAGREEMENT_EM_ITERATIONS {
        let sq = SMatrix::<f64, N, N>::from_diagonal(&q.map(f64::sqrt));
        // Σ_i = (M + Q⁻¹)⁻¹ = Q^½ (Q^½ M Q^½ + I)⁻¹ Q^½: no inverse of a small Q.
        let sigmas: Vec<Option<SMatrix<f64, N, N>>> = per_board
            .iter()
            .map(|(n, _, a)| {
                let m = a.transpose() * n * a;
                let inner = (sq * m * sq + SMatrix::<f64, N, N>::identity()).cholesky()?;
                Some(sq * inner.inverse() * sq)
            })
            .collect();
        let mut s = Matrix6::zeros();
        let mut g = Vector6::zeros();
        for ((n, u, a), sigma) in per_board.iter().zip(&sigmas) {
            s += n;
            g += u;
            if let Some(sigma) = sigma {
                let na = n * a;
                s -= na * sigma * na.transpose();
                g -= na * sigma * (a.transpose() * u);
            }
        }
        let Some(s_inv) = spd_inverse6(&s) else {
            break;
        };
        let dt = -(s_inv * g);
        let mut second = SVector::<f64, N>::zeros();
        for ((n, u, a), sigma) in per_board.iter().zip(&sigmas) {
            let Some(sigma) = sigma else {
                continue;
            };
            let mu = sigma * (a.transpose() * (u + n * dt));
            let coupling = sigma * (a.transpose() * n);
            let cov = sigma + coupling * s_inv * coupling.transpose();
            second += mu.component_mul(&mu) + cov.diagonal();
        }
        second /= k;
        let new = pool(&second);
        let change = new
            .iter()
            .zip(q.iter())
            .filter(|(_, o)| **o > 0.0)
            .map(|(n, o)| ((n / o).sqrt() - 1.0).abs())
            .fold(0.0, f64::max);
        q = new;
        if change.is_nan() || change <= DISAGREEMENT_EM_TOLERANCE {
            break;
        }
    }
    q
}

/// The restricted maximum-likelihood `Q` of the per-hold disagreement, by EM on the model
/// linearised at the current poses, from the unmarginalised blocks. Per board the pose is
/// eliminated first: with `N = L − L(C+L)⁻¹L` (the board's information about the extrinsic) and
/// `u = g_l + L(C+L)⁻¹(g_c − g_l)` (its reduced gradient), η_i has information `M = AᵀNA` and
/// score `Aᵀu`, coupled to the extrinsic by `−NA`. The extrinsic is integrated out too (a flat
/// prior: REML), so that the disagreement it absorbs is not lost: the extrinsic has six degrees
/// of freedom against three per board, and a few precise boards would otherwise pull it until
/// their disagreement vanishes, and `Q` with it. E-step: `Σ_i = (M_i + Q⁻¹)⁻¹`, the extrinsic's
/// step `δT = −S⁻¹ Σ (u_i − N_i A Σ_i Aᵀ u_i)` with `S = Σ (N_i − N_i A Σ_i Aᵀ N_i)`, the means
/// `μ_i = Σ_i Aᵀ(u_i + N_i δT)` and covariances `Σ_i + Σ_i AᵀN_i S⁻¹ N_i A Σ_i`; M-step:
/// `Q ← mean_i(μ_i μ_iᵀ + cov_i)` (the two tilts pooled). In the current normalised units, which
/// give `Q` in metres and radians.
#[allow(clippy::type_complexity)]
fn estimate_disagreement(
    blocks: &Blocks,
    start: &HoldDisagreement,
    in_plane: bool,
) -> HoldDisagreement {
    let per_board: Vec<(Matrix6<f64>, Vector6<f64>, Matrix6<f64>)> = blocks
        .c_gauss
        .iter()
        .zip(&blocks.l_gauss)
        .zip(blocks.gc_gauss.iter().zip(&blocks.gl_gauss))
        .zip(blocks.bases.iter().zip(&blocks.measured))
        .filter_map(|(((c, l), (gc, gl)), (a, w))| {
            // The measured part of the disagreement is known: integrated out first, so that `Q`
            // is what the data show beyond it.
            let (l, gl) = match woodbury_gain(l, a, &pad_variances(w)) {
                Some(k) if w.iter().any(|v| *v > 0.0) => {
                    let lkl = l * k * l;
                    (l - (lkl + lkl.transpose()) * 0.5, gl - l * (k * gl))
                }
                _ => (*l, *gl),
            };
            let (l, gl) = (&l, &gl);
            let a_inv = spd_inverse6(&(c + l))?;
            let n = l - l * a_inv * l;
            let u = gl + l * a_inv * (gc - gl);
            Some(((n + n.transpose()) * 0.5, u, *a))
        })
        .collect();
    if per_board.is_empty() {
        return *start;
    }
    // The shift within the plane and the turn about the normal are estimated only where the
    // border returns show them (else held at zero: the planes say nothing of them, and the EM
    // runs on the plane's three directions alone, at the cost it had before).
    let mut q = start.full_variances();
    if !(q.iter().take(3).all(|v| v.is_finite() && *v > 0.0)) {
        q = DISAGREEMENT_START.full_variances();
    }
    let start_q = DISAGREEMENT_START.full_variances();
    for (v, v0) in q.iter_mut().zip(start_q.iter()).skip(3) {
        *v = match (in_plane, v.is_finite() && *v > 0.0) {
            (false, _) => 0.0,
            (true, true) => *v,
            (true, false) => *v0,
        };
    }
    let q = if in_plane {
        disagreement_em(&per_board, q, |s| {
            let (tilt, shift) = (0.5 * (s.x + s.y), 0.5 * (s.w + s.a));
            Vector6::new(tilt, tilt, s.z, shift, shift, s.b)
        })
    } else {
        let plane: Vec<(Matrix6<f64>, Vector6<f64>, SMatrix<f64, 6, 3>)> = per_board
            .iter()
            .map(|(n, u, a)| (*n, *u, a.fixed_columns::<3>(0).into_owned()))
            .collect();
        let q3 = disagreement_em(&plane, q.fixed_rows::<3>(0).into_owned(), |s| {
            let tilt = 0.5 * (s.x + s.y);
            Vector3::new(tilt, tilt, s.z)
        });
        pad_variances(&q3)
    };
    HoldDisagreement {
        offset_sigma_m: q.z.max(0.0).sqrt(),
        tilt_sigma_rad: q.x.max(0.0).sqrt(),
        in_plane_sigma_m: q.w.max(0.0).sqrt(),
        spin_sigma_rad: q.b.max(0.0).sqrt(),
    }
}

/// The information about the extrinsic once the board poses are marginalised:
/// `Σ (L_i − L_i (C_i + L_i)⁻¹ L_i)`. Boards whose `C_i + L_i` is singular contribute nothing.
pub fn schur_information(c: &[Matrix6<f64>], l: &[Matrix6<f64>]) -> Matrix6<f64> {
    c.iter().zip(l).fold(Matrix6::zeros(), |acc, (ci, li)| {
        match spd_inverse6(&(ci + li)) {
            Some(a_inv) => acc + li - li * a_inv * li,
            None => acc,
        }
    })
}

/// The information about the extrinsic of one board's blocks (`C`, `L` of
/// [`observation_blocks`]) with a disagreement between the sensors' board poses of the given
/// variances (board frame `[φ_x, φ_y, w_z, w_x, w_y, φ_z]` about the outline's centre, as
/// [`HoldDisagreement::full_variances`] gives them, plus the first three of
/// [`MeasuredTremor::hold_variances`]) integrated out of the range block: what the ML
/// adjustment's covariance counts for that board.
pub fn marginal_information(
    board: &Board,
    camera_from_board: &Isometry3<f64>,
    c: &Matrix6<f64>,
    l: &Matrix6<f64>,
    variances: &Vector6<f64>,
) -> Matrix6<f64> {
    let a = disagreement_basis(camera_from_board, &outline_centre(board));
    let l = match woodbury_gain(l, &a, variances) {
        Some(k) if variances.iter().any(|v| *v > 0.0) => {
            let lkl = l * k * l;
            l - (lkl + lkl.transpose()) * 0.5
        }
        _ => *l,
    };
    schur_information(&[*c], &[l])
}

/// One observation's information blocks (`C_i`, `L_i`) at the given poses, with all weights one
/// and the given noise, using only which corners and beams were observed (not their values): the
/// Fisher information of the data of this observation.
#[allow(clippy::too_many_arguments)]
pub fn observation_blocks(
    camera: &dyn Projection,
    board: &Board,
    observation: &Observation,
    camera_from_lidar: &Isometry3<f64>,
    camera_from_board: &Isometry3<f64>,
    sigma_px: f64,
    sigma_range_m: f64,
    board_edges: bool,
) -> Result<(Matrix6<f64>, Matrix6<f64>), SolveError> {
    let mut c = Matrix6::zeros();
    for corner in &observation.corners {
        let x = corner_in_board(board, corner.index).ok_or(SolveError::InvalidObservation {
            index: 0,
            field: "corners.index",
            expected: "a corner index inside the board".to_string(),
        })?;
        let p = camera_from_board * x;
        // Jacobian at the predicted pixel: the information does not depend on the measurement.
        let Some(uv) = camera.project(&p.coords) else {
            continue;
        };
        if let Some((_, j)) = corner_residual(camera, camera_from_board, &x, &uv) {
            c += j.transpose() * j / (sigma_px * sigma_px);
        }
    }
    let outline = board.outline();
    let mut l = Matrix6::zeros();
    let model = RangeModel::new(camera_from_lidar, camera_from_board);
    for p in &observation.lidar_points {
        if let Some(res) = model.residual(p)
            && inside_outline(&res.hit_in_board, &outline, 0.0)
        {
            l += res.d_extrinsic.transpose() * res.d_extrinsic / (sigma_range_m * sigma_range_m);
        }
    }
    if board_edges {
        let edges = edge_measurements(board, observation, camera_from_lidar, camera_from_board);
        let wt = Weighting {
            loss: RobustLoss::None,
            cam_factor: 1.0,
            lid_factor: 1.0,
            cutoff: f64::INFINITY,
            penalty: 0.0,
            outline_margin_m: 0.0,
        };
        l += edge_blocks(&edges, &model, &wt).gauss.0;
    }
    Ok((c, l))
}

/// Smallest LM damping factor, and the factor by which it grows on a rejected step.
const LM_LAMBDA_MIN: f64 = 1e-9;
const LM_LAMBDA_GROWTH: f64 = 10.0;
/// Relative cost decrease below which an LM round has converged.
const LM_COST_TOLERANCE: f64 = 1e-10;
/// Absolute cost decrease (in units of ½χ²) below which an LM round has converged: the estimate
/// then moves by less than 0.05 σ (a decrease δ of ½χ² means a move of about √(2δ) σ).
const LM_COST_TOLERANCE_ABS: f64 = 1e-3;
/// Variance of a standard normal truncated at ±3σ: corrects the inlier variance estimate.
const TRUNCATED_3SIGMA_VARIANCE: f64 = 0.973;
/// Noise-scale rounds stop when both factors change by less than this fraction.
const NOISE_FACTOR_TOLERANCE: f64 = 0.005;

/// Solves the normal equations by the Schur complement with Marquardt damping `lambda`.
/// Returns (δT, δB_i).
#[allow(clippy::type_complexity)]
fn schur_step(b: &Blocks, lambda: f64) -> Result<(Vector6<f64>, Vec<Vector6<f64>>), SolveError> {
    let damp = |m: &Matrix6<f64>| m + Matrix6::from_diagonal(&m.diagonal()) * lambda;
    let h_tt: Matrix6<f64> = b.l.iter().sum();
    let mut s = damp(&h_tt);
    let mut rhs = -b.gl.iter().sum::<Vector6<f64>>();
    let mut a_invs = Vec::with_capacity(b.c.len());
    for ((c, l), (gc, gl)) in b.c.iter().zip(&b.l).zip(b.gc.iter().zip(&b.gl)) {
        let a_inv =
            spd_inverse6(&damp(&(c + l))).ok_or(SolveError::Singular("board pose block"))?;
        // E = −L, g_B = gc − gl.
        let e = -l;
        let g_b = gc - gl;
        s -= e * a_inv * e.transpose();
        rhs += e * a_inv * g_b;
        a_invs.push((a_inv, e, g_b));
    }
    let dt = (s + s.transpose())
        .scale(0.5)
        .cholesky()
        .ok_or(SolveError::Singular("reduced camera system"))?
        .solve(&rhs);
    let dbs = a_invs
        .iter()
        .map(|(a_inv, e, g_b)| a_inv * (-g_b - e.transpose() * dt))
        .collect();
    Ok((dt, dbs))
}

/// The degrees of freedom the corner residuals spend: `Σ_i tr((H⁻¹)_{B_i B_i} C_i)`.
fn camera_parameter_share(b: &Blocks, s_inv: &Matrix6<f64>) -> f64 {
    b.c.iter()
        .zip(&b.l)
        .filter_map(|(c, l)| {
            let a_inv = spd_inverse6(&(c + l))?;
            let e = -l;
            let cov_bb = a_inv + a_inv * e.transpose() * s_inv * e * a_inv;
            Some((cov_bb * c).trace())
        })
        .sum()
}

/// Maximum-likelihood adjustment from `initial` (e.g. [`super::closed_form::closed_form`]).
pub fn solve_ml(
    camera: &dyn Projection,
    board: &Board,
    observations: &[Observation],
    initial: &Isometry3<f64>,
    config: &MlConfig,
) -> Result<MlSolution, SolveError> {
    if observations.len() < 3 {
        return Err(SolveError::TooFewObservations {
            method: "ML adjustment",
            needed: 3,
            got: observations.len(),
        });
    }
    for (index, o) in observations.iter().enumerate() {
        let bad = |field, expected: &str| SolveError::InvalidObservation {
            index,
            field,
            expected: expected.to_string(),
        };
        if !(o.sigma_px.is_finite() && o.sigma_px > 0.0) {
            return Err(bad("sigma_px", "a positive pixel noise"));
        }
        if !(o.sigma_range_m.is_finite() && o.sigma_range_m > 0.0) {
            return Err(bad("sigma_range_m", "a positive range noise in metres"));
        }
    }
    let mut t = *initial;
    let mut boards: Vec<Isometry3<f64>> =
        observations.iter().map(|o| o.camera_from_board).collect();
    let mut wt = Weighting {
        loss: config.loss,
        cam_factor: 1.0,
        lid_factor: 1.0,
        cutoff: f64::INFINITY,
        penalty: config.loss.rho(config.outlier_sigmas),
        outline_margin_m: config.outline_margin_m,
    };
    let tremor = MeasuredTremor::pooled(observations);
    // The border returns' sides, steps and selection, fixed within a round (a fixed selection
    // keeps the cost one function) and made anew at each later round's start. The first round
    // and the degeneracy check are the planes' alone: the closed-form start can be off by more
    // than the selection's slack (then the first round saw half the returns of some seeds of
    // the default scene), and from a few holds far off it assigned returns to the wrong sides
    // (a coverage test's fifth hold was then quarantined as a wrongly scaled board).
    let select_edges = |t: &Isometry3<f64>, boards: &[Isometry3<f64>]| {
        if config.board_edges {
            observations
                .iter()
                .zip(boards)
                .map(|(o, b)| edge_measurements(board, o, t, b))
                .collect()
        } else {
            Vec::<Vec<EdgeSide>>::new()
        }
    };
    let mut edges: Vec<Vec<EdgeSide>> = Vec::new();
    let measured: Vec<Vector3<f64>> = if config.model_hold_disagreement {
        observations
            .iter()
            .map(|o| tremor.hold_variances(o))
            .collect()
    } else {
        Vec::new()
    };
    // The disagreement starts at zero (one shared pose per hold, as the closed form assumes) and
    // is estimated after the first round.
    let mut disagreement = HoldDisagreement::default();
    // Refuse a set that cannot pin the extrinsic down before iterating in its null space.
    let mut first = Some(accumulate(
        camera,
        board,
        observations,
        &t,
        &boards,
        &wt,
        &disagreement,
        &measured,
        &edges,
        None,
    )?);
    if let Some(f) = &first {
        refuse_if_degenerate(&schur_information(&f.c, &f.l), &Targets::default())?;
    }
    let mut iterations = 0;
    let rounds = if config.reestimate_noise || config.model_hold_disagreement {
        config.noise_rounds.max(1)
    } else {
        1
    };
    let rounds = if config.board_edges {
        rounds.max(2)
    } else {
        rounds
    };
    for round in 0..rounds {
        let mut lambda = 1e-4;
        if round > 0 && config.board_edges {
            edges = select_edges(&t, &boards);
        }
        // The first round starts from the degeneracy check's pass (same poses, same weights).
        let mut current = match first.take() {
            Some(f) => f,
            None => accumulate(
                camera,
                board,
                observations,
                &t,
                &boards,
                &wt,
                &disagreement,
                &measured,
                &edges,
                None,
            )?,
        };
        for _ in 0..config.max_iterations {
            iterations += 1;
            let (dt, dbs) = match schur_step(&current, lambda) {
                Ok(step) => step,
                Err(_) => {
                    lambda *= LM_LAMBDA_GROWTH;
                    continue;
                }
            };
            let t_new = perturb_left(&t, &dt);
            let boards_new: Vec<Isometry3<f64>> = boards
                .iter()
                .zip(&dbs)
                .map(|(b, d)| perturb_left(b, d))
                .collect();
            let trial = accumulate(
                camera,
                board,
                observations,
                &t_new,
                &boards_new,
                &wt,
                &disagreement,
                &measured,
                &edges,
                None,
            )?;
            if trial.cost <= current.cost {
                let decrease = current.cost - trial.cost;
                let rel = decrease / current.cost.max(f64::MIN_POSITIVE);
                t = t_new;
                boards = boards_new;
                current = trial;
                lambda = (lambda / LM_LAMBDA_GROWTH).max(LM_LAMBDA_MIN);
                if rel < LM_COST_TOLERANCE || decrease < LM_COST_TOLERANCE_ABS {
                    break;
                }
            } else {
                lambda *= LM_LAMBDA_GROWTH;
                if lambda > 1e12 {
                    break;
                }
            }
        }
        // Re-estimate the noise factors from the inliers (|r| ≤ 3σ of the current scale), with the
        // dof each sensor spends on the parameters, and the disagreement, both from this round's
        // solution.
        let (b, stats) = (&current, &current.stats);
        let mut change = 0.0_f64;
        if config.model_hold_disagreement {
            let new = estimate_disagreement(b, &disagreement, config.board_edges);
            change = change
                .max(
                    (new.offset_sigma_m - disagreement.offset_sigma_m).abs()
                        / new.offset_sigma_m.max(DISAGREEMENT_OFFSET_FLOOR_M),
                )
                .max(
                    (new.tilt_sigma_rad - disagreement.tilt_sigma_rad).abs()
                        / new.tilt_sigma_rad.max(DISAGREEMENT_TILT_FLOOR_RAD),
                )
                .max(
                    (new.in_plane_sigma_m - disagreement.in_plane_sigma_m).abs()
                        / new.in_plane_sigma_m.max(DISAGREEMENT_OFFSET_FLOOR_M),
                )
                .max(
                    (new.spin_sigma_rad - disagreement.spin_sigma_rad).abs()
                        / new.spin_sigma_rad.max(DISAGREEMENT_TILT_FLOOR_RAD),
                );
            tracing::debug!(
                round,
                offset_sigma_m = new.offset_sigma_m,
                tilt_sigma_rad = new.tilt_sigma_rad,
                in_plane_sigma_m = new.in_plane_sigma_m,
                spin_sigma_rad = new.spin_sigma_rad,
                "ML hold disagreement"
            );
            disagreement = new;
        }
        if !config.reestimate_noise {
            if change < NOISE_FACTOR_TOLERANCE && round > 0 {
                break;
            }
            continue;
        }
        let info = schur_information(&b.c, &b.l);
        let s_inv = spd_inverse6(&info).ok_or_else(|| SolveError::Degenerate {
            weak: weak_directions(&info, &Targets::default()),
        })?;
        let p_total = 6.0 * (observations.len() + 1) as f64;
        let p_cam = camera_parameter_share(b, &s_inv).clamp(0.0, p_total);
        let p_lid = p_total - p_cam + stats.disagreement_dof;
        let cam = (stats.cam3_sq
            / (TRUNCATED_3SIGMA_VARIANCE * (stats.cam3_n as f64 - p_cam).max(1.0)))
        .sqrt();
        let lid = (stats.lid3_sq
            / (TRUNCATED_3SIGMA_VARIANCE * (stats.lid3_n as f64 - p_lid).max(1.0)))
        .sqrt();
        let change = ((cam / wt.cam_factor) - 1.0)
            .abs()
            .max(((lid / wt.lid_factor) - 1.0).abs())
            .max(change);
        tracing::debug!(round, cam, lid, p_cam, p_lid, "ML noise factors");
        if cam.is_finite() && cam > 0.0 && lid.is_finite() && lid > 0.0 {
            wt.cam_factor = cam;
            wt.lid_factor = lid;
        }
        wt.cutoff = config.outlier_sigmas;
        if change < NOISE_FACTOR_TOLERANCE && round > 0 {
            break;
        }
    }
    let mut stats = Stats::default();
    let b = accumulate(
        camera,
        board,
        observations,
        &t,
        &boards,
        &wt,
        &disagreement,
        &measured,
        &edges,
        Some(&mut stats),
    )?;
    let information = schur_information(&b.c, &b.l);
    let covariance = spd_inverse6(&information).ok_or_else(|| SolveError::Degenerate {
        weak: weak_directions(&information, &Targets::default()),
    })?;
    let p_total = 6.0 * (observations.len() + 1) as f64 + stats.disagreement_dof;
    let n = (stats.cam_n + stats.lid_n) as f64;
    if !(1.0 / MAX_NOISE_FACTOR..=MAX_NOISE_FACTOR).contains(&wt.cam_factor)
        || !(1.0 / MAX_NOISE_FACTOR..=MAX_NOISE_FACTOR).contains(&wt.lid_factor)
    {
        tracing::warn!(
            camera_noise_factor = wt.cam_factor,
            lidar_noise_factor = wt.lid_factor,
            "residuals disagree with the reported noise by more than 2x; the covariance uses the re-estimated noise"
        );
    }
    Ok(MlSolution {
        camera_from_lidar: t,
        covariance,
        information,
        camera_from_board: boards,
        camera_noise_factor: wt.cam_factor,
        lidar_noise_factor: wt.lid_factor,
        camera_rms_px: (stats.cam_px_sq / stats.cam_n.max(1) as f64).sqrt(),
        lidar_rms_m: (stats.lid_m_sq / stats.lid_n.max(1) as f64).sqrt(),
        nominal_chi2_per_dof: (stats.cam_sq + stats.lid_sq) / (n - p_total).max(1.0),
        lidar_outliers: stats.outliers,
        iterations,
        hold_disagreement: disagreement,
        measured_tremor: tremor,
        edge_returns: stats.edge_returns,
        edge_rms_sigmas: (stats.edge_sq / stats.edge_n.max(1) as f64).sqrt(),
    })
}
