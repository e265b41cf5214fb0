//! `planecal bench extract`: the LiDAR board extractor, ms per scan on one core, on simulated
//! scans (a person holding an A3 board in a room with boxes).

use crate::lidar::bench::bench_extract;
use crate::lidar::sim::BeamModel;
use anyhow::Context;
use std::path::PathBuf;

/// Arguments of `planecal bench extract`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Ouster metadata JSON for the beam angles (default: a uniform 128 × 1024 sensor).
    #[arg(long)]
    pub meta: Option<PathBuf>,
    /// Scans to time.
    #[arg(long, default_value_t = 30)]
    pub scans: usize,
    /// Simulation seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// Runs the benchmark and prints the times, the ratio to the 10 Hz scan period and to a
/// reference pass over the same scans.
#[allow(clippy::print_stdout)] // The benchmark's output is its report.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let beams = match &args.meta {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading metadata {}", path.display()))?;
            BeamModel::from_metadata_json(&text, &path.display().to_string())
                .with_context(|| format!("beam angles from {}", path.display()))?
        }
        None => BeamModel::uniform(128, 1024, 45.0),
    };
    let b = bench_extract(&beams, args.scans, args.seed);
    println!(
        "extract: {} scans of {}x{}: median {:.2} ms, p90 {:.2} ms, max {:.2} ms per scan (one core)",
        b.scans, b.shape.0, b.shape.1, b.median_ms, b.p90_ms, b.max_ms
    );
    println!(
        "  {:.1} % of the 100 ms scan period; {:.1}× a reference pass over the range image ({:.3} ms)",
        b.median_ms / 100.0 * 100.0,
        b.median_ms / b.reference_ms.max(1e-9),
        b.reference_ms
    );
    println!(
        "  median thread CPU time {:.2} ms per scan (wall time above also counts other processes on the core)",
        b.median_cpu_ms
    );
    println!("  board found in {} of {} scans", b.found, b.scans);
    Ok(())
}
