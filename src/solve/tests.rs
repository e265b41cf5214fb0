//! Estimator tests against synthetic truth over many seeds.

use super::bench::{accuracy_table, run_trial, summarise};
use super::bound::cramer_rao_bound;
use super::closed_form::closed_form;
use super::coverage::{Coverage, CoverageConfig, Decision, QuarantineReason, StopStatus};
use super::ml::{MlConfig, solve_ml};
use super::synth::{PinholeCamera, Scene, SceneConfig, SynthRng, random_extrinsic, simulate};
use super::{Axis, SolveError, Targets, WeakDirection};
use crate::geometry::left_delta;
use std::collections::HashSet;

const SEEDS: u64 = 20;

fn scene(cfg: &SceneConfig, seed: u64) -> Scene {
    let cam = PinholeCamera::default_automotive();
    let mut rng = SynthRng::new(seed);
    let truth = random_extrinsic(&mut rng);
    simulate(cfg, &cam, &truth, &mut rng).unwrap()
}

#[test]
fn ml_reaches_the_bound_and_reports_a_consistent_covariance() {
    let cam = PinholeCamera::default_automotive();
    let cfg = SceneConfig::a3_default();
    let trials: Vec<_> = (0..SEEDS)
        .map(|s| run_trial(&cfg, &cam, 1000 + s).unwrap())
        .collect();
    println!("{}", accuracy_table(&trials));
    let ml = summarise(&trials, |t| &t.ml);
    let base = summarise(&trials, |t| &t.baseline);
    // Efficiency: the ML error is at the Cramér–Rao bound.
    assert!(ml.rotation_ratio_to_bound <= 1.2, "{ml:?}");
    assert!(ml.translation_ratio_to_bound <= 1.2, "{ml:?}");
    // Consistency: the reported covariance is neither optimistic nor pessimistic by 2×.
    assert!((0.5..=2.0).contains(&ml.mean_nees_per_dof), "{ml:?}");
    // Side by side: the ML default beats the published plane-to-plane method, and the baseline's
    // own (sandwich) covariance is honest about it.
    assert!(
        ml.rotation_ratio_to_bound < base.rotation_ratio_to_bound,
        "{ml:?} {base:?}"
    );
    assert!(
        ml.translation_ratio_to_bound < base.translation_ratio_to_bound,
        "{ml:?} {base:?}"
    );
    assert!((0.5..=2.0).contains(&base.mean_nees_per_dof), "{base:?}");
}

#[test]
fn closed_form_is_exact_without_noise() {
    let cfg = SceneConfig {
        sigma_px: 0.0,
        sigma_range_m: 0.0,
        ..SceneConfig::a3_default()
    };
    for seed in 0..5 {
        let s = scene(&cfg, seed);
        let est = closed_form(&s.observations).unwrap();
        let e = left_delta(&s.camera_from_lidar, &est);
        assert!(e.norm() < 1e-9, "seed {seed}: {e}");
    }
}

#[test]
fn bound_matches_the_spread_of_an_efficient_estimator_on_one_scene() {
    // One scene, the noise redrawn: the sample covariance of the ML estimate against the bound
    // (the bound is a property of the scene, so this is its most direct check).
    let cam = PinholeCamera::default_automotive();
    let cfg = SceneConfig {
        poses: 6,
        ..SceneConfig::a3_default()
    };
    let base = scene(&cfg, 77);
    let bound = cramer_rao_bound(
        &cam,
        &cfg.board,
        &base.observations,
        &base.camera_from_lidar,
        &base.camera_from_board,
        cfg.sigma_px,
        cfg.sigma_range_m,
        // Re-noising keeps each border return where it is (its error is the border's place in
        // the scan grid, fixed by the poses): planes only, whose noise is redrawn.
        false,
    )
    .unwrap();
    let planes_only = MlConfig {
        board_edges: false,
        ..MlConfig::default()
    };
    let (mut sum_sq, mut n) = (nalgebra::Vector6::zeros(), 0.0);
    for seed in 0..SEEDS {
        // Same poses (same rng stream for poses is not reproducible with fresh noise), so re-noise
        // the stored observations directly.
        let mut rng = SynthRng::new(5000 + seed);
        let mut obs = base.observations.clone();
        for (o, pose) in obs.iter_mut().zip(&base.camera_from_board) {
            for c in &mut o.corners {
                let x = cfg.board.corner(c.index[0] as usize, c.index[1] as usize);
                let uv = nalgebra::Vector2::new(0.0, 0.0)
                    + crate::camera::Projection::project(&cam, &(pose * x).coords).unwrap();
                c.pixel = uv + nalgebra::Vector2::new(rng.normal(), rng.normal()) * cfg.sigma_px;
            }
            for p in &mut o.lidar_points {
                let res = super::model::range_residual(&base.camera_from_lidar, pose, p).unwrap();
                let true_range = p.range_m - res.residual_m;
                p.range_m = true_range + rng.normal() * cfg.sigma_range_m;
                p.p_in_lidar = p.beam_origin_in_lidar + p.beam_direction_in_lidar * p.range_m;
            }
            let (b, cov) =
                super::model::refine_board_pose(&cam, &cfg.board, &o.corners, cfg.sigma_px, pose)
                    .unwrap();
            o.camera_from_board = b;
            o.camera_from_board_covariance = cov;
            o.lidar_plane =
                super::plane::fit_lidar_plane(&o.lidar_points, cfg.sigma_range_m).unwrap();
        }
        let start = closed_form(&obs).unwrap();
        let ml = solve_ml(&cam, &cfg.board, &obs, &start, &planes_only).unwrap();
        let e = left_delta(&base.camera_from_lidar, &ml.camera_from_lidar);
        sum_sq += e.component_mul(&e);
        n += 1.0;
    }
    let rms = (sum_sq / n).map(f64::sqrt);
    let sigma = bound.covariance.diagonal().map(f64::sqrt);
    // Per axis, 20 draws: the sample RMS is within ±35 % of σ with probability > 99 %; an
    // efficient estimator may not beat the bound by more than that, nor exceed 1.2× + that.
    for k in 0..6 {
        let ratio = rms[k] / sigma[k];
        assert!(
            (0.6..=1.5).contains(&ratio),
            "axis {k}: rms {} bound {} ratio {ratio}",
            rms[k],
            sigma[k]
        );
    }
}

