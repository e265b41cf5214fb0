//! The board pose from its detected corners: planar PnP through any lens model, with covariance.
//!
//! 1. Every pixel is unprojected through the lens model to a ray, so the start works the same for
//!    pinhole and fisheye lenses; rays are put on the normalised plane z = 1.
//! 2. A homography board plane → normalised plane by the normalised DLT (Hartley's conditioning).
//! 3. IPPE (Collins & Bartoli, "Infinitesimal Plane-based Pose Estimation", IJCV 2014) at the board
//!    centroid gives the two rotations a plane's image admits to first order (the well-known
//!    flip ambiguity of small or distant boards); the translation of each follows linearly.
//! 4. Levenberg–Marquardt on the pixel residuals through the lens model (analytic Jacobians, left
//!    perturbation `T' = exp(δ)·T` as in the crate docs) refines both; the one with the smaller
//!    cost wins.
//! 5. Covariance σ² (JᵀJ)⁻¹ at the optimum (Gauss–Newton approximation; exact to first order in
//!    the pixel noise), in the crate's order [rotation vector, translation].

use super::{LensError, Projection};
use crate::geometry::{perturb_left, skew};
use nalgebra::{
    Isometry3, Matrix2x3, Matrix3, Matrix4, Matrix6, Point3, Rotation3, SMatrix, SVector,
    Translation3, UnitQuaternion, Vector2, Vector3, Vector6,
};

/// Fewest corners a planar pose is computed from (a homography needs four).
pub const MIN_CORNERS: usize = 4;

/// Board points must lie on z = 0 within this, metres.
pub const MAX_BOARD_POINT_Z_M: f64 = 1e-9;

/// Corners whose board points are closer than this to a common line (as a fraction of their
/// spread) are collinear: the pose about that line is then undetermined.
const MIN_PLANAR_SPREAD_RATIO: f64 = 1e-6;

/// Rays closer than this to the image plane (cos of the angle to the optical axis) cannot be put
/// on the normalised plane for the homography start.
const MIN_RAY_Z: f64 = 1e-3;

/// Below this cost difference (in units of σ², i.e. a χ² difference) between the two local minima
/// the pose is ambiguous: a likelihood ratio of exp(−16/2) ≈ 3·10⁻⁴ is the least accepted.
pub const AMBIGUOUS_DELTA_CHI2: f64 = 16.0;

/// Levenberg–Marquardt iteration limit.
const LM_MAX_ITERATIONS: usize = 100;

/// LM stops when a step changes the pose by less than this (radians and metres).
const LM_STEP_TOLERANCE: f64 = 1e-12;

/// LM stops when the cost decreases by less than this fraction.
const LM_COST_TOLERANCE: f64 = 1e-14;

/// The pixel noise of the corners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PixelNoise {
    /// Known standard deviation per pixel coordinate, pixels.
    SigmaPx(f64),
    /// Estimate it from the residuals (√(Σr² / (2N − 6))).
    FromResiduals,
}

/// The board plane in the camera frame: points p on the board satisfy n·p = d.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneInCamera {
    /// Unit normal: the board's z axis in the camera frame (pointing into the board, away from
    /// the printed face, i.e. away from the camera when the board faces it).
    pub normal: Vector3<f64>,
    /// Signed distance from the camera centre, metres (positive when the board faces the camera).
    pub d_m: f64,
}

/// A board pose fitted to detected corners.
#[derive(Debug, Clone, PartialEq)]
pub struct BoardPose {
    /// Maps board-frame points into the camera frame.
    pub camera_from_board: Isometry3<f64>,
    /// 6×6 covariance of the pose, order [rotation vector (rad), translation (m)], left
    /// perturbation `T' = exp(δ)·T`: σ² (JᵀJ)⁻¹ with σ = [`BoardPose::sigma_px`].
    pub covariance: Matrix6<f64>,
    /// The pixel noise σ the covariance uses: the given one, or the estimate.
    pub sigma_px: f64,
    /// σ estimated from the residuals, √(Σr² / (2N − 6)) (NaN for N = 3, never here since N ≥ 4
    /// gives 2N − 6 ≥ 2), whichever noise was asked for.
    pub sigma_px_estimated: f64,
    /// Root-mean-square reprojection error, pixels: √(Σ‖r‖² / N).
    pub reprojection_rms_px: f64,
    /// The board plane in the camera frame.
    pub plane_in_camera: PlaneInCamera,
    /// 4×4 covariance of (n, d) (n first). Rank 3: the unit-norm gauge leaves no variance along
    /// (n, 0), so it is singular in that direction; use a pseudo-inverse or a tangent basis.
    pub plane_covariance: Matrix4<f64>,
    /// Residual per corner, projected minus detected, pixels.
    pub residuals_px: Vec<Vector2<f64>>,
    /// Levenberg–Marquardt iterations of the winning candidate.
    pub iterations: usize,
    /// The other local minimum, when the second IPPE start converged somewhere else: the
    /// mirror pose a plane's image admits (the board tilted the other way about the line of
    /// sight). See [`BoardPose::is_ambiguous`].
    pub alternative: Option<AlternativePose>,
    /// The winner's cost Σ‖r‖², px².
    pub cost_px2: f64,
}

/// The second local minimum of a planar pose.
#[derive(Debug, Clone, PartialEq)]
pub struct AlternativePose {
    /// The mirror pose.
    pub camera_from_board: Isometry3<f64>,
    /// Its cost Σ‖r‖², px² (never below the winner's).
    pub cost_px2: f64,
}

impl BoardPose {
    /// Whether the data cannot tell the pose from its mirror: the alternative's cost exceeds the
    /// winner's by less than [`AMBIGUOUS_DELTA_CHI2`] σ². The covariance describes the winner's
    /// minimum only; for an ambiguous pose the truth may be the other one (typical of a small or
    /// distant board seen nearly face-on), so such a pose should not be used as a measurement.
    pub fn is_ambiguous(&self) -> bool {
        self.alternative.as_ref().is_some_and(|alt| {
            (alt.cost_px2 - self.cost_px2) / (self.sigma_px * self.sigma_px) < AMBIGUOUS_DELTA_CHI2
        })
    }
}

