//! How much of a hand's tremor a hold's mean of `K` samples keeps, from the samples' own
//! correlation.
//!
//! One sensor's samples of a hold (a camera frame's PnP pose, a LiDAR scan's plane; one direction
//! a plane shows) are `x_i = m + y_i + e_i`: the tremor `y` (stationary, variance `τ²`,
//! correlation `ρ_k` between samples `k` apart) and the measurement noise `e` (independent,
//! variance `σ²`, known from the samples' own covariances). What the hold's mean keeps of the
//! tremor is `Var(ȳ) = τ²·1ᵀR1/K²`: `τ²/K` for independent samples, all of `τ²` for samples that
//! follow one slow swing (an aliased tremor, [`super::ml::MeasuredTremor`]). The samples about
//! their own mean cannot tell `Var(ȳ)` by themselves (their deviations sum to zero whatever the
//! correlation), so the correlation is modelled: first order, `ρ_k = φ^k` (an AR(1) at the
//! sensor's cadence), `φ` fitted by the method of moments to the pooled sum of squares
//! `S₀ = Σ (x_i − x̄)²` and the pooled lag-one sum `S₁ = Σ (x_i − x̄)(x_{i+1} − x̄)` over the holds of
//! a recording (one hand, one cadence), with their exact finite-`K` expectations under the
//! model (`E[S] = tr(A·P·Σ·P)`, `P = I − 11ᵀ/K` the mean's removal, `Σ = τ²R(φ) + σ²I`), so
//! the negative bias a mean of five samples puts in a lag-one correlation is modelled, not
//! ignored.
//!
//! The first-order model is a choice on the safe side for the tremors a hand makes: a
//! sinusoid aliased to a slow swing (`ρ_k = cos kθ`) decorrelates at larger lags *faster*
//! than `φ^k` with the same `ρ₁`, so its mean keeps less than the model says; a slow drift or a
//! random walk fits `φ` near one and falls back to the bound (all of `τ²`); independent samples
//! give `φ ≈ 0` and `τ²/K`. A negative `φ` (a tremor aliased near the sensor's Nyquist rate)
//! would let the mean keep less than `τ²/K`; the share is floored there.

/// The model's `1ᵀR1` (sum of all correlations), `tr(P R P)` and the lag-one sum
/// `Σ_i (P R P)_{i,i+1}` for `K` samples at lag-one correlation `phi` (`|phi| < 1`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Ar1Moments {
    sum_r: f64,
    trace: f64,
    lag_one: f64,
}

fn ar1_moments(phi: f64, k: usize) -> Ar1Moments {
    let kf = k as f64;
    // Row means of R: r̄_i = (1/K)·Σ_j φ^|i−j| = (1/K)·[(1 − φ^{i+1}) + (1 − φ^{K−i})]/(1 − φ) − 1/K.
    let row_mean = |i: usize| -> f64 {
        let geo = |n: usize| -> f64 {
            // Σ_{j<n} φ^j
            if (1.0 - phi).abs() < 1e-12 {
                n as f64
            } else {
                (1.0 - phi.powi(i32::try_from(n).unwrap_or(i32::MAX))) / (1.0 - phi)
            }
        };
        (geo(i + 1) + geo(k - i) - 1.0) / kf
    };
    let rows: Vec<f64> = (0..k).map(row_mean).collect();
    let sum_r = rows.iter().sum::<f64>();
    let grand = sum_r / kf;
    let lag_one = rows
        .windows(2)
        .filter_map(|w| Some(phi - w.first()? - w.get(1)? + grand))
        .sum::<f64>();
    Ar1Moments {
        sum_r: sum_r * kf,
        trace: kf - sum_r,
        lag_one,
    }
}

/// One hold's statistics of one sensor in one direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct HoldMoments {
    /// Samples `K` (three or more).
    pub samples: usize,
    /// `S₀`, the sum of squares about the hold's mean.
    pub sum_squares: f64,
    /// `S₁`, the lag-one sum about the hold's mean.
    pub lag_one_sum: f64,
    /// The noise variance per sample `σ²`.
    pub noise_variance: f64,
}

/// Grid of the lag-one correlation searched, lowest and highest. Beyond 0.995 the share is the
/// bound at every `K` a hold has (≤ 30 samples): the grid need not reach one.
const PHI_RANGE: (f64, f64) = (-0.9, 0.995);
/// Standard errors of the pooled lag-one sum added before fitting (see `fit_lag_one`).
const LAG_ONE_SAFETY_SE: f64 = 1.0;
/// Grid step of the search: the share changes by less than 2 % of itself per step.
const PHI_STEP: f64 = 0.005;

