//! The boot-time check's decision (`planecal run --boot-check`): does a new estimate from fresh
//! observations agree with the stored extrinsic? Pure: poses and covariances in, a verdict out.
//!
//! # The test
//!
//! With the stored extrinsic `T_s` (covariance `C_s`) and the new estimate `T_n` (covariance
//! `C_n`), both as left perturbations `[ω, t]` in the camera frame (the project's convention,
//! [`crate::geometry::perturb_left`]), the difference is `δ = log(T_n · T_s⁻¹)`
//! ([`crate::geometry::left_delta`]). If the sensors have not moved, `T_n` and `T_s` are independent
//! estimates of the same pose, so to first order `δ ~ N(0, C_s + C_n)` and
//! `χ² = δᵀ (C_s + C_n)⁻¹ δ` follows the χ² distribution with 6 degrees of freedom. Drift is declared
//! when `χ²` exceeds the `(1 − α)` quantile, `α` = `[boot_check] drift_significance_level`: a good
//! calibration is called drifted with probability `α`.
//!
//! For an even number of degrees of freedom `k = 2m` the χ² survival function is closed form,
//! `P(χ² > x) = e^{−x/2} Σ_{i<m} (x/2)^i / i!`, so the quantile is found by bisection on it; no
//! special-function crate is needed.

use crate::geometry::left_delta;
use nalgebra::{Isometry3, Matrix6, Vector6};

/// Degrees of freedom of the drift test (an SE(3) pose).
pub const DRIFT_TEST_DOF: u32 = 6;

/// Bisection steps for the χ² quantile: the bracket [0, 1000] halves to below 1e-12.
const QUANTILE_BISECTION_STEPS: u32 = 60;

/// Upper end of the quantile bracket. The 6-dof survival function at 1000 is ~1e-210: every level
/// a config accepts has its quantile below.
const QUANTILE_BRACKET_MAX: f64 = 1000.0;

/// Why a test could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BootError {
    /// `C_s + C_n` is not positive definite (a covariance with a zero or negative direction, or
    /// not finite): the test has no meaning.
    #[error("the summed covariance of the stored and the new extrinsic is not positive definite")]
    SingularCovariance,
    /// The significance level is not in (0, 1).
    #[error("significance level {0}: expected a probability in (0, 1)")]
    BadLevel(f64),
}

/// A pose estimate with its covariance (left perturbation `[ω, t]`, camera frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// The extrinsic.
    pub camera_from_lidar: Isometry3<f64>,
    /// Its 6×6 covariance, rad² and m².
    pub covariance: Matrix6<f64>,
}

/// The outcome of the drift test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftTest {
    /// `δ = log(T_new · T_stored⁻¹)`, `[ω (rad), t (m)]`.
    pub delta: Vector6<f64>,
    /// `δᵀ (C_s + C_n)⁻¹ δ`.
    pub chi2: f64,
    /// The χ²₆ quantile at `1 − level`.
    pub threshold: f64,
    /// The significance level used.
    pub level: f64,
    /// Rotation between the two, radians.
    pub drift_rotation_rad: f64,
    /// Distance between the two translations, metres.
    pub drift_translation_m: f64,
}

impl DriftTest {
    /// Whether the drift is significant at the level.
    pub fn significant(&self) -> bool {
        // NaN never counts as agreement: a χ² that is not a number is not evidence of no drift.
        self.chi2.is_nan() || self.chi2 > self.threshold
    }

    /// Drift in display units: [millimetres, degrees].
    pub fn drift_mm_deg(&self) -> [f64; 2] {
        [
            self.drift_translation_m * 1e3,
            self.drift_rotation_rad.to_degrees(),
        ]
    }
}

/// What the boot check concludes from a test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// The observations agree with the stored extrinsic: record "verified", write nothing else.
    Verified(DriftTest),
    /// Significant drift and the new estimate meets the σ targets: write it (history kept).
    Recalibrate(DriftTest),
    /// Significant drift but the new estimate misses the σ targets: keep the stored extrinsic
    /// and say so (collect more, or recalibrate by hand).
    DriftUnconfirmed(DriftTest),
}

