//! The default estimator: maximum-likelihood joint adjustment of `camera_from_lidar` and every
//! board pose from corner pixels (through the lens model) and LiDAR ranges along each beam.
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

use crate::board::Board;
use crate::camera::Projection;
use crate::geometry::perturb_left;
use nalgebra::{Isometry3, Matrix6, Vector6};

use super::model::{RangeModel, corner_in_board, corner_residual, inside_outline};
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
    stats: Option<&mut Stats>,
) -> Result<Blocks, SolveError> {
    let m = observations.len();
    let outline = board.outline();
    let mut blocks = Blocks {
        c: vec![Matrix6::zeros(); m],
        l: vec![Matrix6::zeros(); m],
        gc: vec![Vector6::zeros(); m],
        gl: vec![Vector6::zeros(); m],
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
            *l += jn * jn.transpose() * w;
            *gl += jn * (rn * w);
            blocks.cost += wt.loss.rho(rn);
            if rn.abs() <= NOISE_INLIER_SIGMAS {
                st.lid3_sq += (res.residual_m / obs.sigma_range_m).powi(2);
                st.lid3_n += 1;
            }
            st.lid_sq += (res.residual_m / obs.sigma_range_m).powi(2);
            st.lid_m_sq += res.residual_m.powi(2);
            st.lid_n += 1;
        }
        if let Some(o) = st.outliers.get_mut(i) {
            *o = outliers;
        }
    }
    if let Some(out) = stats {
        *out = st.clone();
    }
    blocks.stats = st;
    Ok(blocks)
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

/// One observation's information blocks (`C_i`, `L_i`) at the given poses, with all weights one
/// and the given noise, using only which corners and beams were observed (not their values): the
/// Fisher information of the data of this observation.
pub fn observation_blocks(
    camera: &dyn Projection,
    board: &Board,
    observation: &Observation,
    camera_from_lidar: &Isometry3<f64>,
    camera_from_board: &Isometry3<f64>,
    sigma_px: f64,
    sigma_range_m: f64,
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
    // Refuse a set that cannot pin the extrinsic down before iterating in its null space.
    let mut first = Some(accumulate(
        camera,
        board,
        observations,
        &t,
        &boards,
        &wt,
        None,
    )?);
    if let Some(f) = &first {
        refuse_if_degenerate(&schur_information(&f.c, &f.l), &Targets::default())?;
    }
    let mut iterations = 0;
    let rounds = if config.reestimate_noise {
        config.noise_rounds.max(1)
    } else {
        1
    };
    for round in 0..rounds {
        let mut lambda = 1e-4;
        // The first round starts from the degeneracy check's pass (same poses, same weights).
        let mut current = match first.take() {
            Some(f) => f,
            None => accumulate(camera, board, observations, &t, &boards, &wt, None)?,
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
            let trial = accumulate(camera, board, observations, &t_new, &boards_new, &wt, None)?;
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
        if !config.reestimate_noise {
            break;
        }
        // Re-estimate the noise factors from the inliers (|r| ≤ 3σ of the current scale), with the
        // dof each sensor spends on the parameters.
        let (b, stats) = (&current, &current.stats);
        let info = schur_information(&b.c, &b.l);
        let s_inv = spd_inverse6(&info).ok_or_else(|| SolveError::Degenerate {
            weak: weak_directions(&info, &Targets::default()),
        })?;
        let p_total = 6.0 * (observations.len() + 1) as f64;
        let p_cam = camera_parameter_share(b, &s_inv).clamp(0.0, p_total);
        let p_lid = p_total - p_cam;
        let cam = (stats.cam3_sq
            / (TRUNCATED_3SIGMA_VARIANCE * (stats.cam3_n as f64 - p_cam).max(1.0)))
        .sqrt();
        let lid = (stats.lid3_sq
            / (TRUNCATED_3SIGMA_VARIANCE * (stats.lid3_n as f64 - p_lid).max(1.0)))
        .sqrt();
        let change = ((cam / wt.cam_factor) - 1.0)
            .abs()
            .max(((lid / wt.lid_factor) - 1.0).abs());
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
        Some(&mut stats),
    )?;
    let information = schur_information(&b.c, &b.l);
    let covariance = spd_inverse6(&information).ok_or_else(|| SolveError::Degenerate {
        weak: weak_directions(&information, &Targets::default()),
    })?;
    let p_total = 6.0 * (observations.len() + 1) as f64;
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
    })
}
