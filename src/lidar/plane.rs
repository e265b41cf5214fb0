//! Robust plane fitting for LiDAR points: RANSAC, then Gauss–Newton on the range residual along each
//! beam, with the plane's covariance.
//!
//! The noise of a LiDAR point lies along its beam: a point is `p = o + r·u` with `r` noisy. For the
//! plane `n·p = d` the beam meets the plane at range `r̂ = (d − n·o)/(n·u)`, so the residual we
//! minimise is `e = r̂ − r` (metres of range), whose standard deviation is the sensor's range noise
//! whatever the incidence angle. Point-to-plane distance would under-weight grazing points' noise
//! (it is `σ_r·|n·u|`) and give a biased covariance.

use nalgebra::{Matrix3, Matrix4, SymmetricEigen, Vector3};

/// A plane `n · p = d` in the LiDAR (sensor) frame: `n` unit, oriented away from the sensor origin
/// so that `d ≥ 0` for a plane not through the origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    /// Unit normal.
    pub normal: Vector3<f64>,
    /// Signed distance of the plane from the origin along `normal`, metres.
    pub d: f64,
}

impl Plane {
    /// Orients the normal away from the origin (`d ≥ 0`).
    pub fn oriented(normal: Vector3<f64>, d: f64) -> Self {
        if d < 0.0 {
            Plane {
                normal: -normal,
                d: -d,
            }
        } else {
            Plane { normal, d }
        }
    }

    /// Signed point-to-plane distance, metres.
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) - self.d
    }

    /// Range at which the beam `o + r·u` meets the plane, or `None` near grazing.
    pub fn beam_range(&self, o: &Vector3<f64>, u: &Vector3<f64>) -> Option<f64> {
        let s = self.normal.dot(u);
        (s.abs() > MIN_BEAM_COSINE).then(|| (self.d - self.normal.dot(o)) / s)
    }

    /// An orthonormal basis `(b1, b2)` of the plane's tangent space, the one in which
    /// [`PlaneFit::tangent_covariance`] is expressed (deterministic in `normal`).
    pub fn tangent_basis(&self) -> (Vector3<f64>, Vector3<f64>) {
        let n = self.normal;
        let a = if n.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let b1 = n.cross(&a).normalize();
        let b2 = n.cross(&b1);
        (b1, b2)
    }
}

/// Beams closer to grazing than this cosine of incidence carry almost no plane information and a
/// range residual that blows up; they are left out of the fit.
pub const MIN_BEAM_COSINE: f64 = 0.05;

/// One beam sample: origin, unit direction and measured range.
#[derive(Debug, Clone, Copy)]
pub struct BeamSample {
    /// Beam origin, sensor frame, metres.
    pub origin: Vector3<f64>,
    /// Unit beam direction, sensor frame.
    pub dir: Vector3<f64>,
    /// Measured range, metres.
    pub range: f64,
}

impl BeamSample {
    /// The measured point `o + r·u`.
    pub fn point(&self) -> Vector3<f64> {
        self.origin + self.dir * self.range
    }
}

/// A refined plane with its uncertainty.
#[derive(Debug, Clone, Copy)]
pub struct PlaneFit {
    /// The plane.
    pub plane: Plane,
    /// Covariance of `(δ1, δ2, d)`: the normal's perturbation `n' = normalize(n + δ1·b1 + δ2·b2)`
    /// in the basis of [`Plane::tangent_basis`] (radians), and `d` (metres).
    pub tangent_covariance: Matrix3<f64>,
    /// Covariance of `(n_x, n_y, n_z, d)` to first order (rank 3: no variance along `n`).
    pub covariance: Matrix4<f64>,
    /// RMS of the range residuals of the inliers, metres.
    pub rms_range_m: f64,
    /// Number of samples used in the final fit.
    pub inliers: usize,
}

/// Least-squares plane through points (smallest eigenvector of their scatter); `None` when fewer
/// than 3 points or degenerate.
pub fn fit_plane_points(points: impl Iterator<Item = Vector3<f64>>) -> Option<(Plane, [f64; 3])> {
    let mut acc = Moments::default();
    for p in points {
        acc.add(&p);
    }
    acc.plane()
}

