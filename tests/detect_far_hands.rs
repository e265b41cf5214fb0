//! The detector on far boards held by both hands, as `planecal simulate` draws them, through each
//! of the simulator's lenses: 1280×800 pinhole (f = 960 px, mild barrel distortion; squares 7–40 px
//! at 1–4 m), 1280×800 fisheye (f = 422 px, 130°; squares 3.5–17 px, the board anywhere in the
//! wide view, where the lens bends the grid most) and 640×480 pinhole (f = 480 px; squares 3.5–19
//! px). The simulator's hand model grips the outline's left and right edges with the fingers across
//! the outer squares; its light, noise, defocus and clutter. Truth: the renderer's exact corner
//! projections. Every reported corner must sit on the truth of the index it was given (a wrong
//! index is a whole square off), and most boards must be found.
//!
//! `PLANECAL_FAR_HANDS_SEEDS=n` sets the number of seeds per board (default 16, sized for CI); the
//! found rates in the branch report come from 200.

#![allow(clippy::unwrap_used, clippy::indexing_slicing)] // test helpers: a failed unwrap is a failed test

mod common;
use common::a3_board as a3;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use planecal::board::Board;
use planecal::board::detect::{DetectorConfig, detect_explained};
use planecal::camera::{CameraModel, Projection};
use planecal::sim::Rng;
use planecal::sim::recording::{LensKind, Settings};
use planecal::sim::render::{Appearance, Scene, hand, render};

/// The shipped A4 board, `config/boards/a4_9x6_28mm.toml`.
fn a4() -> Board {
    Board::from_toml_str(
        include_str!("../config/boards/a4_9x6_28mm.toml"),
        "a4_9x6_28mm.toml",
    )
    .unwrap()
}

/// The simulator's lens (`planecal simulate`) for `lens` at `size`.
fn sim_lens(lens: LensKind, size: [u32; 2]) -> CameraModel {
    planecal::sim::recording::camera_model(&Settings {
        lens,
        size,
        ..Settings::default()
    })
    .unwrap()
}

/// One lens and image size, and where boards are held in its view.
struct Case {
    name: &'static str,
    lens: CameraModel,
    /// Largest |x| / z and |y| / z of the board's centre.
    spread: [f64; 2],
}

/// The default camera: 1280×800 pinhole.
fn pinhole() -> Case {
    Case {
        name: "pinhole 1280x800",
        lens: sim_lens(LensKind::Pinhole, [1280, 800]),
        spread: [0.3, 0.2],
    }
}

/// The 130° fisheye at 1280×800, boards out to 35° off axis (where the simulator's scenes put
/// them) and so near the image's side edges at close range.
fn fisheye() -> Case {
    Case {
        name: "fisheye 1280x800",
        lens: sim_lens(LensKind::Fisheye, [1280, 800]),
        spread: [0.7, 0.35],
    }
}

/// The pinhole lens on a 640×480 sensor.
fn vga() -> Case {
    Case {
        name: "pinhole 640x480",
        lens: sim_lens(LensKind::Pinhole, [640, 480]),
        spread: [0.3, 0.2],
    }
}

/// Smallest square the detector is asked to find, pixels at the image centre (the small rings'
/// limit, `board::detect` docs): boards are held no farther than this allows, at most 4 m.
const MIN_SQUARE_PX: f64 = 3.5;

/// A held board: facing the camera within `tilt`, turned in its plane by up to ±0.5 rad, its
/// centre at `z` metres, at most `spread` · z off the optical axis.
fn held_pose(rng: &mut Rng, board: &Board, z: f64, spread: [f64; 2]) -> Isometry3<f64> {
    let [x0, y0, x1, y1] = board.outline();
    let centre = Vector3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0);
    let tilt = 0.5;
    let rot = UnitQuaternion::from_scaled_axis(Vector3::new(
        rng.range(-tilt, tilt),
        rng.range(-tilt, tilt),
        rng.range(-0.5, 0.5),
    ));
    let target = Vector3::new(
        rng.range(-spread[0], spread[0]) * z,
        rng.range(-spread[1], spread[1]) * z,
        z,
    );
    Isometry3::from_parts(Translation3::from(target - rot * centre), rot)
}