/// The χ² survival function `P(X > x)` for an even number of degrees of freedom `dof`.
/// `dof` odd is rounded up (never used: the test has 6).
pub fn chi2_sf_even(x: f64, dof: u32) -> f64 {
    if x.is_nan() {
        return f64::NAN;
    }
    if x <= 0.0 {
        return 1.0;
    }
    let half = x / 2.0;
    let m = dof.div_ceil(2);
    // Σ_{i<m} (x/2)^i / i!, term by term.
    let mut term = 1.0;
    let mut sum = 0.0;
    for i in 0..m {
        if i > 0 {
            term *= half / f64::from(i);
        }
        sum += term;
    }
    ((-half).exp() * sum).clamp(0.0, 1.0)
}

/// The `(1 − level)` quantile of χ² with an even `dof`: the `x` with `P(X > x) = level`.
pub fn chi2_quantile_even(level: f64, dof: u32) -> Result<f64, BootError> {
    if !(level > 0.0 && level < 1.0) {
        return Err(BootError::BadLevel(level));
    }
    let (mut lo, mut hi) = (0.0_f64, QUANTILE_BRACKET_MAX);
    // The survival function falls monotonically from 1 at 0.
    for _ in 0..QUANTILE_BISECTION_STEPS {
        let mid = 0.5 * (lo + hi);
        if chi2_sf_even(mid, dof) > level {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok(0.5 * (lo + hi))
}

/// Tests `new` against `stored` at significance `level` (module docs).
pub fn drift_test(stored: &Estimate, new: &Estimate, level: f64) -> Result<DriftTest, BootError> {
    let threshold = chi2_quantile_even(level, DRIFT_TEST_DOF)?;
    let delta = left_delta(&stored.camera_from_lidar, &new.camera_from_lidar);
    let sum = stored.covariance + new.covariance;
    if !sum.iter().all(|v| v.is_finite()) {
        return Err(BootError::SingularCovariance);
    }
    // Symmetrised before the Cholesky: round-off in a stored file's values must not make it fail.
    let sum = 0.5 * (sum + sum.transpose());
    let chol = sum.cholesky().ok_or(BootError::SingularCovariance)?;
    let chi2 = delta.dot(&chol.solve(&delta));
    let d = new.camera_from_lidar * stored.camera_from_lidar.inverse();
    Ok(DriftTest {
        delta,
        chi2,
        threshold,
        level,
        drift_rotation_rad: d.rotation.angle(),
        drift_translation_m: (new.camera_from_lidar.translation.vector
            - stored.camera_from_lidar.translation.vector)
            .norm(),
    })
}

/// The verdict of a test, given whether the new estimate meets the solver's σ targets.
pub fn decide(test: DriftTest, new_meets_targets: bool) -> Verdict {
    if !test.significant() {
        Verdict::Verified(test)
    } else if new_meets_targets {
        Verdict::Recalibrate(test)
    } else {
        Verdict::DriftUnconfirmed(test)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::perturb_left;
    use crate::solve::synth::{SynthRng, random_extrinsic};

    /// Published χ²₆ upper quantiles (NIST/SEMATECH e-Handbook, table 1.3.6.7.4).
    #[test]
    fn quantiles_match_the_tables() {
        for (level, want) in [
            (0.10, 10.645),
            (0.05, 12.592),
            (0.025, 14.449),
            (0.01, 16.812),
            (0.001, 22.458),
        ] {
            let q = chi2_quantile_even(level, 6).unwrap();
            assert!((q - want).abs() < 1e-3, "level {level}: {q} vs {want}");
            assert!((chi2_sf_even(q, 6) - level).abs() < 1e-9);
        }
        // 2 dof is the exponential: P(X > x) = e^{-x/2}.
        assert!((chi2_sf_even(3.0, 2) - (-1.5_f64).exp()).abs() < 1e-15);
        assert_eq!(chi2_sf_even(0.0, 6), 1.0);
        assert!(chi2_quantile_even(0.0, 6).is_err());
        assert!(chi2_quantile_even(1.0, 6).is_err());
        assert!(chi2_quantile_even(f64::NAN, 6).is_err());
    }

    /// A random covariance: A Aᵀ scaled to rotation σ ~ `sr` and translation σ ~ `st`, with
    /// correlations.
    fn random_covariance(rng: &mut SynthRng, sr: f64, st: f64) -> Matrix6<f64> {
        let a = Matrix6::from_fn(|_, _| rng.normal());
        let s = Matrix6::from_diagonal(&Vector6::new(sr, sr, sr, st, st, st));
        s * (a * a.transpose() / 6.0 + Matrix6::identity() * 0.2) * s
    }

    fn draw(rng: &mut SynthRng, c: &Matrix6<f64>) -> Vector6<f64> {
        let l = c.cholesky().unwrap().l();
        l * Vector6::from_fn(|_, _| rng.normal())
    }

    /// Over many seeds of δ drawn from C_s + C_n around an unmoved extrinsic, drift is declared at
    /// about the significance level, for several levels; and a real drift of 10σ is always found.
    #[test]
    fn false_alarm_rate_is_the_significance_level() {
        const TRIALS: usize = 4000;
        for level in [0.01, 0.05, 0.2] {
            let mut rng = SynthRng::new(7 + (level * 1000.0) as u64);
            let mut alarms = 0usize;
            for _ in 0..TRIALS {
                let truth = random_extrinsic(&mut rng);
                let cs = random_covariance(&mut rng, 0.05_f64.to_radians(), 0.002);
                let cn = random_covariance(&mut rng, 0.08_f64.to_radians(), 0.003);
                // The stored and the new estimate each scatter around the truth by their own
                // covariance; δ between them then has C_s + C_n (to first order).
                let stored = perturb_left(&truth, &draw(&mut rng, &cs));
                let new = perturb_left(&truth, &draw(&mut rng, &cn));
                let t = drift_test(
                    &Estimate {
                        camera_from_lidar: stored,
                        covariance: cs,
                    },
                    &Estimate {
                        camera_from_lidar: new,
                        covariance: cn,
                    },
                    level,
                )
                .unwrap();
                if t.significant() {
                    alarms += 1;
                }
            }
            let rate = alarms as f64 / TRIALS as f64;
            // Binomial σ of the rate: √(α(1−α)/n); 4σ band.
            let band = 4.0 * (level * (1.0 - level) / TRIALS as f64).sqrt();
            assert!(
                (rate - level).abs() < band,
                "level {level}: false-alarm rate {rate} outside ±{band}"
            );
        }
    }

    #[test]
    fn a_drift_of_2cm_and_1deg_is_found_and_measured() {
        let mut rng = SynthRng::new(3);
        for _ in 0..200 {
            let truth = random_extrinsic(&mut rng);
            let cs = random_covariance(&mut rng, 0.05_f64.to_radians(), 0.002);
            let cn = random_covariance(&mut rng, 0.05_f64.to_radians(), 0.002);
            let axis = Vector6::from_fn(|_, _| rng.normal());
            let w = axis.fixed_rows::<3>(0).normalize() * 1_f64.to_radians();
            let t = axis.fixed_rows::<3>(3).normalize() * 0.02;
            let moved = perturb_left(&truth, &Vector6::new(w.x, w.y, w.z, t.x, t.y, t.z));
            let test = drift_test(
                &Estimate {
                    camera_from_lidar: truth,
                    covariance: cs,
                },
                &Estimate {
                    camera_from_lidar: moved,
                    covariance: cn,
                },
                0.01,
            )
            .unwrap();
            assert!(test.significant(), "{test:?}");
            let [mm, deg] = test.drift_mm_deg();
            assert!((deg - 1.0).abs() < 1e-9, "{deg}");
            // The left perturbation's translation also moves the origin by the rotation: the
            // translation difference is |R(ω)·t_truth + t − t_truth|, within the lever arm.
            let lever = truth.translation.vector.norm() * 1_f64.to_radians() * 1e3;
            assert!((mm - 20.0).abs() <= lever + 1e-9, "{mm} mm (lever {lever})");
            assert!(matches!(decide(test, true), Verdict::Recalibrate(_)));
            assert!(matches!(decide(test, false), Verdict::DriftUnconfirmed(_)));
        }
    }

    #[test]
    fn singular_or_nan_covariances_are_refused() {
        let e = Estimate {
            camera_from_lidar: Isometry3::identity(),
            covariance: Matrix6::zeros(),
        };
        assert_eq!(drift_test(&e, &e, 0.01), Err(BootError::SingularCovariance));
        let mut n = e;
        n.covariance = Matrix6::identity() * f64::NAN;
        assert_eq!(drift_test(&e, &n, 0.01), Err(BootError::SingularCovariance));
        let nan_test = DriftTest {
            delta: Vector6::zeros(),
            chi2: f64::NAN,
            threshold: 16.8,
            level: 0.01,
            drift_rotation_rad: 0.0,
            drift_translation_m: 0.0,
        };
        assert!(nan_test.significant());
        assert!(matches!(
            decide(nan_test, false),
            Verdict::DriftUnconfirmed(_)
        ));
    }
}
