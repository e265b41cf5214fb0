//! The measurement model shared by the ML adjustment, the bound and the coverage: corner pixels
//! through the lens model, and LiDAR ranges along each beam to the board plane.
//!
//! # Range likelihood
//!
//! The LiDAR measures a range `ρ` along a known beam (origin `o`, unit direction `b`) with Gaussian
//! noise `σ_r` along the beam. The board plane `n·p = d` (camera frame, after mapping the beam with
//! `camera_from_lidar`) predicts the range `ρ*(θ) = (d − n·o) / (n·b)`. The likelihood of the
//! measurement is therefore `N(ρ − ρ*(θ); 0, σ_r²)`: the residual is the *range* error, not the
//! point-to-plane distance `s = n·p − d = (n·b)(ρ − ρ*)`. Weighting `s` by `1/σ_r` would understate
//! the noise of oblique returns by the factor `n·b` (and bias the estimate towards frontal boards);
//! `s / (n·b)` is exact.
//!
//! # Jacobians
//!
//! With left perturbations in the camera frame, `δT = [ω, v]` on `camera_from_lidar` and
//! `δB = [φ, w]` on `camera_from_board`, and `q* = o + ρ* b` the predicted hit point (camera frame):
//! `∂(ρ − ρ*)/∂δT = [(q* × n)ᵀ, nᵀ] / (n·b)` and `∂/∂δB = −∂/∂δT` (a joint motion of sensor and board
//! changes no range). The rotation of the board about the camera origin leaves `d` unchanged
//! (`δd = n·w`), which is why no `t_B` term appears.

use crate::camera::Projection;
use crate::geometry::skew;
use nalgebra::{Isometry3, Matrix2x6, Matrix3, Point3, RowVector6, Vector2, Vector3};

use super::LidarPoint;

/// Beams meeting the board plane at a cosine below this are not used: the range there is
/// ill-conditioned in the plane's pose (and real returns at such angles are unreliable).
pub const MIN_BEAM_INCIDENCE_COS: f64 = 0.1;

/// Predicted pixel minus observed pixel, and its Jacobian with respect to the left perturbation of
/// `camera_from_board`. `None` where the lens model is undefined.
pub fn corner_residual(
    camera: &dyn Projection,
    camera_from_board: &Isometry3<f64>,
    corner_in_board: &Point3<f64>,
    pixel: &Vector2<f64>,
) -> Option<(Vector2<f64>, Matrix2x6<f64>)> {
    let p = camera_from_board * corner_in_board;
    let (uv, j_pi) = camera.project_with_jacobian(&p.coords)?;
    let mut dp = nalgebra::Matrix3x6::zeros();
    dp.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-skew(&p.coords)));
    dp.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&nalgebra::Matrix3::identity());
    Some((uv - pixel, j_pi * dp))
}

/// A range residual and what it says about the board.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeResidual {
    /// Measured minus predicted range, metres.
    pub residual_m: f64,
    /// Jacobian of the residual with respect to the left perturbation of `camera_from_lidar`; the
    /// Jacobian with respect to `camera_from_board` is its negative.
    pub d_extrinsic: RowVector6<f64>,
    /// The predicted hit point in the board frame (for the outline test).
    pub hit_in_board: Point3<f64>,
    /// Cosine between the beam and the board normal.
    pub incidence_cos: f64,
}

/// The range residual of one LiDAR return against the board plane (`z = 0` of `camera_from_board`).
/// `None` when the beam runs (nearly) parallel to the plane or the plane is behind the beam.
pub fn range_residual(
    camera_from_lidar: &Isometry3<f64>,
    camera_from_board: &Isometry3<f64>,
    point: &LidarPoint,
) -> Option<RangeResidual> {
    RangeModel::new(camera_from_lidar, camera_from_board).residual(point)
}