fn axes(weak: &[WeakDirection]) -> HashSet<Axis> {
    weak.iter().map(|w| w.axis).collect()
}

/// Translation components of a weak direction in the direction's own (scaled) units.
fn translation_part(w: &WeakDirection) -> nalgebra::Vector3<f64> {
    w.direction_scaled.fixed_rows::<3>(3).into_owned()
}

/// The scene without its border returns: the planes' own geometry, for the tests of what the
/// planes leave weak (the border returns pin the in-plane translation and the rotation about
/// the board normal of every hold, see `board_edges_reach_their_bound_with_an_inflated_outline`).
fn planes_only(mut s: Scene) -> Scene {
    for o in &mut s.observations {
        o.lidar_edge_points.clear();
    }
    s
}

#[test]
fn frontal_boards_are_refused_naming_rotation_about_the_optical_axis_and_lateral_translation() {
    let cam = PinholeCamera::default_automotive();
    let cfg = SceneConfig {
        max_tilt_about_board_x_rad: 0.0,
        max_tilt_about_board_y_rad: 0.0,
        ..SceneConfig::a3_default()
    };
    for seed in 0..5 {
        let s = planes_only(scene(&cfg, 300 + seed));
        let Err(SolveError::Degenerate { weak }) = closed_form(&s.observations) else {
            panic!("closed form accepted frontal boards");
        };
        let a = axes(&weak);
        assert!(a.contains(&Axis::RotationZ), "{a:?}");
        // The free translation is in the image plane (x, y), not along the optical axis.
        for w in weak.iter().filter(|w| w.axis != Axis::RotationZ) {
            assert!(translation_part(w).z.abs() < 0.2, "{w:?}");
        }
        // ML from the truth itself either refuses or reports those directions as far above
        // target; the stop rule refuses the set naming them.
        let weak: Vec<WeakDirection> = match solve_ml(
            &cam,
            &cfg.board,
            &s.observations,
            &s.camera_from_lidar,
            &MlConfig::default(),
        ) {
            Err(SolveError::Degenerate { weak }) => weak,
            Ok(sol) => super::weak_directions(&sol.information, &Targets::default()),
            Err(e) => panic!("{e}"),
        }
        .into_iter()
        .filter(|w| w.sigma_over_target > 10.0)
        .collect();
        let a = axes(&weak);
        assert!(a.contains(&Axis::RotationZ), "{a:?}");
        assert!(
            a.contains(&Axis::TranslationX) || a.contains(&Axis::TranslationY),
            "{a:?}"
        );
        assert!(!a.contains(&Axis::TranslationZ), "{a:?}");
        let (cov, _) = coverage_of(&s, Targets::default());
        let StopStatus::NotYet { weak, .. } = cov.stop() else {
            panic!("stop rule met by frontal boards");
        };
        let a = axes(&weak);
        assert!(a.contains(&Axis::RotationZ), "{a:?}");
        assert!(
            a.contains(&Axis::TranslationX) || a.contains(&Axis::TranslationY),
            "{a:?}"
        );
        assert!(
            cov.guidance(&cam).starts_with("Tilt the board"),
            "{}",
            cov.guidance(&cam)
        );
    }
}

fn coverage_of(s: &Scene, targets: Targets) -> (Coverage, Vec<Decision>) {
    let cam = PinholeCamera::default_automotive();
    let board = super::synth::a3_board();
    let mut cov = Coverage::new(
        CoverageConfig {
            targets,
            ..CoverageConfig::default()
        },
        Some(s.camera_from_lidar),
    );
    let decisions = s
        .observations
        .iter()
        .map(|o| cov.consider(&cam, &board, o.clone()))
        .collect();
    (cov, decisions)
}