/// The simulator's hands (`sim::recording`, `settings.person`): one at the middle of each of the
/// outline's left and right edges, palm `1.6 ×` the image length of 5 cm of board, pointing in.
fn hands(
    board: &Board,
    pose: &Isometry3<f64>,
    lens: &CameraModel,
    rng: &mut Rng,
) -> Vec<planecal::sim::render::Capsule> {
    let o = board.outline();
    let ymid = 0.5 * (o[1] + o[3]);
    let mut out = Vec::new();
    for (x, inward_m) in [(o[0], 0.05), (o[2], -0.05)] {
        let grip = pose * Point3::new(x, ymid, 0.0);
        let inward = pose * Point3::new(x + inward_m, ymid, 0.0);
        if let (Some(g), Some(i)) = (lens.project(&grip.coords), lens.project(&inward.coords)) {
            let size = ((i - g).norm() * 1.6).max(4.0);
            let ang = (i.y - g.y).atan2(i.x - g.x);
            out.extend(hand([g.x, g.y], size, ang, 60.0 + 30.0 * rng.uniform()));
        }
    }
    out
}

/// Largest distance of a reported corner from the truth of its index, pixels: a third of the
/// smallest square (6.7 px at 4 m for A4… 9.6 px for A3), so any wrong index fails it, while a
/// corner refined beside a finger (bias ≲ 1 px) passes.
const LABEL_TOL_SQUARE_FRAC: f64 = 0.33;

struct Sweep {
    found: usize,
    total: usize,
    corners: usize,
    max_err_px: f64,
    sq_err: f64,
    /// Distances (m) of the boards not found, and the first refusal.
    missed: Vec<(f64, String)>,
}

fn sweep(
    case: &Case,
    board: &Board,
    seeds: std::ops::Range<u64>,
    config: &DetectorConfig,
) -> Sweep {
    let lens = &case.lens;
    let size = [lens.width, lens.height];
    let f = lens.camera_matrix()[0][0];
    let z_max = (f * board.square_m / MIN_SQUARE_PX).min(4.0);
    let mut s = Sweep {
        found: 0,
        total: 0,
        corners: 0,
        max_err_px: 0.0,
        sq_err: 0.0,
        missed: Vec::new(),
    };
    for seed in seeds {
        let mut rng = Rng::new(seed ^ 0xfa4_0000);
        let z = rng.range(1.0, z_max);
        let pose = held_pose(&mut rng, board, z, case.spread);
        let mut look = Appearance {
            black_level: 25.0 + 15.0 * rng.uniform(),
            white_level: 190.0 + 40.0 * rng.uniform(),
            background_level: 90.0 + 60.0 * rng.uniform(),
            light_gradient: [0.2 * rng.uniform() - 0.1, 0.2 * rng.uniform() - 0.1],
            vignetting: 0.15,
            defocus_sigma_px: 0.6,
            noise_sigma: 2.0,
            supersampling: 8,
            seed,
            ..Appearance::default()
        }
        .with_random_clutter(size, 12, 10.0, seed);
        look.occluders = hands(board, &pose, lens, &mut rng);
        let scene = Scene {
            board,
            camera_from_board: pose,
            lens,
        };
        let r = render(&scene, &look).unwrap();
        // Only boards with enough visible corners to be found at all count.
        let visible = r.corners.iter().filter(|c| c.visible).count();
        if visible < 12 {
            continue;
        }
        s.total += 1;
        let out = detect_explained(&r.image.view().unwrap(), board, config).unwrap();
        let Some(d) = out.detection else {
            s.missed
                .push((z, format!("seed {seed}: {}", out.refusals.join("; "))));
            continue;
        };
        s.found += 1;
        // Image length of one square at this board: the smallest true corner spacing.
        let truth = |idx: [usize; 2]| {
            r.corners
                .iter()
                .find(|c| c.index == idx)
                .and_then(|c| c.pixel)
                .unwrap()
        };
        let square_px = (0..board.inner_corners[1])
            .flat_map(|row| (1..board.inner_corners[0]).map(move |c| ([c - 1, row], [c, row])))
            .map(|(a, b)| (truth(a) - truth(b)).norm())
            .fold(f64::INFINITY, f64::min);
        for c in &d.corners {
            let e = (c.pixel - truth(c.index)).norm();
            assert!(
                e < LABEL_TOL_SQUARE_FRAC * square_px,
                "seed {seed}, z {z:.2} m: corner {:?} at {:?} is {e:.2} px from its truth \
                 (squares {square_px:.1} px): mislabelled",
                c.index,
                c.pixel
            );
            s.corners += 1;
            s.max_err_px = s.max_err_px.max(e);
            s.sq_err += e * e;
        }
    }
    s
}