/// Why a board pose could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PnpError {
    /// Fewer corners than a planar pose needs.
    #[error("{found} corners, at least {MIN_CORNERS} needed for a planar pose")]
    TooFewCorners { found: usize },
    /// The board points and the pixels do not pair up.
    #[error("{board_points} board points but {pixels} pixels")]
    LengthMismatch { board_points: usize, pixels: usize },
    /// A board point or pixel is NaN or infinite.
    #[error("corner {index}: non-finite board point or pixel")]
    NonFinite { index: usize },
    /// A board point is off the board plane z = 0.
    #[error("corner {index}: board point has z = {z_m} m, expected 0 (planar board)")]
    NotPlanar { index: usize, z_m: f64 },
    /// The board points are (nearly) collinear or coincident.
    #[error("the board points are collinear: the pose is undetermined about their line")]
    Collinear,
    /// The corners' rays lie in one plane through the camera centre: the board is seen edge-on.
    #[error("the corners' image is collinear: the board is seen edge-on")]
    CollinearImage,
    /// The given pixel noise is not a positive number.
    #[error("pixel noise sigma {0} px: expected a finite positive number")]
    InvalidNoise(f64),
    /// A pixel could not be unprojected through the lens model.
    #[error("corner {index}: {source}")]
    Unproject { index: usize, source: LensError },
    /// A pixel's ray is at or beyond 90° from the optical axis.
    #[error("corner {index}: ray at or beyond 90° from the optical axis")]
    RayBehindCamera { index: usize },
    /// No start pose could be found (degenerate homography, e.g. the corners' image is collinear).
    #[error("no pose start: {0}")]
    NoStart(&'static str),
    /// Refinement left every candidate with corners the lens model cannot project.
    #[error("the refined pose puts corners outside the lens model's field of view")]
    OutOfView,
}

/// Fits `camera_from_board` to corners at `board_points` (board frame, z = 0) seen at `pixels`.
pub fn estimate_board_pose(
    camera: &dyn Projection,
    board_points: &[Point3<f64>],
    pixels: &[Vector2<f64>],
    noise: PixelNoise,
) -> Result<BoardPose, PnpError> {
    validate(board_points, pixels, noise)?;
    let normalised = normalised_points(camera, pixels)?;
    if collinear(normalised.iter().copied()) {
        return Err(PnpError::CollinearImage);
    }
    let h = homography_dlt(board_points, &normalised)?;
    let candidates = ippe_candidates(&h, board_points, &normalised)?;

    let mut refined: Vec<(Isometry3<f64>, f64, usize)> = Vec::with_capacity(2);
    for start in candidates {
        if let Some(r) = refine(camera, board_points, pixels, start) {
            refined.push(r);
        }
    }
    refined.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mut it = refined.into_iter();
    let (pose, cost, iterations) = it.next().ok_or(PnpError::OutOfView)?;
    let alternative = it
        .next()
        // The same minimum reached from both starts is no alternative.
        .filter(|(other, _, _)| {
            other.rotation.angle_to(&pose.rotation) > 1e-6
                || (other.translation.vector - pose.translation.vector).norm() > 1e-9
        })
        .map(|(camera_from_board, cost_px2, _)| AlternativePose {
            camera_from_board,
            cost_px2,
        });

    let (jtj, residuals_px) =
        normal_matrix(camera, board_points, pixels, &pose).ok_or(PnpError::OutOfView)?;
    let n = pixels.len() as f64;
    let dof = 2.0 * n - 6.0;
    let sigma_px_estimated = (cost / dof).sqrt();
    let sigma_px = match noise {
        PixelNoise::SigmaPx(s) => s,
        PixelNoise::FromResiduals => sigma_px_estimated,
    };
    let inv = jtj
        .try_inverse()
        .ok_or(PnpError::NoStart("singular normal matrix at the optimum"))?;
    let covariance = inv * (sigma_px * sigma_px);
    let (plane_in_camera, plane_covariance) = plane_with_covariance(&pose, &covariance);
    Ok(BoardPose {
        camera_from_board: pose,
        covariance,
        sigma_px,
        sigma_px_estimated,
        reprojection_rms_px: (cost / n).sqrt(),
        plane_in_camera,
        plane_covariance,
        residuals_px,
        iterations,
        alternative,
        cost_px2: cost,
    })
}

/// The board plane of a pose and its 4×4 covariance from the pose covariance.
///
/// With `T' = exp(δ)·T`: n' = exp(ω) n ≈ n − [n]× ω and d' = n'·t' ≈ d + n·τ (a rotation keeps dot
/// products), so ∂(n, d)/∂(ω, τ) = [[−[n]×, 0], [0, nᵀ]].
pub fn plane_with_covariance(
    camera_from_board: &Isometry3<f64>,
    covariance: &Matrix6<f64>,
) -> (PlaneInCamera, Matrix4<f64>) {
    let normal = camera_from_board.rotation * Vector3::z();
    let d_m = normal.dot(&camera_from_board.translation.vector);
    let mut j = SMatrix::<f64, 4, 6>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&normal)));
    j.fixed_view_mut::<1, 3>(3, 3)
        .copy_from(&normal.transpose());
    (
        PlaneInCamera { normal, d_m },
        j * covariance * j.transpose(),
    )
}