/// The lag-one correlation `φ` of the tremor under the first-order model, fitted to the holds'
/// pooled moments (module docs) with the lag-one sum one standard error up; `None` when no hold has three samples or the pooled scatter
/// shows no tremor beyond the noise (then `φ` says nothing).
pub(crate) fn fit_lag_one(holds: &[HoldMoments]) -> Option<f64> {
    let holds: Vec<&HoldMoments> = holds
        .iter()
        .filter(|h| {
            h.samples >= 3
                && [h.sum_squares, h.lag_one_sum, h.noise_variance]
                    .iter()
                    .all(|v| v.is_finite())
        })
        .collect();
    if holds.is_empty() {
        return None;
    }
    let s0: f64 = holds.iter().map(|h| h.sum_squares).sum();
    let s1: f64 = holds.iter().map(|h| h.lag_one_sum).sum();
    // The noise's share of each sum: (K − 1)σ² of S₀, −(K − 1)σ²/K of S₁.
    let n0: f64 = holds
        .iter()
        .map(|h| (h.samples - 1) as f64 * h.noise_variance)
        .sum();
    let n1: f64 = holds
        .iter()
        .map(|h| -((h.samples - 1) as f64) / h.samples as f64 * h.noise_variance)
        .sum();
    if s0 - n0 <= 0.0 {
        return None;
    }
    // The fit is taken at the lag-one sum one standard error up (the safe side: a higher
    // correlation keeps more in the mean), the standard error of a sum of `Σ(K − 1)` products
    // of deviations of variance `S₀/Σ(K − 1)` each: few samples fall back towards the bound.
    let pairs: f64 = holds.iter().map(|h| (h.samples - 1) as f64).sum();
    let s1 = s1 + LAG_ONE_SAFETY_SE * s0 / pairs.sqrt();
    let steps = ((PHI_RANGE.1 - PHI_RANGE.0) / PHI_STEP).round() as usize;
    let mut best: Option<(f64, f64)> = None;
    for i in 0..=steps {
        let phi = PHI_RANGE.0 + i as f64 * PHI_STEP;
        let (mut a0, mut a1) = (0.0, 0.0);
        for h in &holds {
            let m = ar1_moments(phi, h.samples);
            a0 += m.trace;
            a1 += m.lag_one;
        }
        if a0 <= 0.0 {
            continue;
        }
        let tau2 = (s0 - n0) / a0;
        let miss = (s1 - n1 - tau2 * a1).abs();
        if best.is_none_or(|(_, b)| miss < b) {
            best = Some((phi, miss));
        }
    }
    best.map(|(phi, _)| phi)
}

/// The share of the within-hold tremor variance (the scatter beyond the noise, `(n − 1)`
/// denominator, as [`super::ml::MeasuredTremor`] pools it) that a mean of `k` samples keeps,
/// at lag-one correlation `phi`: `Var(ȳ) / E[s² − σ²] = (1ᵀR1/K²)·(K − 1)/tr(PRP)`. `1/K` for
/// independent samples; clamped to `[1/K, 1]`: never below what independent samples give, and
/// at most the bound. Above one (`φ = 0.8` at `K = 6` gives two) the mean strays from the
/// process's mean by more than the samples scatter within the hold: a swing slower than the
/// hold, which both sensors sample over the same hold, so its bulk is common to the two means
/// and cancels in their difference (what the disagreement is); the ceiling keeps the bound the
/// code used before the correlation was measured.
pub(crate) fn mean_share(phi: f64, k: usize) -> f64 {
    if k < 2 {
        return 1.0;
    }
    let kf = k as f64;
    let m = ar1_moments(phi.clamp(PHI_RANGE.0, PHI_RANGE.1), k);
    let share = if m.trace > 0.0 {
        m.sum_r / (kf * kf) * (kf - 1.0) / m.trace
    } else {
        1.0
    };
    if share.is_finite() {
        share.clamp(1.0 / kf, 1.0)
    } else {
        1.0
    }
}

