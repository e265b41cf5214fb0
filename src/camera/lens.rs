//! Lens models: pinhole with radial–tangential distortion (ROS `plumb_bob`, `rational_polynomial`)
//! and the equidistant fisheye model (ROS `equidistant`, OpenCV `cv::fisheye`).
//!
//! The formulas are OpenCV's, coefficient for coefficient, so that intrinsics calibrated with OpenCV
//! or ROS project identically here:
//!
//! **Radial–tangential** (`cv::projectPoints`), with x = X/Z, y = Y/Z, r² = x² + y²:
//! ```text
//! radial = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)
//! x'' = x·radial + 2 p1 x y + p2 (r² + 2 x²)
//! y'' = y·radial + p1 (r² + 2 y²) + 2 p2 x y
//! u = fx x'' + skew y'' + cx,   v = fy y'' + cy
//! ```
//! `plumb_bob` is the case k4 = k5 = k6 = 0 (coefficients k1 k2 p1 p2 k3); `rational_polynomial`
//! has eight, in OpenCV's order k1 k2 p1 p2 k3 k4 k5 k6.
//!
//! **Equidistant** (`cv::fisheye::projectPoints`), with θ the angle between the ray and the optical
//! axis and φ its azimuth:
//! ```text
//! θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)
//! x' = θd cos φ,  y' = θd sin φ
//! u = fx x' + skew y' + cx,   v = fy y' + cy        (OpenCV's alpha = skew / fx)
//! ```
//! OpenCV computes θ = atan(r) from r = √(x² + y²), which only holds in front of the camera; here
//! θ = atan2(√(X² + Y²), Z), identical for Z > 0 and also defined for Z ≤ 0 (θ ≥ 90°).
//!
//! # Valid field of view
//!
//! A distortion polynomial fitted to an image is only meaningful where it is monotonic: beyond the
//! first turning point of r ↦ r·radial(r²) (or of θ ↦ θd(θ)) points fold back into the image and
//! every pixel there has two preimages. Each model finds that limit once, at construction
//! ([`CameraModel::max_valid_angle_rad`]), and [`Projection::project`] returns `None` beyond it;
//! [`Projection::unproject`] refuses pixels whose preimage would lie beyond it. For pinhole models
//! the limit is also capped at [`MAX_PINHOLE_HALF_FOV_RAD`] (the normalised plane degenerates at
//! 90°); for the equidistant model it is capped just short of 180°.

use super::{LensError, Projection};
use nalgebra::{Matrix2, Matrix2x3, Vector2, Vector3};

/// Largest half field of view a pinhole model is evaluated at, radians (≈ 88.9°, r = 50): beyond
/// this the normalised coordinates lose all precision and no real pinhole lens reaches it.
pub const MAX_PINHOLE_HALF_FOV_RAD: f64 = 1.550_798_992_821_746; // atan(50)

/// Largest angle from the optical axis the equidistant model is evaluated at, radians: at exactly
/// 180° the azimuth of the ray is undefined.
pub const MAX_EQUIDISTANT_THETA_RAD: f64 = std::f64::consts::PI - 1e-6;

/// Unprojection stops when the reprojected pixel is this close to the requested one, pixels.
pub const UNPROJECT_TOLERANCE_PX: f64 = 1e-9;

/// Iteration limit of the Newton inversion of the distortion. Newton converges quadratically from
/// the distorted point on a monotonic polynomial; reaching this limit means the pixel is outside
/// what the model can invert.
pub const UNPROJECT_MAX_ITERATIONS: usize = 50;

/// Number of steps of the scan for the first turning point of the distortion polynomial.
const MONOTONIC_SCAN_STEPS: usize = 4000;

/// Below this distance from the optical axis (as a fraction of the point's norm) the equidistant
/// model uses its first-order expansion: the azimuth is numerically undefined there.
const EQUIDISTANT_AXIS_EPS: f64 = 1e-12;

/// Lens distortion, with the ROS `distortion_model` names and OpenCV's coefficients.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    /// ROS `plumb_bob`, OpenCV's 5-coefficient model: k1 k2 p1 p2 k3.
    PlumbBob {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
        k3: f64,
    },
    /// ROS `rational_polynomial`, OpenCV's 8-coefficient model: k1 k2 p1 p2 k3 k4 k5 k6.
    RationalPolynomial {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
        k3: f64,
        k4: f64,
        k5: f64,
        k6: f64,
    },
    /// ROS `equidistant` (also called `fisheye`): OpenCV's `cv::fisheye` Kannala–Brandt model,
    /// θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸).
    Equidistant { k1: f64, k2: f64, k3: f64, k4: f64 },
}