#[test]
fn one_tilt_axis_leaves_the_matching_translation_free_and_guidance_names_the_other_tilt() {
    let cam = PinholeCamera::default_automotive();
    // Tilted only about the board's vertical axis: normals in the camera's x–z plane, nothing on
    // camera y, so translation along y is free; the cure is a tilt about the horizontal axis.
    let vertical_only = SceneConfig {
        max_tilt_about_board_x_rad: 0.0,
        max_roll_rad: 0.0,
        ..SceneConfig::a3_default()
    };
    let horizontal_only = SceneConfig {
        max_tilt_about_board_y_rad: 0.0,
        max_roll_rad: 0.0,
        ..SceneConfig::a3_default()
    };
    for seed in 0..4 {
        for (cfg, free, cure) in [
            (&vertical_only, Axis::TranslationY, "horizontal axis"),
            (&horizontal_only, Axis::TranslationX, "vertical axis"),
        ] {
            let s = planes_only(scene(cfg, 400 + seed));
            let Err(SolveError::Degenerate { weak }) = closed_form(&s.observations) else {
                panic!("closed form accepted a single tilt axis");
            };
            assert_eq!(axes(&weak), HashSet::from([free]), "{weak:?}");
            let (cov, _) = coverage_of(&s, Targets::default());
            let StopStatus::NotYet { weak, .. } = cov.stop() else {
                panic!("stop rule met with a free direction");
            };
            assert_eq!(weak.first().map(|w| w.axis), Some(free), "{weak:?}");
            let sentence = cov.guidance(&cam);
            assert!(
                sentence.contains(cure) && sentence.contains("closer"),
                "{sentence}"
            );
        }
    }
}

#[test]
fn following_the_guidance_constrains_the_weak_axis() {
    // A set tilted only about the vertical axis, then one more hold: tilted about the horizontal
    // axis (what the guidance asks) or about the vertical axis again (what it does not).
    let vertical_only = SceneConfig {
        max_tilt_about_board_x_rad: 0.0,
        max_roll_rad: 0.0,
        ..SceneConfig::a3_default()
    };
    let one = |cfg: SceneConfig, truth, seed| {
        let cam = PinholeCamera::default_automotive();
        let mut rng = SynthRng::new(seed);
        simulate(&SceneConfig { poses: 1, ..cfg }, &cam, &truth, &mut rng).unwrap()
    };
    for seed in 0..4 {
        let s = scene(&vertical_only, 500 + seed);
        let follow = one(
            SceneConfig {
                max_tilt_about_board_y_rad: 0.0,
                max_tilt_about_board_x_rad: 40_f64.to_radians(),
                ..vertical_only.clone()
            },
            s.camera_from_lidar,
            900 + seed,
        );
        let against = one(vertical_only.clone(), s.camera_from_lidar, 900 + seed);
        let sigma_y = |extra: &Scene| {
            let mut all = s.clone();
            all.observations.extend(extra.observations.iter().cloned());
            let all = planes_only(all);
            let (cov, _) = coverage_of(&all, Targets::default());
            cov.predicted_covariance()
                .map_or(f64::INFINITY, |c| c[(4, 4)].sqrt())
        };
        let (f, a) = (sigma_y(&follow), sigma_y(&against));
        assert!(f < 0.1 * a, "σ_y following {f} vs against {a}");
    }
}

/// Loose targets so the stop rule is met within a short stream; the rule itself is what the
/// coverage tests test.
fn loose_targets() -> Targets {
    Targets {
        sigma_rotation_rad: 0.15_f64.to_radians(),
        sigma_translation_m: 0.005,
    }
}

/// The ML solve of the set's accepted observations: its error is within 3.5σ of its covariance.
fn assert_accepted_set_solves_within_its_covariance(
    cam: &PinholeCamera,
    board: &crate::board::Board,
    cov: &Coverage,
    s: &Scene,
    seed: u64,
) {
    let accepted: Vec<_> = cov.accepted().into_iter().cloned().collect();
    let start = closed_form(&accepted).unwrap();
    let ml = solve_ml(cam, board, &accepted, &start, &MlConfig::default()).unwrap();
    let e = left_delta(&s.camera_from_lidar, &ml.camera_from_lidar);
    for k in 0..6 {
        assert!(
            e[k].abs() < 3.5 * ml.covariance[(k, k)].sqrt(),
            "seed {seed} axis {k}: {e}"
        );
    }
}

