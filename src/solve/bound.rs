//! The Cramér–Rao bound of the extrinsic for a recording's data: corner pixels with σ_px, ranges
//! along each beam with σ_r, and (with `board_edges`) the border returns with the step model of
//! [`super::model`] (a quasi-likelihood: what the ML adjustment's estimate attains when the
//! border's crossing is uniform within a step), every board pose and its outline inflation a
//! nuisance parameter. The Fisher information of the
//! Gaussian model is `Jᵀ Σ⁻¹ J` at the true parameters; marginalising the board poses is the Schur
//! complement `Σ (L_i − L_i (C_i + L_i)⁻¹ L_i)` (see [`super::ml`]), and its inverse bounds the
//! covariance of any unbiased estimator of `camera_from_lidar`.

use crate::board::Board;
use crate::camera::Projection;
use nalgebra::{Isometry3, Matrix6, Vector3};

use super::ml::{observation_blocks, schur_information};
use super::{Observation, SolveError, Targets, spd_inverse6, weak_directions};

/// The bound.
#[derive(Debug, Clone, PartialEq)]
pub struct Bound {
    /// Fisher information about the extrinsic, board poses marginalised.
    pub information: Matrix6<f64>,
    /// Its inverse: the Cramér–Rao lower bound on the covariance ([ω, t], left perturbation).
    pub covariance: Matrix6<f64>,
}

impl Bound {
    /// Bound on the 1σ of each rotation axis, radians.
    pub fn sigma_rotation_rad(&self) -> Vector3<f64> {
        self.covariance.diagonal().fixed_rows::<3>(0).map(f64::sqrt)
    }

    /// Bound on the 1σ of each translation axis, metres.
    pub fn sigma_translation_m(&self) -> Vector3<f64> {
        self.covariance.diagonal().fixed_rows::<3>(3).map(f64::sqrt)
    }
}

/// The bound for the corners and beams of `observations` (their measured values are not used),
/// evaluated at the given true extrinsic and board poses (one per observation); `board_edges`
/// as [`super::ml::MlConfig::board_edges`].
#[allow(clippy::too_many_arguments)]
pub fn cramer_rao_bound(
    camera: &dyn Projection,
    board: &Board,
    observations: &[Observation],
    camera_from_lidar: &Isometry3<f64>,
    camera_from_board: &[Isometry3<f64>],
    sigma_px: f64,
    sigma_range_m: f64,
    board_edges: bool,
) -> Result<Bound, SolveError> {
    if camera_from_board.len() != observations.len() {
        return Err(SolveError::InvalidObservation {
            index: camera_from_board.len().min(observations.len()),
            field: "camera_from_board",
            expected: format!(
                "one board pose per observation ({} observations, {} poses)",
                observations.len(),
                camera_from_board.len()
            ),
        });
    }
    let mut c = Vec::with_capacity(observations.len());
    let mut l = Vec::with_capacity(observations.len());
    for (index, (o, b)) in observations.iter().zip(camera_from_board).enumerate() {
        let (ci, li) = observation_blocks(
            camera,
            board,
            o,
            camera_from_lidar,
            b,
            sigma_px,
            sigma_range_m,
            board_edges,
        )
        .map_err(|e| match e {
            SolveError::InvalidObservation {
                field, expected, ..
            } => SolveError::InvalidObservation {
                index,
                field,
                expected,
            },
            other => other,
        })?;
        c.push(ci);
        l.push(li);
    }
    let information = schur_information(&c, &l);
    let covariance = spd_inverse6(&information).ok_or_else(|| SolveError::Degenerate {
        weak: weak_directions(&information, &Targets::default()),
    })?;
    Ok(Bound {
        information,
        covariance,
    })
}
