//! Estimator tests against synthetic truth over many seeds.

use super::bench::{accuracy_table, run_trial, summarise};
use super::synth::{PinholeCamera, SceneConfig};

const SEEDS: u64 = 20;

#[test]
fn ml_reaches_the_bound_and_reports_a_consistent_covariance() {
    let cam = PinholeCamera::default_automotive();
    let cfg = SceneConfig::a3_default();
    let trials: Vec<_> = (0..SEEDS)
        .map(|s| run_trial(&cfg, &cam, 1000 + s).unwrap())
        .collect();
    println!("{}", accuracy_table(&trials));
    let ml = summarise(&trials, |t| &t.ml);
    assert!(ml.rotation_ratio_to_bound <= 1.2, "{ml:?}");
    assert!(ml.translation_ratio_to_bound <= 1.2, "{ml:?}");
    assert!((0.5..=2.0).contains(&ml.mean_nees_per_dof), "{ml:?}");
}