#[test]
fn coverage_accepts_informative_holds_quarantines_duplicates_and_stops_on_target() {
    let cam = PinholeCamera::default_automotive();
    let board = super::synth::a3_board();
    let targets = loose_targets();
    for seed in 0..3 {
        let s = scene(
            &SceneConfig {
                poses: 30,
                ..SceneConfig::a3_default()
            },
            600 + seed,
        );
        let mut cov = Coverage::new(
            CoverageConfig {
                targets,
                ..CoverageConfig::default()
            },
            None,
        );
        let mut ready_at = None;
        for (i, o) in s.observations.iter().enumerate() {
            let d = cov.consider(&cam, &board, o.clone());
            if i == 4 {
                // The same hold again adds nothing new: quarantined as a duplicate.
                let again = cov.consider(&cam, &board, o.clone());
                assert!(
                    matches!(
                        again,
                        Decision::Quarantined(QuarantineReason::NearDuplicate { .. })
                    ),
                    "{again:?}"
                );
            }
            assert!(
                !matches!(
                    d,
                    Decision::Quarantined(QuarantineReason::PlaneMismatch { .. })
                ),
                "{d:?}"
            );
            if cov.stop() == StopStatus::Ready {
                ready_at = Some(i);
                break;
            }
        }
        let i = ready_at.unwrap_or_else(|| panic!("seed {seed}: never ready"));
        let pred = cov.predicted_covariance().unwrap();
        for k in 0..6 {
            let target = if k < 3 {
                targets.sigma_rotation_rad
            } else {
                targets.sigma_translation_m
            };
            assert!(pred[(k, k)].sqrt() <= target, "seed {seed} axis {k}");
        }
        assert!(cov.separated_normals() >= 3);
        assert_accepted_set_solves_within_its_covariance(&cam, &board, &cov, &s, seed);
        assert!(i < 29);
    }
}

#[test]
fn gross_lidar_outliers_do_not_move_the_ml_estimate() {
    let cam = PinholeCamera::default_automotive();
    let cfg = SceneConfig {
        outlier_fraction: 0.05,
        ..SceneConfig::a3_default()
    };
    let trials: Vec<_> = (0..SEEDS)
        .map(|s| run_trial(&cfg, &cam, 2000 + s).unwrap())
        .collect();
    let ml = summarise(&trials, |t| &t.ml);
    println!("{ml:?}");
    // 5 % of the returns are 0.2–1 m long; the bound is that of the clean returns (slightly
    // optimistic: the outliers carry no information), so allow a little above 1.2.
    assert!(ml.rotation_ratio_to_bound <= 1.3, "{ml:?}");
    assert!(ml.translation_ratio_to_bound <= 1.3, "{ml:?}");
    assert!((0.5..=2.0).contains(&ml.mean_nees_per_dof), "{ml:?}");
}

#[test]
fn noise_scales_are_re_estimated_when_the_nominal_ones_are_wrong() {
    let cam = PinholeCamera::default_automotive();
    let cfg = SceneConfig {
        sigma_px: 0.5,
        sigma_range_m: 0.01,
        ..SceneConfig::a3_default()
    };
    let mut nees = 0.0;
    for seed in 0..SEEDS {
        let mut s = scene(&cfg, 3000 + seed);
        // The detector under-reports the pixel noise and over-reports the range noise.
        for o in &mut s.observations {
            o.sigma_px = 0.2;
            o.sigma_range_m = 0.02;
        }
        let start = closed_form(&s.observations).unwrap();
        let ml = solve_ml(
            &cam,
            &cfg.board,
            &s.observations,
            &start,
            &MlConfig::default(),
        )
        .unwrap();
        assert!(
            (ml.camera_noise_factor / 2.5 - 1.0).abs() < 0.1,
            "{}",
            ml.camera_noise_factor
        );
        assert!(
            !ml.noise_consistent(),
            "a 2.5× understated pixel noise must be flagged"
        );
        assert!(
            (ml.lidar_noise_factor / 0.5 - 1.0).abs() < 0.1,
            "{}",
            ml.lidar_noise_factor
        );
        let e = left_delta(&s.camera_from_lidar, &ml.camera_from_lidar);
        nees += e.dot(&(ml.covariance.try_inverse().unwrap() * e)) / 6.0;
    }
    let mean = nees / SEEDS as f64;
    assert!((0.5..=2.0).contains(&mean), "NEES {mean}");
}

#[test]
fn wrong_board_scale_and_range_bias_are_caught_and_a_good_set_is_not_flagged() {
    let cases = [
        (
            SceneConfig {
                print_scale: 0.95,
                ..SceneConfig::a3_default()
            },
            Some(true),
            None,
        ),
        // A constant range bias is close to a forward shift of the LiDAR; what separates them
        // is how the bias shifts and tilts each fitted plane (σ of the bias ≈ 1 cm with 15 holds,
        // set mostly by the camera's distance errors at 3–4 m).
        (
            SceneConfig {
                range_bias_m: 0.05,
                ..SceneConfig::a3_default()
            },
            None,
            Some(true),
        ),
        (SceneConfig::a3_default(), Some(false), Some(false)),
    ];
    for (cfg, scale_wrong, biased) in cases {
        for seed in 0..6 {
            let s = scene(
                &SceneConfig {
                    poses: cfg.poses.max(15),
                    ..cfg.clone()
                },
                700 + seed,
            );
            let obs: Vec<&super::Observation> = s.observations.iter().collect();
            // Checked about the set's own closed-form estimate, as the coverage does.
            let t = closed_form(&s.observations).unwrap();
            let check = super::coverage::set_check(&obs, &t, &CoverageConfig::default()).unwrap();
            if let Some(w) = scale_wrong {
                assert_eq!(
                    check.scale_wrong, w,
                    "print scale {}: {check:?}",
                    cfg.print_scale
                );
            }
            if let Some(b) = biased {
                assert_eq!(
                    check.range_biased, b,
                    "bias {}: {check:?}",
                    cfg.range_bias_m
                );
            }
            if cfg.range_bias_m != 0.0 {
                let err = (check.range_bias_m - cfg.range_bias_m).abs();
                assert!(err < 3.0 * check.range_bias_sigma_m, "{check:?}");
            }
            if cfg.print_scale != 1.0 {
                assert!(
                    (check.scale_error - (cfg.print_scale - 1.0)).abs()
                        < 3.0 * check.scale_error_sigma + 0.005,
                    "{check:?}"
                );
            }
        }
    }
}

