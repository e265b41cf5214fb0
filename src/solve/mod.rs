//! The extrinsic estimator: closed-form start, plane-to-plane baseline, maximum-likelihood joint
//! adjustment, the Cramér–Rao bound, coverage and the stop rule.
//!
//! Unknowns are `camera_from_lidar` and, per board hold, `camera_from_board_i`, all perturbed on the
//! left in the camera frame (`T' = exp(δ)·T`, δ = [ω, t], see [`crate::geometry`]). Every 6×6
//! covariance here is in that parameterisation.
//!
//! Data flow: [`Observation`]s → [`closed_form::closed_form`] (no prior needed) →
//! [`ml::solve_ml`] (default) or [`baseline::solve_plane_to_plane`] (the published method);
//! [`bound::cramer_rao_bound`] gives what the data allow; [`coverage`] decides which observations to
//! keep, when to stop and what pose to ask for next. [`synth`] makes scenes with known truth.

mod averaging;
pub mod baseline;
pub mod bench;
pub mod bound;
pub mod closed_form;
pub mod coverage;
pub mod hold;
pub mod ml;
pub mod model;
pub mod observation;
pub mod pairing;
pub mod plane;
pub mod synth;

pub use observation::{
    Corner, LagOneCovariance, LidarPoint, Observation, PlaneFit, WithinHoldScatter,
};

use nalgebra::{Matrix6, SymmetricEigen, Vector6};

/// Why the estimator refused or failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolveError {
    /// Fewer observations than the method needs.
    #[error("{method} needs at least {needed} observations, got {got}")]
    TooFewObservations {
        /// The estimator.
        method: &'static str,
        /// Observations it needs.
        needed: usize,
        /// Observations given.
        got: usize,
    },
    /// An observation is malformed (the field and what was expected).
    #[error("observation {index}: field `{field}`: {expected}")]
    InvalidObservation {
        /// Index of the observation in the input.
        index: usize,
        /// The offending field.
        field: &'static str,
        /// What was expected there.
        expected: String,
    },
    /// The observations do not pin down all six degrees of freedom.
    #[error("degenerate observation set; weak directions: {}", describe_weak(.weak))]
    Degenerate {
        /// Every direction above target, weakest first.
        weak: Vec<WeakDirection>,
    },
    /// A linear system could not be solved (numerically singular).
    #[error("singular normal equations in {0}")]
    Singular(&'static str),
}

fn describe_weak(weak: &[WeakDirection]) -> String {
    weak.iter()
        .map(|w| w.axis.name().to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// One of the six degrees of freedom of the extrinsic, in the camera frame (optical: x right,
/// y down, z forward).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Axis {
    /// Rotation about camera x (right): pitch of the LiDAR as the camera sees it.
    RotationX,
    /// Rotation about camera y (down).
    RotationY,
    /// Rotation about camera z (the optical axis).
    RotationZ,
    /// Translation along camera x (right).
    TranslationX,
    /// Translation along camera y (down).
    TranslationY,
    /// Translation along camera z (forward).
    TranslationZ,
}

impl Axis {
    /// All six, in covariance order.
    pub const ALL: [Axis; 6] = [
        Axis::RotationX,
        Axis::RotationY,
        Axis::RotationZ,
        Axis::TranslationX,
        Axis::TranslationY,
        Axis::TranslationZ,
    ];

    /// Index in the 6-vector [ω, t].
    pub fn index(self) -> usize {
        self as usize
    }

    /// Human name, e.g. "rotation about camera x (right)".
    pub fn name(self) -> &'static str {
        match self {
            Axis::RotationX => "rotation about camera x (right)",
            Axis::RotationY => "rotation about camera y (down)",
            Axis::RotationZ => "rotation about camera z (optical axis)",
            Axis::TranslationX => "translation along camera x (right)",
            Axis::TranslationY => "translation along camera y (down)",
            Axis::TranslationZ => "translation along camera z (forward)",
        }
    }
}