impl Distortion {
    /// The ROS `distortion_model` name.
    pub fn ros_name(&self) -> &'static str {
        match self {
            Distortion::PlumbBob { .. } => "plumb_bob",
            Distortion::RationalPolynomial { .. } => "rational_polynomial",
            Distortion::Equidistant { .. } => "equidistant",
        }
    }

    /// The coefficients in OpenCV's (and ROS's `D`) order.
    pub fn coefficients(&self) -> Vec<f64> {
        match *self {
            Distortion::PlumbBob { k1, k2, p1, p2, k3 } => vec![k1, k2, p1, p2, k3],
            Distortion::RationalPolynomial {
                k1,
                k2,
                p1,
                p2,
                k3,
                k4,
                k5,
                k6,
            } => vec![k1, k2, p1, p2, k3, k4, k5, k6],
            Distortion::Equidistant { k1, k2, k3, k4 } => vec![k1, k2, k3, k4],
        }
    }

    fn all_finite(&self) -> bool {
        self.coefficients().iter().all(|c| c.is_finite())
    }
}

/// Why a set of intrinsics was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraModelError {
    /// A parameter is out of its domain (non-finite, non-positive focal length, zero image size).
    #[error("camera model parameter `{field}` = {value}: expected {expected}")]
    InvalidParameter {
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
    /// The distortion polynomial turns back immediately: no usable field of view.
    #[error(
        "the {model} distortion is not monotonic anywhere near the optical axis (valid half field of view {max_angle_deg:.2}°)"
    )]
    NoValidFieldOfView {
        model: &'static str,
        max_angle_deg: f64,
    },
}

/// Radial–tangential coefficients in evaluation form (plumb_bob is k4 = k5 = k6 = 0).
#[derive(Debug, Clone, Copy, PartialEq)]
struct RadTan {
    k1: f64,
    k2: f64,
    k3: f64,
    k4: f64,
    k5: f64,
    k6: f64,
    p1: f64,
    p2: f64,
}

/// Kannala–Brandt coefficients.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Kb {
    k1: f64,
    k2: f64,
    k3: f64,
    k4: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kernel {
    RadTan(RadTan),
    Kb(Kb),
}

impl RadTan {
    /// radial(r²) and d radial / d r².
    #[inline]
    fn radial(&self, r2: f64) -> (f64, f64) {
        let r4 = r2 * r2;
        let r6 = r4 * r2;
        let num = 1.0 + self.k1 * r2 + self.k2 * r4 + self.k3 * r6;
        let den = 1.0 + self.k4 * r2 + self.k5 * r4 + self.k6 * r6;
        let dnum = self.k1 + 2.0 * self.k2 * r2 + 3.0 * self.k3 * r4;
        let dden = self.k4 + 2.0 * self.k5 * r2 + 3.0 * self.k6 * r4;
        let inv_den = 1.0 / den;
        (num * inv_den, (dnum * den - num * dden) * inv_den * inv_den)
    }

    /// Distorted normalised point and its 2×2 Jacobian with respect to the undistorted one.
    #[inline]
    fn distort(&self, x: f64, y: f64) -> (Vector2<f64>, Matrix2<f64>) {
        let r2 = x * x + y * y;
        let (rad, drad) = self.radial(r2);
        let (p1, p2) = (self.p1, self.p2);
        let xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        let dxx = rad + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x;
        let dxy = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y;
        let dyy = rad + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x;
        (Vector2::new(xd, yd), Matrix2::new(dxx, dxy, dxy, dyy))
    }

    /// d(r·radial(r²))/dr, and whether the radial denominator is positive: the monotonicity test.
    fn radial_slope(&self, r: f64) -> f64 {
        let r2 = r * r;
        let (rad, drad) = self.radial(r2);
        let den = 1.0 + self.k4 * r2 + self.k5 * r2 * r2 + self.k6 * r2 * r2 * r2;
        if den <= 0.0 {
            return -1.0;
        }
        rad + 2.0 * r2 * drad
    }
}

impl Kb {
    /// θd(θ) and dθd/dθ.
    #[inline]
    fn theta_d(&self, theta: f64) -> (f64, f64) {
        let t2 = theta * theta;
        let t4 = t2 * t2;
        let t6 = t4 * t2;
        let t8 = t4 * t4;
        let poly = 1.0 + self.k1 * t2 + self.k2 * t4 + self.k3 * t6 + self.k4 * t8;
        let dpoly =
            1.0 + 3.0 * self.k1 * t2 + 5.0 * self.k2 * t4 + 7.0 * self.k3 * t6 + 9.0 * self.k4 * t8;
        (theta * poly, dpoly)
    }
}

/// A central camera: image size, pinhole intrinsics and a lens distortion model. Implements
/// [`Projection`]; allocation-free in every method of that trait.
///
/// The intrinsics may be read and changed directly; the distortion is private because the valid
/// field of view is derived from it at construction (use [`CameraModel::with_distortion`]).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels ((0, 0) is the centre of the top-left pixel).
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Skew, pixels: the K[0][1] entry of the camera matrix (0 for every modern camera; OpenCV's
    /// fisheye `alpha` is skew / fx). Applied as the product K·x does; note that
    /// `cv::projectPoints` ignores K[0][1] for the pinhole models.
    pub skew: f64,
    distortion: Distortion,
    kernel: Kernel,
    /// Largest angle from the optical axis at which the model is valid, radians.
    max_angle_rad: f64,
    /// The same limit as a normalised radius (pinhole: tan θ; equidistant: θ itself).
    max_radius: f64,
    /// Largest distorted normalised radius reached inside the valid field of view.
    max_distorted_radius: f64,
}

