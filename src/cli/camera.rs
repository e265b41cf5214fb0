//! `planecal camera --recording <dir> --instance <name> --ipc-root <dir> [--lossless]
//! [--pace-origin <rec_ns>:<wall_ns>]`: the camera driver process (replay of the recording's
//! frames). Started by `planecal replay`; runnable by hand for debugging.

use crate::daemon::{IpcArgs, Pace};
use anyhow::{Context, bail};
use std::path::PathBuf;

/// Arguments of a replay driver (`planecal camera`, `planecal lidar`).
#[derive(Debug, clap::Args)]
pub struct Args {
    /// IPC instance.
    #[command(flatten)]
    pub ipc: IpcArgs,
    /// The recording to replay.
    #[arg(long)]
    pub recording: PathBuf,
    /// Board when the recording has none (unused by the drivers; accepted for a uniform command line).
    #[arg(long)]
    pub board: Option<PathBuf>,
    /// Publish at the recorded times: recording time REC_NS maps to host time WALL_NS (both ns
    /// since the unix epoch). Without it, as fast as the detector takes the samples.
    #[arg(long, value_name = "REC_NS:WALL_NS")]
    pub pace_origin: Option<String>,
}

/// Parses `--pace-origin`.
pub fn pace(origin: Option<&str>) -> anyhow::Result<Pace> {
    let Some(s) = origin else {
        return Ok(Pace::Fast);
    };
    let Some((a, b)) = s.split_once(':') else {
        bail!("--pace-origin {s:?}: expected REC_NS:WALL_NS");
    };
    Ok(Pace::Recorded {
        recording_t0_ns: a
            .parse()
            .with_context(|| format!("--pace-origin {s:?}: REC_NS"))?,
        wall_t0_ns: b
            .parse()
            .with_context(|| format!("--pace-origin {s:?}: WALL_NS"))?,
    })
}

/// Runs the camera driver.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let pace = pace(args.pace_origin.as_deref())?;
    let frames = args.recording.join(crate::pipeline::CAMERA_DIR);
    crate::daemon::camera::run_replay(&args.ipc.config(), &frames, pace)
        .with_context(|| format!("camera replay of {}", frames.display()))?;
    Ok(())
}