/// Running first and second moments of a point set (for incremental plane fits).
#[derive(Debug, Clone, Copy, Default)]
pub struct Moments {
    /// Number of points.
    pub n: usize,
    /// Σ p.
    pub sum: Vector3<f64>,
    /// Σ p pᵀ.
    pub sum_sq: Matrix3<f64>,
}

impl Moments {
    /// Adds one point.
    pub fn add(&mut self, p: &Vector3<f64>) {
        self.n += 1;
        self.sum += p;
        self.sum_sq += p * p.transpose();
    }

    /// The mean.
    pub fn mean(&self) -> Vector3<f64> {
        self.sum / self.n.max(1) as f64
    }

    /// The scatter (covariance) matrix about the mean.
    pub fn covariance(&self) -> Matrix3<f64> {
        let n = self.n.max(1) as f64;
        let m = self.mean();
        self.sum_sq / n - m * m.transpose()
    }

    /// The least-squares plane and the scatter eigenvalues, largest first (variances along the two
    /// in-plane principal axes, then the normal).
    pub fn plane(&self) -> Option<(Plane, [f64; 3])> {
        if self.n < 3 {
            return None;
        }
        let (axes, ev) = self.principal_axes()?;
        let n = axes[2];
        Some((Plane::oriented(n, n.dot(&self.mean())), ev))
    }

    /// Principal axes (unit, largest variance first) and their variances.
    // Indices: 0..3 into nalgebra's fixed-size 3-vectors.
    #[allow(clippy::indexing_slicing)]
    pub fn principal_axes(&self) -> Option<([Vector3<f64>; 3], [f64; 3])> {
        let eig = SymmetricEigen::new(self.covariance());
        let mut idx = [0usize, 1, 2];
        idx.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let col = |i: usize| -> Vector3<f64> { eig.eigenvectors.column(i).into_owned() };
        let axes = [col(idx[0]), col(idx[1]), col(idx[2])];
        let ev = [
            eig.eigenvalues[idx[0]],
            eig.eigenvalues[idx[1]],
            eig.eigenvalues[idx[2]],
        ];
        if !ev.iter().all(|v| v.is_finite()) || axes[2].norm() < 0.5 {
            return None;
        }
        Some((axes, ev))
    }
}

/// Gauss–Newton refinement of `plane` on the range residuals of `samples`, with the samples whose
/// residual exceeds `outlier_sigmas · σ̂` left out (σ̂ never below `range_sigma_m`). Returns `None`
/// when fewer than 3 samples remain or the normal equations are singular.
// Indices: constant, into fixed-size nalgebra vectors and matrices.
#[allow(clippy::indexing_slicing)]
pub fn refine_plane_on_beams(
    samples: &[BeamSample],
    start: Plane,
    range_sigma_m: f64,
    outlier_sigmas: f64,
    keep: &mut Vec<bool>,
) -> Option<PlaneFit> {
    const ITERATIONS: usize = 6;
    let mut plane = start;
    keep.clear();
    keep.resize(samples.len(), true);
    let mut sigma = range_sigma_m;
    let mut last_h = Matrix3::zeros();
    for _ in 0..ITERATIONS {
        let (b1, b2) = plane.tangent_basis();
        let mut h = Matrix3::zeros();
        let mut g = Vector3::zeros();
        let gate = outlier_sigmas * sigma;
        for (s, k) in samples.iter().zip(keep.iter_mut()) {
            let Some((e, j)) = range_residual(&plane, &b1, &b2, s) else {
                *k = false;
                continue;
            };
            *k = e.abs() <= gate;
            if *k {
                h += j * j.transpose();
                g += j * e;
            }
        }
        let delta = h.cholesky()?.solve(&(-g));
        last_h = h;
        let n = (plane.normal + b1 * delta[0] + b2 * delta[1]).normalize();
        plane = Plane::oriented(n, plane.d + delta[2]);
        // Re-estimate the noise from the kept residuals so the gate follows the data, never
        // tighter than the sensor's stated noise.
        let (sum2, count) = residual_stats(&plane, samples, keep);
        if count < 3 {
            return None;
        }
        sigma = (sum2 / count as f64).sqrt().max(range_sigma_m);
        if delta.norm() < 1e-9 {
            break;
        }
    }
    let (sum2, count) = residual_stats(&plane, samples, keep);
    if count < 4 {
        return None;
    }
    let rms = (sum2 / count as f64).sqrt();
    // Unbiased noise estimate (3 parameters), not below the sensor's stated noise: a lucky draw of
    // small residuals must not make the covariance optimistic.
    let s2 = (sum2 / (count as f64 - 3.0)).max(range_sigma_m * range_sigma_m);
    let tangent_covariance = last_h.try_inverse()? * s2;
    let (b1, b2) = plane.tangent_basis();
    let mut jac = nalgebra::Matrix4x3::zeros();
    jac.fixed_view_mut::<3, 1>(0, 0).copy_from(&b1);
    jac.fixed_view_mut::<3, 1>(0, 1).copy_from(&b2);
    jac[(3, 2)] = 1.0;
    let covariance = jac * tangent_covariance * jac.transpose();
    Some(PlaneFit {
        plane,
        tangent_covariance,
        covariance,
        rms_range_m: rms,
        inliers: count,
    })
}

