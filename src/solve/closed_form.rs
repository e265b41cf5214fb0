//! The closed-form start, needing no prior: the rotation from the plane normals (Kabsch/SVD on
//! camera normals against LiDAR normals), then the translation by linear least squares on the plane
//! distances (`d_c = d_l + n_c · t`).

use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::{Axis, Observation, SolveError, WeakDirection, dominant_axis};

/// Normals are "spread" in a direction when the normalised scatter `Σ n nᵀ / m` has an eigenvalue
/// of at least this there: an RMS spread of sin(5°) about the mean normal. Below it the linear
/// systems are too ill-conditioned to give a usable start; whether a spread set is *good enough*
/// is the stop rule's business, not the start's.
pub const MIN_NORMAL_SPREAD_EIGEN: f64 = 0.0076;

/// The closed-form estimate of `camera_from_lidar` from the observations' planes.
///
/// Degenerate when the camera normals do not span three dimensions (the translation along the
/// missing direction is free) or span fewer than two (the rotation about the common normal is
/// free too); the error names those directions.
pub fn closed_form(observations: &[Observation]) -> Result<Isometry3<f64>, SolveError> {
    if observations.len() < 3 {
        return Err(SolveError::TooFewObservations {
            method: "closed-form start",
            needed: 3,
            got: observations.len(),
        });
    }
    let planes: Vec<_> = observations
        .iter()
        .map(|o| (o.camera_plane(), o.lidar_plane))
        .collect();
    let m = planes.len() as f64;
    let scatter = planes.iter().fold(Matrix3::zeros(), |acc, (c, _)| {
        acc + c.normal * c.normal.transpose()
    }) / m;
    let mut weak = Vec::new();
    let [(low, low_dir), (mid, mid_dir), (_, high_dir)] = super::sorted_eigen3(&scatter);
    let weak_dir = |rot: Vector3<f64>, tr: Vector3<f64>| {
        let dir = nalgebra::Vector6::new(rot.x, rot.y, rot.z, tr.x, tr.y, tr.z);
        WeakDirection {
            axis: dominant_axis(&dir),
            direction_scaled: dir,
            sigma_over_target: f64::INFINITY,
        }
    };
    if low < MIN_NORMAL_SPREAD_EIGEN {
        weak.push(weak_dir(Vector3::zeros(), low_dir));
    }
    if mid < MIN_NORMAL_SPREAD_EIGEN {
        weak.push(weak_dir(Vector3::zeros(), mid_dir));
        weak.push(weak_dir(high_dir, Vector3::zeros()));
    }
    if !weak.is_empty() {
        return Err(SolveError::Degenerate { weak });
    }
    // Kabsch: R = argmin Σ ‖n_c − R n_l‖², from the SVD of Σ n_c n_lᵀ.
    let h = planes.iter().fold(Matrix3::zeros(), |acc, (c, l)| {
        acc + c.normal * l.normal.transpose()
    });
    let svd = h.svd(true, true);
    let (u, v_t) = svd
        .u
        .zip(svd.v_t)
        .ok_or(SolveError::Singular("Kabsch SVD"))?;
    let sign = (u * v_t).determinant().signum();
    let fix = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign));
    let rot = Rotation3::from_matrix_unchecked(u * fix * v_t);
    // Translation: Σ n_c n_cᵀ t = Σ n_c (d_c − d_l).
    let a = scatter * m;
    let b = planes.iter().fold(Vector3::zeros(), |acc, (c, l)| {
        acc + c.normal * (c.d_m - l.d_m)
    });
    let t = a
        .cholesky()
        .ok_or(SolveError::Singular("closed-form translation"))?
        .solve(&b);
    Ok(Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// Information of the closed form's plane set in the six axes, for reporting: rotation about `a`
/// is seen by normals not parallel to `a`, translation along `a` by normals with a component on
/// `a`. (Unit noise; only its null space is meaningful.)
pub fn plane_set_information(observations: &[Observation]) -> Matrix6<f64> {
    let mut info = Matrix6::zeros();
    for o in observations {
        let n = o.camera_plane().normal;
        let mut j = nalgebra::SMatrix::<f64, 4, 6>::zeros();
        j.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&(-crate::geometry::skew(&n)));
        j.fixed_view_mut::<1, 3>(3, 3).copy_from(&n.transpose());
        info += j.transpose() * j;
    }
    info
}

/// Name of the axis of a weak direction, for messages.
pub fn weak_axes(weak: &[WeakDirection]) -> Vec<Axis> {
    weak.iter().map(|w| w.axis).collect()
}