/// A poorly constrained direction of the extrinsic.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WeakDirection {
    /// Unit direction in target-scaled coordinates (each axis divided by its 1σ target).
    pub direction_scaled: Vector6<f64>,
    /// The axis the direction is mostly made of.
    pub axis: Axis,
    /// Predicted 1σ along the direction divided by the axis target (> 1: above target;
    /// infinite: not observable at all).
    pub sigma_over_target: f64,
}

/// 1σ targets per axis: what "constrained well enough" means.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Targets {
    /// 1σ target per rotation axis, radians (default 0.1°).
    pub sigma_rotation_rad: f64,
    /// 1σ target per translation axis, metres (default 3 mm).
    pub sigma_translation_m: f64,
}

impl Default for Targets {
    fn default() -> Self {
        Targets {
            sigma_rotation_rad: 0.1_f64.to_radians(),
            sigma_translation_m: 0.003,
        }
    }
}

impl Targets {
    /// Diagonal of the scaling that divides each axis by its target.
    pub fn scale(&self) -> Vector6<f64> {
        let r = 1.0 / self.sigma_rotation_rad;
        let t = 1.0 / self.sigma_translation_m;
        Vector6::new(r, r, r, t, t, t)
    }
}

/// Information below this fraction of the largest eigenvalue (in target-scaled units) counts as no
/// information at all: the direction is unobservable rather than merely weak.
pub const UNOBSERVABLE_EIGEN_RATIO: f64 = 1e-9;

/// The directions of an information matrix (about the extrinsic) whose predicted 1σ exceeds the
/// targets, weakest first. Works on singular information (those directions get an infinite σ).
pub fn weak_directions(information: &Matrix6<f64>, targets: &Targets) -> Vec<WeakDirection> {
    let s = targets.scale();
    // Scaled information: I' = S⁻¹ I S⁻¹, so that σ' = 1/√λ' is σ in units of the target.
    let inv = Matrix6::from_diagonal(&s.map(|x| 1.0 / x));
    let scaled = inv * information * inv;
    let scaled = (scaled + scaled.transpose()) * 0.5;
    let eig = SymmetricEigen::new(scaled);
    let max = eig.eigenvalues.max().max(0.0);
    let mut out: Vec<WeakDirection> = eig
        .eigenvalues
        .iter()
        .zip(eig.eigenvectors.column_iter())
        .filter_map(|(&lambda, v)| {
            let sigma = if lambda <= UNOBSERVABLE_EIGEN_RATIO * max || lambda <= 0.0 {
                f64::INFINITY
            } else {
                1.0 / lambda.sqrt()
            };
            (sigma > 1.0).then(|| {
                let dir: Vector6<f64> = v.into_owned();
                WeakDirection {
                    axis: dominant_axis(&dir),
                    direction_scaled: dir,
                    sigma_over_target: sigma,
                }
            })
        })
        .collect();
    out.sort_by(|a, b| b.sigma_over_target.total_cmp(&a.sigma_over_target));
    out
}

/// A direction whose predicted 1σ exceeds this many targets (10° or 30 cm with the default
/// targets) is not constrained at all for practical purposes: an estimator refuses the set.
pub const DEGENERATE_SIGMA_OVER_TARGET: f64 = 100.0;

/// The directions of an information matrix that are practically unobservable (σ above
/// [`DEGENERATE_SIGMA_OVER_TARGET`] targets, or no information at all).
pub fn unobservable_directions(
    information: &Matrix6<f64>,
    targets: &Targets,
) -> Vec<WeakDirection> {
    weak_directions(information, targets)
        .into_iter()
        .filter(|w| w.sigma_over_target > DEGENERATE_SIGMA_OVER_TARGET)
        .collect()
}

