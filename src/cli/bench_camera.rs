//! `planecal bench camera`: the lens models (the estimators' inner loop) and the board pose.
//!
//! Prints absolute times and two ratios: each lens model against an undistorted pinhole doing the
//! same work (what the distortion costs), and the board pose against a 30 fps frame period (how
//! much of the detector's budget it takes) and against one pass of projections with Jacobians
//! over its corners (how many LM-iteration equivalents it spends).

// The report on stdout is this subcommand's output.
#![allow(clippy::print_stdout)]

use crate::camera::{CameraModel, PixelNoise, Projection, estimate_board_pose};
use anyhow::Context;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector2, Vector3};
use std::hint::black_box;
use std::time::{Duration, Instant};

/// Arguments of `planecal bench camera`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Seconds to spend on each measurement.
    #[arg(long, default_value_t = 0.5)]
    pub seconds: f64,
    /// Timed runs per pixel-format conversion case (the median is reported).
    #[arg(long, default_value_t = 30)]
    pub conversion_repeats: u32,
}

/// Frame period the pose has to fit in, seconds (a 30 fps camera).
const FRAME_PERIOD_S: f64 = 1.0 / 30.0;

/// Runs `f` repeatedly for about `budget` and returns the mean time per call.
fn time_per_call(budget: Duration, mut f: impl FnMut()) -> Duration {
    // Warm up, then measure in batches so the clock is read rarely.
    for _ in 0..10 {
        f();
    }
    let start = Instant::now();
    let mut calls: u32 = 0;
    while start.elapsed() < budget {
        for _ in 0..16 {
            f();
        }
        calls += 16;
    }
    start.elapsed() / calls.max(1)
}

fn models() -> anyhow::Result<Vec<(&'static str, CameraModel, CameraModel)>> {
    // The OpenCV sample camera, a wide rational camera and the ACFR fisheye (the models the tests
    // check against OpenCV), each with its undistorted pinhole twin as the reference.
    let plumb = CameraModel::plumb_bob(
        640,
        480,
        535.9157,
        535.9157,
        342.2832,
        235.5708,
        [-0.26637, -0.038589, 0.0017832, -0.00028122, 0.23839],
    )?;
    let rational = CameraModel::rational_polynomial(
        1280,
        800,
        620.5,
        619.8,
        641.2,
        398.7,
        [1.8, 0.6, 0.0007, -0.0004, 0.01, 2.2, 1.1, 0.09],
    )?;
    let fisheye = CameraModel::equidistant(
        1920,
        1208,
        1176.93,
        1177.72,
        962.275,
        612.725,
        [-0.0540096, -0.0784275, 0.0959641, -0.0515253],
    )?;
    let twin = |m: &CameraModel| CameraModel::pinhole(m.width, m.height, m.fx, m.fy, m.cx, m.cy);
    Ok(vec![
        ("plumb_bob", twin(&plumb)?, plumb),
        ("rational_polynomial", twin(&rational)?, rational),
        ("equidistant", twin(&fisheye)?, fisheye),
    ])
}

/// Runs the benchmark.
pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.seconds.is_finite() && args.seconds > 0.0,
        "--seconds must be positive"
    );
    let budget = Duration::from_secs_f64(args.seconds);
    // A 9 × 6 board with 25 mm squares (54 corners, the OpenCV sample board), 0.5 m away, tilted.
    let board: Vec<Point3<f64>> = (0..6)
        .flat_map(|r| {
            (0..9).map(move |c| Point3::new(f64::from(c) * 0.025, f64::from(r) * 0.025, 0.0))
        })
        .collect();
    let pose = Isometry3::from_parts(
        Translation3::new(-0.1, -0.06, 0.5),
        UnitQuaternion::from_euler_angles(0.3, -0.2, 0.1),
    );
    let points: Vec<Vector3<f64>> = board.iter().map(|p| (pose * p).coords).collect();
    let n = points.len() as u32;
    println!(
        "planecal bench camera ({} corners, {:.1} s per measurement)",
        n, args.seconds
    );
    println!(
        "{:<20} {:>12} {:>12} {:>12} {:>12}   ratio to undistorted pinhole",
        "model", "project ns", "with J ns", "unproject ns", "board pose µs"
    );
    for (name, reference, model) in models()? {
        // Detected corners carry noise (LM then stops on a non-zero cost): a fixed ±0.3 px
        // pattern keeps the benchmark deterministic.
        let pixels: Vec<Vector2<f64>> = points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let jitter =
                    Vector2::new(((i * 7) % 5) as f64 - 2.0, ((i * 3) % 5) as f64 - 2.0) * 0.15;
                model
                    .project(p)
                    .map(|u| u + jitter)
                    .context("a corner does not project")
            })
            .collect::<anyhow::Result<_>>()?;
        let project = |m: &CameraModel| {
            time_per_call(budget, || {
                for p in &points {
                    black_box(m.project(black_box(p)));
                }
            }) / n
        };
        let with_jacobian = |m: &CameraModel| {
            time_per_call(budget, || {
                for p in &points {
                    black_box(m.project_with_jacobian(black_box(p)));
                }
            }) / n
        };
        let unproject = |m: &CameraModel| {
            time_per_call(budget, || {
                for u in &pixels {
                    black_box(m.unproject(black_box(u)).ok());
                }
            }) / n
        };
        let pnp_time = time_per_call(budget, || {
            black_box(estimate_board_pose(&model, &board, &pixels, PixelNoise::SigmaPx(0.3)).ok());
        });
        let (p, pr) = (project(&model), project(&reference));
        let (j, jr) = (with_jacobian(&model), with_jacobian(&reference));
        let (u, ur) = (unproject(&model), unproject(&reference));
        println!(
            "{:<20} {:>12.1} {:>12.1} {:>12.1} {:>12.1}   project ×{:.2}, with J ×{:.2}, unproject ×{:.2}",
            name,
            ns(p),
            ns(j),
            ns(u),
            pnp_time.as_secs_f64() * 1e6,
            ns(p) / ns(pr),
            ns(j) / ns(jr),
            ns(u) / ns(ur),
        );
        println!(
            "{:<20} board pose = {:.4} of a 30 fps frame period, = {:.0} passes of projection+Jacobian over its corners",
            "",
            pnp_time.as_secs_f64() / FRAME_PERIOD_S,
            pnp_time.as_secs_f64() / (j.as_secs_f64() * f64::from(n)),
        );
    }
    // The driver's pixel-format conversions to grey, against a memcpy of the grey plane and the
    // 30 fps frame period.
    println!();
    println!(
        "pixel-format conversion to 8-bit grey (camera driver), median of {} runs",
        args.conversion_repeats
    );
    let rows = camera::bench::bench_conversions(args.conversion_repeats.max(1))
        .context("benchmarking the camera driver's conversions")?;
    print!("{}", camera::bench::format_table(&rows));
    Ok(())
}

fn ns(d: Duration) -> f64 {
    d.as_secs_f64() * 1e9
}
