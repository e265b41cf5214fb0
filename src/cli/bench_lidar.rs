//! `planecal bench lidar`.

/// Arguments of `planecal bench lidar`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs the benchmark.
pub fn run(_args: &Args) -> anyhow::Result<()> {
    anyhow::bail!("bench lidar is not built yet")
}