fn residual_stats(plane: &Plane, samples: &[BeamSample], keep: &[bool]) -> (f64, usize) {
    let (b1, b2) = plane.tangent_basis();
    let mut sum2 = 0.0;
    let mut count = 0usize;
    for (s, &k) in samples.iter().zip(keep) {
        if k && let Some((e, _)) = range_residual(plane, &b1, &b2, s) {
            sum2 += e * e;
            count += 1;
        }
    }
    (sum2, count)
}

/// The range residual `e = (d − n·o)/(n·u) − r` and its gradient in `(δ1, δ2, d)`.
///
/// With `s = n·u`, `a = d − n·o` and the predicted point `p̂ = o + (a/s)·u`:
/// `∂e/∂n = −p̂ / s` (so `∂e/∂δk = −(p̂·bk)/s`) and `∂e/∂d = 1/s`.
pub fn range_residual(
    plane: &Plane,
    b1: &Vector3<f64>,
    b2: &Vector3<f64>,
    s: &BeamSample,
) -> Option<(f64, Vector3<f64>)> {
    let cos = plane.normal.dot(&s.dir);
    if cos.abs() < MIN_BEAM_COSINE {
        return None;
    }
    let a = plane.d - plane.normal.dot(&s.origin);
    let r_hat = a / cos;
    let p_hat = s.origin + s.dir * r_hat;
    let j = Vector3::new(-p_hat.dot(b1) / cos, -p_hat.dot(b2) / cos, 1.0 / cos);
    Some((r_hat - s.range, j))
}

/// The Fisher information of `(δ1, δ2, d)` that beams `samples` (their directions and origins; the
/// ranges are not used) carry about `plane` with range noise `range_sigma_m`: the bound the
/// refinement's covariance should reach. Used by tests to judge the fit against what the noise
/// allows.
pub fn plane_information(
    samples: &[BeamSample],
    plane: &Plane,
    range_sigma_m: f64,
) -> Matrix3<f64> {
    let (b1, b2) = plane.tangent_basis();
    let mut h = Matrix3::zeros();
    for s in samples {
        if let Some((_, j)) = range_residual(plane, &b1, &b2, s) {
            h += j * j.transpose();
        }
    }
    h / (range_sigma_m * range_sigma_m)
}