/// [`range_residual`] with everything that depends only on the two poses computed once, for the
/// inner loops over thousands of returns.
#[derive(Debug, Clone, Copy)]
pub struct RangeModel {
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
    normal: Vector3<f64>,
    d: f64,
    // `board_from_camera` as a matrix and a translation: a quaternion rotation per return costs
    // twice the multiplications, in the loop the ML adjustment spends most of its time in.
    board_from_camera_rotation: Matrix3<f64>,
    board_from_camera_translation: Vector3<f64>,
}

impl RangeModel {
    /// The model for one extrinsic and one board pose.
    pub fn new(camera_from_lidar: &Isometry3<f64>, camera_from_board: &Isometry3<f64>) -> Self {
        let normal: Vector3<f64> = camera_from_board.rotation * Vector3::z();
        let board_from_camera = camera_from_board.inverse();
        RangeModel {
            rotation: camera_from_lidar.rotation.to_rotation_matrix().into_inner(),
            translation: camera_from_lidar.translation.vector,
            normal,
            d: normal.dot(&camera_from_board.translation.vector),
            board_from_camera_rotation: board_from_camera
                .rotation
                .to_rotation_matrix()
                .into_inner(),
            board_from_camera_translation: board_from_camera.translation.vector,
        }
    }

    /// The residual of one return.
    pub fn residual(&self, point: &LidarPoint) -> Option<RangeResidual> {
        let n = &self.normal;
        let o = self.rotation * point.beam_origin_in_lidar + self.translation;
        let b = self.rotation * point.beam_direction_in_lidar;
        let c = n.dot(&b);
        if c.abs() < MIN_BEAM_INCIDENCE_COS {
            return None;
        }
        let rho_pred = (self.d - n.dot(&o)) / c;
        if rho_pred <= 0.0 {
            return None;
        }
        let q = o + b * rho_pred;
        let rot = q.cross(n) / c;
        let tr = n / c;
        Some(RangeResidual {
            residual_m: point.range_m - rho_pred,
            d_extrinsic: RowVector6::new(rot.x, rot.y, rot.z, tr.x, tr.y, tr.z),
            hit_in_board: Point3::from(
                self.board_from_camera_rotation * q + self.board_from_camera_translation,
            ),
            incidence_cos: c.abs(),
        })
    }
}

/// Whether a hit point (board frame) lies inside the outline grown by `margin_m`.
pub fn inside_outline(hit_in_board: &Point3<f64>, outline: &[f64; 4], margin_m: f64) -> bool {
    let [x0, y0, x1, y1] = *outline;
    hit_in_board.x >= x0 - margin_m
        && hit_in_board.x <= x1 + margin_m
        && hit_in_board.y >= y0 - margin_m
        && hit_in_board.y <= y1 + margin_m
}

/// Gauss–Newton iterations of [`refine_board_pose`].
const POSE_REFINE_ITERATIONS: usize = 8;

/// Refines a board pose from its corners (the PnP's final step: reprojection error, pixels of
/// equal noise `sigma_px`) and returns it with its covariance `σ²(JᵀJ)⁻¹`. `None` when a corner
/// index lies outside the board, the lens model is undefined at a corner, or the system is
/// singular (fewer than 3 usable corners).
pub fn refine_board_pose(
    camera: &dyn Projection,
    board: &crate::board::Board,
    corners: &[super::Corner],
    sigma_px: f64,
    initial: &Isometry3<f64>,
) -> Option<(Isometry3<f64>, nalgebra::Matrix6<f64>)> {
    let mut pose = *initial;
    let mut cov = nalgebra::Matrix6::zeros();
    for _ in 0..POSE_REFINE_ITERATIONS {
        let mut h = nalgebra::Matrix6::zeros();
        let mut g = nalgebra::Vector6::zeros();
        for c in corners {
            let x = corner_in_board(board, c.index)?;
            let (r, j) = corner_residual(camera, &pose, &x, &c.pixel)?;
            h += j.transpose() * j;
            g += j.transpose() * r;
        }
        let chol = h.cholesky()?;
        let step = -chol.solve(&g);
        cov = chol.inverse() * (sigma_px * sigma_px);
        pose = crate::geometry::perturb_left(&pose, &step);
        if step.norm() < 1e-12 {
            break;
        }
    }
    Some((pose, cov))
}

