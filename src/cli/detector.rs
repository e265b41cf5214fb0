//! `planecal detector --recording <dir> …`: the detector process. The recording gives the camera
//! intrinsics, the board and the LiDAR metadata.

use crate::daemon::recording::Recording;
use anyhow::Context;

pub use super::camera::Args;

/// Runs the detector.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let rec = Recording::open(&args.recording, args.board.as_deref())
        .with_context(|| format!("reading {}", args.recording.display()))?;
    crate::daemon::detector::run(&args.ipc.config(), &rec).context("detector")?;
    Ok(())
}
