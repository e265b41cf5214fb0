//! `planecal inspect lidar <capture> --meta <json>`.

use std::path::PathBuf;

/// Arguments of `planecal inspect lidar`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Ouster capture (pcap or pcapng).
    pub capture: PathBuf,
    /// Sensor metadata JSON, as the sensor or the vendor SDK writes it.
    #[arg(long)]
    pub meta: PathBuf,
}

/// Runs the subcommand.
pub fn run(args: &Args) -> anyhow::Result<()> {
    anyhow::bail!(
        "inspect lidar is not built yet (capture {}, metadata {})",
        args.capture.display(),
        args.meta.display()
    )
}