fn seeds() -> u64 {
    std::env::var("PLANECAL_FAR_HANDS_SEEDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(16)
}

/// `report_before`: also sweep the detector without the full-resolution retry, for the report (it
/// doubles the test's time, so only for the default camera).
///
/// `min_found`: the fraction of boards that must be found. 0.9 wherever the squares are 7 px and
/// up at 4 m (A3 and A4 on the default camera) or the board is A3; the A4 board on the fisheye and
/// on 640×480 has squares of 3.5–5 px beyond 2.5 m, where the simulator's hands (sized to 5 cm of
/// board) cover the rows' end corners or lie within the 5-px refinement window of them: those are
/// dropped (a biased corner is worse than a missing one), and a grid without the board's end
/// columns has two placements. Measured at 60 seeds: fisheye A4 44/60, 640×480 A4 49/60 (46/60
/// while a grid grown with the standard rings at full resolution ended the search even when its
/// labelling was not unique); asserted at 0.7.
fn check(case: &Case, board_name: &str, board: &Board, report_before: bool, min_found: f64) {
    let name = format!("{} {board_name}", case.name);
    if report_before {
        let before = DetectorConfig {
            full_resolution_retry: false,
            ..DetectorConfig::default()
        };
        let b = sweep(case, board, 0..seeds(), &before);
        eprintln!(
            "{name} without the full-resolution retry: found {}/{}, {} corners all on their truth",
            b.found, b.total, b.corners
        );
    }
    let s = sweep(case, board, 0..seeds(), &DetectorConfig::default());
    let rms = (s.sq_err / s.corners.max(1) as f64).sqrt();
    eprintln!(
        "{name}: found {}/{} held boards, {} corners all on their truth, RMS {rms:.3} px, \
         max {:.3} px; missed: {:?}",
        s.found, s.total, s.corners, s.max_err_px, s.missed
    );
    assert!(s.total > 0);
    assert!(
        s.found as f64 >= min_found * s.total as f64,
        "{name}: found only {}/{} held boards",
        s.found,
        s.total
    );
}

#[test]
fn far_held_a3_boards_found_and_never_mislabelled() {
    check(&pinhole(), "A3", &a3(), true, 0.9);
}

#[test]
fn far_held_a4_boards_found_and_never_mislabelled() {
    check(&pinhole(), "A4", &a4(), true, 0.9);
}

#[test]
fn fisheye_held_a3_boards_found_and_never_mislabelled() {
    check(&fisheye(), "A3", &a3(), false, 0.9);
}

#[test]
fn fisheye_held_a4_boards_found_and_never_mislabelled() {
    check(&fisheye(), "A4", &a4(), false, 0.7);
}

#[test]
fn vga_held_a3_boards_found_and_never_mislabelled() {
    check(&vga(), "A3", &a3(), false, 0.9);
}

#[test]
fn vga_held_a4_boards_found_and_never_mislabelled() {
    check(&vga(), "A4", &a4(), false, 0.7);
}
