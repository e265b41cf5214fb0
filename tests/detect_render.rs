//! The detector against renders with exact truth: pinhole and fisheye lenses, noise, blur, uneven
//! light, clutter, hands and the image border, over many seeds. Also the renderer's own truth:
//! exact area coverage and supersampling convergence.

#![allow(clippy::unwrap_used, clippy::indexing_slicing)] // test helpers: a failed unwrap is a failed test
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};
use planecal::board::Board;
use planecal::board::detect::{Detection, DetectorConfig, detect};
use planecal::camera::{CameraModel, Projection};
use planecal::sim::render::{Appearance, Rendered, Scene, hand, render};
use planecal::sim::{IdealPinhole, Rng};

fn a3() -> Board {
    Board {
        inner_corners: [8, 5],
        square_m: 0.040,
        outline_m: Some([-0.070, -0.0685, 0.350, 0.2285]),
    }
}

fn pinhole() -> CameraModel {
    CameraModel::plumb_bob(
        640,
        480,
        520.0,
        520.0,
        319.3,
        241.1,
        [-0.2, 0.05, 0.0, 0.0, 0.0],
    )
    .unwrap()
}

/// An equidistant lens with the ACFR fisheye's coefficients, at 640×400.
fn fisheye() -> CameraModel {
    CameraModel::equidistant(
        640,
        400,
        392.0,
        392.0,
        320.8,
        204.2,
        [-0.0540096, -0.0784275, 0.0959641, -0.0515253],
    )
    .unwrap()
}

/// A random pose with the board's centre in front of the camera, tilted up to `tilt` radians,
/// at `dist` metres, shifted so the board stays mostly in view.
fn random_pose(
    rng: &mut Rng,
    board: &Board,
    dist: (f64, f64),
    tilt: f64,
    shift: f64,
) -> Isometry3<f64> {
    let [x0, y0, x1, y1] = board.outline();
    let centre = Vector3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0);
    let rot = UnitQuaternion::from_scaled_axis(Vector3::new(
        rng.range(-tilt, tilt),
        rng.range(-tilt, tilt),
        rng.range(-std::f64::consts::PI, std::f64::consts::PI),
    ));
    let z = rng.range(dist.0, dist.1);
    let target = Vector3::new(
        rng.range(-shift, shift) * z,
        rng.range(-shift, shift) * z * 0.7,
        z,
    );
    // camera_from_board · centre = target.
    let t = target - rot * centre;
    Isometry3::from_parts(Translation3::from(t), rot)
}

fn truth_of(r: &Rendered, index: [usize; 2]) -> Option<Vector2<f64>> {
    r.corners
        .iter()
        .find(|c| c.index == index)
        .and_then(|c| c.pixel)
}

/// Every detected corner is within `tol_px` of the truth of the index it was given; returns the
/// errors.
fn check_labels(r: &Rendered, d: &Detection, tol_px: f64, seed: u64) -> Vec<f64> {
    d.corners
        .iter()
        .map(|c| {
            let t = truth_of(r, c.index).unwrap();
            let e = (c.pixel - t).norm();
            assert!(
                e < tol_px,
                "seed {seed}: corner {:?} at {:?} is {e:.2} px from its truth {t:?}: mislabelled",
                c.index,
                c.pixel
            );
            e
        })
        .collect()
}

/// Largest error of any returned corner near an occluder or the image border, pixels: twice the
/// noisy-image RMS target, far below the bias (up to 4 px) of a window a finger reaches into.
const OCCLUDED_CORNER_TOL_PX: f64 = 0.3;

fn rms(e: &[f64]) -> f64 {
    (e.iter().map(|x| x * x).sum::<f64>() / e.len().max(1) as f64).sqrt()
}

struct Case {
    lens: CameraModel,
    noise: f64,
    blur: f64,
    motion: f64,
    clutter: usize,
}

