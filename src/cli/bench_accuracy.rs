//! `planecal bench accuracy`: the estimators against simulated truth.
//!
//! Per mode (maximum likelihood, the plane-to-plane baseline) the RMS error per axis, the
//! Cramér–Rao bound, their ratio, the σ the estimator reports, the NEES and the median solve time,
//! over seeded synthetic scenes (A3 board at 1–4 m, σ_px = 0.2, σ_r = 1 cm, 128 beams). Without
//! `--holds` it runs the library's report (10 and 30 holds, the latter against the solve-time
//! budget); with it, one table for that many holds.

// The report on stdout is this subcommand's output.
#![allow(clippy::print_stdout)]

use crate::solve::bench::{accuracy_report, accuracy_table, run_trial, summarise};
use crate::solve::synth::{PinholeCamera, SceneConfig};
use anyhow::Context;
use std::time::Instant;

/// Arguments of `planecal bench accuracy`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Seeds (simulated recordings) per table.
    #[arg(long, default_value_t = 50)]
    pub seeds: u64,
    /// Board holds per recording; without it, tables for 10 and 30 holds.
    #[arg(long)]
    pub holds: Option<usize>,
    /// Instead of synthetic observations: simulate this many whole recordings (640×400 pinhole
    /// at 5 fps, 128 beams, 0.6 s of scans per hold, `--holds` holds, default 12) and run the
    /// pipeline on each, ML and the plane baseline on the same observations.
    #[arg(long)]
    pub recordings: Option<u64>,
    /// With `--recordings`: the simulator's hand tremor amplitudes to sweep, mm, comma-separated
    /// (one table each; the simulator's default is 1 mm).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub tremor_mm: Vec<f64>,
    /// With `--recordings`: LiDAR beams, 32, 64 or 128.
    #[arg(long, default_value_t = 128)]
    pub beams: u32,
    /// With `--recordings`: the tremor's frequencies, Hz, comma-separated (`planecal simulate
    /// --tremor-hz`).
    #[arg(long, value_delimiter = ',', default_value = "9")]
    pub tremor_hz: Vec<f64>,
    /// With `--recordings`: a random-walk tremor (`planecal simulate --tremor-walk`).
    #[arg(long, conflicts_with = "tremor_hz")]
    pub tremor_walk: bool,
    /// With `--recordings`: the camera's frame rate in the holds, Hz.
    #[arg(long, default_value_t = 5.0)]
    pub fps: f64,
    /// With `--recordings`: no person holds the board (no hands over its rim, no arms behind
    /// it), to tell what they do to the border returns.
    #[arg(long)]
    pub no_person: bool,
    /// With `--recordings`: the simulated LiDAR's range noise, 1σ, metres (`planecal simulate
    /// --range-sigma-m`). The pipeline keeps its configured noise (1 cm), as it would on a
    /// sensor noisier than configured.
    #[arg(long, default_value_t = crate::sim::recording::Settings::default().range_sigma_m)]
    pub range_sigma_m: f64,
}

/// First seed of the trials (the library report uses the same, so the tables agree).
const FIRST_SEED: u64 = 10_000;

/// Fewest holds a scene can be solved from (the closed form needs three non-parallel planes).
const MIN_HOLDS: usize = 3;

