//! Planes `n · p = d`: the camera's board plane from a pose, and the LiDAR plane fit by maximum
//! likelihood along the beams (the fit an extractor hands over in [`PlaneFit`]).

use crate::geometry::skew;
use nalgebra::{Isometry3, Matrix3, Matrix4, Matrix4x3, Matrix6, SMatrix, Vector3};

use super::{LidarPoint, PlaneFit};

/// The board plane (board z = 0) in the output frame of `frame_from_board`, with the covariance of
/// `[n; d]` propagated from the pose's (left perturbation [φ, w]: `δn = φ × n`, `δd = n · w`).
pub fn plane_from_pose(frame_from_board: &Isometry3<f64>, covariance: &Matrix6<f64>) -> PlaneFit {
    let n = frame_from_board.rotation * Vector3::z();
    let d = n.dot(&frame_from_board.translation.vector);
    let mut j = SMatrix::<f64, 4, 6>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&n)));
    j.fixed_view_mut::<1, 3>(3, 3).copy_from(&n.transpose());
    PlaneFit {
        normal: n,
        d_m: d,
        covariance: j * covariance * j.transpose(),
        rms_m: 0.0,
    }
}

/// Gauss–Newton iterations of the plane fit; it starts at the PCA plane, which is already within
/// the noise, so a handful suffice.
const PLANE_FIT_ITERATIONS: usize = 5;

/// Two unit vectors completing `n` to an orthonormal basis.
pub fn tangent_basis(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = n.cross(&helper).normalize();
    let e2 = n.cross(&e1);
    (e1, e2)
}

/// Maximum-likelihood plane through LiDAR returns with Gaussian range noise `sigma_range_m` along
/// each beam (residual = measured − predicted range, see [`super::model`]), with the covariance of
/// `[n; d]` from the Gauss–Newton information. The normal points away from the sensor (`d > 0`).
/// `None` with fewer than 3 points or collinear points.
pub fn fit_lidar_plane(points: &[LidarPoint], sigma_range_m: f64) -> Option<PlaneFit> {
    if points.len() < 3 {
        return None;
    }
    let count = points.len() as f64;
    let centroid = points.iter().map(|p| p.p_in_lidar).sum::<Vector3<f64>>() / count;
    let scatter = points.iter().fold(Matrix3::zeros(), |acc, p| {
        let v = p.p_in_lidar - centroid;
        acc + v * v.transpose()
    });
    let [(_, smallest), (middle, _), _] = super::sorted_eigen3(&scatter);
    if middle <= 1e-12 * count {
        return None;
    }
    let mut n: Vector3<f64> = smallest;
    let mut d = n.dot(&centroid);
    if d < 0.0 {
        n = -n;
        d = -d;
    }
    let mut cov3 = Matrix3::zeros();
    let mut sum_sq = 0.0;
    for _ in 0..PLANE_FIT_ITERATIONS {
        let (e1, e2) = tangent_basis(&n);
        let mut h = Matrix3::zeros();
        let mut g = Vector3::zeros();
        sum_sq = 0.0;
        for p in points {
            let c = n.dot(&p.beam_direction_in_lidar);
            if c.abs() < super::model::MIN_BEAM_INCIDENCE_COS {
                continue;
            }
            let rho_pred = (d - n.dot(&p.beam_origin_in_lidar)) / c;
            let f = p.range_m - rho_pred;
            let q = p.beam_origin_in_lidar + p.beam_direction_in_lidar * rho_pred;
            let j = Vector3::new(q.dot(&e1) / c, q.dot(&e2) / c, -1.0 / c);
            h += j * j.transpose();
            g += j * f;
            sum_sq += f * f;
        }
        let chol = h.cholesky()?;
        let step = -chol.solve(&g);
        cov3 = chol.inverse() * (sigma_range_m * sigma_range_m);
        n = (n + e1 * step.x + e2 * step.y).normalize();
        d += step.z;
    }
    let (e1, e2) = tangent_basis(&n);
    // The covariance above is in the basis of the last iteration's tangents; the step there was
    // within the noise, so the basis change is negligible.
    let mut m = Matrix4x3::zeros();
    m.fixed_view_mut::<3, 1>(0, 0).copy_from(&e1);
    m.fixed_view_mut::<3, 1>(0, 1).copy_from(&e2);
    m.m43 = 1.0;
    let covariance: Matrix4<f64> = m * cov3 * m.transpose();
    Some(PlaneFit {
        normal: n,
        d_m: d,
        covariance,
        rms_m: (sum_sq / count).sqrt(),
    })
}
