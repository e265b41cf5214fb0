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
}

/// First seed of the trials (the library report uses the same, so the tables agree).
const FIRST_SEED: u64 = 10_000;

/// Fewest holds a scene can be solved from (the closed form needs three non-parallel planes).
const MIN_HOLDS: usize = 3;

/// Runs the benchmark.
pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.seeds > 0, "--seeds must be at least 1");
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
                "ML median solve {:.2} ms = {:.2}× the plane-to-plane baseline ({:.2} ms)",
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