fn validate(
    board_points: &[Point3<f64>],
    pixels: &[Vector2<f64>],
    noise: PixelNoise,
) -> Result<(), PnpError> {
    if board_points.len() != pixels.len() {
        return Err(PnpError::LengthMismatch {
            board_points: board_points.len(),
            pixels: pixels.len(),
        });
    }
    if board_points.len() < MIN_CORNERS {
        return Err(PnpError::TooFewCorners {
            found: board_points.len(),
        });
    }
    if let PixelNoise::SigmaPx(s) = noise
        && !(s.is_finite() && s > 0.0)
    {
        return Err(PnpError::InvalidNoise(s));
    }
    for (index, (p, u)) in board_points.iter().zip(pixels).enumerate() {
        if !(p.coords.iter().all(|v| v.is_finite()) && u.iter().all(|v| v.is_finite())) {
            return Err(PnpError::NonFinite { index });
        }
        if p.z.abs() > MAX_BOARD_POINT_Z_M {
            return Err(PnpError::NotPlanar { index, z_m: p.z });
        }
    }
    if collinear(board_points.iter().map(|p| p.xy().coords)) {
        return Err(PnpError::Collinear);
    }
    Ok(())
}

/// Whether 2-D points are (nearly) on one line: the smaller eigenvalue of their scatter against
/// the larger.
fn collinear(points: impl Iterator<Item = Vector2<f64>> + Clone) -> bool {
    let n = points.clone().count() as f64;
    let mean = points.clone().fold(Vector2::zeros(), |a, p| a + p) / n;
    let mut scatter = nalgebra::Matrix2::zeros();
    for p in points {
        let d = p - mean;
        scatter += d * d.transpose();
    }
    let eig = scatter.symmetric_eigenvalues();
    let (lo, hi) = (eig.min(), eig.max());
    hi.is_nan() || hi <= 0.0 || lo <= MIN_PLANAR_SPREAD_RATIO * MIN_PLANAR_SPREAD_RATIO * hi
}

fn normalised_points(
    camera: &dyn Projection,
    pixels: &[Vector2<f64>],
) -> Result<Vec<Vector2<f64>>, PnpError> {
    pixels
        .iter()
        .enumerate()
        .map(|(index, px)| {
            let ray = camera
                .unproject(px)
                .map_err(|source| PnpError::Unproject { index, source })?;
            if ray.z < MIN_RAY_Z * ray.norm() {
                return Err(PnpError::RayBehindCamera { index });
            }
            Ok(Vector2::new(ray.x / ray.z, ray.y / ray.z))
        })
        .collect()
}

/// Hartley conditioning: translate to the centroid and scale to mean distance √2.
fn conditioning(points: impl Iterator<Item = Vector2<f64>> + Clone) -> Matrix3<f64> {
    let n = points.clone().count() as f64;
    let mean = points.clone().fold(Vector2::zeros(), |a, p| a + p) / n;
    let mean_dist = points.map(|p| (p - mean).norm()).sum::<f64>() / n;
    let s = if mean_dist > 0.0 {
        std::f64::consts::SQRT_2 / mean_dist
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * mean.x, 0.0, s, -s * mean.y, 0.0, 0.0, 1.0)
}

fn apply(h: &Matrix3<f64>, p: &Vector2<f64>) -> Vector2<f64> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    Vector2::new(q.x / q.z, q.y / q.z)
}

/// Homography (board x, y) → normalised image point, by the conditioned DLT: the null vector of
/// Σ aᵢaᵢᵀ (9×9, accumulated without building the 2N×9 matrix).
fn homography_dlt(
    board_points: &[Point3<f64>],
    image: &[Vector2<f64>],
) -> Result<Matrix3<f64>, PnpError> {
    let tb = conditioning(board_points.iter().map(|p| p.xy().coords));
    let ti = conditioning(image.iter().copied());
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (p, u) in board_points.iter().zip(image) {
        let x = apply(&tb, &p.xy().coords);
        let y = apply(&ti, u);
        let r1 = SVector::<f64, 9>::from_column_slice(&[
            x.x,
            x.y,
            1.0,
            0.0,
            0.0,
            0.0,
            -y.x * x.x,
            -y.x * x.y,
            -y.x,
        ]);
        let r2 = SVector::<f64, 9>::from_column_slice(&[
            0.0,
            0.0,
            0.0,
            x.x,
            x.y,
            1.0,
            -y.y * x.x,
            -y.y * x.y,
            -y.y,
        ]);
        ata += r1 * r1.transpose() + r2 * r2.transpose();
    }
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .ok_or(PnpError::NoStart("empty eigen decomposition"))?;
    let v = eig.eigenvectors.column(imin);
    let hn = Matrix3::from_row_slice(v.as_slice());
    let ti_inv = ti
        .try_inverse()
        .ok_or(PnpError::NoStart("singular image conditioning"))?;
    let h = ti_inv * hn * tb;
    if !h.iter().all(|v| v.is_finite()) || h.m33.abs() < f64::MIN_POSITIVE {
        return Err(PnpError::NoStart("degenerate homography"));
    }
    Ok(h / h.m33)
}

