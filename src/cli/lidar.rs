//! `planecal lidar --recording <dir> …`: the LiDAR driver process (replay of the recording's
//! capture). Arguments as `planecal camera`.

use crate::daemon::recording::Recording;
use anyhow::Context;

pub use super::camera::Args;

/// Runs the LiDAR driver.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let pace = super::camera::pace(args.pace_origin.as_deref())?;
    let rec = Recording::open(&args.recording, args.board.as_deref())
        .with_context(|| format!("reading {}", args.recording.display()))?;
    crate::daemon::lidar::run_replay(&args.ipc.config(), &rec, pace)
        .with_context(|| format!("lidar replay of {}", rec.capture.display()))?;
    Ok(())
}