/// Renders `n` random scenes; returns (found count, all corner errors of clean corners).
fn sweep(case: &Case, seeds: std::ops::Range<u64>, hands: bool) -> (usize, usize, Vec<f64>) {
    // A wrong label is at least one square (tens of pixels) off. A finger inside a corner's
    // refinement window would bias it by up to a few pixels; the detector shrinks such a window or
    // drops the corner, so every corner it returns, next to a hand or not, is held to
    // OCCLUDED_CORNER_TOL_PX.
    let label_tol_px = if hands { OCCLUDED_CORNER_TOL_PX } else { 1.0 };
    let board = a3();
    let mut found = 0;
    let mut total = 0;
    let mut errors = Vec::new();
    for seed in seeds {
        let mut rng = Rng::new(seed);
        let pose = random_pose(&mut rng, &board, (0.55, 0.9), 0.6, 0.08);
        let [w, h] = case.lens.image_size();
        let mut look = Appearance {
            noise_sigma: case.noise,
            defocus_sigma_px: case.blur,
            motion_blur_px: [
                case.motion * rng.range(-1.0, 1.0),
                case.motion * rng.range(-1.0, 1.0),
            ],
            light_gradient: [rng.range(-0.5, 0.5), rng.range(-0.5, 0.5)],
            vignetting: rng.range(0.0, 0.3),
            black_level: rng.range(15.0, 50.0),
            white_level: rng.range(170.0, 240.0),
            supersampling: 6,
            seed,
            ..Appearance::default()
        }
        .with_random_clutter([w, h], case.clutter, 30.0, seed + 1000);
        if hands {
            // A hand over the board, somewhere near the board centre's projection.
            let [x0, y0, x1, y1] = board.outline();
            let c = pose
                * nalgebra::Point3::new(
                    x0 + rng.range(0.0, 1.0) * (x1 - x0),
                    y0 + rng.range(0.0, 1.0) * (y1 - y0),
                    0.0,
                );
            let p = case.lens.project(&c.coords).unwrap();
            look.occluders = hand(
                [p.x, p.y],
                rng.range(40.0, 80.0),
                rng.range(0.0, std::f64::consts::TAU),
                rng.range(90.0, 200.0),
            );
        }
        let r = render(
            &Scene {
                board: &board,
                camera_from_board: pose,
                lens: &case.lens,
            },
            &look,
        )
        .unwrap();
        total += 1;
        let d = detect(&r.image.view().unwrap(), &board, &DetectorConfig::default()).unwrap();
        let Some(d) = d else { continue };
        found += 1;
        let e = check_labels(&r, &d, label_tol_px, seed);
        // Accuracy is judged on corners with a clean neighbourhood (a finger touching the
        // refinement window biases any detector).
        for (c, err) in d.corners.iter().zip(e) {
            let t = r.corners.iter().find(|t| t.index == c.index).unwrap();
            if t.clearance_px > 15.0 {
                errors.push(err);
            }
        }
        if !hands {
            let visible = r
                .corners
                .iter()
                .filter(|c| c.visible && c.clearance_px > 3.0)
                .count();
            assert!(
                d.corners.len() + 2 >= visible,
                "seed {seed}: {} corners found of {visible} visible",
                d.corners.len()
            );
        }
    }
    (found, total, errors)
}

#[test]
fn pinhole_clean_corners_within_0_05_px() {
    let case = Case {
        lens: pinhole(),
        noise: 0.0,
        blur: 0.0,
        motion: 0.0,
        clutter: 10,
    };
    let (found, total, errors) = sweep(&case, 0..20, false);
    let r = rms(&errors);
    eprintln!(
        "pinhole clean: found {found}/{total}, corner RMS {r:.4} px over {}",
        errors.len()
    );
    assert_eq!(found, total, "every clean render must be found");
    assert!(r <= 0.05, "corner RMS {r:.4} px");
}

#[test]
fn pinhole_noise_and_blur_within_0_15_px() {
    let case = Case {
        lens: pinhole(),
        noise: 3.0,
        blur: 1.2,
        motion: 2.0,
        clutter: 20,
    };
    let (found, total, errors) = sweep(&case, 100..120, false);
    let r = rms(&errors);
    eprintln!(
        "pinhole noisy: found {found}/{total}, corner RMS {r:.4} px over {}",
        errors.len()
    );
    assert!(found * 10 >= total * 9, "found {found}/{total}");
    assert!(r <= 0.15, "corner RMS {r:.4} px");
}