impl CameraModel {
    /// A camera from its intrinsics and distortion. Refuses non-finite values, non-positive focal
    /// lengths, a zero image size and a distortion with no monotonic range around the axis.
    #[allow(clippy::too_many_arguments)] // the intrinsics are these seven numbers
    pub fn new(
        width: u32,
        height: u32,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        skew: f64,
        distortion: Distortion,
    ) -> Result<Self, CameraModelError> {
        let positive = |field: &'static str, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(CameraModelError::InvalidParameter {
                    field,
                    value,
                    expected: "a finite positive number",
                })
            }
        };
        let finite = |field: &'static str, value: f64| {
            if value.is_finite() {
                Ok(())
            } else {
                Err(CameraModelError::InvalidParameter {
                    field,
                    value,
                    expected: "a finite number",
                })
            }
        };
        positive("width", f64::from(width))?;
        positive("height", f64::from(height))?;
        positive("fx", fx)?;
        positive("fy", fy)?;
        finite("cx", cx)?;
        finite("cy", cy)?;
        finite("skew", skew)?;
        if !distortion.all_finite() {
            return Err(CameraModelError::InvalidParameter {
                field: "distortion",
                value: f64::NAN,
                expected: "finite coefficients",
            });
        }
        let kernel = match distortion {
            Distortion::PlumbBob { k1, k2, p1, p2, k3 } => Kernel::RadTan(RadTan {
                k1,
                k2,
                k3,
                k4: 0.0,
                k5: 0.0,
                k6: 0.0,
                p1,
                p2,
            }),
            Distortion::RationalPolynomial {
                k1,
                k2,
                p1,
                p2,
                k3,
                k4,
                k5,
                k6,
            } => Kernel::RadTan(RadTan {
                k1,
                k2,
                k3,
                k4,
                k5,
                k6,
                p1,
                p2,
            }),
            Distortion::Equidistant { k1, k2, k3, k4 } => Kernel::Kb(Kb { k1, k2, k3, k4 }),
        };
        let (max_angle_rad, max_radius, max_distorted_radius) = valid_limit(&kernel);
        // A model valid over less than ~1° is a broken calibration, not a lens.
        if max_angle_rad < 0.02 {
            return Err(CameraModelError::NoValidFieldOfView {
                model: distortion.ros_name(),
                max_angle_deg: max_angle_rad.to_degrees(),
            });
        }
        Ok(Self {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            skew,
            distortion,
            kernel,
            max_angle_rad,
            max_radius,
            max_distorted_radius,
        })
    }

    /// An ideal pinhole camera (plumb_bob with all coefficients zero), no skew.
    pub fn pinhole(
        width: u32,
        height: u32,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
    ) -> Result<Self, CameraModelError> {
        Self::plumb_bob(width, height, fx, fy, cx, cy, [0.0; 5])
    }

    /// Pinhole with `plumb_bob` distortion, coefficients `[k1, k2, p1, p2, k3]`, no skew.
    pub fn plumb_bob(
        width: u32,
        height: u32,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        d: [f64; 5],
    ) -> Result<Self, CameraModelError> {
        let [k1, k2, p1, p2, k3] = d;
        Self::new(
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            0.0,
            Distortion::PlumbBob { k1, k2, p1, p2, k3 },
        )
    }

    /// Pinhole with `rational_polynomial` distortion, coefficients
    /// `[k1, k2, p1, p2, k3, k4, k5, k6]`, no skew.
    pub fn rational_polynomial(
        width: u32,
        height: u32,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        d: [f64; 8],
    ) -> Result<Self, CameraModelError> {
        let [k1, k2, p1, p2, k3, k4, k5, k6] = d;
        Self::new(
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            0.0,
            Distortion::RationalPolynomial {
                k1,
                k2,
                p1,
                p2,
                k3,
                k4,
                k5,
                k6,
            },
        )
    }

    /// Equidistant fisheye (`cv::fisheye`), coefficients `[k1, k2, k3, k4]`, no skew.
    pub fn equidistant(
        width: u32,
        height: u32,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        d: [f64; 4],
    ) -> Result<Self, CameraModelError> {
        let [k1, k2, k3, k4] = d;
        Self::new(
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            0.0,
            Distortion::Equidistant { k1, k2, k3, k4 },
        )
    }

    /// The same camera with another distortion (the valid field of view is recomputed).
    pub fn with_distortion(&self, distortion: Distortion) -> Result<Self, CameraModelError> {
        Self::new(
            self.width,
            self.height,
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.skew,
            distortion,
        )
    }

    /// The lens distortion.
    pub fn distortion(&self) -> &Distortion {
        &self.distortion
    }

    /// Largest angle between a ray and the optical axis at which the model is valid (the
    /// distortion is monotonic up to there), radians. See the module docs.
    pub fn max_valid_angle_rad(&self) -> f64 {
        self.max_angle_rad
    }

    /// The 3×3 camera matrix K, row-major.
    pub fn camera_matrix(&self) -> [[f64; 3]; 3] {
        [
            [self.fx, self.skew, self.cx],
            [0.0, self.fy, self.cy],
            [0.0, 0.0, 1.0],
        ]
    }

    /// Distorted normalised point → pixel.
    #[inline]
    fn to_pixel(&self, xd: f64, yd: f64) -> Vector2<f64> {
        Vector2::new(
            self.fx * xd + self.skew * yd + self.cx,
            self.fy * yd + self.cy,
        )
    }

    /// Pixel → distorted normalised point (inverse of [`Self::to_pixel`]).
    #[inline]
    fn pixel_to_normalised(&self, pixel: &Vector2<f64>) -> (f64, f64) {
        let yd = (pixel.y - self.cy) / self.fy;
        let xd = (pixel.x - self.cx - self.skew * yd) / self.fx;
        (xd, yd)
    }

    /// Distorted normalised point of a camera-frame point and, when `JAC`, its 2×3 Jacobian.
    #[inline]
    fn distorted_normalised<const JAC: bool>(
        &self,
        p: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        let (x, y, z) = (p.x, p.y, p.z);
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            return None;
        }
        match &self.kernel {
            Kernel::RadTan(k) => {
                if z <= 0.0 {
                    return None;
                }
                let inv_z = 1.0 / z;
                let (xn, yn) = (x * inv_z, y * inv_z);
                if xn * xn + yn * yn > self.max_radius * self.max_radius {
                    return None;
                }
                let (d, jd) = k.distort(xn, yn);
                if !JAC {
                    return Some((d, Matrix2x3::zeros()));
                }
                // d(xn, yn)/dP = [1/z, 0, -xn/z; 0, 1/z, -yn/z]
                let jn = Matrix2x3::new(inv_z, 0.0, -xn * inv_z, 0.0, inv_z, -yn * inv_z);
                Some((d, jd * jn))
            }
            Kernel::Kb(k) => {
                let rho2 = x * x + y * y;
                let rho = rho2.sqrt();
                let n2 = rho2 + z * z;
                let n = n2.sqrt();
                if n == 0.0 {
                    return None;
                }
                if rho <= EQUIDISTANT_AXIS_EPS * n {
                    if z <= 0.0 {
                        // On the axis behind the camera: θ = 180°, azimuth undefined.
                        return None;
                    }
                    // On the axis: θd ≈ θ ≈ ρ/z, so x' ≈ x/z to first order.
                    let inv_z = 1.0 / z;
                    let d = Vector2::new(x * inv_z, y * inv_z);
                    let j = Matrix2x3::new(
                        inv_z,
                        0.0,
                        -x * inv_z * inv_z,
                        0.0,
                        inv_z,
                        -y * inv_z * inv_z,
                    );
                    return Some((d, j));
                }
                let theta = rho.atan2(z);
                if theta > self.max_angle_rad {
                    return None;
                }
                let (td, dtd) = k.theta_d(theta);
                let inv_rho = 1.0 / rho;
                let (cx, sy) = (x * inv_rho, y * inv_rho);
                let d = Vector2::new(td * cx, td * sy);
                if !JAC {
                    return Some((d, Matrix2x3::zeros()));
                }
                // θ = atan2(ρ, z): ∇θ = [z x/(ρ n²), z y/(ρ n²), −ρ/n²].
                let inv_n2 = 1.0 / n2;
                let gt = Vector3::new(z * cx * inv_n2, z * sy * inv_n2, -rho * inv_n2);
                // ∇(x/ρ) = [y²/ρ³, −xy/ρ³, 0], ∇(y/ρ) = [−xy/ρ³, x²/ρ³, 0].
                let inv_rho3 = inv_rho * inv_rho * inv_rho;
                let j = Matrix2x3::new(
                    dtd * cx * gt.x + td * y * y * inv_rho3,
                    dtd * cx * gt.y - td * x * y * inv_rho3,
                    dtd * cx * gt.z,
                    dtd * sy * gt.x - td * x * y * inv_rho3,
                    dtd * sy * gt.y + td * x * x * inv_rho3,
                    dtd * sy * gt.z,
                );
                Some((d, j))
            }
        }
    }

    #[inline]
    fn pixel_jacobian(&self, jd: &Matrix2x3<f64>) -> Matrix2x3<f64> {
        let k = Matrix2::new(self.fx, self.skew, 0.0, self.fy);
        k * jd
    }

    /// Undistorts a distorted normalised point of the radial–tangential model by Newton's method
    /// from the distorted point itself; refuses a result beyond the valid field of view.
    fn undistort_radtan(
        &self,
        k: &RadTan,
        target: Vector2<f64>,
        pixel: &Vector2<f64>,
    ) -> Result<Vector3<f64>, LensError> {
        let scale_px = self.fx.max(self.fy);
        let mut p = target;
        let mut residual_px = f64::INFINITY;
        for _ in 0..UNPROJECT_MAX_ITERATIONS {
            let (d, j) = k.distort(p.x, p.y);
            let e = d - target;
            residual_px = e.norm() * scale_px;
            if residual_px <= UNPROJECT_TOLERANCE_PX {
                if p.norm_squared() > self.max_radius * self.max_radius * (1.0 + 1e-9) {
                    break;
                }
                return Ok(Vector3::new(p.x, p.y, 1.0).normalize());
            }
            if !residual_px.is_finite() {
                break;
            }
            let Some(step) = j.lu().solve(&e) else {
                break;
            };
            p -= step;
            // Newton may jump past the valid radius when starting far out; pull back towards it.
            let r = p.norm();
            if r > self.max_radius {
                p *= self.max_radius / r;
            }
        }
        Err(LensError::NoConvergence {
            u: pixel.x,
            v: pixel.y,
            iterations: UNPROJECT_MAX_ITERATIONS,
            residual_px,
        })
    }

    /// Inverts θd(θ) by safeguarded Newton on [0, θmax], where θd is monotonic.
    fn undistort_kb(
        &self,
        k: &Kb,
        target: Vector2<f64>,
        pixel: &Vector2<f64>,
    ) -> Result<Vector3<f64>, LensError> {
        let scale_px = self.fx.max(self.fy);
        let td_target = target.norm();
        if !td_target.is_finite() {
            return Err(LensError::NoConvergence {
                u: pixel.x,
                v: pixel.y,
                iterations: 0,
                residual_px: f64::NAN,
            });
        }
        if td_target * scale_px <= UNPROJECT_TOLERANCE_PX {
            return Ok(Vector3::new(target.x, target.y, 1.0).normalize());
        }
        if td_target > self.max_distorted_radius {
            return Err(LensError::NoConvergence {
                u: pixel.x,
                v: pixel.y,
                iterations: 0,
                residual_px: (td_target - self.max_distorted_radius) * scale_px,
            });
        }
        // Bracket [lo, hi] is kept so that Newton steps that leave it become bisections.
        let (mut lo, mut hi) = (0.0, self.max_angle_rad);
        let mut theta = td_target.min(hi);
        let mut residual_px = f64::INFINITY;
        for _ in 0..UNPROJECT_MAX_ITERATIONS {
            let (td, dtd) = k.theta_d(theta);
            let e = td - td_target;
            residual_px = e.abs() * scale_px;
            if residual_px <= UNPROJECT_TOLERANCE_PX {
                let (s, c) = theta.sin_cos();
                let inv = 1.0 / td_target;
                return Ok(Vector3::new(s * target.x * inv, s * target.y * inv, c));
            }
            if e > 0.0 {
                hi = theta;
            } else {
                lo = theta;
            }
            let next = theta - e / dtd;
            theta = if dtd > 0.0 && next > lo && next < hi {
                next
            } else {
                0.5 * (lo + hi)
            };
        }
        Err(LensError::NoConvergence {
            u: pixel.x,
            v: pixel.y,
            iterations: UNPROJECT_MAX_ITERATIONS,
            residual_px,
        })
    }
}