/// The board-frame position of a corner index; `None` outside the board's inner-corner grid.
pub fn corner_in_board(board: &crate::board::Board, index: [u32; 2]) -> Option<Point3<f64>> {
    let [c, r] = index.map(|v| v as usize);
    (c < board.inner_corners[0] && r < board.inner_corners[1]).then(|| board.corner(c, r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::perturb_left;
    use crate::solve::synth::PinholeCamera;
    use nalgebra::Vector6;

    fn poses() -> (Isometry3<f64>, Isometry3<f64>) {
        let t = Isometry3::new(
            Vector3::new(0.03, -0.12, 0.05),
            Vector3::new(1.2, -1.1, 1.3),
        );
        let b = Isometry3::new(Vector3::new(-0.2, -0.1, 2.1), Vector3::new(0.3, -0.4, 0.2));
        (t, b)
    }

    #[test]
    fn corner_jacobian_matches_finite_differences() {
        let cam = PinholeCamera::new(800.0, 810.0, 640.0, 480.0, [1280, 960]);
        let (_, b) = poses();
        let x = Point3::new(0.12, 0.08, 0.0);
        let px = Vector2::new(600.0, 500.0);
        let (r0, j) = corner_residual(&cam, &b, &x, &px).unwrap();
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let (r1, _) = corner_residual(&cam, &perturb_left(&b, &d), &x, &px).unwrap();
            let num = (r1 - r0) / h;
            assert!(
                (num - j.column(k)).norm() < 1e-3 * (1.0 + num.norm()),
                "col {k}: {num} vs {}",
                j.column(k)
            );
        }
    }

    #[test]
    fn range_jacobians_match_finite_differences() {
        let (t, b) = poses();
        // A beam from a 15 mm-offset origin that hits the board near its middle.
        let target_in_camera = b * Point3::new(0.15, 0.1, 0.0);
        let origin = Vector3::new(0.015, 0.0, 0.0);
        let target_in_lidar = t.inverse() * target_in_camera;
        let dir = (target_in_lidar.coords - origin).normalize();
        let point = LidarPoint {
            p_in_lidar: origin + dir * 2.0,
            beam_origin_in_lidar: origin,
            beam_direction_in_lidar: dir,
            range_m: 2.0,
        };
        let r0 = range_residual(&t, &b, &point).unwrap();
        assert!((r0.hit_in_board - Point3::new(0.15, 0.1, 0.0)).norm() < 1e-9);
        let h = 1e-7;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let rt = range_residual(&perturb_left(&t, &d), &b, &point).unwrap();
            let rb = range_residual(&t, &perturb_left(&b, &d), &point).unwrap();
            let num_t = (rt.residual_m - r0.residual_m) / h;
            let num_b = (rb.residual_m - r0.residual_m) / h;
            assert!(
                (num_t - r0.d_extrinsic[k]).abs() < 1e-5,
                "T col {k}: {num_t} vs {}",
                r0.d_extrinsic[k]
            );
            assert!(
                (num_b + r0.d_extrinsic[k]).abs() < 1e-5,
                "B col {k}: {num_b} vs {}",
                -r0.d_extrinsic[k]
            );
        }
    }

    #[test]
    fn range_residual_is_the_range_error_not_the_plane_distance() {
        let (t, b) = poses();
        let target_in_lidar = t.inverse() * (b * Point3::new(0.1, 0.1, 0.0));
        let dir = target_in_lidar.coords.normalize();
        let true_range = target_in_lidar.coords.norm();
        let point = LidarPoint {
            p_in_lidar: dir * (true_range + 0.01),
            beam_origin_in_lidar: Vector3::zeros(),
            beam_direction_in_lidar: dir,
            range_m: true_range + 0.01,
        };
        let r = range_residual(&t, &b, &point).unwrap();
        assert!((r.residual_m - 0.01).abs() < 1e-9, "{}", r.residual_m);
        assert!(r.incidence_cos < 0.99, "the test wants an oblique beam");
    }
}