/// A small deterministic generator (SplitMix64) for RANSAC sampling: the extractor must give the
/// same answer for the same scan.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0; 0 when n is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            return 0;
        }
        ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * n as f64) as usize % n
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// RANSAC: the plane through 3 of `points` with the most points within `threshold_m`, tried
/// `iterations` times. Returns the plane and its inlier count.
pub fn ransac_plane(
    points: &[Vector3<f64>],
    threshold_m: f64,
    iterations: usize,
    rng: &mut SplitMix64,
) -> Option<(Plane, usize)> {
    if points.len() < 3 {
        return None;
    }
    let mut best: Option<(Plane, usize)> = None;
    for _ in 0..iterations {
        let (Some(a), Some(b), Some(c)) = (
            points.get(rng.below(points.len())),
            points.get(rng.below(points.len())),
            points.get(rng.below(points.len())),
        ) else {
            continue;
        };
        let n = (b - a).cross(&(c - a));
        let len = n.norm();
        // Nearly collinear samples give a meaningless normal.
        if len < 1e-6 {
            continue;
        }
        let n = n / len;
        let plane = Plane::oriented(n, n.dot(a));
        let count = points
            .iter()
            .filter(|p| plane.distance(p).abs() <= threshold_m)
            .count();
        if best.is_none_or(|(_, c)| count > c) {
            best = Some((plane, count));
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn beams_on(plane: &Plane, noise: f64, seed: u64) -> Vec<BeamSample> {
        let mut rng = SplitMix64(seed);
        let mut out = Vec::new();
        for i in 0..20 {
            for j in 0..15 {
                let az = -0.2 + 0.02 * i as f64;
                let el = -0.15 + 0.02 * j as f64;
                let dir = Vector3::new(az.cos() * el.cos(), az.sin() * el.cos(), el.sin());
                let origin = Vector3::new(0.015 * az.cos(), 0.015 * az.sin(), 0.036);
                let r = plane.beam_range(&origin, &dir).unwrap();
                out.push(BeamSample {
                    origin,
                    dir,
                    range: r + noise * rng.normal(),
                });
            }
        }
        out
    }

    #[test]
    fn residual_jacobian_matches_finite_differences() {
        let plane = Plane::oriented(Vector3::new(-0.9, 0.3, 0.2).normalize(), -2.0);
        let s = BeamSample {
            origin: Vector3::new(0.01, -0.02, 0.03),
            dir: Vector3::new(1.0, 0.1, -0.05).normalize(),
            range: 2.1,
        };
        let (b1, b2) = plane.tangent_basis();
        let (e0, j) = range_residual(&plane, &b1, &b2, &s).unwrap();
        let h = 1e-7;
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = h;
            let n = (plane.normal + b1 * d[0] + b2 * d[1]).normalize();
            let p2 = Plane {
                normal: n,
                d: plane.d + d[2],
            };
            // The perturbed plane's residual, evaluated with the same (unchanged) formula.
            let cos = p2.normal.dot(&s.dir);
            let e1 = (p2.d - p2.normal.dot(&s.origin)) / cos - s.range;
            let num = (e1 - e0) / h;
            assert!(
                (num - j[k]).abs() < 1e-4 * j[k].abs().max(1.0),
                "{k}: {num} vs {}",
                j[k]
            );
        }
    }

    #[test]
    fn refinement_reaches_the_noise_bound_over_seeds() {
        let truth = Plane::oriented(Vector3::new(-0.8, 0.4, 0.3).normalize(), -2.5);
        let sigma = 0.02;
        let mut chi2 = 0.0;
        let seeds = 200;
        let mut keep = Vec::new();
        for seed in 0..seeds {
            let beams = beams_on(&truth, sigma, seed);
            let start = fit_plane_points(beams.iter().map(|b| b.point())).unwrap().0;
            let fit = refine_plane_on_beams(&beams, start, sigma, 4.0, &mut keep).unwrap();
            // Error in the truth's tangent coordinates, weighted by the information at the truth.
            let info = plane_information(&beams, &truth, sigma);
            let (b1, b2) = truth.tangent_basis();
            let n = fit.plane.normal;
            let err = Vector3::new(n.dot(&b1), n.dot(&b2), fit.plane.d - truth.d);
            chi2 += (err.transpose() * info * err)[0];
        }
        let mean = chi2 / seeds as f64;
        // χ² with 3 degrees of freedom has mean 3; the ML estimate reaches the bound.
        assert!((2.4..3.6).contains(&mean), "mean χ² {mean}");
    }

    #[test]
    fn ransac_ignores_a_cluster_off_the_plane() {
        let truth = Plane::oriented(Vector3::new(-1.0, 0.1, 0.0).normalize(), -3.0);
        let mut pts: Vec<Vector3<f64>> = beams_on(&truth, 0.005, 1)
            .iter()
            .map(|b| b.point())
            .collect();
        let n = pts.len();
        for p in pts.iter_mut().take(n / 3) {
            *p += truth.normal * 0.3;
        }
        let (plane, count) = ransac_plane(&pts, 0.02, 64, &mut SplitMix64(7)).unwrap();
        assert!(count >= n * 2 / 3 - 5, "{count} of {n}");
        assert!(plane.normal.dot(&truth.normal).abs() > 0.999);
    }
}