/// The valid field of view of a kernel: (max angle from the axis, the same as a normalised
/// radius, the largest distorted radius reached). Scans for the first point where the distortion
/// stops increasing and refines it by bisection.
fn valid_limit(kernel: &Kernel) -> (f64, f64, f64) {
    match *kernel {
        Kernel::RadTan(k) => {
            let limit = first_turning_point(MAX_PINHOLE_HALF_FOV_RAD.tan(), |r| k.radial_slope(r));
            let (rad, _) = k.radial(limit * limit);
            (limit.atan(), limit, limit * rad)
        }
        Kernel::Kb(k) => {
            let limit = first_turning_point(MAX_EQUIDISTANT_THETA_RAD, |t| k.theta_d(t).1);
            (limit, limit, k.theta_d(limit).0)
        }
    }
}

/// The first argument in (0, cap] where `slope` stops being positive (bisected to machine
/// precision), or `cap` when it stays positive.
fn first_turning_point(cap: f64, slope: impl Fn(f64) -> f64) -> f64 {
    let step = cap / MONOTONIC_SCAN_STEPS as f64;
    let mut prev = 0.0;
    for i in 1..=MONOTONIC_SCAN_STEPS {
        let r = step * i as f64;
        let s = slope(r);
        if s.is_nan() || s <= 0.0 {
            let (mut lo, mut hi) = (prev, r);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if slope(mid) > 0.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            return lo;
        }
        prev = r;
    }
    cap
}