#[test]
fn fisheye_clean_and_noisy() {
    let clean = Case {
        lens: fisheye(),
        noise: 0.0,
        blur: 0.0,
        motion: 0.0,
        clutter: 10,
    };
    let (found, total, errors) = sweep(&clean, 200..220, false);
    let r = rms(&errors);
    eprintln!("fisheye clean: found {found}/{total}, corner RMS {r:.4} px");
    assert!(found * 10 >= total * 9, "found {found}/{total}");
    assert!(r <= 0.05, "corner RMS {r:.4} px");
    let noisy = Case {
        lens: fisheye(),
        noise: 3.0,
        blur: 1.0,
        motion: 1.5,
        clutter: 20,
    };
    let (found, total, errors) = sweep(&noisy, 300..320, false);
    let r = rms(&errors);
    eprintln!("fisheye noisy: found {found}/{total}, corner RMS {r:.4} px");
    assert!(found * 10 >= total * 8, "found {found}/{total}");
    assert!(r <= 0.15, "corner RMS {r:.4} px");
}

/// Hands over the board: whatever is returned must carry the right index and be within
/// OCCLUDED_CORNER_TOL_PX of its truth (check_labels asserts it for every corner of every
/// detection); corners clear of the hand meet the noisy RMS target.
fn hands_over_the_board(lens: CameraModel) {
    let case = Case {
        lens,
        noise: 2.0,
        blur: 0.7,
        motion: 0.0,
        clutter: 15,
    };
    let (found, total, errors) = sweep(&case, 400..460, true);
    let r = rms(&errors);
    eprintln!(
        "hands: found {found}/{total}, every corner within {OCCLUDED_CORNER_TOL_PX} px, \
         RMS {r:.4} px over {} corners clear of the hand",
        errors.len()
    );
    assert!(found * 2 >= total, "found {found}/{total} occluded boards");
    assert!(r <= 0.15, "corner RMS {r:.4} px away from the hand");
}

#[test]
fn hands_pinhole_corners_never_mislabelled_or_biased() {
    hands_over_the_board(pinhole());
}

#[test]
fn hands_fisheye_corners_never_mislabelled_or_biased() {
    hands_over_the_board(fisheye());
}

/// Boards pushed half out of the image: every returned corner right and within
/// OCCLUDED_CORNER_TOL_PX (the border, like a hand, cuts refinement windows).
#[test]
fn border_cut_corners_never_mislabelled_or_biased() {
    let board = a3();
    let lens = pinhole();
    let mut found = 0;
    for seed in 500..530u64 {
        let mut rng = Rng::new(seed);
        let pose = random_pose(&mut rng, &board, (0.45, 0.6), 0.4, 0.35);
        let look = Appearance {
            noise_sigma: 2.0,
            supersampling: 8,
            seed,
            ..Appearance::default()
        }
        .with_random_clutter([640, 480], 10, 30.0, seed);
        let r = render(
            &Scene {
                board: &board,
                camera_from_board: pose,
                lens: &lens,
            },
            &look,
        )
        .unwrap();
        if let Some(d) =
            detect(&r.image.view().unwrap(), &board, &DetectorConfig::default()).unwrap()
        {
            check_labels(&r, &d, OCCLUDED_CORNER_TOL_PX, seed);
            found += 1;
        }
    }
    eprintln!("border-cut: found {found}/30 (every corner within {OCCLUDED_CORNER_TOL_PX} px)");
    assert!(found * 2 >= 30, "found {found}/30 boards cut by the border");
}

#[test]
fn no_board_no_detection() {
    let board = a3();
    let lens = pinhole();
    for seed in 600..610u64 {
        // The board behind the camera: only clutter and texture in view.
        let pose = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, -1.0),
            UnitQuaternion::identity(),
        );
        let look = Appearance {
            noise_sigma: 2.0,
            supersampling: 4,
            seed,
            ..Appearance::default()
        }
        .with_random_clutter([640, 480], 60, 40.0, seed);
        let r = render(
            &Scene {
                board: &board,
                camera_from_board: pose,
                lens: &lens,
            },
            &look,
        )
        .unwrap();
        let d = detect(&r.image.view().unwrap(), &board, &DetectorConfig::default()).unwrap();
        assert!(
            d.is_none(),
            "seed {seed}: a board found where there is none"
        );
    }
}