/// The lag-one correlation a sensor sampling every `period_s` sees of a tremor another sensor
/// measured at `phi` every `other_period_s`, under the first-order model in continuous time
/// (`ρ(Δt) = e^{−Δt/T}`): `phi^(period/other)`. Only from a faster sensor to a slower one with
/// `phi > 0`: a single sinusoid's correlation at twice the lag is `2ρ² − 1 ≤ ρ²`, so the
/// mapping overstates it there (the safe side), while the other way it would understate it.
pub(crate) fn mapped_lag_one(phi: f64, other_period_s: f64, period_s: f64) -> Option<f64> {
    (phi > 0.0 && other_period_s > 0.0 && period_s >= other_period_s && period_s.is_finite())
        .then(|| phi.powf(period_s / other_period_s))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solve::synth::SynthRng;

    /// The moments against a brute-force `tr(A·P·R·P)` with the matrices built out.
    #[test]
    fn moments_match_the_matrices() {
        for &k in &[3usize, 5, 8] {
            for &phi in &[-0.7, 0.0, 0.4, 0.9] {
                let r = nalgebra::DMatrix::from_fn(k, k, |i, j| {
                    f64::powi(phi, (i as i32 - j as i32).abs())
                });
                let p = nalgebra::DMatrix::identity(k, k)
                    - nalgebra::DMatrix::from_element(k, k, 1.0 / k as f64);
                let prp = &p * &r * &p;
                let lag: f64 = (0..k - 1).map(|i| prp[(i, i + 1)]).sum();
                let m = ar1_moments(phi, k);
                assert!((m.sum_r - r.sum()).abs() < 1e-9, "k {k} phi {phi}");
                assert!((m.trace - prp.trace()).abs() < 1e-9, "k {k} phi {phi}");
                assert!((m.lag_one - lag).abs() < 1e-9, "k {k} phi {phi}");
            }
        }
    }

    /// Samples of an AR(1) tremor plus white noise, many holds of a few samples, over seeds: the
    /// fitted φ is near the truth, and the share it gives against the mean's variance measured
    /// over the holds (the truth: the tremor's mean about its process mean).
    #[test]
    fn fits_an_ar1_tremor_and_its_mean_share() {
        for (seed, &phi) in [0.0, 0.5, 0.8, -0.5].iter().enumerate() {
            let mut rng = SynthRng::new(100 + seed as u64);
            let (k, holds, tau, sigma) = (6usize, 400usize, 1.0, 0.5);
            let mut moments = Vec::new();
            let mut mean_sq = 0.0;
            let mut excess = 0.0;
            for _ in 0..holds {
                let mut y = rng.normal() * tau;
                let mut xs = Vec::new();
                let mut ys = Vec::new();
                for i in 0..k {
                    if i > 0 {
                        y = phi * y + (1.0 - phi * phi).sqrt() * tau * rng.normal();
                    }
                    ys.push(y);
                    xs.push(y + sigma * rng.normal());
                }
                let mean = xs.iter().sum::<f64>() / k as f64;
                let s0: f64 = xs.iter().map(|x| (x - mean).powi(2)).sum();
                let s1: f64 = xs.windows(2).map(|w| (w[0] - mean) * (w[1] - mean)).sum();
                moments.push(HoldMoments {
                    samples: k,
                    sum_squares: s0,
                    lag_one_sum: s1,
                    noise_variance: sigma * sigma,
                });
                mean_sq += (ys.iter().sum::<f64>() / k as f64).powi(2);
                excess += s0 / (k - 1) as f64 - sigma * sigma;
            }
            let fitted = fit_lag_one(&moments).unwrap();
            assert!((fitted - phi).abs() < 0.12, "phi {phi}: fitted {fitted}");
            // The share is floored at 1/K and capped at the bound (see `mean_share`).
            let truth = (mean_sq / excess).clamp(1.0 / k as f64, 1.0);
            let share = mean_share(fitted, k);
            assert!(
                (share - truth).abs() < 0.25 * truth,
                "phi {phi}: share {share}, measured {truth}"
            );
        }
    }

    /// Independent samples keep 1/K; one slow swing keeps (nearly) all; a sinusoid aliased to a
    /// slow swing keeps less than the first-order model with its lag-one correlation says.
    #[test]
    fn share_limits_and_the_sinusoid() {
        assert!((mean_share(0.0, 5) - 0.2).abs() < 1e-12);
        assert!(mean_share(0.995, 5) > 0.95);
        assert_eq!(mean_share(-0.8, 5), 0.2);
        // A sinusoid at 1 Hz alias sampled at 10 Hz, random phase, K = 6: its mean's variance
        // over its within-hold excess, by quadrature over the phase.
        let (k, theta) = (6usize, std::f64::consts::TAU * 0.1);
        let (mut mean_sq, mut within) = (0.0, 0.0);
        for p in 0..3600 {
            let ph = p as f64 / 3600.0 * std::f64::consts::TAU;
            let ys: Vec<f64> = (0..k)
                .map(|i| std::f64::consts::SQRT_2 * (theta * i as f64 + ph).sin())
                .collect();
            let m = ys.iter().sum::<f64>() / k as f64;
            mean_sq += m * m;
            within += ys.iter().map(|y| (y - m).powi(2)).sum::<f64>() / (k - 1) as f64;
        }
        let truth = mean_sq / within;
        assert!(mean_share(theta.cos(), k) >= truth, "{truth}");
    }

    #[test]
    fn maps_only_from_faster_to_slower() {
        assert!((mapped_lag_one(0.81, 0.1, 0.2).unwrap() - 0.6561).abs() < 1e-12);
        assert_eq!(mapped_lag_one(0.81, 0.2, 0.1), None);
        assert_eq!(mapped_lag_one(-0.3, 0.1, 0.2), None);
    }
}
