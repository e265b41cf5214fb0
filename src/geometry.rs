//! Rigid-body helpers shared by the estimators: SO(3)/SE(3) exponential and logarithm, skew matrices
//! and the left-perturbation convention of the crate docs (`T' = exp(δ) · T`, δ = [ω, v]).

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};

/// The skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// SO(3) exponential of a rotation vector (axis · angle, radians).
pub fn so3_exp(omega: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*omega)
}

/// SO(3) logarithm: the rotation vector of `q`, with angle in [0, π].
pub fn so3_log(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    q.scaled_axis()
}

/// Applies a left perturbation `δ = [ω, t]` to a pose: `exp(δ) · T`, where the perturbation's
/// rotation is `exp(ω)` and its translation is `t`, both expressed in the output frame of `T`.
///
/// This is the parameterisation in which every 6×6 pose covariance of the project is expressed:
/// a point `p' = R(ω)·(T·p) + t`, so to first order `δp' = -[T·p]× ω + t`.
pub fn perturb_left(pose: &Isometry3<f64>, delta: &Vector6<f64>) -> Isometry3<f64> {
    let omega = Vector3::new(delta[0], delta[1], delta[2]);
    let t = Vector3::new(delta[3], delta[4], delta[5]);
    let d = Isometry3::from_parts(Translation3::from(t), so3_exp(&omega));
    d * pose
}

/// The left perturbation that takes `from` to `to`: `to = exp(δ) · from` (inverse of
/// [`perturb_left`]).
pub fn left_delta(from: &Isometry3<f64>, to: &Isometry3<f64>) -> Vector6<f64> {
    let d = to * from.inverse();
    let omega = so3_log(&d.rotation);
    let t = d.translation.vector;
    Vector6::new(omega.x, omega.y, omega.z, t.x, t.y, t.z)
}

/// Rotation angle between two poses' rotations, radians.
pub fn rotation_angle_between(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    a.rotation.angle_to(&b.rotation)
}

/// Builds an isometry from a row-major 3×4 or 4×4 matrix, re-orthonormalising the rotation (the
/// nearest rotation in the Frobenius sense) so that values printed with limited precision still give
/// a proper rotation. Returns `None` when the 3×3 block is not close to a rotation (|det − 1| > 1e-3
/// or ‖RᵀR − I‖ > 1e-3).
pub fn isometry_from_rows(rows: &[[f64; 4]]) -> Option<Isometry3<f64>> {
    let r0 = rows.first()?;
    let r1 = rows.get(1)?;
    let r2 = rows.get(2)?;
    let m = Matrix3::new(
        r0[0], r0[1], r0[2], r1[0], r1[1], r1[2], r2[0], r2[1], r2[2],
    );
    if (m.determinant() - 1.0).abs() > 1e-3
        || (m.transpose() * m - Matrix3::identity()).norm() > 1e-3
    {
        return None;
    }
    // Nearest rotation: U·Vᵀ from the SVD (det is positive here, checked above).
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let rot = Rotation3::from_matrix_unchecked(u * v_t);
    Some(Isometry3::from_parts(
        Translation3::new(r0[3], r1[3], r2[3]),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// Row-major 4×4 matrix of an isometry.
pub fn isometry_to_rows(t: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m = t.to_homogeneous();
    [
        [m.m11, m.m12, m.m13, m.m14],
        [m.m21, m.m22, m.m23, m.m24],
        [m.m31, m.m32, m.m33, m.m34],
        [m.m41, m.m42, m.m43, m.m44],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn left_perturbation_round_trips() {
        let pose = Isometry3::new(Vector3::new(0.3, -1.0, 2.0), Vector3::new(0.2, -0.5, 1.1));
        let delta = Vector6::new(0.01, -0.02, 0.03, 0.1, 0.2, -0.3);
        let moved = perturb_left(&pose, &delta);
        let back = left_delta(&pose, &moved);
        assert!((back - delta).norm() < 1e-12, "{back} vs {delta}");
    }

    #[test]
    fn perturbation_first_order_matches_skew_formula() {
        let pose = Isometry3::new(Vector3::new(0.3, -1.0, 2.0), Vector3::new(0.2, -0.5, 1.1));
        let p = nalgebra::Point3::new(1.0, 2.0, 3.0);
        let q = pose * p;
        let h = 1e-7;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let moved = perturb_left(&pose, &d) * p;
            let numeric = (moved - q) / h;
            let mut analytic = Vector3::zeros();
            if k < 3 {
                let mut w = Vector3::zeros();
                w[k] = 1.0;
                analytic = -skew(&q.coords) * w;
            } else {
                analytic[k - 3] = 1.0;
            }
            assert!(
                (numeric - analytic).norm() < 1e-5,
                "column {k}: {numeric} vs {analytic}"
            );
        }
    }

    #[test]
    fn rows_round_trip_and_reject_non_rotations() {
        let pose = Isometry3::new(Vector3::new(0.3, -1.0, 2.0), Vector3::new(0.2, -0.5, 1.1));
        let rows = isometry_to_rows(&pose);
        let back = isometry_from_rows(&rows).unwrap();
        assert!(left_delta(&pose, &back).norm() < 1e-12);
        let mut bad = rows;
        bad[0][0] *= 2.0;
        assert!(isometry_from_rows(&bad).is_none());
    }
}
