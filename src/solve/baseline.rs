//! The published method, kept as the baseline: one SE(3) Gauss–Newton problem over plane-to-plane
//! residuals with a Huber loss. Per observation the camera plane `(n_c, d_c)` (from the PnP pose)
//! is compared with the LiDAR plane `(n_l, d_l)` mapped by the extrinsic, `n' = R n_l`,
//! `d' = d_l + n'·t`: residual `[n_c − n', d_c − d']`. Each residual type is scaled by its robust
//! spread (MAD), as the method weights angle against distance by a fixed factor; the plane
//! covariances enter only the reported covariance (the estimator's sandwich
//! `H⁻¹ (Σ Jᵀ W Σ_r W J) H⁻¹`), which is what the unweighted estimator's error really is.

use crate::geometry::{perturb_left, skew};
use nalgebra::{Isometry3, Matrix4, Matrix6, SMatrix, Vector4, Vector6};

use super::{Observation, SolveError, Targets, spd_inverse6, weak_directions};

/// Settings of the baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaselineConfig {
    /// Huber threshold in units of the residual's robust spread.
    pub huber_k: f64,
    /// Gauss–Newton iterations.
    pub max_iterations: usize,
}

impl Default for BaselineConfig {
    fn default() -> Self {
        BaselineConfig {
            huber_k: 1.345,
            max_iterations: 30,
        }
    }
}

/// The baseline's result.
#[derive(Debug, Clone, PartialEq)]
pub struct BaselineSolution {
    /// The estimate.
    pub camera_from_lidar: Isometry3<f64>,
    /// Its covariance from the plane covariances (sandwich).
    pub covariance: Matrix6<f64>,
    /// Gauss–Newton iterations run.
    pub iterations: usize,
    /// RMS of the normal residuals (radians, small-angle).
    pub rms_normal_rad: f64,
    /// RMS of the distance residuals, metres.
    pub rms_distance_m: f64,
}

/// Smallest robust spread used for scaling, so a noise-free set does not divide by zero.
const MIN_SPREAD_NORMAL_RAD: f64 = 1e-6;
const MIN_SPREAD_DISTANCE_M: f64 = 1e-6;

fn residual(
    o: &Observation,
    t: &Isometry3<f64>,
) -> (Vector4<f64>, SMatrix<f64, 4, 6>, Matrix4<f64>) {
    let cam = o.camera_plane();
    let n_pred = t.rotation * o.lidar_plane.normal;
    let d_pred = o.lidar_plane.d_m + n_pred.dot(&t.translation.vector);
    let r = Vector4::new(
        cam.normal.x - n_pred.x,
        cam.normal.y - n_pred.y,
        cam.normal.z - n_pred.z,
        cam.d_m - d_pred,
    );
    let mut j = SMatrix::<f64, 4, 6>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&skew(&n_pred));
    j.fixed_view_mut::<1, 3>(3, 3)
        .copy_from(&(-n_pred.transpose()));
    // Covariance of r: camera plane plus the LiDAR plane mapped by ∂[n'; d']/∂[n_l; d_l].
    let rot = t.rotation.to_rotation_matrix().into_inner();
    let mut jl = Matrix4::zeros();
    jl.fixed_view_mut::<3, 3>(0, 0).copy_from(&rot);
    jl.fixed_view_mut::<1, 3>(3, 0)
        .copy_from(&(t.translation.vector.transpose() * rot));
    jl.m44 = 1.0;
    let cov = cam.covariance + jl * o.lidar_plane.covariance * jl.transpose();
    (r, j, cov)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

/// The plane-to-plane estimate from `initial`.
pub fn solve_plane_to_plane(
    observations: &[Observation],
    initial: &Isometry3<f64>,
    config: &BaselineConfig,
) -> Result<BaselineSolution, SolveError> {
    if observations.len() < 3 {
        return Err(SolveError::TooFewObservations {
            method: "plane-to-plane",
            needed: 3,
            got: observations.len(),
        });
    }
    let mut t = *initial;
    let mut iterations = 0;
    let scales = |t: &Isometry3<f64>| {
        let rs: Vec<Vector4<f64>> = observations.iter().map(|o| residual(o, t).0).collect();
        let sn = 1.4826
            * median(
                rs.iter()
                    .flat_map(|r| [r.x.abs(), r.y.abs(), r.z.abs()])
                    .collect(),
            );
        let sd = 1.4826 * median(rs.iter().map(|r| r.w.abs()).collect());
        (sn.max(MIN_SPREAD_NORMAL_RAD), sd.max(MIN_SPREAD_DISTANCE_M))
    };
    let system = |t: &Isometry3<f64>, (sn, sd): (f64, f64)| {
        let mut h = Matrix6::zeros();
        let mut g = Vector6::zeros();
        let mut meat = Matrix6::zeros();
        for o in observations {
            let (r, j, cov) = residual(o, t);
            let weights = Vector4::from_iterator(r.iter().enumerate().map(|(k, rk)| {
                let s = if k < 3 { sn } else { sd };
                let rn = rk / s;
                let hw = if rn.abs() <= config.huber_k {
                    1.0
                } else {
                    config.huber_k / rn.abs()
                };
                hw / (s * s)
            }));
            let w = Matrix4::from_diagonal(&weights);
            h += j.transpose() * w * j;
            g += j.transpose() * w * r;
            meat += j.transpose() * w * cov * w * j;
        }
        (h, g, meat)
    };
    let mut sc = scales(&t);
    for _ in 0..config.max_iterations {
        iterations += 1;
        let (h, g, _) = system(&t, sc);
        let step = -h
            .cholesky()
            .ok_or_else(|| SolveError::Degenerate {
                weak: weak_directions(&h, &Targets::default()),
            })?
            .solve(&g);
        t = perturb_left(&t, &step);
        sc = scales(&t);
        if step.norm() < 1e-12 {
            break;
        }
    }
    let (h, _, meat) = system(&t, sc);
    let h_inv = spd_inverse6(&h).ok_or(SolveError::Singular("plane-to-plane normal equations"))?;
    let covariance = h_inv * meat * h_inv;
    let rs: Vec<Vector4<f64>> = observations.iter().map(|o| residual(o, &t).0).collect();
    let m = rs.len() as f64;
    Ok(BaselineSolution {
        camera_from_lidar: t,
        covariance,
        iterations,
        rms_normal_rad: (rs.iter().map(|r| r.xyz().norm_squared()).sum::<f64>() / m).sqrt(),
        rms_distance_m: (rs.iter().map(|r| r.w * r.w).sum::<f64>() / m).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn plane_residual_jacobian_matches_finite_differences() {
        let mut rng = crate::solve::synth::SynthRng::new(7);
        let cam = crate::solve::synth::PinholeCamera::default_automotive();
        let truth = crate::solve::synth::random_extrinsic(&mut rng);
        let cfg = crate::solve::synth::SceneConfig {
            poses: 1,
            ..crate::solve::synth::SceneConfig::a3_default()
        };
        let scene = crate::solve::synth::simulate(&cfg, &cam, &truth, &mut rng).unwrap();
        let o = &scene.observations[0];
        let t = perturb_left(&truth, &Vector6::new(0.01, -0.02, 0.01, 0.03, 0.02, -0.01));
        let (r0, j, _) = residual(o, &t);
        let h = 1e-7;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let (r1, _, _) = residual(o, &perturb_left(&t, &d));
            let num = (r1 - r0) / h;
            assert!(
                (num - j.column(k)).norm() < 1e-5,
                "col {k}: {num} vs {}",
                j.column(k)
            );
        }
        let _ = Vector3::<f64>::zeros();
    }
}