/// A fronto-parallel board through an ideal pinhole maps squares to axis-aligned rectangles, so the
/// exact value of every pixel is its area coverage: the renderer must match it to the
/// supersampling's resolution.
#[test]
fn render_matches_exact_area_coverage() {
    let board = Board {
        inner_corners: [4, 3],
        square_m: 0.01,
        outline_m: None,
    };
    let lens = IdealPinhole {
        fx: 1000.0,
        fy: 1000.0,
        cx: 40.3,
        cy: 30.7,
        width: 96,
        height: 80,
    };
    // At z = 1 m a 10 mm square is 10 px; origin at pixel (20.37, 15.21).
    let pose = Isometry3::translation(-0.01993, -0.01549, 1.0);
    let look = Appearance {
        supersampling: 32,
        background_level: 120.0,
        ..Appearance::default()
    };
    let r = render(
        &Scene {
            board: &board,
            camera_from_board: pose,
            lens: &lens,
        },
        &look,
    )
    .unwrap();
    let (ox, oy) = (20.37, 15.21);
    let mut worst: f64 = 0.0;
    for v in 0..80usize {
        for u in 0..96usize {
            // Exact: integrate the board's value over the pixel [u−½, u+½] × [v−½, v+½].
            let n = 64;
            let mut acc = 0.0;
            for sj in 0..n {
                for si in 0..n {
                    let x = u as f64 - 0.5 + (si as f64 + 0.5) / n as f64;
                    let y = v as f64 - 0.5 + (sj as f64 + 0.5) / n as f64;
                    let (bx, by) = ((x - ox) / 10.0, (y - oy) / 10.0);
                    let (i, j) = ((bx + 1.0).floor() as i64, (by + 1.0).floor() as i64);
                    acc += if (0..=4).contains(&i) && (0..=3).contains(&j) {
                        if Board::square_is_black(i, j) {
                            30.0
                        } else {
                            220.0
                        }
                    } else {
                        120.0
                    };
                }
            }
            let exact = acc / (n * n) as f64;
            let got = f64::from(r.image.data[v * 96 + u]);
            worst = worst.max((got - exact).abs());
        }
    }
    // 8-bit rounding (0.5) plus 1/32 supersampling of a 190-level edge (≤ 190/32/2 ≈ 3 at the worst
    // pixel, far less on average).
    assert!(worst <= 3.5, "worst pixel error {worst}");
    let t = r.corners[0].pixel.unwrap();
    assert!((t - Vector2::new(ox, oy)).norm() < 1e-9, "truth {t:?}");
}

/// Corner positions measured on renders converge as the supersampling grows, to the truth: the
/// truth is exact well below 0.01 px.
#[test]
fn supersampling_converges_to_the_truth() {
    let board = a3();
    let lens = fisheye();
    let mut rng = Rng::new(77);
    let pose = random_pose(&mut rng, &board, (0.6, 0.6), 0.5, 0.05);
    let mut prev: Option<Vec<(usize, Vector2<f64>)>> = None;
    let mut last_err = f64::INFINITY;
    let mut last_change = f64::INFINITY;
    for s in [4u32, 16, 48] {
        let look = Appearance {
            supersampling: s,
            seed: 1,
            ..Appearance::default()
        };
        let r = render(
            &Scene {
                board: &board,
                camera_from_board: pose,
                lens: &lens,
            },
            &look,
        )
        .unwrap();
        let d = detect(&r.image.view().unwrap(), &board, &DetectorConfig::default())
            .unwrap()
            .unwrap();
        let pts: Vec<(usize, Vector2<f64>)> = d
            .corners
            .iter()
            .map(|c| (c.index[1] * 8 + c.index[0], c.pixel))
            .collect();
        if let Some(p) = &prev {
            let diffs: Vec<f64> = pts
                .iter()
                .filter_map(|(k, x)| {
                    p.iter()
                        .find(|(k2, _)| k2 == k)
                        .map(|(_, y)| (x - y).norm())
                })
                .collect();
            last_change = rms(&diffs);
            eprintln!("supersampling {s}: change {last_change:.5} px RMS");
        }
        let e = check_labels(&r, &d, 1.0, 77);
        last_err = rms(&e);
        eprintln!("supersampling {s}: error {last_err:.5} px RMS");
        prev = Some(pts);
    }
    // The render has converged: what is left between 16 and 48 samples per axis is far below the
    // 0.05 px the detector is held to; the remaining error is the detector's own (8-bit data,
    // strong fisheye curvature inside the refinement window), bounded by the sweeps above.
    assert!(
        last_change < 0.01,
        "positions still move by {last_change} px RMS"
    );
    assert!(last_err < 0.1, "{last_err}");
}