#[test]
fn observation_round_trips_through_json() {
    let s = scene(
        &SceneConfig {
            poses: 1,
            ..SceneConfig::a3_default()
        },
        1,
    );
    let text = serde_json::to_string(&s.observations[0]).unwrap();
    let back: super::Observation = serde_json::from_str(&text).unwrap();
    assert_eq!(back, s.observations[0]);
}

#[test]
fn a_hold_of_a_wrongly_scaled_board_or_a_bent_plane_is_quarantined_with_its_reason() {
    let cam = PinholeCamera::default_automotive();
    let board = super::synth::a3_board();
    for seed in 0..3 {
        let good = scene(&SceneConfig::a3_default(), 800 + seed);
        let mut cov = Coverage::new(CoverageConfig::default(), None);
        for o in &good.observations {
            cov.consider(&cam, &board, o.clone());
        }
        assert!(cov.estimate().is_some());
        let one = |cfg: SceneConfig, s: u64| {
            let mut rng = SynthRng::new(s);
            simulate(
                &SceneConfig { poses: 1, ..cfg },
                &cam,
                &good.camera_from_lidar,
                &mut rng,
            )
            .unwrap()
            .observations
            .remove(0)
        };
        // The same board printed at 90 %: PnP puts it 11 % too far.
        let small = one(
            SceneConfig {
                print_scale: 0.9,
                ..SceneConfig::a3_default()
            },
            850 + seed,
        );
        let d = cov.consider(&cam, &board, small);
        assert!(
            matches!(d, Decision::Quarantined(QuarantineReason::BoardScale { ratio }) if (ratio - 1.0 / 0.9).abs() < 0.03),
            "{d:?}"
        );
        // Returns 10 cm too long on a third of the board (a mixed-pixel smear): not a plane.
        let mut smeared = one(SceneConfig::a3_default(), 860 + seed);
        for p in smeared.lidar_points.iter_mut().step_by(3) {
            p.range_m += 0.10;
            p.p_in_lidar += p.beam_direction_in_lidar * 0.10;
        }
        smeared.lidar_plane =
            super::plane::fit_lidar_plane(&smeared.lidar_points, smeared.sigma_range_m).unwrap();
        let d = cov.consider(&cam, &board, smeared);
        assert!(
            matches!(
                d,
                Decision::Quarantined(QuarantineReason::RangesInconsistent { .. })
            ),
            "{d:?}"
        );
        // A clean new hold is still accepted afterwards.
        let clean = one(SceneConfig::a3_default(), 870 + seed);
        let d = cov.consider(&cam, &board, clean);
        assert!(
            matches!(
                d,
                Decision::Accepted { .. }
                    | Decision::Quarantined(QuarantineReason::NoInformation { .. })
            ),
            "{d:?}"
        );
    }
}

#[test]
fn ml_reaches_the_bound_through_plumb_bob_and_equidistant_lenses() {
    use crate::camera::lens::CameraModel;
    let lenses = [
        (
            "plumb_bob",
            CameraModel::plumb_bob(
                1280,
                960,
                800.0,
                800.0,
                639.5,
                479.5,
                [-0.28, 0.07, 0.0005, -0.0003, 0.0],
            )
            .unwrap(),
        ),
        (
            "equidistant",
            CameraModel::equidistant(
                1280,
                960,
                420.0,
                420.0,
                639.5,
                479.5,
                [0.02, -0.004, 0.0005, 0.0],
            )
            .unwrap(),
        ),
    ];
    let cfg = SceneConfig::a3_default();
    for (name, lens) in &lenses {
        let trials: Vec<_> = (0..SEEDS)
            .map(|s| run_trial(&cfg, lens, 4000 + s).unwrap())
            .collect();
        println!("{name}\n{}", accuracy_table(&trials));
        let ml = summarise(&trials, |t| &t.ml);
        assert!(ml.rotation_ratio_to_bound <= 1.2, "{name}: {ml:?}");
        assert!(ml.translation_ratio_to_bound <= 1.2, "{name}: {ml:?}");
        assert!(
            (0.5..=2.0).contains(&ml.mean_nees_per_dof),
            "{name}: {ml:?}"
        );
    }
}