/// The axis with the largest component of a direction.
pub fn dominant_axis(direction: &Vector6<f64>) -> Axis {
    let mut best = Axis::RotationX;
    let mut best_v = -1.0;
    for a in Axis::ALL {
        let v = direction[a.index()].abs();
        if v > best_v {
            best_v = v;
            best = a;
        }
    }
    best
}

/// Refuses an information matrix with a practically unobservable direction, naming every weak
/// direction (σ above target), weakest first.
pub fn refuse_if_degenerate(
    information: &Matrix6<f64>,
    targets: &Targets,
) -> Result<(), SolveError> {
    if unobservable_directions(information, targets).is_empty() {
        Ok(())
    } else {
        Err(SolveError::Degenerate {
            weak: weak_directions(information, targets),
        })
    }
}

/// The directions a set of board planes cannot pin down, from the board normals alone (camera
/// frame), for when there is no estimate to linearise an information matrix about (the closed
/// form needs three non-parallel planes). A plane fixes the rotation about the two axes across
/// its normal and the translation along its normal; so the rotation about a direction `v` is
/// observed by the spread `mean(1 − (n·v)²)` of the normals away from `v`, and the translation
/// along `v` by `mean((n·v)²)`. Directions where that is below `sin²(min_separation_rad)`
/// (normals within that angle of `v`, or of its perpendicular plane) are returned, weakest first,
/// with an infinite σ: with parallel normals, rotation about the normal and translation along
/// the board plane; with two normals, the translation along their planes' intersection.
pub fn weak_directions_from_normals(
    normals: &[nalgebra::Vector3<f64>],
    min_separation_rad: f64,
) -> Vec<WeakDirection> {
    let unit: Vec<nalgebra::Vector3<f64>> = normals
        .iter()
        .filter_map(|n| n.try_normalize(f64::EPSILON))
        .collect();
    let threshold = min_separation_rad.sin().powi(2);
    let mut translation = nalgebra::Matrix3::zeros();
    for n in &unit {
        translation += n * n.transpose();
    }
    translation /= unit.len().max(1) as f64;
    // Σ(I − nnᵀ)/k = I − Σnnᵀ/k: the same eigenvectors, eigenvalues 1 − λ.
    let mut weak: Vec<(f64, Vector6<f64>)> = Vec::new();
    for (lambda, v) in sorted_eigen3(&translation) {
        if lambda < threshold {
            weak.push((lambda, Vector6::new(0.0, 0.0, 0.0, v.x, v.y, v.z)));
        }
        let rotation = 1.0 - lambda;
        if rotation < threshold || unit.is_empty() {
            weak.push((rotation, Vector6::new(v.x, v.y, v.z, 0.0, 0.0, 0.0)));
        }
    }
    weak.sort_by(|a, b| a.0.total_cmp(&b.0));
    weak.into_iter()
        .map(|(_, direction)| WeakDirection {
            axis: dominant_axis(&direction),
            direction_scaled: direction,
            sigma_over_target: f64::INFINITY,
        })
        .collect()
}

/// Eigen-decomposition of a symmetric 3×3 matrix, eigenpairs in ascending order of eigenvalue.
pub(crate) fn sorted_eigen3(m: &nalgebra::Matrix3<f64>) -> [(f64, nalgebra::Vector3<f64>); 3] {
    let eig = SymmetricEigen::new(*m);
    let mut pairs: [(f64, nalgebra::Vector3<f64>); 3] = [(0.0, nalgebra::Vector3::zeros()); 3];
    for (slot, (value, vector)) in pairs
        .iter_mut()
        .zip(eig.eigenvalues.iter().zip(eig.eigenvectors.column_iter()))
    {
        *slot = (*value, vector.into_owned());
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    pairs
}

/// Inverts a symmetric positive-definite matrix by Cholesky; `None` when it is not.
pub(crate) fn spd_inverse6(m: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    let sym = (m + m.transpose()) * 0.5;
    sym.cholesky().map(|c| c.inverse())
}
#[cfg(test)]
mod tests;