/// The two IPPE poses from the homography, evaluated at the board centroid.
fn ippe_candidates(
    h: &Matrix3<f64>,
    board_points: &[Point3<f64>],
    image: &[Vector2<f64>],
) -> Result<Vec<Isometry3<f64>>, PnpError> {
    let n = board_points.len() as f64;
    let centroid = board_points
        .iter()
        .fold(Vector2::zeros(), |a, p| a + p.xy().coords)
        / n;
    // Homography of the centred board: H · translate(centroid), normalised so H22 = 1.
    let shift = Matrix3::new(1.0, 0.0, centroid.x, 0.0, 1.0, centroid.y, 0.0, 0.0, 1.0);
    let hc = h * shift;
    if hc.m33.abs() < f64::MIN_POSITIVE {
        return Err(PnpError::NoStart("board centroid maps to infinity"));
    }
    let hc = hc / hc.m33;
    let (p, q) = (hc.m13, hc.m23);
    // Jacobian of the homography at the centred origin.
    let j = nalgebra::Matrix2::new(
        hc.m11 - hc.m31 * p,
        hc.m12 - hc.m32 * p,
        hc.m21 - hc.m31 * q,
        hc.m22 - hc.m32 * q,
    );
    // Rv takes the optical axis to the ray of the centroid; then J = (1/tz) B S with S the top of
    // the rotation expressed in that frame (Collins & Bartoli, eq. 11–15).
    let ray = Vector3::new(p, q, 1.0).normalize();
    let rv = Rotation3::rotation_between(&Vector3::z(), &ray).unwrap_or_else(Rotation3::identity);
    let rvm = rv.matrix();
    let b = nalgebra::Matrix2::new(
        rvm.m11 - p * rvm.m31,
        rvm.m12 - p * rvm.m32,
        rvm.m21 - q * rvm.m31,
        rvm.m22 - q * rvm.m32,
    );
    let a = b
        .try_inverse()
        .ok_or(PnpError::NoStart("IPPE: singular B"))?
        * j;
    // The largest singular value of A is 1/tz.
    let ata = a.transpose() * a;
    let tr = ata.m11 + ata.m22;
    let disc = ((ata.m11 - ata.m22).powi(2) + 4.0 * ata.m12 * ata.m12).sqrt();
    let gamma = (0.5 * (tr + disc)).sqrt();
    if !(gamma.is_finite() && gamma > f64::EPSILON) {
        return Err(PnpError::NoStart("IPPE: degenerate homography Jacobian"));
    }
    let rt = a / gamma;
    let b0 = (1.0 - rt.m11 * rt.m11 - rt.m21 * rt.m21).max(0.0).sqrt();
    let mut b1 = (1.0 - rt.m12 * rt.m12 - rt.m22 * rt.m22).max(0.0).sqrt();
    // Orthogonal columns: b0·b1 = −(r00 r01 + r10 r11).
    if -(rt.m11 * rt.m12 + rt.m21 * rt.m22) < 0.0 {
        b1 = -b1;
    }
    let mut out = Vec::with_capacity(2);
    for sign in [1.0, -1.0] {
        let c1 = Vector3::new(rt.m11, rt.m21, sign * b0);
        let c2 = Vector3::new(rt.m12, rt.m22, sign * b1);
        let c3 = c1.cross(&c2);
        let r_local = Matrix3::from_columns(&[c1, c2, c3]);
        // Re-orthonormalise (b0, b1 were clamped) through the nearest rotation.
        let r = rvm * r_local;
        let rot = UnitQuaternion::from_matrix(&r);
        let t = translation_given_rotation(&rot, board_points, image)?;
        out.push(Isometry3::from_parts(Translation3::from(t), rot));
    }
    Ok(out)
}

/// Least-squares translation for a known rotation: (R p + t) parallel to (x, y, 1) gives two
/// linear equations per corner, [1 0 −x; 0 1 −y] (R p + t) = 0.
fn translation_given_rotation(
    rot: &UnitQuaternion<f64>,
    board_points: &[Point3<f64>],
    image: &[Vector2<f64>],
) -> Result<Vector3<f64>, PnpError> {
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for (p, u) in board_points.iter().zip(image) {
        let a = Matrix2x3::new(1.0, 0.0, -u.x, 0.0, 1.0, -u.y);
        let rp = rot * p.coords;
        ata += a.transpose() * a;
        atb -= a.transpose() * (a * rp);
    }
    ata.try_inverse()
        .map(|inv| inv * atb)
        .ok_or(PnpError::NoStart("translation undetermined"))
}

/// Σ‖r‖² of a pose, `None` when a corner does not project.
fn cost(
    camera: &dyn Projection,
    board_points: &[Point3<f64>],
    pixels: &[Vector2<f64>],
    pose: &Isometry3<f64>,
) -> Option<f64> {
    let mut c = 0.0;
    for (p, u) in board_points.iter().zip(pixels) {
        let r = camera.project(&(pose * p).coords)? - u;
        c += r.norm_squared();
    }
    Some(c)
}

/// JᵀJ of the pixel residuals with respect to the left perturbation, and the residuals.
fn normal_matrix(
    camera: &dyn Projection,
    board_points: &[Point3<f64>],
    pixels: &[Vector2<f64>],
    pose: &Isometry3<f64>,
) -> Option<(Matrix6<f64>, Vec<Vector2<f64>>)> {
    let mut jtj = Matrix6::zeros();
    let mut residuals = Vec::with_capacity(pixels.len());
    for (p, u) in board_points.iter().zip(pixels) {
        let pc = (pose * p).coords;
        let (px, jp) = camera.project_with_jacobian(&pc)?;
        let j = residual_jacobian(&jp, &pc);
        jtj += j.transpose() * j;
        residuals.push(px - u);
    }
    Some((jtj, residuals))
}

/// ∂(pixel)/∂δ for p' = exp(δ)·p: the projection Jacobian times [−[p]×, I].
#[inline]
fn residual_jacobian(jp: &Matrix2x3<f64>, pc: &Vector3<f64>) -> SMatrix<f64, 2, 6> {
    let mut j = SMatrix::<f64, 2, 6>::zeros();
    j.fixed_view_mut::<2, 3>(0, 0)
        .copy_from(&(jp * (-skew(pc))));
    j.fixed_view_mut::<2, 3>(0, 3).copy_from(jp);
    j
}