#[test]
fn lidar_plane_fit_covariance_matches_its_spread() {
    // One board, the range noise redrawn: the sample covariance of (normal tangent components, d)
    // against the covariance the fit reports.
    let cfg = SceneConfig {
        poses: 1,
        ..SceneConfig::a3_default()
    };
    let s = scene(&cfg, 42);
    let base = &s.observations[0];
    let lidar_from_board = s.camera_from_lidar.inverse() * s.camera_from_board[0];
    let n_true = lidar_from_board.rotation * nalgebra::Vector3::z();
    let d_true = n_true.dot(&lidar_from_board.translation.vector);
    let (e1, e2) = super::plane::tangent_basis(&n_true);
    let mut rng = SynthRng::new(43);
    let draws = 200;
    let mut sum = nalgebra::Matrix3::zeros();
    let mut reported = nalgebra::Matrix3::zeros();
    for _ in 0..draws {
        let pts: Vec<super::LidarPoint> = base
            .lidar_points
            .iter()
            .map(|p| {
                let c = n_true.dot(&p.beam_direction_in_lidar);
                let rho = (d_true - n_true.dot(&p.beam_origin_in_lidar)) / c;
                let r = rho + rng.normal() * cfg.sigma_range_m;
                super::LidarPoint {
                    range_m: r,
                    p_in_lidar: p.beam_origin_in_lidar + p.beam_direction_in_lidar * r,
                    ..*p
                }
            })
            .collect();
        let fit = super::plane::fit_lidar_plane(&pts, cfg.sigma_range_m).unwrap();
        let e = nalgebra::Vector3::new(fit.normal.dot(&e1), fit.normal.dot(&e2), fit.d_m - d_true);
        sum += e * e.transpose();
        let mut p = nalgebra::SMatrix::<f64, 3, 4>::zeros();
        p.fixed_view_mut::<1, 3>(0, 0).copy_from(&e1.transpose());
        p.fixed_view_mut::<1, 3>(1, 0).copy_from(&e2.transpose());
        p[(2, 3)] = 1.0;
        reported += p * fit.covariance * p.transpose();
    }
    let sample = sum / draws as f64;
    let reported = reported / draws as f64;
    // 200 draws: a sample variance is within ±25 % of the truth with > 99 % probability.
    for k in 0..3 {
        let ratio = sample[(k, k)] / reported[(k, k)];
        assert!(
            (0.75..=1.33).contains(&ratio),
            "component {k}: sample {} reported {}",
            sample[(k, k)],
            reported[(k, k)]
        );
    }
}

/// Mean NEES / 6 of the ML over seeds of `cfg`, the mean estimated disagreement σ's (offset m,
/// tilt rad) and the mean squared error in target units.
fn ml_nees_and_disagreement(
    cfg: &SceneConfig,
    config: &MlConfig,
    seeds: u64,
) -> (f64, f64, f64, f64) {
    let cam = PinholeCamera::default_automotive();
    let scale = Targets::default().scale();
    let (mut nees, mut off, mut tilt, mut err2) = (0.0, 0.0, 0.0, 0.0);
    for seed in 0..seeds {
        let s = scene(cfg, 3000 + seed);
        let start = closed_form(&s.observations).unwrap();
        let ml = solve_ml(&cam, &cfg.board, &s.observations, &start, config).unwrap();
        let e = left_delta(&s.camera_from_lidar, &ml.camera_from_lidar);
        nees += e.dot(&(ml.information * e)) / 6.0;
        err2 += e.component_mul(&scale).norm_squared();
        off += ml.hold_disagreement.offset_sigma_m;
        tilt += ml.hold_disagreement.tilt_sigma_rad;
    }
    let k = seeds as f64;
    (nees / k, off / k, tilt / k, err2 / k)
}

/// The LiDAR sees each board at a pose moved by a random offset along the normal and a tilt
/// (a hand-held board sampled at other instants than the camera's): the shared-pose ML is
/// overconfident, the disagreement model estimates the spread from the data and reports an
/// honest covariance. Two spreads that are not the simulator's (2 mm and a rotation; 0.5 mm),
/// and none at all, where the model must not cost the ML its efficiency.
#[test]
fn hold_disagreement_is_estimated_and_keeps_the_covariance_honest() {
    const SEEDS_HERE: u64 = 12;
    let base = SceneConfig {
        poses: 15,
        ..SceneConfig::a3_default()
    };
    for (tilt, offset) in [(0.002, 0.002), (0.0, 0.001)] {
        let cfg = SceneConfig {
            lidar_pose_jitter: [tilt, offset],
            ..base.clone()
        };
        let shared = MlConfig {
            model_hold_disagreement: false,
            ..MlConfig::default()
        };
        let (nees_shared, _, _, _) = ml_nees_and_disagreement(&cfg, &shared, SEEDS_HERE);
        let (nees, off, t, _) = ml_nees_and_disagreement(&cfg, &MlConfig::default(), SEEDS_HERE);
        eprintln!(
            "jitter tilt {tilt} rad, offset {offset} m: NEES/6 shared pose {nees_shared:.2}, modelled {nees:.2}; estimated offset σ {off:.5} m, tilt σ {t:.5} rad"
        );
        assert!(
            nees_shared > 2.0,
            "the shared-pose model should be overconfident here: {nees_shared}"
        );
        assert!((0.5..=2.0).contains(&nees), "NEES/6 {nees}");
        assert!(
            (0.7 * offset..=1.5 * offset).contains(&off),
            "offset σ {off} vs {offset}"
        );
        if tilt > 0.0 {
            assert!(
                (0.5 * tilt..=1.5 * tilt).contains(&t),
                "tilt σ {t} vs {tilt}"
            );
        }
    }
    // No disagreement: what the estimate finds is at the level of the per-board noise (it
    // cannot tell less apart with 15 boards), the covariance stays honest and the error no
    // larger than the shared-pose model's, which is at the bound here.
    let shared = MlConfig {
        model_hold_disagreement: false,
        ..MlConfig::default()
    };
    let (_, _, _, err2_shared) = ml_nees_and_disagreement(&base, &shared, SEEDS_HERE);
    let (nees, off, t, err2) = ml_nees_and_disagreement(&base, &MlConfig::default(), SEEDS_HERE);
    eprintln!(
        "no jitter: NEES/6 {nees:.2}; offset σ {off:.5} m, tilt σ {t:.5} rad; mean squared error / target² {err2:.3} vs shared pose {err2_shared:.3}"
    );
    assert!((0.5..=2.0).contains(&nees), "NEES/6 {nees}");
    assert!(err2 <= 1.1 * err2_shared, "{err2} vs {err2_shared}");
}

