//! `planecal detector --config FILE [--prior FILE]`: the live detector (intrinsics, board and
//! LiDAR metadata from the configuration). `planecal detector --recording <dir> … [--prior
//! FILE]`: in a replay, where the recording gives them.
//!
//! `--prior`: a known extrinsic (an `extrinsic.json`) from which, with the camera's board pose,
//! the board is predicted in each scan (`planecal run --boot-check` passes the stored one). A file
//! that cannot be used is a warning: the detector searches as without it.

use super::camera::Work;
use crate::daemon::recording::Recording;
use anyhow::Context;
use std::path::PathBuf;

/// Arguments of `planecal detector`.
#[derive(Debug, clap::Args)]
#[group(id = "DetectorArgs")]
pub struct Args {
    /// Live or replay, and the inputs of either.
    #[command(flatten)]
    pub driver: super::camera::Args,
    /// A known extrinsic (extrinsic.json) to predict the board in each scan from.
    #[arg(long)]
    pub prior: Option<PathBuf>,
}

/// Runs the detector.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let prior = args
        .prior
        .as_deref()
        .and_then(crate::daemon::detector::load_prior);
    match args.driver.work()? {
        Work::Live(config, path) => {
            crate::daemon::live::run_detector(&config, path, prior).context("detector")?;
        }
        Work::Replay(ipc, recording) => {
            let rec = Recording::open(recording, args.driver.process.board.as_deref())
                .with_context(|| format!("reading {}", recording.display()))?;
            crate::daemon::detector::run(&ipc.config(), &rec, prior).context("detector")?;
        }
    }
    Ok(())
}