/// Runs the benchmark.
pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.seeds > 0, "--seeds must be at least 1");
    if let Some(n) = args.recordings {
        anyhow::ensure!(
            args.tremor_mm.iter().all(|t| t.is_finite() && *t >= 0.0),
            "--tremor-mm: amplitudes must be finite and non-negative, got {:?}",
            args.tremor_mm
        );
        anyhow::ensure!(
            args.range_sigma_m.is_finite() && args.range_sigma_m >= 0.0,
            "--range-sigma-m must be finite and non-negative, got {}",
            args.range_sigma_m
        );
        for &tremor_mm in &args.tremor_mm {
            run_recordings(n, args.holds.unwrap_or(12), tremor_mm, args)?;
        }
        return Ok(());
    }
    let camera = PinholeCamera::default_automotive();
    let started = Instant::now();
    match args.holds {
        None => {
            let report = accuracy_report(&camera, args.seeds)
                .context("running the accuracy trials (10 and 30 holds)")?;
            print!("{report}");
        }
        Some(holds) => {
            anyhow::ensure!(
                holds >= MIN_HOLDS,
                "--holds {holds}: at least {MIN_HOLDS} holds are needed"
            );
            let cfg = SceneConfig {
                poses: holds,
                ..SceneConfig::a3_default()
            };
            let trials = (0..args.seeds)
                .map(|s| {
                    run_trial(&cfg, &camera, FIRST_SEED + s)
                        .with_context(|| format!("trial with seed {}", FIRST_SEED + s))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            print!("{}", accuracy_table(&trials));
            let ml = summarise(&trials, |t| &t.ml);
            let base = summarise(&trials, |t| &t.baseline);
            println!(
                "ML median solve {:.2} ms CPU = {:.2}× the plane-to-plane baseline ({:.2} ms)",
                ml.median_seconds * 1e3,
                ml.median_seconds / base.median_seconds.max(1e-12),
                base.median_seconds * 1e3
            );
        }
    }
    println!(
        "total wall time {:.1} s (simulation, closed form, bound and both solves)",
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// χ²₆ at 99.9 %.
const NEES_6DOF_999: f64 = 22.46;

/// `--recordings`: whole simulated recordings through the pipeline, against their truth.
fn run_recordings(count: u64, holds: usize, tremor_mm: f64, args: &Args) -> anyhow::Result<()> {
    let beams = args.beams;
    let tremor_model = super::simulate::tremor_model(&args.tremor_hz, args.tremor_walk)?;
    use crate::geometry::left_delta;
    use crate::pipeline::solver::SolverStage;
    use crate::pipeline::{CalibrateOptions, SolveMode, SolverOutcome, calibrate};
    use crate::sim::recording::{Settings, simulate};
    let board = crate::board::Board::from_toml_str(
        include_str!("../../config/boards/a3_9x6_40mm.toml"),
        "config/boards/a3_9x6_40mm.toml",
    )
    .context("reading the default board")?;
    let meta = match beams {
        64 => include_str!("../../config/ouster/os1-64_v2.1.2_1024x10.json"),
        128 => include_str!("../../config/ouster/os1-128_v2.4.0_1024x10.json"),
        32 => include_str!("../../config/ouster/os1-32_v2.1.1_1024x10.json"),
        other => anyhow::bail!("--beams {other}: 32, 64 or 128 expected"),
    };
    let root = std::env::temp_dir().join(format!("planecal-bench-rec-{}", std::process::id()));
    println!(
        "{count} recordings, {holds} holds, 640x400 pinhole {} fps, {beams} beams, 0.6 s of scans per hold, tremor {tremor_mm} mm {tremor_model:?}, range noise {} mm (in {})",
        args.fps,
        args.range_sigma_m * 1e3,
        root.display()
    );
    println!(
        "seed   holds obs acc  verdict    ML err/σ rot x,y,z tr x,y,z              NEES   ML/plane err (target units)  disagreement offset mm, tilt mrad | measured per-sample tremor offset mm, tilt mrad: camera; lidar"
    );
    let (mut solved, mut nees_sum, mut nees_over, mut ml_sq, mut plane_sq) = (0, 0.0, 0, 0.0, 0.0);
    let mut nees_max = 0.0_f64;
    // Per axis, the sum over solved seeds of (error / reported σ)²: which axes the NEES's
    // pessimism or optimism sits in (each 1 on average when the covariance is honest).
    let mut z_sq = [0.0_f64; 6];
    let mut calibrate_s = 0.0;
    // The ML adjustment of all the recording's observations, with and without the board's
    // border returns (the same observations, no coverage selection): per mode the sum of the
    // squared errors per axis, of the NEES, the count solved, the largest NEES and how many
    // were above the 99.9 % point.
    let mut direct = [([0.0_f64; 6], 0.0_f64, 0usize, 0.0_f64, 0usize); 2];
    for k in 0..count {
        let seed = FIRST_SEED + k;
        let dir = root.join(format!("seed{seed}"));
        let settings = Settings {
            seed,
            holds,
            fps: args.fps,
            size: [640, 400],
            lidar_window_s: Some(0.6),
            tremor_m: tremor_mm * 1e-3,
            tremor_model: tremor_model.clone(),
            person: !args.no_person,
            range_sigma_m: args.range_sigma_m,
            ..Settings::default()
        };
        let sim = simulate(&settings, meta, "bench metadata", &board, &dir)
            .with_context(|| format!("simulating seed {seed}"))?;
        let started = Instant::now();
        let report = calibrate(&dir, &CalibrateOptions::default())
            .with_context(|| format!("calibrating {}", dir.display()))?;
        calibrate_s += started.elapsed().as_secs_f64();
        let camera = crate::camera::intrinsics::load_intrinsics(&dir.join("camera.yaml"))
            .context("reading the simulated intrinsics")?
            .model;
        let scale = report.targets.scale();
        let mut direct_shown = Vec::new();
        for (edges, (sq, nees_sum, n, nees_max, over)) in
            [true, false].into_iter().zip(direct.iter_mut())
        {
            let config = crate::solve::ml::MlConfig {
                board_edges: edges,
                ..crate::solve::ml::MlConfig::default()
            };
            let solved =
                crate::solve::closed_form::closed_form(&report.observations).and_then(|start| {
                    crate::solve::ml::solve_ml(
                        &camera,
                        &board,
                        &report.observations,
                        &start,
                        &config,
                    )
                });
            match solved {
                Ok(ml) => {
                    let e = left_delta(&sim.camera_from_lidar, &ml.camera_from_lidar);
                    let nees = ml
                        .covariance
                        .try_inverse()
                        .map_or(f64::NAN, |info| e.dot(&(info * e)));
                    for (s, v) in sq.iter_mut().zip(e.iter()) {
                        *s += v * v;
                    }
                    *nees_sum += nees;
                    *n += 1;
                    *nees_max = nees_max.max(nees);
                    *over += usize::from(nees > NEES_6DOF_999);
                    direct_shown.push(format!("{nees:.1} ({} edge returns)", ml.edge_returns));
                }
                Err(e) => direct_shown.push(format!("failed: {e}")),
            }
        }
        let mut errs = [f64::NAN; 2];
        for (slot, mode) in [SolveMode::Ml, SolveMode::Plane].into_iter().enumerate() {
            let mut stage = SolverStage::new(
                Box::new(camera.clone()),
                board.clone(),
                mode,
                crate::solve::coverage::CoverageConfig::default(),
            );
            for o in report.observations.iter().cloned() {
                stage.push(o);
            }
            let sol = match stage.finish() {
                SolverOutcome::Solved(s) => Some(s),
                SolverOutcome::Refused(r) => r.solution,
            };
            if let (Some(sol), Some(e)) = (sol, errs.get_mut(slot)) {
                *e = left_delta(&sim.camera_from_lidar, &sol.camera_from_lidar)
                    .component_mul(&scale)
                    .norm();
            }
        }
        let disagreement = match &report.outcome {
            SolverOutcome::Solved(sol) => sol.hold_disagreement,
            SolverOutcome::Refused(r) => r.solution.as_ref().and_then(|s| s.hold_disagreement),
        }
        .map_or_else(String::new, |d| {
            format!(
                "{:.2}, {:.2}",
                d.offset_sigma_m * 1e3,
                d.tilt_sigma_rad * 1e3
            )
        });
        let tremor = crate::solve::ml::MeasuredTremor::pooled(&report.observations);
        let measured = format!(
            "{:.2}, {:.2}; {:.2}, {:.2}",
            tremor.camera_offset_variance_m2.sqrt() * 1e3,
            tremor.camera_tilt_variance_rad2.sqrt() * 1e3,
            tremor.lidar_offset_variance_m2.sqrt() * 1e3,
            tremor.lidar_tilt_variance_rad2.sqrt() * 1e3
        );
        let (verdict, detail, nees, z) = match &report.outcome {
            SolverOutcome::Solved(sol) => {
                let e = left_delta(&sim.camera_from_lidar, &sol.camera_from_lidar);
                let nees = sol
                    .covariance
                    .try_inverse()
                    .map_or(f64::NAN, |info| e.dot(&(info * e)));
                let z: [f64; 6] = std::array::from_fn(|i| {
                    let sd = sol
                        .covariance
                        .get((i, i))
                        .copied()
                        .unwrap_or(f64::NAN)
                        .sqrt();
                    e.get(i).copied().unwrap_or(f64::NAN) / sd
                });
                let shown: Vec<String> = z.iter().map(|v| format!("{v:+.1}")).collect();
                ("solved", shown.join(" "), nees, z)
            }
            SolverOutcome::Refused(_) => ("refused", String::new(), f64::NAN, [f64::NAN; 6]),
        };
        if nees.is_finite() {
            for (sum, v) in z_sq.iter_mut().zip(z) {
                *sum += v * v;
            }
            solved += 1;
            nees_sum += nees;
            nees_over += usize::from(nees > NEES_6DOF_999);
            nees_max = nees_max.max(nees);
            if errs.iter().all(|e| e.is_finite()) {
                ml_sq += errs[0] * errs[0];
                plane_sq += errs[1] * errs[1];
            }
        }
        println!(
            "{seed}  {:>5} {:>3} {:>3}  {verdict:<9}  {detail:<38} {nees:>6.2}  {:.2} / {:.2}  {disagreement} | {measured}",
            report.holds.holds,
            report.observations.len(),
            report.accepted,
            errs[0],
            errs[1]
        );
        println!(
            "       all observations: NEES with edges {}, planes only {}",
            direct_shown.first().map_or("", String::as_str),
            direct_shown.get(1).map_or("", String::as_str)
        );
        if let SolverOutcome::Refused(r) = &report.outcome {
            println!("       refused: {}", r.reason);
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
    let _ = std::fs::remove_dir(&root);
    let per_axis: Vec<String> = z_sq
        .iter()
        .map(|s| format!("{:.2}", s / solved.max(1) as f64))
        .collect();
    println!(
        "mean (error/σ)² per axis, rot x,y,z tr x,y,z (1 each when honest): {}",
        per_axis.join(" ")
    );
    for (name, (sq, nees_sum, n, nees_max, over)) in
        ["ML with edges", "ML planes only"].iter().zip(direct)
    {
        let [rx, ry, rz, tx, ty, tz] = sq.map(|s| (s / n.max(1) as f64).sqrt());
        println!(
            "{name} on all observations: {n}/{count} solved, RMS error rot {:.4},{:.4},{:.4} deg, tr {:.2},{:.2},{:.2} mm, mean NEES {:.2}, max {nees_max:.2}, {over} above the 99.9 % point",
            rx.to_degrees(),
            ry.to_degrees(),
            rz.to_degrees(),
            tx * 1e3,
            ty * 1e3,
            tz * 1e3,
            nees_sum / n.max(1) as f64
        );
    }
    println!(
        "solved {solved}/{count}; mean NEES {:.2} (6 expected), max {nees_max:.2}, {nees_over} above the 99.9 % point; RMS error ML {:.2} vs plane {:.2} target units (solved seeds); pipeline {:.2} s per recording",
        nees_sum / f64::from(u32::try_from(solved.max(1)).unwrap_or(u32::MAX)),
        (ml_sq / solved.max(1) as f64).sqrt(),
        (plane_sq / solved.max(1) as f64).sqrt(),
        calibrate_s / count.max(1) as f64
    );
    Ok(())
}