/// Without an estimate the weak directions come from the board normals: parallel normals leave
/// the rotation about them and the translation across them; two normals leave the translation
/// along their planes' intersection; three spread ones leave nothing.
#[test]
fn weak_directions_from_normals_name_what_the_planes_leave_free() {
    use super::weak_directions_from_normals;
    use nalgebra::Vector3;
    let sep = 15_f64.to_radians();
    let named = |normals: &[Vector3<f64>]| -> HashSet<Axis> {
        let weak = weak_directions_from_normals(normals, sep);
        assert!(weak.iter().all(|w| w.sigma_over_target.is_infinite()));
        axes(&weak)
    };
    // Boards facing the camera, tilted by about a degree: the degenerate recording's set.
    let tilt = 1_f64.to_radians();
    let facing: Vec<Vector3<f64>> = (0..6)
        .map(|i| {
            let a = f64::from(i) * 1.1;
            Vector3::new(tilt * a.cos(), tilt * a.sin(), 1.0).normalize()
        })
        .collect();
    assert_eq!(
        named(&facing),
        HashSet::from([Axis::RotationZ, Axis::TranslationX, Axis::TranslationY])
    );
    // Boards all facing along camera x (a wall to the side): rotation about x, translation in y, z.
    let side: Vec<Vector3<f64>> = facing.iter().map(|n| Vector3::new(n.z, n.x, n.y)).collect();
    assert_eq!(
        named(&side),
        HashSet::from([Axis::RotationX, Axis::TranslationY, Axis::TranslationZ])
    );
    // Two well-separated normals in the x–z plane: their intersection runs along camera y.
    let two = [
        Vector3::new(0.5, 0.0, 1.0).normalize(),
        Vector3::new(-0.5, 0.0, 1.0).normalize(),
    ];
    let weak = weak_directions_from_normals(&two, sep);
    assert_eq!(axes(&weak), HashSet::from([Axis::TranslationY]), "{weak:?}");
    // Three normals spread by 30–40°: nothing is left free.
    let three = [
        Vector3::new(0.6, 0.0, 1.0).normalize(),
        Vector3::new(-0.6, 0.0, 1.0).normalize(),
        Vector3::new(0.0, 0.8, 1.0).normalize(),
    ];
    assert!(weak_directions_from_normals(&three, sep).is_empty());
    // No boards at all: every direction.
    assert_eq!(weak_directions_from_normals(&[], sep).len(), 6);
}

