//! `planecal lidar --config FILE`: the live LiDAR driver (the Ouster UDP stream of `[lidar]`).
//! `planecal lidar --recording <dir> …`: the replay of a recording's capture (arguments as
//! `planecal camera`).

use super::camera::Work;
use crate::daemon::recording::Recording;
use anyhow::Context;

pub use super::camera::Args;

/// Runs the LiDAR driver.
pub fn run(args: &Args) -> anyhow::Result<()> {
    match args.work()? {
        Work::Live(config, path) => {
            crate::daemon::live::run_lidar(&config, path).context("lidar")?;
        }
        Work::Replay(ipc, recording) => {
            let pace = super::camera::pace(args.pace_origin.as_deref())?;
            let rec = Recording::open(recording, args.process.board.as_deref())
                .with_context(|| format!("reading {}", recording.display()))?;
            crate::daemon::lidar::run_replay(&ipc.config(), &rec, pace)
                .with_context(|| format!("lidar replay of {}", rec.capture.display()))?;
        }
    }
    Ok(())
}