impl Projection for CameraModel {
    fn project(&self, p_in_camera: &Vector3<f64>) -> Option<Vector2<f64>> {
        let (d, _) = self.distorted_normalised::<false>(p_in_camera)?;
        Some(self.to_pixel(d.x, d.y))
    }

    fn project_with_jacobian(
        &self,
        p_in_camera: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        let (d, jd) = self.distorted_normalised::<true>(p_in_camera)?;
        Some((self.to_pixel(d.x, d.y), self.pixel_jacobian(&jd)))
    }

    fn unproject(&self, pixel: &Vector2<f64>) -> Result<Vector3<f64>, LensError> {
        let (xd, yd) = self.pixel_to_normalised(pixel);
        let target = Vector2::new(xd, yd);
        match &self.kernel {
            Kernel::RadTan(k) => self.undistort_radtan(k, target, pixel),
            Kernel::Kb(k) => self.undistort_kb(k, target, pixel),
        }
    }

    fn image_size(&self) -> [u32; 2] {
        [self.width, self.height]
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use serde::Deserialize;

    /// Deterministic generator for the many-seed tests (SplitMix64): no dependency, reproducible.
    pub(crate) struct Rng(u64);

    impl Rng {
        pub(crate) fn new(seed: u64) -> Self {
            Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03)
        }
        pub(crate) fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        /// Uniform in [lo, hi).
        pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
        }
        /// Standard normal (Box–Muller).
        #[allow(dead_code)] // used by the pose tests
        pub(crate) fn normal(&mut self) -> f64 {
            let u1 = self.uniform(f64::MIN_POSITIVE, 1.0);
            let u2 = self.uniform(0.0, 1.0);
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        }
    }

    /// The shared OpenCV sample camera (left_intrinsics.yml): strong barrel distortion.
    #[allow(clippy::excessive_precision)] // the file's digits, verbatim
    pub(crate) fn opencv_left() -> CameraModel {
        CameraModel::plumb_bob(
            640,
            480,
            535.915_733_961_632,
            535.915_733_961_632,
            342.283_154_733_083_73,
            235.570_829_097_881_73,
            [
                -0.266_372_609_096_606_82,
                -0.038_588_898_922_304_653,
                0.001_783_194_704_285_296_4,
                -0.000_281_221_004_411_154_72,
                0.238_391_530_808_784_86,
            ],
        )
        .unwrap()
    }

    /// A wide-angle rational_polynomial camera (the one of the OpenCV fixture).
    pub(crate) fn wide_rational() -> CameraModel {
        CameraModel::rational_polynomial(
            1280,
            800,
            620.5,
            619.8,
            641.2,
            398.7,
            [1.8, 0.6, 0.0007, -0.0004, 0.01, 2.2, 1.1, 0.09],
        )
        .unwrap()
    }

    /// The ACFR fisheye (camera_info.yaml).
    pub(crate) fn acfr_fisheye() -> CameraModel {
        CameraModel::equidistant(
            1920,
            1208,
            1176.93,
            1177.72,
            962.275,
            612.725,
            [-0.0540096, -0.0784275, 0.0959641, -0.0515253],
        )
        .unwrap()
    }

    pub(crate) fn all_models() -> Vec<CameraModel> {
        vec![opencv_left(), wide_rational(), acfr_fisheye()]
    }

    /// A random point in the valid field of view at 0.2–10 m, possibly beyond the image.
    fn random_point(model: &CameraModel, rng: &mut Rng) -> Vector3<f64> {
        let theta = rng.uniform(0.0, 0.98 * model.max_valid_angle_rad().min(1.3));
        let phi = rng.uniform(0.0, std::f64::consts::TAU);
        let range = rng.uniform(0.2, 10.0);
        Vector3::new(
            theta.sin() * phi.cos(),
            theta.sin() * phi.sin(),
            theta.cos(),
        ) * range
    }

    fn fd_jacobian(model: &CameraModel, p: &Vector3<f64>) -> Matrix2x3<f64> {
        let mut j = Matrix2x3::zeros();
        for k in 0..3 {
            let h = 1e-6 * p.norm();
            let mut a = *p;
            let mut b = *p;
            a[k] += h;
            b[k] -= h;
            let d = (model.project(&a).unwrap() - model.project(&b).unwrap()) / (2.0 * h);
            j.set_column(k, &d);
        }
        j
    }

    #[test]
    fn jacobians_match_finite_differences() {
        for model in all_models() {
            let mut rng = Rng::new(7);
            for _ in 0..500 {
                let p = random_point(&model, &mut rng);
                let (px, j) = model.project_with_jacobian(&p).unwrap();
                assert_eq!(px, model.project(&p).unwrap());
                let fd = fd_jacobian(&model, &p);
                let err = (j - fd).norm() / j.norm();
                assert!(
                    err < 1e-6,
                    "{}: p {p:?}: analytic {j} vs fd {fd} (rel {err:.2e})",
                    model.distortion().ros_name()
                );
            }
        }
    }

    #[test]
    fn equidistant_jacobian_on_and_near_the_axis() {
        let model = acfr_fisheye();
        for p in [
            Vector3::new(0.0, 0.0, 2.0),
            Vector3::new(1e-14, -2e-14, 2.0),
            Vector3::new(1e-9, 2e-9, 1.0),
            Vector3::new(-3e-6, 1e-6, 0.5),
        ] {
            let (_, j) = model.project_with_jacobian(&p).unwrap();
            let fd = fd_jacobian(&model, &p);
            assert!((j - fd).norm() / j.norm() < 1e-6, "{p:?}: {j} vs {fd}");
        }
    }

    #[test]
    fn equidistant_is_defined_behind_the_camera_within_its_fov() {
        // A lens monotonic up to 110°: points with z < 0 project, and round-trip.
        let wide =
            CameraModel::equidistant(1000, 1000, 300.0, 300.0, 500.0, 500.0, [0.0; 4]).unwrap();
        assert!((wide.max_valid_angle_rad() - MAX_EQUIDISTANT_THETA_RAD).abs() < 1e-9);
        for theta_deg in [80.0_f64, 90.0, 100.0, 120.0, 170.0] {
            let t = theta_deg.to_radians();
            let p = Vector3::new(t.sin() * 0.6, t.sin() * 0.8, t.cos()) * 3.0;
            let px = wide.project(&p).unwrap();
            // equidistant with k = 0: the pixel radius is f·θ
            let r = ((px.x - 500.0).powi(2) + (px.y - 500.0).powi(2)).sqrt();
            assert!((r - 300.0 * t).abs() < 1e-9, "{theta_deg}°: r {r}");
            let ray = wide.unproject(&px).unwrap();
            assert!((ray - p.normalize()).norm() < 1e-9, "{theta_deg}°: {ray:?}");
            let fd = fd_jacobian(&wide, &p);
            let (_, j) = wide.project_with_jacobian(&p).unwrap();
            assert!((j - fd).norm() / j.norm() < 1e-6);
        }
        assert!(wide.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        // The ACFR polynomial turns back at about 68°: beyond it, no projection.
        let fish = acfr_fisheye();
        let limit = fish.max_valid_angle_rad();
        assert!(limit > 1.1 && limit < 1.25, "limit {limit}");
        let (_, slope) = match fish.kernel {
            Kernel::Kb(k) => k.theta_d(limit),
            Kernel::RadTan(_) => unreachable!(),
        };
        assert!(slope.abs() < 1e-9, "slope at the limit {slope}");
        let beyond = limit + 0.01;
        assert!(
            fish.project(&Vector3::new(beyond.sin(), 0.0, beyond.cos()))
                .is_none()
        );
        let inside = limit - 0.01;
        assert!(
            fish.project(&Vector3::new(inside.sin(), 0.0, inside.cos()))
                .is_some()
        );
    }

    #[test]
    fn pinhole_refuses_points_behind_and_beyond_the_fold() {
        let m = opencv_left();
        assert!(m.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        assert!(m.project(&Vector3::new(0.1, 0.0, 0.0)).is_none());
        assert!(m.project(&Vector3::new(f64::NAN, 0.0, 1.0)).is_none());
        // k3 < 0: the polynomial turns back at a finite radius.
        let fold = CameraModel::plumb_bob(
            640,
            480,
            500.0,
            500.0,
            320.0,
            240.0,
            [-0.3, 0.0, 0.0, 0.0, 0.0],
        )
        .unwrap();
        // d(r(1 - 0.3 r²))/dr = 1 - 0.9 r² = 0 at r = 1/√0.9
        let r_fold = 1.0 / 0.9_f64.sqrt();
        assert!((fold.max_valid_angle_rad() - r_fold.atan()).abs() < 1e-9);
        assert!(
            fold.project(&Vector3::new(r_fold * 1.01, 0.0, 1.0))
                .is_none()
        );
        assert!(
            fold.project(&Vector3::new(r_fold * 0.99, 0.0, 1.0))
                .is_some()
        );
        // A pixel whose preimage would be beyond the fold does not unproject.
        let far = Vector2::new(320.0 + 500.0 * 0.9, 240.0);
        assert!(matches!(
            fold.unproject(&far),
            Err(LensError::NoConvergence { .. })
        ));
    }

    /// Every pixel of the image (on a 4-px lattice, borders included) unprojects and projects back
    /// to itself, for the three realistic cameras.
    #[test]
    fn round_trip_over_the_whole_image() {
        for model in all_models() {
            let [w, h] = model.image_size();
            let mut worst: f64 = 0.0;
            let mut count = 0;
            for v in (0..h).step_by(4).chain([h - 1]) {
                for u in (0..w).step_by(4).chain([w - 1]) {
                    let px = Vector2::new(f64::from(u), f64::from(v));
                    let ray = model
                        .unproject(&px)
                        .unwrap_or_else(|e| panic!("{}: {e}", model.distortion().ros_name()));
                    assert!((ray.norm() - 1.0).abs() < 1e-12);
                    let back = model.project(&ray).unwrap();
                    worst = worst.max((back - px).norm());
                    count += 1;
                }
            }
            assert!(count > 15_000);
            eprintln!(
                "{}: round trip over {count} pixels, worst {worst:.1e} px",
                model.distortion().ros_name()
            );
            assert!(
                worst < 1e-8,
                "{}: worst {worst:.2e} px",
                model.distortion().ros_name()
            );
        }
    }

    #[test]
    fn unproject_rejects_garbage_without_panicking() {
        for model in all_models() {
            for px in [
                Vector2::new(f64::NAN, 10.0),
                Vector2::new(f64::INFINITY, 10.0),
                Vector2::new(1e12, -1e12),
            ] {
                assert!(model.unproject(&px).is_err(), "{px:?}");
            }
        }
    }

    #[test]
    fn constructor_refuses_bad_parameters() {
        let bad = CameraModel::pinhole(640, 480, 0.0, 500.0, 320.0, 240.0);
        assert!(matches!(
            bad,
            Err(CameraModelError::InvalidParameter { field: "fx", .. })
        ));
        let bad = CameraModel::pinhole(0, 480, 500.0, 500.0, 320.0, 240.0);
        assert!(matches!(
            bad,
            Err(CameraModelError::InvalidParameter { field: "width", .. })
        ));
        let bad = CameraModel::equidistant(
            640,
            480,
            500.0,
            500.0,
            320.0,
            240.0,
            [f64::NAN, 0.0, 0.0, 0.0],
        );
        assert!(matches!(
            bad,
            Err(CameraModelError::InvalidParameter {
                field: "distortion",
                ..
            })
        ));
        let bad = CameraModel::plumb_bob(
            640,
            480,
            500.0,
            500.0,
            320.0,
            240.0,
            [-1e6, 0.0, 0.0, 0.0, 0.0],
        );
        assert!(matches!(
            bad,
            Err(CameraModelError::NoValidFieldOfView { .. })
        ));
    }

    #[derive(Deserialize)]
    struct Fixture {
        cameras: Vec<FixtureCamera>,
    }

    #[derive(Deserialize)]
    struct FixtureCamera {
        name: String,
        model: String,
        width: u32,
        height: u32,
        #[serde(rename = "K")]
        k: [f64; 9],
        #[serde(rename = "D")]
        d: Vec<f64>,
        points: Vec<[f64; 3]>,
        pixels: Vec<[f64; 2]>,
        undistort_pixels: Vec<[f64; 2]>,
        undistorted: Vec<[f64; 2]>,
    }

    fn fixture_model(c: &FixtureCamera) -> CameraModel {
        let d = &c.d;
        let distortion = match c.model.as_str() {
            "plumb_bob" => Distortion::PlumbBob {
                k1: d[0],
                k2: d[1],
                p1: d[2],
                p2: d[3],
                k3: d[4],
            },
            "rational_polynomial" => Distortion::RationalPolynomial {
                k1: d[0],
                k2: d[1],
                p1: d[2],
                p2: d[3],
                k3: d[4],
                k4: d[5],
                k5: d[6],
                k6: d[7],
            },
            "equidistant" => Distortion::Equidistant {
                k1: d[0],
                k2: d[1],
                k3: d[2],
                k4: d[3],
            },
            other => panic!("fixture model {other}"),
        };
        let k = &c.k;
        CameraModel::new(c.width, c.height, k[0], k[4], k[2], k[5], k[1], distortion).unwrap()
    }

    fn fixture() -> Fixture {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/src/camera/testdata/opencv_reference.json"
        );
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    /// Projections agree with `cv::projectPoints` / `cv::fisheye::projectPoints` to 1e-9 relative
    /// (relative to the pixel's distance from the principal point, the quantity the model computes).
    #[test]
    fn projection_matches_opencv() {
        let fx = fixture();
        assert_eq!(fx.cameras.len(), 4);
        for c in &fx.cameras {
            let model = fixture_model(c);
            let mut worst: f64 = 0.0;
            assert!(c.points.len() > 200);
            for (p, px) in c.points.iter().zip(&c.pixels) {
                let ours = model
                    .project(&Vector3::new(p[0], p[1], p[2]))
                    .unwrap_or_else(|| panic!("{}: {p:?} not projected", c.name));
                let cv = Vector2::new(px[0], px[1]);
                let centre = Vector2::new(model.cx, model.cy);
                let scale = (cv - centre).norm().max(1.0);
                let rel = (ours - cv).norm() / scale;
                worst = worst.max(rel);
                assert!(
                    rel < 1e-9,
                    "{}: {p:?}: ours {ours:?} cv {cv:?} rel {rel:.2e}",
                    c.name
                );
            }
            eprintln!(
                "{}: projection vs OpenCV, worst relative {worst:.1e}",
                c.name
            );
        }
    }

    /// Unprojection agrees with `cv::undistortPoints` / `cv::fisheye::undistortPoints` (iterated to
    /// convergence) on interior pixels, to 1e-9 relative in normalised coordinates.
    #[test]
    fn unprojection_matches_opencv() {
        for c in &fixture().cameras {
            let model = fixture_model(c);
            let mut worst: f64 = 0.0;
            for (px, und) in c.undistort_pixels.iter().zip(&c.undistorted) {
                let ray = model.unproject(&Vector2::new(px[0], px[1])).unwrap();
                let ours = Vector2::new(ray.x / ray.z, ray.y / ray.z);
                let cv = Vector2::new(und[0], und[1]);
                let rel = (ours - cv).norm() / cv.norm().max(1e-3);
                worst = worst.max(rel);
                assert!(
                    rel < 1e-9,
                    "{}: {px:?}: ours {ours:?} cv {cv:?} rel {rel:.2e}",
                    c.name
                );
            }
            eprintln!(
                "{}: unprojection vs OpenCV, worst relative {worst:.1e}",
                c.name
            );
        }
    }
}
