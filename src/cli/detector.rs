//! `planecal detector --config FILE`: the live detector (intrinsics, board and LiDAR metadata from
//! the configuration). `planecal detector --recording <dir> …`: in a replay, where the recording
//! gives them.

use super::camera::Work;
use crate::daemon::recording::Recording;
use anyhow::Context;

pub use super::camera::Args;

/// Runs the detector.
pub fn run(args: &Args) -> anyhow::Result<()> {
    match args.work()? {
        Work::Live(config, path) => {
            crate::daemon::live::run_detector(&config, path).context("detector")?;
        }
        Work::Replay(ipc, recording) => {
            let rec = Recording::open(recording, args.process.board.as_deref())
                .with_context(|| format!("reading {}", recording.display()))?;
            crate::daemon::detector::run(&ipc.config(), &rec).context("detector")?;
        }
    }
    Ok(())
}