/// The tremor a hold's means keep: with the lag-one statistic of independent samples, 1/K of
/// the per-sample tremor per sensor; without it (observations of schema version 2) or with the
/// samples of one slow swing, the bound (all of it).
#[test]
fn the_tremor_share_follows_the_samples_correlation() {
    let base = scene(
        &SceneConfig {
            poses: 40,
            ..SceneConfig::a3_default()
        },
        3,
    )
    .observations;
    let (k, tau, sigma) = (6usize, 1e-3, 0.3e-3);
    let with = |phi: f64, lag: bool, seed: u64| -> Vec<super::Observation> {
        let mut rng = SynthRng::new(seed);
        let mut draw = || {
            let mut y = tau * rng.normal();
            let xs: Vec<f64> = (0..k)
                .map(|i| {
                    if i > 0 {
                        y = phi * y + (1.0 - phi * phi).sqrt() * tau * rng.normal();
                    }
                    y + sigma * rng.normal()
                })
                .collect();
            let mean = xs.iter().sum::<f64>() / k as f64;
            let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (k - 1) as f64;
            let lag_sum: f64 = xs.windows(2).map(|w| (w[0] - mean) * (w[1] - mean)).sum();
            super::WithinHoldScatter {
                samples: k as u32,
                tilt_variance_rad2: 1e-8,
                offset_variance_m2: var,
                noise_tilt_variance_rad2: 1e-8,
                noise_offset_variance_m2: sigma * sigma,
                lag_one: lag.then_some(super::LagOneCovariance {
                    tilt_sum_rad2: 0.0,
                    offset_sum_m2: lag_sum,
                    sample_period_s: 0.1,
                }),
            }
        };
        base.iter()
            .cloned()
            .map(|mut o| {
                o.camera_scatter = draw();
                o.lidar_scatter = draw();
                o
            })
            .collect()
    };
    let offset_share = |obs: &[super::Observation]| {
        let t = super::ml::MeasuredTremor::pooled(obs);
        let mean = obs.iter().map(|o| t.hold_variances(o).z).sum::<f64>() / obs.len() as f64;
        // Two sensors' means, each of the pooled per-sample tremor (plus each hold's own excess).
        mean / (2.0 * t.offset_variance_m2)
    };
    for seed in 0..8 {
        let white = offset_share(&with(0.0, true, seed));
        let old = offset_share(&with(0.0, false, seed));
        let slow = offset_share(&with(0.97, true, seed));
        // The own excess adds up to ~1/K on top: what counts is the order.
        assert!(white < 0.45, "seed {seed}: white {white}");
        assert!(old > 0.99, "seed {seed}: without the statistic {old}");
        assert!(slow > 0.9, "seed {seed}: slow swing {slow}");
    }
}

/// The board's border returns: with them the ML error stays at the (smaller) bound and its
/// covariance honest, also when the LiDAR sees the board larger than its outline (a footprint
/// inflation the adjustment estimates per hold); and they tie down what the planes leave weak,
/// the in-plane translation.
#[test]
fn board_edges_reach_their_bound_with_an_inflated_outline() {
    let cam = PinholeCamera::default_automotive();
    let cfg = SceneConfig {
        edge_inflation_m: 0.004,
        ..SceneConfig::a3_default()
    };
    let trials: Vec<_> = (0..SEEDS)
        .map(|s| run_trial(&cfg, &cam, 3000 + s).unwrap())
        .collect();
    println!("{}", accuracy_table(&trials));
    let ml = super::bench::summarise_against(&trials, |t| &t.ml_edges, |t| &t.bound_edges);
    assert!(ml.rotation_ratio_to_bound <= 1.2, "{ml:?}");
    assert!(ml.translation_ratio_to_bound <= 1.2, "{ml:?}");
    assert!((0.5..=2.0).contains(&ml.mean_nees_per_dof), "{ml:?}");
    // The default is the planes alone: its bound is the planes'.
    let planes = summarise(&trials, |t| &t.ml);
    for axis in [3, 4] {
        assert!(
            ml.rms_bound[axis] < 0.9 * planes.rms_bound[axis],
            "axis {axis}: {ml:?} {planes:?}"
        );
    }
}

#[test]
fn a_wrong_plate_among_the_first_boards_is_quarantined_and_the_set_still_stops() {
    // The first boards are accepted before there is an estimate. When the LiDAR took another
    // plate in one of them (here: the LiDAR side of a later hold, the board elsewhere), the set's
    // estimate was wrong, every later board's beams missed the board it predicted, and nothing
    // was accepted again (a 3 cm recording: 3 accepted, 17 "adds too little information").
    let cam = PinholeCamera::default_automotive();
    let board = super::synth::a3_board();
    let targets = loose_targets();
    for seed in 0..3 {
        let mut s = scene(
            &SceneConfig {
                poses: 30,
                ..SceneConfig::a3_default()
            },
            700 + seed,
        );
        let first = s.observations[0].lidar_plane.normal;
        let other = (10..30)
            .find(|&i| s.observations[i].lidar_plane.normal.angle(&first) > 20f64.to_radians())
            .expect("a hold with another normal");
        let wrong = s.observations[other].clone();
        let o = &mut s.observations[seed as usize];
        o.lidar_points = wrong.lidar_points;
        o.lidar_edge_points = wrong.lidar_edge_points;
        o.lidar_plane = wrong.lidar_plane;
        o.lidar_scatter = wrong.lidar_scatter;
        let wrong_time = o.host_time_ns;
        let mut cov = Coverage::new(
            CoverageConfig {
                targets,
                ..CoverageConfig::default()
            },
            None,
        );
        let ready = s.observations.iter().any(|o| {
            cov.consider(&cam, &board, o.clone());
            cov.stop() == StopStatus::Ready
        });
        assert!(ready, "seed {seed}: never ready; {:?}", cov.quarantined());
        assert!(
            cov.quarantined().iter().any(|(t, q)| *t == wrong_time
                && matches!(q, QuarantineReason::NormalsInconsistent { .. })),
            "seed {seed}: {:?}",
            cov.quarantined()
        );
        assert!(cov.accepted().iter().all(|o| o.host_time_ns != wrong_time));
        assert_accepted_set_solves_within_its_covariance(&cam, &board, &cov, &s, seed);
    }
}