/// Levenberg–Marquardt from `start`; returns the pose, its cost and the iteration count, or
/// `None` when the start itself has corners the lens cannot project.
fn refine(
    camera: &dyn Projection,
    board_points: &[Point3<f64>],
    pixels: &[Vector2<f64>],
    start: Isometry3<f64>,
) -> Option<(Isometry3<f64>, f64, usize)> {
    let mut pose = start;
    let mut current = cost(camera, board_points, pixels, &pose)?;
    let mut lambda = 1e-3;
    let mut iterations = 0;
    for it in 0..LM_MAX_ITERATIONS {
        iterations = it + 1;
        let mut jtj = Matrix6::zeros();
        let mut jtr = Vector6::zeros();
        for (p, u) in board_points.iter().zip(pixels) {
            let pc = (pose * p).coords;
            let (px, jp) = camera.project_with_jacobian(&pc)?;
            let j = residual_jacobian(&jp, &pc);
            jtj += j.transpose() * j;
            jtr += j.transpose() * (px - u);
        }
        let mut accepted = false;
        let mut small_step = false;
        for _ in 0..20 {
            // Marquardt's scaling: damp each parameter by its own curvature.
            let damping = jtj.diagonal().map(|d| lambda * d.max(1e-12));
            let damped = jtj + Matrix6::from_diagonal(&damping);
            let Some(step) = damped.cholesky().map(|c| -c.solve(&jtr)) else {
                lambda *= 10.0;
                continue;
            };
            let candidate = perturb_left(&pose, &step);
            match cost(camera, board_points, pixels, &candidate) {
                Some(c) if c <= current => {
                    small_step =
                        step.norm() < LM_STEP_TOLERANCE * (1.0 + pose.translation.vector.norm());
                    let decrease = current - c;
                    pose = candidate;
                    let converged = decrease <= LM_COST_TOLERANCE * current;
                    current = c;
                    lambda = (lambda * 0.1).max(1e-12);
                    accepted = true;
                    small_step |= converged;
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !accepted || small_step {
            break;
        }
    }
    Some((pose, current, iterations))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::lens::CameraModel;
    use crate::camera::lens::tests::{Rng, acfr_fisheye, all_models, opencv_left};
    use crate::camera::shared_data_dir;
    use crate::geometry::left_delta;

    /// The A3 board of DESIGN.md: 8 × 5 inner corners, 40 mm squares.
    fn a3_board() -> Vec<Point3<f64>> {
        (0..5)
            .flat_map(|r| (0..8).map(move |c| Point3::new(c as f64 * 0.04, r as f64 * 0.04, 0.0)))
            .collect()
    }

    /// A random pose of the board at 0.5–5 m with all corners inside the image: the board faces
    /// the camera, tilted up to 55° and turned in-plane at random.
    fn random_visible_pose(
        camera: &CameraModel,
        board: &[Point3<f64>],
        rng: &mut Rng,
    ) -> Isometry3<f64> {
        let [w, h] = camera.image_size();
        let centroid =
            board.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / board.len() as f64;
        for _ in 0..1000 {
            let distance = rng.uniform(0.5, 5.0);
            // Aim at a random pixel of the central 80 % of the image.
            let aim = Vector2::new(
                rng.uniform(0.1, 0.9) * f64::from(w),
                rng.uniform(0.1, 0.9) * f64::from(h),
            );
            let ray = camera.unproject(&aim).unwrap();
            let centre = ray * distance;
            // Facing: board z along the ray (away from the camera), then tilt and spin.
            let facing = UnitQuaternion::rotation_between(&Vector3::z(), &ray)
                .unwrap_or_else(UnitQuaternion::identity);
            let spin = UnitQuaternion::from_axis_angle(
                &Vector3::z_axis(),
                rng.uniform(0.0, std::f64::consts::TAU),
            );
            let axis_angle = rng.uniform(0.0, std::f64::consts::TAU);
            let tilt_axis = nalgebra::Unit::new_normalize(Vector3::new(
                axis_angle.cos(),
                axis_angle.sin(),
                0.0,
            ));
            let tilt =
                UnitQuaternion::from_axis_angle(&tilt_axis, rng.uniform(0.0, 55f64.to_radians()));
            let rot = facing * tilt * spin;
            let t = centre - rot * centroid;
            let pose = Isometry3::from_parts(Translation3::from(t), rot);
            let inside = board.iter().all(|p| {
                camera.project(&(pose * p).coords).is_some_and(|u| {
                    u.x >= 0.0 && u.y >= 0.0 && u.x <= f64::from(w - 1) && u.y <= f64::from(h - 1)
                })
            });
            if inside {
                return pose;
            }
        }
        panic!("no visible pose found");
    }

    fn project_all(
        camera: &CameraModel,
        board: &[Point3<f64>],
        pose: &Isometry3<f64>,
    ) -> Vec<Vector2<f64>> {
        board
            .iter()
            .map(|p| camera.project(&(pose * p).coords).unwrap())
            .collect()
    }

    #[test]
    fn residual_jacobian_matches_finite_differences() {
        let board = a3_board();
        for camera in all_models() {
            let mut rng = Rng::new(11);
            for _ in 0..20 {
                let pose = random_visible_pose(&camera, &board, &mut rng);
                for p in board.iter().step_by(7) {
                    let pc = (pose * p).coords;
                    let (_, jp) = camera.project_with_jacobian(&pc).unwrap();
                    let j = residual_jacobian(&jp, &pc);
                    for k in 0..6 {
                        let h = 1e-7;
                        let mut d = Vector6::zeros();
                        d[k] = h;
                        let a = camera
                            .project(&(perturb_left(&pose, &d) * p).coords)
                            .unwrap();
                        d[k] = -h;
                        let b = camera
                            .project(&(perturb_left(&pose, &d) * p).coords)
                            .unwrap();
                        let fd = (a - b) / (2.0 * h);
                        let col = j.column(k);
                        assert!(
                            (fd - col).norm() <= 1e-5 * (1.0 + col.norm()),
                            "column {k}: {fd} vs {col}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn noise_free_corners_give_the_exact_pose() {
        let board = a3_board();
        for camera in all_models() {
            let mut rng = Rng::new(3);
            for seed in 0..100 {
                let truth = random_visible_pose(&camera, &board, &mut rng);
                let pixels = project_all(&camera, &board, &truth);
                let est = estimate_board_pose(&camera, &board, &pixels, PixelNoise::SigmaPx(0.5))
                    .unwrap();
                let e = left_delta(&truth, &est.camera_from_board);
                let name = camera.distortion().ros_name();
                assert!(
                    e.fixed_rows::<3>(0).norm() < 1e-9,
                    "{name} seed {seed}: rotation error {e}"
                );
                assert!(
                    e.fixed_rows::<3>(3).norm() < 1e-9,
                    "{name} seed {seed}: translation error {e}"
                );
                assert!(
                    est.reprojection_rms_px < 1e-8,
                    "{name}: rms {}",
                    est.reprojection_rms_px
                );
            }
        }
    }

    #[test]
    fn four_corners_suffice() {
        let board = a3_board();
        let outer: Vec<Point3<f64>> = [0, 7, 32, 39].iter().map(|&i| board[i]).collect();
        for camera in all_models() {
            let mut rng = Rng::new(21);
            for _ in 0..20 {
                let truth = random_visible_pose(&camera, &board, &mut rng);
                let pixels = project_all(&camera, &outer, &truth);
                let est = estimate_board_pose(&camera, &outer, &pixels, PixelNoise::SigmaPx(0.5))
                    .unwrap();
                let e = left_delta(&truth, &est.camera_from_board);
                assert!(e.norm() < 1e-8, "{}: {e}", camera.distortion().ros_name());
            }
        }
    }

    /// Over many noisy seeds the pose errors are distributed as the covariance says: the mean
    /// NEES eᵀΣ⁻¹e is 6 (χ² with 6 dof, standard error √(12/n) over n seeds; the tolerance is 4
    /// standard errors, ≈ ±1 here, while a covariance off by a factor 1.5 moves the mean to 4 or 9).
    /// The plane's covariance is checked the same way (3 dof).
    ///
    /// A linear covariance describes a pose only where the pose is well determined, so the NEES
    /// population is the poses whose rotation σ at the truth (from the Fisher information, not
    /// from the noisy estimate) is under [`WELL_DETERMINED_ROTATION_SD_DEG`] and that the
    /// estimator does not flag ambiguous (for the VGA camera, with an A3 board 30–60 px wide beyond
    /// 3 m, under half of the seeds); the test requires at least 100 of them. The
    /// ambiguous ones are checked to have the truth at one of their two minima.
    #[test]
    fn pose_errors_match_the_covariance() {
        const SEEDS: usize = 400;
        const SIGMA_PX: f64 = 0.5;
        const WELL_DETERMINED_ROTATION_SD_DEG: f64 = 1.0;
        let board = a3_board();
        for camera in all_models() {
            let name = camera.distortion().ros_name();
            let mut rng = Rng::new(42);
            let (mut nees, mut nees_plane, mut sigma_est) = (0.0, 0.0, 0.0);
            let (mut kept, mut ambiguous) = (0usize, 0usize);
            for _ in 0..SEEDS {
                let truth = random_visible_pose(&camera, &board, &mut rng);
                let pixels: Vec<_> = project_all(&camera, &board, &truth)
                    .into_iter()
                    .map(|u| u + Vector2::new(rng.normal(), rng.normal()) * SIGMA_PX)
                    .collect();
                let est =
                    estimate_board_pose(&camera, &board, &pixels, PixelNoise::SigmaPx(SIGMA_PX))
                        .unwrap();
                sigma_est += est.sigma_px_estimated;
                let pl = est.plane_in_camera;
                assert!((pl.normal.norm() - 1.0).abs() < 1e-12);
                assert!(pl.d_m > 0.0, "{name}: the board faces the camera");
                let (jtj_true, _) = normal_matrix(&camera, &board, &pixels, &truth).unwrap();
                let cov_true = jtj_true.try_inverse().unwrap() * (SIGMA_PX * SIGMA_PX);
                let rot_sd_deg = cov_true
                    .fixed_view::<3, 3>(0, 0)
                    .symmetric_eigenvalues()
                    .max()
                    .sqrt()
                    .to_degrees();
                if est.is_ambiguous() {
                    ambiguous += 1;
                    let alt = est.alternative.as_ref().unwrap();
                    let nearest = truth
                        .rotation
                        .angle_to(&est.camera_from_board.rotation)
                        .min(truth.rotation.angle_to(&alt.camera_from_board.rotation));
                    assert!(
                        nearest.to_degrees() < 6.0 * rot_sd_deg,
                        "{name}: ambiguous pose: truth at {:.2}° from both minima (σ {rot_sd_deg:.2}°)",
                        nearest.to_degrees()
                    );
                    continue;
                }
                if rot_sd_deg > WELL_DETERMINED_ROTATION_SD_DEG {
                    continue;
                }
                kept += 1;
                let e = left_delta(&truth, &est.camera_from_board);
                nees += (e.transpose() * est.covariance.try_inverse().unwrap() * e)[0];
                let n_true = truth.rotation * Vector3::z();
                let d_true = n_true.dot(&truth.translation.vector);
                let ep = nalgebra::Vector4::new(
                    pl.normal.x - n_true.x,
                    pl.normal.y - n_true.y,
                    pl.normal.z - n_true.z,
                    pl.d_m - d_true,
                );
                let pinv = est
                    .plane_covariance
                    .pseudo_inverse(1e-12 * est.plane_covariance.norm())
                    .unwrap();
                nees_plane += (ep.transpose() * pinv * ep)[0];
            }
            let k = kept as f64;
            let (nees, nees_plane, sigma_est) =
                (nees / k, nees_plane / k, sigma_est / SEEDS as f64);
            eprintln!(
                "{name}: {kept}/{SEEDS} well determined, {ambiguous} ambiguous; mean NEES {nees:.2} (6), plane {nees_plane:.2} (3), sigma estimate {sigma_est:.4} ({SIGMA_PX})"
            );
            // At least 100 poses, so the standard error of the mean NEES is at most 0.35.
            assert!(
                kept >= 100,
                "{name}: only {kept} of {SEEDS} poses well determined"
            );
            assert!(
                (nees - 6.0).abs() < 4.0 * (12.0 / k).sqrt(),
                "{name}: mean NEES {nees:.2} over {kept}"
            );
            assert!(
                (nees_plane - 3.0).abs() < 4.0 * (6.0 / k).sqrt(),
                "{name}: plane mean NEES {nees_plane:.2} over {kept}"
            );
            // E[σ̂²] = σ²; σ̂ over 400 seeds of 74 dof each is within 1 % of σ.
            assert!(
                (sigma_est / SIGMA_PX - 1.0).abs() < 0.01,
                "{name}: sigma estimate {sigma_est:.4}"
            );
        }
    }

    #[test]
    fn estimated_noise_scales_the_covariance() {
        let board = a3_board();
        let camera = opencv_left();
        let mut rng = Rng::new(5);
        let truth = random_visible_pose(&camera, &board, &mut rng);
        let pixels: Vec<_> = project_all(&camera, &board, &truth)
            .into_iter()
            .map(|u| u + Vector2::new(rng.normal(), rng.normal()) * 0.3)
            .collect();
        let known =
            estimate_board_pose(&camera, &board, &pixels, PixelNoise::SigmaPx(0.3)).unwrap();
        let est = estimate_board_pose(&camera, &board, &pixels, PixelNoise::FromResiduals).unwrap();
        assert_eq!(known.camera_from_board, est.camera_from_board);
        assert_eq!(known.sigma_px_estimated, est.sigma_px_estimated);
        assert_eq!(est.sigma_px, est.sigma_px_estimated);
        let ratio = (est.sigma_px / 0.3).powi(2);
        assert!(
            (est.covariance - known.covariance * ratio).norm() < 1e-12 * known.covariance.norm()
        );
        // RMS and σ̂ are the same sum of squares over different counts: N vs (2N − 6)/2 per axis.
        let n = pixels.len() as f64;
        let ssr: f64 = est.residuals_px.iter().map(|r| r.norm_squared()).sum();
        assert!((est.reprojection_rms_px - (ssr / n).sqrt()).abs() < 1e-12);
        assert!((est.sigma_px_estimated - (ssr / (2.0 * n - 6.0)).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let camera = opencv_left();
        let board = a3_board();
        let mut rng = Rng::new(9);
        let truth = random_visible_pose(&camera, &board, &mut rng);
        let pixels = project_all(&camera, &board, &truth);
        let sigma = PixelNoise::SigmaPx(0.5);
        assert_eq!(
            estimate_board_pose(&camera, &board[..3], &pixels[..3], sigma),
            Err(PnpError::TooFewCorners { found: 3 })
        );
        assert_eq!(
            estimate_board_pose(&camera, &board, &pixels[..10], sigma),
            Err(PnpError::LengthMismatch {
                board_points: 40,
                pixels: 10
            })
        );
        // One row of the board: collinear.
        assert_eq!(
            estimate_board_pose(&camera, &board[..8], &pixels[..8], sigma),
            Err(PnpError::Collinear)
        );
        let same = vec![board[0]; 6];
        assert_eq!(
            estimate_board_pose(&camera, &same, &pixels[..6], sigma),
            Err(PnpError::Collinear)
        );
        let mut nan = pixels.clone();
        nan[4].x = f64::NAN;
        assert_eq!(
            estimate_board_pose(&camera, &board, &nan, sigma),
            Err(PnpError::NonFinite { index: 4 })
        );
        let mut lifted = board.clone();
        lifted[2].z = 0.01;
        assert!(matches!(
            estimate_board_pose(&camera, &lifted, &pixels, sigma),
            Err(PnpError::NotPlanar { index: 2, .. })
        ));
        for s in [0.0, -1.0, f64::NAN] {
            assert!(matches!(
                estimate_board_pose(&camera, &board, &pixels, PixelNoise::SigmaPx(s)),
                Err(PnpError::InvalidNoise(_))
            ));
        }
        // All rays in one plane through the camera centre (the board seen edge-on): no homography.
        // (A straight line of pixels is not that: the lens bends it.)
        let line: Vec<_> = (0..40)
            .map(|i| {
                camera
                    .project(&Vector3::new(-0.3 + 0.015 * i as f64, 0.1, 1.0))
                    .unwrap()
            })
            .collect();
        assert_eq!(
            estimate_board_pose(&camera, &board, &line, sigma),
            Err(PnpError::CollinearImage)
        );
        // A pixel the lens cannot unproject.
        let mut far = pixels.clone();
        far[0] = Vector2::new(1e9, 1e9);
        assert!(matches!(
            estimate_board_pose(&camera, &board, &far, sigma),
            Err(PnpError::Unproject { index: 0, .. })
        ));
    }

    #[derive(serde::Deserialize)]
    struct PnpFixture {
        views: Vec<PnpView>,
    }

    #[derive(serde::Deserialize)]
    struct PnpView {
        image: String,
        square_m: f64,
        pattern_size: [usize; 2],
        rvec: [f64; 3],
        tvec: [f64; 3],
    }

    fn pose_from_rvec(r: &[f64], t: &[f64]) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_scaled_axis(Vector3::new(r[0], r[1], r[2])),
        )
    }

    fn reference_corners() -> serde_json::Value {
        let path = shared_data_dir().join("checkerboards/opencv_reference_corners.json");
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    fn view_inputs(
        corners: &serde_json::Value,
        view: &PnpView,
    ) -> (Vec<Point3<f64>>, Vec<Vector2<f64>>) {
        let det =
            &corners["images"][&view.image]["detectors"]["findChessboardCorners+cornerSubPix"];
        let pixels: Vec<Vector2<f64>> = det["corners"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| Vector2::new(c[0].as_f64().unwrap(), c[1].as_f64().unwrap()))
            .collect();
        let [cols, rows] = view.pattern_size;
        let board = (0..rows)
            .flat_map(|r| {
                (0..cols).map(move |c| {
                    Point3::new(c as f64 * view.square_m, r as f64 * view.square_m, 0.0)
                })
            })
            .collect();
        (board, pixels)
    }

    /// On OpenCV's sample images, with OpenCV's corners and intrinsics: the pose is OpenCV's own
    /// PnP optimum (solvePnP + solvePnPRefineLM minimise the same pixel cost), and close to the
    /// per-view poses of the calibration itself (estimated jointly with the intrinsics, from
    /// corners refined with different settings, so only close).
    #[test]
    fn opencv_sample_views_match_opencv() {
        let path = shared_data_dir().join("checkerboards/opencv/left_intrinsics.yml");
        let camera = crate::camera::load_intrinsics(&path).unwrap().model;
        let extrinsics =
            crate::camera::intrinsics::load_opencv_matrix(&path, "extrinsic_parameters").unwrap();
        let list =
            std::fs::read_to_string(shared_data_dir().join("checkerboards/opencv/calibration.yml"))
                .unwrap();
        let order: Vec<String> = list
            .lines()
            .filter_map(|l| l.trim().strip_prefix("- "))
            .map(|s| format!("opencv/{}", s.trim()))
            .collect();
        assert_eq!(order.len(), 13);
        let fixture: PnpFixture =
            serde_json::from_str(include_str!("testdata/opencv_pnp_reference.json")).unwrap();
        let corners = reference_corners();
        let mut checked = 0;
        let mut worst_vs_solvepnp: f64 = 0.0;
        let (mut worst_rot_vs_calib, mut worst_t_vs_calib): (f64, f64) = (0.0, 0.0);
        for view in fixture
            .views
            .iter()
            .filter(|v| v.image.starts_with("opencv/"))
        {
            let (board, pixels) = view_inputs(&corners, view);
            let est =
                estimate_board_pose(&camera, &board, &pixels, PixelNoise::FromResiduals).unwrap();
            // The same optimum: our cost is not above OpenCV's, and the poses differ by a tiny
            // fraction of the pose's standard deviation (OpenCV's LM stops on its own criteria, at
            // about 1e-8 rad here, where the cost is flat to 1e-12 relative).
            let cv = pose_from_rvec(&view.rvec, &view.tvec);
            let cv_cost = cost(&camera, &board, &pixels, &cv).unwrap();
            assert!(
                est.cost_px2 <= cv_cost * (1.0 + 1e-12),
                "{}: cost {} vs OpenCV {cv_cost}",
                view.image,
                est.cost_px2
            );
            let e = left_delta(&cv, &est.camera_from_board);
            let m = (e.transpose() * est.covariance.try_inverse().unwrap() * e)[0].sqrt();
            assert!(m < 1e-3, "{}: {m:.2e} σ from solvePnP: {e}", view.image);
            worst_vs_solvepnp = worst_vs_solvepnp.max(m);
            let row = order.iter().position(|n| *n == view.image).unwrap();
            let calib: Vec<f64> = (0..6).map(|c| extrinsics.get(row, c).unwrap()).collect();
            let cal = pose_from_rvec(&calib[..3], &calib[3..]);
            let e = left_delta(&cal, &est.camera_from_board);
            worst_rot_vs_calib =
                worst_rot_vs_calib.max(cal.rotation.angle_to(&est.camera_from_board.rotation));
            worst_t_vs_calib = worst_t_vs_calib
                .max((cal.translation.vector - est.camera_from_board.translation.vector).norm());
            // Within 3σ of the pose's own covariance per axis
            for k in 0..6 {
                let sd = est.covariance[(k, k)].sqrt();
                assert!(
                    e[k].abs() < 3.0 * sd.max(1e-5),
                    "{}: axis {k}: {:.2e} vs σ {sd:.2e}",
                    view.image,
                    e[k]
                );
            }
            checked += 1;
        }
        assert_eq!(checked, 13);
        eprintln!(
            "vs solvePnP: worst {worst_vs_solvepnp:.2e} σ; vs calibration extrinsics: worst rotation {:.4}°, translation {:.3} mm",
            worst_rot_vs_calib.to_degrees(),
            worst_t_vs_calib * 1e3
        );
    }

    /// The ACFR fisheye views: cv::fisheye::solvePnP minimises the error of the undistorted points,
    /// not of the pixels, so its optimum is near ours but not equal: within 3σ of our covariance.
    #[test]
    fn acfr_fisheye_views_match_opencv_fisheye_solvepnp() {
        let camera = acfr_fisheye();
        let fixture: PnpFixture =
            serde_json::from_str(include_str!("testdata/opencv_pnp_reference.json")).unwrap();
        let corners = reference_corners();
        let mut checked = 0;
        for view in fixture
            .views
            .iter()
            .filter(|v| v.image.starts_with("acfr_fisheye/"))
        {
            let (board, pixels) = view_inputs(&corners, view);
            let est =
                estimate_board_pose(&camera, &board, &pixels, PixelNoise::FromResiduals).unwrap();
            let cv = pose_from_rvec(&view.rvec, &view.tvec);
            let e = left_delta(&cv, &est.camera_from_board);
            let m = (e.transpose() * est.covariance.try_inverse().unwrap() * e)[0];
            eprintln!(
                "{}: vs fisheye::solvePnP Mahalanobis² {m:.3}, rotation {:.4}°, translation {:.2} mm, rms {:.3} px",
                view.image,
                cv.rotation
                    .angle_to(&est.camera_from_board.rotation)
                    .to_degrees(),
                (cv.translation.vector - est.camera_from_board.translation.vector).norm() * 1e3,
                est.reprojection_rms_px
            );
            assert!(m < 9.0, "{}: Mahalanobis² {m:.2}, error {e}", view.image);
            assert!(
                est.reprojection_rms_px < 1.0,
                "{}: rms {}",
                view.image,
                est.reprojection_rms_px
            );
            checked += 1;
        }
        assert_eq!(checked, 2);
    }
}
